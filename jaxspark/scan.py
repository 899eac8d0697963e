"""The scan engine: blocks of steps inside ``jax.lax.scan``, one observation row per block.

:func:`scan_steps` runs ``n_blocks`` blocks of ``k`` steps of ``make_step(scene).step_fn``.
Per step: the optional gradient cut (``stop_gradient`` on the state every ``gradient_window``
steps), the step, the fault guard (a step with a non-finite value or a field overflow is not
taken, the first one is recorded in the carry and the run freezes; steps past ``step_stop`` are
not taken either) and the ledger accumulation into the carry (:func:`init_carry`). Per block:
the observables (:func:`observe`, names as in ``jaxspark.run.OBSERVABLE_UNITS``) after its last
step. Pure and jit / vmap / grad / jacfwd-able; ``jaxspark.run`` (rollout and the driver's
chunks), ``jaxspark.ensemble`` and ``jaxspark.calibrate.schedule_rollout`` all run it.

Checkpoint policy (:data:`CHECKPOINTS`): "none"; "step" (``jax.checkpoint`` on every step, or on
the whole block when k = 1, keeping the step's "self_field" (:data:`SAVE_FIELD`): reverse mode
stores one state per step and never redoes the O(n^2) field sum); "sqrt" (groups of ~sqrt(B)
blocks checkpointed again: memory ~ 2 sqrt(B) states; when a group's residuals fit in
:data:`SQRT_INNER_BYTES` the blocks inside a group are not checkpointed and the group length
minimises the memory). Padding steps of "sqrt" end at the last ``t_stop`` (per-step t_stop)
or are not taken (scalar t_stop); their rows are dropped.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp

from . import diagnostics as dg
from .scene import LIMITERS, Scene
from .state import State
from .step import StepInfo, make_step

__all__ = ["scan_steps", "chunk_shape", "init_carry", "accumulate", "reset_block", "observe",
           "first_fault", "GUARDED_FIELDS", "CHECKPOINTS",
           "SAVE_FIELD", "SQRT_INNER_BYTES", "step_residual_bytes"]

#: checkpoint policies of :func:`scan_steps`
CHECKPOINTS = ("none", "step", "sqrt")

#: Policy of the per-step ``jax.checkpoint``: keep each step's self field ((n, d) floats, named
#: "self_field" in jaxspark.step.environment) so rematerialising the step in the backward pass
#: does not redo the O(n^2) field sum (docs/gradients.md, Cost).
SAVE_FIELD = jax.checkpoint_policies.save_only_these_names("self_field")

#: ``checkpoint="sqrt"``: the blocks inside a group of ~sqrt(B) blocks keep their residuals (no
#: per-block checkpoint) when that many blocks' residuals (:func:`step_residual_bytes`) stay
#: below this many bytes; the group length is then sqrt(B carry bytes / residual bytes).
SQRT_INNER_BYTES = 64 * 2**20

#: Per-particle State fields the NaN / Inf guard checks (index = ``fault_quantity``), plus time.
GUARDED_FIELDS = ("positions", "velocities", "counts", "temperature", "gas_temperature",
                  "vib_energy", "h", "time")

_BLOCK_KEYS = ("block_work", "block_joule", "block_loss", "block_time", "block_limiters")


def init_carry(scene: Scene, state: State) -> dict:
    """Cumulative ledger accumulators (zeros), the energy stores and charge at the start, the
    fault record (``fault_step`` = -1: none) and the field-overflow flag."""
    dtype = state.counts.dtype
    z = jnp.zeros((), dtype)
    zs = jnp.zeros((scene.n_species,), dtype)
    carry = {k: z for k in dg.LEDGER_TERMS}
    carry.update(outflow_charge=zs, outflow_counts=zs, chemistry_counts=zs,
                 block_work=z, block_joule=z, block_loss=z, block_time=z,
                 block_limiters=jnp.zeros((len(LIMITERS),), jnp.int32))
    carry["stored0"] = dg.stored_energy(scene, state)
    carry.update(fault_step=jnp.asarray(-1, jnp.int32), fault_quantity=jnp.asarray(0, jnp.int32),
                 fault_particle=jnp.asarray(0, jnp.int32),
                 fault_time=jnp.zeros((), state.positions.dtype))
    carry["charge0"] = dg.total_charge(scene, state)
    carry["field_overflow"] = jnp.asarray(False)
    carry["capacity_overflow"] = jnp.asarray(False)
    carry["spawned"] = zs
    carry["spawn_overflow"] = jnp.asarray(False)
    if scene.has_chemistry and scene.solver.chemistry_coupling == "kernel_local":
        from .products import spawn_pairs
        from .transport import scene_mechanism

        carry["spawn_need"] = jnp.zeros((len(spawn_pairs(scene_mechanism(scene))),), bool)
    if scene.electrodes:  # charge absorbed per electrode: cumulative and per block
        ze = jnp.zeros((len(scene.electrodes),), dtype)
        carry.update(electrode_charge=ze, block_electrode_charge=ze)
    return carry


def first_fault(old: State, new: State):
    """(any, quantity index into GUARDED_FIELDS, particle index) of the first non-finite value
    of ``new`` among the particles alive in ``old`` (dead particles' values are never used)."""
    n = old.positions.shape[0]
    rows = []
    for name in GUARDED_FIELDS[:-1]:
        x = jnp.reshape(getattr(new, name), (n, -1))
        rows.append(~jnp.all(jnp.isfinite(x), axis=1) & old.alive)
    rows.append(jnp.broadcast_to(~jnp.isfinite(new.time), (n,)))
    bad = jnp.stack(rows)                      # (Q, N)
    per_q = jnp.any(bad, axis=1)
    q = jnp.argmax(per_q).astype(jnp.int32)
    k = jnp.argmax(bad[q]).astype(jnp.int32)
    return jnp.any(per_q), q, k


def accumulate(carry: dict, info: StepInfo) -> dict:
    """carry + one step's ledger terms (cumulative and per-block sums, limiter counts)."""
    out = dict(carry)
    for k in dg.LEDGER_TERMS + ("outflow_charge", "outflow_counts", "chemistry_counts"):
        out[k] = carry[k] + getattr(info, k)
    if "spawned" in carry and info.spawned is not None:
        out["spawned"] = carry["spawned"] + info.spawned
    out["block_work"] = carry["block_work"] + info.work
    out["block_joule"] = carry["block_joule"] + info.joule
    out["block_loss"] = carry["block_loss"] + info.loss
    out["block_time"] = carry["block_time"] + info.dt
    if "electrode_charge" in carry:
        out["electrode_charge"] = carry["electrode_charge"] + info.electrode_charge
        out["block_electrode_charge"] = carry["block_electrode_charge"] + info.electrode_charge
    ran = (info.dt > 0).astype(jnp.int32)
    out["block_limiters"] = carry["block_limiters"].at[info.limiter].add(ran)
    return out


def reset_block(carry: dict) -> dict:
    """carry with the per-block sums set to zero (start of a block)."""
    out = dict(carry)
    for k in _BLOCK_KEYS + ("block_electrode_charge",):
        if k in carry:
            out[k] = jnp.zeros_like(carry[k])
    return out


def observe(scene: Scene, state: State, info: StepInfo, carry: dict, params=None) -> dict:
    """One observation row after a block (powers = block sums / block time; names and units:
    ``jaxspark.run.OBSERVABLE_UNITS``). A scene observer with ``uses_params = True`` is called
    as ob(scene, state, params)."""
    stored = dg.stored_energy(scene, state)
    bt = carry["block_time"]
    safe = jnp.where(bt > 0, bt, 1.0)
    rate = lambda x: jnp.where(bt > 0, x / safe, 0.0)  # noqa: E731
    obs = {
        "time": state.time,
        "step": state.step,
        "dt": info.dt,
        "limiter": info.limiter,
        "limiter_counts": carry["block_limiters"],
        "charge": dg.total_charge(scene, state),
        "counts": dg.total_counts(scene, state),
        "net_charge": dg.net_charge(scene, state),
        "power": rate(carry["block_work"]),
        "joule_power": rate(carry["block_joule"]),
        "collisional_loss": rate(carry["block_loss"]),
        "mean_velocity": dg.mean_velocity(state),
        "n_alive": jnp.sum(state.alive.astype(jnp.int32)),
        "kinetic": stored["kinetic"],
        "thermal": stored["thermal"],
        "vibrational": stored["vibrational"],
        "outflow_charge": carry["outflow_charge"],
        "chemistry_counts": carry["chemistry_counts"],
        "spawned": carry.get("spawned", jnp.zeros_like(carry["chemistry_counts"])),
    }
    if "electrode_charge" in carry:  # per electrode (Scene.electrodes order)
        obs["electrode_charge"] = carry["electrode_charge"]
        obs["electrode_current"] = rate(carry["block_electrode_charge"])
        from .walls import induced_charge, induced_current, planar_gap

        if planar_gap(scene.boundary) is not None:  # Shockley-Ramo, at the observation time
            obs["induced_charge"] = induced_charge(scene, state)
            obs["induced_current"] = induced_current(scene, state)
    for ob in scene.observers:
        obs[ob.name] = (ob(scene, state, params) if getattr(ob, "uses_params", False)
                        else ob(scene, state))
    for k in dg.LEDGER_TERMS:
        obs["ledger_" + k] = carry[k]
    obs["ledger_residual"] = dg.ledger_residual(carry["stored0"], stored, carry)
    scale = sum(jnp.abs(carry[k]) for k in dg.LEDGER_TERMS if k != "joule") + sum(
        jnp.abs(stored[k] - carry["stored0"][k]) for k in stored)
    obs["ledger_scale"] = scale
    return obs


def _guard(state, new, info, carry, step_stop, faults: bool):
    """Keep ``new`` only where the step may run (before step_stop, no fault so far) and, with
    ``faults``, produced only finite values without a field overflow (first fault recorded)."""
    run = jnp.asarray(True)
    if step_stop is not None:
        run = state.step < step_stop
    carry = dict(carry)
    if faults:
        run = run & (carry["fault_step"] < 0)
        bad, q, p = first_fault(state, new)
        bad = jax.lax.stop_gradient(bad & run)
        # a tree-list overflow (NaN field) also freezes the run; the driver grows the lists and
        # recomputes the chunk (jaxspark.run.iterate)
        ovf = jax.lax.stop_gradient(jnp.asarray(info.field_overflow) & run)
        if "field_overflow" in carry:
            carry["field_overflow"] = carry["field_overflow"] | ovf
        # a refinement pass without enough free slots: the driver grows the state and recomputes
        cov = jax.lax.stop_gradient(jnp.asarray(info.capacity_overflow) & run)
        if "capacity_overflow" in carry:
            carry["capacity_overflow"] = carry["capacity_overflow"] | cov
        # spawned products without a free slot freeze it too; the driver grows the State
        spv = jax.lax.stop_gradient(jnp.asarray(info.spawn_overflow) & run)
        if "spawn_overflow" in carry:
            carry["spawn_overflow"] = carry["spawn_overflow"] | spv
            if info.spawn_need is not None and "spawn_need" in carry:
                carry["spawn_need"] = carry["spawn_need"] | (info.spawn_need & spv)
        bad = bad | ovf | cov | spv
        carry["fault_step"] = jnp.where(bad, state.step.astype(jnp.int32), carry["fault_step"])
        carry["fault_quantity"] = jnp.where(bad, q, carry["fault_quantity"])
        carry["fault_particle"] = jnp.where(bad, p, carry["fault_particle"])
        carry["fault_time"] = jnp.where(bad, jax.lax.stop_gradient(state.time), carry["fault_time"])
        run = run & ~bad
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(run, a, b), new, state)
    info = jax.tree_util.tree_map(lambda a: jnp.where(run, a, jnp.zeros_like(a)), info)
    info = info._replace(overflow=info.overflow & run)
    return new, info, carry


def _cut(tree, flag):
    """stop_gradient on the float leaves of ``tree`` where ``flag`` (a traced bool)."""
    def f(a):
        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating):
            return jnp.where(flag, jax.lax.stop_gradient(a), a)
        return a
    return jax.tree_util.tree_map(f, tree)


def step_residual_bytes(fn, *args) -> int:
    """Bytes of the residuals reverse mode saves for one un-checkpointed call ``fn(*args)``
    (traced on abstract values: nothing runs; an upper bound, inputs are counted too)."""
    spec = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), args)
    # the VJP closure is a pytree whose leaves are the residuals
    res = jax.eval_shape(lambda *a: jax.vjp(fn, *a)[1], *spec)
    return int(sum(math.prod(a.shape) * jnp.dtype(a.dtype).itemsize
                   for a in jax.tree_util.tree_leaves(res)))


def _nbytes(tree) -> int:
    return sum(math.prod(jnp.shape(a)) * jnp.dtype(jnp.result_type(a)).itemsize
               for a in jax.tree_util.tree_leaves(tree))


def chunk_shape(scene: Scene, chunk_steps: int):
    """(n_blocks, k) of a chunk of ``chunk_steps`` steps observed every k steps: k =
    scene.observe_every, or gcd(chunk_steps, observe_every) when that does not divide it."""
    k = int(scene.observe_every)
    L = int(chunk_steps)
    if L % k:
        k = math.gcd(L, k)
    return L // k, k


def scan_steps(scene: Scene, state: State, params, nbrs, carry: dict, t_stop, *,
               n_blocks: Optional[int] = None, k: int = 1, step_stop=None, guard: bool = True,
               checkpoint: str = "step", gradient_window: Optional[int] = None,
               observables: Optional[Sequence[str]] = None,
               extra_observables: Optional[Mapping[str, Callable]] = None):
    """``n_blocks`` blocks of ``k`` steps; returns ((state, nbrs, carry), observables) with the
    observables stacked over blocks (leading axis n_blocks).

    t_stop [s]: a scalar (every step ends at most there) or one entry per step (n_blocks * k,
    then n_blocks may be omitted). step_stop: no step runs once ``state.step`` reaches it (None:
    no bound). guard: the NaN / Inf and field-overflow guard (False: a non-finite value flows
    on into the observables). checkpoint: one of :data:`CHECKPOINTS`. gradient_window W:
    stop_gradient on the state before steps W, 2W, ... (truncated back-propagation; values
    unchanged). observables: names kept (None: all); extra_observables: {name: fn(scene,
    state) -> array} evaluated after each block. ``carry``: :func:`init_carry` or a previous
    call's carry.
    """
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint: got {checkpoint!r}; expected one of {CHECKPOINTS}")
    k = int(k)
    per_step = jnp.ndim(t_stop) > 0
    n = int(jnp.shape(t_stop)[0]) if per_step else None
    if n_blocks is None:
        if not per_step:
            raise ValueError("n_blocks: got None; expected a block count (t_stop is a scalar)")
        n_blocks = n // k
    n_blocks = int(n_blocks)
    if per_step and n != n_blocks * k:
        raise ValueError(f"t_stop: got {n} step ends; expected n_blocks x k = {n_blocks * k}")
    if gradient_window is not None and int(gradient_window) < 1:
        raise ValueError(f"gradient_window: got {gradient_window!r}; expected a number of "
                         "steps >= 1")
    W = int(gradient_window) if gradient_window else 0
    grouped = checkpoint == "sqrt" and n_blocks >= 4
    if grouped and not per_step:
        # padding steps of the groups must not advance past the n_blocks x k steps asked for
        end = state.step + n_blocks * k
        step_stop = end if step_stop is None else jnp.minimum(step_stop, end)
    step_fn = make_step(scene).step_fn
    names = None if observables is None else tuple(observables)
    extra = dict(extra_observables or {})

    def one_step(params, c, x):
        """One step: gradient cut, step, guard, ledger sums."""
        st, nb, cy = c
        ts, cut = x
        if W:
            st = _cut(st, cut)
        new, nb2, info = step_fn(st, params, nb, t_stop if ts is None else ts)
        if guard or step_stop is not None:
            new, info, cy = _guard(st, new, info, cy, step_stop, guard)
        return (new, nb2, accumulate(cy, info)), info

    def row(params, st, info, cy):
        full = observe(scene, st, info, cy, params)
        obs = full if names is None else {name: full[name] for name in names}
        for name, fn in extra.items():
            obs[name] = jnp.asarray(fn(scene, st, params) if getattr(fn, "uses_params", False)
                                    else fn(scene, st))
        return obs

    per_step_ckpt = checkpoint in ("step", "sqrt")

    def block_p(params, c, x, step_ckpt=per_step_ckpt):
        """One block: reset the block sums, k steps, one observation row."""
        st, nb, cy = c
        cy = reset_block(cy)
        if k == 1:
            (st, nb, cy), last = one_step(params, (st, nb, cy), x)
        else:
            body = functools.partial(one_step, params)
            if step_ckpt:
                body = jax.checkpoint(body, policy=SAVE_FIELD)
            (st, nb, cy), infos = jax.lax.scan(body, (st, nb, cy), x, length=k)
            last = jax.tree_util.tree_map(lambda a: a[-1], infos)
            # dt / limiter of the last step that ran in this block
            ran = infos.dt > 0
            idx = jnp.where(jnp.any(ran), k - 1 - jnp.argmax(ran[::-1]), k - 1)
            last = last._replace(dt=infos.dt[idx], limiter=infos.limiter[idx])
        return (st, nb, cy), row(params, st, last, cy)

    def block(c, x):
        return block_p(params, c, x)

    def plain_block(c, x):
        return block_p(params, c, x, step_ckpt=False)

    # with k == 1 the checkpointed unit is the whole block (step and its observation row)
    body = jax.checkpoint(block, policy=SAVE_FIELD) if per_step_ckpt and k == 1 else block
    c0 = (state, nbrs, carry)

    def shaped(a, lead):
        """Per-step xs as (lead..., k), or (lead...) when k == 1."""
        return None if a is None else a.reshape(lead + ((k,) if k > 1 else ()))

    ts = jnp.asarray(t_stop, state.positions.dtype) if per_step else None
    if W:
        i = jnp.arange(n_blocks * k)
        cuts = (i % W == 0) & (i > 0)
    else:
        cuts = None
    if not grouped:
        xs = (shaped(ts, (n_blocks,)), shaped(cuts, (n_blocks,)))
        return jax.lax.scan(body, c0, xs, length=n_blocks)

    K = int(math.ceil(math.sqrt(n_blocks)))
    first = jax.tree_util.tree_map(lambda a: a[0], (shaped(ts, (n_blocks,)),
                                                    shaped(cuts, (n_blocks,))))
    res = step_residual_bytes(functools.partial(block_p, step_ckpt=False), params, c0, first)
    if K * res <= SQRT_INNER_BYTES:
        # a group's residuals are small: keep them rather than recompute each block, and size
        # the groups for the least memory, B/K carries + K blocks' residuals:
        # K = sqrt(B carry / residuals)
        body = plain_block
        K = max(1, min(K, int(round(math.sqrt(n_blocks * _nbytes(c0) / max(res, 1))))))
    G = int(math.ceil(n_blocks / K))
    pad = (G * K - n_blocks) * k
    if ts is None:
        ts = jnp.full((n_blocks * k,), t_stop, state.positions.dtype)
    # padding steps end at the last t_stop (fixed / frozen schedules: dt = 0, nothing moves;
    # with a scalar t_stop they are past step_stop)
    ts = jnp.concatenate([ts, jnp.full((pad,), ts[-1], ts.dtype)])
    if cuts is not None:
        cuts = jnp.concatenate([cuts, jnp.zeros((pad,), bool)])
    xs = (shaped(ts, (G, K)), shaped(cuts, (G, K)))
    # short groups (<= 4) of un-checkpointed blocks are unrolled: no per-block residual
    # stacking in a loop
    unroll = K if (body is plain_block and K <= 4) else 1

    @jax.checkpoint
    def group(c, x):
        return jax.lax.scan(body, c, x, unroll=unroll)

    (st, nb, cy), obs = jax.lax.scan(group, c0, xs)
    obs = jax.tree_util.tree_map(lambda a: a.reshape((G * K,) + a.shape[2:])[:n_blocks], obs)
    return (st, nb, cy), obs
