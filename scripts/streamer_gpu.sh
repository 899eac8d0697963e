#!/usr/bin/env bash
# Case 1 of the streamer benchmark to 16 ns on an accelerator, in one command:
#
#     scripts/streamer_gpu.sh                  # float64, jax-md cell lists, t_end = 16 ns
#     scripts/streamer_gpu.sh float32          # float32 (about twice the FP64 rate on an H100)
#     scripts/streamer_gpu.sh float64 3e-10    # a short smoke run (any device)
#     OVERRIDES='{"spacing": 1e-4, "mesh": 128}' scripts/streamer_gpu.sh
#
# Writes the entry "<platform>-<precision>" (gpu-float64, ...) of docs/benchmarks/streamer.json
# (scripts/streamer_run.py: live particles, time per step and the diagnostics per chunk).
# Precision: float64 is the default, the precision of every test and of the comparison with the
# published curves; float32 halves memory traffic and uses the fast units, at a cost in the
# charge ledger (sums of ~1e4 particle charges) and in the chemistry of the depleted layer.
# Neighbour search: jax_md cell lists (the kd-tree of the CPU path is a host callback, slow on an
# accelerator). The JAX in $PYTHON must have the accelerator plugin (jax[cuda12]).
set -euo pipefail
cd "$(dirname "$0")/.."
PRECISION="${1:-float64}"
T_END="${2:-1.6e-8}"
PYTHON="${PYTHON:-python}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export XLA_PYTHON_CLIENT_PREALLOCATE=false
platform=$("$PYTHON" -c "import jax; print(jax.devices()[0].platform)")
exec "$PYTHON" scripts/streamer_run.py --label "${platform}-${PRECISION}" --precision "$PRECISION" \
    --backend jax_md --t-end "$T_END" --chunk-steps "${CHUNK_STEPS:-100}" \
    --overrides "${OVERRIDES:-{\}}" --out "${OUT:-docs/benchmarks/streamer.json}"
