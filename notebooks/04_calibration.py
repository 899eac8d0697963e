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
# # 04 — Calibration: recover planted reaction rates from synthetic data
#
# Because the whole rollout is differentiable, reaction rates (and mobilities, softening, the
# tip charge, ...) can be *fitted* to measurements. `jaxspark.calibrate` fits log-multipliers
# of entries of the scene's `params` pytree by least squares over observables of a run, with
# exact derivatives (forward mode for a few parameters, reverse mode for many), and reports
# which parameters the data identify.
#
# Here the truth is known: an electron avalanche in a uniform 5 MV/m field (the `avalanche`
# validation scene, Morrow–Lowke chemistry) whose ionisation rate is multiplied by 1.7 and
# whose attachment (both the two- and three-body reactions, tied) by 0.6. The "measurements"
# are the *analytic* totals of electrons and ions at those rates with 1 % noise. The fit starts
# from the unmodified rates (multipliers 1) and should find 1.7 and 0.6.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

from jaxspark import calibrate as cal
from jaxspark import scenes

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
T_END = 1e-9  # s
N_STEPS = 5 if SMALL else 10
MAX_ITER = 60 if SMALL else 150
TRUTH = {"ionization": 1.7, "attachment": 0.6}

# %% [markdown]
# ## The scene and its analytic answer
#
# With no space charge, recombination or detachment, the totals obey
# `N_e = N_e0 e^{nu t}`, `N_+ = N_+0 + nu_i N_e0 (e^{nu t} - 1)/nu`,
# `N_- = N_-0 + nu_a N_e0 (e^{nu t} - 1)/nu` with `nu = nu_i - nu_a`.

# %%
scene = scenes.get("avalanche", n_per_axis=1, chemistry_substeps=1, t_end=T_END)
print(scene.description)
print("fit-able parameters:", cal.param_names(scene)[:12], "...")
nu_i, nu_a = scene.reference.frequencies()
print(f"Morrow–Lowke at the scene's field: nu_i = {nu_i:.4g} 1/s, nu_a = {nu_a:.4g} 1/s")


def analytic_totals(times, k_ion, k_att):
    e0, p0, m0 = scene.reference.totals0
    nu = k_ion * nu_i - k_att * nu_a
    g = np.expm1(nu * times) / nu
    return {"e": e0 * np.exp(nu * times), "M+": p0 + k_ion * nu_i * e0 * g, "M-": m0 + k_att * nu_a * e0 * g}


times = np.arange(1, N_STEPS + 1) * T_END / N_STEPS
rng = np.random.default_rng(1)
true = analytic_totals(times, TRUTH["ionization"], TRUTH["attachment"])
data = [cal.Series("counts", times, v * (1 + 0.01 * rng.standard_normal(v.shape)), 0.01 * v,
                   species=s, transform="log") for s, v in true.items()]

# %% [markdown]
# ## The problem and the fit
#
# `fit` names what is fitted: `ionization` scales the rate of the reaction of that name,
# `attachment` scales two reactions together. Bounds are multipliers. The run uses a fixed
# step (dt = T/N_STEPS), so its step sequence does not depend on the parameters.

# %%
FIT = {"ionization": {"targets": "ionization", "bounds": (0.1, 10.0)},
       "attachment": {"targets": ["attachment2", "attachment3"], "bounds": (0.1, 10.0)}}
problem = cal.build_problem(scene, data, FIT, t_end=T_END, dt=T_END / N_STEPS)
print("mode:", problem.mode, "| steps:", problem.schedule.n_steps, "| parameters:", problem.names)
result = cal.calibrate(problem=problem, optimizer="adam", learning_rate=0.1, lr_schedule="cosine",
                       max_iter=MAX_ITER, progress=False)
print(result.report["status"], "-", result.report["message"])
print(f"{'parameter':<12}{'truth':>8}{'fitted':>10}{'68% interval':>24}{'identifiable':>14}")
for name, t in TRUTH.items():
    p = result.report["params"][name]
    lo, hi = p["interval_68"]
    print(f"{name:<12}{t:>8.3f}{result.multipliers[name]:>10.4f}{f'[{lo:.3f}, {hi:.3f}]':>24}{str(p['identifiable']):>14}")
rel = {n: abs(result.multipliers[n] / t - 1) for n, t in TRUTH.items()}
print("relative errors:", {n: f"{v:.2%}" for n, v in rel.items()})
assert max(rel.values()) < 0.05, rel

# %% [markdown]
# The 68 % intervals come from the noise alone (the Fisher information of the 1 % errors);
# they do not include the bias of the 5-step fixed-dt run against the exact exponential, which
# is why a fitted value can sit just outside its interval while within a few per cent of the
# truth. More steps (the full-size run) shrink that bias.
#
# ## What the optimizer did, and the fit against the data

# %%
h = result.trace.history
fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
ax[0].semilogy(h["iteration"], h["loss"]); ax[0].set_xlabel("iteration"); ax[0].set_ylabel("loss")
th = np.exp(np.asarray(h["theta"]))
for j, name in enumerate(problem.names):
    ax[1].plot(h["iteration"], th[:, j], label=name)
    ax[1].axhline(TRUTH[name], color=f"C{j}", ls=":", lw=1)
ax[1].set_xlabel("iteration"); ax[1].set_ylabel("multiplier"); ax[1].legend()
fine = np.linspace(0, T_END, 100)
fitted = analytic_totals(fine, result.multipliers["ionization"], result.multipliers["attachment"])
for j, s in enumerate(data):
    ax[2].errorbar(s.time * 1e9, s.value, yerr=s.sigma, fmt="o", ms=3, color=f"C{j}", label=f"data {s.species}")
    ax[2].plot(fine * 1e9, fitted[s.species], color=f"C{j}", lw=1)
ax[2].set_yscale("log"); ax[2].set_xlabel("t (ns)"); ax[2].set_ylabel("total count"); ax[2].legend(fontsize=8)
fig.tight_layout(); plt.show()

# %% [markdown]
# ## Identifiability
#
# `report` carries the Fisher-information analysis at the optimum: standard deviations of the
# log-multipliers and the directions the data do not constrain. Fitting *three* parameters
# here (the two attachment reactions separately) would leave one combination unidentified:
# the data see only their sum. The same fit runs from a TOML file:
# `jaxspark calibrate examples/calibrate_avalanche.toml` (there the data come from the model
# itself, a `[synthetic]` table).

# %%
print("unidentified combinations:", result.report["unidentified"])
print({n: round(p["std_log"], 5) for n, p in result.report["params"].items()})
