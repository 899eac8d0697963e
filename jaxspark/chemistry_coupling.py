"""Time-step limit of chemistry coupled with space charge (the "dielectric" limiter of a scene
with chemistry).

Dielectric relaxation damps a charge perturbation at the rate R = sigma / eps0, sigma = e sum_s
|z_s| n_s mu_s; the explicit drift multiplies it by 1 - tau R per stage and is stable for
tau R < 2. Chemistry changes sigma within the step: at particle k it grows at the rate

    g_k = sum_s |z_s| mu_s S_s / sum_s |z_s| mu_s n_s        [1/s]   (S_s = dn_s/dt, chemistry)

so over dt the conductivity the drift sees after the chemistry stage is R_k e^(g_k dt). The
limit resolves both that growth and the charge growth itself:

    dt_k (R_k e^(g_k+ dt_k) + g_k+) = safety,    g_k+ = max(g_k, 0)

solved for dt_k by Newton on ln(dt) (monotone, four iterations from the growth-free value).
With Solver.drift_scheme "semi_implicit" the drift (mu / (1 + tau R) with R after the
chemistry stage) is stable for any tau R, and only the growth term binds: dt_k = safety / g_k+.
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
    for i, sp in enumerate(scene.species):
        if sp.transport.motion != "drift" or sp.charge_number == 0:
            continue
        idx = jnp.full((n,), i, dtype=jnp.int32)
        mu = tr.species_mobility(scene, params, idx, env.E_abs, N_gas)
        w = abs(sp.charge_number) * mu
        num = num + w * src[:, i]
        den = den + w * jnp.abs(env.densities[:, i])
    ok = den > 0
    g = jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)
    R = ELEMENTARY_CHARGE * den / EPS0
    return g, R


def reactive_dielectric_dt(scene, state, env, params, safety: float, iterations: int = 4):
    """Per-particle limit dt_k [s] (inf where nothing binds): see the module docstring."""
    g, _ = conductivity_growth_rate(scene, state, env, params)
    gp = jnp.maximum(g, 0.0)
    R = env.rate_dielectric
    inf = jnp.asarray(jnp.inf, R.dtype)
    if scene.solver.drift_scheme == "semi_implicit":
        return jnp.where(gp > 0, safety / jnp.where(gp > 0, gp, 1.0), inf)
    lam0 = R + gp
    ok = lam0 > 0
    dt = jnp.where(ok, safety / jnp.where(ok, lam0, 1.0), 1.0)
    # f(u) = ln(dt) + ln(R e^(g dt) + g) - ln(safety), u = ln dt: f' = 1 + dt R g e^(g dt) / lam
    for _ in range(int(iterations)):
        x = jnp.minimum(gp * dt, 700.0)
        lam = R * jnp.exp(x) + gp
        f = jnp.log(dt) + jnp.log(jnp.where(ok, lam, 1.0)) - jnp.log(safety)
        fp = 1.0 + dt * R * gp * jnp.exp(x) / jnp.where(ok, lam, 1.0)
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
