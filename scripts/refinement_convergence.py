"""Gaussian drift-diffusion with and without refinement: error against particle number.

    python scripts/refinement_convergence.py [--quick] [--series NAME ...]
    -> docs/figures/refinement.png, docs/benchmarks/refinement_convergence.json
    (--series: run only those series and replace their rows in the existing JSON;
    --plot-only: redraw the figure from the JSON)

Scene gaussian-drift (2d, Morrow-Lowke 50 kV/cm mu and D, adaptive h). Uniform runs at several
lattice sizes; refined runs start from the coarse lattices with a Region where h -> h0 / 2
(particles split once; h_max = 1.5 h0): "centre": the central +-1.5 sigma0 (fixed in space:
the cloud drifts out of it); "path": |x| < 4.5 sigma0, -14.5 sigma0 < z < 4.5 sigma0, the
cloud's path over the run (the 2 final sigmas where the error is measured stay inside). Error:
the SPH density of counts at the particles within 2 sigma of the centroid against the analytic
Gaussian n(x, t) = N / (2 pi s^2) exp(-|x - c|^2 / (2 s^2)), s^2 = sigma0^2 + 2 D t, relative
rms, with the count-weighted SPH sum sum_j c_j W(|x_k - x_j|, h_j) ("density_error", plotted) and
with the step's own density of the run's Solver.density ("..._step_estimate"); x axis: live
particles at the end. Each series with Solver.density "particle" (V_k = 1 / N_k) and
"count_weighted" (V_k = |c_k| / sum_j |c_j| W_kj), uniform and refined. Stencils: hex7
(default, Vacondio et al. 2013) and square4 (even: daughters on the half-spacing lattice).
Starts: the coarse lattice split by the run's first pass (its daughters carry their parent's
coarse sample of the Gaussian), or "start sampled fine" (:func:`resampled_start`: the same
split, each daughter's count from the Gaussian at its own place, as a uniformly fine lattice
samples it). The figure shows :data:`PLOTTED`; the JSON keeps every series run.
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


def resampled_start(sc, ref, s0, sigma0):
    """The initial state split once where ``ref``'s Region asks (the package's split), then each
    daughter's count set from the initial Gaussian at its own place, c_j = lambda_j c_p
    n0(x_j) / n0(x_p) (its share of the parent's cell times the density there), rescaled to the
    lattice's total: the start a uniformly fine run gets, on the refined particles."""
    import numpy as np

    from jaxspark import capacity, refine

    k = refine.stencil_for(sc.geometry, ref.stencil, sc.solver.h_eta).k
    st = refine.track_lineage(capacity.grow(s0, float(k) + 0.01))
    loc = refine.Local(st.positions, None, None, None, None)
    h_t = np.asarray(refine.target_h(ref, loc))
    mask = np.asarray(st.h) > ref.split_above * h_t
    st, over = refine.split(st, mask, geometry=sc.geometry,
                            stencil=refine.stencil_for(sc.geometry, ref.stencil, sc.solver.h_eta),
                            domain=sc.domain)
    assert not bool(over)
    a = np.asarray(st.alive)
    lin = np.asarray(st.lineage)
    x = np.asarray(st.positions)
    par = np.where(lin[:, 1] >= 0, lin[:, 1], np.arange(len(a)))
    xp = np.asarray(s0.positions)[np.clip(par, 0, s0.n_particles - 1)]
    n0 = lambda y: np.exp(-np.sum(y**2, axis=1) / (2 * sigma0**2))  # noqa: E731 (centre 0)
    c = np.asarray(st.counts) * n0(x) / n0(xp)
    c = np.where(a, c, 0.0)
    total = float(np.sum(np.asarray(s0.counts)[np.asarray(s0.alive)]))
    c = c * total / c[a].sum()
    import jax.numpy as jnp

    return st._replace(counts=jnp.asarray(c), lineage=None)


def run_one(n_per_axis, refined, t_frac, density=None, region_sigmas=1.5, region=None,
            stencil=None, resample=False):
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
        lo, hi = ((-w, -w), (w, w)) if region is None else (
            tuple(v * sigma0 for v in region[0]), tuple(v * sigma0 for v in region[1]))
        ref = refine.Refinement(criteria=(refine.Region(lo, hi, 0.5 * h0),),
                                h_min=0.1 * h0, h_max=1.5 * h0, every=10, stencil=stencil)
        sc = dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, refinement=ref))
    start = resampled_start(sc, ref, s0, sigma0) if (refined and resample) else None
    t = time.perf_counter()
    res = jaxspark.simulate(sc, t_end=t_end, state=start)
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
            "region_sigmas": (region_sigmas if region is None else region) if refined else None,
            "stencil": (stencil or refine.DEFAULT_STENCIL[sc.geometry]) if refined else None,
            "start": ("resampled on the refined particles" if resample else "split coarse lattice")
            if refined else "lattice",
            "n_alive": int(alive.sum()),
            "n_slots": int(len(alive)), "density_error": err,
            "density_error_step_estimate": err_step, "steps": int(res.n_steps),
            "wall_s": wall}


PATH_REGION = ((-4.5, -14.5), (4.5, 4.5))   # in sigma0

#: (name, refined, Solver.density, region (None: centre), stencil (None: default), resample the
#: start on the refined particles, label, marker)
SERIES = (("uniform", False, "particle", None, None, False, "uniform lattice", "o-"),
          ("uniform_cw", False, "count_weighted", None, None, False,
           "uniform, count-weighted V", "o--"),
          ("centre", True, "particle", None, None, False, "refined centre (hex7)", "s-"),
          ("centre_cw", True, "count_weighted", None, None, False,
           "refined centre (hex7), count-weighted V", "s--"),
          ("path", True, "particle", PATH_REGION, None, False, "refined path (hex7)", "D-"),
          ("path_cw", True, "count_weighted", PATH_REGION, None, False,
           "refined path (hex7), count-weighted V", "D--"),
          ("path_even", True, "particle", PATH_REGION, "square4", False,
           "refined path (square4)", "^:"),
          ("path_even_start", True, "particle", PATH_REGION, "square4", True,
           "refined path (square4), start sampled fine", "^-"),
          ("path_start", True, "particle", PATH_REGION, None, True,
           "refined path (hex7), start sampled fine", "D:"))


#: the series the figure shows (the JSON keeps every series run)
PLOTTED = ("uniform", "path", "path_even", "path_start", "path_even_start")


def _series_of(row):
    if "series" in row:
        return row["series"]
    base = "centre" if row["refined"] else "uniform"
    return base + ("_cw" if row.get("density") == "count_weighted" else "")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--series", nargs="*", choices=[s[0] for s in SERIES])
    ap.add_argument("--sizes", nargs="*", type=int, help="lattice sizes of the series run")
    ap.add_argument("--plot-only", action="store_true", help="redraw the figure from the JSON")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    t_frac = 1.0
    uniform = (9, 13, 19) if args.quick else (9, 13, 19, 27)
    coarse = (9, 13) if args.quick else (9, 13, 19)
    path_json = os.path.join(ROOT, "docs", "benchmarks", "refinement_convergence.json")
    wanted = set(args.series) if args.series else {s[0] for s in SERIES}
    if args.plot_only:
        args.series, wanted = ["none"], set()
    rows = []
    if args.series and os.path.exists(path_json):
        with open(path_json) as f:
            rows = [dict(r, series=_series_of(r)) for r in json.load(f)["runs"]
                    if _series_of(r) not in wanted]
    for name, refined, density, region, stencil, resample, _, _ in SERIES:
        if name not in wanted:
            continue
        sizes = coarse if refined else uniform
        if density == "count_weighted" and not refined:
            sizes = sizes[:3]
        if name.startswith("path"):
            sizes = sizes[:2]
        if args.sizes:
            sizes = args.sizes
        for n in sizes:
            rows.append(dict(run_one(n, refined, t_frac, density=density, region=region,
                                     stencil=stencil, resample=resample),
                             series=name))
            print(rows[-1], flush=True)
    out = {"scene": "gaussian-drift (2d)", "t_end_fraction_of_default": t_frac, "runs": rows,
           "note": "CPU on a shared 2-core machine; wall_s includes compilation. density: "
                   "Solver.density of the run (the volumes its diffusion uses)"}
    with open(path_json, "w") as f:
        json.dump(out, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, key, what in ((axes[0], "density_error", "sum_j c_j W(x_k - x_j, h_j)"),
                          (axes[1], "density_error_step_estimate", "the step's own density")):
        for name, _, _, _, _, _, lab, mk in SERIES:
            if name not in PLOTTED:
                continue
            r = sorted((x for x in rows if x["series"] == name), key=lambda x: x["n_alive"])
            if r:
                ax.loglog([x["n_alive"] for x in r], [x[key] for x in r], mk, label=lab)
        ax.set_xlabel("live particles at t_end")
        ax.set_title(f"rms error / peak of {what}", fontsize=9)
    axes[0].set_ylabel("Gaussian drift-diffusion (2d), |x - c| < 2 s")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    path = os.path.join(ROOT, "docs", "figures", "refinement.png")
    fig.savefig(path, dpi=120)
    print("wrote", path)


if __name__ == "__main__":
    main()
