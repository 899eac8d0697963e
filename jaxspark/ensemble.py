"""Ensembles: many runs of one scene at once, vmapped over PRNG keys and/or params, sharded over
the devices JAX sees.

::

    res = ensemble(scene, keys=64)                      # 64 random initial placements
    res = ensemble(scene, params=batched_params)        # a parameter scan (leading axis M)
    res.observables["power"]        # (M, T) every member
    res.mean["power"], res.std["power"]                 # (T,) across members

Every member's initial state is built on the host and stacked; one fixed-length rollout is
``jax.vmap``-ed over (state, params, neighbour list) and jitted with a ``NamedSharding`` on the
member axis (members padded to a multiple of the device count). Results equal an unsharded run.
All members take the same number of steps: with a fixed ``dt`` or ``n_steps`` one compiled call;
with adaptive steps compiled chunks of ``chunk_steps`` until every member reaches t_end (a member
at t_end takes dt = 0 steps); ``reached_t_end`` flags members that did not. Neighbour lists are
sized to cover every member and checked for overflow (the run is repeated larger, never
truncated). Multi-host: ``jax.distributed.initialize()`` first.

Details and cost: docs/internals/ensemble.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import err as _err
from .scene import Scene

__all__ = ["EnsembleResult", "ensemble", "member_keys", "stack_params", "make_mesh",
           "ENSEMBLE_AXIS"]

ENSEMBLE_AXIS = "ens"


class EnsembleResult(NamedTuple):
    """states: batched final State (leading axis M); observables: {name: (M, T, ...)};
    mean / std: {name: (T, ...)} over members (std with ddof = 1; 0 for M = 1);
    keys (M, ...) or None; params: batched params (leading axis M); n_members M;
    n_devices used; n_steps per member; reached_t_end (M,) bool."""

    states: Any
    observables: dict
    mean: dict
    std: dict
    keys: Any
    params: Any
    n_members: int
    n_devices: int
    n_steps: int
    reached_t_end: np.ndarray


def member_keys(keys, seed: int = 0):
    """(M, 2) uint32 PRNG keys from an int M (split from PRNGKey(seed)), an array of raw keys
    (M, 2), or typed keys (M,)."""
    if isinstance(keys, (int, np.integer)):
        if int(keys) < 1:
            raise _err("keys", keys, "a member count >= 1 or an array of PRNG keys")
        return jax.random.split(jax.random.PRNGKey(int(seed)), int(keys))
    k = jnp.asarray(keys) if not jax.dtypes.issubdtype(getattr(keys, "dtype", None) or np.float64,
                                                     jax.dtypes.prng_key) else keys
    if jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(k)
    if k.ndim != 2 or k.shape[1] != 2 or k.dtype != jnp.uint32:
        raise _err("keys", getattr(k, "shape", k), "an int, (M, 2) uint32 raw keys or (M,) typed keys")
    return k


def stack_params(params, n: Optional[int], default) -> tuple:
    """(batched params with leading axis M, M or None).

    params: None (-> ``default`` for every member), a list / tuple of pytrees (stacked), or one
    pytree whose every leaf has a leading member axis of the same length M (``batched``); a
    pytree with scalar leaves (the shape of ``default``) is one member broadcast to all."""
    if params is None:
        return None, None
    if isinstance(params, (list, tuple)):
        if not params:
            raise _err("params", params, "at least one params pytree")
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *params)
        return stacked, len(params)
    leaves = jax.tree_util.tree_leaves(params)
    ref = jax.tree_util.tree_leaves(default)
    if len(leaves) != len(ref):
        raise _err("params", "a pytree", "the structure of scene.default_params()")
    extra = [np.ndim(a) - np.ndim(b) for a, b in zip(leaves, ref)]
    if all(e == 0 for e in extra):
        return None, None  # one params for all members: broadcast by the caller
    if not all(e == 1 for e in extra):
        raise _err("params", [np.shape(a) for a in leaves],
                   "every leaf with one extra leading member axis (a batched pytree)")
    sizes = {np.shape(a)[0] for a in leaves}
    if len(sizes) != 1:
        raise _err("params leading axes", sorted(sizes), "one member count M on every leaf")
    return params, sizes.pop()


def make_mesh(devices: Optional[Sequence] = None):
    """A 1-D Mesh over ``devices`` (default jax.devices()) with the Auto axis type."""
    from jax.sharding import AxisType, Mesh

    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.array(devs), (ENSEMBLE_AXIS,), axis_types=(AxisType.Auto,))


def _stack_states(states):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *states)


def _raise_on_slot_overflow(carry, M: int) -> None:
    """RuntimeError naming the members whose refinement or spawned products ran out of free
    slots (the ensemble does not grow the State, unlike jaxspark.simulate)."""
    for flag, what, fix in (
            ("capacity_overflow", "a refinement pass found too few free slots",
             "give the states spare slots (jaxspark.refine.grown_state / jaxspark.capacity.grow) "
             "or run the members with jaxspark.simulate, which grows them"),
            ("spawn_overflow", "spawned reaction products found no free slot",
             "give the states spare slots (jaxspark.capacity.grow) or run the members with "
             "jaxspark.simulate, which grows them")):
        hit = np.asarray(carry[flag])[:M] if flag in carry else None
        if hit is not None and hit.any():
            raise RuntimeError(f"ensemble: {what} in members {np.nonzero(hit)[0].tolist()} "
                               f"(the run would go on with fewer particles than asked); {fix}")


def _allocate_common(scene: Scene, states, capacity_multiplier: float):
    """One neighbour list covering every member's positions (box and capacity)."""
    from . import neighbors
    from .kernels import get_kernel
    from .step import inert_particles, neighbor_backend

    h_max = max(float(np.max(np.asarray(s.h))) for s in states)
    cutoff = float(get_kernel(scene.solver.sph_kernel).support * h_max)
    span = max(hi - lo for lo, hi in scene.domain)
    s0 = states[0]
    # same arguments as jaxspark.step._allocate_neighbors, plus cover = the other members
    return neighbors.allocate(
        s0.positions, cutoff, geometry=scene.geometry,
        capacity_multiplier=scene.solver.neighbor_capacity * capacity_multiplier,
        skin=scene.solver.neighbor_skin * cutoff, mask=s0.alive,
        backend=neighbor_backend(scene), box_margin=span + cutoff,
        cover=tuple(s.positions for s in states[1:]),
        inert=inert_particles(scene, s0.species),
    )


def ensemble(scene: Scene, keys=None, params=None, *, states=None, t_end: Optional[float] = None,
             n_steps: Optional[int] = None, dt: Optional[float] = None,
             chunk_steps: Optional[int] = None, max_steps: int = 1_000_000,
             devices: Optional[Sequence] = None, shard: bool = True,
             capacity_multiplier: float = 1.0, max_reallocations: int = 3) -> EnsembleResult:
    """Run M members of ``scene`` at once (vmap + jit, sharded over ``devices``).

    keys: an int M or (M, 2) PRNG keys -> one initial state per key (``scene.initial``);
    params: None, one pytree, a list of pytrees or a batched pytree (leading axis M);
    states: a list of initial States instead of keys. With both keys and batched params the
    member counts must agree (member i uses key i and params i). t_end [s] defaults to
    scene.t_end; dt: a fixed step (sets ``scene.solver.dt_fixed``); n_steps: steps per member
    (default: see the module docstring); chunk_steps / max_steps: the adaptive-step chunks and
    the step bound. shard=False runs on the default device only.
    Returns an :class:`EnsembleResult`.
    """

    if not isinstance(scene, Scene):
        raise _err("scene", type(scene).__name__, "a jaxspark Scene")
    if dt is not None:
        if not (float(dt) > 0 and math.isfinite(float(dt))):
            raise _err("dt", dt, "a fixed time step > 0 s")
        scene = scene.replace(solver=dataclasses.replace(scene.solver, dt_fixed=float(dt)))
    t_end = float(scene.t_end if t_end is None else t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise _err("t_end", t_end, "a run length > 0 s")
    default = scene.default_params()
    p_batched, m_params = stack_params(params, None, default)
    if keys is not None and states is not None:
        raise ValueError("keys and states: give one of them (states are built from keys)")
    kd = None
    if states is not None:
        states = list(states)
        if not states:
            raise _err("states", states, "at least one State")
        for s in states:
            scene.check_state(s)
        m_keys = len(states)
    elif keys is not None:
        kd = member_keys(keys, scene.seed)
        m_keys = int(kd.shape[0])
        states = [scene.initial_state(kd[i]) for i in range(m_keys)]
    else:
        m_keys = None
    if m_keys is not None and m_params is not None and m_keys != m_params:
        raise ValueError(f"keys/states and params: {m_keys} initial states but {m_params} "
                         "params members; give the same member count (member i uses key i and "
                         "params i)")
    M = m_keys or m_params
    if M is None:
        raise ValueError("ensemble: give keys (an int or PRNG keys), states or batched params "
                         "(nothing to vmap over)")
    if states is None:
        states = [scene.initial_state()] * M
    if p_batched is None:
        one = default if params is None else params
        p_batched = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(jnp.asarray(a), (M,) + jnp.shape(a)), one)
    k = int(scene.observe_every)
    adaptive = n_steps is None and scene.solver.dt_fixed is None
    if adaptive:
        chunk = int(scene.chunk_steps if chunk_steps is None else chunk_steps)
        if chunk < 1:
            raise _err("chunk_steps", chunk_steps, "an integer >= 1")
        if int(max_steps) < 1:
            raise _err("max_steps", max_steps, "an integer >= 1")
        if chunk % k and chunk > k:
            chunk = int(math.ceil(chunk / k) * k)
    else:
        if n_steps is None:
            n_steps = int(math.ceil(t_end / scene.solver.dt_fixed * (1 - 1e-12)))
        n_steps = int(n_steps)
        if n_steps < 1:
            raise _err("n_steps", n_steps, "an integer >= 1")
        if n_steps % k and n_steps > k:
            n_steps = int(math.ceil(n_steps / k) * k)  # rollout observes every k steps
        chunk = n_steps

    devs = list(jax.devices() if devices is None else devices)
    n_dev = len(devs) if shard else 1
    pad = (-M) % n_dev
    idx = list(range(M)) + [M - 1] * pad
    batch_states = _stack_states([states[i] for i in idx])
    batch_params = jax.tree_util.tree_map(lambda a: a[jnp.asarray(idx)], p_batched)

    from .scan import chunk_shape, init_carry, scan_steps

    n_blocks, kk = chunk_shape(scene, chunk)
    t_stop = jnp.asarray(t_end, batch_states.positions.dtype)
    never = jnp.asarray(np.iinfo(np.int32).max, jnp.int32)

    def member(state, p, nb, carry):
        # jaxspark.run.rollout's scan, keeping the neighbour list (overflow check) and the carry
        (st, nb2, carry2), obs = scan_steps(scene, state, p, nb, carry, t_stop, n_blocks=n_blocks,
                                            k=kk, step_stop=never)
        if nb2 is None:
            return st, nb2, carry2, obs, jnp.asarray(False)
        from .neighbors import overflowed  # (jax_md import only for scenes with neighbours)

        return st, nb2, carry2, obs, overflowed(nb2)

    fn = jax.vmap(member)
    if shard and n_dev > 1:
        from jax.sharding import NamedSharding, PartitionSpec as P

        sh = NamedSharding(make_mesh(devs), P(ENSEMBLE_AXIS))
        put = lambda tree: jax.tree_util.tree_map(lambda a: jax.device_put(a, sh), tree)  # noqa: E731
        run_chunk = jax.jit(fn, out_shardings=sh)
    else:
        put = lambda tree: tree  # noqa: E731
        run_chunk = jax.jit(fn)
    carry0 = jax.jit(jax.vmap(functools.partial(init_carry, scene)))(batch_states)
    target = t_end * (1 - 1e-9)

    for attempt in range(int(max_reallocations) + 1):
        nb0 = _allocate_common(scene, states, capacity_multiplier) if scene.needs_neighbors else None
        nb = None if nb0 is None else jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a, (M + pad,) + jnp.shape(a)), nb0)
        st, p_in, nb, carry = put(batch_states), put(batch_params), put(nb), put(carry0)
        rows, taken, ovf = [], 0, np.zeros((M + pad,), bool)
        while True:
            before = np.asarray(st.step)
            st, nb, carry, obs, ovf_c = run_chunk(st, p_in, nb, carry)
            rows.append(obs)
            taken += chunk
            ovf = np.asarray(ovf_c)
            if not adaptive or ovf.any():
                break
            t_now = np.asarray(st.time)[:M]
            if np.all(t_now >= target) or taken >= int(max_steps):
                break
            if np.array_equal(np.asarray(st.step), before):
                break  # no member advanced (stalled): reached_t_end says which
        if not ovf.any():
            break
        capacity_multiplier *= 1.5
    else:
        raise RuntimeError(f"ensemble: neighbour list still overflows after {max_reallocations} "
                           "reallocations (members "
                           f"{np.nonzero(ovf[:M])[0].tolist()})")
    _raise_on_slot_overflow(carry, M)
    out_states = st
    n_steps = taken
    obs = {name: np.concatenate([np.asarray(jax.device_get(r[name])) for r in rows], axis=1)
           for name in rows[0]}
    take = lambda a: a[:M]  # noqa: E731
    out_states = jax.tree_util.tree_map(take, out_states)
    obs = {name: v[:M] for name, v in obs.items()}
    mean = {name: v.mean(axis=0) for name, v in obs.items()}
    std = {name: (v.std(axis=0, ddof=1) if M > 1 else np.zeros_like(v[0], dtype=float))
           for name, v in obs.items() if np.issubdtype(v.dtype, np.floating)}
    reached = np.asarray(out_states.time) >= t_end * (1 - 1e-9)
    return EnsembleResult(out_states, obs, mean, std, None if kd is None else kd,
                          jax.tree_util.tree_map(take, batch_params), M, n_dev, n_steps, reached)
