"""Spare capacity: dead slots of a State (``alive = False``) as room for new particles.

Shapes never change under jit, so a step that creates particles (a split, a spawned reaction
product) writes them into free slots, and one that destroys particles (a merge, an absorption)
frees slots. Growth happens on the host between compiled chunks, like a neighbour-list
overflow: the chunk reports ``overflow``, the driver calls :func:`grow` on the chunk's starting
state and recomputes the chunk (never a silently dropped particle).

API (stable; slot indices are int32, the sentinel ``N`` = ``state.n_particles`` means "no
slot", which every scatter here drops)::

    PER_PARTICLE                              # State fields with a leading particle axis
    n_free(state) -> int32 ()                 # number of dead slots           (jit)
    free_slots(alive, k) -> (slots (k,), ok)  # the first k dead slots, in order (jit)
    assign_slots(alive, request (M,) bool)    # one distinct dead slot per True entry (jit)
        -> (slots (M,) int32, overflow bool)    # sentinel N where not requested / no room
    fill(state, slots (M,), rows: State)      # write M particles into the slots, alive=True
                                              # (sentinel rows dropped)                   (jit)
    release(state, mask (N,) bool)            # free the slots where mask (alive=False,
                                              # counts=0)                                   (jit)
    grow(state, factor=2.0, min_free=0)       # host: pad every per-particle array with dead
                                              # slots; returns a larger State              (host)
    needed_size(n, n_wanted_free, factor)     # host: the size grow picks

``assign_slots`` is the allocation: rank_i = cumsum(request)_i - 1 picks the rank-th free slot
(free slots found with a cumsum over ~alive and one scatter, O(N)); requests beyond the number
of free slots get the sentinel and raise ``overflow``. Dead slots added by :func:`grow` copy
the positions of live particles (cycled, so a cell list does not see them all in one cell),
with zero counts and velocities; their values are never used while they are dead.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .state import State

__all__ = ["PER_PARTICLE", "n_free", "free_slots", "assign_slots", "fill", "release", "grow",
           "needed_size", "next_id"]

#: State fields whose leading axis is the particle slot.
PER_PARTICLE = ("positions", "velocities", "species", "counts", "temperature",
                "gas_temperature", "vib_energy", "h", "alive")


def n_free(state: State) -> jax.Array:
    """Number of dead (free) slots, int32 ()."""
    return jnp.sum(~state.alive).astype(jnp.int32)


def free_slots(alive: jax.Array, k: int):
    """(slots (k,) int32, ok bool ()): the first ``k`` dead slots in slot order; slots past the
    number of free ones are the sentinel N and ``ok`` is False. jit-able (k static)."""
    alive = jnp.asarray(alive, bool)
    n = alive.shape[0]
    k = int(k)
    free = ~alive
    rank = jnp.cumsum(free.astype(jnp.int32)) - 1           # rank of each free slot
    target = jnp.where(free & (rank < k), rank, k)           # k: dropped
    slots = jnp.full((k,), n, jnp.int32).at[target].set(jnp.arange(n, dtype=jnp.int32),
                                                         mode="drop")
    return slots, jnp.sum(free) >= k


def assign_slots(alive: jax.Array, request: jax.Array):
    """One distinct free slot for each True entry of ``request`` (M,) bool, in order.

    Returns (slots (M,) int32, overflow bool ()): slots[i] = the rank_i-th free slot with
    rank_i = (number of requests before i); the sentinel N where request[i] is False or no slot
    is left (then overflow is True). jit-able; M may differ from N."""
    alive = jnp.asarray(alive, bool)
    request = jnp.asarray(request, bool)
    n = alive.shape[0]
    m = request.shape[0]
    free, _ = free_slots(alive, m)
    rank = jnp.cumsum(request.astype(jnp.int32)) - 1
    slot = free[jnp.clip(rank, 0, m - 1)]
    slots = jnp.where(request, slot, n).astype(jnp.int32)
    overflow = jnp.any(request & (slots >= n))
    return slots, overflow


def fill(state: State, slots: jax.Array, rows: State) -> State:
    """``state`` with the per-particle fields of ``rows`` (M particles) written at ``slots``
    (M,) and those slots made alive (rows.alive is ignored); sentinel slots (N) are dropped.
    With ``state.lineage`` tracked the slots take rows.lineage, or new ids (no parent) where
    rows carry none. Differentiable with respect to the float fields of both."""
    slots = jnp.asarray(slots, jnp.int32)
    out = {}
    if state.lineage is not None:
        # tracked identity: rows' own (id, parent) if given, else new ids with no parent
        lin = rows.lineage
        if lin is None:
            ids = next_id(state) + jnp.arange(slots.shape[0], dtype=jnp.int32)
            lin = jnp.stack([ids, jnp.full_like(ids, -1)], axis=-1)
        out["lineage"] = state.lineage.at[slots].set(lin.astype(jnp.int32), mode="drop")
    for name in PER_PARTICLE:
        a = getattr(state, name)
        if name == "alive":
            out[name] = a.at[slots].set(True, mode="drop")
        else:
            out[name] = a.at[slots].set(getattr(rows, name).astype(a.dtype), mode="drop")
    return state._replace(**out)


def next_id(state: State) -> jax.Array:
    """The smallest id above every id in ``state.lineage`` (int32; 0 if none is set)."""
    return jnp.max(state.lineage[:, 0], initial=-1).astype(jnp.int32) + 1


def release(state: State, mask: jax.Array) -> State:
    """``state`` with the particles where ``mask`` (N,) bool freed: alive False, counts 0
    (the freed slot carries nothing; its other values are left and never used)."""
    mask = jnp.asarray(mask, bool)
    return state._replace(alive=state.alive & ~mask,
                          counts=jnp.where(mask, jnp.zeros_like(state.counts), state.counts))


def needed_size(n: int, n_alive: int, min_free: int = 0, factor: float = 2.0) -> int:
    """Slots after :func:`grow`: at least ceil(factor * n), and at least n_alive + min_free."""
    if not (factor > 1.0 and math.isfinite(factor)):
        raise ValueError(f"factor: got {factor!r}; expected a finite growth factor > 1")
    return int(max(math.ceil(factor * n), int(n_alive) + int(min_free), n + 1))


def grow(state: State, factor: float = 2.0, min_free: int = 0) -> State:
    """Host function: ``state`` padded with dead slots to :func:`needed_size` particles.

    Live particles keep their slot index (slot k of the result is slot k of ``state``). New
    slots: dead, counts 0, velocities 0, vib_energy 0, positions / h / species / temperatures
    copied from live particles (cycled; all from slot 0 if none is alive). Not jit-able (the
    shape is chosen here); call it between compiled chunks and recompute the chunk."""
    alive = np.asarray(jax.device_get(jax.lax.stop_gradient(state.alive)), bool)
    n = alive.shape[0]
    size = needed_size(n, int(alive.sum()), min_free, factor)
    extra = size - n
    live = np.nonzero(alive)[0]
    src = live[np.arange(extra) % len(live)] if len(live) else np.zeros(extra, int)
    src = jnp.asarray(src, jnp.int32)
    out = {}
    for name in PER_PARTICLE:
        a = getattr(state, name)
        if name == "alive":
            pad = jnp.zeros((extra,), bool)
        elif name in ("counts", "velocities", "vib_energy"):
            pad = jnp.zeros((extra,) + a.shape[1:], a.dtype)
        else:
            pad = jax.lax.stop_gradient(a[src])
        out[name] = jnp.concatenate([a, pad], axis=0)
    if state.lineage is not None:
        out["lineage"] = jnp.concatenate(
            [state.lineage, jnp.full((extra, 2), -1, state.lineage.dtype)], axis=0)
    return state._replace(**out)
