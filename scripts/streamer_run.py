"""Run the streamer benchmark (``streamer-benchmark``) and record its cost against simulated
time: per chunk of steps the live particle count, the wall time per step and the benchmark's
diagnostics (max|E|, its z, max n_e, the electrode currents). Writes one entry ``runs[label]``
of docs/benchmarks/streamer.json (other labels in the file are kept).

    python scripts/streamer_run.py --label cpu-float64 --t-end 3e-10            # a short CPU run
    python scripts/streamer_run.py --label gpu-float64 --backend jax_md          # case 1 to 16 ns
    python scripts/streamer_run.py --overrides '{"spacing": 1e-4, "mesh": 128}' --case 3

--precision float64 (default) or float32 (jax_enable_x64 off: state, field and chemistry in
float32; the benchmark comparison is made in float64); --backend: the neighbour search,
"auto" (scipy kd-tree on a CPU, jax-md cell lists on an accelerator), "jax_md" or "kdtree";
--wall-limit stops after the chunk that passes it (the entry then says so). The first
chunk's time includes the compilation (recorded apart as first_chunk_s; the per-step
statistics leave it out).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--label", default=None, help="entry name (default <backend>-<precision>)")
    ap.add_argument("--case", type=int, default=1)
    ap.add_argument("--overrides", default="{}", help="scene overrides as a JSON object")
    ap.add_argument("--t-end", type=float, default=None, help="s (default: the case's end time)")
    ap.add_argument("--precision", choices=("float64", "float32"), default="float64")
    ap.add_argument("--backend", choices=("auto", "jax_md", "kdtree"), default="auto")
    ap.add_argument("--chunk-steps", type=int, default=50)
    ap.add_argument("--wall-limit", type=float, default=math.inf, help="s")
    ap.add_argument("--out", default=None, help="JSON (default docs/benchmarks/streamer.json)")
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", args.precision == "float64")
    import numpy as np

    import _bench as B
    import jaxspark
    from jaxspark.scene import LIMITERS

    overrides = json.loads(args.overrides)
    scene = jaxspark.scenes.get("streamer-benchmark", case=args.case, **overrides)
    if args.backend != "auto":
        scene = scene.replace(solver=dataclasses.replace(scene.solver, neighbor_backend=args.backend))
    t_end = float(scene.t_end if args.t_end is None else args.t_end)
    state = scene.initial_state()
    n0 = int(state.positions.shape[0])
    dev = jax.devices()[0]
    label = args.label or f"{dev.platform}-{args.precision}"
    print(f"[{label}] {n0} particles, t_end {t_end:g} s, {dev}", flush=True)
    rows, t0 = [], time.perf_counter()
    last = t0
    stopped = "t_end"
    for chunk in jaxspark.run.iterate(scene, t_end=t_end, chunk_steps=args.chunk_steps, state=state):
        o = {k: np.asarray(v) for k, v in chunk.observables.items()}
        now = time.perf_counter()
        st = chunk.state
        step = int(np.asarray(st.step))
        steps = step - (int(rows[-1]["step"]) if rows else 0)
        has = o["time"].size > 0  # a chunk shorter than observe_every may record no row
        last_of = lambda k: float(o[k][-1]) if has else float("nan")  # noqa: E731
        rows.append({
            "t_s": float(np.asarray(st.time)), "step": step,
            "n_alive": int(np.asarray(st.alive).sum()), "capacity": int(st.positions.shape[0]),
            "steps": steps, "wall_s": now - last, "s_per_step": (now - last) / max(steps, 1),
            "dt_s": last_of("dt"), "limiter": LIMITERS[int(o["limiter"][-1])] if has else None,
            "max_field_V_m": last_of("max_field"), "max_field_z_m": last_of("max_field_z"),
            "max_electron_density_m3": last_of("max_electron_density"),
            "electrode_current_A": ([float(x) for x in np.atleast_1d(o["electrode_current"][-1])]
                                    if has else None),
            "series": {"t_s": o["time"].tolist(), "max_field_V_m": o["max_field"].tolist(),
                       "max_field_z_m": o["max_field_z"].tolist()},
        })
        last = now
        r = rows[-1]
        print(f"t = {r['t_s'] * 1e9:7.3f} ns  step {r['step']:6d}  alive {r['n_alive']}  "
              f"{r['s_per_step']:.3g} s/step  max|E| {r['max_field_V_m'] / 1e6:.3f} MV/m at "
              f"z = {r['max_field_z_m'] * 1e3:.3f} mm  dt {r['dt_s']:.2e} ({r['limiter']})",
              flush=True)
        if now - t0 > args.wall_limit and r["t_s"] < t_end * (1 - 1e-9):
            stopped = f"wall limit {args.wall_limit:g} s"
            break
    wall = time.perf_counter() - t0
    steady = [r["s_per_step"] for r in rows[1:]] or [rows[0]["s_per_step"]]
    entry = {
        "case": args.case, "overrides": overrides, "precision": args.precision,
        "neighbor_backend": args.backend, "device": str(dev), "particles": n0,
        "t_end_s": t_end, "reached_s": rows[-1]["t_s"], "stopped": stopped,
        "steps": rows[-1]["step"], "wall_s": wall, "first_chunk_s": rows[0]["wall_s"],
        "median_s_per_step_after_first_chunk": float(np.median(steady)),
        "rows": rows,
    }
    out = args.out or B.bench_path("streamer.json")
    doc = B.load_json(out)
    runs = dict(doc.get("runs", {}))
    runs[label] = dict(entry, machine=B.machine())
    B.write_json(out, {
        "description": ("streamer-benchmark (Bagheri et al. 2018) cost against simulated time: "
                        "per chunk the live particle count, wall time per step and the "
                        "benchmark diagnostics (scripts/streamer_run.py; scripts/streamer_gpu.sh "
                        "on an accelerator). Wall times are those of the machine in each entry's "
                        "record (the 2-core machine is shared with other jobs)."),
        "runs": runs,
    }, with_machine=False)
    print(f"[{label}] {stopped}: {rows[-1]['t_s'] * 1e9:.3f} ns in {wall:.1f} s wall -> {out}")
    return entry


if __name__ == "__main__":
    main()
