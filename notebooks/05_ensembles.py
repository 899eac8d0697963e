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
# # 05 — Ensembles: seeds of the leader tip, mean and spread; sharding
#
# The paper places its 46 model particles *at random* with the charge density as weight, so
# any single run is one draw. `jaxspark.ensemble` runs many draws at once: one initial state
# per PRNG key (built on the host), stacked into one batched State, then one fixed-length
# rollout `jax.vmap`-ed over the members and `jax.jit`-ed with the member axis sharded over
# the devices JAX sees. The result holds every member's observables and their mean and
# spread.
#
# `JAXSPARK_NOTEBOOK_SMALL=1` uses 4 members and 20 ns.

# %%
import os

import jax

jax.config.update("jax_enable_x64", True)
import matplotlib.pyplot as plt
import numpy as np

from jaxspark import scenes
from jaxspark.ensemble import ensemble, make_mesh

SMALL = os.environ.get("JAXSPARK_NOTEBOOK_SMALL", "") == "1"
M = 4 if SMALL else 16
T_END = 2e-8 if SMALL else 1.25e-7  # s
DT = 1e-9  # s: a fixed step, so every member takes the same steps
print("devices:", jax.devices())
print(f"{M} members, t_end = {T_END:g} s, dt = {DT:g} s")

# %% [markdown]
# ## A seed ensemble
#
# `keys=M` derives M keys from the scene's seed; member i's particles are sampled with key i
# and the central charge is refitted for that draw.

# %%
scene = scenes.get("leader-tip", n=46)
res = ensemble(scene, keys=M, t_end=T_END, dt=DT)
print(f"{res.n_members} members on {res.n_devices} device(s), {res.n_steps} steps each; "
      f"all reached t_end: {bool(res.reached_t_end.all())}")

# %% [markdown]
# ## Mean and spread
#
# `res.observables[name]` is (M, T, ...); `res.mean` / `res.std` (ddof = 1) are over members.

# %%
t = np.asarray(res.observables["time"][0]) * 1e9
fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
for name, a in (("power", ax[0]), ("collisional_loss", ax[1])):
    v = np.asarray(res.observables[name])
    for i in range(v.shape[0]):
        a.plot(t, v[i], color="grey", lw=0.6, alpha=0.7)
    mu, sd = np.asarray(res.mean[name]), np.asarray(res.std[name])
    a.plot(t, mu, "k", lw=2, label="mean")
    a.fill_between(t, mu - sd, mu + sd, color="C0", alpha=0.3, label="mean ± std")
    a.set_xlabel("t (ns)"); a.set_ylabel(f"{name} (W)"); a.legend()
fig.tight_layout(); plt.show()
p_end = np.asarray(res.observables["power"])[:, -1]
print(f"final power: mean {p_end.mean():.4g} W, std {p_end.std(ddof=1):.3g} W "
      f"({p_end.std(ddof=1) / abs(p_end.mean()):.1%} of the mean) over {M} seeds")
print("standard error of the mean:", f"{p_end.std(ddof=1) / np.sqrt(M):.3g} W")

# %% [markdown]
# The spread is the sampling noise of a 46-particle model: it falls as 1/sqrt(n) with more
# particles (see `scripts/leader_tip_convergence.py`) and the mean's error as 1/sqrt(M) with
# more members. Members can also differ in *params* (a parameter scan) — pass a list of
# params pytrees or a batched pytree as `params=`.

# %%
base = scene.default_params()
mult = np.linspace(0.9, 1.2, M)  # tip-charge multipliers, one per member
scan = jax.tree_util.tree_map(lambda a: np.broadcast_to(np.asarray(a), (M,) + np.shape(a)).copy(), base)
scan["log_external"] = np.log(mult)
res_p = ensemble(scene, params=scan, t_end=T_END, dt=DT)  # same shapes as above: same program
p_scan = np.asarray(res_p.observables["power"])[:, -1]
plt.figure(figsize=(5, 3.4))
plt.plot(mult, p_scan, "o-")
plt.xlabel("tip charge multiplier"); plt.ylabel("final power (W)")
plt.title("a parameter scan as one vmapped run"); plt.show()
print("multiplier -> final power (W):", ", ".join(f"{m:.2f} -> {p:.1f}" for m, p in zip(mult, p_scan)))

# %% [markdown]
# ## Sharding
#
# The member axis is laid out with `NamedSharding(Mesh(devices, ("ens",)), P("ens"))`: XLA
# splits the members over the devices (the member count is padded to a multiple of the device
# count). On one CPU there is a single device; on a GPU node every GPU gets a share. To try it
# on a CPU, start Python with fake host devices:
#
# ```bash
# XLA_FLAGS=--xla_force_host_platform_device_count=4 python -c "import jax; print(jax.devices())"
# ```
#
# On a cluster call `jax.distributed.initialize()` (auto-detected under Slurm / Open MPI) at
# the start of each process; `jax.devices()` then lists every host's devices and the same
# `ensemble` call shards over all of them. `tests/test_ensemble.py` checks that 4 fake devices
# give the same numbers as one.

# %%
mesh = make_mesh()
print(mesh)
print("shard=False runs everything on the default device:", jax.devices()[0])
