"""Planar-front speed against particles per e-fold of the leading edge (issue 19).

Negative fronts (analytic air, E+ = ``--field``): for each ``--ppe`` (particles per e-fold,
1 / (lambda* spacing)) run the ``planar-front`` scene to its t_end and fit the front position
over the second half of the run to x0 + v t - (3 / (2 lambda*)) ln t (the Ebert-van Saarloos
relaxation), giving the corrected speed v against v* = v_d + 2 sqrt(D nu). Positive fronts
(``--positive-ppe``, particles per e-fold of the graded pre-ionisation n0 ~ exp(-x / l)): the
late speed (straight-line fit over the last half) against v = nu l - v_d + D / l. Records wall
and CPU time, steps and particle numbers per run (on a shared machine: noisy; the load average
is recorded), front profiles (n_e, n_+, E against x) at several times of the scene's default
runs of both polarities, and writes docs/benchmarks/fronts.json,
docs/figures/front_speed_convergence.png and docs/figures/front_profiles.png.

    python scripts/front_convergence.py [--field 1e7] [--ppe 0.75 1 1.5 2 3]
        [--positive-ppe 1 2 4 8] [--merge] [--replot]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import _bench  # noqa: E402
import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxspark  # noqa: E402
import jaxspark.scenes  # noqa: E402
from jaxspark.scenes.planar_front import front_density  # noqa: E402
from jaxspark.run import iterate  # noqa: E402
from jaxspark.step import make_step  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JSON = os.path.join(ROOT, "docs", "benchmarks", "fronts.json")
FIG_SPEED = os.path.join(ROOT, "docs", "figures", "front_speed_convergence.png")
FIG_PROFILES = os.path.join(ROOT, "docs", "figures", "front_profiles.png")


def _profile(scene, state):
    st = make_step(scene)
    env = st.environment(state, scene.default_params(), st.neighbors(state))
    out = {"time": float(state.time)}
    for name, sp in (("n_e", 0), ("n_plus", 1)):
        xs, n, ok = front_density(state, sp, scene.solver.sph_kernel)
        ok = np.asarray(ok)
        out[name] = {"x": np.asarray(xs)[ok].tolist(), "n": np.asarray(n)[ok].tolist()}
    x = np.asarray(state.positions[:, 0])
    o = np.argsort(x)
    out["E"] = {"x": x[o].tolist(), "E": np.abs(np.asarray(env.E[:, 0]))[o].tolist()}
    return out


def run(field, ppe, polarity="negative", profiles=0):
    scene = jaxspark.scenes.get("planar-front", field=field, particles_per_efold=ppe,
                                polarity=polarity)
    ref = scene.analytic(None)
    t0, c0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()[0]
    rows, snaps = [], []
    marks = list(np.linspace(0, scene.t_end, profiles + 1)[1:]) if profiles else []
    state = None
    for chunk in iterate(scene):
        rows.append({k: np.asarray(chunk.observables[k]) for k in ("time", "front_position")})
        state = chunk.state
        if marks and float(state.time) >= marks[0] * (1 - 1e-9):
            marks.pop(0)
            snaps.append(state)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    t = np.concatenate([r["time"] for r in rows]).astype(float)
    x = np.concatenate([r["front_position"] for r in rows]).astype(float)
    m = t > 0.5 * t[-1]
    A = np.stack([np.ones(m.sum()), t[m]], axis=1)
    v_plain = float(np.linalg.lstsq(A, x[m], rcond=None)[0][1])
    out = {"ppe": ppe, "polarity": polarity, "field": field, "n_particles": int(state.alive.size),
           "spacing_m": float(scene.initial.spacing), "steps": int(state.step), "t_end": scene.t_end,
           "wall_s": wall, "cpu_s": cpu, "load_average": [load0, os.getloadavg()[0]],
           "v_late_fit": v_plain, "time": t.tolist(), "front_position": x.tolist()}
    if polarity == "negative":
        lam = ref["lambda_star"]
        v = float(np.linalg.lstsq(A, x[m] + 1.5 / lam * np.log(t[m]), rcond=None)[0][1])
        out.update(v_corrected=v, v_star=ref["v_star"], rel_error=v / ref["v_star"] - 1)
    else:
        out.update(background_length=ref["background_length"], v_graded=ref["v_graded"],
                   rel_error=v_plain / ref["v_graded"] - 1)
    profs = [_profile(scene, s) for s in snaps]
    return out, profs, ref


def plot(data):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    neg = [r for r in data["runs"] if r["polarity"] == "negative"]
    if neg:
        vs = neg[0]["v_star"]
        ax[0].plot([r["ppe"] for r in neg], [r["v_corrected"] for r in neg], "o-",
                   label="measured (relaxation-corrected)")
        ax[0].axhline(vs, color="k", ls="--", label=f"v* = {vs:.4g} m/s")
        ax[0].axhspan(0.99 * vs, 1.01 * vs, color="0.85", label="v* +- 1 %")
        ax[0].set_xlabel("particles per e-fold of the leading edge (1 / lambda* dx)")
        ax[0].set_ylabel("front speed (m/s)")
        ax[0].set_title(f"negative front, E+ = {neg[0]['field']:.3g} V/m")
        ax[0].legend(fontsize=8)
    pos = [r for r in data["runs"] if r["polarity"] == "positive" and "v_graded" in r]
    if pos:
        vg = pos[0]["v_graded"]
        ax[1].plot([r["ppe"] for r in pos], [r["v_late_fit"] for r in pos], "s-",
                   label="measured (late slope)")
        ax[1].axhline(vg, color="k", ls="--",
                      label=f"nu l - v_d + D / l = {vg:.4g} m/s")
        ax[1].axhspan(0.99 * vg, 1.01 * vg, color="0.85", label="+- 1 %")
        ax[1].set_xscale("log", base=2)
        ax[1].set_xlabel("particles per e-fold of the pre-ionisation (l / dx)")
        ax[1].set_ylabel("front speed (m/s)")
        ax[1].set_title(f"positive front, E+ = {pos[0]['field']:.3g} V/m, "
                        f"l = {pos[0]['background_length'] * 1e6:.3g} um", fontsize=10)
        ax[1].legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(FIG_SPEED), exist_ok=True)
    fig.savefig(FIG_SPEED, dpi=110)
    cols = [(k, t) for k, t in (("profiles", "negative"), ("profiles_positive", "positive"))
            if data.get(k)]
    if cols:
        fig, ax = plt.subplots(2, len(cols), figsize=(7 * len(cols), 6), sharex="col",
                               squeeze=False)
        for c, (key, title) in enumerate(cols):
            profs = data[key]
            for p in profs:
                lab = f"t = {p['time'] * 1e9:.2f} ns"
                line, = ax[0, c].semilogy(np.array(p["n_e"]["x"]) * 1e3, p["n_e"]["n"], label=lab)
                ax[0, c].semilogy(np.array(p["n_plus"]["x"]) * 1e3, p["n_plus"]["n"], ls=":",
                                  color=line.get_color())
                ax[1, c].plot(np.array(p["E"]["x"]) * 1e3, np.array(p["E"]["E"]) / 1e6,
                              color=line.get_color())
            top = max(max(p["n_e"]["n"]) for p in profs)
            ax[0, c].set_ylim(1e10, 10 * top)
            ax[0, c].set_title(f"{title} front", fontsize=10)
            ax[0, c].set_ylabel("density (m^-3): n_e solid, n_+ dotted")
            ax[0, c].legend(fontsize=7)
            ax[1, c].set_ylabel("|E| (MV/m)")
            ax[1, c].set_xlabel("x (mm)")
        fig.tight_layout()
        fig.savefig(FIG_PROFILES, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--field", type=float, default=1e7)
    ap.add_argument("--ppe", type=float, nargs="*", default=[0.75, 1.0, 1.5, 2.0, 3.0, 4.0])
    ap.add_argument("--positive-ppe", type=float, nargs="*", default=[1.0, 2.0, 4.0, 8.0])
    ap.add_argument("--profiles", type=int, default=4)
    ap.add_argument("--replot", action="store_true")
    ap.add_argument("--merge", action="store_true",
                    help="keep the runs already in the json (same ppe and polarity replaced)")
    a = ap.parse_args()
    if a.replot:
        with open(JSON) as f:
            plot(json.load(f))
        return
    default_ppe = jaxspark.scenes.defaults("planar-front")["particles_per_efold"]
    data = {"machine": _bench.machine(), "note": "shared machine: timings noisy",
            "default_particles_per_efold": default_ppe, "runs": [], "profiles": []}
    if a.merge and os.path.exists(JSON):
        with open(JSON) as f:
            data = {**data, **json.load(f)}
        # positive runs of the earlier set-up (uniform background, no anode) measured no front
        data["runs"] = [r for r in data["runs"] if r["polarity"] == "negative" or "v_graded" in r]
    data["note"] = ("negative: relaxation-corrected slope of x_f + 3/(2 lambda*) ln t over the "
                    "second half of the run; positive: straight-line slope of the half-maximum "
                    "point over the second half, against nu l - v_d + D/l (graded "
                    "pre-ionisation, anode layer). wall_s on a shared machine (load_average "
                    "recorded): cpu_s is the steadier figure.")

    def save(r):
        for p in (data.get("profiles") or []) + (data.get("profiles_positive") or []):
            for key in ("n_e", "n_plus", "E"):
                for k2, v in p[key].items():
                    p[key][k2] = [float(f"{u:.5g}") for u in v]
        r["time"] = [float(f"{u:.7g}") for u in r["time"]]
        r["front_position"] = [float(f"{u:.7g}") for u in r["front_position"]]
        data["runs"] = [q for q in data["runs"]
                        if (q["ppe"], q["polarity"]) != (r["ppe"], r["polarity"])] + [r]
        data["runs"].sort(key=lambda q: (q["polarity"], q["ppe"]))
        _bench.write_json(JSON, data, indent=1)
    for ppe in a.ppe:
        r, profs, ref = run(a.field, ppe, profiles=a.profiles if ppe == default_ppe else 0)
        data["reference"] = ref
        if profs:
            data["profiles"] = profs
        save(r)
        print(f"negative ppe {ppe}: v = {r['v_corrected']:.5g} m/s ({100 * r['rel_error']:+.2f} % "
              f"of v*), {r['n_particles']} particles, {r['steps']} steps, {r['wall_s']:.1f} s",
              flush=True)
    for ppe in a.positive_ppe:
        r, profs, ref = run(a.field, ppe, polarity="positive",
                            profiles=a.profiles if ppe == default_ppe else 0)
        data["reference_positive"] = ref
        if profs:
            data["profiles_positive"] = profs
        save(r)
        print(f"positive ppe {ppe}: v = {r['v_late_fit']:.5g} m/s ({100 * r['rel_error']:+.2f} % "
              f"of nu l - v_d + D / l), {r['n_particles']} particles, {r['steps']} steps, "
              f"{r['wall_s']:.1f} s", flush=True)
    plot(data)


if __name__ == "__main__":
    main()
