"""Multi-species leader tip (e, M+, M-; Morrow-Lowke chemistry with space charge, "kernel_local"
products) against the net-charge model, to t_end = 125 ns (issue 19).

For each n: total power (W, the last observation), centre power density (W/cm^3, the 1 cm ball
about the tip, jaxspark.diagnostics.centre_power_density of p_k = Q_k E_k . v_k), max particle
speed (cm/s), steps, spawned particles, the binding limiters, wall time (a shared 2-core
machine: noisy) and whether the run reached t_end. Writes docs/benchmarks/leader_tip_multi.json.

    python scripts/leader_tip_multi.py [--n 200] [--zone-electrons 0] [--t-end 1.25e-7]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxspark  # noqa: E402
from jaxspark import diagnostics as dg  # noqa: E402
from jaxspark.run import iterate  # noqa: E402
from jaxspark.scene import LIMITERS  # noqa: E402
from jaxspark.step import make_step, particle_charges  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JSON = os.path.join(ROOT, "docs", "benchmarks", "leader_tip_multi.json")
DT_COLLAPSE = 1e-14  # s: a run whose step falls below this has run away (stopped, recorded)


def run(model, n, t_end, zone_electrons):
    kw = {"zone_electrons": zone_electrons} if model == "multi" else {}
    scene = jaxspark.scenes.get("leader-tip", model=model, n=n, **kw)
    t0 = time.perf_counter()
    limiters = np.zeros(len(LIMITERS), int)
    power = []
    spawned = None
    last = None
    try:
        for ch in iterate(scene, t_end=t_end):
            last = ch
            o = ch.observables
            power.extend(np.asarray(o["power"]).tolist())
            limiters += np.asarray(o["limiter_counts"]).sum(axis=0).astype(int)
            spawned = np.asarray(o["spawned"])[-1].tolist()
            if len(o["dt"]) and float(np.min(o["dt"])) < DT_COLLAPSE:
                raise RuntimeError(f"time step collapsed below {DT_COLLAPSE:g} s at t = "
                                   f"{float(ch.state.time):.4g} s (runaway)")
        error = None
    except (FloatingPointError, RuntimeError) as exc:
        error = str(exc)
    wall = time.perf_counter() - t0
    st = last.state
    stepper = make_step(scene)
    params = scene.default_params()
    env = stepper.environment(st, params, stepper.neighbors(st))
    q = particle_charges(scene, st)
    p = q * np.sum(np.asarray(env.E) * np.asarray(st.velocities), axis=1)
    cpd = float(dg.centre_power_density(st.positions, p, st.h, mask=st.alive)) * 1e-6
    speed = np.linalg.norm(np.asarray(st.velocities), axis=1)[np.asarray(st.alive)]
    return {"model": model, "n": n, "zone_electrons": zone_electrons if model == "multi" else None,
            "t_reached": float(st.time), "t_end": t_end, "steps": int(st.step),
            "total_power_W": power[-1], "max_power_W": max(power),
            "centre_power_density_W_cm3": cpd, "max_speed_cm_s": float(speed.max()) * 100.0,
            "spawned": spawned, "limiters": {k: int(v) for k, v in zip(LIMITERS, limiters) if v},
            "wall_s": wall, "error": error}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="*", default=[200])
    ap.add_argument("--zone-electrons", type=int, nargs="*", default=[0])
    ap.add_argument("--t-end", type=float, default=1.25e-7)
    a = ap.parse_args()
    out = {"machine": "vm (2 cpus, shared with 4 other jobs; timings noisy)", "runs": []}
    if os.path.exists(JSON):
        out = json.load(open(JSON))
    for n in a.n:
        r = run("net", n, a.t_end, 0)
        print(r, flush=True)
        out["runs"].append(r)
        for ze in a.zone_electrons:
            r = run("multi", n, a.t_end, ze)
            print(r, flush=True)
            out["runs"].append(r)
            with open(JSON, "w") as f:
                json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
