"""Convergence of the leader-tip case with the number of model particles (issue 6).

For n in {46, 200, 1000, 5000} and 8 seeds each (seed s: ``state_and_params(scene,
PRNGKey(s))``, one scene and one compilation per n, runs sequential):
- the initial condition: the fitted central charge Q_c / Q_tip and the relative RMS field
  residual of the fit (jaxspark.scenes.leader_tip.fit_central_charge);
- the run to the paper's steady state (criteria (a) and (b), ``steady_state_stop``) or t_end:
  total power (W and erg/s, mean over the steady-state window of the observables), mean power
  density in the centre ball (``--centre-radius`` about the tip; W/cm^3 and erg/(s cm^3);
  jaxspark.diagnostics.centre_power_density), maximum particle speed (cm/s), maximum and
  minimum net charge density (C/m^3, jaxspark.diagnostics.charge_density_extremes), steps per
  particle, the maximum ion temperature, stop reason and wall time.
A run that would exceed ``--budget-s`` is skipped and recorded as such; the json is rewritten
after each n. ``--timings`` times ``jaxspark run leader-tip`` in a fresh process (n = 46 to
steady state; one n = 1e4 run cut at ``--t-end-large``) and merges that into the json.
Writes docs/benchmarks/leader_tip.json (mean, spread, values, machine description) and
docs/figures/leader_tip_convergence.png. Timings on a shared machine are noisy.

    python scripts/leader_tip_convergence.py [--n 46 200 1000 5000] [--seeds 8]
        [--max-seeds 5000=4] [--t-end T] [--budget-s 1500] [--initial-only] [--replot]
    python scripts/leader_tip_convergence.py --timings [--t-end-large 5e-9]
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = B.ROOT
run_quantities = B.leader_tip_quantities


def share_neighbor_list(scene, states):
    """Make jaxspark.run use one neighbour list for every run of ``scene`` (returns an undo
    function). The list's cutoff (2 max h) is static pytree data, so the per-run list that
    ``iterate`` allocates differs from seed to seed and recompiles the whole chunk for every
    seed (20-60 s each here). One list covering all seeds' states (the ensemble's
    ``_allocate_common``: same cutoff rule with the largest h, capacity for every member) keeps
    one compilation per n; the kernel is zero beyond its support, so the larger cutoff changes
    no sum. Overflow is still checked and reallocated by ``iterate``."""
    import jaxspark.run as jrun
    from jaxspark.ensemble import _allocate_common

    if not scene.needs_neighbors:
        return lambda: None
    common = _allocate_common(scene, list(states), 1.0)
    original = jrun.make_step

    def make_step(sc):
        stepper = original(sc)
        return stepper._replace(neighbors=lambda state: common) if sc is scene else stepper

    jrun.make_step = make_step

    def undo():
        jrun.make_step = original

    return undo


def stats(values):
    v = np.asarray([x for x in values if isinstance(x, (int, float)) and np.isfinite(x)], float)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "n": int(v.size)}


def figure(results: dict, path: str) -> None:
    from matplotlib.figure import Figure

    keys = [("fit_charge_ratio", "Q_c / Q_tip"), ("fit_rel_rms", "fit rel. RMS field error"),
            ("total_power_W", "total power (W)"),
            ("centre_power_density_W_cm3", "centre power density (W/cm$^3$)"),
            ("max_speed_cm_s", "max speed (cm/s)"),
            ("max_charge_density_C_m3", "max charge density (C/m$^3$)"),
            ("ion_temperature_max_K", "max ion temperature (K)"),
            ("steps_per_particle", "steps per particle")]
    keys = [k for k in keys if any(results[n]["stats"].get(k[0], {}).get("n") for n in results)]
    fig = Figure(figsize=(4.0 * min(3, len(keys)), 3.2 * ((len(keys) + 2) // 3)),
                 layout="constrained")
    axes = np.atleast_1d(fig.subplots((len(keys) + 2) // 3, min(3, len(keys)))).ravel()
    ns = sorted(results, key=int)
    for ax, (k, label) in zip(axes, keys):
        st = [results[n]["stats"].get(k, {"mean": None, "std": None}) for n in ns]
        m = [x["mean"] for x in st]
        sd = [x["std"] for x in st]
        ok = [i for i, x in enumerate(m) if x is not None]
        x = [int(ns[i]) for i in ok]
        ax.errorbar(x, [m[i] for i in ok], yerr=[sd[i] for i in ok], fmt="o-", capsize=3)
        ax.set_xscale("log")
        ax.set_xlabel("model particles n")
        ax.set_ylabel(label)
    for ax in axes[len(keys):]:
        ax.set_visible(False)
    done = ", ".join(f"n={n}: {results[n].get('runs_completed', '?')} runs" for n in ns)
    fig.suptitle(f"leader tip at the steady state: mean and sample std over seeds ({done})",
                 fontsize=9)
    fig.savefig(path, dpi=120)


PAPER = {"total_power_erg_s": 2.7e12, "centre_power_density_erg_s_cm3": 7.9e12,
         "max_speed_cm_s": 4.6e8, "steps_per_particle": 160,
         "source": "docs/paper.md section 3.3 (n = 46, t = 1.25e-7 s)"}


def _write(path: str, out: dict) -> None:
    B.write_json(path, out, with_machine=False, indent=1)


_load = B.load_json


def timings(args) -> dict:
    """Wall time of ``jaxspark run leader-tip`` as a user runs it (a fresh process: imports,
    scene build, compilation, run to its stop criterion, H5MD output), for n = 46 and for one
    n = 1e4 run (cut at ``--t-end-large``, recorded)."""
    import resource
    import subprocess
    import tempfile

    from jaxspark import io as jio

    exe = os.path.join(os.path.dirname(sys.executable), "jaxspark")
    out = {}
    cases = [("n46_to_steady_state", ["--n", "46"]),
             ("n10000", ["--n", "10000", "--t-end", repr(args.t_end_large)])]
    for name, extra in cases:
        with tempfile.TemporaryDirectory() as tmp:
            h5 = os.path.join(tmp, "run.h5")
            cmd = [exe, "run", "leader-tip", *extra, "--no-progress", "--out", h5]
            t0 = time.perf_counter()
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            proc = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            row = {"command": " ".join(["jaxspark", *cmd[1:-1], "run.h5"]),
                   "wall_s_including_startup_and_compile": wall,
                   "cpu_s_user_plus_sys": cpu, "load_average_1min_after": os.getloadavg()[0],
                   "exit_code": proc.returncode}
            if proc.returncode == 0:
                traj = jio.read_h5md(h5)
                info = traj.run_info
                row.update(stop_reason=info.get("stop_reason"),
                           run_wall_s_in_file=info.get("wall_time_s"),
                           final_step=int(traj.step[-1]), final_time_s=float(traj.time[-1]))
                summ = subprocess.run([exe, "summary", h5], capture_output=True, text=True)
                if summ.returncode == 0:
                    d = json.loads(summ.stdout)
                    for k in ("observables_final", "observable_units", "file"):
                        d.pop(k, None)
                    row["summary"] = d  # what `jaxspark summary run.h5` printed
            else:
                row["stderr_tail"] = proc.stderr[-600:]
            out[name] = row
            print(json.dumps({name: row}), flush=True)
    return out


def main(argv=None) -> int:
    ap = B.parser(__doc__, B.bench_path("leader_tip.json"))
    ap.add_argument("--n", type=int, nargs="+", default=[46, 200, 1000, 5000])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--max-seeds", type=str, nargs="*", default=[],
                    help="per-n caps, e.g. 5000=4 (recorded in the json)")
    ap.add_argument("--t-end", type=float, default=None)
    ap.add_argument("--budget-s", type=float, default=1500.0,
                    help="wall-time budget for the runs; a run that would not fit is skipped "
                         "(recorded)")
    ap.add_argument("--centre-radius", type=float, default=0.01, help="m (default 1 cm)")
    ap.add_argument("--initial-only", action="store_true")
    ap.add_argument("--timings", action="store_true",
                    help="only time the CLI runs (n = 46 to steady state, one n = 1e4 run) and "
                         "merge them into the --json file")
    ap.add_argument("--t-end-large", type=float, default=5e-9,
                    help="t_end [s] of the timed n = 1e4 run")
    ap.add_argument("--field-method", default=None,
                    help="override the scene's field_method ('direct', 'tree', 'auto')")
    ap.add_argument("--seed-start", type=int, default=0,
                    help="first seed (with --merge: add seeds to an n already in the json)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the --json file's results for the n not run now (a study in parts)")
    ap.add_argument("--replot", action="store_true",
                    help="only redraw the figure from the existing --json file")
    ap.add_argument("--json", dest="out", help="alias of --out")
    ap.add_argument("--fig", default=os.path.join(ROOT, "docs", "figures", "leader_tip_convergence.png"))
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.seeds = [46], 2
    if args.replot:
        figure(_load(args.out)["results"], args.fig)
        print(f"wrote {args.fig}")
        return 0
    if args.timings:
        old = _load(args.out)
        old["timings"] = {"machine": B.machine(), **timings(args),
                          "note": "shared 2-core machine, other jobs running: noisy"}
        _write(args.out, old)
        print(f"wrote timings to {args.out}")
        return 0
    caps = {int(k): int(v) for k, v in (c.split("=") for c in args.max_seeds)}

    import jaxspark.scenes as scenes
    from jaxspark.scenes.leader_tip import avalanche_zone, fit_central_charge, state_and_params

    simulate = None
    if not args.initial_only:
        from jaxspark.run import simulate
    t_start = time.perf_counter()
    results: dict = {}
    zone0 = avalanche_zone(scenes.get("leader-tip").initial.physics)
    old = _load(args.out)
    out = {
        "description": ("leader-tip convergence with n (mean and sample std over seeds); each run "
                        "stops at the paper's steady state (criteria (a) and (b)) or t_end"),
        "machine": B.machine(),
        "config": {"n": args.n, "seeds": args.seeds, "max_seeds": caps, "t_end": args.t_end,
                   "budget_s": args.budget_s, "centre_radius_m": args.centre_radius,
                   "centre": "ball of radius centre_radius_m about the tip",
                   "initial_only": args.initial_only,
                   "method": "sequential simulate() per seed, one scene (one compile) per n; "
                             "seed s: state_and_params(scene, PRNGKey(s))"},
        "initial_condition": {"tip_charge_C": zone0.charge, "tip_radius_m": zone0.tip_radius,
                              "breakdown_V_m": zone0.breakdown, "r_i_m": zone0.r_i,
                              "r_edge_m": zone0.r_edge, "q_pos_C": zone0.q_pos,
                              "max_net_charge_density_C_m3": float(zone0.rho_q.max())},
        "paper": PAPER,
        "results": results,
    }
    if "timings" in old:
        out["timings"] = old["timings"]
    if args.merge and "results" in old:
        results.update({k: v for k, v in old["results"].items()})  # n run now: replaced below
        for k, v in old.get("config", {}).items():  # keep notes such as study_parts
            out["config"].setdefault(k, v)
        out["config"]["parts"] = old.get("config", {}).get("parts", []) + [
            {"n": args.n, "seeds": args.seeds, "max_seeds": caps, "budget_s": args.budget_s,
             "date": out["machine"]["date"]}]
    for n in args.n:
        rows = []
        t0 = time.perf_counter()
        over = {} if args.field_method is None else {"field_method": args.field_method}
        sc = scenes.get("leader-tip", n=n, seed=0, **over)  # one scene (one compile) per n
        zone = avalanche_zone(sc.initial.physics)
        build_s = time.perf_counter() - t0
        last_wall = None
        failures = 0
        n_seeds = min(args.seeds, caps.get(n, args.seeds))
        seeds = list(range(args.seed_start, args.seed_start + n_seeds))
        prepared = {seed: state_and_params(sc, jax.random.PRNGKey(seed)) for seed in seeds}
        undo = share_neighbor_list(sc, [st for st, _ in prepared.values()])
        if args.merge and str(n) in old.get("results", {}):  # keep the other seeds' rows
            rows = [r for r in old["results"][str(n)]["rows"] if r["seed"] not in seeds]
        for seed in seeds:
            t0 = time.perf_counter()
            state, params = prepared[seed]
            q_c = sc.external.charge * float(np.exp(params["log_external"]))
            sample = sc.initial.sample(jax.random.PRNGKey(seed))
            fit = fit_central_charge(zone, sample.positions, sample.charges, sample.h,
                                     softening=sc.solver.softening,
                                     tip_softening=sc.external.softening,
                                     kernel=sc.solver.field_kernel)
            row = {"seed": seed, "field_method": sc.solver.field_method, "build_s": build_s if seed == seeds[0] else time.perf_counter() - t0,
                   "fit_charge_C": q_c, "fit_charge_ratio": q_c / zone.charge,
                   "fit_rel_rms": fit.rel_rms}
            if simulate is not None:
                elapsed = time.perf_counter() - t_start
                if failures >= 2:
                    row["run"] = "skipped (two failures at this n)"
                elif elapsed > args.budget_s or (last_wall is not None
                                                 and elapsed + last_wall > args.budget_s):
                    row["run"] = "skipped (time budget)"
                else:
                    t1 = time.perf_counter()
                    try:
                        res = simulate(sc, params, t_end=args.t_end, state=state,
                                       stop=sc.make_stop())
                        row.update(run_quantities(sc, res, args.centre_radius, params))
                        row["wall_s"] = last_wall = time.perf_counter() - t1
                    except Exception as exc:  # noqa: BLE001 -- recorded, the study goes on
                        failures += 1
                        row["run"] = f"failed: {type(exc).__name__}: {exc}"
            rows.append(row)
            print(json.dumps({"n": n, **row}), flush=True)
        undo()
        keys = {k for r in rows for k, v in r.items()
                if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "seed"}
        rows.sort(key=lambda r: r["seed"])
        ran = sum("wall_s" in r for r in rows)
        results[str(n)] = {"runs_completed": ran, "seeds_attempted": len(rows), "rows": rows,
                           "stats": {k: stats([r.get(k) for r in rows]) for k in sorted(keys)}}
        out["total_wall_s"] = time.perf_counter() - t_start
        _write(args.out, out)  # after each n: a cut-short study keeps what ran
    figure(results, args.fig)
    print(f"wrote {args.out} and {args.fig}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
