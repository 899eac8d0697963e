"""Photoionisation as a step stage of a bounded scene (``Scene.photoionisation``).

Over a step dt with the environment of the chemistry stage held fixed:

    I_k   = R_ion(x_k) V_k            ionisations per second carried by electron particle k
                                      (R_ion the mechanism's ``reaction`` rate, m^-3 s^-1)
    S_ph  = photoionisation source of the I_k (jaxspark.field.photoionisation: three Helmholtz
            solves on the scene's mesh, homogeneous side conditions)     [m^-3 s^-1]
    dN_e,k = S_ph(x_k) V_k dt at electron particles, dN_+,l = S_ph(x_l) V_l dt at ion particles
            rescaled so that sum_l dN_+,l = sum_k dN_e,k (electron-ion pairs: charge conserved
            to round-off).

The deposit and interpolation use the mesh smoothing length of jaxspark.bounded. Constants:
:class:`Photoionisation` (SI; defaults: the benchmark's air at 750 Torr with p_O2 = 150 Torr,
quenching pressure 40 mbar, xi nu_u / nu_i = 0.075).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from ._checks import err as _err

__all__ = ["Photoionisation", "photoionisation_changes"]

TORR = 101325.0 / 760.0  # Pa


@dataclass(frozen=True)
class Photoionisation:
    """pressure [Pa], o2_fraction, quench_pressure [Pa], efficiency xi nu_u / nu_i; the
    electron and positive-ion species names and the mechanism's ionisation reaction name."""

    pressure: float = 750.0 * TORR
    o2_fraction: float = 0.2
    quench_pressure: float = 4000.0
    efficiency: float = 0.075
    electron: str = "e"
    ion: str = "M+"
    reaction: str = "ionization"

    def __post_init__(self):
        for name in ("pressure", "quench_pressure", "efficiency", "o2_fraction"):
            v = float(getattr(self, name))
            if not v > 0:
                raise _err(f"Photoionisation.{name}", v, "a number > 0")

    def check(self, scene) -> None:
        """ValueError unless the scene can carry it: a boundary (the mesh), a mechanism with
        the reaction, both species."""
        if scene.boundary is None:
            raise _err("Scene.photoionisation", self, "a Scene with a boundary (the Helmholtz "
                       "solves run on its mesh)")
        for sp in (self.electron, self.ion):
            scene.species_index(sp)
        from .transport import scene_mechanism

        if scene.chemistry is None or self.reaction not in scene_mechanism(scene).reaction_names:
            raise _err("Photoionisation.reaction", self.reaction,
                       "a reaction of the scene's chemistry mechanism")


def photoionisation_changes(scene, state, env, params, dt):
    """Count changes (N,) of one step's photoionisation (see the module docstring)."""
    from .bounded import mesh_h_cap, mesh_smoothing_length
    from .field.photoionisation import photoionisation_source
    from .transport import scene_mechanism

    ph = scene.photoionisation
    mech = scene_mechanism(scene)
    j = mech.reaction_names.index(ph.reaction)
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    rates = mech.reaction_rates(env.densities, env.E_abs, N_gas, state.gas_temperature, None,
                                params.get("chemistry"))[:, j]
    ie, ii = scene.species_index(ph.electron), scene.species_index(ph.ion)
    is_e = state.alive & (state.species == ie)
    is_i = state.alive & (state.species == ii)
    per_s = jnp.where(is_e, rates * env.volume, 0.0)
    lo = jnp.asarray([p[0] for p in scene.boundary.box], dtype)
    hi = jnp.asarray([p[1] for p in scene.boundary.box], dtype)
    S = photoionisation_source(jnp.clip(state.positions, lo, hi), per_s, boundary=scene.boundary,
                               mesh=scene.solver.mesh, kernel=scene.solver.field_kernel,
                               h=mesh_smoothing_length(scene, state.h), h_max=mesh_h_cap(scene),
                               pressure=ph.pressure, o2_fraction=ph.o2_fraction,
                               quench_pressure=ph.quench_pressure, efficiency=ph.efficiency)
    S = jnp.maximum(S, 0.0)  # a positive source: interpolation round-off below zero dropped
    de = jnp.where(is_e, S * env.volume * dt, 0.0)
    di = jnp.where(is_i, S * env.volume * dt, 0.0)
    te, ti = jnp.sum(de), jnp.sum(di)
    di = jnp.where(ti > 0, di * (te / jnp.where(ti > 0, ti, 1.0)), 0.0)
    de = jnp.where(ti > 0, de, 0.0)  # no ion carrier: no pairs made
    return de + di
