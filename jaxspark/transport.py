"""Transport right-hand sides and exact per-particle updates (eqs. 1-3 on model particles).

Small pure functions, SI units, jit/vmap/grad-safe (double-where at the removable 0/0 points):

- :func:`phi1`, :func:`phi2`, :func:`psi_drag`: the exponential-integrator functions
  phi1(x) = (1 - e^-x)/x, phi2(x) = (x - 1 + e^-x)/x^2, and the drag-dissipation factor.
- :func:`drift_velocity`: v = sign(z) mu E (local-field drift).
- :func:`exact_drag_update`: M dv/dt = Q E - M nu v over dt with E fixed, solved exactly
  (stable for nu dt up to ~1e13 * dt and beyond), returning the new velocity, the displacement
  and the dissipated energy per unit mass (exact integral of nu |v|^2).
- :func:`energy_update`: eq. 3 for one particle with fixed heating power and gas temperature,
  exactly: (3/2) k |c| dT/dt = (1 - g) H - |c| nu' k (T - T_gas).
- :func:`vibrational_update`: d(vib)/dt = g H - vib / tau_VT, exactly.
- :func:`species_mobility`, :func:`mobility_of_each_species`, :func:`species_diffusion`,
  :func:`species_collision_frequency`:
  per-particle transport coefficients from the scene's species data and the params pytree.
- :func:`scene_mechanism`: the scene's chemistry mechanism restricted to its species.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING, Sequence, Tuple

import jax.numpy as jnp
import numpy as np

from .units import ELEMENTARY_CHARGE

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Float, Int

__all__ = [
    "phi1",
    "phi2",
    "psi_drag",
    "drift_velocity",
    "exact_drag_update",
    "energy_update",
    "vibrational_update",
    "species_mobility",
    "mobility_of_each_species",
    "species_diffusion",
    "species_collision_frequency",
    "species_table",
    "scene_mechanism",
    "ELECTRON_MASS_LIMIT",
]

#: a species lighter than this (kg) is an electron for the Morrow-Lowke / analytic models
ELECTRON_MASS_LIMIT = 1e-28
_SERIES_X = 1.0


def _series(x, coeffs):
    out = jnp.zeros_like(x)
    for c in reversed(coeffs):
        out = out * x + c
    return out


# Taylor series below x = 1 (the direct forms lose ~eps/x^2 there), 1e-17 truncation at x = 1:
# phi1(x) = sum_k (-x)^k / (k+1)!, phi2(x) = sum_k (-x)^k / (k+2)!
_PHI1 = [(-1.0) ** k / math.factorial(k + 1) for k in range(20)]
_PHI2 = [(-1.0) ** k / math.factorial(k + 2) for k in range(20)]
# psi(x) = (1 - 2 phi1(x) + phi1(2x)) / x = sum_{k>=2} (-1)^k (2^k - 2)/(k+1)! x^(k-1)
_PSI = [0.0] + [(-1.0) ** k * (2.0**k - 2.0) / math.factorial(k + 1) for k in range(2, 28)]


def phi1(x: Float[Array, "*s"]) -> Float[Array, "*s"]:
    """phi1(x) = (1 - exp(-x)) / x, phi1(0) = 1 (x >= 0)."""
    small = x < _SERIES_X
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, _series(x, _PHI1), -jnp.expm1(-xs) / xs)


def phi2(x: Float[Array, "*s"]) -> Float[Array, "*s"]:
    """phi2(x) = (x - 1 + exp(-x)) / x^2 = (1 - phi1(x)) / x, phi2(0) = 1/2 (x >= 0)."""
    small = x < _SERIES_X
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, _series(x, _PHI2), (xs + jnp.expm1(-xs)) / (xs * xs))


def psi_drag(x: Float[Array, "*s"]) -> Float[Array, "*s"]:
    """psi(x) = (1 - 2 phi1(x) + phi1(2x)) / x, psi(0) = 0 (x >= 0), ~x/3 for small x."""
    small = x < _SERIES_X
    xs = jnp.where(small, 1.0, x)
    direct = (1.0 + 2.0 * jnp.expm1(-xs) / xs - jnp.expm1(-2.0 * xs) / (2.0 * xs)) / xs
    return jnp.where(small, _series(x, _PSI), direct)


def drift_velocity(E: Float[Array, "n d"], mobility: Float[Array, " n"], charge_sign: Float[Array, " n"]) -> Float[Array, "n d"]:
    """Local-field drift v = sign(z) mu E  [m/s]; E (N, d) V/m, mobility (N,) m^2/(V s)."""
    return (charge_sign * mobility)[:, None] * E


def exact_drag_update(v0: Float[Array, "n d"], accel: Float[Array, "n d"], nu: Float[Array, " n"], dt: Float[ArrayLike, ""]
                      ) -> Tuple[Float[Array, "n d"], Float[Array, "n d"], Float[Array, " n"], Float[Array, " n"]]:
    """Exact solution of dv/dt = a - nu v over dt (a, nu fixed)  [SI].

    v0, accel (N, d) m/s, m/s^2; nu (N,) 1/s (>= 0; 0 is ballistic); dt scalar s.
    Returns (v1, dx, diss, work) with x = nu dt:
      v1   = v0 e^-x + a dt phi1(x)
      dx   = v0 dt phi1(x) + a dt^2 phi2(x)                          (m)
      diss = integral of nu |v|^2 dt  per unit mass (J/kg)
           = |v0|^2 x phi1(2x) + 2 v0.a dt (phi1(x) - phi1(2x)) + |a|^2 dt^2 psi(x)
      work = a . dx per unit mass (J/kg)
    so that |v1|^2/2 - |v0|^2/2 = work - diss exactly (to round-off).
    """
    x = nu * dt
    p1 = phi1(x)
    p1_2 = phi1(2.0 * x)
    v1 = v0 * jnp.exp(-x)[:, None] + accel * (dt * p1)[:, None]
    dx = v0 * (dt * p1)[:, None] + accel * (dt * dt * phi2(x))[:, None]
    vv = jnp.sum(v0 * v0, axis=-1)
    va = jnp.sum(v0 * accel, axis=-1)
    aa = jnp.sum(accel * accel, axis=-1)
    # phi1(x) - phi1(2x) = x * (phi2(2x) * 2 - phi2(x)) exactly; keeps small x accurate
    dphi = x * (2.0 * phi2(2.0 * x) - phi2(x))
    diss = vv * x * p1_2 + 2.0 * va * dt * dphi + aa * dt * dt * psi_drag(x)
    work = jnp.sum(accel * dx, axis=-1)
    return v1, dx, diss, work


def energy_update(T0: Float[Array, " n"], T_gas: Float[Array, " n"], heating: Float[Array, " n"], counts_abs: Float[Array, " n"], nu_energy: Float[Array, " n"],
                  g: float, dt: Float[ArrayLike, ""]) -> Tuple[Float[Array, " n"], Float[Array, " n"]]:
    """Eq. 3 for one particle, exactly over dt with the heating power and T_gas fixed.

    (3/2) k |c| dT/dt = (1 - g) H - |c| nu' k (T - T_gas);  T0, T_gas K; heating H W;
    counts_abs |c|; nu_energy nu' 1/s; g the vibrational fraction. With lambda = 2 nu'/3,
    b = (1 - g) H / ((3/2) k |c|), x = lambda dt:
      T1   = T_gas + (T0 - T_gas) e^-x + b dt phi1(x)
      loss = |c| nu' k [ (T0 - T_gas) dt phi1(x) + b dt^2 phi2(x) ]    (J, to the gas)
    Returns (T1, loss). A particle with |c| = 0 keeps its temperature and loses nothing.
    """
    from .units import K_BOLTZMANN

    lam = (2.0 / 3.0) * nu_energy
    x = lam * dt
    has = counts_abs > 0
    c_safe = jnp.where(has, counts_abs, 1.0)
    b = jnp.where(has, (1.0 - g) * heating / (1.5 * K_BOLTZMANN * c_safe), 0.0)
    dT0 = T0 - T_gas
    T1 = T_gas + dT0 * jnp.exp(-x) + b * dt * phi1(x)
    loss = counts_abs * nu_energy * K_BOLTZMANN * (dT0 * dt * phi1(x) + b * dt * dt * phi2(x))
    return T1, loss


def vibrational_update(vib0: Float[Array, " n"], heating: Float[Array, " n"], g: float, tau: float, dt: Float[ArrayLike, ""]
                       ) -> Tuple[Float[Array, " n"], Float[Array, " n"]]:
    """d(vib)/dt = g H - vib / tau exactly over dt; returns (vib1, relaxed energy to gas, J).

    vib1 = vib0 e^-y + g H dt phi1(y), relaxed = vib0 y phi1(y) + g H dt y phi2(y), y = dt/tau
    (tau = inf: y = 0, nothing relaxes).
    """
    y = dt / tau
    vib1 = vib0 * jnp.exp(-y) + g * heating * dt * phi1(y)
    relaxed = vib0 * y * phi1(y) + g * heating * dt * y * phi2(y)
    return vib1, relaxed


# --- per-particle coefficients from the scene ------------------------------------------------
def species_table(scene, values: Sequence[float], dtype=None) -> Float[Array, " species"]:
    """A (S,) array of per-species static numbers (helper: index it with state.species)."""
    return jnp.asarray(values, dtype=dtype if dtype is not None else jnp.result_type(float))


def _per_particle(scene, species, per_species_fn, E_abs, N_gas):
    """per_species_fn(i, sp, E_abs, N_gas) -> (N,) selected by every particle's species; with a
    species index ``species`` (int): that species' value at every particle (no selection)."""
    if isinstance(species, (int, np.integer)):
        i = int(species)
        return per_species_fn(i, scene.species[i], E_abs, N_gas)
    out = jnp.zeros_like(E_abs)
    for i, sp in enumerate(scene.species):
        out = jnp.where(species == i, per_species_fn(i, sp, E_abs, N_gas), out)
    return out


class _Models:
    """The coefficient models at one (E_abs, N_gas), each evaluated once (shared by species)."""

    def __init__(self, E_abs, N_gas):
        self.E_abs, self.N_gas, self._done = E_abs, N_gas, {}

    def __call__(self, model: str):
        if model not in self._done:
            if model == "morrow_lowke":
                from .chemistry.air import morrow_lowke

                self._done[model] = morrow_lowke(self.E_abs, self.N_gas)
            else:
                from .chemistry.air import analytic_air

                self._done[model] = analytic_air(self.E_abs, self.N_gas)
        return self._done[model]


def _model_mobility(sp, model, models: _Models):
    if model == "morrow_lowke":
        c = models(model)
        if sp.mass < ELECTRON_MASS_LIMIT:
            return c.mobility_electron
        return c.mobility_positive if sp.charge_number > 0 else c.mobility_negative
    if model == "air_analytic":
        if sp.mass >= ELECTRON_MASS_LIMIT:
            raise ValueError(f"species {sp.name!r}: mobility model 'air_analytic' is for electrons only")
        return models(model).mobility
    raise ValueError(f"mobility model: unknown {model!r}")


def _model_diffusion(sp, model, models: _Models):
    if sp.mass >= ELECTRON_MASS_LIMIT:
        raise ValueError(f"species {sp.name!r}: diffusion model {model!r} is for electrons only")
    if model == "morrow_lowke":
        return models(model).diffusion
    return models("air_analytic").diffusion


def _mobility_fn(params, models: _Models):
    logm = params["log_mobility"]

    def fn(i, sp, E, N):
        t = sp.transport
        if t.motion == "immobile":
            return jnp.zeros_like(E)
        if isinstance(t.mobility, str):
            mu = _model_mobility(sp, t.mobility, models)
        elif t.mobility is not None:
            mu = jnp.full_like(E, t.mobility)
        else:
            mu = jnp.full_like(E, abs(sp.charge_number) * ELEMENTARY_CHARGE / (sp.mass * t.collision_frequency))
        return mu * jnp.exp(logm[i])

    return fn


def species_mobility(scene, params: dict, species: Int[Array, " n"] | int, E_abs: Float[Array, " n"], N_gas: Float[Array, " n"]) -> Float[Array, " n"]:
    """|mu| per particle [m^2/(V s)] (0 for immobile species), times exp(params log_mobility).

    species: every particle's species (N,), or one species index (int): that species' mobility
    at every particle. Momentum species without a given mobility: mu = |z| e / (m nu).
    """
    return _per_particle(scene, species, _mobility_fn(params, _Models(E_abs, N_gas)), E_abs, N_gas)


def mobility_of_each_species(scene, params: dict, E_abs: Float[Array, " n"], N_gas: Float[Array, " n"]
                             ) -> Tuple[Float[Array, " n"], ...]:
    """Every species' |mu| at every particle [m^2/(V s)]: entry i is ``species_mobility`` with
    species i (one evaluation of each coefficient model for all species)."""
    fn = _mobility_fn(params, _Models(E_abs, N_gas))
    return tuple(fn(i, sp, E_abs, N_gas) for i, sp in enumerate(scene.species))


def species_collision_frequency(scene, params: dict, species: Int[Array, " n"] | int, E_abs: Float[Array, " n"],
                                N_gas: Float[Array, " n"]) -> Float[Array, " n"]:
    """Momentum-transfer frequency nu per particle [1/s] (momentum species; 0 otherwise).

    nu = collision_frequency exp(-log_mobility) if given, else |z| e / (m mu(E)); species as
    for :func:`species_mobility`.
    """
    logm = params["log_mobility"]
    mobility = _mobility_fn(params, _Models(E_abs, N_gas))

    def fn(i, sp, E, N):
        t = sp.transport
        if t.motion != "momentum":
            return jnp.zeros_like(E)
        if t.collision_frequency is not None:
            return jnp.full_like(E, t.collision_frequency) * jnp.exp(-logm[i])
        mu = mobility(i, sp, E, N)
        return abs(sp.charge_number) * ELEMENTARY_CHARGE / (sp.mass * mu)

    return _per_particle(scene, species, fn, E_abs, N_gas)


def species_diffusion(scene, params: dict, species: Int[Array, " n"] | int, E_abs: Float[Array, " n"], N_gas: Float[Array, " n"]) -> Float[Array, " n"]:
    """D per particle [m^2/s], times exp(params log_diffusion); species as for
    :func:`species_mobility`."""
    logd = params["log_diffusion"]
    models = _Models(E_abs, N_gas)

    def fn(i, sp, E, N):
        t = sp.transport
        if isinstance(t.diffusion, str):
            D = _model_diffusion(sp, t.diffusion, models)
        else:
            D = jnp.full_like(E, t.diffusion)
        return D * jnp.exp(logd[i])

    return _per_particle(scene, species, fn, E_abs, N_gas)


@functools.lru_cache(maxsize=128)
def scene_mechanism(scene):
    """The scene's chemistry mechanism (a name for jaxspark.chemistry.get_mechanism, or a
    Mechanism), restricted to the scene's species names (density columns in the scene's
    species order); ValueError if the scene has no chemistry or a species is unknown to it."""
    if scene.chemistry is None:
        raise ValueError(f"scene {scene.name!r}: no chemistry mechanism")
    from .chemistry import get_mechanism

    mech = get_mechanism(scene.chemistry) if isinstance(scene.chemistry, str) else scene.chemistry
    try:
        return mech.restrict(scene.species_names)
    except ValueError as exc:
        raise ValueError(f"scene {scene.name!r}: chemistry {mech.name!r} does not fit the "
                         f"scene's species {scene.species_names}: {exc}") from None
