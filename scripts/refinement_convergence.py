"""Gaussian drift-diffusion with and without refinement: error against particle number.

    python scripts/refinement_convergence.py [--quick]
    -> docs/figures/refinement.png, docs/benchmarks/refinement_convergence.json

Scene gaussian-drift (2d, Morrow-Lowke 50 kV/cm mu and D, adaptive h). Uniform runs at several
lattice sizes; refined runs start from the coarse lattices with a Region over the central
+-1.5 sigma (h -> h0 / 2 there, particles split once; merging off: h_max = 1.5 h0). Error:
the SPH density of counts at the particles within 2 sigma of the centroid against the analytic
Gaussian n(x, t) = N / (2 pi s^2) exp(-|x - c|^2 / (2 s^2)), s^2 = sigma0^2 + 2 D t, relative
rms, with the count-weighted SPH sum sum_j c_j W(|x_k - x_j|, h_j) ("density_error", plotted) and
with the step's own estimate counts_k x N_k (model-particle density; "..._step_estimate"); x
axis: live particles at the end. Each series with Solver.density "particle" (V_k = 1 / N_k) and
"count_weighted" (V_k = |c_k| / sum_j |c_j| W_kj), uniform and refined.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def run_one(n_per_axis, refined, t_frac, density=None, region_sigmas=1.5):
    import jax.numpy as jnp
    import numpy as np

    import jaxspark
    from jaxspark import refine
    from jaxspark.step import make_step

    sc0 = jaxspark.scenes.get("gaussian-drift", n_per_axis=n_per_axis)
    t_end = sc0.t_end * t_frac
    sc = dataclasses.replace(sc0, solver=dataclasses.replace(sc0.solver, adapt_h=True,
                                                             density=density))
    s0 = sc.initial_state()
    h0 = float(s0.h[0])
    sigma0 = 5e-6
    if refined:
        w = region_sigmas * sigma0
        ref = refine.Refinement(criteria=(refine.Region((-w, -w), (w, w), 0.5 * h0),),
                                h_min=0.1 * h0, h_max=1.5 * h0, every=10)
        sc = dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, refinement=ref))
    t = time.perf_counter()
    res = jaxspark.simulate(sc, t_end=t_end)
    wall = time.perf_counter() - t
    st = res.state
    stp = make_step(dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, refinement=None)))
    env = stp.environment(st, sc.default_params(), stp.neighbors(st))
    n_sph = np.asarray(env.densities[:, 0])
    alive = np.asarray(st.alive)
    x = np.asarray(st.positions)
    ref_ = sc.analytic(float(st.time))
    c = np.asarray(ref_["centroid"])
    s2 = float(ref_["variance"][0])
    total = float(ref_["total"])
    r2 = np.sum((x - c) ** 2, axis=1)
    n_ref = total / (2 * np.pi * s2) * np.exp(-r2 / (2 * s2))
    m = alive & (r2 < 4 * s2)
    err_step = float(np.sqrt(np.mean((n_sph[m] - n_ref[m]) ** 2)) / n_ref.max())
    # the count-weighted SPH sum n(x_k) = sum_j c_j W(|x_k - x_j|, h_j) (cubic, 2d; numpy)
    c_, h_ = np.asarray(st.counts)[alive], np.asarray(st.h)[alive]
    q = np.linalg.norm(x[m][:, None] - x[alive][None], axis=-1) / h_[None]
    f = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.clip(2 - q, 0, None) ** 3)
    n_sum = np.sum(c_[None] * 10 / (7 * np.pi) / h_[None] ** 2 * f, axis=1)
    err = float(np.sqrt(np.mean((n_sum - n_ref[m]) ** 2)) / n_ref.max())
    return {"n_per_axis": n_per_axis, "refined": refined, "density": sc.solver.density_form,
            "region_sigmas": region_sigmas if refined else None, "n_alive": int(alive.sum()),
            "n_slots": int(len(alive)), "density_error": err,
            "density_error_step_estimate": err_step, "steps": int(res.n_steps),
            "wall_s": wall}


SERIES = (("uniform", False, "particle", "uniform lattice", "o-"),
          ("uniform", False, "count_weighted", "uniform, count-weighted V", "o--"),
          ("refined", True, "particle", "refined centre, particle V", "s-"),
          ("refined", True, "count_weighted", "refined centre, count-weighted V", "s--"))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    t_frac = 1.0
    uniform = (9, 13, 19) if args.quick else (9, 13, 19, 27)
    coarse = (9, 13) if args.quick else (9, 13, 19)
    rows = []
    for _, refined, density, _, _ in SERIES:
        for n in (coarse if refined else uniform):
            if density == "count_weighted" and not refined and n > 19:
                continue
            rows.append(run_one(n, refined, t_frac, density=density))
            print(rows[-1], flush=True)
    out = {"scene": "gaussian-drift (2d)", "t_end_fraction_of_default": t_frac, "runs": rows,
           "note": "CPU on a shared 2-core machine; wall_s includes compilation. density: "
                   "Solver.density of the run (the volumes its diffusion uses)"}
    with open(os.path.join(ROOT, "docs", "benchmarks", "refinement_convergence.json"), "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for _, flag, density, lab, mk in SERIES:
        r = [x for x in rows if x["refined"] == flag and x["density"] == density]
        if r:
            ax.loglog([x["n_alive"] for x in r], [x["density_error"] for x in r], mk, label=lab)
    ax.set_xlabel("live particles at t_end")
    ax.set_ylabel("rms error of sum c W / peak (|x - c| < 2 s)")
    ax.set_title("Gaussian drift-diffusion, 2d")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = os.path.join(ROOT, "docs", "figures", "refinement.png")
    fig.savefig(path, dpi=120)
    print("wrote", path)


if __name__ == "__main__":
    main()
