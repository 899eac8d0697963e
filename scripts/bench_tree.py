"""Benchmark of the tree field (jaxspark.field.tree) against the direct sum, pytreegrav and jaxfmm.

Writes docs/benchmarks/tree.json, docs/figures/tree_speed_accuracy.png and the direct/tree
crossover jaxspark/field/crossover.json (read by ``method="auto"``), each with a machine
description. Run:  python scripts/bench_tree.py [--quick]

Parts (float64, SI; particles in a 1 mm cube, charges of both signs 3:1, 1e-15 C scale):
1. Error table: median / 99th-percentile relative field error against the direct sum for
   theta in {0.3, 0.5, 0.7, 1.0}, N = 2000, 3d and axisym, on a uniform cloud, a Plummer
   sphere (bare Coulomb) and the leader-tip scene's initial particles (cubic kernel, their h;
   3d: the rings placed at random azimuths).
2. Timings (3d, cubic spline kernel, h = half the mean spacing): time per field evaluation
   after warm-up, median of several runs, for N = 1e3, 1e4, 1e5: the tree (theta 0.5, jitted
   with a planned static capacity, tree rebuilt each call), the direct sum, pytreegrav
   (parallel=True, quadrupole, one tree per charge sign, softening = the spline support 2h,
   theta chosen to give the tree's median error; tree construction included) and jaxfmm's
   KIFMM (field=True, p chosen to give the tree's median error; host setup included, and
   timed separately) plus the exact spline near-field correction on the pairs closer than 2h
   (scipy cKDTree + a jitted pair sum). Axisym: tree and direct for N = 1e3 .. 1e4.
3. Speed-accuracy curves at N = 1e4 (median error vs time, one curve per method) and the
   crossover N where the tree becomes faster than the direct sum (log-log interpolation).

The machine is shared: the load average is recorded and timings are noisy.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxspark.field import electric_field  # noqa: E402
from jaxspark.field import tree as T  # noqa: E402
from jaxspark.field.pair import coulomb_constant, point_field_factor, resolve_pair_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MM = 1e-3
QE = 1e-15
THETAS = (0.3, 0.5, 0.7, 1.0)


def machine() -> dict:
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "loadavg": list(os.getloadavg()),
        "note": "shared machine: other jobs were running; timings are noisy",
    }


def rel_err(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)


def stats(e) -> dict:
    return {"median": float(np.median(e)), "p99": float(np.percentile(e, 99))}


def plummer(rng, n, a=MM):
    r = a / np.sqrt(rng.random(n) ** (-2.0 / 3.0) - 1.0)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return v * np.minimum(r, 10 * a)[:, None]


def mixed_charges(rng, n):
    return rng.uniform(0.5, 1.5, n) * QE * np.where(rng.random(n) < 0.75, 1.0, -1.0)


def cloud(geometry, dist, n, seed=0):
    """(positions, charges, field kwargs) of one test distribution."""
    rng = np.random.default_rng(seed)
    if dist == "leader-tip":
        import jaxspark.scenes as S
        from jaxspark.state import particle_charges

        sc = S.get("leader-tip", n=n)
        st = sc.initial_state()
        x = np.asarray(st.positions)
        q = np.asarray(particle_charges(st, sc.charge_numbers))
        h = np.asarray(st.h)
        if geometry == "3d":
            ph = rng.uniform(0.0, 2.0 * np.pi, len(x))
            x = np.stack([x[:, 0] * np.cos(ph), x[:, 0] * np.sin(ph), x[:, 1]], axis=1)
        return x, q, dict(kernel="cubic", h=h)
    if dist == "uniform":
        x = rng.random((n, 3 if geometry == "3d" else 2)) * MM
    else:
        p = plummer(rng, n)
        x = p if geometry == "3d" else np.stack([np.hypot(p[:, 0], p[:, 1]), p[:, 2]], axis=1)
    return x, mixed_charges(rng, n), {}


def timeit(fn, repeats):
    fn()  # warm-up (compiles)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# ------------------------------------------------------------------------------------------------
# 1. error table
# ------------------------------------------------------------------------------------------------
def error_table(n=2000):
    table = {}
    for geometry in ("3d", "axisym"):
        for dist in ("uniform", "plummer", "leader-tip"):
            x, q, kw = cloud(geometry, dist, n, seed=11)
            Ed = np.asarray(electric_field(x, q, geometry=geometry, **kw))
            row = {}
            for th in THETAS:
                row[str(th)] = stats(rel_err(T.tree_electric_field(x, q, geometry=geometry, theta=th, **kw), Ed))
            table[f"{geometry}/{dist}"] = {"n": int(len(x)), "softening": "cubic, scene h" if kw else "coulomb",
                                          "theta": row}
            print(geometry, dist, {k: "%.1e/%.1e" % (v["median"], v["p99"]) for k, v in row.items()}, flush=True)
    return table


# ------------------------------------------------------------------------------------------------
# 2. timings
# ------------------------------------------------------------------------------------------------
def timing_cloud(geometry, n, seed=1):
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    x = rng.random((n, d)) * MM
    h = 0.5 * MM / n ** (1.0 / d)
    return x, mixed_charges(rng, n), h


def tree_fn(x, q, geometry, h, theta):
    cap = T.plan_capacity(x, geometry=geometry, kernel="cubic", h=h, theta=theta)
    f = jax.jit(lambda x, q: T.tree_electric_field(x, q, geometry=geometry, kernel="cubic", h=h, theta=theta,
                                                   capacity=cap))
    xj, qj = jnp.asarray(x), jnp.asarray(q)
    return lambda: f(xj, qj)


def direct_fn(x, q, geometry, h):
    f = jax.jit(lambda x, q: electric_field(x, q, geometry=geometry, kernel="cubic", h=h, method="direct"))
    xj, qj = jnp.asarray(x), jnp.asarray(q)
    return lambda: f(xj, qj)


def pytreegrav_fn(x, q, h, theta):
    """E = C sum_j q_j g(r) (x - x_j): pytreegrav accelerations a = -G sum m (x - x_j) g, one tree
    per sign (masses must be positive), G = 1: E = -C (a_plus - a_minus)."""
    from pytreegrav import AccelTarget, ConstructTree

    C = coulomb_constant("3d")
    soft = np.full(len(x), 2.0 * h)  # pytreegrav's softening is the spline's support radius
    pos, neg = q > 0, q < 0

    def run():
        out = np.zeros_like(x)
        for sel, sign in ((pos, 1.0), (neg, -1.0)):
            xs = np.ascontiguousarray(x[sel])
            tree = ConstructTree(xs, np.abs(q[sel]), softening=soft[sel], quadrupole=True)
            a = AccelTarget(x, xs, np.abs(q[sel]), softening_target=soft, softening_source=soft[sel],
                            theta=theta, tree=tree, parallel=True, quadrupole=True, method="tree")
            out -= sign * C * a
        return out

    return run


def _spline_correction(h):
    """Jitted exact near-field correction: sum over pairs (i, j), r < 2h, of
    C q_j (g_spline(r) - 1/r^3) (x_i - x_j)."""
    C = coulomb_constant("3d")
    spl = resolve_pair_model("3d", 0.0, "cubic")
    bare = resolve_pair_model("3d", 0.0, None)

    @jax.jit
    def corr(x, q, i, j):
        X = x[i] - x[j]
        r2 = jnp.sum(X * X, axis=1)
        g = point_field_factor(spl, r2, h) - point_field_factor(bare, r2, h)
        return C * jnp.zeros_like(x).at[i].add((q[j] * g)[:, None] * X)

    return corr


def jaxfmm_fn(x, q, h, p, eval_only=False):
    """jaxfmm KIFMM field (-grad phi of sum q/r; scaled by C / normalisation measured below) plus the
    spline correction on the cKDTree pairs closer than 2h. Setup (host tree) included unless
    ``eval_only``."""
    from jaxfmm import kifmm
    from scipy.spatial import cKDTree

    C = coulomb_constant("3d")
    corr = _spline_correction(h)
    xj, qj = jnp.asarray(x), jnp.asarray(q)

    def pairs():
        pr = cKDTree(x).query_pairs(2.0 * h, output_type="ndarray")
        i = np.concatenate([pr[:, 0], pr[:, 1]])
        j = np.concatenate([pr[:, 1], pr[:, 0]])
        # pad to a power-of-two ladder so the jitted correction compiles a few sizes only
        m = max(8, 1 << int(math.ceil(math.log2(max(len(i), 1)))))
        pad = m - len(i)
        i = np.concatenate([i, np.zeros(pad, i.dtype)]).astype(np.int32)
        j = np.concatenate([j, np.zeros(pad, j.dtype)]).astype(np.int32)  # (0, 0): r = 0, g - g = 0
        return jnp.asarray(i), jnp.asarray(j)

    s = kifmm.setup(x, p=p, p2p_mixed=False)
    fmm = kifmm.compile_evaluator(s, field=True)
    norm = _JAXFMM_NORM.setdefault("n", _jaxfmm_normalisation())

    def run():
        ev = fmm if eval_only else kifmm.compile_evaluator(kifmm.setup(x, p=p, p2p_mixed=False), field=True)
        i, j = pairs()
        return ev(qj) * (C / norm) + corr(xj, qj, i, j)

    return run


_JAXFMM_NORM: dict = {}


def _jaxfmm_normalisation():
    """jaxfmm's field of unit charges relative to sum q (x - x_j)/r^3 (its kernel constant)."""
    from jaxfmm import kifmm

    rng = np.random.default_rng(5)
    x = rng.random((4000, 3))  # enough points for a tree with far (V-list) interactions
    q = rng.normal(size=4000)
    s = kifmm.setup(x, p=6, p2p_mixed=False)
    E = np.asarray(kifmm.compile_evaluator(s, field=True)(jnp.asarray(q)))[:100]
    dx = x[:100, None, :] - x[None, :, :]
    r = np.linalg.norm(dx, axis=-1)
    r[np.arange(100), np.arange(100)] = np.inf
    ref = np.sum(q[None, :, None] * dx / r[..., None] ** 3, axis=1)
    return float(np.sum(E * ref) / np.sum(ref * ref))


def match(errors: dict, target: float):
    """The parameter whose median error is closest to (and preferably not above) target."""
    ok = {k: v for k, v in errors.items() if v <= target * 1.25}
    pool = ok or errors
    return min(pool, key=lambda k: abs(math.log(pool[k] / target)))


def speed_accuracy(n, quick):
    """Curves at N = n (3d): tree over theta, pytreegrav over theta, jaxfmm over p."""
    x, q, h = timing_cloud("3d", n)
    Ed = np.asarray(direct_fn(x, q, "3d", h)())
    reps = 3
    curves = {"tree": [], "pytreegrav": [], "jaxfmm": []}
    for th in ((0.5,) if quick else (0.3, 0.5, 0.7, 1.0)):
        t, E = timeit(tree_fn(x, q, "3d", h, th), reps)
        curves["tree"].append({"theta": th, "time_s": t, **stats(rel_err(E, Ed))})
    for th in (0.3, 0.4, 0.5, 0.6, 0.8, 1.0):
        t, E = timeit(pytreegrav_fn(x, q, h, th), reps)
        curves["pytreegrav"].append({"theta": th, "time_s": t, **stats(rel_err(E, Ed))})
    for p in ((3, 4) if quick else (3, 4, 5, 6)):
        try:
            t, E = timeit(jaxfmm_fn(x, q, h, p), reps)
            te, _ = timeit(jaxfmm_fn(x, q, h, p, eval_only=True), reps)
            curves["jaxfmm"].append({"p": p, "time_s": t, "time_eval_only_s": te, **stats(rel_err(E, Ed))})
        except Exception as exc:  # noqa: BLE001 - record, do not hide
            curves["jaxfmm"].append({"p": p, "error": repr(exc)[:300]})
    for k, v in curves.items():
        print("curve", k, [(c.get("theta", c.get("p")), round(c.get("time_s", float("nan")), 4),
                            "%.1e" % c.get("median", float("nan"))) for c in v], flush=True)
    return curves


def timings(sizes, theta_pt, p_fmm, axis_sizes):
    rows = []
    for n in sizes:
        x, q, h = timing_cloud("3d", n)
        reps = 3 if n <= 10**4 else 2
        row = {"geometry": "3d", "n": n}
        td, Ed = timeit(direct_fn(x, q, "3d", h), reps if n <= 10**4 else 1)
        row["direct_s"] = td
        tt, E = timeit(tree_fn(x, q, "3d", h, 0.5), reps)
        row["tree_s"], row["tree_err"] = tt, stats(rel_err(E, Ed))
        tp, E = timeit(pytreegrav_fn(x, q, h, theta_pt), reps)
        row["pytreegrav_s"], row["pytreegrav_err"] = tp, stats(rel_err(E, Ed))
        try:
            tf, E = timeit(jaxfmm_fn(x, q, h, p_fmm), reps)
            tfe, _ = timeit(jaxfmm_fn(x, q, h, p_fmm, eval_only=True), reps)
            row["jaxfmm_s"], row["jaxfmm_eval_only_s"], row["jaxfmm_err"] = tf, tfe, stats(rel_err(E, Ed))
        except Exception as exc:  # noqa: BLE001
            row["jaxfmm_error"] = repr(exc)[:300]
        print(row, flush=True)
        rows.append(row)
    for n in axis_sizes:
        x, q, h = timing_cloud("axisym", n)
        row = {"geometry": "axisym", "n": n}
        td, Ed = timeit(direct_fn(x, q, "axisym", h), 3)
        tt, E = timeit(tree_fn(x, q, "axisym", h, 0.5), 3)
        row.update(direct_s=td, tree_s=tt, tree_err=stats(rel_err(E, Ed)))
        print(row, flush=True)
        rows.append(row)
    return rows


def crossover_n(rows, geometry):
    """N where tree_s = direct_s, by log-log interpolation between the measured sizes."""
    pts = sorted((r["n"], r["direct_s"], r["tree_s"]) for r in rows if r["geometry"] == geometry)
    for (n0, d0, t0), (n1, d1, t1) in zip(pts, pts[1:]):
        f0, f1 = math.log(t0 / d0), math.log(t1 / d1)
        if f0 > 0 >= f1:
            s = f0 / (f0 - f1)
            return int(round(math.exp(math.log(n0) + s * (math.log(n1) - math.log(n0))))), "interpolated"
    if pts and pts[0][2] <= pts[0][1]:
        return int(pts[0][0]), "tree already faster at the smallest size measured (upper bound)"
    return int(pts[-1][0]), "tree not faster up to the largest size measured (lower bound)"


def figure(curves, rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, style in (("tree", "o-"), ("pytreegrav", "s--"), ("jaxfmm", "^-.")):
        pts = [c for c in curves[name] if "time_s" in c]
        if pts:
            ax.loglog([c["time_s"] for c in pts], [c["median"] for c in pts], style,
                      label=f"{name}" + (" (jaxspark)" if name == "tree" else ""))
    d = [r for r in rows if r["geometry"] == "3d" and r["n"] == curves["n"]]
    if d:
        ax.axvline(d[0]["direct_s"], color="k", lw=1, ls=":", label="direct (exact)")
    ax.set_xlabel("time per field evaluation [s]")
    ax.set_ylabel("median relative field error")
    ax.set_title(f"3d, N = {curves['n']}, cubic spline h, mixed charges (shared 2-core CPU)")
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N <= 1e4, fewer curve points")
    ap.add_argument("--out", default=str(ROOT / "docs/benchmarks/tree.json"))
    ap.add_argument("--fig", default=str(ROOT / "docs/figures/tree_speed_accuracy.png"))
    ap.add_argument("--crossover", default=str(ROOT / "jaxspark/field/crossover.json"))
    ap.add_argument("--large", type=int, default=0,
                    help="only time N = LARGE (3d: tree, pytreegrav, jaxfmm at the matched settings of an "
                         "existing --out json; no direct sum, no errors) and add the row to that json")
    args = ap.parse_args(argv)
    if args.large:
        return add_large(args)
    t_start = time.time()
    rec = {"machine": machine(), "quick": bool(args.quick)}
    rec["error_table"] = error_table()
    n_curve = 10**4
    curves = speed_accuracy(n_curve, args.quick)
    curves["n"] = n_curve
    rec["speed_accuracy"] = curves
    target = next(c["median"] for c in curves["tree"] if c["theta"] == 0.5)
    theta_pt = match({c["theta"]: c["median"] for c in curves["pytreegrav"]}, target)
    fmm_ok = {c["p"]: c["median"] for c in curves["jaxfmm"] if "median" in c}
    p_fmm = match(fmm_ok, target) if fmm_ok else 4
    rec["matched"] = {"tree_theta": 0.5, "target_median": target, "pytreegrav_theta": theta_pt, "jaxfmm_p": p_fmm}
    sizes = [10**3, 3 * 10**3, 10**4] + ([] if args.quick else [10**5])
    rec["timings"] = timings(sizes, theta_pt, p_fmm, [10**3, 3 * 10**3, 10**4])
    rec["skipped"] = {
        "3d N=1e6": "not run: the direct reference (1e12 pairs) and the tree compile + run at 1e6 do not fit "
                    "the few-minute budget on this shared 2-core machine; peak memory at 1e6 not measured",
        "axisym N=1e5": "not run: the axisym direct sum at 1e5 (1e10 elliptic-integral pairs) takes minutes here",
    }
    t3 = {r["n"]: r for r in rec["timings"] if r["geometry"] == "3d"}
    if 10**4 in t3 and 10**5 in t3:
        rec["tree_growth_exponent_1e4_1e5"] = math.log(t3[10**5]["tree_s"] / t3[10**4]["tree_s"]) / math.log(10)
        rec["tree_over_pytreegrav_1e5"] = t3[10**5]["tree_s"] / t3[10**5]["pytreegrav_s"]
    cross = {}
    how = {}
    for g in ("3d", "axisym"):
        cross[g], how[g] = crossover_n(rec["timings"], g)
    rec["crossover_n"] = cross
    rec["wall_s"] = time.time() - t_start
    rec["machine"]["loadavg_end"] = list(os.getloadavg())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rec, indent=1))
    figure(curves, rec["timings"], Path(args.fig))
    cx = {"crossover_n": cross, "how": how, "theta": 0.5, "softening": "cubic spline kernel, scalar h",
          "machine": rec["machine"], "source": "scripts/bench_tree.py"}
    Path(args.crossover).write_text(json.dumps(cx, indent=1) + "\n")
    print(json.dumps({k: rec[k] for k in rec if k in ("matched", "crossover_n", "tree_growth_exponent_1e4_1e5",
                                                       "tree_over_pytreegrav_1e5", "wall_s")}, indent=1))


def add_large(args):
    """Time one large N (3d) with the matched parameters stored in ``args.out`` and merge it."""
    rec = json.loads(Path(args.out).read_text())
    m = rec["matched"]
    n = int(args.large)
    x, q, h = timing_cloud("3d", n)
    row = {"geometry": "3d", "n": n, "direct_s": None, "note": "no direct reference at this size (errors not measured)"}
    row["tree_s"], _ = timeit(tree_fn(x, q, "3d", h, 0.5), 2)
    row["pytreegrav_s"], _ = timeit(pytreegrav_fn(x, q, h, m["pytreegrav_theta"]), 2)
    try:
        row["jaxfmm_s"], _ = timeit(jaxfmm_fn(x, q, h, m["jaxfmm_p"]), 2)
        row["jaxfmm_eval_only_s"], _ = timeit(jaxfmm_fn(x, q, h, m["jaxfmm_p"], eval_only=True), 2)
    except Exception as exc:  # noqa: BLE001
        row["jaxfmm_error"] = repr(exc)[:300]
    row["loadavg"] = list(os.getloadavg())
    print(row, flush=True)
    rec["timings"] = [r for r in rec["timings"] if not (r["geometry"] == "3d" and r["n"] == n)] + [row]
    t3 = {r["n"]: r for r in rec["timings"] if r["geometry"] == "3d"}
    if 10**4 in t3 and n > 10**4:
        rec[f"tree_growth_exponent_1e4_{n:.0e}"] = math.log(row["tree_s"] / t3[10**4]["tree_s"]) / math.log(n / 10**4)
        rec[f"tree_over_pytreegrav_{n:.0e}"] = row["tree_s"] / row["pytreegrav_s"]
    Path(args.out).write_text(json.dumps(rec, indent=1))


if __name__ == "__main__":
    main()
