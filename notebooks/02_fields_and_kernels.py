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
# # 02 — SPH kernels, softening, and the field: direct against tree
#
# Three things every jaxspark run relies on:
# 1. the SPH kernels `W(r, h)` (`jaxspark.kernels`): density sums, smoothing, gradients;
# 2. the softened Coulomb pair field (`jaxspark.field`): the paper's alpha softening, Plummer,
#    or the field of a charge smeared over the kernel (exactly Coulomb beyond the support);
# 3. the two field solvers, `method="direct"` (blocked all pairs, O(N^2)) and `method="tree"`
#    (a Barnes–Hut / multipole tree, O(N log N)), and how accurate the tree is.
#
# `JAXSPARK_NOTEBOOK_SMALL=1` shrinks the particle counts.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from jaxspark import kernels, units
from jaxspark.field import electric_field

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
N_TREE = 1500 if SMALL else 20000
print("small:", SMALL, "| tree test with N =", N_TREE)

# %% [markdown]
# ## 1. The kernels
#
# `W(r, h) = sigma_d / h^d f(r/h)` with compact support (2h for the cubic M4 spline, the
# quintic has 3h, the Wendland kernels 2h). Each integrates to one over space.

# %%
NAMES = ("cubic", "quintic", "wendland_c2", "wendland_c4")
h = 1.0
r = np.linspace(0.0, 3.2, 400)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.4))
for name in NAMES:
    k = kernels.get_kernel(name)
    ax[0].plot(r, np.asarray(k.w(r, h, 3)), label=name)
    ax[1].plot(r, np.asarray(k.dw_dr(r, h, 3)), label=name)
ax[0].set_title("W(r, h = 1) in 3-D"); ax[1].set_title("dW/dr")
for a in ax:
    a.set_xlabel("r / h"); a.legend()
fig.tight_layout(); plt.show()

# normalisation: integral of W over space in 1, 2 and 3 dimensions (trapezoid on a fine grid)
rr = np.linspace(0.0, 3.5, 200001)
shell = {1: 2.0 * np.ones_like(rr), 2: 2 * np.pi * rr, 3: 4 * np.pi * rr**2}
for name in NAMES:
    k = kernels.get_kernel(name)
    ints = []
    for d in (1, 2, 3):
        try:
            ints.append(f"{np.trapezoid(shell[d] * np.asarray(k.w(rr, h, d)), rr):.10f}")
        except ValueError:  # the Wendland kernels are defined for d = 2, 3 only
            ints.append("     n/a    ")
    print(f"{name:<12} integral in 1d/2d/3d: " + "  ".join(ints))

# %% [markdown]
# `grad_w` is safe at `r = 0` (the "double-where" trick), so even reverse-mode derivatives of
# a density sum are finite when two particles coincide:

# %%
k = kernels.get_kernel("cubic")
dx0 = jnp.zeros(3)
print("grad_w at dx = 0:", k.grad_w(dx0, 0.5))
print("its Jacobian (reverse mode) at dx = 0, all finite:",
      bool(jnp.all(jnp.isfinite(jax.jacrev(lambda d: k.grad_w(d, 0.5))(dx0)))))

# %% [markdown]
# ## 2. Softening
#
# The paper softens every pair with a length alpha, `E = Q r_vec / (4 pi eps0 |r| (r^2 + alpha^2))`,
# and then smooths with the spline kernel. jaxspark offers that form (`softening=alpha`),
# Plummer (`kernel="plummer"`) and the field of a charge smeared over an SPH kernel
# (`kernel="cubic"` etc.), which is *exactly* Coulomb beyond the kernel's support.
#
# The field of one charge on a probe at distance r, vmapped over r:

# %%
Q = 1e-12  # C
r = jnp.geomspace(1e-5, 1e-2, 200)  # m
a = 1e-3  # m: alpha and h


def probe(rv, **opts):
    pos = jnp.array([[0.0, 0.0, 0.0], [rv, 0.0, 0.0]])
    return electric_field(pos, jnp.array([Q, 0.0]), geometry="3d", **opts)[1, 0]


forms = {
    "bare Coulomb": {},
    "paper alpha = 1 mm": {"softening": a},
    "Plummer h = 1 mm": {"kernel": "plummer", "h": a},
    "cubic spline h = 1 mm": {"kernel": "cubic", "h": a},
    "Wendland C2 h = 1 mm": {"kernel": "wendland_c2", "h": a},
}
coulomb = Q / (4 * np.pi * units.EPS0 * np.asarray(r) ** 2)
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
for label, opts in forms.items():
    E = np.asarray(jax.vmap(lambda rv: probe(rv, **opts))(r))
    ax[0].loglog(r, E, label=label)
    ax[1].semilogx(r, E / coulomb, label=label)
ax[0].set_ylabel("E (V/m)"); ax[1].set_ylabel("E / Coulomb")
for a_ in ax:
    a_.set_xlabel("r (m)"); a_.axvline(2 * a, color="grey", lw=0.5)
ax[1].legend(fontsize=8)
fig.tight_layout(); plt.show()
E_cubic_far = np.asarray(jax.vmap(lambda rv: probe(rv, kernel="cubic", h=a))(r[r > 2 * a]))
print("cubic-softened field beyond 2h, max |E/Coulomb - 1| =",
      float(np.max(np.abs(E_cubic_far / coulomb[np.asarray(r) > 2 * a] - 1))))

# %% [markdown]
# The compact-support forms are what makes the tree exact in the far field: beyond the support
# there is nothing to approximate but the multipole expansion of bare Coulomb.
#
# Everything is differentiable. The force on the probe is minus the gradient of its energy,
# and `jax.grad` through `electric_field` gives the field's derivative with respect to the
# softening length itself:

# %%
dE_dh = jax.grad(lambda hh: probe(1.5e-3, kernel="cubic", h=hh))(1e-3)
print(f"dE/dh at r = 1.5 mm, h = 1 mm: {float(dE_dh):.4g} V/m per m")

# %% [markdown]
# ## 3. Direct against tree
#
# A random cloud of charges of both signs in 3-D, spline-softened. The tree's error is the
# multipole truncation of the far pairs; it falls as the opening angle theta shrinks.

# %%
key = jax.random.PRNGKey(0)
k1, k2 = jax.random.split(key)
pos = jax.random.normal(k1, (N_TREE, 3)) * 1e-3
q = jax.random.normal(k2, (N_TREE,)) * 1e-15
hk = 2e-4
E_direct = electric_field(pos, q, kernel="cubic", h=hk, method="direct")
norm = np.linalg.norm(np.asarray(E_direct), axis=1)
rows = []
for theta in ((0.5,) if SMALL else (0.2, 0.3, 0.5, 0.7, 0.9)):  # small: one compiled tree
    E_tree = electric_field(pos, q, kernel="cubic", h=hk, method="tree", theta=theta)
    err = np.linalg.norm(np.asarray(E_tree - E_direct), axis=1) / np.maximum(norm, 1e-300)
    rows.append((theta, np.median(err), np.percentile(err, 99), err.max()))
    print(f"theta = {theta}: relative error median {rows[-1][1]:.2e}, p99 {rows[-1][2]:.2e}, max {rows[-1][3]:.2e}")
plt.figure(figsize=(5, 3.4))
th = [r_[0] for r_ in rows]
plt.semilogy(th, [r_[1] for r_ in rows], "o-", label="median")
plt.semilogy(th, [r_[2] for r_ in rows], "s-", label="99th percentile")
plt.xlabel("opening angle theta"); plt.ylabel("|E_tree - E_direct| / |E_direct|")
plt.title(f"tree accuracy, 3-D, N = {N_TREE}"); plt.legend(); plt.show()

# %% [markdown]
# `method="auto"` picks the tree at and above the measured direct/tree crossover
# (`jaxspark.field.tree.crossover()`, written by `scripts/bench_tree.py`). For timing and
# accuracy across N, see notebook 06 and `docs/benchmarks/`.

# %%
from jaxspark.field import tree as field_tree

print("crossover record:", field_tree.crossover().get("crossover_n"))
print("auto at N = 46 (axisym):", field_tree.choose_method(46, "axisym"),
      "| at N = 10^5 (3d):", field_tree.choose_method(100_000, "3d"))
