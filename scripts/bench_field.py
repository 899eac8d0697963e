"""Benchmark of the blocked direct-sum field (jaxspark.field.direct) -> docs/benchmarks/field_direct.json.

Measures, in one run on this machine:
- time per field evaluation (jit-compiled, compile excluded) for N = 1e2 ... 3e4 in 3d and
  axisym (rings), float32 and float64, with the default softening for new scenes (charges
  smeared over the cubic spline, h ~ the mean spacing); plus bare / alpha / Plummer rows at 1e4;
- pair interactions per second, and the fraction of the machine's peak FLOP/s: XLA's own flop
  count per pair (compiled cost_analysis of a one-block sum) x N^2 / time / peak, the peak being a
  large numpy float32 (and float64) matmul timed in the same run;
- float32 accuracy: per-particle relative error |E32 - E64| / |E64| (median, p99, max) at N = 1e4
  (3d) and 3e3 (axisym);
- gradient (w.r.t. positions and charges) at N = 1e4: compiled temporary memory with the per-block
  jax.checkpoint (the default) and without it, peak RSS growth, and time;
- a row-block-size sweep at N = 1e4 (float32, 3d).
Timings on a shared 2-core machine are noisy (other jobs run beside this one): each entry is the
median over repeats (scripts/_bench.py), and the load average is recorded. Run: python scripts/bench_field.py [--quick]
"""

from __future__ import annotations

import os
import resource
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = B.ROOT
OUT = B.bench_path("field_direct.json")


def _peak_flops(dtype, n=2048, reps=5):
    """Peak FLOP/s of a numpy n^3 matmul: the fastest of ``reps`` (a peak, not a typical time)."""
    a = np.random.default_rng(0).standard_normal((n, n)).astype(dtype)
    return 2.0 * n**3 / B.timed(lambda: a @ a, repeat=reps).min_s


def _setup(jax, jnp, geometry, n, dtype, seed=0):
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    x = rng.uniform(0.0, 1.0, (n, d))
    if geometry == "axisym":
        x[:, 0] *= 0.5  # r in [0, 0.5], z in [0, 1]
    q = rng.uniform(-1.0, 1.0, n) * 1e-12 + 0.2e-12  # net-positive mix of both signs
    h = 1.3 * (1.0 / n) ** (1.0 / 3.0)  # ~ mean spacing in a unit volume
    return jnp.asarray(x, dtype), jnp.asarray(q, dtype), h


def _flops_per_pair(jax, jnp, direct, model, d, dtype, length):
    n = 256
    x = jnp.ones((d, n), dtype)
    q = jnp.ones((n,), dtype)
    from jaxspark.field import blocked

    c = blocked._direct_core_jit.lower(
        x, x, q, jnp.asarray(length, dtype), None, None, model=model, kind="field",
        exclude_self=False, block=n, checkpoint=True,
    ).compile()
    ca = c.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan"))) / n**2, float(ca.get("transcendentals", 0.0)) / n**2


def _time_field(jax, fn, budget_s=1.5, max_reps=3):
    """(median s, repeats, compile s) of ``fn()`` (scripts/_bench.timed)."""
    t = B.timed(fn, repeat=max_reps, budget_s=budget_s)
    return t.median_s, t.repeats, t.compile_s


def make_custom_vjp_field(jax, jnp, model, length, block):
    """Prototype for the comparison: 3-D point pairs, field E(x, q) with a hand-written backward
    pair sum (jax.custom_vjp). For L = sum_i Ebar_i . E_i, with g_kj = g(r_kj^2), g' = dg/d(r^2),
    a_kj = Ebar_k . dx_kj, b_kj = Ebar_j . dx_kj (dx_kj = x_k - x_j), row sums over j:
      dL/dq_k = -C sum_j g_kj b_kj
      dL/dx_k = C [Ebar_k sum_j q_j g_kj + 2 sum_j g'_kj (q_j a_kj - q_k b_kj) dx_kj - q_k sum_j g_kj Ebar_j]
    No cotangent for h / softening and no forward mode: why the library keeps jax.checkpoint."""
    from jaxspark.field.pair import coulomb_constant, point_field_factor

    C = coulomb_constant("3d")
    g_of = lambda r2: point_field_factor(model, r2, length)

    def split(a, n):
        nb = -(-n // block)
        return jnp.pad(a, ((0, 0), (0, nb * block - n))).reshape(a.shape[0], nb, block).transpose(1, 0, 2)

    def fwd_sum(x, q):
        n, xt = x.shape[0], x.T

        def body(t):
            dx = [t[c][:, None] - xt[c][None, :] for c in range(3)]
            w = g_of(dx[0] ** 2 + dx[1] ** 2 + dx[2] ** 2) * (C * q)[None, :]
            return jnp.stack([jnp.sum(w * d, 1) for d in dx])

        return jax.lax.map(body, split(xt, n)).transpose(1, 0, 2).reshape(3, -1)[:, :n].T

    @jax.custom_vjp
    def field(x, q):
        return fwd_sum(x, q)

    def f_fwd(x, q):
        return fwd_sum(x, q), (x, q)

    def f_bwd(res, eb):
        x, q = res
        n, xt, et = x.shape[0], x.T, eb.T

        def body(args):
            t, ek, qk = args
            qk = qk[0]
            dx = [t[c][:, None] - xt[c][None, :] for c in range(3)]
            g, gp = jax.jvp(g_of, (dx[0] ** 2 + dx[1] ** 2 + dx[2] ** 2,), (jnp.ones_like(dx[0]),))
            a = sum(ek[c][:, None] * dx[c] for c in range(3))
            b = sum(et[c][None, :] * dx[c] for c in range(3))
            s1 = jnp.sum(g * q[None, :], 1)
            t2 = 2.0 * gp * (q[None, :] * a - qk[:, None] * b)
            dxk = [ek[c] * s1 + jnp.sum(t2 * dx[c], 1) - qk * jnp.sum(g * et[c][None, :], 1) for c in range(3)]
            return jnp.concatenate([jnp.stack(dxk), -jnp.sum(g * b, 1)[None]], 0)

        out = jax.lax.map(body, (split(xt, n), split(et, n), split(q[None], n)))
        out = out.transpose(1, 0, 2).reshape(4, -1)[:, :n] * C
        return out[:3].T, out[3]

    field.defvjp(f_fwd, f_bwd)
    return field


def _split_section(jax, jnp, quick=False, reps=5):
    """Kernel sums split into a capped all-pairs sum + near correction (jaxspark.field.near)
    against the all-pairs kernel sum and bare Coulomb, interleaved in one loop (process CPU
    time, so that other jobs on the shared cores count less): 3d N = 1e4 float32 / float64
    (list from the host k-d tree, or a given neighbour list as the step passes), and axisym
    N = 1000 forward and gradient (h = 1.3 x the (r, z) spacing, and the legacy 3-D h)."""
    import time

    from jaxspark import neighbors
    from jaxspark.field import direct, near
    from jaxspark.field.pair import PairModel

    def run(fns, args):
        for k, f in fns.items():
            jax.block_until_ready(f(*args[k]))
        t = {k: [] for k in fns}
        for _ in range(reps):
            for k, f in fns.items():
                c0 = time.process_time()
                jax.block_until_ready(f(*args[k]))
                t[k].append(time.process_time() - c0)
        return {k: float(np.median(v)) for k, v in t.items()}

    out = []
    cases = [("3d", 2000 if quick else 10000, dt, None) for dt in ("float32", "float64")]
    cases += [("axisym", 1000, "float32", hs) for hs in ("rz_spacing", "legacy_3d")]
    for geometry, n, dtn, hs in cases:
        dt = getattr(jnp, dtn)
        d = 3 if geometry == "3d" else 2
        rng = np.random.default_rng(0)
        x = rng.uniform(0.0, 1.0, (n, d))
        if geometry == "axisym":
            x[:, 0] *= 0.5
        h = 1.3 * (1.0 / n) ** (1.0 / 3.0) if hs != "rz_spacing" else 1.3 * np.sqrt(0.5 / n)
        x = jnp.asarray(x, dt)
        q = jnp.asarray(rng.uniform(-1.0, 1.0, n) * 1e-12, dt)
        m = PairModel(geometry, "kernel", "cubic")
        nb = neighbors.allocate(np.asarray(x, np.float64), 2.0 * h, geometry=geometry, skin=0.0,
                                backend="kdtree")
        cap = near.pair_capacity(x, h, "cubic")
        fns = {"coulomb": lambda x, q, nb: direct.direct_sum(PairModel(geometry, "coulomb"), x, x, q),
               "kernel_all_pairs": lambda x, q, nb: direct.direct_sum(m, x, x, q, h),
               "kernel_split_kdtree": lambda x, q, nb: near.kernel_field(m, x, q, h, capacity=cap)[0],
               "kernel_split_neighbors": lambda x, q, nb: near.kernel_field(m, x, q, h, neighbors=nb)[0]}
        if geometry == "axisym":
            fns.pop("coulomb")
            for k in list(fns):
                f = fns[k]
                fns[k + "_grad"] = jax.grad(lambda x, q, nb, f=f: jnp.sum(f(x, q, nb) ** 2) * 1e-6, (0, 1))
        fns = {k: jax.jit(f) for k, f in fns.items()}
        t = run(fns, {k: (x, q, nb) for k in fns})
        row = {"geometry": geometry, "n": n, "dtype": dtn, "h": h, "h_choice": hs or "3d_spacing",
               "near_pairs": int(cap), "cpu_s": t}
        if geometry == "3d":
            row["throughput_vs_coulomb"] = {k: t["coulomb"] / v for k, v in t.items()}
        print(row, flush=True)
        out.append(row)
    return out


def main(argv=None):
    ap = B.parser(__doc__, OUT, sections="timings,accuracy,gradient,blocks,split")
    args = ap.parse_args(argv)
    sections = set(args.sections.split(","))

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxspark.field import direct
    from jaxspark.field.pair import resolve_pair_model

    res = {}
    if sections != {"timings", "accuracy", "gradient", "blocks", "split"}:
        res = B.load_json(args.out)
    m = B.machine()
    m["load_average_start"] = m["load_average"]
    res.update({"machine": m, "timing_statistic": B.STATISTIC, "notes": __doc__})
    peak32, peak64 = _peak_flops(np.float32), _peak_flops(np.float64)
    res["peak_flops"] = {"float32": peak32, "float64": peak64, "method": "numpy 2048^3 matmul, fastest of 5 (a peak)"}
    print(f"peak numpy matmul: {peak32 / 1e9:.1f} GFLOP/s float32, {peak64 / 1e9:.1f} float64", flush=True)

    sizes = {  # capped so the whole script stays within a few minutes on 2 shared cores
        ("3d", "float32"): [100, 300, 1000, 3000, 10000, 30000],
        ("3d", "float64"): [100, 300, 1000, 3000, 10000],
        ("axisym", "float32"): [100, 300, 1000, 3000, 10000],
        ("axisym", "float64"): [100, 300, 1000, 3000],
    }
    if args.quick:
        sizes = {k: [s for s in v if s <= 1000] for k, v in sizes.items()}
    rows = []
    fpp_cache = {}

    def run(geometry, dname, n, kernel, softening=0.0, label=None):
        dtype = jnp.float32 if dname == "float32" else jnp.float64
        x, q, h = _setup(jax, jnp, geometry, n, dtype)
        model = resolve_pair_model(geometry, softening, kernel)
        length = h if kernel is not None else softening
        key = (geometry, dname, model)
        if key not in fpp_cache:
            fpp_cache[key] = _flops_per_pair(jax, jnp, direct, model, x.shape[1], dtype, length)
        fpp, tpp = fpp_cache[key]
        fn = jax.jit(lambda p, c: direct.direct_sum(model, p, p, c, length))
        tmed, reps, compile_s = _time_field(jax, lambda: fn(x, q), budget_s=1.5 if n < 20000 else 0.1,
                                            max_reps=args.repeat)
        pairs = n * n / tmed
        peak = peak32 if dname == "float32" else peak64
        row = {
            "geometry": geometry, "dtype": dname, "n": n, "softening": label or (kernel or ("alpha" if softening else "coulomb")),
            "h": h if kernel else None, "block": direct.default_block(n, n, jnp.dtype(dtype).itemsize),
            "time_s": tmed, "time_median_s": tmed, "statistic": B.STATISTIC, "repeats": reps, "compile_s": compile_s,
            "pairs_per_s": pairs, "xla_flops_per_pair": fpp, "transcendentals_per_pair": tpp,
            "fraction_of_peak": fpp * pairs / peak,
        }
        rows.append(row)
        print(f"{geometry:6s} {dname} N={n:6d} {row['softening']:8s} {tmed:8.4f} s  {pairs / 1e9:6.3f} G pairs/s  "
              f"{100 * row['fraction_of_peak']:5.1f} % peak  (block {row['block']}, compile {compile_s:.1f} s)", flush=True)
        return row

    if "timings" in sections:
        for (geometry, dname), ns in sizes.items():
            for n in ns:
                run(geometry, dname, n, "cubic")
        if not args.quick:
            for kern, soft in ((None, 0.0), (None, 0.01), ("plummer", 0.0)):
                run("3d", "float32", 10000, kern, soft)
            run("axisym", "float32", 3000, None, 0.0)
        res["timings"] = rows
        res["timings_load_average"] = os.getloadavg()

    # float32 accuracy vs float64 ---------------------------------------------------------------
    acc = res.get("float32_accuracy", [])
    for geometry, n in [] if "accuracy" not in sections else (("3d", 1000 if args.quick else 10000), ("axisym", 1000 if args.quick else 3000)):
        x64, q64, h = _setup(jax, jnp, geometry, n, jnp.float64)
        model = resolve_pair_model(geometry, 0.0, "cubic")
        e64 = np.asarray(direct.direct_sum(model, x64, x64, q64, h))
        e32 = np.asarray(direct.direct_sum(model, x64.astype(jnp.float32), x64.astype(jnp.float32), q64.astype(jnp.float32), h), np.float64)
        rel = np.linalg.norm(e32 - e64, axis=1) / np.linalg.norm(e64, axis=1)
        acc.append({"geometry": geometry, "n": n, "softening": "cubic", "median": float(np.median(rel)),
                    "p99": float(np.percentile(rel, 99)), "max": float(rel.max())})
        print(f"float32 vs float64 {geometry} N={n}: median {acc[-1]['median']:.2e} p99 {acc[-1]['p99']:.2e} max {acc[-1]['max']:.2e}", flush=True)
    if "accuracy" in sections:
        res["float32_accuracy"] = acc

    # gradient memory and time ------------------------------------------------------------------
    if "gradient" in sections:
        res["gradient"] = _gradient_section(jax, jnp, direct, resolve_pair_model, args.quick)
    _blocks_and_targets(jax, jnp, direct, resolve_pair_model, res, args, sections, peak32)


def _gradient_section(jax, jnp, direct, resolve_pair_model, quick):
    n = 2000 if quick else 10000
    x, q, h = _setup(jax, jnp, "3d", n, jnp.float32)
    model = resolve_pair_model("3d", 0.0, "cubic")
    grad_rows = {}
    for ck in (True, False):
        loss = lambda p, c, ck=ck: jnp.sum(direct.direct_sum(model, p, p, c, h, checkpoint=ck) ** 2)
        comp = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, q).compile()
        mem = comp.memory_analysis()
        row = {"checkpoint": ck, "n": n, "temp_bytes": int(mem.temp_size_in_bytes),
               "argument_bytes": int(mem.argument_size_in_bytes), "output_bytes": int(mem.output_size_in_bytes)}
        if ck:  # running the un-checkpointed gradient at 1e4 needs the N^2 residuals: compile only
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            t = B.timed(comp, x, q).median_s
            tf = B.timed(jax.jit(loss).lower(x, q).compile(), x, q).median_s
            row.update(time_s=t, forward_time_s=tf, grad_over_forward=t / tf,
                       peak_rss_growth_bytes=(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) * 1024)
        grad_rows["checkpoint" if ck else "no_checkpoint"] = row
        print(f"gradient N={n} checkpoint={ck}: temp {row['temp_bytes'] / 1e6:.1f} MB"
              + (f", {row['time_s']:.2f} s (forward {row['forward_time_s']:.2f} s)" if ck else ""), flush=True)
    fcv = make_custom_vjp_field(jax, jnp, model, h, direct.default_block(n, n, 4))
    comp = jax.jit(jax.grad(lambda p, c: jnp.sum(fcv(p, c) ** 2), argnums=(0, 1))).lower(x, q).compile()
    ref = jax.jit(jax.grad(lambda p, c: jnp.sum(direct.direct_sum(model, p, p, c, h) ** 2), argnums=(0, 1)))(x, q)
    got = comp(x, q)
    t = B.timed(comp, x, q).median_s
    grad_rows["custom_vjp"] = {
        "n": n, "temp_bytes": int(comp.memory_analysis().temp_size_in_bytes), "time_s": t,
        "grad_over_forward": t / grad_rows["checkpoint"]["forward_time_s"],
        "max_rel_diff_vs_checkpoint": [float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))) for a, b in zip(got, ref)],
    }
    print(f"gradient N={n} custom_vjp: temp {grad_rows['custom_vjp']['temp_bytes'] / 1e6:.1f} MB, {t:.2f} s", flush=True)
    grad_rows["note"] = ("kept: jax.checkpoint per block (the default). The custom_vjp prototype (3-D points, "
                         "scripts/bench_field.py) is measured beside it; it is not used by the library because it "
                         "drops forward mode (jacfwd) and the gradients w.r.t. h / softening, which differentiable "
                         "rollouts with adaptive h need.")
    return grad_rows


def _blocks_and_targets(jax, jnp, direct, resolve_pair_model, res, args, sections, peak32):
    model = resolve_pair_model("3d", 0.0, "cubic")
    if "blocks" in sections and not args.quick:
        sweep = []
        x, q, h = _setup(jax, jnp, "3d", 10000, jnp.float32)
        for b in (8, 16, 32, 64, 256):
            fn = jax.jit(lambda p, c, b=b: direct.direct_sum(model, p, p, c, h, block=b))
            tmed, _, _ = _time_field(jax, lambda: fn(x, q), budget_s=1.0)
            sweep.append({"block": b, "time_s": tmed, "pairs_per_s": 1e8 / tmed})
            print(f"block {b:4d}: {tmed:.3f} s {1e8 / tmed / 1e9:.3f} G pairs/s", flush=True)
        res["block_sweep_3d_float32_n1e4_cubic"] = sweep
        res["block_sweep_load_average"] = os.getloadavg()

    if "split" in sections:
        res["kernel_split"] = _split_section(jax, jnp, quick=args.quick)
        res["kernel_split_note"] = (_split_section.__doc__ or "") + " Process CPU seconds, median."

    rows = res.get("timings", [])
    t32 = [r for r in rows if r["geometry"] == "3d" and r["dtype"] == "float32" and r["n"] == 10000 and r["softening"] == "cubic"]
    acc = res.get("float32_accuracy", [])
    grad = res.get("gradient", {})
    res["targets"] = {
        "float32_3d_n1e4_pairs_per_s": {"target": 5e8, "measured": t32[0]["pairs_per_s"] if t32 else None},
        "float32_median_rel_err": {"target": 1e-5, "measured": acc[0]["median"] if acc else None},
        "gradient_memory_bytes": {"target": 6e8, "measured": grad.get("checkpoint", {}).get("temp_bytes")},
    }
    res["machine"]["load_average_end"] = os.getloadavg()
    B.write_json(args.out, res)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
