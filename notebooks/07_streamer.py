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
# # 07 — The positive-streamer benchmark: maps, a voltage ensemble, a planted-truth fit
#
# The `streamer-benchmark` scene is case 1 of Bagheri et al., "Comparison of six simulation
# codes for positive streamers in air", PSST 27, 095002 (2018): a Gaussian seed of positive
# ions 2.5 mm below the anode of a 1.25 cm plane gap at 18.75 kV (1.5 MV/m background), air
# from the analytic model (`jaxspark.chemistry.air.analytic_air`), the field of the bounded
# domain on a mesh. This notebook
#
# 1. builds the scene and runs a short window, drawing n_e and |E| in the (r, z) plane (the
#    benchmark paper's maps: SPH reconstruction of the particles, r mirrored to -r) and
#    max|E| with its position against time;
# 2. runs an **ensemble over the applied voltage** (vmapped members, `jaxspark.ensemble`):
#    `params["log_external"]` scales the electrode potentials, so every member is the same
#    compiled program;
# 3. fits the **ionisation-coefficient multiplier** to synthetic data made with it at 1.15
#    (`jaxspark.calibrate`, planted truth) and checks the gradient against finite differences.
#
# What it does *not* do: the 16 ns run (`jaxspark run streamer-benchmark`, or
# `scripts/streamer_gpu.sh` on an accelerator). `JAXSPARK_NOTEBOOK_SMALL=1` (the test suite)
# uses a 1 mm lattice (432 particles: coarser than the 0.4 mm seed, whose field it smears to
# ~2 MV/m instead of ~8 MV/m) and a 0.2 ns window: nothing propagates in it, and the numbers
# below then check the machinery, not the physics.

# %%
import math
import os

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np
from IPython.display import display

import jaxspark
from jaxspark import calibrate as cal
from jaxspark import plot, scenes
from jaxspark.ensemble import ensemble
from jaxspark.scenes.streamer_benchmark import MaxField, MaxElectronDensity, VOLTAGE

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
KW = dict(spacing=1e-3, levels=1, fine_radius=1.25e-2, mesh=16) if SMALL else {}
DT = 2e-11  # s: a fixed step (every ensemble member and every fit evaluation takes the same steps)
N_STEPS = 10 if SMALL else 150  # the window: 0.2 ns (small) or 3 ns
WINDOW = N_STEPS * DT
scene = scenes.get("streamer-benchmark", **KW)
state0 = scene.initial_state()
print(scene.description)
print(f"{state0.positions.shape[0]} particles, mesh {scene.solver.mesh}, window {WINDOW * 1e9:.2f} ns "
      f"in {N_STEPS} steps of {DT * 1e12:.0f} ps")

# %% [markdown]
# ## A short window, drawn as the benchmark draws it
#
# `plot.state_frame` turns a State into a frame (electron amounts, the scene's mesh |E|);
# `plot.plot_rz_maps` reconstructs n_e on a grid with the SPH ring kernel (each ring's
# amount over its 2 pi r, mirrored at the axis) and mirrors the maps to -r.
# `jaxspark plot s.h5` draws the same from a run file.

# %%
frames, rows = [plot.state_frame(scene, state0)], []
for chunk in jaxspark.run.iterate(scene, t_end=WINDOW, chunk_steps=max(5, N_STEPS // 2)):
    frames.append(plot.state_frame(scene, chunk.state))
    rows.append(chunk.observables)
obs = {k: np.concatenate([np.asarray(r[k]) for r in rows]) for k in rows[0]}
fig = plot.plot_rz_maps(frames, domain=scene.domain, n_grid=60 if SMALL else 160,
                        title=scene.description)
display(fig)  # jaxspark.plot draws on matplotlib.figure.Figure (no pyplot state): display it
series = {k: (obs["time"], obs[k]) for k in ("max_field", "max_field_z")}
fig = plot.plot_front(series, gap=scene.domain[1][1], title="front diagnostics over the window")
display(fig)
print(f"max|E|: {obs['max_field'][0] / 1e6:.4f} -> {obs['max_field'][-1] / 1e6:.4f} MV/m, "
      f"z(max|E|): {obs['max_field_z'][0] * 1e3:.4f} -> {obs['max_field_z'][-1] * 1e3:.4f} mm, "
      f"max n_e: {obs['max_electron_density'][0]:.3e} -> {obs['max_electron_density'][-1]:.3e} m^-3")

# %% [markdown]
# ## (a) An ensemble over the applied voltage
#
# Eight voltages from 0.8 to 1.5 x 18.75 kV (background fields 1.2 to 2.25 MV/m), one vmapped
# program: member i runs with `log_external = ln(V_i / 18.75 kV)`. From each member's
# observables: the growth rate of the peak electron density, d ln(max n_e)/dt over the
# window, the change of max|E|, and the front velocity dL/dt, L = 1.25 cm - z(max|E|).
# At the small size the front does not move within the window (dL/dt ~ 0); the growth rate
# of n_e, set by the ionisation rate at the seed's field, is what the chart shows there.

# %%
M = 8
volts = VOLTAGE * np.linspace(0.8, 1.5, M)
base = scene.default_params()
batched = jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a), (M,) + np.shape(a)).copy(), base)
batched["log_external"] = np.log(volts / VOLTAGE)
ens = ensemble(scene, params=batched, dt=DT, n_steps=N_STEPS)
t = np.asarray(ens.observables["time"][0])
E_bg = volts / scene.domain[1][1]
ne = np.asarray(ens.observables["max_electron_density"])
growth = np.polyfit(t, np.log(ne).T, 1)[0]  # (M,) 1/s
Emax = np.asarray(ens.observables["max_field"])
L = scene.domain[1][1] - np.asarray(ens.observables["max_field_z"])
vel = np.polyfit(t, L.T, 1)[0]  # (M,) m/s
fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
ax[0].plot(E_bg / 1e6, growth, "o-")
ax[0].set_xlabel("background field V/d (MV/m)"); ax[0].set_ylabel("d ln(max n$_e$)/dt (1/s)")
ax[1].plot(E_bg / 1e6, Emax[:, 0] / 1e6, "s--", label="t = first row")
ax[1].plot(E_bg / 1e6, Emax[:, -1] / 1e6, "o-", label=f"t = {t[-1] * 1e9:.2f} ns")
ax[1].set_xlabel("background field (MV/m)"); ax[1].set_ylabel("max |E| (MV/m)"); ax[1].legend()
ax[2].plot(E_bg / 1e6, vel / 1e3, "o-")
ax[2].set_xlabel("background field (MV/m)"); ax[2].set_ylabel("dL/dt over the window (km/s)")
fig.suptitle(f"{M} vmapped members, {ens.n_steps} steps each"); fig.tight_layout(); plt.show()
for v, g, e, u in zip(volts, growth, Emax[:, -1], vel):
    print(f"V = {v / 1e3:6.2f} kV: growth {g:.3e} 1/s, max|E| {e / 1e6:.3f} MV/m, dL/dt {u:.3g} m/s")
assert np.all(np.diff(Emax[:, -1]) > 0)  # a higher voltage, a higher peak field
assert np.all(np.diff(growth) > 0)  # and faster ionisation

# %% [markdown]
# ## (b) Planted truth: the ionisation coefficient
#
# The analytic air model's ionisation rate is alpha(E) mu(E) E; `params["chemistry"]
# ["ionization"]` is its log-multiplier, so exp(theta) scales alpha (the mobility, and hence
# the drift, is untouched). Synthetic data: the streamer length L(t) and the peak electron
# density (log) over the window, made with alpha x 1.15; the fit starts from 1.0
# (`jaxspark.calibrate`, forward-mode derivatives: one parameter). L(t) alone barely moves in
# a short window, so the peak density carries most of the information here.

# %%
TRUTH = 1.15
extra = {"streamer_length": MaxField("length", "streamer_length", "m"),
         "max_electron_density": MaxElectronDensity()}
times = DT * np.arange(1, N_STEPS + 1)
specs = [dict(observable="streamer_length", time=times, label="L(t)"),
         dict(observable="max_electron_density", time=times, transform="log", label="max n_e(t)")]
data = cal.synthetic_data(scene, specs, {"chemistry.ionization": TRUTH}, t_end=WINDOW, dt=DT,
                          extra_observables=extra)  # noise-free; sigma = 1e-6 x value
FIT = {"alpha": {"targets": "chemistry.ionization", "bounds": (0.5, 2.0)}}
problem = cal.build_problem(scene, data, FIT, t_end=WINDOW, dt=DT, extra_observables=extra)
print("mode:", problem.mode, "| steps:", problem.schedule.n_steps, "| residuals:", problem.n_residuals)
result = cal.calibrate(problem=problem, optimizer="lbfgs", max_iter=30, tol=1e-14, progress=False)
fitted = result.multipliers["alpha"]
print(result.report["status"], "-", result.report["message"])
print(f"alpha multiplier: truth {TRUTH}, fitted {fitted:.6f} (error {fitted / TRUTH - 1:+.2e}), "
      f"{len(result.trace.history['loss'])} iterations")
assert abs(fitted / TRUTH - 1) < 0.02

# %% [markdown]
# ## The gradient against finite differences
#
# `problem.vg(theta)` returns the loss, its gradient and (forward mode) the Jacobian of the
# residuals r = (model - data) / sigma, so d model / d theta = J sigma: the derivative of the
# whole L(t) series with respect to the multiplier, from one forward-mode pass through the
# window. Checked against central differences (f(theta + e) - f(theta - e)) / 2e, e = 1e-3,
# at the start (multiplier 1.0).

# %%
n_L = len(times)
sig_L = np.asarray(data[0].sigma) * np.ones(n_L)


def evaluate(theta):
    loss, grad, r, J, _ = problem.vg(np.array([theta]))
    return float(loss), float(np.asarray(grad)[0]), np.asarray(r), np.asarray(J)[:, 0]


eps = 1e-3
loss0, g0, r0, J0 = evaluate(0.0)
loss_p, _, r_p, _ = evaluate(eps)
loss_m, _, r_m, _ = evaluate(-eps)
dL_ad = J0[:n_L] * sig_L
dL_fd = (r_p[:n_L] - r_m[:n_L]) / (2 * eps) * sig_L
g_fd = (loss_p - loss_m) / (2 * eps)
rel_L = np.max(np.abs(dL_ad - dL_fd)) / max(np.max(np.abs(dL_fd)), 1e-300)
print(f"dL(t)/dtheta: max {np.max(np.abs(dL_ad)):.3e} m; max |AD - FD| / max |FD| = {rel_L:.2e}")
print(f"d loss/dtheta at 1.0: AD {g0:.6e}, central FD {g_fd:.6e} (relative difference "
      f"{abs(g0 - g_fd) / abs(g_fd):.1e})")
L_data = np.asarray(data[0].value)
L_start = L_data + r0[:n_L] * sig_L
n_data = np.asarray(data[1].value)
fig, ax = plt.subplots(1, 3, figsize=(14, 3.4))
ax[0].plot(times * 1e9, L_data * 1e3, "o", ms=3, label=f"data (alpha x {TRUTH})")
ax[0].plot(times * 1e9, L_start * 1e3, "-", label="start (x 1.0)")
ax[0].set_xlabel("t (ns)"); ax[0].set_ylabel("L (mm)"); ax[0].legend(fontsize=8)
ax[1].semilogy(times * 1e9, n_data, "o", ms=3, label="data")
ax[1].semilogy(times * 1e9, n_data * np.exp(r0[n_L:] * np.asarray(data[1].sigma) / n_data), "-",
               label="start (x 1.0)")
ax[1].set_xlabel("t (ns)"); ax[1].set_ylabel("max n$_e$ (m$^{-3}$)"); ax[1].legend(fontsize=8)
ax[2].plot(times * 1e9, dL_ad * 1e3, "-", label="forward mode")
ax[2].plot(times * 1e9, dL_fd * 1e3, "o", ms=3, label="central differences")
ax[2].set_xlabel("t (ns)"); ax[2].set_ylabel("dL/d ln(alpha multiplier) (mm)"); ax[2].legend(fontsize=8)
fig.tight_layout(); plt.show()
assert abs(g0 - g_fd) < 0.05 * abs(g_fd)

# %% [markdown]
# ## What this shows, and what it does not
#
# At the small size (1 mm lattice, 0.2 ns; measured on the shared 2-core machine): the
# window shows the initial state, not a streamer — max|E| stays at the smeared seed's
# 2.13 MV/m, z(max|E|) moves by less than a micrometre (the ensemble's dL/dt of about -2 m/s
# is that drift, not a front), and L(t) depends on the multiplier only at the 1e-12 m level.
# What it does show: eight voltages run as one vmapped program, with the peak field and the
# ionisation growth of n_e rising monotonically with the background field; the fit recovers
# the planted 1.15 to ~1e-11 in 6 L-BFGS iterations, the information coming from the peak
# electron density; the forward-mode loss gradient agrees with central differences to ~3e-6
# and dL/dtheta to ~6e-4 (of a 4e-12 m derivative: finite-difference round-off).
#
# The full-size version of (b) — the default resolution (0.2 mm head spacing, 2202
# particles) and a 3 ns window, in which the ionisation front has formed below the seed —
# is `scripts/streamer_calibration.py` (writes docs/benchmarks/streamer_calibration.json);
# the velocity chart of (a) needs windows of several ns, in which the front moves by
# millimetres.
