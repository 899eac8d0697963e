"""The particle State pytree: arrays only, fixed shapes, SI units.

Each model particle k belongs to one species s_k and stands for ``counts[k]`` physical entities
(electrons, ions, ... ; for the paper's one-species net-charge model the count is the signed
net number of elementary charges). Its charge is Q_k = e z_{s_k} counts[k] with z the species
charge number held by the scene. Particles that leave the domain or are destroyed are masked
(``alive = False``), never removed, so every shape is fixed under jit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._dispatch import synchronous_cpu_dispatch
from .geometry import check_geometry, spatial_dim

synchronous_cpu_dispatch()  # before the first State makes arrays (jaxspark._dispatch)

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Bool, Float, Int, Key, UInt32


class State(NamedTuple):
    """Particle state at one instant (all SI).

    positions        (N, d) m     -- (x, y, z) in 3d, (x, y) in 2d, (r, z) in axisym
    velocities       (N, d) m/s
    species          (N,)  int32  -- index into the scene's species list
    counts           (N,)  1      -- entities per model particle, m_ik of the paper's eq. 5
    temperature      (N,)  K      -- the particle's own (species) temperature T_i
    gas_temperature  (N,)  K      -- background-gas temperature sampled at the particle
    vib_energy       (N,)  J      -- energy held in the vibrational reservoir by this particle
    h                (N,)  m      -- SPH smoothing length
    alive            (N,)  bool   -- False once a particle has left or been destroyed
    time             ()    s
    step             ()    int32
    key              PRNG key
    lineage          (N, 2) int32 -- optional (None: not tracked): (id, parent id) of the particle
                                     in each slot; a split gives every daughter a new id whose
                                     parent is the split particle's id, a merge keeps the lower
                                     slot's id; -1: none (initial particles, dead padding)
    """

    positions: Float[Array, "n d"]
    velocities: Float[Array, "n d"]
    species: Int[Array, " n"]
    counts: Float[Array, " n"]
    temperature: Float[Array, " n"]
    gas_temperature: Float[Array, " n"]
    vib_energy: Float[Array, " n"]
    h: Float[Array, " n"]
    alive: Bool[Array, " n"]
    time: Float[Array, ""]
    step: Int[Array, ""]
    key: Key[Array, ""] | UInt32[Array, " 2"]
    lineage: Optional[Int[Array, "n 2"]] = None

    @property
    def n_particles(self) -> int:
        return self.positions.shape[0]


def _as_float(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def make_state(
    positions: Float[ArrayLike, "n d"],
    counts: Float[ArrayLike, " n"],
    *,
    geometry: str = "3d",
    species: Optional[Int[ArrayLike, ""] | Int[ArrayLike, " n"]] = None,
    velocities: Optional[Float[ArrayLike, "n d"]] = None,
    temperature: Float[ArrayLike, ""] | Float[ArrayLike, " n"] = 300.0,
    gas_temperature: Float[ArrayLike, ""] | Float[ArrayLike, " n"] = 300.0,
    vib_energy: Float[ArrayLike, ""] | Float[ArrayLike, " n"] = 0.0,
    h: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " n"]] = None,
    alive: Optional[Bool[ArrayLike, ""] | Bool[ArrayLike, " n"]] = None,
    time: float = 0.0,
    key: Optional[jax.Array] = None,
) -> State:
    """Build a validated State.

    positions (N, d) m; counts (N,) entities per particle (finite; negative allowed only for
    signed net-charge species). Scalars broadcast to (N,). ``h`` defaults to the mean
    inter-particle spacing estimate (volume of the bounding box / N)^(1/d) if not given.
    Raises ValueError naming the argument for wrong shapes, non-finite values, r < 0 in
    axisym, or non-positive h.
    """
    check_geometry(geometry)
    d = spatial_dim(geometry)
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != d:
        raise ValueError(
            f"positions: expected shape (N, {d}) for geometry {geometry!r}, got {pos.shape}"
        )
    n = pos.shape[0]
    if n == 0:
        raise ValueError("positions: need at least one particle, got N = 0")
    if not np.all(np.isfinite(pos)):
        bad = int(np.argmax(~np.all(np.isfinite(pos), axis=1)))
        raise ValueError(f"positions: non-finite value at particle {bad}: {pos[bad]}")
    if geometry == "axisym" and np.any(pos[:, 0] < 0):
        bad = int(np.argmax(pos[:, 0] < 0))
        raise ValueError(
            f"positions: axisym radius r must be >= 0, particle {bad} has r = {pos[bad, 0]!r}"
        )

    def per_particle(name, value, dtype=float):
        arr = np.asarray(value, dtype=dtype)
        if arr.ndim == 0:
            arr = np.full((n,), arr, dtype=dtype)
        if arr.shape != (n,):
            raise ValueError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: non-finite value at particle {int(np.argmax(~np.isfinite(arr)))}")
        return arr

    cnt = per_particle("counts", counts)
    spc = per_particle("species", 0 if species is None else species, dtype=np.int32)
    if np.any(spc < 0):
        raise ValueError("species: indices must be >= 0")
    temp = per_particle("temperature", temperature)
    gtemp = per_particle("gas_temperature", gas_temperature)
    if np.any(temp <= 0) or np.any(gtemp <= 0):
        raise ValueError("temperature and gas_temperature must be > 0 K")
    vib = per_particle("vib_energy", vib_energy)
    if velocities is None:
        vel = np.zeros_like(pos)
    else:
        vel = np.asarray(velocities, dtype=float)
        if vel.shape != pos.shape:
            raise ValueError(f"velocities: expected shape {pos.shape}, got {vel.shape}")
        if not np.all(np.isfinite(vel)):
            raise ValueError("velocities: non-finite value")
    if h is None:
        span = np.ptp(pos, axis=0)
        span = np.where(span > 0, span, np.max(span) if np.max(span) > 0 else 1.0)
        h = float(np.prod(span) / n) ** (1.0 / d)
    hh = per_particle("h", h)
    if np.any(hh <= 0):
        raise ValueError(f"h: smoothing lengths must be > 0, got min {hh.min()!r}")
    alv = per_particle("alive", True if alive is None else alive, dtype=bool)
    if key is None:
        key = jax.random.PRNGKey(0)
    return State(
        positions=_as_float(pos),
        velocities=_as_float(vel),
        species=jnp.asarray(spc, dtype=jnp.int32),
        counts=_as_float(cnt),
        temperature=_as_float(temp),
        gas_temperature=_as_float(gtemp),
        vib_energy=_as_float(vib),
        h=_as_float(hh),
        alive=jnp.asarray(alv),
        time=_as_float(time),
        step=jnp.asarray(0, dtype=jnp.int32),
        key=key,
    )


def particle_charges(state: State, charge_numbers) -> jax.Array:
    """Q_k = e z_{s_k} counts_k, zero for dead particles  [C] (C/m in 2d)."""
    from .units import ELEMENTARY_CHARGE

    z = jnp.asarray(charge_numbers, dtype=state.counts.dtype)[state.species]
    return jnp.where(state.alive, ELEMENTARY_CHARGE * z * state.counts, 0.0)
