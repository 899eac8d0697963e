"""Speed against accuracy, stability limits and step cost per physics option (issue 8).

Sections (``--sections``, default all); every chart puts error on the y axis and wall time on
the x axis, one point per setting, the Pareto front (no other point is both faster and more
accurate) drawn as a line and listed in the JSON:

1. ``field``: 3d uniform cube of positive charges (1 mm, N = 1e4; --quick 400): direct sum
   float64 (the reference, error 0), direct float32, the tree for several theta, pytreegrav
   (monopole and quadrupole) at the same theta and softening 0. Error: 99th percentile of the
   per-particle relative field error |E - E_direct| / |E_direct| (the median is also stored).
   pytreegrav's theta is cell size / distance, ours (r_A + r_B) / distance: "matched" = the
   same number, not the same accuracy.
2. ``transport``: the ``gaussian-drift`` scene (2d, Morrow-Lowke 50 kV/cm) over lattice size
   n_per_axis and CFL safety (which sets dt); error = max(|variance / analytic - 1|,
   |centroid - analytic| / drift distance).
3. ``chemistry``: air_morrow_lowke on P random conditions (scripts/bench_chemistry.py: |E|
   1-15 MV/m, densities 1e12-1e21 m^-3, dt 1e-11 s) against scipy Radau rtol 1e-10; every
   integration path over substeps / tolerances. Error: max over particles of the max relative
   species error.
4. ``leader``: the ``leader-tip`` scene, total power and centre power density against n and
   dt_max (the limiter that sets dt in this scene), mean and sample std over seeds; error
   relative to the finest setting's mean (n = 200, smallest dt_max), the seed spread drawn as
   error bars (std / |reference|).
5. ``precision``: float32 against float64 for the field (direct, tree), chemistry (every
   path; the diffrax paths in float32 fail at tight tolerance) and transport.
6. ``streamer``: the case-1 runs of the positive-streamer benchmark recorded in
   docs/benchmarks/streamer_case1.json (scripts/streamer_case1.py; no run is made here):
   max|E| (mean over 15-16 ns) and the streamer length L at 16 ns against the run's wall time, one point per
   resolution (head spacing, mesh, mesh h cap) and time step; error relative to the finest run
   of the same time step (the reference: the finest run, not a converged solution).
Also ``cost``: jaxpr equation count and XLA cost-analysis flops of the jitted step per physics
option (docs/figures/step_cost_per_physics.png), and ``stability``: the stability map
(docs/figures/stability_map.png) from the probe functions below, which tests/test_stability.py
asserts on both sides of each limit.

Timings: each jitted setting runs once to compile (compile time stored apart), then the median
of ``--repeat`` (>= 3) runs (scripts/_bench.py). The machine is shared (2 cores, several jobs): timings are noisy.

    python scripts/speed_accuracy.py [--quick] [--sections field,transport,...] [--out-dir DIR]
"""

from __future__ import annotations

import math
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = B.ROOT

SECTIONS = ("field", "transport", "chemistry", "leader", "precision", "streamer", "cost", "stability")
CHARTS = ("field", "transport", "chemistry", "leader", "precision", "streamer")
ERROR_FLOOR = 1e-16  # errors of the reference itself (0) are drawn at this floor


# =============================================================================================
# Pareto front and timing
# =============================================================================================
def pareto_front(times, errors) -> list:
    """Indices of the non-dominated points (minimise both time and error), by increasing time.

    Point i is dominated if some j has t_j <= t_i and e_j <= e_i with one of them strict.
    Points with a non-finite time or error are never on the front."""
    t = np.asarray(times, float)
    e = np.asarray(errors, float)
    ok = np.isfinite(t) & np.isfinite(e)
    front = []
    for i in np.nonzero(ok)[0]:
        dom = ok & (t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i]))
        if not dom.any():
            front.append(int(i))
    return sorted(front, key=lambda i: (t[i], e[i]))


def _point(label, wall_s, error, **extra) -> dict:
    return {"label": label, "wall_s": float(wall_s),
            "error": float(error) if error is not None else float("nan"), **extra}


def finish_chart(points: list, title: str, error_name: str) -> dict:
    front = pareto_front([p["wall_s"] for p in points], [p["error"] for p in points])
    return {"title": title, "error": error_name, "points": points, "pareto": front,
            "pareto_labels": [points[i]["label"] for i in front]}


# =============================================================================================
# 1. field
# =============================================================================================
def _field_errors(E, Ed):
    e = np.linalg.norm(np.asarray(E, float) - Ed, axis=1) / np.linalg.norm(Ed, axis=1)
    return float(np.percentile(e, 99)), float(np.median(e))


def _sampled_coulomb_reference(x, q, n_targets: int = 2000, seed: int = 5):
    """(idx, E) exact bare-Coulomb field [V/m] of all sources at ``n_targets`` sampled particles
    (self term excluded): the reference at sizes where the full direct sum is too slow."""
    from jaxspark.units import EPS0

    idx = np.sort(np.random.default_rng(seed).choice(len(x), n_targets, replace=False))
    xj, qj = jnp.asarray(x), jnp.asarray(q)
    C = 1.0 / (4.0 * math.pi * EPS0)

    @jax.jit
    def block(xt):
        def one(xi):
            X = xi[None, :] - xj
            r2 = jnp.sum(X * X, axis=1)
            pos = r2 > 0
            y = jax.lax.rsqrt(jnp.where(pos, r2, 1.0))
            return C * jnp.sum((jnp.where(pos, y * y * y, 0.0) * qj)[:, None] * X, axis=0)
        return jax.lax.map(one, xt, batch_size=16)

    return idx, np.concatenate([np.asarray(block(xj[idx[k:k + 200]])) for k in range(0, len(idx), 200)])


def _field_points(n: int, thetas, repeat: int, with_f32: bool, tree_f32: bool = False):
    """Points (direct, tree over theta, pytreegrav over theta) at N = n, 3d uniform cube."""
    import pytreegrav

    from jaxspark.field import electric_field
    from jaxspark.field import tree as T
    from jaxspark.units import EPS0

    rng = np.random.default_rng(0)
    x = rng.random((n, 3)) * 1e-3
    q = rng.uniform(0.5, 1.5, n) * 1e-15
    pts, f32 = [], []
    direct = jax.jit(lambda a, b: electric_field(a, b))
    big = n > 20_000
    rep = 1 if big else repeat
    Ed, t, c = B.timed(direct, jnp.asarray(x), jnp.asarray(q), repeat=rep).unpack()
    if big:  # errors at sampled targets against an exact sum (the full reference would be Ed itself)
        idx, Eref = _sampled_coulomb_reference(x, q)
        errs = lambda E: _field_errors(np.asarray(E)[idx], Eref)  # noqa: E731
        ref_note = f"exact direct sum at {len(idx)} sampled targets"
    else:
        Ed = np.asarray(Ed)
        errs = lambda E: _field_errors(E, Ed)  # noqa: E731
        ref_note = "the direct sum (float64) at every particle"
    p99, med = errs(Ed) if big else (0.0, 0.0)
    pts.append(_point("direct f64", t, p99, method="direct", dtype="float64", compile_s=c,
                      median_error=med))
    if with_f32:
        E32, t, c = B.timed(direct, jnp.asarray(x, jnp.float32), jnp.asarray(q, jnp.float32), repeat=rep).unpack()
        p99, med = errs(E32)
        f32.append(_point("field direct f32", t, p99, method="direct", dtype="float32", compile_s=c,
                          median_error=med))
        f32.append(dict(pts[0], label="field direct f64"))
    for th in thetas:
        # eager call: the tree sizes its interaction lists on the first call (compiles once)
        E, t, c = B.timed(lambda a, b: T.tree_electric_field(a, b, theta=th), x, q, repeat=repeat).unpack()
        p99, med = errs(E)
        pts.append(_point(f"tree theta={th}", t, p99, method="tree", theta=th, dtype="float64",
                          compile_s=c, median_error=med))
        if th == 0.5 and tree_f32:
            f32.append(dict(pts[-1], label="field tree theta=0.5 f64"))
            E, t, c = B.timed(lambda a, b: T.tree_electric_field(a, b, theta=th),
                                x.astype(np.float32), q.astype(np.float32), repeat=repeat).unpack()
            p99, med = errs(E)
            f32.append(_point("field tree theta=0.5 f32", t, p99, method="tree", theta=th,
                              dtype="float32", compile_s=c, median_error=med))
        for quad in (False, True):
            G = 1.0 / (4.0 * math.pi * EPS0)
            acc, t, _ = B.timed(lambda: pytreegrav.Accel(x, q, theta=th, G=G, quadrupole=quad,
                                                                 method="tree"),
                                  repeat=repeat).unpack()
            # gravity attracts like charges, Coulomb repels: E = -a
            p99, med = errs(-np.asarray(acc))
            pts.append(_point(f"pytreegrav theta={th}{' quad' if quad else ''}", t, p99,
                              method="pytreegrav", theta=th, quadrupole=quad, dtype="float64",
                              median_error=med))
    chart = finish_chart(pts, f"field, 3d uniform cube, N = {n}", "99th pct relative field error")
    chart["n"] = n
    chart["reference"] = ref_note
    return chart, f32


def section_field(quick: bool, repeat: int) -> tuple[dict, list]:
    """The field chart at N = 1e4 (float32 points too) and, as ``problems["N = 100000"]``, at
    N = 1e5 (errors at 2000 sampled targets; quick: N = 400 only)."""
    thetas = (0.5,) if quick else (0.3, 0.5, 0.7, 1.0)
    chart, f32 = _field_points(400 if quick else 10_000, thetas, repeat, with_f32=True, tree_f32=not quick)
    if not quick:
        big, _ = _field_points(100_000, thetas, min(repeat, 2), with_f32=False)
        chart["problems"] = {"N = 100000": big}
    return chart, f32


# =============================================================================================
# 2. transport
# =============================================================================================
def _gaussian_error(scene, res) -> dict:
    from jaxspark.scenes.validation import measure

    got = measure(scene, res.state)
    want = scene.analytic(float(res.state.time))
    var = float(np.max(np.abs(np.asarray(got["variance"]) / np.asarray(want["variance"]) - 1.0)))
    drift = float(np.max(np.abs(want["centroid"])))
    cen = float(np.max(np.abs(np.asarray(got["centroid"]) - want["centroid"]))) / drift
    return {"variance_error": var, "centroid_error": cen, "error": max(var, cen)}


def section_transport(quick: bool, repeat: int) -> tuple[dict, list]:
    import jaxspark
    import jaxspark.scenes as scenes
    from jaxspark.scene import LIMITERS

    sizes = (7, 11) if quick else (11, 21, 41)
    cfls = (1.0,) if quick else (0.25, 1.0)
    pts = []
    for n in sizes:
        for cfl in cfls:
            sc = scenes.get("gaussian-drift", n_per_axis=n, cfl=cfl)
            res, t, c = B.timed(lambda: jaxspark.simulate(sc), repeat=repeat).unpack()
            err = _gaussian_error(sc, res)
            lim = np.asarray(res.observables["limiter_counts"]).sum(axis=0)
            pts.append(_point(f"n={n * n} cfl={cfl}", t, err["error"], particles=n * n, cfl=cfl,
                              n_steps=int(res.n_steps), compile_s=c,
                              variance_error=err["variance_error"],
                              centroid_error=err["centroid_error"],
                              limiters=[LIMITERS[i] for i in np.nonzero(lim)[0]]))
    f32 = [dict(p, label="transport " + p["label"] + " f64") for p in pts[-1:]]
    sc = scenes.get("gaussian-drift", n_per_axis=sizes[-1], cfl=cfls[-1])
    try:
        st = sc.initial_state()
        st32 = jax.tree_util.tree_map(
            lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, st)
        res, t, c = B.timed(lambda: jaxspark.simulate(sc, state=st32), repeat=repeat).unpack()
        if res.state.positions.dtype != jnp.float32:
            raise TypeError(f"state came back as {res.state.positions.dtype}")
        err = _gaussian_error(sc, res)
        f32.append(_point(f"transport n={sizes[-1] ** 2} cfl={cfls[-1]} f32", t, err["error"],
                          dtype="float32", compile_s=c, variance_error=err["variance_error"],
                          centroid_error=err["centroid_error"]))
    except Exception as exc:  # noqa: BLE001 -- recorded: float32 is not allowed there
        f32.append({"label": "transport f32", "wall_s": float("nan"), "error": float("nan"),
                    "dtype": "float32", "failed": f"{type(exc).__name__}: {str(exc)[:200]}"})
    chart = finish_chart(pts, "transport: gaussian-drift 2d (n, CFL)",
                         "max(variance rel. error, centroid error / drift)")
    return chart, f32


# =============================================================================================
# 3. chemistry
# =============================================================================================
def section_chemistry(quick: bool, repeat: int) -> tuple[dict, list]:
    from jaxspark.chemistry import get_mechanism, integrate

    MECH = get_mechanism(B.CHEM_MECHANISM)
    P = 20 if quick else 1000
    dt = 1e-11
    n0, E = B.chem_conditions(P, seed=1)
    ref = B.chem_radau_block(n0, E, dt)
    if quick:
        settings = [("rosenbrock", {"substeps": 8}), ("exponential", {"substeps": 2}),
                    ("euler", {"substeps": 100})]
    else:
        settings = ([("rosenbrock", {"substeps": s}) for s in (1, 2, 4, 8, 16, 32)]
                    + [("exponential", {"substeps": s}) for s in (1, 2, 4, 8, 16)]
                    + [("euler", {"substeps": s}) for s in (10, 100, 1000)]
                    + [("kvaerno5", {"rtol": r, "atol": r * 1e-4}) for r in (1e-4, 1e-6, 1e-8, 1e-10)]
                    + [("kencarp", {"rtol": r, "atol": r * 1e-4}) for r in (1e-4, 1e-6, 1e-8)])
    pts, f32 = [], []

    def run(method, kw, dtype):
        f = jax.jit(lambda nn, ee: integrate(MECH, nn, ee, B.CHEM_N_GAS, B.CHEM_T_GAS, dt,
                                                method=method, **kw))
        y, t, c = B.timed(f, jnp.asarray(n0, dtype), jnp.asarray(E, dtype), repeat=repeat).unpack()
        y = np.asarray(y, float)
        bad = ~np.all(np.isfinite(y), axis=1)
        err = np.max(np.abs(y - ref) / np.abs(ref), axis=1)
        emax = float(np.max(err)) if not bad.any() else float("inf")
        kws = ",".join(f"{k}={v:g}" for k, v in kw.items() if k in ("substeps", "rtol"))
        return _point(f"{method} {kws}", t, emax, method=method, dtype=jnp.dtype(dtype).name,
                      compile_s=c, median_error=float(np.median(err[~bad])) if (~bad).any() else None,
                      nonfinite_particles=int(bad.sum()), **kw)

    for method, kw in settings:
        pts.append(run(method, kw, jnp.float64))
    # float32: the fast paths in float32; a diffrax path at tight float32 tolerance fails
    f32_settings = [("rosenbrock", {"substeps": 8})]
    if not quick:
        f32_settings += [("exponential", {"substeps": 2}),
                         ("kvaerno5", {"rtol": 1e-4, "atol": 1e-8, "throw": False, "max_steps": 256}),
                         ("kvaerno5", {"rtol": 1e-8, "atol": 1e-12, "throw": False, "max_steps": 256})]
    for method, kw in f32_settings:
        try:
            p = run(method, kw, jnp.float32)
        except Exception as exc:  # noqa: BLE001
            p = {"label": f"{method} f32", "wall_s": float("nan"), "error": float("nan"),
                 "dtype": "float32", "failed": f"{type(exc).__name__}: {str(exc)[:200]}"}
        p["label"] = "chemistry " + p["label"] + " f32"
        f32.append(p)
        match = [q for q in pts if q["method"] == method and q.get("substeps") == kw.get("substeps")
                 and q.get("rtol") == kw.get("rtol")]
        if not match:  # the float64 twin of the float32 setting
            match = [run(method, kw, jnp.float64)]
        f32.append(dict(match[0], label="chemistry " + match[0]["label"] + " f64"))
    chart = finish_chart(pts, f"chemistry: air_morrow_lowke, P = {P}, dt = {dt:g} s (scipy Radau ref.)",
                         "max relative species error")
    chart.update(particles=P, dt=dt)
    return chart, f32


# =============================================================================================
# 4. leader tip
# =============================================================================================
def section_leader(quick: bool, repeat: int) -> dict:
    import jaxspark.scenes as scenes
    from jaxspark.run import simulate
    from jaxspark.scenes.leader_tip import state_and_params

    ns = (46,) if quick else (46, 200)
    dts = (2e-9, 1e-9) if quick else (2e-9, 1e-9, 2.5e-10)
    seeds = 2 if quick else 3
    t_end = 2e-8 if quick else None
    quantities = ("total_power_W", "centre_power_density_W_cm3")
    rows = []
    for n in ns:
        for dtm in dts:
            sc = scenes.get("leader-tip", n=n, seed=0, dt_max=dtm)
            vals, walls, steps = {k: [] for k in quantities}, [], []
            for seed in range(seeds):
                state, params = state_and_params(sc, jax.random.PRNGKey(seed))
                t0 = time.perf_counter()
                res = simulate(sc, params, state=state, t_end=t_end)
                jax.block_until_ready(res.state.positions)
                walls.append(time.perf_counter() - t0)
                out = B.leader_tip_quantities(sc, res, 0.01, params)
                for k in quantities:
                    vals[k].append(out[k])
                steps.append(out["steps_per_particle"])
            # seed 0 includes the compile: the wall time is the median over the later seeds
            wall = float(np.median(walls[1:])) if len(walls) > 1 else walls[0]
            rows.append({"n": n, "dt_max": dtm, "wall_s": wall, "first_wall_s": walls[0],
                         "steps": steps, "values": vals,
                         "mean": {k: float(np.mean(v)) for k, v in vals.items()},
                         "std": {k: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
                                 for k, v in vals.items()}})
    ref_row = min((r for r in rows if r["n"] == max(ns)), key=lambda r: r["dt_max"])
    charts = {}
    for k in quantities:
        pts = []
        for r in rows:
            refv = ref_row["mean"][k]
            err = abs(r["mean"][k] - refv) / abs(refv) if refv else float("nan")
            pts.append(_point(f"n={r['n']} dt_max={r['dt_max']:g}", r["wall_s"], err, n=r["n"],
                              dt_max=r["dt_max"], mean=r["mean"][k], std=r["std"][k],
                              seed_spread=r["std"][k] / abs(refv) if refv else float("nan"),
                              is_reference=r is ref_row))
        charts[k] = finish_chart(pts, f"leader tip: {k}", "relative difference from the finest setting's mean")
    return {"quantities": charts, "rows": rows, "seeds": seeds, "t_end": t_end,
            "reference": {"n": ref_row["n"], "dt_max": ref_row["dt_max"]},
            "cut": (f"n in {list(ns)}, dt_max in {list(dts)}, {seeds} seeds: larger n (1000, 5000) "
                    "and more seeds are in scripts/leader_tip_convergence.py; the reference is the "
                    "finest setting run here, not a converged solution")}


# =============================================================================================
# 6. streamer (from the recorded benchmark runs)
# =============================================================================================
def _streamer_label(name, run) -> str:
    r = run["resolution"]
    cap = r.get("mesh_h_max_m")
    return (f"{r['spacing_m'] * 1e3:g} mm, mesh {r['mesh'][0]}"
            + (f", cap {cap * 1e6:.0f} um" if cap else "") + f", dt {r['dt_max_s'] * 1e12:g} ps")


def section_streamer(quick: bool, path: str | None = None) -> dict:
    """Charts of max|E| and L at the last common 1-ns output against wall time (see the
    module docstring); runs that did not reach it are left out (listed)."""
    runs = B.load_json(path or B.bench_path("streamer_case1.json")).get("runs", {})
    runs = {k: v for k, v in runs.items() if v.get("case", 1) == 1 and v.get("wall_s")}
    if not runs:
        return {"note": "no finished case-1 runs in docs/benchmarks/streamer_case1.json"}
    t_at = 16
    done = {k: v for k, v in runs.items() if any(p["t_ns"] == t_at for p in v["per_ns"])}
    ref_name = min(done, key=lambda k: (done[k]["resolution"]["spacing_m"],
                                        done[k]["resolution"]["dt_max_s"]))
    def at(v):
        """max|E| [MV/m] averaged over t_at - 1 .. t_at ns (it oscillates as the head crosses the
        ion lattice rows) and L [mm] at t_at."""
        ser = v["series_0p1ns"]
        t = np.asarray(ser["t_ns"])
        sel = (t >= t_at - 1 - 1e-9) & (t <= t_at + 1e-9)
        L = next(p for p in v["per_ns"] if p["t_ns"] == t_at)["length_mm"]
        return {"max_field_MV_m": float(np.mean(np.asarray(ser["max_field_V_m"])[sel])) / 1e6,
                "length_mm": L}

    ref = at(done[ref_name])
    charts = {}
    for q, key in (("max_field", "max_field_MV_m"), ("length", "length_mm")):
        pts = []
        for name, v in done.items():
            val = at(v)[key]
            pts.append(_point(_streamer_label(name, v), v["wall_s"], abs(val / ref[key] - 1.0),
                              run=name, value=val, spacing_m=v["resolution"]["spacing_m"],
                              particles=v["particles_live_start_end"][0],
                              is_reference=name == ref_name))
        # the front among the compared runs (the reference, error 0 by definition, last)
        pts.sort(key=lambda p: p["is_reference"])
        chart = finish_chart([p for p in pts if not p["is_reference"]],
                             f"streamer case 1: {q} at {t_at} ns",
                             f"relative difference from the finest run ({ref_name})")
        chart["points"] = pts
        charts[q] = chart
    return {"quantities": charts, "reference": ref_name, "t_ns": t_at,
            "left_out": sorted(set(runs) - set(done)),
            "cut": ("the recorded runs (scripts/streamer_case1.py); the reference is the finest "
                    "run, not a converged solution: its own error is unknown")}


# =============================================================================================
# cost per physics option
# =============================================================================================
def count_eqns(jaxpr) -> int:
    """Equations of a jaxpr, counting the bodies of scan / while / cond / pjit recursively."""
    total = 0
    for eqn in jaxpr.eqns:
        total += 1
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None and hasattr(inner, "eqns"):
                    total += count_eqns(inner)
                elif hasattr(sub, "eqns"):
                    total += count_eqns(sub)
    return total


def step_cost(scene, flops: bool = False) -> dict:
    """jaxpr equation count (and XLA cost-analysis flops of the lowered, un-compiled step if
    ``flops``) of one step of ``scene`` at its initial state."""
    from jaxspark.step import make_step

    stepper = make_step(scene)
    state = scene.initial_state()
    params = scene.default_params()
    nbrs = stepper.neighbors(state)
    closed = jax.make_jaxpr(stepper.step_fn)(state, params, nbrs)
    out = {"jaxpr_eqns": count_eqns(closed.jaxpr), "particles": int(state.positions.shape[0])}
    if flops:
        ca = stepper.step.lower(state, params, nbrs).cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        out["flops"] = float(ca.get("flops", float("nan"))) if ca else float("nan")
    return out


def physics_scenes() -> dict:
    """The avalanche scene (2d, electrons + 2 ion species, 192 + 2 x 400 particles) with its
    physics switched on one option at a time; "full" has everything."""
    import dataclasses

    import jaxspark.scenes as scenes
    from jaxspark.scene import Transport

    base = scenes.get("avalanche", n_per_axis=8)

    def with_electron(sc, **tr):
        sp = list(sc.species)
        sp[0] = dataclasses.replace(sp[0], transport=dataclasses.replace(sp[0].transport, **tr))
        return sc.replace(species=tuple(sp))

    drift = base.replace(chemistry=None)
    out = {
        "drift only": drift,
        "drift + diffusion": with_electron(drift, diffusion="morrow_lowke"),
        "drift + space charge": drift.replace(space_charge=True,
                                              solver=dataclasses.replace(base.solver, field_kernel="cubic")),
        "chemistry only": with_electron(base, motion="immobile"),
        "drift + chemistry": base,
    }
    full = with_electron(base, diffusion="morrow_lowke").replace(
        space_charge=True, energy=True, solver=dataclasses.replace(base.solver, field_kernel="cubic"))
    out["full"] = full
    _ = Transport
    return out


def section_cost(quick: bool) -> dict:
    rows = {}
    for name, sc in physics_scenes().items():
        rows[name] = step_cost(sc, flops=True)
    return {"rows": rows, "scene": "avalanche (n_per_axis=8), one option at a time"}


# =============================================================================================
# stability probes (asserted in tests/test_stability.py, mapped by section_stability)
# =============================================================================================
_JIT_CACHE: dict = {}
ATTACH_FIELD = 20e5  # V/m: attachment dominates (nu_a = 5.2e7 1/s at N = 2.5e25 m^-3)


def chemistry_amplification(method: str, z: float, substeps: int = 20, dtype=jnp.float64) -> float:
    """Per-substep amplification |n_e(dt)/n_e(0)|^(1/substeps) of pure two- and three-body
    attachment (linear decay n_e' = -nu_a n_e) at nu_a h = z per substep. Exact: e^-z;
    explicit Euler: |1 - z| (unstable beyond z = 2); L-stable paths: < 1 for every z."""
    from jaxspark.chemistry import air, get_mechanism, integrate

    mech = get_mechanism("air_morrow_lowke")
    N = 2.5e25
    nu = float(air.morrow_lowke(ATTACH_FIELD, N).attachment_frequency)
    keep = ("attachment2", "attachment3")
    params = {nm: jnp.asarray(0.0 if nm in keep else -1000.0, dtype) for nm in mech.reaction_names}
    n0 = jnp.asarray([[1e15, 1e15, 0.0]], dtype)
    kw = {"substeps": substeps} if method in ("euler", "rosenbrock", "exponential") else {}
    key = ("chem", method, substeps, jnp.dtype(dtype).name)
    if key not in _JIT_CACHE:
        _JIT_CACHE[key] = jax.jit(lambda n, dt, p: integrate(mech, n, ATTACH_FIELD, N, 300.0, dt, p,
                                                             method=method, **kw))
    y = _JIT_CACHE[key](n0, jnp.asarray(substeps * z / nu if kw else z / nu, dtype), params)
    ratio = abs(float(np.asarray(y)[0, 0])) / 1e15
    return ratio ** (1.0 / (substeps if kw else 1))


def dielectric_amplification(scheme: str, dt_over_tau: float, radius_cells: float = 4.0) -> float:
    """One explicit-Euler transport stage of the dielectric-relaxation ball at dt = x tau: the
    interior net charge density ratio rho(dt)/rho(0). Theory: explicit 1 - x (unstable beyond
    x = 2), semi-implicit 1/(1 + x) (stable for every x)."""
    import jaxspark.scenes as scenes
    from jaxspark.scenes.validation import interior_charge_density
    from jaxspark.step import make_step, transport_stage

    sc = scenes.get("dielectric-relaxation", radius_cells=radius_cells, drift_scheme=scheme,
                    integrator="euler", dt_fixed=1e-12)
    tau = sc.analytic(0.0)["tau"]
    st = sc.initial_state()
    params = sc.default_params()
    stp = make_step(sc)
    env = stp.environment(st, params, stp.neighbors(st))
    new, _ = _jit_transport(sc)(st, env, params, jnp.asarray(dt_over_tau * tau))
    return interior_charge_density(sc, new) / interior_charge_density(sc, st)


_TRANSPORT_CACHE: dict = {}


def _jit_transport(scene):
    from jaxspark.step import transport_stage

    if scene not in _TRANSPORT_CACHE:
        _TRANSPORT_CACHE[scene] = jax.jit(lambda s, e, p, tau: transport_stage(scene, s, e, p, tau))
    return _TRANSPORT_CACHE[scene]


LINEAR_MOBILITY = 0.0438  # m^2/(V s)
LINEAR_GRADIENT = 1e12  # V/m^2: E = g x, electrons converge at k = mu g = 4.38e10 1/s


def _linear_drift_scene(cfl: float = 0.25):
    from jaxspark import units
    from jaxspark.scene import ParticleSpecies, Safety, Scene, Solver, Transport
    from jaxspark.scenes.validation import UniformPlasma

    e = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=LINEAR_MOBILITY))
    return Scene(name="linear-drift", geometry="2d", domain=((-1.0, 1.0), (-1.0, 1.0)),
                 species=(e,), initial=UniformPlasma(1e-4, (1e14,), (((-5e-4, 5e-4), (-5e-4, 5e-4)),)),
                 space_charge=False, solver=Solver(field_kernel=None, safety=Safety(cfl=cfl)),
                 t_end=1.0)


def linear_drift_growth(dt_k: float | None, n_steps: int = 30, h: float | None = None,
                        cfl: float = 0.25, size: float = 2e-4) -> dict:
    """Explicit drift x' = -mu E(x) in the converging linear field E = g x (stagnation point at
    0, contraction rate k = mu g) through the step's own transport stage and dt limiter.

    dt_k = k dt fixed (None: dt from the scene's CFL limiter dt = cfl h / max|v| each step).
    Euler multiplies x by 1 - k dt: bounded iff k dt <= 2. With h = the cloud half-size L (the
    flow's length scale), the CFL number of the outermost particle |v| dt / h equals k dt: explicit
    drift is stable up to CFL 2. Under the CFL limiter k dt = cfl h / max|x|, so the cloud
    contracts until max|x| ~ cfl h / 2 and then stays there (bounded, period-2 oscillation):
    CFL does not guard a stagnation point, it bounds the overshoot by ~cfl h. Returns the ratio max|x|(end)/max|x|(0), max|x|(end) and the dt's."""
    from jaxspark.state import make_state
    from jaxspark.step import Env, dt_limits

    h = size if h is None else h  # h = the cloud's half-size = the flow's length scale |v|/|dv/dx|
    sc = _linear_drift_scene(cfl)
    k = LINEAR_MOBILITY * LINEAR_GRADIENT
    xs = np.linspace(-size, size, 9)
    pos = np.stack([xs, np.zeros_like(xs)], 1)
    st = make_state(pos, np.ones(len(xs)), geometry="2d", h=h)
    params = sc.default_params()
    move = _jit_transport(sc)

    def env_of(s):
        E = LINEAR_GRADIENT * s.positions
        n = s.positions.shape[0]
        one = jnp.ones((n,), E.dtype)
        return Env(E=E, E_abs=jnp.linalg.norm(E, axis=1), number_density=one, volume=one,
                   densities=jnp.zeros((n, 1), E.dtype), rate_dielectric=0 * one, nbrs=None)

    limits = jax.jit(lambda s, e, p: dt_limits(sc, s, e, p, jnp.inf))
    x0 = float(np.max(np.abs(pos[:, 0])))
    dts = []
    for _ in range(n_steps):
        env = env_of(st)
        dt = dt_k / k if dt_k is not None else float(jnp.min(limits(st, env, params)))
        dts.append(dt)
        st, _ = move(st, env, params, jnp.asarray(dt))
    x1 = float(np.max(np.abs(np.asarray(st.positions)[:, 0])))
    return {"ratio": x1 / x0, "max_abs_x": x1, "k_dt": [d * k for d in dts], "h": h, "cfl": cfl}


def softened_pair(alpha: float, d: float) -> dict:
    """Two equal charges q = 1e-15 C at distance d (3d) with the paper's softening alpha:
    field |E| = q / (4 pi eps0 (d^2 + alpha^2)) <= q / (4 pi eps0 alpha^2) and pair energy
    U = q^2 arctan(alpha/d) / (4 pi eps0 alpha) <= q^2 pi / (8 pi eps0 alpha): both bounded for
    alpha > 0, both ~ 1/d^2, 1/d as alpha -> 0. Returns |E|, U, and the alpha bounds."""
    from jaxspark.field import electric_field, electric_potential
    from jaxspark.units import EPS0

    q = 1e-15
    x = jnp.asarray([[0.0, 0.0, 0.0], [d, 0.0, 0.0]])
    qs = jnp.asarray([q, q])
    E = np.asarray(electric_field(x, qs, softening=alpha))
    phi = np.asarray(electric_potential(x, qs, softening=alpha))
    c = q / (4 * math.pi * EPS0)
    return {"E": float(np.linalg.norm(E[0])), "U": float(q * phi[0]),
            "E_bound": c / alpha**2 if alpha > 0 else math.inf,
            "U_bound": q * c * math.pi / (2 * alpha) if alpha > 0 else math.inf}


def tree_error(theta: float, n: int = 2000, seed: int = 11) -> dict:
    """Median and 99th percentile relative field error of the tree against the direct sum on a
    3d uniform cube (1 mm) of mixed charges (3:1 positive), as tests/test_tree.py."""
    from jaxspark.field import electric_field
    from jaxspark.field import tree as T

    rng = np.random.default_rng(seed)
    x = rng.random((n, 3)) * 1e-3
    q = rng.uniform(0.5, 1.5, n) * 1e-15 * np.where(rng.random(n) < 0.75, 1.0, -1.0)
    Ed = np.asarray(electric_field(x, q))
    # leaves of 8 (as tests/test_tree.py): the shipped 32 leave N = 2000 nearly all near field
    p99, med = _field_errors(T.tree_electric_field(x, q, theta=theta, leaf_size=8), Ed)
    return {"median": med, "p99": p99}


def sph_density_noise(eta: float, n_side: int = 24, jitter: float = 0.3, seed: int = 0) -> float:
    """Relative RMS deviation of the SPH density (cubic kernel, support 2h, h = eta x spacing)
    from the true number density 1/spacing^2 on a jittered 2d lattice (interior particles,
    more than 2h + 2 spacings from the edge). With h below the spacing (eta < ~0.6) a particle
    sees only itself: density = w(0) ~ 1/(pi h^2) x 10/7, error >> 1 (and noisy)."""
    from jaxspark import sph
    from jaxspark.neighbors import neighbor_pairs

    rng = np.random.default_rng(seed)
    g = np.arange(n_side, dtype=float)
    X, Y = np.meshgrid(g, g, indexing="ij")
    x = np.stack([X.ravel(), Y.ravel()], 1) + jitter * rng.uniform(-0.5, 0.5, (n_side**2, 2))
    x = x * 1e-5
    h = eta * 1e-5
    nb = neighbor_pairs(x, 2 * h, geometry="2d")
    dens = np.asarray(sph.density(jnp.asarray(x), jnp.full((len(x),), h), nb.idx, geometry="2d"))
    margin = (2 * eta + 2) * 1e-5
    inner = np.all((x > x.min(0) + margin) & (x < x.max(0) - margin), axis=1)
    return float(np.sqrt(np.mean((dens[inner] * 1e-10 - 1.0) ** 2)))


def float32_stiff_chemistry(dtype, rtol: float, P: int = 8, max_steps: int = 4096,
                            dt: float = 1e-11) -> dict:
    """Kvaerno5 on P random air_morrow_lowke conditions (scripts/bench_chemistry.py, seed 2)
    over dt at rtol (atol = rtol 1e-4, internal units): the fraction of particles that fail
    (hit max_steps or non-finite), the max relative error against scipy Radau (rtol 1e-10) and
    that error over rtol (a solver that meets its tolerance stays within ~10 rtol)."""
    from jaxspark.chemistry import get_mechanism, integrate

    MECH = get_mechanism(B.CHEM_MECHANISM)
    n0, E = B.chem_conditions(P, seed=2)
    ref = B.chem_radau_block(n0, E, dt)
    y, stats = integrate(MECH, jnp.asarray(n0, dtype), jnp.asarray(E, dtype), B.CHEM_N_GAS, B.CHEM_T_GAS,
                            dt, method="kvaerno5", rtol=rtol, atol=rtol * 1e-4, throw=False,
                            max_steps=max_steps, return_stats=True)
    y = np.asarray(y, float)
    steps = np.asarray(stats["num_steps"])
    fail = (steps >= max_steps) | ~np.all(np.isfinite(y), axis=1)
    err = np.max(np.abs(y - ref) / np.abs(ref), axis=1)
    emax = float(np.where(np.isfinite(err), err, np.inf).max())
    return {"dtype": jnp.dtype(dtype).name, "rtol": rtol, "fail_fraction": float(fail.mean()),
            "max_error": emax, "error_over_rtol": emax / rtol, "num_steps": steps.tolist()}


def section_stability(quick: bool) -> dict:
    zs = (0.5, 1.0, 1.5, 1.9, 2.1, 3.0, 10.0, 100.0, 1000.0)
    chem = {m: [chemistry_amplification(m, z, substeps=20 if m == "euler" else 1) for z in zs]
            for m in ("euler", "rosenbrock", "exponential")}
    xs = (0.5, 1.0, 1.5, 1.9, 2.1, 3.0, 5.0) if not quick else (1.5, 2.5)
    diel = {s: [dielectric_amplification(s, x) for x in xs] for s in ("explicit", "semi_implicit")}
    kdts = (0.5, 1.5, 1.9, 2.1, 2.5) if not quick else (1.8, 2.2)
    lin = [linear_drift_growth(k, n_steps=20)["ratio"] ** (1 / 20) for k in kdts]
    cfl = linear_drift_growth(None, n_steps=40)
    alphas = (1e-4, 1e-5, 1e-6, 1e-7, 0.0)
    soft = [softened_pair(a, 1e-9) for a in alphas]
    thetas = (0.3, 0.5, 0.7, 1.0) if not quick else (0.5, 1.0)
    tree = [tree_error(t) for t in thetas]
    etas = (0.3, 0.5, 0.7, 1.0, 1.3, 1.6) if not quick else (0.5, 1.3)
    sph_noise = [sph_density_noise(e) for e in etas]
    return {"chemistry": {"z": list(zs), "amplification": chem, "theory_euler_limit": 2.0},
            "dielectric": {"dt_over_tau": list(xs), "amplification": diel, "theory_limit": 2.0},
            "linear_drift": {"k_dt": list(kdts), "amplification": lin, "theory_limit": 2.0,
                             "cfl_run": cfl},
            "softening": {"alpha": list(alphas), "d": 1e-9, "rows": soft},
            "tree": {"theta": list(thetas), "rows": tree, "bound_p99": 1e-2},
            "sph": {"eta": list(etas), "noise": sph_noise, "bound": 0.05}}


# =============================================================================================
# figures
# =============================================================================================
def _chart_axes(ax, chart, groupkey="method"):
    pts = chart["points"]
    groups: dict = {}
    for p in pts:
        groups.setdefault(p.get(groupkey, p["label"].split()[0]), []).append(p)
    for g, ps in groups.items():
        ok = [p for p in ps if np.isfinite(p["wall_s"]) and np.isfinite(p["error"])]
        ax.plot([p["wall_s"] for p in ok], [max(p["error"], ERROR_FLOOR) for p in ok], "o",
                label=str(g), alpha=0.8)
        for p in ok:
            ax.annotate(p["label"].replace(str(g), "").strip(), (p["wall_s"], max(p["error"], ERROR_FLOOR)),
                        fontsize=6, xytext=(3, 2), textcoords="offset points")
    _front_and_axes(ax, chart, "wall time (s)", chart["error"])


def _front_and_axes(ax, chart, xlabel, ylabel):
    fr = [chart["points"][i] for i in chart["pareto"]]
    ax.plot([p["wall_s"] for p in fr], [max(p["error"], ERROR_FLOOR) for p in fr], "k--",
            lw=1, label="Pareto front", drawstyle="steps-post")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(chart["title"], fontsize=9)
    ax.legend(fontsize=7)


def _save(fig, figdir: str, name: str) -> str:
    path = os.path.join(figdir, name)
    fig.savefig(path, dpi=120)
    return path


def figures(out: dict, figdir: str) -> list:
    from matplotlib.figure import Figure

    os.makedirs(figdir, exist_ok=True)
    written = []
    ch = out.get("charts", {})
    for name in ("field", "transport", "chemistry"):
        if name not in ch:
            continue
        subs = [ch[name]] + list((ch[name].get("problems") or {}).values())
        fig = Figure(figsize=(6.5 * len(subs), 4.5), layout="constrained")
        for ax, c in zip(np.atleast_1d(fig.subplots(1, len(subs))), subs):
            _chart_axes(ax, c, groupkey="method")
        written.append(_save(fig, figdir, f"speed_accuracy_{name}.png"))
    if ch.get("precision", {}).get("problems"):
        probs = ch["precision"]["problems"]
        fig = Figure(figsize=(5.0 * len(probs), 4.3), layout="constrained")
        for ax, c in zip(np.atleast_1d(fig.subplots(1, len(probs))), probs.values()):
            _chart_axes(ax, c, groupkey="dtype")
        failed = ch["precision"]["failed"]
        if failed:
            fig.suptitle("float32 failures: " + "; ".join(f"{p['label']}: {p['failed'][:60]}"
                                                          for p in failed), fontsize=7)
        written.append(_save(fig, figdir, "speed_accuracy_precision.png"))
    if "leader" in ch:
        qs = ch["leader"]["quantities"]
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        for ax, (k, c) in zip(np.atleast_1d(fig.subplots(1, len(qs))), qs.items()):
            for n in sorted({p["n"] for p in c["points"]}):
                ps = [p for p in c["points"] if p["n"] == n and not p["is_reference"]]
                line = ax.plot([p["wall_s"] for p in ps], [max(p["error"], ERROR_FLOOR) for p in ps],
                               "o", label=f"n={n}: difference from reference")[0]
                ax.plot([p["wall_s"] for p in ps], [p["seed_spread"] for p in ps], "_", ms=14,
                        mew=2, color=line.get_color(), label=f"n={n}: seed std / |reference|")
                for p in ps:
                    ax.annotate(f"dt_max={p['dt_max']:g}", (p["wall_s"], max(p["error"], ERROR_FLOOR)),
                                fontsize=6, xytext=(3, 2), textcoords="offset points")
            ref = [p for p in c["points"] if p["is_reference"]][0]
            ax.axvline(ref["wall_s"], color="grey", lw=0.8, ls=":",
                       label=f"reference n={ref['n']} dt_max={ref['dt_max']:g} (spread {ref['seed_spread']:.2g})")
            _front_and_axes(ax, c, "wall time per run (s)", "relative to the reference mean")
            ax.set_ylim(bottom=1e-5)
        written.append(_save(fig, figdir, "speed_accuracy_leader.png"))
    if "quantities" in ch.get("streamer", {}):
        qs = ch["streamer"]["quantities"]
        fig = Figure(figsize=(11, 4.2), layout="constrained")
        for ax, (k, c) in zip(np.atleast_1d(fig.subplots(1, len(qs))), qs.items()):
            ps = [p for p in c["points"] if not p["is_reference"]]
            ax.plot([p["wall_s"] for p in ps], [max(p["error"], ERROR_FLOOR) for p in ps], "o")
            for p in ps:
                ax.annotate(p["label"], (p["wall_s"], max(p["error"], ERROR_FLOOR)), fontsize=6,
                            xytext=(3, 2), textcoords="offset points")
            ref = [p for p in c["points"] if p["is_reference"]][0]
            ax.axvline(ref["wall_s"], color="grey", lw=0.8, ls=":", label=f"reference: {ref['label']}")
            _front_and_axes(ax, c, "wall time of the run to 16 ns (s, shared 2-core machine)",
                            "relative to the finest run")
            ax.set_ylim(1e-2, 1.5)
        written.append(_save(fig, figdir, "speed_accuracy_streamer.png"))
    if "cost" in out:
        rows = out["cost"]["rows"]
        fig = Figure(figsize=(8, 3.6), layout="constrained")
        a1, a2 = fig.subplots(1, 2)
        names = list(rows)
        eq = [rows[k]["jaxpr_eqns"] for k in names]
        fl = [rows[k].get("flops", np.nan) for k in names]
        a1.barh(names, eq)
        a1.set_xlabel("jaxpr equations of one step")
        a2.barh(names, fl)
        a2.set_xscale("log")
        a2.set_xlabel("XLA cost-analysis flops of one step (log)")
        for i, (e, f) in enumerate(zip(eq, fl)):
            a1.annotate(str(e), (e, i), fontsize=7, va="center")
            a2.annotate(f"{f:.3g}", (f, i), fontsize=7, va="center")
        a2.set_yticklabels([])
        fig.suptitle(out["cost"]["scene"], fontsize=9)
        written.append(_save(fig, figdir, "step_cost_per_physics.png"))
    if "stability" in out:
        written.append(stability_figure(out["stability"], os.path.join(figdir, "stability_map.png")))
    return written


def stability_figure(s: dict, path: str) -> str:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 7), layout="constrained")
    ax = fig.subplots(2, 3).ravel()
    c = s["chemistry"]
    for m, a in c["amplification"].items():
        ax[0].plot(c["z"], a, "o-", label=m)
    ax[0].plot(c["z"], np.abs(1 - np.asarray(c["z"])), "k:", label="|1 - z| (Euler theory)")
    ax[0].set(xscale="log", yscale="log", xlabel="rate x substep z", ylabel="amplification per substep",
              title="chemistry: attachment")
    d = s["dielectric"]
    for m, a in d["amplification"].items():
        ax[1].plot(d["dt_over_tau"], np.abs(a), "o-", label=m)
    ax[1].plot(s["linear_drift"]["k_dt"], s["linear_drift"]["amplification"], "s--",
               label="linear converging drift (k dt)")
    ax[1].set(xlabel="dt / tau  (or k dt)", ylabel="|amplification| per step", yscale="log",
              title="transport: dielectric relaxation / CFL")
    so = s["softening"]
    al = [a if a > 0 else 1e-9 for a in so["alpha"]]
    ax[2].plot(al, [r["E"] for r in so["rows"]], "o-", label=f"|E| at d = {so['d']:g} m")
    ax[2].plot(al[:-1], [r["E_bound"] for r in so["rows"][:-1]], "k:", label="q/(4 pi eps0 alpha^2)")
    ax[2].set(xscale="log", yscale="log", xlabel="softening alpha (m) (leftmost: alpha = 0)",
              ylabel="|E| (V/m)", title="softening -> 0: close encounter")
    t = s["tree"]
    ax[3].plot(t["theta"], [r["p99"] for r in t["rows"]], "o-", label="99th pct")
    ax[3].plot(t["theta"], [r["median"] for r in t["rows"]], "s-", label="median")
    ax[3].axhline(t["bound_p99"], color="k", ls=":", label="bound (1e-2)")
    ax[3].set(yscale="log", xlabel="theta", ylabel="relative field error", title="tree opening angle")
    sp = s["sph"]
    ax[4].plot(sp["eta"], sp["noise"], "o-")
    ax[4].axhline(sp["bound"], color="k", ls=":", label="bound (5 %)")
    ax[4].set(yscale="log", xlabel="h / spacing", ylabel="density rel. RMS error", title="SPH neighbours")
    f = s.get("float32")
    if f:
        labels = list(f)
        ax[5].bar(labels, [f[k]["error_over_rtol"] for k in labels])
        for i, k in enumerate(labels):
            ax[5].annotate(f"{max(f[k]['num_steps'])} steps", (i, f[k]["error_over_rtol"]), fontsize=7,
                           ha="center", va="bottom")
        ax[5].axhline(10.0, color="k", ls=":", label="bound 10 rtol")
        ax[5].set(yscale="log", ylabel="max error / rtol", title="Kvaerno5 stiff chemistry, float32")
        ax[5].tick_params(axis="x", labelsize=7, rotation=20)
    for a in ax:
        for x in ([2.0] if a in (ax[0], ax[1]) else []):
            a.axvline(x, color="r", lw=0.8, ls="--")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    return path


# =============================================================================================
def main(argv=None) -> int:
    ap = B.parser(__doc__, B.bench_path("speed_accuracy.json"), sections=",".join(SECTIONS))
    ap.add_argument("--replot", action="store_true", help="only redraw the figures from the json")
    ap.add_argument("--merge", action="store_true",
                    help="update the sections run into an existing json instead of starting anew")
    ap.add_argument("--out-dir", default=ROOT, help="writes OUT/docs/benchmarks/speed_accuracy.json "
                                                     "and OUT/docs/figures/*.png")
    args = ap.parse_args(argv)
    sections = [s for s in args.sections.split(",") if s]
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise SystemExit(f"--sections: unknown {bad}; expected some of {SECTIONS}")
    jdir = os.path.join(args.out_dir, "docs", "benchmarks")
    path = os.path.join(jdir, "speed_accuracy.json") if args.out_dir != ROOT else args.out
    if args.replot:
        written = figures(B.load_json(path), os.path.join(args.out_dir, "docs", "figures"))
        print(f"wrote {len(written)} figures", flush=True)
        return 0
    out = {"description": __doc__.splitlines()[0], "charts": {}, "section_wall_s": {},
           "float32_points": {}}
    if args.merge and os.path.exists(path):
        out = B.load_json(path)
    out.update(machine=B.machine(), timing_statistic=B.STATISTIC, repeats=max(args.repeat, B.MIN_REPEAT),
               quick=args.quick)
    out["sections"] = sorted(set(out.get("sections", [])) | set(sections), key=SECTIONS.index)
    for s in sections:
        t0 = time.perf_counter()
        if s in ("field", "transport", "chemistry"):
            fn = {"field": section_field, "transport": section_transport,
                  "chemistry": section_chemistry}[s]
            out["charts"][s], out["float32_points"][s] = fn(args.quick, args.repeat)
        elif s == "leader":
            out["charts"]["leader"] = section_leader(args.quick, args.repeat)
        elif s == "streamer":
            out["charts"]["streamer"] = section_streamer(args.quick)
        elif s == "cost":
            out["cost"] = section_cost(args.quick)
        elif s == "stability":
            out["stability"] = section_stability(args.quick)
            out["stability"]["float32"] = {
                f"{dt} rtol {r:g}": float32_stiff_chemistry(getattr(jnp, dt), r)
                for dt, r in (("float64", 1e-10), ("float32", 1e-10), ("float32", 1e-4))}
        out["section_wall_s"][s] = time.perf_counter() - t0
        print(f"[speed_accuracy] {s}: {out['section_wall_s'][s]:.1f} s", flush=True)
    if "precision" in out["sections"]:
        probs: dict = {}
        f32 = [p for v in out["float32_points"].values() for p in v]
        for p in f32:
            if "failed" not in p:
                probs.setdefault(p["label"].split()[0], []).append(p)
        out["charts"]["precision"] = {
            "problems": {k: finish_chart(v, f"{k}: float32 against float64",
                                         out["charts"].get(k, {}).get("error", "error"))
                         for k, v in probs.items()},
            "failed": [p for p in f32 if "failed" in p]}
    out["total_wall_s"] = sum(out["section_wall_s"].values())
    B.write_json(path, out, indent=1)
    written = figures(out, os.path.join(args.out_dir, "docs", "figures"))
    print(f"wrote {path} and {len(written)} figures", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
