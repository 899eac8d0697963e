"""Benchmark of the particle-mesh field (jaxspark.field.mesh) -> docs/benchmarks/mesh.json.

Axisymmetric box (Dirichlet planes in z, Neumann wall at R), N particles in a streamer-like
column, cubic kernel with h = h_over_spacing x the larger mesh spacing. Measures, jit-compiled
(compile time recorded separately), median of --repeats runs after a warm-up:
- deposit (stencil + scatter), solve (DST + tridiagonal), interpolate (stencil + gradient +
  gather), and the whole electric_field pipeline (one stencil shared by deposit and gather);
- the gradient of a scalar of the field w.r.t. positions and charges, and its ratio to forward.
float32 and float64; wall (median) and process CPU time (median; steadier on a loaded machine).
--before FILE: also time an earlier jaxspark/field/mesh.py (loaded as a module), interleaved with
the current one in the same process (rows "before"), with the largest difference of the fields.
--crossover: the mesh against the free-space direct and tree sums (``crossover`` section and
docs/figures/mesh_crossover.png): no open-boundary mesh exists, so the mesh runs in a grounded,
Neumann-walled box 8x the cloud's size around a neutral cloud, and every method's error is
taken against the direct ring sum (free space; it includes the walls' images for the mesh).
--crossover-open N ...: free space in 3d (``crossover_open_3d`` section and
docs/figures/mesh_crossover.png): particles uniform in a cube, the all-open mesh (zero-padded
FFT) at spacing h / ratio (--crossover-open-ratios) against the direct and tree sums, errors
against the direct kernel sum at 300 sampled particles. --only-crossover: run only the
requested crossover sections and keep the rest of --out.
Timings on a shared 2-core machine are noisy: the load average is recorded.
Run: python scripts/bench_mesh.py [--n 100000] [--mesh 512 512] [--repeats 5] [--dtypes float32 float64]
     python scripts/bench_mesh.py --only-crossover --crossover-open 1000 10000 30000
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
    import jax

    cpu = []
    for _ in range(repeats):
        c0 = time.process_time()
        jax.block_until_ready(fn())
        cpu.append(time.process_time() - c0)
    return {"median_s": t.median_s, "min_s": t.min_s, "first_call_s": t.first_call_s,
            "compile_s": t.compile_s, "repeats": t.repeats, "runs_s": list(t.times_s),
            "cpu_median_s": float(np.median(cpu))}


def _load(path):
    """An earlier jaxspark/field/mesh.py as a module (its relative imports resolve in jaxspark.field)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("jaxspark.field._mesh_before", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def run(n, mesh, repeats, dtype_name, h_over, fm=None):
    import jax
    import jax.numpy as jnp

    from jaxspark.field import Boundary

    if fm is None:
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

    def interp(p, ph):  # the pipeline's interpolation: stencil, -grad phi, gathers of E0, E1
        flat, w, wr, _, e0s, e1s, _, _ = fm.stencil_weights(p, layout, widths, hh, kname, False)
        e0, e1 = fm._gradient(ph, layout)
        return jnp.stack([fm.gather_weighted(e0.reshape(-1), flat, wr, e0s),
                          fm.gather_weighted(e1.reshape(-1), flat, w, e1s)], 1)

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
    out["grad_over_forward_cpu"] = out["grad"]["cpu_median_s"] / out["field"]["cpu_median_s"]
    # the public entry point, for the record (validation + dispatch overhead included)
    out["public_electric_field"] = _time(lambda: fm.electric_field(pos_j, q_j, **kw), repeats)
    out["_field_values"] = np.asarray(full(pos_j, q_j))
    return out


def crossover(ns, meshes, dtype_name="float64"):
    """Error against the free-space direct ring sum and time of direct, tree and mesh (see the
    module docstring), per N."""
    import jax
    import jax.numpy as jnp

    import jaxspark.field as jf
    from jaxspark.field import Boundary

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    rows = []
    size = 2e-3
    for n in ns:
        rng = np.random.default_rng(1)
        pos = np.stack([np.abs(rng.normal(0, 0.5 * size, n)), rng.normal(0.0, 0.5 * size, n)], 1)
        pos[:, 0] = np.minimum(pos[:, 0], 2 * size)
        pos[:, 1] = np.clip(pos[:, 1], -2 * size, 2 * size)
        q = rng.normal(0, 1e-15, n)
        q -= q.mean()
        h = 0.25 * size  # the same h for every method; the coarsest crossover mesh has spacing = h
        P, Q = jnp.asarray(pos, dtype), jnp.asarray(q, dtype)
        row = {"n_particles": n, "h_m": h, "cloud_sd_m": 0.5 * size}
        ref = None
        for method in ("direct", "tree"):
            fn = jax.jit(lambda p, c, m=method: jf.electric_field(p, c, geometry="axisym", kernel="cubic", h=h, method=m))
            t = _time(lambda: fn(P, Q), 3)
            E = np.asarray(fn(P, Q))
            if ref is None:
                ref = E
            row[method] = {"time": t, "rel_error_rms": float(np.sqrt(np.mean(np.sum((E - ref) ** 2, 1))
                                                                  / np.mean(np.sum(ref**2, 1))))}
        side = 16 * size  # walls 16 cloud sizes away; spacing side / m0 (r), 2 side / (2 m0) (z)
        b = Boundary("axisym", ((0.0, side), (-side, side)), {"r_max": "neumann", "z_min": 0.0, "z_max": 0.0})
        row["mesh"] = []
        for m0 in meshes:
            mesh = (m0, 2 * m0)
            hm = max(h, max(b.spacing(mesh)))
            fn = jax.jit(lambda p, c, mesh=mesh, hm=hm: jf.electric_field(p, c, geometry="axisym", kernel="cubic", h=hm,
                                                                           method="mesh", boundary=b, mesh=mesh, h_max=hm))
            t = _time(lambda: fn(P, Q), 3)
            E = np.asarray(fn(P, Q))
            row["mesh"].append({"mesh": list(mesh), "h_used_m": hm, "time": t,
                                "rel_error_rms": float(np.sqrt(np.mean(np.sum((E - ref) ** 2, 1)) / np.mean(np.sum(ref**2, 1))))})
        rows.append(row)
        print(f"crossover N={n}: direct {row['direct']['time']['median_s']:.3f} s, tree {row['tree']['time']['median_s']:.3f} s "
              f"(err {row['tree']['rel_error_rms']:.1e}), mesh " + ", ".join(
                  f"{r['mesh'][0]}: {r['time']['median_s']:.3f} s err {r['rel_error_rms']:.1e}" for r in row["mesh"]), flush=True)
    return rows


OPEN_SIDES = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")


def crossover_open3d(ns, ratios, thetas=(0.5, 1.0), n_ref=300, direct_max=20_000, dtype_name="float64"):
    """Free space in 3d, every method at its own accuracy: particles uniform in a cube of side S
    (an SPH-filled region, h = 1.3 (S^3 / N)^(1/3), neutral random charges). Reference: the direct
    kernel sum (field_at) at n_ref sampled particles from all N. Methods: direct (N <= direct_max),
    tree (theta in thetas), the all-open mesh (zero-padded FFT, Hockney-Eastwood) with spacing
    h / ratio, the field at the particles by multilinear interpolation (single smoothing, as the
    direct sum; the kernel-weighted interpolation smooths twice and differs at 30 % from it)."""
    import jax
    import jax.numpy as jnp

    import jaxspark.field as jf
    from jaxspark.field import Boundary

    dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
    side = 1e-3
    rows = []
    for n in ns:
        rng = np.random.default_rng(1)
        pos = rng.uniform(-side / 2, side / 2, (n, 3))
        q = rng.normal(0, 1e-15, n)
        q -= q.mean()
        h = 1.3 * (side**3 / n) ** (1 / 3)
        sample = rng.choice(n, min(n_ref, n), replace=False)
        P, Q = jnp.asarray(pos, dtype), jnp.asarray(q, dtype)
        ref = np.asarray(jax.jit(lambda t, p, c: jf.field_at(t, p, c, geometry="3d", kernel="cubic", h=h))(
            P[sample], P, Q))

        def err(e):
            e = np.asarray(e)[sample]
            return float(np.sqrt(np.mean(np.sum((e - ref) ** 2, 1)) / np.mean(np.sum(ref**2, 1))))

        row = {"n_particles": n, "h_m": h, "cube_side_m": side, "methods": []}
        cands = ([("direct", {})] if n <= direct_max else []) + [("tree", {"theta": t}) for t in thetas]
        for name, kw in cands:
            fn = jax.jit(lambda p, c, kw=kw, name=name: jf.electric_field(p, c, geometry="3d", kernel="cubic", h=h,
                                                                        method=name, **kw))
            t = _time(lambda: fn(P, Q), 3)
            row["methods"].append({"method": name, **kw, "time": t, "rel_error_rms": err(fn(P, Q))})
        for ratio in ratios:
            d = h / ratio
            m = int(np.ceil((side + 4 * h) / d)) + 2
            half = 0.5 * m * d
            b = Boundary("3d", ((-half, half),) * 3, {s_: "open" for s_ in OPEN_SIDES})
            fn = jax.jit(lambda p, c, b=b, m=m: jf.field_at(p, p, c, method="mesh", boundary=b, mesh=(m, m, m),
                                                            kernel="cubic", h=h))
            t = _time(lambda: fn(P, Q), 3)
            row["methods"].append({"method": "mesh", "h_over_spacing": ratio, "mesh": [m] * 3, "time": t,
                                   "rel_error_rms": err(fn(P, Q))})
        rows.append(row)
        print(f"open 3d N={n}: " + ", ".join(
            f"{r['method']}{'' if 'theta' not in r else ' th=%g' % r['theta']}"
            f"{'' if 'h_over_spacing' not in r else ' h/d=%g' % r['h_over_spacing']}: "
            f"{r['time']['median_s']:.3f} s err {r['rel_error_rms']:.1e}" for r in row["methods"]), flush=True)
    return rows


def _figure_open(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9.5, 3.8))
    ns = [r["n_particles"] for r in rows]
    keys = []
    for r in rows:
        for m in r["methods"]:
            k = (m["method"], m.get("theta"), m.get("h_over_spacing"))
            if k not in keys:
                keys.append(k)
    marks = {"direct": "o-", "tree": "s-", "mesh": "^-"}
    for ik, k in enumerate(keys):
        xs, ts, es = [], [], []
        for n, r in zip(ns, rows):
            for m in r["methods"]:
                if (m["method"], m.get("theta"), m.get("h_over_spacing")) == k:
                    xs.append(n)
                    ts.append(m["time"]["median_s"])
                    es.append(max(m["rel_error_rms"], 1e-17))
        lab = k[0] + ("" if k[1] is None else f" theta={k[1]:g}") + ("" if k[2] is None else f" h/d={k[2]:g}")
        ax[0].loglog(xs, ts, marks[k[0]], color=f"C{ik}", label=lab)
        if k[0] != "direct":
            ax[1].loglog(xs, es, marks[k[0]], color=f"C{ik}", label=lab)
    ax[0].set(xlabel="N particles (3d, free space)", ylabel="field time (s, median, shared 2 cores)")
    ax[1].set(xlabel="N particles (3d, free space)", ylabel="rms relative error vs direct kernel sum")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    ns = [r["n_particles"] for r in rows]
    ax[0].loglog(ns, [r["direct"]["time"]["median_s"] for r in rows], "o-", label="direct")
    ax[0].loglog(ns, [r["tree"]["time"]["median_s"] for r in rows], "s-", label="tree")
    for k in range(len(rows[0]["mesh"])):
        lab = "mesh %dx%d" % tuple(rows[0]["mesh"][k]["mesh"])
        ax[0].loglog(ns, [r["mesh"][k]["time"]["median_s"] for r in rows], "^-", label=lab)
        ax[1].loglog(ns, [r["mesh"][k]["rel_error_rms"] for r in rows], "^-", label=lab)
    ax[1].loglog(ns, [max(r["tree"]["rel_error_rms"], 1e-17) for r in rows], "s-", label="tree")
    ax[0].set(xlabel="N rings", ylabel="field time (s, median, shared 2 cores)")
    ax[1].set(xlabel="N rings", ylabel="rms relative error vs direct")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--mesh", type=int, nargs=2, default=(512, 512))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--h-over-spacing", type=float, default=1.0)
    ap.add_argument("--dtypes", nargs="+", default=["float32"])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--before", type=Path, default=None)
    ap.add_argument("--crossover", type=int, nargs="*", default=None, help="N values (default none)")
    ap.add_argument("--crossover-meshes", type=int, nargs="+", default=[64, 128])  # spacing h, h / 2
    ap.add_argument("--crossover-open", type=int, nargs="*", default=None,
                    help="N values of the free-space 3d crossover (open mesh vs direct / tree)")
    ap.add_argument("--crossover-open-ratios", type=float, nargs="+", default=[1.0, 2.0])
    ap.add_argument("--only-crossover", action="store_true",
                    help="run only the crossover section(s), keeping the rest of --out as it is")
    args = ap.parse_args()
    import jax

    x64 = "float64" in args.dtypes or args.only_crossover  # float32-only runs keep 32-bit mode (faster index math)
    jax.config.update("jax_enable_x64", x64)
    machine = _machine()
    if args.only_crossover:
        res = json.loads(args.out.read_text()) if args.out.exists() else {}
        if args.crossover:
            res["crossover"] = {"machine": machine, "rows": crossover(args.crossover, args.crossover_meshes)}
            _figure(res["crossover"]["rows"], ROOT / "docs" / "figures" / "mesh_crossover_axisym_box.png")
        if args.crossover_open:
            old_open = res.get("crossover_open_3d", {}).get("rows", [])
            res["crossover_open_3d"] = {
                "machine": machine, "note":
                "free space, 3d: particles uniform in a cube, h = 1.3 (V/N)^(1/3); errors vs the direct kernel sum at "
                "300 sampled particles; mesh = all-open Hockney-Eastwood mesh, multilinear interpolation at the "
                "particles; float64",
                "rows": crossover_open3d(args.crossover_open, args.crossover_open_ratios)}
            new = {r["n_particles"] for r in res["crossover_open_3d"]["rows"]}
            res["crossover_open_3d"]["rows"] = sorted(  # earlier rows of other N kept (one N per run is fine)
                [r for r in old_open if r["n_particles"] not in new] + res["crossover_open_3d"]["rows"],
                key=lambda r: r["n_particles"])
            res["crossover_open_3d"]["machine"]["load_average_end"] = os.getloadavg()
            _figure_open(res["crossover_open_3d"]["rows"], ROOT / "docs" / "figures" / "mesh_crossover.png")
        _bench.write_json(str(args.out), res)
        return
    rows, before = [], []
    old = _load(args.before) if args.before else None
    for d in args.dtypes:  # interleaved: before, current, per dtype
        if old is not None:
            before.append(run(args.n, args.mesh, args.repeats, d, args.h_over_spacing, fm=old))
        rows.append(run(args.n, args.mesh, args.repeats, d, args.h_over_spacing))
        if old is not None:
            a, b = before[-1].pop("_field_values"), rows[-1]["_field_values"]
            rows[-1]["max_field_difference_vs_before"] = float(np.max(np.abs(a - b)) / np.max(np.abs(a)))
        rows[-1].pop("_field_values")
    res = {"machine": machine, "goal": {"field_s": 0.1, "grad_over_forward": 3.0}, "rows": rows}
    if before:
        res["before"] = {"source": str(args.before), "rows": before}
    if args.crossover:
        res["crossover"] = {"note": "mesh in a grounded / Neumann box 8x the cloud (no open-boundary mesh); "
                                    "errors against the free-space direct ring sum; float64",
                            "rows": crossover(args.crossover, args.crossover_meshes)}
        _figure(res["crossover"]["rows"], ROOT / "docs" / "figures" / "mesh_crossover.png")
    res["machine"]["load_average_end"] = os.getloadavg()
    res["machine"]["jax_enable_x64"] = x64
    _bench.write_json(str(args.out), res)
    for r in before + rows:
        print(("before " if r in before else "") + f"{r['dtype']}: field {r['field']['median_s']:.3f} s (deposit {r['deposit']['median_s']:.3f}, solve "
              f"{r['solve']['median_s']:.3f}, interpolate {r['interpolate']['median_s']:.3f}); grad "
              f"{r['grad']['median_s']:.3f} s = {r['grad_over_forward']:.2f}x")


if __name__ == "__main__":
    main()
