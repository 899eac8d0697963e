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
# # 01 — The leader tip: the paper's case study
#
# The paper models the tip of a negative leader in air as a point charge (the channel tip)
# surrounded by n = 46 model particles that carry the *net* charge of the avalanche zone.
# The particles move in the field of the tip and of each other (axisymmetric rings in an
# (r, z) box of 20 cm), until a steady state: power extracted from the field = power lost in
# collisions, and the mean velocity no longer changes.
#
# This notebook
# 1. builds the scene and shows how its initial condition is derived,
# 2. runs it exactly as `jaxspark run leader-tip --out leader_tip.h5` does (an H5MD file),
# 3. draws the paper's Fig. 3 (particles next to the tip) and Fig. 4 (radial profiles),
# 4. compares the summary with the numbers the paper reports.
#
# Set `JAXSPARK_NOTEBOOK_SMALL=1` (the test suite does) for a short run: same scene, 20 ns
# instead of 125 ns.

# %%
import json
import os
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np
from IPython.display import Image, display

import jaxspark
from jaxspark import cli, io, plot, scenes

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
T_END = 2.0e-8 if SMALL else 1.25e-7  # s
print("jaxspark", jaxspark.__version__, "| jax", jax.__version__, "| small:", SMALL)

# %% [markdown]
# ## The scene
#
# `jaxspark.scenes.get("leader-tip", **overrides)` builds a static, hashable `Scene`. Its
# keyword defaults are the overrides a TOML file or `--set key=value` may change.

# %%
print(scenes.describe("leader-tip"))
print({k: v for k, v in scenes.defaults("leader-tip").items() if k in ("n", "seed", "model", "t_end", "tip_potential", "tip_max_field")})
scene = scenes.get("leader-tip", n=46, seed=0)
print(scene.description)

# %% [markdown]
# The initial condition is derived, not copied (the paper's references are not available):
# a tip sphere at U = 100 kV with a 1.5e7 V/m surface field gives the tip radius and charge;
# avalanches from seed electrons grow by the integral of (alpha - eta) along the field
# (Morrow–Lowke coefficients), capped at the Raether–Meek limit; the resulting net charge
# density is positive near the tip and negative further out. The 46 particles are sampled
# with that density as weight, and the central point charge is least-squares fitted so that
# it and the particles reproduce the initial field.

# %%
init = scene.initial
state0 = scene.initial_state()
print(f"fitted central charge Q_c = {init.fitted_charge:.4g} C, rms field residual {init.fit_rel_rms:.1%}")
from jaxspark import diagnostics
q = np.asarray(diagnostics.total_charge(scene, state0))
print(f"{int(state0.alive.sum())} particles; particle charge by species {q} C (net, sums to ~0: the zone is neutral)")

# %% [markdown]
# ## The run
#
# `jaxspark.cli.main([...])` is the `jaxspark` command in-process: it runs the scene chunk by
# chunk (compiled `lax.scan` blocks), writes H5MD frames and a checkpoint, and stops at
# `--t-end` or at the steady state.

# %%
workdir = tempfile.mkdtemp(prefix="jaxspark_nb01_")
out = os.path.join(workdir, "leader_tip.h5")
rc = cli.main(["run", "leader-tip", "--n", "46", "--t-end", repr(T_END), "--out", out, "--no-progress"])
assert rc == 0, rc
traj = io.read_h5md(out)
print(traj.n_frames, "frames; final t =", float(traj.time[-1]), "s; step", int(traj.step[-1]))

# %% [markdown]
# ## Fig. 3 and Fig. 4
#
# `jaxspark.plot.plot_run` (what `jaxspark plot F.h5 --out DIR` calls) writes the particle
# picture in the 4 cm window next to the tip (marker size ~ log |Q|, segment = velocity), the
# radial profiles of positive-ion density, ion temperature and field strength (SPH curves
# through the particle values), and the observables.

# %%
paths = plot.plot_run(traj, os.path.join(workdir, "figures"))
for p in paths:
    print(os.path.basename(p))
    display(Image(filename=p, width=720))

# %% [markdown]
# The observables are time series in the file too (one row every `observe_every` steps):

# %%
obs = traj.observables
fig, ax = plt.subplots(1, 2, figsize=(10, 3.4))
ax[0].plot(obs["power"].time * 1e9, obs["power"].value, label="power extracted Q E.v")
ax[0].plot(obs["collisional_loss"].time * 1e9, obs["collisional_loss"].value, "--", label="collisional loss")
ax[0].set_xlabel("t (ns)"); ax[0].set_ylabel("W"); ax[0].legend()
mv = np.asarray(obs["mean_velocity"].value)
ax[1].plot(obs["mean_velocity"].time * 1e9, mv[:, 0], label="mean v_r")
ax[1].plot(obs["mean_velocity"].time * 1e9, mv[:, 1], label="mean v_z")
ax[1].set_xlabel("t (ns)"); ax[1].set_ylabel("m/s"); ax[1].legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# ## Summary against the paper
#
# `jaxspark summary F.h5` prints this object (here `cli.file_summary`). The paper reports, for
# n = 46 at t = 1.25e-7 s: about 160 steps per particle, total power 2.7e12 erg/s
# (2.7e5 W), maximum speed 4.6e8 cm/s.

# %%
summary = cli.file_summary(traj)
paper = {"steps per particle": 160, "total power (W)": 2.7e5, "max speed (cm/s)": 4.6e8}
ours = {"steps per particle": summary.get("final_step"),
        "total power (W)": summary.get("total_power_W"),
        "max speed (cm/s)": summary.get("max_speed_cm_s")}
print(f"{'quantity':<22}{'paper':>12}{'jaxspark':>14}   (t = {summary['final_time_s']:.3g} s)")
for k in paper:
    v = ours[k]
    print(f"{k:<22}{paper[k]:>12.3g}{(v if v is not None else float('nan')):>14.4g}")
print("stop reason:", summary["stop_reason"])
if SMALL:
    print("(small run: 20 ns instead of 125 ns, so fewer steps; unset JAXSPARK_NOTEBOOK_SMALL for the full case)")
print("energy ledger:", json.dumps(summary.get("energy_ledger")))
print("charge ledger relative residual:", (summary.get("charge_ledger") or {}).get("relative_residual"))

# %% [markdown]
# **Reading the comparison honestly.** The step count is set by the scene's `dt_max`
# (steady_window / 10 = 1 ns): with ion-mobility drift of the net charge no physical
# time-step limiter binds, so "~160 steps" is reproduced by construction, not by physics.
# The total power is orders of magnitude below the paper's: the net-charge particles drift
# with the ion mobility, and the paper's 2.7e5 W (and 4.6e8 cm/s, electron-like speeds)
# suggest its particles carried electron-like mobilities. See the README's limitations and
# `scripts/leader_tip_convergence.py` for the convergence with n over seeds.
