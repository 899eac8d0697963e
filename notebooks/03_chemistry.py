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
# # 03 — Chemistry: mechanisms, rates against E/N, a stiff solve, explicit against implicit
#
# The source term `S_i` of the paper's continuity equation (eq. 1, 5) is the discharge
# chemistry: electron-impact ionisation, attachment, recombination, detachment. In jaxspark a
# mechanism is *data* (`jaxspark.chemistry.Mechanism`: species, reactions, rate laws), and
# `jaxspark.chemistry.integrate` advances every particle's densities by a time step at its own
# field, with a choice of stiff solvers.
#
# `JAXSPARK_NOTEBOOK_SMALL=1` trims the sweeps (and skips the diffrax Kvaerno5 comparison).

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from scipy.integrate import solve_ivp

from jaxspark import chemistry as ch
from jaxspark.chemistry import air

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
print("small:", SMALL)

# %% [markdown]
# ## Mechanisms
#
# The built-ins, and the dry-air Morrow–Lowke (1997) mechanism in full:

# %%
print(ch.available_mechanisms())
mech = ch.get_mechanism("air_morrow_lowke")
print(mech.describe())

# %% [markdown]
# ## Rates against the reduced field E/N
#
# `air.morrow_lowke(E, N)` gives the Morrow–Lowke coefficients (SI) at field E (V/m) and gas
# density N (m^-3): drift velocity, alpha, eta (two- and three-body attachment). The
# ionisation frequency is `nu_i = alpha |W_e|`, the attachment frequency `nu_a = eta |W_e|`;
# the breakdown field is where they are equal.

# %%
N = air.N0_MORROW_LOWKE  # m^-3, 1 atm 293 K as in Morrow & Lowke
E = jnp.geomspace(5e5, 3e7, 300)  # V/m
c = air.morrow_lowke(E, N)
td = np.asarray(c.reduced_field)
E_k = air.breakdown_field(N)
print(f"N = {N:.4g} m^-3; breakdown field E_k = {E_k:.4g} V/m = {E_k / N / 1e-21:.1f} Td")
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
ax[0].loglog(td, np.asarray(c.ionization_frequency), label="ionisation nu_i")
ax[0].loglog(td, np.asarray(c.attachment_frequency), label="attachment nu_a")
ax[0].axvline(E_k / N / 1e-21, color="grey", lw=0.8, ls="--", label="breakdown")
ax[0].set_xlabel("E/N (Td)"); ax[0].set_ylabel("1/s"); ax[0].legend()
ax[1].loglog(td, np.asarray(c.drift_velocity), label="|W_e| (m/s)")
ax[1].loglog(td, np.asarray(c.diffusion) * 1e5, label="D_e (m^2/s) x 1e5")
ax[1].set_xlabel("E/N (Td)"); ax[1].legend()
fig.tight_layout(); plt.show()

# %% [markdown]
# The same numbers through the mechanism: `rate_coefficients` evaluates every reaction's rate
# law (first order in 1/s, second order in m^3/s, already multiplied by the background
# densities). Rate laws are differentiable: d nu_i / dE by `jax.grad`.

# %%
k = np.asarray(mech.rate_coefficients(jnp.array([5e6]), N, 300.0))[0]
for name, v in zip(mech.reaction_names, k):
    print(f"{name:<18}{v:12.4g}")
dnu = jax.grad(lambda e: air.morrow_lowke(e, N).ionization_frequency)(5e6)
print(f"d nu_i / dE at 5 MV/m: {float(dnu):.4g} 1/(s V/m)")

# %% [markdown]
# ## A stiff solve
#
# One particle above breakdown (E = 5 MV/m): electrons avalanche and attachment feeds the
# negative ions (recombination, 2e-13 m^3/s, only caps the growth at much higher densities). Each time of the output grid is one
# `integrate` call from t = 0 — all of them at once, because `dt` may be an array (one value
# per "particle"). The reference is scipy's Radau on the same right-hand side.

# %%
E0 = 5e6
n0 = np.array([1e16, 1e16, 0.0])  # e, M+, M- in m^-3
T_END = 2e-9 if SMALL else 5e-9
times = np.linspace(T_END / 20, T_END, 20)

rhs = jax.jit(lambda y: mech.source(y[None, :], jnp.array([E0]), N, 300.0)[0])
jac = jax.jit(jax.jacfwd(lambda y: mech.source(y[None, :], jnp.array([E0]), N, 300.0)[0]))
ref = solve_ivp(lambda t, y: np.asarray(rhs(jnp.asarray(y))), (0, T_END), n0, method="Radau",
                t_eval=times, rtol=1e-10, atol=1e3, jac=lambda t, y: np.asarray(jac(jnp.asarray(y))))
P = len(times)
batch = jnp.broadcast_to(jnp.asarray(n0), (P, 3))
sub = ch.recommended_substeps(mech, E0, N, T_END)
fast = np.asarray(ch.integrate(mech, batch, E0, N, 300.0, jnp.asarray(times), method="rosenbrock", substeps=sub))
fig, ax = plt.subplots(figsize=(6, 3.8))
for i, s in enumerate(mech.species_names):
    ax.semilogy(ref.t * 1e9, ref.y[i], "k-", lw=0.8)
    ax.semilogy(times * 1e9, fast[:, i], "o", ms=4, label=f"{s} (rosenbrock, {sub} substeps)")
ax.set_xlabel("t (ns)"); ax.set_ylabel("density (m^-3)"); ax.legend(fontsize=8)
ax.set_title("E = 5 MV/m; black: scipy Radau (rtol 1e-10)")
plt.show()
print("max relative difference from Radau:", float(np.max(np.abs(fast - ref.y.T) / np.maximum(ref.y.T, 1e10))))
if not SMALL:
    acc = np.asarray(ch.integrate(mech, batch, E0, N, 300.0, jnp.asarray(times), method="kvaerno5"))
    print("kvaerno5 (diffrax, adaptive) max relative difference:",
          float(np.max(np.abs(acc - ref.y.T) / np.maximum(ref.y.T, 1e10))))

# %% [markdown]
# ## Stability: explicit Euler against the linearly implicit Rosenbrock step
#
# Below breakdown (E = 1 MV/m) attachment removes electrons at `nu_a` ~ 7e6 1/s. Over one
# transport step of 1 us (`nu_a dt` ~ 7), explicit Euler with a few substeps has `nu_a * substep >> 2` and
# goes negative / explodes; the Rosenbrock path (`method="rosenbrock"`, the default) stays
# bounded and positive at any substep count and converges as substeps grow.

# %%
E1, DT = 1e6, 1e-6
n1 = np.array([1e16, 1e16, 0.0])
nu_a = float(air.morrow_lowke(E1, N).attachment_frequency)
print(f"nu_a = {nu_a:.3g} 1/s, nu_a * dt = {nu_a * DT:.3g}")
rhs1 = jax.jit(lambda y: mech.source(y[None, :], jnp.array([E1]), N, 300.0)[0])
jac1 = jax.jit(jax.jacfwd(lambda y: mech.source(y[None, :], jnp.array([E1]), N, 300.0)[0]))
ref1 = solve_ivp(lambda t, y: np.asarray(rhs1(jnp.asarray(y))), (0, DT), n1, method="Radau",
                 rtol=1e-10, atol=1e3, jac=lambda t, y: np.asarray(jac1(jnp.asarray(y)))).y[:, -1]
subs = (1, 2, 4, 32) if SMALL else (1, 2, 4, 8, 16, 32, 64, 256)
errs = {"euler": [], "rosenbrock": []}
for m in errs:
    for s in subs:
        out = np.asarray(ch.integrate(mech, jnp.asarray(n1)[None], E1, N, 300.0, DT, method=m, substeps=s))[0]
        ok = np.all(np.isfinite(out))
        errs[m].append(float(np.max(np.abs(out - ref1) / ref1)) if ok else np.inf)
        print(f"{m:<11} substeps {s:>4}: e, M+, M- = {out}  (min {out.min():.3g})")
plt.figure(figsize=(5.5, 3.6))
for m, e in errs.items():
    e = np.asarray(e)
    plt.loglog(np.asarray(subs)[np.isfinite(e)], np.maximum(e[np.isfinite(e)], 1e-16), "o-", label=m)
plt.xlabel("substeps per 1 us step"); plt.ylabel("max relative error vs Radau")
plt.legend(); plt.title("E = 1 MV/m: stiff attachment"); plt.show()

# %% [markdown]
# The trade-off in speed, accuracy and cost across all paths (with scipy's per-particle loop
# as the baseline) is measured by `scripts/bench_chemistry.py` → `docs/benchmarks/chemistry.json`;
# notebook 06 draws it.
