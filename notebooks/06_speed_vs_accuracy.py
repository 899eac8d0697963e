# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 — Speed against accuracy, and how to choose settings
#
# Every solver choice in jaxspark trades time for error: the field solver (direct sum or the
# tree and its opening angle theta, float32 or float64), the time step (CFL safety, `dt_max`),
# the chemistry path (Rosenbrock / exponential substeps, diffrax tolerances), the number of
# model particles. `scripts/speed_accuracy.py` measures each family on a problem with a known
# answer and writes `docs/benchmarks/speed_accuracy.json` (and PNGs in `docs/figures/`). This
# notebook draws those charts — error on the y axis, wall time on the x axis, one point per
# setting, the Pareto front (no other point is both faster and more accurate) as a line — and
# ends with a short guide.
#
# It only *reads* benchmark files; when one is missing it says how to make it. To (re)make
# them:
#
# ```bash
# python scripts/speed_accuracy.py --quick      # minutes: tiny sizes
# python scripts/speed_accuracy.py              # the full study (long)
# python scripts/bench_chemistry.py             # docs/benchmarks/chemistry.json
# ```

# %%
import json
import os

import matplotlib.pyplot as plt
import numpy as np

HERE = os.path.abspath(os.getcwd())
ROOT = HERE if os.path.isdir(os.path.join(HERE, "docs")) else os.path.dirname(HERE)
BENCH = os.path.join(ROOT, "docs", "benchmarks")


def load(name):
    """The benchmark json ``name`` or None (with a note saying how to make it)."""
    path = os.path.join(BENCH, name)
    try:
        with open(path) as fh:
            return json.load(fh)
    except FileNotFoundError:
        print(f"{os.path.relpath(path, ROOT)} is not there yet.")
    except (OSError, ValueError) as exc:
        print(f"{os.path.relpath(path, ROOT)} could not be read: {exc}")
    return None


def machine_line(d):
    m = (d or {}).get("machine") or {}
    return ", ".join(f"{k} {m[k]}" for k in ("cpu_count", "backend", "jax", "date") if k in m)


def draw_chart(ax, chart, title=None):
    """One speed/accuracy chart: points (wall_s, error) with labels, the Pareto front as a line."""
    pts = [p for p in chart.get("points", []) if isinstance(p, dict)]
    t = np.array([float(p.get("wall_s", np.nan)) for p in pts])
    e = np.array([float(p.get("error", np.nan)) for p in pts])
    ok = np.isfinite(t) & np.isfinite(e) & (t > 0)
    e = np.where(e > 0, e, 1e-16)
    ax.loglog(t[ok], e[ok], "o", ms=4, color="C0")
    for i in np.nonzero(ok)[0]:
        ax.annotate(str(pts[i].get("label", i)), (t[i], e[i]), fontsize=6, alpha=0.8,
                    xytext=(2, 2), textcoords="offset points")
    front = [i for i in chart.get("pareto", []) if isinstance(i, int) and i < len(pts) and ok[i]]
    if front:
        ax.loglog(t[front], e[front], "-", color="C3", lw=1.2, label="Pareto front")
        ax.legend(fontsize=7)
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel(str(chart.get("error", "error"))[:60], fontsize=7)
    ax.set_title(title or chart.get("title", ""), fontsize=9)
    return int(ok.sum())


def charts_of(doc):
    """Flatten the json's charts: plain charts, leader 'quantities', precision 'problems'."""
    out = {}
    for name, c in ((doc or {}).get("charts") or {}).items():
        if not isinstance(c, dict):
            continue
        if "points" in c:
            out[name] = c
        for sub in ("quantities", "problems"):
            for k, v in (c.get(sub) or {}).items():
                if isinstance(v, dict) and "points" in v:
                    out[f"{name}: {k}"] = v
    return out


# %% [markdown]
# ## The speed/accuracy study

# %%
sa = load("speed_accuracy.json")
charts = charts_of(sa)
if not charts:
    print("No speed/accuracy charts to draw. Make them with\n"
          "    python scripts/speed_accuracy.py --quick\n"
          "(from the repository root), then re-run this notebook. The chemistry chart below\n"
          "comes from docs/benchmarks/chemistry.json instead.")
else:
    print(sa.get("description", ""), "|", "quick run" if sa.get("quick") else "full run")
    print("machine:", machine_line(sa))
    ncol = 2
    nrow = (len(charts) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(11, 3.8 * nrow), squeeze=False)
    for ax, (name, c) in zip(axes.flat, charts.items()):
        draw_chart(ax, c, title=name)
    for ax in list(axes.flat)[len(charts):]:
        ax.axis("off")
    fig.tight_layout(); plt.show()
    for name, c in charts.items():
        print(f"{name:<28} Pareto front: {', '.join(map(str, c.get('pareto_labels', [])))}")

# %% [markdown]
# Other parts of the study, when present: the stability limits (each probed on both sides by
# `tests/test_stability.py`) and the cost of the compiled step per physics option.

# %%
for key in ("stability", "cost"):
    part = (sa or {}).get(key)
    if part is None:
        print(f"{key}: not measured (run scripts/speed_accuracy.py --sections {key})")
        continue
    text = json.dumps(part, default=str)
    print(f"{key}: {text[:1200]}{' ...' if len(text) > 1200 else ''}")

# %% [markdown]
# ## Chemistry paths against scipy (docs/benchmarks/chemistry.json)
#
# `scripts/bench_chemistry.py`: every integration path on random discharge conditions,
# against a scipy Radau reference; the x axis is the time for the whole batch of particles.

# %%
chem = load("chemistry.json")
if chem and chem.get("sweep"):
    print("machine:", machine_line(chem))
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    methods = sorted({r.get("method", "?") for r in chem["sweep"]})
    for j, m in enumerate(methods):
        rows = [r for r in chem["sweep"] if r.get("method") == m and r.get("finite", True)]
        t = [r.get("seconds", np.nan) for r in rows]
        e = [max(r.get("err_max", np.nan), 1e-16) for r in rows]
        ax.loglog(t, e, "o-", ms=4, color=f"C{j}", label=m)
    if chem.get("scipy_loop"):
        n = chem["sweep"][0].get("particles", 1)
        t = [r["seconds_per_particle"] * n for r in chem["scipy_loop"]]
        e = [max(r["err_max"], 1e-16) for r in chem["scipy_loop"]]
        ax.loglog(t, e, "k^--", ms=5, label=f"scipy loop (extrapolated to {n} particles)")
    ax.set_xlabel("wall time (s)"); ax.set_ylabel("max relative error vs Radau")
    ax.legend(fontsize=7); plt.show()
    best = sorted(chem.get("equal_error_speedup", []), key=lambda r: -r.get("speedup", 0))[:3]
    for r in best:
        print(f"{r.get('method')} {r.get('settings')}: {r.get('speedup', float('nan')):.3g}x faster than "
              f"scipy at equal error ({r.get('err_max', float('nan')):.2g})")
else:
    print("no chemistry sweep to draw: run python scripts/bench_chemistry.py")

# %% [markdown]
# ## How to choose settings
#
# * **Field.** Below a few thousand particles the direct sum is both exact and fastest
#   (`method="auto"` switches at the crossover measured on this machine,
#   `jaxspark.field.tree.crossover()`). Above it, the tree's error is set by theta: pick the
#   largest theta whose 99th-percentile error is below your tolerance on the field chart.
#   float32 halves memory and is accurate to ~1e-6 relative for the direct sum.
# * **Time step.** The CFL safety factor and `dt_max` set dt. Read the transport and leader
#   charts: the error falls linearly with dt (first-order splitting where chemistry and
#   transport interact); stop refining where the seed spread (error bars) dominates.
# * **Chemistry.** The fixed-substep paths (Rosenbrock, exponential) are one to several
#   orders of magnitude faster than the adaptive diffrax paths at the accuracy a transport step
#   needs; use `chemistry.recommended_substeps` to keep nu * substep below ~3. Use Kvaerno5 /
#   KenCarp5 for references and for gradients that must match finite differences tightly.
# * **Particles.** With n = 46 (the paper) the seed-to-seed spread of the total power is
#   ~10–20 %; an ensemble (notebook 05) estimates it, and its mean's error falls as 1/sqrt(M).
