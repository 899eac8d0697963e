"""Planted-truth calibration on the streamer benchmark (case 1): synthetic L(t) and max n_e(t)
made with the ionisation coefficient scaled by TRUTH (1.15), fitted from 1.0 through
jaxspark.calibrate (L-BFGS, forward-mode derivatives), plus the gradient of the loss and of
L(t) with respect to the multiplier against central finite differences. Writes
docs/benchmarks/streamer_calibration.json. notebooks/07_streamer.py runs the same at a small
size.

    python scripts/streamer_calibration.py                      # default resolution, 3 ns
    python scripts/streamer_calibration.py --quick              # 1 mm lattice, 0.2 ns (smoke)
    python scripts/streamer_calibration.py --steps 250 --overrides '{"spacing": 1e-4, "mesh": 128}'

The multiplier: params["chemistry"]["ionization"] is the log-multiplier of the analytic air
model's ionisation rate alpha(E) mu(E) E, so exp(theta) scales alpha alone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

TRUTH = 1.15
DT = 2e-11  # s, the fixed step of every evaluation
QUICK = dict(spacing=1e-3, levels=1, fine_radius=1.25e-2, mesh=16)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 mm lattice, 10 steps (smoke run)")
    ap.add_argument("--steps", type=int, default=None, help="steps of DT = 20 ps (default 150)")
    ap.add_argument("--overrides", default=None, help="scene overrides, a JSON object")
    ap.add_argument("--max-iter", type=int, default=30)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import _bench as B
    import jaxspark
    from jaxspark import calibrate as cal
    from jaxspark.scenes.streamer_benchmark import MaxElectronDensity, MaxField

    kw = json.loads(args.overrides) if args.overrides else (QUICK if args.quick else {})
    n_steps = args.steps or (10 if args.quick else 150)
    window = n_steps * DT
    scene = jaxspark.scenes.get("streamer-benchmark", **kw)
    extra = {"streamer_length": MaxField("length", "streamer_length", "m"),
             "max_electron_density": MaxElectronDensity()}
    times = DT * np.arange(1, n_steps + 1)
    specs = [dict(observable="streamer_length", time=times, label="L(t)"),
             dict(observable="max_electron_density", time=times, transform="log", label="max n_e(t)")]
    t0 = time.perf_counter()
    data = cal.synthetic_data(scene, specs, {"chemistry.ionization": TRUTH}, t_end=window, dt=DT,
                              extra_observables=extra)
    t_data = time.perf_counter() - t0
    fit = {"alpha": {"targets": "chemistry.ionization", "bounds": (0.5, 2.0)}}
    problem = cal.build_problem(scene, data, fit, t_end=window, dt=DT, extra_observables=extra)
    t1 = time.perf_counter()
    result = cal.calibrate(problem=problem, optimizer="lbfgs", max_iter=args.max_iter, tol=1e-14,
                           progress=True)
    t_fit = time.perf_counter() - t1
    fitted = float(result.multipliers["alpha"])

    def evaluate(theta):
        loss, grad, r, J, _ = problem.vg(np.array([theta]))
        return float(loss), float(np.asarray(grad)[0]), np.asarray(r), np.asarray(J)[:, 0]

    n_L = len(times)
    sig_L = np.asarray(data[0].sigma) * np.ones(n_L)
    checks = []
    for theta, eps in ((0.0, 1e-3), (0.0, 1e-4), (math.log(fitted), 1e-3)):
        l0, g0, r0, J0 = evaluate(theta)
        lp, _, rp, _ = evaluate(theta + eps)
        lm, _, rm, _ = evaluate(theta - eps)
        dL_ad = J0[:n_L] * sig_L
        dL_fd = (rp[:n_L] - rm[:n_L]) / (2 * eps) * sig_L
        g_fd = (lp - lm) / (2 * eps)
        checks.append({
            "multiplier": math.exp(theta), "eps": eps, "loss": l0, "dloss_ad": g0,
            "dloss_fd": g_fd, "dloss_rel_diff": abs(g0 - g_fd) / max(abs(g_fd), 1e-300),
            "dL_max_abs_m": float(np.max(np.abs(dL_ad))),
            "dL_rel_diff": float(np.max(np.abs(dL_ad - dL_fd)) / max(np.max(np.abs(dL_fd)), 1e-300)),
        })
    L_data = np.asarray(data[0].value)
    n_data = np.asarray(data[1].value)
    rec = {
        "description": ("planted-truth fit of the ionisation-coefficient multiplier on the "
                        "streamer benchmark (scripts/streamer_calibration.py): synthetic L(t) and "
                        "max n_e(t) at alpha x 1.15, fitted from 1.0 (L-BFGS, forward mode), and "
                        "the loss / L(t) gradients against central differences"),
        "quick": bool(args.quick), "overrides": kw,
        "particles": int(scene.initial_state().positions.shape[0]),
        "window_s": window, "steps": n_steps, "dt_s": DT, "truth": TRUTH, "fitted": fitted,
        "relative_error": fitted / TRUTH - 1.0, "status": result.report["status"],
        "message": result.report["message"], "iterations": len(result.trace.history["loss"]),
        "synthetic_s": t_data, "fit_wall_s": t_fit,
        "L_change_over_window_m": float(L_data[-1] - L_data[0]),
        "max_ne_growth_over_window": float(n_data[-1] / n_data[0]),
        "gradient_checks": checks,
    }
    out = args.out or B.bench_path("streamer_calibration.json")
    B.write_json(out, rec)
    print(json.dumps({k: rec[k] for k in ("fitted", "relative_error", "iterations", "fit_wall_s")}))
    for c in checks:
        print(c)
    return rec


if __name__ == "__main__":
    main()
