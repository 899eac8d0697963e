"""Gradients through rollouts: the leader-tip study and the cost benchmark.

Sections (``--section``, default all; each adds its block to docs/benchmarks/grad.json):

- ``study``: leader tip (n = 46, fixed dt = 1 ns, T = 3000 steps = 3 us): sensitivity of the
  power time series, |dP_t / dtheta| / |P_t| for theta = (log mobility, log tip charge),
  against rollout length (jacfwd: one pass gives every t); where it stops matching central
  differences; the e-folding rate once it explodes; the time-averaged loss with gradient
  windows W against the finite-difference slope of the 8-member ensemble mean (what a fit of
  statistics needs). Figure docs/figures/grad_norm_vs_length.png.
- ``dtmode``: leader tip with adaptive steps (CFL safety 0.01, t_end = 1 us, before the first
  particle reaches the tip at ~1.5 us): gradients of the time-averaged power and of the final
  mean velocity with dt differentiated (adaptive), dt frozen (stop-gradient), fixed dt,
  against central differences of the adaptive simulate and of a 16x finer fixed-dt run (the
  ODE's derivative); and a scan of the loss along theta_0 (smoothness).
- ``cost``: gradient time / forward time and compiled temporary memory against T = 100 ...
  10000 steps (leader tip, fixed dt), checkpoint none / step / sqrt, and jacfwd (P = 2).
  Figure docs/figures/grad_cost.png.
- ``crossover``: forward (jacfwd) against reverse (grad) time per gradient for P = 2 and 13
  parameters on the avalanche scene (rosenbrock chemistry, reverse-differentiable): the count
  where reverse mode wins (jaxspark.calibrate.FORWARD_MAX_PARAMS).

Timings are wall-clock on a shared machine (noisy; the machine description is in the JSON).
Run: /work/venv/bin/python scripts/bench_grad.py [--section study] [--quick]
"""

from __future__ import annotations

import dataclasses
import json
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
OUT_JSON = B.bench_path("grad.json")
FIG_DIR = B.FIG_DIR


def field_profile() -> dict:
    """Where reverse mode spends its time: CPU ms of the leader tip's self field (n = 46, axisym
    rings, cubic-smeared) forward, reverse (grad of sum E^2) and forward-mode (jvp), with and
    without the field's own per-block jax.checkpoint (direct_sum(checkpoint=...))."""
    from jaxspark.field.direct import direct_sum
    from jaxspark.field.pair import resolve_pair_model

    sc = leader_tip()
    st = sc.initial_state()
    x, h, q = st.positions, st.h, st.counts * 1.602176634e-19
    model = resolve_pair_model("axisym", 0.0, "cubic")
    out = {}
    for ck in (True, False):
        def L(x, ck=ck):
            E = direct_sum(model, x, x, q, 0.0, kind="field", source_h=h, target_h=h, checkpoint=ck)
            return jnp.sum(E * E)
        f = B.timed(jax.jit(L), x, repeat=20).cpu_median_s
        g = B.timed(jax.jit(jax.grad(L)), x, repeat=20).cpu_median_s
        j = B.timed(jax.jit(lambda x, L=L: jax.jvp(L, (x,), (jnp.ones_like(x),))), x, repeat=20).cpu_median_s
        key = "block_checkpoint" if ck else "no_block_checkpoint"
        out[key] = {"forward_cpu_ms": 1e3 * f, "grad_cpu_ms": 1e3 * g, "jvp_cpu_ms": 1e3 * j,
                    "grad_over_forward": g / f, "jvp_over_forward": j / f}
    return out


def leader_tip(**kw):
    from jaxspark import scenes

    return scenes.get("leader-tip", **kw)


def power_series_fn(scene, state, params, schedule, window=None, checkpoint="step",
                    names=("time", "dt", "power", "mean_velocity")):
    """theta (log mobility, log tip charge) -> observables dict of the schedule rollout."""
    from jaxspark import calibrate as cal

    ss = cal.schedule_scene(scene, schedule)
    t_stop = jnp.asarray(schedule.t_stop)
    nb = None
    if ss.needs_neighbors:
        from jaxspark.step import make_step

        nb = make_step(ss).neighbors(state, 2.0)

    def f(theta):
        p = dict(params)
        p["log_mobility"] = params["log_mobility"] + theta[0]
        p["log_external"] = params["log_external"] + theta[1]
        _, _, obs = cal.schedule_rollout(ss, state, p, t_stop, nb, checkpoint=checkpoint,
                                         gradient_window=window, observables=names)
        return obs

    return f


# =============================================================================================
def section_study(quick: bool) -> dict:
    from jaxspark import calibrate as cal

    dt = 1e-9
    T = 1000 if quick else 3000
    sc = leader_tip()
    state = sc.initial_state()
    params = sc.default_params()
    sch = cal.make_schedule(sc, T * dt, dt=dt)
    f = power_series_fn(sc, state, params, sch)
    th = jnp.zeros(2)
    series = jax.jit(lambda th: f(th)["power"])
    P = np.asarray(series(th))
    J = np.asarray(jax.jit(jax.jacfwd(series))(th))
    t = np.asarray(sch.t_stop)
    S = np.linalg.norm(J, axis=1) / np.abs(P)
    out = {"scene": "leader-tip n=46 (net model), fixed dt = 1 ns",
           "params": ["log_mobility.net", "log_external (tip charge)"], "n_steps": T}
    # central differences of the whole series (two step sizes)
    fd_err = {}
    for h in (1e-4, 1e-6):
        fd = np.stack([(np.asarray(series(th.at[i].add(h))) - np.asarray(series(th.at[i].add(-h))))
                       / (2 * h) for i in range(2)], axis=1)
        fd_err[h] = np.linalg.norm(J - fd, axis=1) / np.maximum(np.linalg.norm(J, axis=1), 1e-300)
    err = np.minimum(fd_err[1e-4], fd_err[1e-6])
    bad = np.nonzero(err > 1e-3)[0]
    first_bad = int(bad[0]) if bad.size else None
    # e-folding rate over the explosive part (relative sensitivity above 10)
    logS = np.log(np.maximum(S, 1e-300))
    expl = np.nonzero(S > 10.0)[0]
    rate = None
    if expl.size > 10:
        i0 = int(expl[0])
        A = np.vstack([t[i0:], np.ones(T - i0)]).T
        rate = float(np.linalg.lstsq(A, logS[i0:], rcond=None)[0][0])
    idx = np.unique(np.round(np.geomspace(1, T, 25)).astype(int) - 1)
    out["series"] = {"step": (idx + 1).tolist(), "time_s": t[idx].tolist(),
                     "power_W": P[idx].tolist(), "relative_sensitivity": S[idx].tolist(),
                     "fd_rel_error_h1e-4": fd_err[1e-4][idx].tolist(),
                     "fd_rel_error_h1e-6": fd_err[1e-6][idx].tolist()}
    out["first_step_fd_mismatch_gt_1e-3"] = first_bad
    out["time_fd_mismatch_s"] = None if first_bad is None else float(t[first_bad])
    out["first_step_sensitivity_gt_10"] = int(expl[0]) + 1 if expl.size else None
    out["efold_rate_per_s"] = rate
    out["efold_time_s"] = None if not rate else 1.0 / rate
    # time-averaged loss L_T = mean_{t <= T} P_t / P_0 scale: gradient vs T
    cum = np.cumsum(J, axis=0) / np.arange(1, T + 1)[:, None]
    cumP = np.cumsum(P) / np.arange(1, T + 1)
    out["time_average"] = {"step": (idx + 1).tolist(),
                           "relative_gradient": (np.linalg.norm(cum, axis=1)[idx]
                                                 / np.abs(cumP[idx])).tolist()}
    # ensemble of 8 random placements: windowed gradients vs FD of the ensemble mean
    M = 4 if quick else 8
    keys = jax.random.split(jax.random.PRNGKey(123), M)
    states = [sc.initial_state(k) for k in keys]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)

    def mean_loss_fn(window):
        def one(theta, st):
            ff = power_series_fn(sc, st, params, sch, window=window, names=("time", "dt", "power"))
            return jnp.mean(ff(theta)["power"])

        return lambda theta: jax.vmap(lambda st: one(theta, st))(stacked)

    L0 = mean_loss_fn(None)
    Lm = jax.jit(L0)
    base = np.asarray(Lm(th))
    h = 0.05
    fd_big = np.array([(np.mean(np.asarray(Lm(th.at[i].add(h)))) - np.mean(np.asarray(Lm(th.at[i].add(-h)))))
                       / (2 * h) for i in range(2)])
    scale = float(np.mean(base))
    wins = {}
    for W in ([30, 100, 300] if quick else [30, 100, 300, 1000]) + [None]:
        g = np.asarray(jax.jit(jax.jacfwd(mean_loss_fn(W)))(th))  # (M, 2)
        gm = g.mean(axis=0)
        wins["full" if W is None else str(W)] = {
            "mean_gradient_rel": (gm / scale).tolist(),
            "member_spread_rel": (g.std(axis=0, ddof=1) / scale).tolist(),
            "rel_error_vs_fd_of_mean": float(np.linalg.norm(gm - fd_big) / np.linalg.norm(fd_big)),
        }
    out["ensemble_windows"] = {"members": M, "loss": "mean power over the run, ensemble mean",
                               "fd_step_log": h, "fd_of_mean_rel": (fd_big / scale).tolist(),
                               "windows": wins}
    _fig_study(out, t, S, err, cum, cumP)
    return out


def _fig_study(out, t, S, err, cum, cumP):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogy(t * 1e6, S, label="|dP_t/dθ| / |P_t| (final-time loss)")
    ax[0].semilogy(t * 1e6, np.linalg.norm(cum, axis=1) / np.abs(cumP),
                   label="time-averaged loss")
    ax[0].set_xlabel("rollout length t (µs)")
    ax[0].set_ylabel("relative gradient norm")
    ax[0].legend(fontsize=8)
    ax[0].set_title("leader tip, n = 46, dt = 1 ns")
    ax[1].semilogy(t * 1e6, np.maximum(err, 1e-17))
    ax[1].axhline(1e-3, color="k", lw=0.5)
    ax[1].set_xlabel("rollout length t (µs)")
    ax[1].set_ylabel("rel. error vs central differences")
    fig.tight_layout()
    os.makedirs(FIG_DIR, exist_ok=True)
    fig.savefig(os.path.join(FIG_DIR, "grad_norm_vs_length.png"), dpi=120)
    plt.close(fig)


# =============================================================================================
def section_dtmode(quick: bool) -> dict:
    import jaxspark
    from jaxspark import calibrate as cal
    from jaxspark.scene import Safety

    sc0 = leader_tip()
    sc = sc0.replace(solver=dataclasses.replace(sc0.solver, safety=Safety(cfl=0.01)))
    state = sc.initial_state()
    params = sc.default_params()
    t_end = 1.0e-6
    frozen = cal.make_schedule(sc, t_end, dt_mode="frozen", state=state)
    adaptive = cal.make_schedule(sc, t_end, dt_mode="adaptive", state=state)
    n = frozen.n_steps
    dt_fixed = t_end / n
    fixed = cal.make_schedule(sc, t_end, dt=dt_fixed)
    fine = cal.make_schedule(sc, t_end, dt=dt_fixed / 16)

    def losses(schedule):
        f = power_series_fn(sc, state, params, schedule)

        def g(theta):
            o = f(theta)
            # the row that reached t_end (adaptive: later rows are inactive repeats)
            hit = jnp.argmax(o["time"] >= t_end * (1 - 1e-12))
            active = jnp.arange(o["time"].shape[0]) <= hit
            mean_p = jnp.sum(jnp.where(active, o["power"] * o["dt"], 0.0)) / t_end
            return jnp.stack([mean_p / 1e3, o["mean_velocity"][hit, 1] / 1e3])

        return g

    th = jnp.zeros(2)
    res = {"scene": "leader-tip n=46, CFL safety 0.01, t_end = 1 us", "n_adaptive_steps": n,
           "losses": ["time-averaged power / kW", "final z mean velocity / (km/s)"],
           "jacobian_rows": "loss, columns: (log mobility, log tip charge)"}
    jac, val = {}, {}
    for name, schd in (("adaptive", adaptive), ("frozen", frozen), ("fixed", fixed),
                       ("fine", fine)):
        g = losses(schd)
        jac[name] = np.asarray(jax.jit(jax.jacfwd(g))(th))
        val[name] = np.asarray(jax.jit(g)(th))

    def sim_losses(theta):
        p = dict(params)
        p["log_mobility"] = params["log_mobility"] + theta[0]
        p["log_external"] = params["log_external"] + theta[1]
        sc1 = sc.replace(observe_every=1, chunk_steps=100)
        r = jaxspark.simulate(sc1, p, t_end=t_end, state=state)
        o = {k: np.asarray(v) for k, v in r.observables.items()}
        return np.array([np.sum(o["power"] * o["dt"]) / t_end / 1e3,
                         o["mean_velocity"][-1, 1] / 1e3])

    fd_sim = {}
    for h in (1e-3, 1e-5):
        fd_sim[h] = np.stack([(sim_losses(th.at[i].add(h)) - sim_losses(th.at[i].add(-h)))
                              / (2 * h) for i in range(2)], axis=1)
    fine_f = jax.jit(losses(fine))
    fd_fine = np.stack([(np.asarray(fine_f(th.at[i].add(1e-5))) - np.asarray(fine_f(th.at[i].add(-1e-5))))
                        / 2e-5 for i in range(2)], axis=1)

    def rel(a, b):
        return float(np.linalg.norm(a - b) / np.linalg.norm(b))

    res["values"] = {k: v.tolist() for k, v in val.items()}
    res["jacobians"] = {k: v.tolist() for k, v in jac.items()}
    res["fd_simulate"] = {str(h): v.tolist() for h, v in fd_sim.items()}
    res["fd_fine"] = fd_fine.tolist()
    res["rel_diff"] = {
        "adaptive_vs_fd_simulate_h1e-5": rel(jac["adaptive"], fd_sim[1e-5]),
        "adaptive_vs_fd_simulate_h1e-3": rel(jac["adaptive"], fd_sim[1e-3]),
        "frozen_vs_fd_simulate_h1e-5": rel(jac["frozen"], fd_sim[1e-5]),
        "frozen_vs_fd_simulate_h1e-3": rel(jac["frozen"], fd_sim[1e-3]),
        "adaptive_vs_fine": rel(jac["adaptive"], jac["fine"]),
        "frozen_vs_fine": rel(jac["frozen"], jac["fine"]),
        "fixed_vs_fine": rel(jac["fixed"], jac["fine"]),
        "fine_jacfwd_vs_fine_fd": rel(jac["fine"], fd_fine),
        "value_fixed_vs_fine": rel(val["fixed"], val["fine"]),
        "value_adaptive_vs_fine": rel(val["adaptive"], val["fine"]),
    }
    # smoothness along theta_0: max |second difference| / max |value| on a grid of step 2e-3
    s = np.linspace(-0.02, 0.02, 9 if quick else 21)
    scan = {"adaptive_simulate": np.array([sim_losses(jnp.array([x, 0.0])) for x in s])}
    fz = jax.jit(losses(frozen))
    scan["frozen"] = np.array([np.asarray(fz(jnp.array([x, 0.0]))) for x in s])
    fx = jax.jit(losses(fixed))
    scan["fixed"] = np.array([np.asarray(fx(jnp.array([x, 0.0]))) for x in s])
    res["loss_scan"] = {"theta0": s.tolist()}
    for k, v in scan.items():
        d2 = np.abs(np.diff(v, 2, axis=0))
        res["loss_scan"][k] = {"values": v.tolist(),
                               "max_second_difference_rel": (d2.max(axis=0) / np.abs(v).max(axis=0)).tolist()}
    return res


# =============================================================================================
COST_TS: list = []  # --T (cost section rollout lengths), empty: the defaults


def section_cost(quick: bool) -> dict:
    from jaxspark import calibrate as cal

    dt = 1e-9
    sc = leader_tip()
    state = sc.initial_state()
    params = sc.default_params()
    Ts = COST_TS or ([100, 300, 1000] if quick else [100, 300, 1000, 3000, 10000])
    prof = field_profile()
    print(json.dumps({"field_profile": prof}), flush=True)
    rows = []
    for T in Ts:
        sch = cal.make_schedule(sc, T * dt, dt=dt)
        row = {"T": T}
        for ck in ("none", "step", "sqrt"):
            if ck == "none" and T > 3000:
                continue
            f = power_series_fn(sc, state, params, sch, checkpoint=ck, names=("time", "dt", "power"))
            loss = lambda th, f=f: jnp.mean(f(th)["power"]) / 1e6  # noqa: E731
            th = jnp.zeros(2)
            if ck == "step":
                fwd = jax.jit(loss)
                _t = B.timed(fwd, th)
                c_f, r_f, u_f = _t.compile_s, _t.median_s, _t.cpu_median_s
                row["forward_s"], row["forward_cpu_s"] = r_f, u_f
                row["forward_compile_s"] = c_f
                jf = jax.jit(jax.jacfwd(loss))
                _t = B.timed(jf, th)
                c_j, r_j, u_j = _t.compile_s, _t.median_s, _t.cpu_median_s
                row["jacfwd_s"], row["jacfwd_cpu_s"] = r_j, u_j
                row["jacfwd_over_forward"] = r_j / r_f
                row["jacfwd_over_forward_cpu"] = u_j / u_f
                row["jacfwd_temp_MiB"] = jf.lower(th).compile().memory_analysis().temp_size_in_bytes / 2**20
            g = jax.jit(jax.grad(loss))
            comp = g.lower(th).compile()
            row[f"grad_{ck}_temp_MiB"] = comp.memory_analysis().temp_size_in_bytes / 2**20
            _t = B.timed(comp, th)
            c_g, r_g, u_g = _t.compile_s, _t.median_s, _t.cpu_median_s
            row[f"grad_{ck}_s"], row[f"grad_{ck}_cpu_s"] = r_g, u_g
        for ck in ("none", "step", "sqrt"):
            if f"grad_{ck}_s" in row:
                row[f"grad_{ck}_over_forward"] = row[f"grad_{ck}_s"] / row["forward_s"]
                row[f"grad_{ck}_over_forward_cpu"] = row[f"grad_{ck}_cpu_s"] / row["forward_cpu_s"]
        row["load_average"] = list(os.getloadavg())
        rows.append(row)
        print(json.dumps(row), flush=True)
    _fig_cost(rows)
    # memory scaling exponents (fit log mem = a log T + b)
    def slope(key):
        pts = [(r["T"], r[key]) for r in rows if key in r and r[key] > 0]
        if len(pts) < 2:
            return None
        x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
        return float(np.polyfit(x, y, 1)[0])

    return {"scene": "leader-tip n=46, fixed dt = 1 ns, loss = mean power", "params": 2,
            "rows": rows, "field_profile": prof,
            "note": ("*_over_forward: wall-clock ratios; *_over_forward_cpu: ratios of process CPU "
                     "time (robust to other users of the shared machine)."),
            "memory_exponent": {k: slope(f"grad_{k}_temp_MiB")
                                for k in ("none", "step", "sqrt")}}


def _fig_cost(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for ck in ("none", "step", "sqrt"):
        T = [r["T"] for r in rows if f"grad_{ck}_s" in r]
        ax[0].loglog(T, [r[f"grad_{ck}_over_forward_cpu"] for r in rows if f"grad_{ck}_s" in r], "o-",
                     label=f"grad, checkpoint={ck}")
        ax[1].loglog(T, [r[f"grad_{ck}_temp_MiB"] for r in rows if f"grad_{ck}_s" in r], "o-",
                     label=f"grad, checkpoint={ck}")
    T = [r["T"] for r in rows]
    ax[0].loglog(T, [r["jacfwd_over_forward_cpu"] for r in rows], "s--", label="jacfwd (P = 2)")
    ax[0].axhline(4, color="k", lw=0.5)
    ax[0].set_xlabel("steps T")
    ax[0].set_ylabel("CPU time / forward CPU time")
    ax[0].legend(fontsize=8)
    ax[1].set_xlabel("steps T")
    ax[1].set_ylabel("compiled temporaries (MiB)")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(FIG_DIR, exist_ok=True)
    fig.savefig(os.path.join(FIG_DIR, "grad_cost.png"), dpi=120)
    plt.close(fig)


# =============================================================================================
def section_crossover(quick: bool) -> dict:
    from jaxspark import calibrate as cal
    from jaxspark import scenes

    sc = scenes.get("avalanche", n_per_axis=1, chemistry_method="rosenbrock",
                    chemistry_substeps=1, t_end=1e-9)
    times = np.arange(1, 6) * 2e-10
    data = [cal.Series("counts", times, np.ones(5), 0.01, species=k, transform="log")
            for k in ("e", "M+", "M-")]
    all_names = cal.param_names(sc)
    rows = []
    for P in ([2] if quick else [2, len(all_names)]):
        names = (["chemistry.ionization", "chemistry.attachment2"] if P == 2 else all_names)
        fit = {n: n for n in names}
        row = {"P": P}
        for mode in ("forward", "reverse"):
            prob = cal.build_problem(sc, data, fit, t_end=1e-9, dt=2e-10, mode=mode)
            th = jnp.asarray(prob.theta0)
            _t = B.timed(prob.vg, th)
            c, r = _t.compile_s, _t.median_s
            row[f"{mode}_s"] = r
            row[f"{mode}_compile_s"] = c
        fwd = jax.jit(lambda th: prob.residuals(th)[0])
        r0 = B.timed(fwd, th).median_s
        row["forward_value_s"] = r0
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"scene": "avalanche n_per_axis=1, rosenbrock chemistry, 5 steps", "rows": rows}
    if len(rows) == 2:
        # linear model: forward-mode time = a + b P; reverse time ~ constant
        (p1, f1), (p2, f2) = [(r["P"], r["forward_s"]) for r in rows]
        b = (f2 - f1) / (p2 - p1)
        a = f1 - b * p1
        rev = float(np.mean([r["reverse_s"] for r in rows]))
        out["crossover_P"] = float((rev - a) / b) if b > 0 else None
    return out


SECTIONS = {"study": section_study, "dtmode": section_dtmode, "cost": section_cost,
            "crossover": section_crossover}


def main(argv=None) -> int:
    ap = B.parser(__doc__, OUT_JSON, sections=",".join(SECTIONS))
    ap.add_argument("--section", action="append", choices=sorted(SECTIONS),
                    help="one section (repeatable; overrides --sections)")
    ap.add_argument("--T", type=int, nargs="*", default=[],
                    help="cost section: rollout lengths (default 100 300 1000 3000 10000)")
    args = ap.parse_args(argv)
    COST_TS[:] = list(args.T)
    sections = args.section or [s for s in args.sections.split(",") if s]
    data = B.load_json(args.out)
    data["description"] = "gradients through rollouts (scripts/bench_grad.py)"
    data["machine"] = B.machine()
    data["timing_statistic"] = B.STATISTIC
    for name in sections:
        t0 = time.perf_counter()
        print(f"== {name}", flush=True)
        data[name] = SECTIONS[name](args.quick)
        data[name]["wall_s"] = time.perf_counter() - t0
        data[name]["machine"] = B.machine()
        B.write_json(args.out, data, indent=1)
        print(json.dumps({k: v for k, v in data[name].items() if k not in ("series", "rows")},
                         default=float)[:3000], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
