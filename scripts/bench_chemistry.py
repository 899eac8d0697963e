"""Chemistry speed against accuracy: every integration path against a plain loop of scipy Radau.

Problem: air_morrow_lowke per particle, random conditions (|E| 1-15 MV/m, densities
1e12-1e21 m^-3 per species, N = 2.5e25 m^-3, 300 K), one chemistry step of dt (default
1e-11 s, a transport-step length; --dt to change). Error: max over species of the relative
error against scipy Radau (rtol 1e-10, atol 1e-6 m^-3, solved as one block system) on the
first ``--n-ref`` particles; we report the max and the median over those particles.

Timing: each jitted setting is compiled first (compile time recorded separately), then the
median of ``--repeat`` runs (scripts/_bench.py). The scipy baseline is a plain Python loop of solve_ivp(Radau)
over particles (numpy right-hand side and analytic Jacobian, rtol in a sweep), run on
``--n-scipy`` particles and extrapolated linearly per particle (said so in the JSON).

Writes docs/benchmarks/chemistry.json and docs/figures/chemistry_speed_accuracy.png.
The machine is shared: timings are noisy (x2 run to run is normal here).
"""

from __future__ import annotations

import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxspark.chemistry import get_mechanism, integrate  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = B.ROOT
MECH = get_mechanism(B.CHEM_MECHANISM)
N_GAS = B.CHEM_N_GAS
T_GAS = B.CHEM_T_GAS
conditions, coefficients = B.chem_conditions, B.chem_coefficients
radau_one, radau_block, err_stats = B.chem_radau_one, B.chem_radau_block, B.chem_err_stats


def time_jax(method, P, n0, E, dt, repeat, **kw):
    f = jax.jit(lambda n, e: integrate(MECH, n, e, N_GAS, T_GAS, dt, method=method, **kw))
    t = B.timed(f, jnp.asarray(n0[:P]), jnp.asarray(E[:P]), repeat=repeat)
    return np.asarray(t.result), t.median_s, t.compile_s


def main(argv=None):
    ap = B.parser(__doc__, B.bench_path("chemistry.json"))
    ap.add_argument("--dt", type=float, default=1e-11)
    ap.add_argument("--sizes", type=str, default="100,1000,10000,100000")
    ap.add_argument("--n-ref", type=int, default=200)
    ap.add_argument("--n-scipy", type=int, default=40)
    ap.add_argument("--fig", default=os.path.join(ROOT, "docs", "figures", "chemistry_speed_accuracy.png"))
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(",")]
    if a.quick:
        sizes, a.n_ref, a.n_scipy, a.repeat = [100, 1000], 50, 10, B.MIN_REPEAT
    Pmax = max(sizes)
    n0, E = conditions(max(Pmax, a.n_ref))
    dt = a.dt
    t0 = time.time()
    t = time.perf_counter()
    ref = radau_block(n0[: a.n_ref], E[: a.n_ref], dt)
    t_ref = time.perf_counter() - t
    print(f"reference: block Radau rtol 1e-10 on {a.n_ref} particles, {t_ref:.1f} s", flush=True)

    P_sweep = 10000 if 10000 in sizes else sizes[-1]
    sweeps = {
        "rosenbrock": [dict(substeps=s) for s in (2, 4, 8, 16, 32, 64, 128, 256)],
        "exponential": [dict(substeps=s) for s in (1, 2, 4, 8, 16, 32)],
        "euler": [dict(substeps=s) for s in (10, 100, 1000)],
        "kvaerno5": [dict(rtol=r, atol=max(r * 1e-6, 1e-13)) for r in (1e-4, 1e-6, 1e-8)],
        "kencarp": [dict(rtol=r, atol=max(r * 1e-6, 1e-13)) for r in (1e-4, 1e-6, 1e-8)],
    }
    if a.quick:
        sweeps = {k: v[:2] for k, v in sweeps.items()}
    results = []
    for method, settings in sweeps.items():
        for kw in settings:
            y, tmed, tcomp = time_jax(method, P_sweep, n0, E, dt, a.repeat, **kw)
            emax, emed = err_stats(y[: a.n_ref], ref)
            row = dict(method=method, settings=kw, particles=P_sweep, seconds=tmed,
                       compile_seconds=tcomp, particle_steps_per_second=P_sweep / tmed,
                       err_max=emax, err_median=emed,
                       finite=bool(np.all(np.isfinite(y))))
            results.append(row)
            print(f"{method:12s} {str(kw):34s} {tmed * 1e3:9.2f} ms  err max {emax:.2e} "
                  f"med {emed:.2e}  (compile {tcomp:.1f} s)", flush=True)

    # scipy loop on a subset, extrapolated per particle
    nu_i, nu_a, bei, bii, kd = coefficients(E[: a.n_scipy])
    scipy_rows = []
    for rtol in (1e-2, 1e-3, 1e-4, 1e-6, 1e-8):
        tl = B.timed(lambda: np.array([radau_one(n0[i], nu_i[i], nu_a[i], bei[i], bii[i], kd[i], dt, rtol)
                                       for i in range(a.n_scipy)]), warm=False, repeat=a.repeat)
        ys, per = tl.result, tl.median_s / a.n_scipy
        emax, emed = err_stats(ys, ref[: a.n_scipy])
        scipy_rows.append(dict(rtol=rtol, seconds_per_particle=per, err_max=emax, err_median=emed,
                               particles_timed=a.n_scipy))
        print(f"scipy Radau loop rtol {rtol:.0e}: {per * 1e3:.2f} ms/particle  err max {emax:.2e} "
              f"med {emed:.2e}", flush=True)

    # scaling with particle count for one setting of each path
    scaling_settings = {"rosenbrock": dict(substeps=16), "exponential": dict(substeps=4),
                        "kvaerno5": dict(rtol=1e-6, atol=1e-12), "kencarp": dict(rtol=1e-6, atol=1e-12),
                        "euler": dict(substeps=100)}
    scaling = []
    for method, kw in scaling_settings.items():
        for P in sizes:
            rep = a.repeat
            y, tmed, tcomp = time_jax(method, P, n0, E, dt, rep, **kw)
            scaling.append(dict(method=method, settings=kw, particles=P, seconds=tmed,
                                particle_steps_per_second=P / tmed, compile_seconds=tcomp))
            print(f"scaling {method:12s} P={P:7d} {tmed:8.3f} s  {P / tmed:.3e} particle-steps/s",
                  flush=True)
    sp = scipy_rows
    for P in sizes:
        r6 = [r for r in sp if r["rtol"] == 1e-6][0]
        scaling.append(dict(method="scipy_radau_loop", settings=dict(rtol=1e-6), particles=P,
                            seconds=r6["seconds_per_particle"] * P,
                            particle_steps_per_second=1.0 / r6["seconds_per_particle"],
                            extrapolated=True))

    # equal-error speed-up at P_sweep: scipy time interpolated (log-log) at the fast path error
    se = np.log([r["err_max"] for r in sp])
    st = np.log([r["seconds_per_particle"] for r in sp])
    order = np.argsort(se)

    def scipy_time_at(err):
        x = np.log(max(err, 1e-300))
        if x <= se[order][0]:
            return (float(np.exp(st[order][0])),
                    "below scipy's smallest error in the sweep: its most accurate setting's time used")
        if x >= se[order][-1]:
            return (float(np.exp(st[order][-1])),
                    "above scipy's largest error: its cheapest setting's time used (favours scipy)")
        return float(np.exp(np.interp(x, se[order], st[order]))), "log-log interpolated"

    speedups = []
    for r in results:
        if r["method"] in ("rosenbrock", "exponential", "kvaerno5", "kencarp"):
            tp, note = scipy_time_at(r["err_max"])
            speedups.append(dict(method=r["method"], settings=r["settings"], err_max=r["err_max"],
                                 seconds=r["seconds"], scipy_seconds_same_error=tp * r["particles"],
                                 speedup=tp * r["particles"] / r["seconds"], note=note))
    for s in speedups:
        print(f"speed-up vs scipy at equal error (P={P_sweep}): {s['method']:12s} {str(s['settings']):34s}"
              f" err {s['err_max']:.1e}  x{s['speedup']:.0f}  ({s['note']})")

    machine = dict(B.machine(), note="shared 2-core machine, other jobs running: timings noisy (x2 normal)")
    out = dict(
        description=__doc__,
        problem=dict(mechanism="air_morrow_lowke", dt=dt, E_range=[1e6, 1.5e7],
                     density_range=[1e12, 1e21], N_gas=N_GAS, T_gas=T_GAS),
        reference=dict(method="scipy Radau block system", rtol=1e-10, atol=1e-6,
                       particles=a.n_ref, seconds=t_ref),
        error_metric="max over species of |n - n_ref| / n_ref; err_max = max over the reference "
                     "particles, err_median = median over them",
        sweep=results, scipy_loop=sp,
        scipy_note=f"plain per-particle loop timed on {a.n_scipy} particles, extrapolated linearly",
        scaling=scaling, equal_error_speedup=speedups, machine=machine,
        timing_statistic=B.STATISTIC, repeats=a.repeat,
        wall_seconds=time.time() - t0,
    )
    B.write_json(a.out, out, indent=1)
    print(f"wrote {a.out}")
    plot(out, a.fig)
    print(f"wrote {a.fig}")


def plot(out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    colors = dict(rosenbrock="C0", exponential="C1", euler="C2", kvaerno5="C3", kencarp="C4")
    pts = []
    for m, c in colors.items():
        rows = [r for r in out["sweep"] if r["method"] == m]
        if not rows:
            continue
        P = rows[0]["particles"]
        x = [r["seconds"] / P * 1e6 for r in rows]
        y = [min(r["err_max"], 1e2) if r["finite"] else 1e2 for r in rows]
        ax.loglog(x, y, "o-", color=c, label=m)
        pts += list(zip(x, y))
    sx = [r["seconds_per_particle"] * 1e6 for r in out["scipy_loop"]]
    sy = [r["err_max"] for r in out["scipy_loop"]]
    ax.loglog(sx, sy, "s--", color="k", label="scipy Radau loop")
    pts += list(zip(sx, sy))
    # Pareto front (lower time and lower error)
    pts = sorted(pts)
    front, best = [], np.inf
    for x, y in pts:
        if y < best:
            front.append((x, y))
            best = y
    fx, fy = zip(*front)
    ax.step(fx, fy, where="post", color="0.6", lw=3, alpha=0.5, zorder=0, label="Pareto front")
    ax.set_xlabel("wall time per particle-step (us)")
    ax.set_ylabel("max relative error vs Radau rtol 1e-10")
    ax.set_title(f"air_morrow_lowke, dt = {out['problem']['dt']:.0e} s, "
                 f"{out['sweep'][0]['particles']} particles")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    for m, c in list(colors.items()) + [("scipy_radau_loop", "k")]:
        rows = [r for r in out["scaling"] if r["method"] == m]
        if rows:
            ax2.loglog([r["particles"] for r in rows], [r["particle_steps_per_second"] for r in rows],
                       "o-" if m != "scipy_radau_loop" else "s--", color=c,
                       label=f"{m} {rows[0]['settings']}")
    ax2.set_xlabel("particles")
    ax2.set_ylabel("particle-steps per second")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
