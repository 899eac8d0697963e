"""Generate README.md's performance and validation tables from docs/benchmarks/*.json.

The README holds generated blocks between marker comments::

    <!-- tables:begin NAME -->
    ...generated markdown...
    <!-- tables:end NAME -->

This script rewrites the inside of every such block from the json files (idempotent: running
it twice changes nothing). A missing file or key gives "not measured" in the table, never a
crash, so the README can be regenerated while benchmarks are being rewritten.

    python scripts/make_readme_tables.py                       # rewrite README.md in place
    python scripts/make_readme_tables.py --check               # exit 1 if README.md is stale
    python scripts/make_readme_tables.py --measure-validation  # first re-measure the analytic
                                                               # checks -> docs/benchmarks/validation.json

``--measure-validation`` runs a handful of quick analytic checks (a few seconds each, float64)
against the package and writes their tolerance and measured error; the full assertions are in
the tests named in each row. Table names and the files/keys each reads: see ``TABLES``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from typing import Any, Callable, Optional

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "docs", "benchmarks")
README = os.path.join(ROOT, "README.md")
NOT_MEASURED = "not measured"
BLOCK = re.compile(r"(<!-- tables:begin (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- tables:end (?P=name) -->)",
                   re.S)

# The paper's reported numbers (seed/PAPER.md section 3.3), for the leader-tip table.
PAPER = {"total_power_W": 2.7e5, "centre_power_density_W_cm3": 7.9e5, "max_speed_cm_s": 4.6e8,
         "steps_per_particle": 160}


# =============================================================================================
# helpers
# =============================================================================================
def load(name: str, bench: str = BENCH) -> Optional[dict]:
    """docs/benchmarks/NAME as a dict, or None when missing or unreadable."""
    try:
        with open(os.path.join(bench, name)) as fh:
            d = json.load(fh)
        return d if isinstance(d, dict) else None
    except (OSError, ValueError):
        return None


def get(d: Any, *path, default=None):
    """d[path[0]][path[1]]...; default where any step is missing."""
    for p in path:
        if isinstance(d, dict) and p in d:
            d = d[p]
        elif isinstance(d, list) and isinstance(p, int) and -len(d) <= p < len(d):
            d = d[p]
        else:
            return default
    return d


def num(x: Any, digits: int = 3) -> str:
    """A number with ``digits`` significant digits; "–" for None / non-finite / non-numbers."""
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "–"
        if x == 0:
            return "0"
        if 1e-3 <= abs(x) < 1e5:
            return f"{x:.{digits}g}"
        return f"{x:.{max(digits - 1, 0)}e}"
    if x is None:
        return "–"
    return str(x)


def table(header: list, rows: list) -> str:
    if not rows:
        return NOT_MEASURED
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def machine_note(d: Optional[dict], name: str) -> str:
    m = get(d, "machine") or {}
    if not isinstance(m, dict):
        return f"_Source: `docs/benchmarks/{name}`._"
    bits = []
    if "cpu_count" in m:
        bits.append(f"{m['cpu_count']} CPU cores")
    for k in ("backend", "jax_backend"):
        if k in m:
            bits.append(str(m[k]))
            break
    if "jax" in m:
        bits.append(f"jax {m['jax']}")
    if "date" in m:
        bits.append(str(m["date"])[:10])
    load = m.get("load_average") or m.get("load_average_start") or m.get("loadavg")
    if isinstance(load, list) and load:
        bits.append(f"load {num(float(load[0]), 2)}")
    stat = get(d, "timing_statistic")  # files written through scripts/_bench.py
    if stat:
        bits.append(f"times: {stat} of >= {B.MIN_REPEAT} calls after compilation")
    return f"_Source: `docs/benchmarks/{name}` ({', '.join(bits)})._"


def missing(name: str, how: str) -> str:
    return f"{NOT_MEASURED}: `docs/benchmarks/{name}` is missing; make it with `{how}`."


# =============================================================================================
# the tables (each: bench dir -> markdown); TABLES at the bottom names the files and keys
# =============================================================================================
def t_field(bench: str) -> str:
    d = load("field_direct.json", bench)
    if d is None:
        return missing("field_direct.json", "python scripts/bench_field.py")
    rows = []
    for r in get(d, "timings", default=[]) or []:
        if not isinstance(r, dict):
            continue
        rows.append([r.get("geometry", "–"), r.get("dtype", "–"), num(r.get("n")), r.get("softening", "–"),
                     num(r.get("time_s")), num(r.get("pairs_per_s")), num(r.get("fraction_of_peak"), 2)])
    out = [table(["geometry", "dtype", "N", "softening", "time (s)", "pairs/s", "fraction of peak"], rows)]
    targets = get(d, "targets") or {}
    if isinstance(targets, dict) and targets:
        out.append("")
        out.append(table(["target", "goal", "measured"],
                         [[f"`{k}`", num(get(v, "target")), num(get(v, "measured"))]
                          for k, v in targets.items() if isinstance(v, dict)]))
    out.append("")
    out.append(machine_note(d, "field_direct.json"))
    return "\n".join(out)


def extra_sentence(d: dict) -> str:
    """The equal-error ratios of the extra same-run curves at large N (bench_tree --extra-size)."""
    out = ""
    for n, cur in sorted((get(d, "speed_accuracy_extra") or {}).items(), key=lambda kv: float(kv[0])):
        parts = [f"theta {k}, theta_decay {num(cur.get('decay'))}: {num(v.get('tree_s'))} s at median "
                 f"{num(v.get('median'), 2)}, pytreegrav interpolated {num(v.get('pytreegrav_interpolated_s'))} s, "
                 f"ratio {num(v.get('tree_over_pytreegrav_interpolated'))}"
                 for k, v in (cur.get("equal_error_ratios") or {}).items()]
        if parts:
            out += f" At N = {num(float(n))} (a short same-run curve, angles chosen there): " + "; ".join(parts) + "."
    return out


def matched_cell(r: dict, theta, decay) -> str:
    """The row's matched-tree time, with its own angle where it differs from the column's (rows
    kept from an earlier run)."""
    cell = num(r.get("tree_matched_s"))
    rt, rd = r.get("tree_matched_theta"), r.get("tree_matched_theta_decay") or 0.0
    if rt is not None and (rt, rd) != (theta, decay):
        cell += f" (θ={num(rt)}" + (f", theta_decay {num(rd)}" if rd else "") + ")"
    return cell


def t_tree(bench: str) -> str:
    d = load("tree.json", bench)
    if d is None:
        return missing("tree.json", "python scripts/bench_tree.py")
    theta = get(d, "matched", "tree_theta", default=0.5)
    decay = get(d, "matched", "tree_theta_decay", default=0.0) or 0.0
    tlabel = f"θ={num(theta)}" + (f", theta_decay {num(decay)}" if decay else "")
    rows = []
    for r in get(d, "timings", default=[]) or []:
        if not isinstance(r, dict):
            continue
        td, tt = r.get("direct_s"), r.get("tree_s")
        speed = td / tt if isinstance(td, (int, float)) and isinstance(tt, (int, float)) and tt else None
        dcell = num(td) if not r.get("direct_extrapolated") or td is None else f"~{num(td)} (extrap.)"
        mem = get(r, "tree_matched_memory", "total_MiB") or get(r, "tree_memory", "total_MiB")
        rows.append([r.get("geometry", "–"), num(r.get("n")), dcell, num(tt), num(speed),
                     num(get(r, "tree_err", "median"), 2), matched_cell(r, theta, decay),
                     num(get(r, "tree_matched_err", "median"), 2), num(r.get("pytreegrav_s")),
                     num(get(r, "pytreegrav_err", "median"), 2), num(r.get("tree_matched_over_pytreegrav")),
                     num(r.get("jaxfmm_s")), num(mem)])
    out = [f"Time per field evaluation: the tree at the default theta = 0.5 and at {tlabel} "
           f"(median error ~1e-3, the comparison point; the faster of the tree's two curves there), pytreegrav at theta "
           f"{num(get(d, 'matched', 'pytreegrav_theta'))} and jaxfmm at order {num(get(d, 'matched', 'jaxfmm_p'))} "
           f"(both matched to the tree's median error at N = {num(get(d, 'matched', 'matched_at_n', default=10000))}); errors are per-particle "
           "|E - E_direct| / |E_direct| against an exact direct sum (at 2000 sampled targets for large N); "
           "memory: XLA's compiled size of the tree evaluation."
           + (f" On the N = {num(get(d, 'matched', 'matched_at_n'))} curves of the same run, pytreegrav interpolated to the "
              f"tree's median error ({num(get(d, 'matched', 'tree_median'), 2)}) takes "
              f"{num(get(d, 'matched', 'pytreegrav_interpolated_s'))} s: tree / pytreegrav = "
              f"{num(get(d, 'matched', 'tree_over_pytreegrav_interpolated'))}."
              if get(d, "matched", "tree_over_pytreegrav_interpolated") is not None else "")
           + extra_sentence(d), "",
           table(["geometry", "N", "direct (s)", "tree θ=0.5 (s)", "direct / tree", "median err.",
                  f"tree {tlabel} (s)", "median err.", "pytreegrav (s)", "median err.",
                  "tree / pytreegrav", "jaxfmm (s)", "tree memory (MiB)"], rows)]
    et = get(d, "error_table")
    if isinstance(et, dict) and et:
        thetas = sorted({k for v in et.values() if isinstance(v, dict) for k in (v.get("theta") or {})},
                        key=lambda k: float(k) if k.replace(".", "", 1).isdigit() else 0.0)
        erows = [[f"{k} (N = {num(v.get('n'))}, {v.get('softening', '–')})"]
                 + [num(get(v, "theta", t, "p99"), 2) for t in thetas]
                 for k, v in et.items() if isinstance(v, dict)]
        out += ["", "99th-percentile relative error against the direct sum, by opening angle:", "",
                table(["geometry / distribution"] + [f"theta {t}" for t in thetas], erows)]
    cross = get(d, "crossover_n")
    if isinstance(cross, dict):
        out += ["", "Direct/tree crossover of the field alone in this run (N): "
                + ", ".join(f"{k} {num(v)}" for k, v in cross.items() if not isinstance(v, (dict, list)))]
    try:
        auto = json.loads(open(os.path.join(ROOT, "jaxspark", "field", "crossover.json")).read()).get("crossover_n", {})
        out += ["", "What method=\"auto\" uses (`jaxspark/field/crossover.json`): "
                + ", ".join(f"{k} {num(v)}" for k, v in auto.items()) + "."]
    except (OSError, ValueError):
        pass
    if get(d, "crossover_note"):
        out += ["", str(get(d, "crossover_note"))]
    out += ["", machine_note(d, "tree.json")]
    return "\n".join(out)


def t_step(bench: str) -> str:
    d = load("step.json", bench)
    if d is None:
        return missing("step.json", "python scripts/bench_step.py")
    rows = []
    for r in get(d, "rows", default=[]) or []:
        if not isinstance(r, dict):
            continue
        sh = r.get("share") or {}
        rows.append([num(r.get("n")), r.get("method", "–"), num(r.get("step_s")), num(r.get("compile_step_s")),
                     num(sh.get("field"), 2), num(sh.get("sph"), 2), num(sh.get("chemistry"), 2)])
    scene = get(d, "scene")
    head = f"Scene: {scene}.\n\n" if scene else ""
    growth = []
    for m, v in (get(d, "scaling_exponent") or {}).items():
        per = [f"{num(x.get('from_n'))}->{num(x.get('to_n'))}: N^{num(x.get('exponent'), 2)}"
               for x in (get(d, "scaling_exponent_per_interval", m) or []) if isinstance(x, dict)]
        growth.append(f"{m} N^{num(v, 2)} (least squares)" + (f"; per interval {', '.join(per)}" if per else ""))
    tail = ("\n\nCost growth per step, t ~ N^p: " + "; ".join(growth) + ".") if growth else ""
    return head + table(["N", "field method", "step (s)", "compile (s)", "field share", "SPH share",
                         "chemistry share"], rows) + tail + "\n\n" + machine_note(d, "step.json")


def t_chemistry(bench: str) -> str:
    d = load("chemistry.json", bench)
    if d is None:
        return missing("chemistry.json", "python scripts/bench_chemistry.py")
    rows = []
    for r in get(d, "equal_error_speedup", default=[]) or []:
        if not isinstance(r, dict):
            continue
        st = r.get("settings") or {}
        rows.append([r.get("method", "–"), ", ".join(f"{k} {v}" for k, v in st.items()) or "–",
                     num(r.get("err_max"), 2), num(r.get("seconds")), num(r.get("scipy_seconds_same_error")),
                     num(r.get("speedup"))])
    ref = get(d, "reference") or {}
    p = get(d, "sweep", 0, "particles")
    head = (f"{num(p)} particles, one step of {num(get(d, 'problem', 'dt'))} s each, against "
            f"{ref.get('method', 'a reference')} (rtol {num(ref.get('rtol'))}); the scipy time is a "
            "per-particle `solve_ivp` loop at the same error.\n\n") if p else ""
    return head + table(["path", "settings", "max rel. error", "time (s)", "scipy loop (s)", "speed-up"],
                        rows) + "\n\n" + machine_note(d, "chemistry.json")


def t_ensemble(bench: str) -> str:
    d = load("ensemble.json", bench)
    if d is None:
        return missing("ensemble.json", "python scripts/bench_ensemble.py")
    rows = [[num(r.get("members")), num(r.get("ensemble_s")), num(r.get("sequential_s")), num(r.get("speedup")),
             num(r.get("member_steps_per_s")), num(r.get("max_abs_diff_member0_W"), 2)]
            for r in get(d, "rows", default=[]) or [] if isinstance(r, dict)]
    head = f"Scene: {get(d, 'scene', default='–')}, {num(get(d, 'steps'))} steps per member.\n\n"
    goal = get(d, "goal")
    tail = f"\n\nGoal: {goal}." if goal else ""
    return (head + table(["members", "ensemble (s)", "sequential (s)", "speed-up", "member steps/s",
                          "max diff. member 0 (W)"], rows) + tail + "\n\n" + machine_note(d, "ensemble.json"))


def t_grad(bench: str) -> str:
    d = load("grad.json", bench)
    if d is None:
        return missing("grad.json", "python scripts/bench_grad.py")
    rows = []
    for r in get(d, "cost", "rows", default=[]) or []:
        if not isinstance(r, dict):
            continue
        rows.append([num(r.get("T")), num(r.get("forward_s")),
                     f"{num(r.get('jacfwd_over_forward_cpu'), 2)} ({num(r.get('jacfwd_over_forward'), 2)})",
                     f"{num(r.get('grad_step_over_forward_cpu'), 2)} ({num(r.get('grad_step_over_forward'), 2)})",
                     f"{num(r.get('grad_sqrt_over_forward_cpu'), 2)} ({num(r.get('grad_sqrt_over_forward'), 2)})",
                     num(r.get("grad_step_temp_MiB"), 2), num(r.get("grad_sqrt_temp_MiB"), 2)])
    head = f"{get(d, 'cost', 'scene', default='')}.\n\n" if get(d, "cost", "scene") else ""
    head += ("Ratios to the forward rollout in process CPU time (wall-clock ratio in brackets: XLA runs "
             "independent pieces of the forward on both cores, so wall ratios vary with the load).\n\n")
    out = head + table(["steps T", "forward (s)", "jacfwd / forward", "grad (checkpoint step) / forward",
                        "grad (checkpoint sqrt) / forward",
                        "grad temp. memory, step (MiB)", "grad temp. memory, sqrt (MiB)"], rows)
    ef = get(d, "study", "efold_time_s")
    if ef is not None:
        out += (f"\n\nGradient growth of the chaotic leader-tip rollout: sensitivities grow with an "
                f"e-folding time of {num(ef)} s (see docs/gradients.md).")
    return out + "\n\n" + machine_note(d, "grad.json")


def t_neighbors(bench: str) -> str:
    d = load("neighbors.json", bench)
    if d is None:
        return missing("neighbors.json", "python scripts/bench_neighbors.py")
    rows = [[r.get("geometry", "–"), num(r.get("n")), r.get("backend", "–"), num(r.get("pairs")),
             num(r.get("allocate_s")), num(r.get("rebuild_s")), num(r.get("density_s"))]
            for r in get(d, "rows", default=[]) or [] if isinstance(r, dict)]
    return table(["geometry", "N", "backend", "pairs", "allocate (s)", "rebuild (s)", "density sum (s)"],
                 rows) + "\n\n" + machine_note(d, "neighbors.json")


def _mean_std(s: Any) -> str:
    if not isinstance(s, dict) or s.get("mean") is None:
        return "–"
    m, sd, n = s.get("mean"), s.get("std"), s.get("n")
    return f"{num(m)} ± {num(sd, 2)}" + (f" (n={n})" if n else "")


def t_leader(bench: str) -> str:
    d = load("leader_tip.json", bench)
    if d is None:
        return missing("leader_tip.json", "python scripts/leader_tip_convergence.py")
    res = get(d, "results") or {}
    keys = [("total_power_W", "total power (W)"), ("centre_power_density_W_cm3", "centre power density (W/cm^3)"),
            ("max_speed_cm_s", "max speed (cm/s)"), ("steps_per_particle", "steps per particle"),
            ("fit_charge_ratio", "Q_c / Q (fit)"), ("fit_rel_rms", "initial field rms residual")]
    ns = sorted(res, key=lambda k: int(k) if str(k).isdigit() else 0) if isinstance(res, dict) else []
    rows = []
    for label_key, label in keys:
        row = [label, num(PAPER.get(label_key)) if label_key in PAPER else "–"]
        row += [_mean_std(get(res, n, "stats", label_key)) for n in ns]
        rows.append(row)
    if not ns:
        return NOT_MEASURED + ": `docs/benchmarks/leader_tip.json` has no results."
    seeds = get(d, "config", "seeds")
    t_end = get(d, "config", "t_end")
    t_txt = f"t_end = {num(t_end)} s" if t_end is not None else "steady state or the scene's t_end"
    head = f"Mean ± sample std over seeds (n = runs completed), at the end of the run ({t_txt}).\n\n"
    return head + table(["quantity", "paper (n = 46)"] + [f"n = {n}" for n in ns], rows) + "\n\n" + \
        machine_note(d, "leader_tip.json")


def t_speed_accuracy(bench: str) -> str:
    d = load("speed_accuracy.json", bench)
    if d is None:
        return missing("speed_accuracy.json", "python scripts/speed_accuracy.py --quick")
    rows = []
    for name, c in (get(d, "charts") or {}).items():
        if not isinstance(c, dict):
            continue
        subs = [(name, c)] if "points" in c else []
        for sub in ("quantities", "problems"):
            subs += [(f"{name}: {k}", v) for k, v in (c.get(sub) or {}).items() if isinstance(v, dict)]
        for label, ch in subs:
            pts = ch.get("points") or []
            front = [pts[i] for i in ch.get("pareto", []) if isinstance(i, int) and i < len(pts)]
            desc = "; ".join(f"{p.get('label')} ({num(p.get('wall_s'), 2)} s, err {num(p.get('error'), 2)})"
                             for p in front) or "–"
            rows.append([label, str(ch.get("error", "–")), num(len(pts)), desc])
    mode = "quick run" if get(d, "quick") else "full run"
    return (f"Pareto fronts (fastest first) of `scripts/speed_accuracy.py` ({mode}); charts in "
            "`docs/figures/` and notebook 06.\n\n" + table(["study", "error measure", "settings", "Pareto front"], rows)
            + "\n\n" + _defaults_paragraph(d) + "\n\n" + machine_note(d, "speed_accuracy.json"))


#: the shipped default of each chart (jaxspark.scene.Solver / Safety) and the error bound a
#: user would accept there, for the generated "defaults" lines of the speed-accuracy section
_DEFAULTS = {
    "field": ("tree theta=0.5", 1e-2, "Solver.theta = 0.5 (tree above the crossover)"),
    "transport": ("cfl=0.25", 1e-2, "Safety.cfl = 0.25"),
    "chemistry": ("rosenbrock substeps=4", 1e-3, "Solver.chemistry_method = 'rosenbrock', chemistry_substeps = 4"),
}


def _defaults_paragraph(d: dict) -> str:
    """Embedded charts and, per chart, where the shipped default sits against the front."""
    charts = get(d, "charts") or {}
    lines = ["Charts: " + " ".join(f"![{k}](docs/figures/speed_accuracy_{k}.png)"
                                   for k in ("field", "transport", "chemistry", "leader", "precision")), "",
             "Defaults against the charts (generated: the default's point, the cheapest point within the "
             "bound, and whether the default is on the Pareto front):", ""]
    for name, (key, bound, what) in _DEFAULTS.items():
        c = charts.get(name)
        if not isinstance(c, dict) or "points" not in c:
            continue
        subs = [(f"N = {num(c.get('n'))}" if c.get("n") else name, c)]
        subs += [(k, v) for k, v in (c.get("problems") or {}).items() if isinstance(v, dict) and "points" in v]
        for label, ch in subs:
            pts = ch["points"]
            mine = [i for i, p in enumerate(pts) if key in str(p.get("label"))]
            if not mine:
                continue
            i = max(mine, key=lambda j: pts[j].get("particles", 0) or 0)  # the largest n shown
            p = pts[i]
            ok = [q for q in pts if isinstance(q.get("error"), (int, float)) and q["error"] <= bound]
            best = min(ok, key=lambda q: q["wall_s"]) if ok else None
            on = i in ch.get("pareto", [])
            lines.append(f"- {name} ({label}), default {what}: `{p['label']}` {num(p['wall_s'], 2)} s, "
                         f"error {num(p['error'], 2)} ({'on' if on else 'not on'} the front); cheapest within "
                         f"{num(bound)}: " + (f"`{best['label']}` {num(best['wall_s'], 2)} s, error "
                                              f"{num(best['error'], 2)}" if best else "none"))
    return "\n".join(lines)


def t_validation(bench: str) -> str:
    d = load("validation.json", bench)
    if d is None:
        return missing("validation.json", "python scripts/make_readme_tables.py --measure-validation")
    rows = []
    for r in get(d, "checks", default=[]) or []:
        if not isinstance(r, dict):
            continue
        ok = r.get("passed")
        rows.append([r.get("check", "–"), r.get("reference", "–"), num(r.get("tolerance"), 2),
                     num(r.get("measured"), 2), "yes" if ok else ("no" if ok is False else "–"),
                     f"`{r.get('test', '–')}`"])
    return table(["check", "reference", "tolerance", "measured", "within", "related test"], rows) + \
        "\n\n" + machine_note(d, "validation.json")


#: table name -> (function, files read: keys used)
TABLES: dict[str, tuple[Callable[[str], str], str]] = {
    "validation": (t_validation, "validation.json: checks[].{check, reference, tolerance, measured, passed, test}"),
    "field": (t_field, "field_direct.json: timings[].{geometry, dtype, n, softening, time_s, pairs_per_s, "
                       "fraction_of_peak}, targets.*.{target, measured}"),
    "tree": (t_tree, "tree.json: matched.{tree_theta, pytreegrav_theta, jaxfmm_p}, timings[].{geometry, n, "
                     "direct_s, direct_extrapolated, tree_s, tree_err.median, tree_matched_s, "
                     "tree_matched_err.median, tree_matched_memory.total_MiB, pytreegrav_s, pytreegrav_err.median, "
                     "tree_matched_over_pytreegrav, jaxfmm_s}, "
                     "error_table.<geometry/dist>.{n, softening, theta.<theta>.p99}, crossover_n"),
    "step": (t_step, "step.json: scene, rows[].{n, method, step_s, compile_step_s, share.{field, sph, chemistry}}, "
                     "scaling_exponent, scaling_exponent_per_interval"),
    "chemistry": (t_chemistry, "chemistry.json: equal_error_speedup[].{method, settings, err_max, seconds, "
                               "scipy_seconds_same_error, speedup}, reference.{method, rtol}, problem.dt, "
                               "sweep[0].particles"),
    "ensemble": (t_ensemble, "ensemble.json: scene, steps, goal, rows[].{members, ensemble_s, sequential_s, "
                             "speedup, member_steps_per_s, max_abs_diff_member0_W}"),
    "grad": (t_grad, "grad.json: cost.scene, cost.rows[].{T, forward_s, jacfwd_over_forward(_cpu), grad_sqrt_over_forward(_cpu), "
                     "grad_step_over_forward(_cpu), grad_step_temp_MiB, grad_sqrt_temp_MiB}, study.efold_time_s"),
    "neighbors": (t_neighbors, "neighbors.json: rows[].{geometry, n, backend, pairs, allocate_s, rebuild_s, "
                               "density_s}"),
    "leader-tip": (t_leader, "leader_tip.json: config.{seeds, t_end}, results.<n>.stats.<quantity>.{mean, std, n} "
                             "for total_power_W, centre_power_density_W_cm3, max_speed_cm_s, "
                             "steps_per_particle, fit_charge_ratio, fit_rel_rms"),
    "speed-accuracy": (t_speed_accuracy, "speed_accuracy.json: quick, charts.<name>.{error, points[].{label, "
                                         "wall_s, error}, pareto} (and .quantities / .problems sub-charts)"),
}
#: every table also reads the file's machine.{cpu_count, backend|jax_backend, jax, date, load_average}


def render(name: str, bench: str = BENCH) -> str:
    """The markdown of table ``name``; never raises for bad or missing data."""
    if name not in TABLES:
        return f"{NOT_MEASURED}: unknown table {name!r} (known: {', '.join(TABLES)})"
    try:
        return TABLES[name][0](bench).rstrip()
    except Exception as exc:  # noqa: BLE001 -- a malformed file must not break the README
        return f"{NOT_MEASURED}: could not read the data ({type(exc).__name__}: {exc})"


def update(text: str, bench: str = BENCH) -> str:
    """``text`` with every tables block regenerated."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group("name"), bench) + "\n" + m.group(4), text)


# =============================================================================================
# --measure-validation: quick analytic checks -> docs/benchmarks/validation.json
# =============================================================================================
def measure_validation() -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import scipy.integrate as si
    import scipy.special as sp

    from jaxspark import kernels, units
    from jaxspark import chemistry as ch
    from jaxspark.chemistry import air
    from jaxspark.field import electric_field, ellipe, ellipk, field_at

    checks = []

    def add(check, reference, tolerance, measured, test):
        checks.append({"check": check, "reference": reference, "tolerance": float(tolerance),
                       "measured": float(measured), "passed": bool(measured <= tolerance), "test": test})

    # 1. kernels integrate to one (3-D), scipy quad over the support
    worst = 0.0
    for name in ("cubic", "quintic", "wendland_c2", "wendland_c4"):
        k = kernels.get_kernel(name)
        val, _ = si.quad(lambda r: 4 * np.pi * r * r * float(k.w(r, 1.0, 3)), 0.0, float(k.radius(1.0)),
                         epsabs=1e-14, epsrel=1e-14, limit=200)
        worst = max(worst, abs(val - 1.0))
    add("SPH kernels (cubic, quintic, Wendland C2/C4) integrate to 1 in 3-D", "scipy quad", 1e-10, worst,
        "tests/test_kernels.py::test_kernel_normalised_to_1e10")

    # 2. the spline-softened charge is exactly Coulomb beyond the support
    h = 1e-3
    r = np.linspace(2.0001 * h, 20 * h, 64)
    pos = jnp.stack([jnp.zeros((64, 3)), jnp.stack([jnp.asarray(r), jnp.zeros(64), jnp.zeros(64)], 1)], 1)
    ef = jax.vmap(lambda x: electric_field(x, jnp.array([1e-12, 0.0]), kernel="cubic", h=h)[1, 0])(pos)
    coul = 1e-12 * units.COULOMB_CONSTANT / r**2
    add("cubic-softened point charge = Coulomb beyond 2h", "Q / (4 pi eps0 r^2)", 1e-12,
        float(np.max(np.abs(np.asarray(ef) / coul - 1))),
        "tests/test_kernels.py::test_softened_charge_exact_coulomb_beyond_support")

    # 3. complete elliptic integrals (ring fields) against scipy
    m = np.linspace(0.0, 0.999999, 400)
    err = max(float(np.max(np.abs(np.asarray(ellipk(jnp.asarray(m))) / sp.ellipk(m) - 1))),
              float(np.max(np.abs(np.asarray(ellipe(jnp.asarray(m))) / sp.ellipe(m) - 1))))
    add("elliptic integrals K(m), E(m) (AGM)", "scipy.special.ellipk / ellipe", 1e-12, err,
        "tests/test_field_axisym.py::test_ellipke_matches_scipy_to_1e12")

    # 4. ring of charge: field on the axis
    a, z0, Q = 0.7, 0.2, 3e-9
    zs = np.array([-1.0, 0.0, 0.05, 0.6, 3.0])
    E = np.asarray(field_at(jnp.stack([jnp.zeros(5), jnp.asarray(zs)], 1), jnp.array([[a, z0]]), jnp.array([Q]),
                            geometry="axisym"))
    dz = zs - z0
    ref = Q * units.COULOMB_CONSTANT * dz / (dz**2 + a**2) ** 1.5
    add("ring charge, field on the axis (axisym)", "Q z / (4 pi eps0 (z^2 + a^2)^1.5)", 1e-12,
        float(np.max(np.abs(E[:, 1] - ref)) / np.max(np.abs(ref))),
        "tests/test_field_axisym.py::test_ring_on_axis_and_off_axis")

    # 5. breakdown field of dry air (alpha = eta), Morrow-Lowke
    eb = air.breakdown_field(2.5e25)
    add("Morrow–Lowke breakdown field at 2.5e25 m^-3 [kV/cm]", "26.91 kV/cm (alpha = eta)", 0.05,
        abs(eb / 1e5 - 26.91), "tests/test_chemistry_air.py::test_breakdown_field_26_91_kv_per_cm")

    # 6. pure attachment: n_e = n0 exp(-nu_a t), Kvaerno5 and Rosenbrock
    mech = ch.get_mechanism("air_morrow_lowke")
    e_field, dt, n0 = 5e5, 5e-8, 1e12
    nu_a = float(air.morrow_lowke(e_field, 2.5e25).attachment_frequency)
    for method, kw, tol in (("kvaerno5", {}, 1e-6), ("rosenbrock", {"substeps": 64}, 1e-3)):
        out = np.asarray(ch.integrate(mech, jnp.array([[n0, 0.0, 0.0]]), e_field, 2.5e25, 300.0, dt,
                                      method=method, **kw))[0]
        ref_e = n0 * np.exp(-nu_a * dt)
        # detachment at 5 kV/cm and recombination at 1e12 m^-3 are negligible over 50 ns
        add(f"electron attachment at 5 kV/cm over 50 ns, {method}", "n0 exp(-nu_a t)", tol,
            abs(out[0] / ref_e - 1), "tests/test_chemistry_integrate.py::test_pure_attachment_analytic")

    # 7. gradient of the softened field with respect to h against central differences
    x = jnp.array([[0.0, 0.0, 0.0], [1.5e-3, 0.0, 0.0]])
    f = lambda hh: electric_field(x, jnp.array([1e-12, 0.0]), kernel="cubic", h=hh)[1, 0]  # noqa: E731
    g = float(jax.grad(f)(1e-3))
    eps = 1e-8
    fd = float((f(1e-3 + eps) - f(1e-3 - eps)) / (2 * eps))
    add("d E / d h of the cubic-softened field (jax.grad)", "central differences, step 1e-8 m", 1e-6,
        abs(g / fd - 1), "tests/test_field_direct.py")

    # 8-10. the registered validation scenes, run through jaxspark.simulate (the default-suite sizes)
    import math

    import jaxspark
    import jaxspark.scenes as scenes
    from jaxspark.scenes.validation import measure

    sc = scenes.get("gaussian-drift", n_per_axis=41)
    res = jaxspark.simulate(sc)
    got, want = measure(sc, res.state), sc.analytic(float(res.state.time))
    add("Gaussian cloud drift + diffusion, 2d 41x41: variance (relative)", "sigma0^2 + 2 D t (docs/physics/air.md 4.1)",
        0.02, abs(float(np.asarray(got["variance"]).max() / np.asarray(want["variance"]).max()) - 1),
        "tests/test_step_validation.py::test_gaussian_drift_diffusion_2d")
    sc = scenes.get("dielectric-relaxation", radius_cells=5.0)
    tau = sc.analytic(0.0)["tau"]
    rho0 = measure(sc, sc.initial_state())["rho"]
    res = jaxspark.simulate(sc, t_end=tau)
    rate = math.log(rho0 / measure(sc, res.state)["rho"]) / float(res.state.time)
    add("dielectric relaxation: decay rate x tau", "1 (tau = eps0 / sigma, docs/physics/air.md 4.5)", 0.01,
        abs(rate * tau - 1), "tests/test_step_validation.py::test_dielectric_relaxation_rate_with_limiter")
    sc = scenes.get("avalanche", n_per_axis=8)
    res = jaxspark.simulate(sc)
    got, want = measure(sc, res.state)["totals"], sc.analytic(float(res.state.time))["totals"]
    add("avalanche at 50 kV/cm (Morrow–Lowke): species totals", "N0 exp(nu_eff t) and ion integrals (docs/physics/air.md 4.2)",
        1e-9, float(np.max(np.abs(np.asarray(got) / np.asarray(want) - 1))),
        "tests/test_step_validation.py::test_avalanche_morrow_lowke_exact_growth_and_charge")

    return {"description": "quick analytic checks (scripts/make_readme_tables.py --measure-validation); "
                           "the full assertions are the tests named in each row",
            "machine": B.machine(), "checks": checks}


# =============================================================================================
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", default=README)
    ap.add_argument("--bench", default=BENCH, help="directory of the benchmark json files")
    ap.add_argument("--check", action="store_true", help="exit 1 if the README is not up to date")
    ap.add_argument("--measure-validation", action="store_true",
                    help="re-measure the analytic checks into BENCH/validation.json first")
    args = ap.parse_args(argv)
    if args.measure_validation:
        doc = measure_validation()
        B.write_json(os.path.join(args.bench, "validation.json"), doc, with_machine=False, indent=1)
        bad = [c["check"] for c in doc["checks"] if not c["passed"]]
        print(f"validation.json: {len(doc['checks'])} checks, {len(bad)} outside tolerance {bad}")
    with open(args.readme) as fh:
        text = fh.read()
    names = [m.group("name") for m in BLOCK.finditer(text)]
    new = update(text, args.bench)
    if args.check:
        if new != text:
            print(f"{args.readme} is out of date: run python scripts/make_readme_tables.py", file=sys.stderr)
            return 1
        print(f"{args.readme} is up to date ({len(names)} tables)")
        return 0
    if new != text:
        with open(args.readme, "w") as fh:
            fh.write(new)
    print(f"{args.readme}: {len(names)} tables ({', '.join(names)}){' rewritten' if new != text else ' unchanged'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
