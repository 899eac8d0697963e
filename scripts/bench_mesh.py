"""Benchmark of the particle-mesh field (jaxspark.field.mesh) -> docs/benchmarks/mesh.json.

Axisymmetric box (Dirichlet planes in z, Neumann wall at R), N particles in a streamer-like
column, cubic kernel with h = h_over_spacing x the larger mesh spacing. Measures, jit-compiled
(compile time recorded separately), median of --repeats runs after a warm-up:
- deposit (stencil + scatter), solve (DST + tridiagonal), interpolate (stencil + gradient +
  gather), and the whole electric_field pipeline (one stencil shared by deposit and gather);
- the gradient of a scalar of the field w.r.t. positions and charges, and its ratio to forward.
float32 and float64. Timings on a shared 2-core machine are noisy: the load average is recorded.
Standalone (scripts/_bench.py was not on main when this was written).
Run: python scripts/bench_mesh.py [--n 100000] [--mesh 512 512] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import _bench

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "benchmarks" / "mesh.json"


def _machine():
    m = _bench.machine()
    m.update(load_average_start=os.getloadavg(), xla_flags=os.environ.get("XLA_FLAGS", ""),
             note="shared machine: other jobs ran beside this one; medians after compile")
    return m


def _time(fn, repeats):
    t = _bench.timed(fn, repeat=repeats)
    return {"median_s": t.median_s, "min_s": t.min_s, "first_call_s": t.first_call_s,
            "compile_s": t.compile_s, "repeats": t.repeats, "runs_s": list(t.times_s)}


def run(n, mesh, repeats, dtype_name, h_over):
    import jax
    import jax.numpy as jnp

    from jaxspark.field import Boundary
    from jaxspark.field import mesh as fm

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    gap, radius = 1e-2, 1e-2
    b = Boundary("axisym", ((0.0, radius), (0.0, gap)), {"r_max": "neumann", "z_min": 0.0, "z_max": 1e4})
    layout = fm.MeshLayout(b, tuple(mesh))
    h = h_over * max(layout.spacing)
    rng = np.random.default_rng(0)
    pos = np.stack([np.abs(rng.normal(0, 0.1 * radius, n)), rng.uniform(0.2 * gap, 0.8 * gap, n)], axis=1)
    pos[:, 0] = np.minimum(pos[:, 0], 0.9 * radius)
    q = rng.normal(0, 1e-15, n)
    pos_j, q_j = jnp.asarray(pos, dtype), jnp.asarray(q, dtype)
    hh = jnp.asarray(h, dtype)
    kw = dict(boundary=b, mesh=tuple(mesh), kernel="cubic", h=h)
    _, kname, widths = fm.check_mesh_args(pos, q, b, tuple(mesh), "cubic", h, None, None)

    dep = jax.jit(lambda p, c: fm.deposit_values(p, c, hh, layout, widths, kname))
    rho = dep(pos_j, q_j)
    solve = jax.jit(lambda r: fm.solve_modes(r / 8.854e-12, 0.0, layout))
    phi = solve(rho)

    def interp(p, ph):  # the pipeline's interpolation: stencil, -grad phi, one gather of (phi, E0, E1)
        flat, w, wr, _, e0s, e1s, _, _ = fm.stencil_weights(p, layout, widths, hh, kname, False)
        e0, e1 = fm._gradient(ph, layout)
        v = jnp.stack([e0.reshape(-1), e1.reshape(-1)], axis=1)[flat]
        return jnp.stack([jnp.sum(wr * e0s * v[..., 0], 1), jnp.sum(w * e1s * v[..., 1], 1)], 1)

    itp = jax.jit(interp)
    full = jax.jit(lambda p, c: fm._pipeline(p, c, hh, p, hh, layout=layout, kernel=kname, widths=widths,
                                             twidths=widths, bilinear=False, same=True)[1])
    v = jnp.asarray(rng.normal(size=(n, 2)), dtype)
    grad = jax.jit(jax.grad(lambda p, c: jnp.sum(full(p, c) * v), argnums=(0, 1)))

    t_compile = {}
    for name, f, args in (("deposit", dep, (pos_j, q_j)), ("solve", solve, (rho,)), ("interpolate", itp, (pos_j, phi)),
                          ("field", full, (pos_j, q_j)), ("grad", grad, (pos_j, q_j))):
        t0 = time.perf_counter()
        jax.jit(f).lower(*args).compile()
        t_compile[name] = time.perf_counter() - t0
    out = {
        "n_particles": n, "mesh": list(mesh), "dtype": dtype_name, "h_over_spacing": h_over,
        "stencil": list(widths), "ring_quadrature_points": fm.RING_QUADRATURE,
        "deposit": _time(lambda: dep(pos_j, q_j), repeats),
        "solve": _time(lambda: solve(rho), repeats),
        "interpolate": _time(lambda: itp(pos_j, phi), repeats),
        "field": _time(lambda: full(pos_j, q_j), repeats),
        "grad": _time(lambda: grad(pos_j, q_j), repeats),
        "compile_s": t_compile,
    }
    out["grad_over_forward"] = out["grad"]["median_s"] / out["field"]["median_s"]
    # the public entry point, for the record (validation + dispatch overhead included)
    out["public_electric_field"] = _time(lambda: fm.electric_field(pos_j, q_j, **kw), repeats)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--mesh", type=int, nargs=2, default=(512, 512))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--h-over-spacing", type=float, default=1.0)
    ap.add_argument("--dtypes", nargs="+", default=["float32"])
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    import jax

    x64 = "float64" in args.dtypes  # float32-only runs keep JAX's default 32-bit mode (faster index math)
    jax.config.update("jax_enable_x64", x64)
    machine = _machine()
    rows = [run(args.n, args.mesh, args.repeats, d, args.h_over_spacing) for d in args.dtypes]
    res = {"machine": machine, "goal": {"field_s": 0.1, "grad_over_forward": 3.0}, "rows": rows}
    res["machine"]["load_average_end"] = os.getloadavg()
    res["machine"]["jax_enable_x64"] = x64
    _bench.write_json(str(args.out), res)
    for r in rows:
        print(f"{r['dtype']}: field {r['field']['median_s']:.3f} s (deposit {r['deposit']['median_s']:.3f}, solve "
              f"{r['solve']['median_s']:.3f}, interpolate {r['interpolate']['median_s']:.3f}); grad "
              f"{r['grad']['median_s']:.3f} s = {r['grad_over_forward']:.2f}x")


if __name__ == "__main__":
    main()
