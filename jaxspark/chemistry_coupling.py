"""Time-step limit of chemistry coupled with space charge (the "dielectric" limiter of a scene
with chemistry).

Dielectric relaxation damps a charge perturbation at the rate R = sigma / eps0, sigma = e sum_s
|z_s| n_s mu_s; the explicit drift multiplies it by 1 - tau R per stage and is stable for
tau R < 2. Chemistry changes sigma within the step: at particle k it grows at the rate

    g_k = sum_s |z_s| mu_s S_s / sum_s |z_s| mu_s n_s        [1/s]   (S_s = dn_s/dt, chemistry)

so over dt the conductivity the drift sees after the chemistry stage is R_k e^(g_k dt). The
limit resolves the relaxation at the conductivity the step ends with:

    dt_k R_k e^(g_k+ dt_k) = safety,    g_k+ = max(g_k, 0)

solved for dt_k by Newton on ln(dt) (monotone, six iterations from the growth-free value;
g dt is capped at 700). The charge growth of the particle itself is resolved by the chemistry
limiter (for "kernel_local": the own-species growth rate, :func:`own_growth_rate`). With
Solver.drift_scheme "semi_implicit" the drift (mu / (1 + tau R) with R after the chemistry
stage) is stable for any tau R and this limit does not apply (inf).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import transport as tr
from .units import ELEMENTARY_CHARGE, EPS0

__all__ = ["conductivity_growth_rate", "reactive_dielectric_dt", "own_growth_rate"]


def conductivity_growth_rate(scene, state, env, params):
    """(g (N,) 1/s, R (N,) 1/s): the chemistry's growth rate of the local conductivity and the
    relaxation rate sigma/eps0 of the drifting charged species at every particle."""
    mech = tr.scene_mechanism(scene)
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    src = mech.source(env.densities, env.E_abs, N_gas, state.gas_temperature, None,
                      params.get("chemistry"))
    num = jnp.zeros((n,), dtype)
    den = jnp.zeros((n,), dtype)
    mobilities = tr.mobility_of_each_species(scene, params, env.E_abs, N_gas)
    for i, sp in enumerate(scene.species):
        if sp.transport.motion != "drift" or sp.charge_number == 0:
            continue
        w = abs(sp.charge_number) * mobilities[i]
        num = num + w * src[:, i]
        den = den + w * jnp.abs(env.densities[:, i])
    ok = den > 0
    g = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    R = ELEMENTARY_CHARGE * den / EPS0
    return g, R


def reactive_dielectric_dt(scene, state, env, params, safety: float, iterations: int = 6):
    """Per-particle limit dt_k [s] (inf where nothing binds): see the module docstring."""
    R = env.rate_dielectric
    inf = jnp.asarray(jnp.inf, R.dtype)
    if scene.solver.drift_scheme == "semi_implicit":
        return jnp.full_like(R, inf)
    g, _ = conductivity_growth_rate(scene, state, env, params)
    gp = jnp.maximum(g, 0.0)
    ok = R > 0
    Rs = jnp.where(ok, R, 1.0)
    dt = safety / Rs
    # f(u) = u + ln R + min(g e^u, 700) - ln(safety), u = ln dt: f' = 1 + g dt (below the cap)
    for _ in range(int(iterations)):
        x = gp * dt
        f = jnp.log(dt) + jnp.log(Rs) + jnp.minimum(x, 700.0) - jnp.log(safety)
        fp = 1.0 + jnp.where(x < 700.0, x, 0.0)
        dt = jnp.exp(jnp.log(dt) - f / fp)
    return jnp.where(ok, dt, inf)


def own_growth_rate(scene, state, env, params):
    """|d S_s / d n_s| at every particle's own species s [1/s]: the rate at which its count grows
    or decays exponentially (ionisation - attachment - recombination ...), the chemistry
    limiter of the "kernel_local" coupling. Production from the other species (linear in time,
    integrated exactly by the exponential and Rosenbrock paths) does not bind, so a particle
    with a tiny count fed by its neighbours does not stall the step."""
    import jax

    mech = tr.scene_mechanism(scene)
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    onehot = (state.species[:, None] == jnp.arange(scene.n_species)[None, :]).astype(dtype)

    def src(d):
        return mech.source(d, env.E_abs, N_gas, state.gas_temperature, None,
                           params.get("chemistry"))

    _, dS = jax.jvp(src, (env.densities,), (onehot,))
    return jnp.abs(jnp.sum(dS * onehot, axis=-1))
