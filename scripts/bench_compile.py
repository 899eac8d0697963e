"""Compile time of every built-in scene's step and chunk -> docs/benchmarks/compile.json.

For each scene of ``jaxspark.scenes.names()`` (and, for scenes with space charge, each field
method: direct and tree) plus the axisymmetric three-species leader tip (``model="multi"``) at
N = 3000 with either field, one **fresh Python process** per case measures

- ``step``: ``jax.jit(make_step(scene).step_fn).lower(state, params, nbrs, t_stop)`` (trace +
  lowering, ``lower_s``) and ``.compile()`` (XLA, ``compile_s``);
- ``chunk``: the same for ``jax.jit(rollout(scene, ., ., scene.chunk_steps))``, the scanned
  chunk of steps that ``simulate`` compiles;
- ``step_run``: the compiled step's run time (median of ``--repeat`` calls, scripts/_bench.py).

Goal: every step compiles in <= 30 s on the 2-core machine (``target_s``, checked on the
process CPU time ``total_cpu_s``, which is the wall time of an idle machine: XLA:CPU compiles a
module on one thread). Wall times on a shared machine include waiting (load average recorded).

    python scripts/bench_compile.py [--quick] [--cases leader-tip/tree,...] [--merge] [--no-run] [--no-chunk]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

TARGET_S = 30.0
EXTRA = {  # label -> (scene name, overrides): cases beyond the scenes' defaults
    "leader-tip multi n=3000": ("leader-tip", {"model": "multi", "n": 3000}),
}


def cases(quick: bool) -> list:
    """(label, scene name, overrides, field method or None) of every case."""
    import jaxspark.scenes as scenes

    out = []
    for name in scenes.names():
        sc = scenes.get(name)
        methods = ("direct", "tree") if sc.space_charge else (None,)
        out += [(name if m is None else f"{name}/{m}", name, {}, m) for m in methods]
    if not quick:
        for label, (name, over) in EXTRA.items():
            out += [(f"{label}/{m}", name, over, m) for m in ("direct", "tree")]
    return out


def measure_case(name: str, overrides: dict, method, repeat: int, run: bool = True,
                 chunk: bool = True) -> dict:
    """Lower + compile times of one scene's step and chunk (run in a fresh process)."""
    import dataclasses

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxspark.scenes as scenes
    from jaxspark.run import rollout
    from jaxspark.step import make_step

    t0 = time.perf_counter()
    sc = scenes.get(name, **overrides)
    if method is not None:
        sc = sc.replace(solver=dataclasses.replace(sc.solver, field_method=method))
    state = sc.initial_state()
    params = sc.default_params()
    stepper = make_step(sc)
    nbrs = stepper.neighbors(state)
    t_stop = jnp.asarray(jnp.inf, state.positions.dtype)
    build_s = time.perf_counter() - t0
    step = B.compile_time(jax.jit(stepper.step_fn), state, params, nbrs, t_stop)
    compiled = step.pop("compiled")
    step_run = None
    if run:
        r = B.timed(compiled, state, params, nbrs, t_stop, repeat=repeat)
        step_run = {"median_s": r.median_s, "repeats": r.repeats, "statistic": B.STATISTIC}
    k = int(sc.chunk_steps)
    chunk_t = None
    if chunk:
        chunk_t = B.compile_time(jax.jit(lambda st, p, nb: rollout(sc, st, p, k, nbrs=nb)), state,
                                 params, nbrs)
        chunk_t.pop("compiled")
    return {"scene": name, "overrides": overrides, "field_method": sc.solver.field_method,
            "n": int(state.positions.shape[0]), "geometry": sc.geometry, "chunk_steps": k,
            "build_s": build_s, "step": step, "chunk": chunk_t, "step_run": step_run,
            "load_average": list(os.getloadavg())}


def main(argv=None) -> int:
    ap = B.parser(__doc__, B.bench_path("compile.json"))
    ap.add_argument("--cases", default=None, help="comma list of case labels (default: all)")
    ap.add_argument("--merge", action="store_true", help="keep the --out file's other cases")
    ap.add_argument("--no-run", action="store_true", help="skip the step's run time (step_run null)")
    ap.add_argument("--no-chunk", action="store_true", help="skip the chunk's compile (chunk null)")
    ap.add_argument("--case-json", default=None, help=argparse_hidden())
    args = ap.parse_args(argv)
    if args.case_json:  # child process: one case, result on stdout
        name, over, method = json.loads(args.case_json)
        print("RESULT " + json.dumps(measure_case(name, over, method, args.repeat, not args.no_run,
                                                  not args.no_chunk)), flush=True)
        return 0
    todo = cases(args.quick)
    if args.cases:
        want = set(args.cases.split(","))
        todo = [c for c in todo if c[0] in want]
    rec = B.load_json(args.out) if args.merge else {}
    rows = {r["label"]: r for r in rec.get("rows", [])}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [B.ROOT, os.environ.get("PYTHONPATH")])))
    for label, name, over, method in todo:
        cmd = [sys.executable, os.path.abspath(__file__), "--repeat", str(args.repeat),
               "--case-json", json.dumps([name, over, method])]
        cmd += ["--no-run"] * args.no_run + ["--no-chunk"] * args.no_chunk
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        wall = time.perf_counter() - t0
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode or not lines:
            row = {"label": label, "failed": proc.stderr[-800:], "process_wall_s": wall}
        else:
            row = {"label": label, **json.loads(lines[-1][len("RESULT "):]), "process_wall_s": wall}
            # CPU seconds: what the compile costs on an idle machine (XLA:CPU compiles one
            # module on one thread); wall seconds on a shared machine include waiting
            row["within_target"] = row["step"]["total_cpu_s"] <= TARGET_S
        rows[label] = row
        print(json.dumps({k: row.get(k) for k in ("label", "n", "step", "chunk", "step_run", "failed")}),
              flush=True)
        B.write_json(args.out, {"benchmark": "compile time per scene (scripts/bench_compile.py)",
                                "target_s": TARGET_S, "rows": list(rows.values()),
                                "note": ("lower_s: trace + lowering to StableHLO; compile_s: XLA "
                                         "compile; total_s = both; one fresh process per case")})
    return 0


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.exit(main())
