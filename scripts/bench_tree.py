"""Benchmark of the tree field (jaxspark.field.tree) against the direct sum, pytreegrav and jaxfmm.

Writes docs/benchmarks/tree.json, docs/figures/tree_speed_accuracy.png and the direct/tree
crossover jaxspark/field/crossover.json (read by ``method="auto"``), each with a machine
description. Run:  python scripts/bench_tree.py [--quick]

Parts (float64, SI; particles in a 1 mm cube, charges of both signs 3:1, 1e-15 C scale):
1. Error table: median / 99th-percentile relative field error against the direct sum for
   theta in {0.3, 0.5, 0.7, 1.0}, N = 2000, 3d and axisym, on a uniform cloud, a Plummer
   sphere (bare Coulomb) and the leader-tip scene's initial particles (cubic kernel, their h;
   3d: the rings placed at random azimuths). Leaves of 8 here (as in tests/test_tree.py): the
   shipped defaults (32 / 16) would leave N = 2000 almost all near field.
2. Timings (3d, cubic spline kernel, h = half the mean spacing) for N = 1e3, 1e4, 1e5, 1e6 and
   axisym for N = 1e3, 1e4, 1e5: time per field evaluation after warm-up, median of several
   runs. Errors against an exact direct sum evaluated at 2000 sampled targets (from all the
   sources), so that every size has a measured error. Methods: the direct sum (N <= 1e5 in 3d,
   <= 1e4 in axisym; beyond, an N^2 extrapolation labelled as such), the tree at the default
   theta 0.5 and at the theta whose median error is ~1e-3 (the issue's comparison point),
   pytreegrav (parallel=True, quadrupole, one tree per charge sign, softening = the spline
   support 2h, theta matched to the tree's median error at 1e5; tree construction included)
   and jaxfmm's KIFMM (p matched; its host setup + compile timed apart from the evaluation)
   plus the exact spline near-field correction on the pairs closer than 2h (scipy cKDTree + a
   jitted pair sum). Peak memory of the tree: XLA's compiled memory analysis (arguments +
   outputs + temporaries) of the jitted evaluation, at every size.
3. Speed-accuracy curves at N = 1e4 and 1e5 (median error vs time, one curve per method; the
   theta / p compared in part 2 are matched on the 1e5 curve, the issue's comparison point)
   and the crossover N where the tree becomes faster than the direct sum (log-log interpolation).
   Two tree curves: one opening angle for every level, and angles shrinking with node size
   (theta_decay = 0.1); the comparison point takes the faster of the two at median ~1e-3, and
   pytreegrav's time is also interpolated (log-log, same run) to exactly the tree's error.
4. ``--extra-size 1e6``: a short same-run curve at one large N (the tree with theta_decay at
   --extra-thetas, pytreegrav at theta 0.65 / 0.7), merged into the json with the equal-error
   ratios (the angle matched at 1e5 is more accurate than needed at 1e6).

The machine may be shared: the load average is recorded and timings are then noisy.
"""

from __future__ import annotations

import json
import math
import os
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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MM = 1e-3
QE = 1e-15
THETAS = (0.3, 0.5, 0.7, 1.0)
ERROR_TABLE_LEAF = 8
TARGET_MEDIAN = 1e-3  # the comparison point: equal median error 1e-3
DECAY = 0.1  # theta_decay of the "tree_decay" curve (angles shrink 2^-0.1 per level upwards)
N_TARGETS = 2000  # sampled targets of the exact reference at large N


def machine() -> dict:
    return {**B.machine(), "note": "shared machine: other jobs were running; timings are noisy"}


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
    """(median s of ``repeats`` (>= 3) calls after a compiling one, result): scripts/_bench.timed."""
    t = B.timed(fn, repeat=repeats)
    return t.median_s, t.result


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
                E = T.tree_electric_field(x, q, geometry=geometry, theta=th, leaf_size=ERROR_TABLE_LEAF, **kw)
                row[str(th)] = stats(rel_err(E, Ed))
            table[f"{geometry}/{dist}"] = {"n": int(len(x)), "softening": "cubic, scene h" if kw else "coulomb",
                                          "leaf_size": ERROR_TABLE_LEAF, "theta": row}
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


def tree_fn(x, q, geometry, h, theta, memory=None, decay=0.0):
    """The jitted tree evaluation (planned static capacity, tree rebuilt each call; opening
    angle theta at the leaves, ``decay`` = theta_decay); with a ``memory`` dict, also store
    XLA's compiled memory analysis of it there [MiB]."""
    cap = T.plan_capacity(x, geometry=geometry, kernel="cubic", h=h, theta=theta, theta_decay=decay)
    f = jax.jit(lambda x, q: T.tree_electric_field(x, q, geometry=geometry, kernel="cubic", h=h, theta=theta,
                                                   capacity=cap, theta_decay=decay))
    xj, qj = jnp.asarray(x), jnp.asarray(q)
    if memory is not None:
        try:
            ma = f.lower(xj, qj).compile().memory_analysis()
            mib = 1.0 / 2**20
            memory.update(temp_MiB=ma.temp_size_in_bytes * mib,
                          total_MiB=(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) * mib)
        except Exception as exc:  # noqa: BLE001 - recorded
            memory["error"] = repr(exc)[:200]
    return lambda: f(xj, qj)


def sampled_reference(x, q, geometry, h, n_targets=N_TARGETS, seed=5):
    """(idx, E_ref): the exact direct-sum field (all sources) at ``n_targets`` sampled particles."""
    n = len(x)
    idx = np.sort(np.random.default_rng(seed).choice(n, min(n, n_targets), replace=False))
    if n <= n_targets:
        return idx, np.asarray(direct_fn(x, q, geometry, h)())
    xj, qj = jnp.asarray(x), jnp.asarray(q)
    C = coulomb_constant(geometry)
    if geometry == "3d":
        spl = resolve_pair_model("3d", 0.0, "cubic")

        @jax.jit
        def block(xt):
            def one(xi):
                X = xi[None, :] - xj
                g = point_field_factor(spl, jnp.sum(X * X, axis=1), h)
                return C * jnp.sum((g * qj)[:, None] * X, axis=0)
            return jax.lax.map(one, xt, batch_size=16)
    else:
        from jaxspark.field import axisym

        @jax.jit
        def block(xt):
            def one(xi):
                er, ez = axisym.ring_field(xi[0], xi[1], xj[:, 0], xj[:, 1], form="kernel", kernel="cubic", length=h)
                return C * jnp.stack([jnp.sum(er * qj), jnp.sum(ez * qj)])
            return jax.lax.map(one, xt, batch_size=16)
    out = [np.asarray(block(xj[idx[k:k + 200]])) for k in range(0, len(idx), 200)]
    return idx, np.concatenate(out)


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


def jaxfmm_fn(x, q, h, p, setup_times=None):
    """jaxfmm KIFMM field (-grad phi of sum q/r; scaled by C / normalisation measured below) plus the
    spline correction on the cKDTree pairs closer than 2h. The host setup (tree, operators) and
    the evaluator's compile run once here (their wall time goes to ``setup_times["setup_s"]``);
    the returned function times the evaluation and the correction (cKDTree pairs included)."""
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

    norm = _JAXFMM_NORM.setdefault("n", _jaxfmm_normalisation())
    t0 = time.perf_counter()
    fmm = kifmm.compile_evaluator(kifmm.setup(x, p=p, p2p_mixed=False), field=True)
    jax.block_until_ready(fmm(qj))
    if setup_times is not None:
        setup_times["setup_s"] = time.perf_counter() - t0

    def run():
        i, j = pairs()
        return fmm(qj) * (C / norm) + corr(xj, qj, i, j)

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


def interpolate_time(curve, median):
    """Time at ``median`` error on a (time, median) curve, log-log between its two bracketing
    points (None outside the curve)."""
    pts = sorted((c["median"], c["time_s"]) for c in curve if "time_s" in c)
    for (e0, t0), (e1, t1) in zip(pts, pts[1:]):
        if e0 <= median <= e1 and e1 > e0:
            s = math.log(median / e0) / math.log(e1 / e0)
            return math.exp(math.log(t0) + s * (math.log(t1) - math.log(t0)))
    return None


def speed_accuracy(n, quick):
    """Curves at N = n (3d): tree over theta, pytreegrav over theta, jaxfmm over p (at N > 1e4
    without the slowest, most accurate points: theta 0.3, p = 3 far from the 1e-3 target)."""
    x, q, h = timing_cloud("3d", n)
    idx, Eref = sampled_reference(x, q, "3d", h)
    err = lambda E: stats(rel_err(np.asarray(E)[idx], Eref))  # noqa: E731
    reps = 3
    big = n > 10**4
    curves = {"tree": [], "tree_decay": [], "pytreegrav": [], "jaxfmm": [], "n": n, "decay": DECAY}
    for th in ((0.5, 0.7) if quick else (0.3, 0.5, 0.6, 0.65, 0.7, 0.8, 1.0)[big:]):
        t, E = timeit(tree_fn(x, q, "3d", h, th), reps)
        curves["tree"].append({"theta": th, "time_s": t, **err(E)})
    for th in ((0.7, 0.8) if quick else (0.6, 0.7, 0.74, 0.76, 0.8, 0.9, 1.0)[big:]):
        t, E = timeit(tree_fn(x, q, "3d", h, th, decay=DECAY), reps)
        curves["tree_decay"].append({"theta": th, "theta_decay": DECAY, "time_s": t, **err(E)})
    for th in ((0.5, 0.65) if quick else (0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.8, 1.0)[big:]):
        t, E = timeit(pytreegrav_fn(x, q, h, th), reps)
        curves["pytreegrav"].append({"theta": th, "time_s": t, **err(E)})
    for p in ((3,) if quick else (3, 4)[big:]):
        try:
            st = {}
            t, E = timeit(jaxfmm_fn(x, q, h, p, st), reps)
            curves["jaxfmm"].append({"p": p, "time_s": t, **st, **err(E)})
        except Exception as exc:  # noqa: BLE001 - record, do not hide
            curves["jaxfmm"].append({"p": p, "error": repr(exc)[:300]})
    for k, v in curves.items():
        if k in ("n", "decay"):
            continue
        print("curve", k, [(c.get("theta", c.get("p")), round(c.get("time_s", float("nan")), 4),
                            "%.1e" % c.get("median", float("nan"))) for c in v], flush=True)
    return curves


def _extrapolated_direct(rows, geometry, n):
    """N^2 extrapolation of the direct time from the largest measured size (labelled)."""
    pts = [r for r in rows if r["geometry"] == geometry and r.get("direct_s") and not r.get("direct_extrapolated")]
    if not pts:
        return None
    r0 = max(pts, key=lambda r: r["n"])
    return r0["direct_s"] * (n / r0["n"]) ** 2


def timings(sizes, axis_sizes, theta_match, theta_pt, p_fmm, direct_max=(10**5, 10**4), fmm_max=10**5,
            on_row=None, old_direct=None, decay_match=0.0):
    """Rows per (geometry, N): direct, tree at theta 0.5 and theta_match, pytreegrav, jaxfmm;
    ``on_row(rows)`` after each row (the caller saves partial results). ``old_direct``:
    {(geometry, n): (seconds, date)} direct times to reuse instead of re-running (labelled)."""
    rows = []
    for geometry, ns in (("3d", sizes), ("axisym", axis_sizes)):
        dmax = direct_max[0] if geometry == "3d" else direct_max[1]
        for n in ns:
            x, q, h = timing_cloud(geometry, n)
            reps = 3 if n <= 10**5 else 2  # medians; 2 runs after warm-up were noisy at 1e5
            row = {"geometry": geometry, "n": n, "error_reference": f"exact direct sum at {min(n, N_TARGETS)} sampled targets"}
            idx, Eref = sampled_reference(x, q, geometry, h)
            err = lambda E: stats(rel_err(np.asarray(E)[idx], Eref))  # noqa: E731
            if old_direct and (geometry, n) in old_direct:
                row["direct_s"], when = old_direct[(geometry, n)]
                row["direct_reused"] = f"direct sum not re-run: its time from the previous run ({when})"
                row["direct_reused_from"] = when  # the run that measured it (not nested on reuse)
            elif n <= dmax:
                row["direct_s"], _ = timeit(direct_fn(x, q, geometry, h), 1 if n > 10**4 else reps)
            else:
                row["direct_s"] = _extrapolated_direct(rows, geometry, n)
                row["direct_extrapolated"] = "N^2 from the largest measured size (not run: too slow here)"
            runs = [("tree", 0.5, 0.0)]
            if (theta_match, decay_match) != (0.5, 0.0):
                runs.append(("tree_matched", theta_match, decay_match))
            for key, th, dc in runs:
                mem = {}
                t, E = timeit(tree_fn(x, q, geometry, h, th, memory=mem, decay=dc), reps)
                row[f"{key}_s"], row[f"{key}_err"], row[f"{key}_memory"] = t, err(E), mem
                if key == "tree_matched":
                    row["tree_matched_theta"], row["tree_matched_theta_decay"] = th, dc
            if geometry == "3d":
                tp, E = timeit(pytreegrav_fn(x, q, h, theta_pt), reps)
                row["pytreegrav_s"], row["pytreegrav_err"], row["pytreegrav_theta"] = tp, err(E), theta_pt
                if "tree_matched_s" in row:
                    row["tree_matched_over_pytreegrav"] = row["tree_matched_s"] / tp
                if n <= fmm_max:
                    try:
                        st = {}
                        tf, E = timeit(jaxfmm_fn(x, q, h, p_fmm, st), reps)
                        row.update(jaxfmm_s=tf, jaxfmm_setup_s=st.get("setup_s"), jaxfmm_err=err(E), jaxfmm_p=p_fmm)
                    except Exception as exc:  # noqa: BLE001
                        row["jaxfmm_error"] = repr(exc)[:300]
                else:
                    row["jaxfmm_skipped"] = "not run at this size: its host setup + compile took minutes at 1e5 here"
            row["loadavg"] = list(os.getloadavg())
            print(json.dumps(row), flush=True)
            rows.append(row)
            if on_row is not None:
                on_row(rows)
    return rows


def crossover_n(rows, geometry):
    """N where tree_s = direct_s, by log-log interpolation between the measured sizes."""
    pts = sorted((r["n"], r["direct_s"], r["tree_s"]) for r in rows
                 if r["geometry"] == geometry and r.get("direct_s") and not r.get("direct_extrapolated"))
    if not pts:
        return None, "not measured in this run"
    for (n0, d0, t0), (n1, d1, t1) in zip(pts, pts[1:]):
        f0, f1 = math.log(t0 / d0), math.log(t1 / d1)
        if f0 > 0 >= f1:
            s = f0 / (f0 - f1)
            return int(round(math.exp(math.log(n0) + s * (math.log(n1) - math.log(n0))))), "interpolated"
    if pts and pts[0][2] <= pts[0][1]:
        return int(pts[0][0]), "tree already faster at the smallest size measured (upper bound)"
    return int(pts[-1][0]), "tree not faster up to the largest size measured (lower bound)"


def figure(curve_sets, rows, path):
    """Median error against time, one panel per curve size, one curve per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curve_sets), figsize=(6 * len(curve_sets), 4.2), squeeze=False)
    for ax, curves in zip(axes[0], curve_sets):
        labels = {"tree": "tree (jaxspark)", "tree_decay": f"tree, theta_decay {curves.get('decay', DECAY)} (jaxspark)"}
        for name, style in (("tree", "o-"), ("tree_decay", "o:"), ("pytreegrav", "s--"), ("jaxfmm", "^-.")):
            pts = [c for c in curves.get(name, []) if "time_s" in c]
            if pts:
                ax.loglog([c["time_s"] for c in pts], [c["median"] for c in pts], style, label=labels.get(name, name))
        d = [r for r in rows if r["geometry"] == "3d" and r["n"] == curves["n"] and r.get("direct_s")]
        if d:
            ax.axvline(d[0]["direct_s"], color="k", lw=1, ls=":", label="direct (exact)")
        ax.axhline(TARGET_MEDIAN, color="0.6", lw=0.8)
        ax.set_xlabel("time per field evaluation [s]")
        ax.set_ylabel("median relative field error")
        ax.set_title(f"3d, N = {curves['n']:.0e}, cubic spline h, mixed charges (2-core CPU)")
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = B.parser(__doc__, B.bench_path("tree.json"))
    ap.add_argument("--sizes", type=float, nargs="*", default=None, help="3d sizes (default 1e3 1e4 1e5 1e6)")
    ap.add_argument("--axis-sizes", type=float, nargs="*", default=None, help="axisym sizes (default 1e3 1e4 1e5)")
    ap.add_argument("--reuse-error-table", action="store_true",
                    help="copy part 1 (the N = 2000 error table) from the existing --out json")
    ap.add_argument("--reuse-direct", type=float, nargs="*", default=None,
                    help="3d sizes whose direct-sum time is copied from the existing --out json "
                         "(the direct sum did not change; at 1e5 it takes minutes)")
    ap.add_argument("--keep-geometry", choices=("3d", "axisym"), default=None,
                    help="copy the timing rows of this geometry from the existing --out json instead of running them")
    ap.add_argument("--fig", default=str(ROOT / "docs/figures/tree_speed_accuracy.png"))
    ap.add_argument("--crossover", default=str(ROOT / "jaxspark/field/crossover.json"))
    ap.add_argument("--extra-size", type=float, default=None,
                    help="only add a short curve at this 3d N to the existing --out json (tree with theta_decay "
                         "over --extra-thetas, pytreegrav at theta 0.65 and 0.7, same run): the angle matched at "
                         "1e5 is not the one matched at this N")
    ap.add_argument("--extra-thetas", type=float, nargs="*", default=[0.85, 0.95])
    ap.add_argument("--finish", action="store_true",
                    help="only derive the crossovers, ratios and figure from the existing --out json "
                         "(a run cut short: its rows so far)")
    args = ap.parse_args(argv)
    if args.extra_size:
        return extra_curve(args)
    if args.finish:
        rec = json.loads(Path(args.out).read_text())
        if rec.get("partial"):
            rec["partial"] = "the run was cut short (time budget); the rows it measured are kept"
        return finish(rec, args, None)
    t_start = time.time()
    rec = {"machine": machine(), "timing_statistic": B.STATISTIC, "quick": bool(args.quick), "partial": True}

    def save():  # after every part: a run cut short keeps what it measured
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        B.write_json(args.out, rec, with_machine=False, indent=1)

    old_direct = {}
    kept = []  # read before the first save() overwrites --out
    if args.keep_geometry:
        old = json.loads(Path(args.out).read_text())
        kept = [dict(r, kept_from=old["machine"].get("date")) for r in old.get("timings", [])
                if r["geometry"] == args.keep_geometry]
    if args.reuse_direct:
        old = json.loads(Path(args.out).read_text())
        keep = {int(v) for v in args.reuse_direct}
        for r in old.get("timings", []):
            if r["geometry"] == "3d" and r["n"] in keep and r.get("direct_s") and not r.get("direct_extrapolated"):
                old_direct[("3d", r["n"])] = (r["direct_s"], r.get("direct_reused_from") or old["machine"].get("date"))
    if args.reuse_error_table:
        old = json.loads(Path(args.out).read_text())
        rec["error_table"] = old["error_table"]
        rec["error_table_from"] = old.get("error_table_from", old["machine"].get("date"))
    else:
        rec["error_table"] = error_table()
    save()
    curves = speed_accuracy(10**4, args.quick)
    rec["speed_accuracy"] = curves
    save()
    if not args.quick:  # the comparison point is N = 1e5: match the methods there
        curves = speed_accuracy(10**5, False)
        rec["speed_accuracy_1e5"] = curves
        save()
    n_curve = curves["n"]
    # the comparison point: the tree theta whose median error is closest to 1e-3 (not above
    # 1.25e-3), and the pytreegrav theta / jaxfmm p with the median error closest to the tree's
    # on each tree curve (one angle; angles shrinking with node size) the matched point, then the
    # faster of the two at its point
    cands = []
    for name in ("tree", "tree_decay"):
        pts = curves.get(name) or []
        if pts:
            th = match({c["theta"]: c["median"] for c in pts}, TARGET_MEDIAN)
            c = next(c for c in pts if c["theta"] == th)
            cands.append((c["time_s"] if c["median"] <= 1.25 * TARGET_MEDIAN else math.inf, name, c))
    _, tree_curve, best = min(cands, key=lambda t: t[0])
    theta_match, decay_match = best["theta"], best.get("theta_decay", 0.0)
    target = best["median"]
    theta_pt = match({c["theta"]: c["median"] for c in curves["pytreegrav"]}, target)
    fmm_ok = {c["p"]: c["median"] for c in curves["jaxfmm"] if "median" in c}
    p_fmm = match(fmm_ok, target) if fmm_ok else 4
    rec["matched"] = {"target": TARGET_MEDIAN, "tree_theta": theta_match, "tree_theta_decay": decay_match,
                      "tree_curve": tree_curve, "tree_median": target, "tree_time_s": best["time_s"],
                      "pytreegrav_theta": theta_pt, "jaxfmm_p": p_fmm, "matched_at_n": n_curve,
                      "candidates": {name: {"theta": c["theta"], "median": c["median"], "time_s": c["time_s"]}
                                     for _, name, c in cands}}
    # pytreegrav's time at exactly the tree's median error, interpolated (log-log) on its curve of
    # the same run: the pairwise ratio compares at two nearby but unequal errors
    t_pt = interpolate_time(curves["pytreegrav"], target)
    if t_pt is not None:
        rec["matched"]["pytreegrav_interpolated_s"] = t_pt
        rec["matched"]["tree_over_pytreegrav_interpolated"] = best["time_s"] / t_pt
    sizes = [int(v) for v in args.sizes] if args.sizes else ([10**3, 10**4] if args.quick else [10**3, 10**4, 10**5, 10**6])
    axis = [int(v) for v in args.axis_sizes] if args.axis_sizes else ([10**3, 10**4] if args.quick else [10**3, 10**4, 10**5])
    rec["timings"] = []
    if args.keep_geometry:
        if args.keep_geometry == "3d":
            sizes = []
        else:
            axis = []

    def on_row(rows):
        rec["timings"] = kept + rows
        save()

    rec["timings"] = kept + timings(sizes, axis, theta_match, theta_pt, p_fmm, on_row=on_row, old_direct=old_direct,
                                    decay_match=decay_match)
    rec.pop("partial")
    rec["skipped"] = {
        "direct": "3d N = 1e6 and axisym N = 1e5 direct sums not run (1e12 pairs; 1e10 elliptic-integral pairs): "
                  "their times are N^2 extrapolations (direct_extrapolated); errors use sampled exact targets",
        "jaxfmm 1e6": "not run: its host setup + compile took minutes at 1e5 on this machine",
    }
    finish(rec, args, t_start)


def extra_curve(args) -> None:
    """A short same-run curve at one large N (tree with theta_decay = DECAY, pytreegrav), merged
    into the existing json as speed_accuracy_extra[N] with the equal-error ratio."""
    t0 = time.time()
    n = int(args.extra_size)
    rec = json.loads(Path(args.out).read_text())
    x, q, h = timing_cloud("3d", n)
    idx, Eref = sampled_reference(x, q, "3d", h)
    err = lambda E: stats(rel_err(np.asarray(E)[idx], Eref))  # noqa: E731
    reps = 2
    cur = {"n": n, "decay": DECAY, "tree_decay": [], "pytreegrav": [], "machine": machine()}
    for th in args.extra_thetas:
        t, E = timeit(tree_fn(x, q, "3d", h, th, decay=DECAY), reps)
        cur["tree_decay"].append({"theta": th, "theta_decay": DECAY, "time_s": t, **err(E)})
    for th in (0.65, 0.7):
        t, E = timeit(pytreegrav_fn(x, q, h, th), reps)
        cur["pytreegrav"].append({"theta": th, "time_s": t, **err(E)})
    ratios = {}
    for c in cur["tree_decay"]:
        tp = interpolate_time(cur["pytreegrav"], c["median"])
        if tp is not None:
            ratios[str(c["theta"])] = {"median": c["median"], "tree_s": c["time_s"], "pytreegrav_interpolated_s": tp,
                                       "tree_over_pytreegrav_interpolated": c["time_s"] / tp}
    cur["equal_error_ratios"] = ratios
    cur["wall_s"] = time.time() - t0
    rec.setdefault("speed_accuracy_extra", {})[str(n)] = cur
    B.write_json(args.out, rec, with_machine=False, indent=1)
    print(json.dumps(cur, indent=1))


def finish(rec: dict, args, t_start: float) -> None:
    """Derived numbers (growth exponents, ratios, crossovers), the json, the figure and
    crossover.json, from ``rec`` (also used by --finish on a run that was cut short)."""
    curve_sets = [c for c in (rec.get("speed_accuracy"), rec.get("speed_accuracy_1e5")) if c]
    t3 = {r["n"]: r for r in rec["timings"] if r["geometry"] == "3d"}
    growth = {}
    for a, b in ((10**4, 10**5), (10**5, 10**6), (10**4, 10**6)):
        if a in t3 and b in t3:
            for key in ("tree", "tree_matched", "pytreegrav"):
                if f"{key}_s" in t3[a] and f"{key}_s" in t3[b]:
                    growth[f"{key}_{a:.0e}_{b:.0e}"] = math.log(t3[b][f"{key}_s"] / t3[a][f"{key}_s"]) / math.log(b / a)
    rec["growth_exponents"] = growth
    rec["tree_matched_over_pytreegrav"] = {str(n): r.get("tree_matched_over_pytreegrav") for n, r in t3.items()}
    cross = {}
    how = {}
    try:
        old_cross = json.loads(Path(args.crossover).read_text())
    except (OSError, ValueError):
        old_cross = {}
    for g in ("3d", "axisym"):
        cross[g], how[g] = crossover_n(rec["timings"], g)
        if cross[g] is None:  # keep the previous measurement for a geometry not run now
            cross[g] = old_cross.get("crossover_n", {}).get(g)
            how[g] = f"not measured in this run; kept from the previous record ({old_cross.get('how', {}).get(g)})"
    rec["crossover_n"] = cross
    rec["crossover_how"] = how
    if t_start is not None:
        rec["wall_s"] = time.time() - t_start
        rec["machine"]["loadavg_end"] = list(os.getloadavg())
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    B.write_json(args.out, rec, with_machine=False, indent=1)
    figure(curve_sets, rec["timings"], Path(args.fig))
    cx = {"crossover_n": cross, "how": how, "theta": 0.5, "softening": "cubic spline kernel, scalar h",
          "machine": rec["machine"], "source": "scripts/bench_tree.py"}
    Path(args.crossover).write_text(json.dumps(cx, indent=1) + "\n")
    print(json.dumps({k: rec[k] for k in rec if k in ("matched", "crossover_n", "growth_exponents",
                                                       "tree_matched_over_pytreegrav", "wall_s")}, indent=1))


if __name__ == "__main__":
    main()
