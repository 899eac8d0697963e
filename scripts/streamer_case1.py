"""Case 1 of the streamer benchmark (``streamer-benchmark``) from finished or running runs:
reads the H5MD files that ``jaxspark run streamer-benchmark ... --out runs/X.h5`` writes and
tabulates the benchmark's diagnostics, for a convergence study over resolutions and time steps.

    python scripts/streamer_case1.py runs/c1_*.h5
    python scripts/streamer_case1.py runs/a.h5 runs/b.h5 --out docs/benchmarks/streamer_case1.json \
        --figure docs/figures/streamer_case1.png

Per run: the 0.1-ns series (linear interpolation of the observer rows onto t = 0.1, 0.2, ...
ns) of max|E| [V/m], z(max|E|) [m], L = 1.25 cm - z(max|E|) [m], the front velocity dL/dt
[m/s] (central differences over the 0.1-ns series, one-sided at the ends; in the 1-ns table also
over a 1-ns window, velocity_1ns) and max n_e [m^-3];
the table at every 1 ns; the resolution (spacing, fine_radius, levels, mesh, dt_max,
drift_scheme: the run's scene overrides and resolved Solver), the live particles, steps, mean
dt, how often each dt limit bound, and the cost: wall time (from ``X.log``, the CLI's closing
line) and the time per step against simulated time (from ``X.frames``, one checkpoint-file
mtime per frame, written by a watcher next to the run; optional). Wall times are those of the
machine the runs used (for the stored file: the 2-core machine shared with other jobs).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tomllib

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

LENGTH = 1.25e-2  # m
GRID_NS = 0.1


def _scene_toml(f) -> dict:
    raw = f["parameters/scene_toml"][()]
    return tomllib.loads(raw.decode() if isinstance(raw, bytes) else str(raw))


def _obs(f, name):
    g = f["observables"][name]
    return np.asarray(g["step"][:]), np.asarray(g["time"][:]), np.asarray(g["value"][:])


def _unique_by_step(step, *cols):
    """Rows ordered by step, the last row of a repeated step kept (a resumed run rewrites)."""
    order = np.argsort(step, kind="stable")
    step = step[order]
    keep = np.r_[step[1:] != step[:-1], True]
    return (step[keep],) + tuple(c[order][keep] for c in cols)


def _wall_from_log(path):
    if not os.path.exists(path):
        return None
    txt = open(path, errors="replace").read().replace("\r", "\n")
    m = re.findall(r"wall ([0-9.]+) s", txt)
    return float(m[-1]) if m else None


def _frame_costs(path, steps, times, chunk_steps, finished):
    """[(t_ns at the frame, seconds per step since the previous frame)] from the watcher's
    mtimes (frame k after k x chunk_steps steps; a finished run's last mtime is its last
    frame, so a watcher started late is aligned at the end); [] without the file."""
    if not os.path.exists(path):
        return []
    mt = np.unique(np.loadtxt(path, ndmin=1))
    first = 0
    if finished:
        first = max(int(math.ceil(steps[-1] / chunk_steps)) - (len(mt) - 1), 0)
    out = []
    for k in range(1, len(mt)):
        s = min((first + k) * chunk_steps, int(steps[-1]))
        if s > steps[-1]:
            break
        t = float(np.interp(s, steps, times))
        out.append([round(t * 1e9, 4), float((mt[k] - mt[k - 1]) / chunk_steps)])
    return out


def _window_velocity(t, L, i, half):
    """(L[i + half] - L[i - half]) / (t[i + half] - t[i - half]) [m/s], the window clipped at
    the series' ends: the front velocity over ~1 ns (half = 5 samples of 0.1 ns), which
    averages out the jitter of z(max|E|) between mesh nodes."""
    a, b = max(i - half, 0), min(i + half, len(t) - 1)
    return (L[b] - L[a]) / (t[b] - t[a]) if b > a else 0.0


def read_run(path: str) -> dict:
    # a run still writing its file can be read too (the rows written so far)
    os.environ.setdefault("HDF5_USE_FILE_LOCKING", "FALSE")
    import h5py

    from jaxspark.scene import LIMITERS

    with h5py.File(path, "r") as f:
        toml = _scene_toml(f)
        s, t, E = _obs(f, "max_field")
        _, _, z = _obs(f, "max_field_z")
        _, _, ne = _obs(f, "max_electron_density")
        _, _, dt = _obs(f, "dt")
        _, _, lc = _obs(f, "limiter_counts")
        _, _, na = _obs(f, "n_alive")
    s, t, E, z, ne, dt, lc, na = _unique_by_step(s, t, E, z, ne, dt, lc, na)
    res = toml["resolved"]
    init, solver = res["initial"], res["solver"]
    grid = np.round(np.arange(GRID_NS, t[-1] * 1e9 + 1e-6, GRID_NS), 6) * 1e-9
    Eg = np.interp(grid, t, E)
    zg = np.interp(grid, t, z)
    Lg = LENGTH - zg
    vg = np.gradient(Lg, grid) if len(grid) > 1 else np.zeros_like(grid)
    neg = np.interp(grid, t, ne)
    limits = {LIMITERS[i]: int(c) for i, c in enumerate(lc.sum(0)) if c}
    stem = os.path.splitext(path)[0]
    wall = _wall_from_log(stem + ".log")
    wall_source = "log"
    if wall is None and os.path.exists(stem + ".frames") and s[-1] >= 1 and res["t_end"] <= t[-1] * (1 + 1e-9):
        # finished, but the CLI's closing line is missing (the process was stopped while it
        # wrote the run's frame summary): first frame (after set-up and the initial state) to
        # the last frame, so the compilation is included but not the set-up before frame 0
        mt = np.loadtxt(stem + ".frames", ndmin=1)
        wall, wall_source = float(mt.max() - mt.min()), "frames (first to last frame)"
    table = []
    for tn in range(1, int(np.floor(t[-1] * 1e9 + 1e-6)) + 1):
        i = int(np.argmin(np.abs(grid - tn * 1e-9)))
        table.append({"t_ns": tn, "max_field_MV_m": round(float(Eg[i]) / 1e6, 4),
                      "max_field_z_mm": round(float(zg[i]) * 1e3, 4),
                      "length_mm": round(float(Lg[i]) * 1e3, 4),
                      "velocity_m_s": round(float(vg[i]), 1),
                      "velocity_1ns_m_s": round(float(_window_velocity(grid, Lg, i, 5)), 1),
                      "max_ne_m3": float(f"{neg[i]:.4g}")})
    return {
        "file": os.path.basename(path),
        "overrides": toml.get("overrides", {}),
        "precision": toml.get("run", {}).get("precision", "float64"),
        "case": int(toml.get("overrides", {}).get("case", 1)),
        "resolution": {"spacing_m": init["spacing"], "fine_radius_m": init["fine_radius"],
                       "levels": init["levels"], "h_factor": init["h_factor"],
                       "mesh": solver["mesh"], "dt_max_s": solver["dt_max"],
                       "drift_scheme": solver["drift_scheme"],
                       # None is written to TOML as an empty array: 0 = the default cap
                       "mesh_h_max_m": (solver.get("mesh_h_max")
                                        if isinstance(solver.get("mesh_h_max"), float) else None),
                       "ring_nodes": solver.get("ring_nodes", 6),
                       "pair_list": solver.get("pair_list", "all")},
        "particles_live_start_end": [int(na[0]), int(na[-1])],
        "reached_ns": round(float(t[-1]) * 1e9, 4), "t_end_ns": round(res["t_end"] * 1e9, 4),
        "steps": int(s[-1]), "mean_dt_s": float(t[-1] / s[-1]), "min_dt_s": float(dt.min()),
        "dt_limiter_steps": limits, "binding_dt_limit": max(limits, key=limits.get),
        "wall_s": wall, "wall_source": wall_source if wall is not None else None,
        "s_per_step_vs_t_ns": _frame_costs(stem + ".frames", s, t,
                                           int(toml.get("run", {}).get("frame_every")
                                               or res["chunk_steps"]),
                                           wall is not None),
        "per_ns": table,
        "series_0p1ns": {"t_ns": np.round(grid * 1e9, 4).tolist(),
                         "max_field_V_m": Eg.round(1).tolist(), "max_field_z_m": zg.round(8).tolist(),
                         "length_m": Lg.round(8).tolist(), "velocity_m_s": vg.round(1).tolist(),
                         "max_ne_m3": [float(f"{x:.5g}") for x in neg]},
    }


def label_of(run: dict) -> str:
    r = run["resolution"]
    case = run["overrides"].get("case", 1)
    cap = r.get("mesh_h_max_m")
    return (f"case {case}: " if case != 1 else "") + (
        f"spacing {r['spacing_m'] * 1e3:g} mm, mesh {r['mesh'][0]}"
        + (f" (h cap {cap * 1e6:.0f} um)" if cap else "")
        + f", dt_max {r['dt_max_s'] * 1e12:g} ps, {r['drift_scheme']}, ring {r.get('ring_nodes', 6)}")


def figure(runs: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
    # colour by head spacing (finer: darker), line style by time step / drift scheme / case
    sp = sorted({r["resolution"]["spacing_m"] for r in runs.values()})
    cmap = plt.get_cmap("viridis")
    colour = {v: cmap(0.9 * (1 - i / max(len(sp) - 1, 1))) for i, v in enumerate(sp)}
    for name, run in sorted(runs.items(), key=lambda kv: -kv[1]["resolution"]["spacing_m"]):
        ser = run["series_0p1ns"]
        t = np.asarray(ser["t_ns"])
        r = run["resolution"]
        style = ("--" if r["dt_max_s"] < 2e-11 else ":" if r["drift_scheme"] == "explicit"
                 else "-.") if (r["dt_max_s"] < 2e-11 or r["drift_scheme"] == "explicit"
                                or run["overrides"].get("case", 1) != 1) else "-"
        kw = dict(color=colour[r["spacing_m"]], ls=style, lw=1.0)
        ax[0].plot(t, np.asarray(ser["max_field_V_m"]) / 1e6, label=label_of(run), **kw)
        ax[1].plot(t, np.asarray(ser["max_field_z_m"]) * 1e3, **kw)
        Ls, tg = np.asarray(ser["length_m"]), t * 1e-9
        v1 = [_window_velocity(tg, Ls, i, 5) for i in range(len(tg))]
        ax[2].plot(t, np.asarray(v1) / 1e5, **kw)
    ax[0].set_ylabel("max |E| [MV/m]")
    ax[1].set_ylabel("z of max |E| [mm]")
    ax[2].set_ylabel("dL/dt over 1 ns [10^5 m/s]")
    for a in ax:
        a.set_xlabel("t [ns]")
        a.grid(alpha=0.3)
    h, lab = ax[0].get_legend_handles_labels()
    fig.legend(h, lab, fontsize=6.5, loc="lower center", ncol=3, frameon=False)
    fig.suptitle("streamer-benchmark case 1 (jaxspark runs; scripts/streamer_case1.py)")
    fig.tight_layout(rect=(0, 0.2, 1, 1))
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("runs", nargs="+", help="H5MD files of streamer-benchmark runs (case 1; a "
                    "case-3 run is tabulated the same way)")
    ap.add_argument("--out", default=None, help="JSON (default docs/benchmarks/streamer_case1.json)")
    ap.add_argument("--figure", default=None, help="PNG (default docs/figures/streamer_case1.png)")
    ap.add_argument("--keep", action="store_true", help="keep the runs of an existing --out file "
                    "that are not given (their .h5 files may be gone)")
    args = ap.parse_args(argv)
    import _bench as B

    runs = {}
    for p in args.runs:
        try:
            runs[os.path.splitext(os.path.basename(p))[0]] = read_run(p)
        except (KeyError, OSError, IndexError) as e:  # no observer rows yet (a run just started)
            print(f"{p}: skipped ({e})")
    out = args.out or B.bench_path("streamer_case1.json")
    if args.keep:
        old = B.load_json(out).get("runs", {})
        runs = {**{k: v for k, v in old.items() if k not in runs}, **runs}
    B.write_json(out, {
        "description": ("streamer-benchmark case 1 (Bagheri et al. 2018) diagnostics at every "
                        "0.1 ns and per 1 ns for several resolutions and time steps "
                        "(scripts/streamer_case1.py reading `jaxspark run` outputs). velocity: "
                        "dL/dt by central differences of the 0.1-ns L series (velocity_1ns: "
                        "over a 1-ns window). Wall times and s_per_step (the first interval "
                        "includes the compilation): the 2-core machine shared with other jobs "
                        "(runs launched at normal priority, at most two at a time)."),
        "runs": runs,
    })
    fig = args.figure or os.path.join(os.path.dirname(os.path.dirname(out)), "figures",
                                      "streamer_case1.png")
    figure(runs, fig)
    for name, run in runs.items():
        print(f"{name}: {label_of(run)}; reached {run['reached_ns']} ns in {run['steps']} steps, "
              f"wall {run['wall_s']} s, limits {run['dt_limiter_steps']}")
        print("    t ns  max|E| MV/m  z mm     L mm    dL/dt m/s (0.1 ns, 1 ns)  max n_e m^-3")
        for r in run["per_ns"]:
            print(f"    {r['t_ns']:4d}  {r['max_field_MV_m']:9.4f}  {r['max_field_z_mm']:7.4f}  "
                  f"{r['length_mm']:7.4f}  {r['velocity_m_s']:10.1f} {r['velocity_1ns_m_s']:10.1f}"
                  f"  {r['max_ne_m3']:.4g}")
    print("->", out, fig)
    return runs


if __name__ == "__main__":
    main()
