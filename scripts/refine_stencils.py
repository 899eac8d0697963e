"""Density error of the split stencils (jaxspark.refine.STENCILS) -> docs/benchmarks/refine.json.

    python scripts/refine_stencils.py [--quick]

1. Single particle (Feldman & Bonet 2007; Vacondio et al. 2013): the normalised L2 error
   e = ||W(x, h) - sum_j lambda_j W(x - eps h u_j, alpha h)|| / ||W(x, h)|| on a grid, cubic
   kernel, for a table of (eps, alpha) with the least-squares centre weight lambda_c (kept in
   [0.5/k, 2/k] so that every daughter carries a share of the parent's counts).
2. Lattice and disordered cloud: the SPH density n(x) = sum_j c_j W(|x - x_j|, h_j) of a square
   (cubic) lattice with h = 1.3 spacing, and of the same lattice jittered by +-0.3 spacing, before
   and after splitting every particle with the package's split; the relative change at the
   original particle positions, away from the edges (max and rms); in axisym (hex7) the
   package's ring-averaged SPH sum at the parents' slots on an (r, z) lattice of rings.
Independent numpy kernel (not the package's); only the split itself is the package's.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

SIGMA = {1: 2 / 3, 2: 10 / (7 * np.pi), 3: 1 / np.pi}


def w_cubic(r, h, d):
    q = r / h
    f = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.clip(2 - q, 0, None) ** 3)
    return SIGMA[d] / h**d * f


def single_error(offsets, eps, alpha, d, grid, lam_c=None):
    k = len(offsets)
    W0 = w_cubic(np.linalg.norm(grid, axis=1), 1.0, d)
    Wc = w_cubic(np.linalg.norm(grid - eps * offsets[0], axis=1), alpha, d)
    Wo = sum(w_cubic(np.linalg.norm(grid - eps * offsets[j], axis=1), alpha, d)
             for j in range(1, k)) / (k - 1)
    a, b = Wc - Wo, W0 - Wo
    if lam_c is None:
        lam_c = float(np.clip(np.sum(a * b) / np.sum(a * a), 0.5 / k, 2.0 / k))
    r = b - lam_c * a
    return float(np.sqrt(np.sum(r * r) / np.sum(W0 * W0))), lam_c


def grid(d, n):
    x = np.linspace(-3, 3, n)
    return np.stack(np.meshgrid(*[x] * d, indexing="ij"), -1).reshape(-1, d)


def density_at(probes, pos, counts, h, d, chunk=2000):
    out = np.empty(len(probes))
    for s in range(0, len(probes), chunk):
        r = np.linalg.norm(probes[s:s + chunk, None, :] - pos[None], axis=-1)
        out[s:s + chunk] = np.sum(counts[None] * w_cubic(r, h[None], d), axis=1)
    return out


def lattice_error(stencil, d, n_side, jitter, seed=0):
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxspark import capacity, refine
    from jaxspark.state import make_state

    geometry = {1: "1d", 2: "2d", 3: "3d"}[d]
    rng = np.random.default_rng(seed)
    ax = np.arange(n_side, dtype=float)
    pos = np.stack(np.meshgrid(*[ax] * d, indexing="ij"), -1).reshape(-1, d)
    pos = pos + rng.uniform(-jitter, jitter, pos.shape)
    counts = np.ones(len(pos))
    st = make_state(pos, counts, geometry=geometry, h=1.3)
    st = capacity.grow(st, float(stencil.k) + 0.01)
    new, over = refine.split(st, st.alive, geometry=geometry, stencil=stencil)
    assert not bool(over)
    alive = np.asarray(new.alive)
    inner = np.all((pos > 4 * 1.3) & (pos < n_side - 1 - 4 * 1.3), axis=1)
    probes = pos[inner]
    n0 = density_at(probes, pos, counts, np.full(len(pos), 1.3), d)
    n1 = density_at(probes, np.asarray(new.positions)[alive], np.asarray(new.counts)[alive],
                    np.asarray(new.h)[alive], d)
    rel = np.abs(n1 - n0) / n0
    return {"max": float(rel.max()), "rms": float(np.sqrt(np.mean(rel**2))),
            "n_probes": int(len(probes))}


def axisym_error(stencil, jitter=0.0, seed=0):
    """Rings on an (r, z) lattice (r from 6.5 spacings, counts 2 pi r): the package's SPH sum
    sum_j c_j W_ring(x_k, x_j; h_kj) at the parents' slots (the centre daughters) before and
    after splitting every ring."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jaxspark import capacity, refine, sph
    from jaxspark.neighbors import neighbor_pairs
    from jaxspark.state import make_state

    rng = np.random.default_rng(seed)
    R, Z = np.meshgrid(np.arange(6, 22) + 0.5, np.arange(16.0), indexing="ij")
    pos = np.stack([R.ravel(), Z.ravel()], 1)
    pos = pos + rng.uniform(-jitter, jitter, pos.shape)
    st = capacity.grow(make_state(pos, 2 * np.pi * pos[:, 0], geometry="axisym", h=1.3), 7.01)
    new, _ = refine.split(st, st.alive, geometry="axisym", stencil=stencil)

    def dens(s):
        nb = neighbor_pairs(s.positions, 2 * 1.3 * 1.01, geometry="axisym", mask=s.alive,
                            capacity_multiplier=1.5)
        return np.asarray(sph.interpolate(s.counts, s.positions, s.h, jnp.ones(s.n_particles),
                                          nb.idx, geometry="axisym", mask=s.alive))

    inner = np.nonzero(np.all((pos > [6 + 5.2, 5.2]) & (pos < [22 - 5.2, 15 - 5.2]), axis=1))[0]
    rel = np.abs(dens(new)[inner] - dens(st)[inner]) / dens(st)[inner]
    return {"max": float(rel.max()), "rms": float(np.sqrt(np.mean(rel**2))),
            "n_probes": int(len(inner))}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    from jaxspark import refine

    out = {"kernel": "cubic", "h_over_spacing": 1.3, "jitter": 0.3, "stencils": {}}
    dims = {"line3": 1, "hex7": 2, "cube9": 3}
    npts = {1: 2001, 2: 161, 3: 41 if not args.quick else 25}
    sides = {1: 60, 2: 24, 3: 16 if not args.quick else 13}
    for name, d in dims.items():
        st = refine.STENCILS[name]
        offs = np.asarray(st.offsets)
        g = grid(d, npts[d])
        table = []
        for eps in np.arange(0.3, 0.601, 0.05 if not args.quick else 0.1):
            for alpha in np.arange(0.7, 1.001, 0.05 if not args.quick else 0.1):
                e, lam = single_error(offs, eps, alpha, d, g)
                table.append({"eps": round(float(eps), 3), "alpha": round(float(alpha), 3),
                              "lambda_centre": lam, "l2_error": e})
        best = min(table, key=lambda r: r["l2_error"])
        chosen_err, _ = single_error(offs, st.eps, st.alpha, d, g, lam_c=st.weights[0])
        entry = {"dim": d, "k": st.k, "eps": st.eps, "alpha": st.alpha,
                 "lambda_centre": st.weights[0], "single_particle_l2_error": chosen_err,
                 "best_of_table": best, "table": table,
                 "lattice": lattice_error(st, d, sides[d], 0.0),
                 "cloud": lattice_error(st, d, sides[d], 0.3)}
        if name == "hex7":
            entry["axisym_lattice"] = axisym_error(st)
            entry["axisym_cloud"] = axisym_error(st, 0.3)
            # the alternative: the table's constrained optimum
            alt = refine._make("hex7", list(offs[1:]), best["lambda_centre"], best["eps"],
                               best["alpha"], 2)
            entry["alternative_best_of_table"] = {
                "lattice": lattice_error(alt, d, sides[d], 0.0),
                "cloud": lattice_error(alt, d, sides[d], 0.3),
                "axisym_lattice": axisym_error(alt)}
        out["stencils"][name] = entry
        print(name, {k: entry[k] for k in ("eps", "alpha", "lambda_centre",
                                           "single_particle_l2_error", "lattice", "cloud")},
              "best", best, entry.get("alternative_best_of_table", ""), flush=True)
    out["documented_bound"] = refine.SPLIT_DENSITY_ERROR
    path = os.path.join(ROOT, "docs", "benchmarks", "refine.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
