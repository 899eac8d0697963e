"""Rollout driver: compiled chunks of steps (lax.scan), observables every K steps, host loop.

- :func:`simulate` (exported as ``jaxspark.simulate``): run a scene to ``t_end`` or for
  ``n_steps`` and return a :class:`Result` (final state, observables as time series, ledger
  totals). Differentiable w.r.t. ``params`` with ``jax.grad`` / ``jax.jacfwd`` (the host loop
  only branches on concrete values; each step is wrapped in ``jax.checkpoint`` inside the scan,
  so reverse mode stores one state per step, not every intermediate).
- :func:`iterate`: the same run as a generator of :class:`Chunk` (for the CLI: progress bar,
  H5MD frames, checkpoints, stop criteria).
- :func:`rollout`: a pure fixed-length rollout ``(state, params) -> (state, observables)`` with a
  fixed neighbour list: jit-, vmap- (over initial states, i.e. PRNG keys, or params) and
  grad-able; no host checks (use :func:`simulate` for overflow handling).

Neighbour-list overflow: after each chunk the host checks the list; on overflow it reallocates
a larger list from the chunk's starting state and recomputes the chunk (never silent).

Observables (one row every K = scene.observe_every steps; names -> arrays with leading axis T):
time, step, dt, limiter (index into jaxspark.scene.LIMITERS, of the block's last step),
limiter_counts (T, L) how many steps of the block each limiter bound, charge (T, S) C per species,
counts (T, S), net_charge, power (field power sum Q E.v, mean over the K steps, W), joule_power,
collisional_loss (mean power to the gas over the K steps, W), mean_velocity (T, d), n_alive,
kinetic / thermal / vibrational energy (J), ledger_<term> (cumulative J: work, joule, loss,
pressure_work, count_energy, smoothing_energy, outflow_energy), outflow_charge (T, S) cumulative
C, chemistry_counts (T, S) cumulative, ledger_residual (J) and ledger_scale (J, for a relative
residual).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import warnings
from typing import Any, Callable, Iterator, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import diagnostics as dg
from .scene import Scene
from .observables import OBSERVABLE_UNITS
from .state import State
from .units import ELEMENTARY_CHARGE
from .scan import GUARDED_FIELDS, chunk_shape, init_carry, scan_steps
from .step import make_step

_log = logging.getLogger("jaxspark")


class LedgerDriftWarning(UserWarning):
    """A run's charge or energy ledger no longer closes to its tolerance (LEDGER_RTOL)."""


__all__ = ["LedgerDriftWarning", "ledger_closure", "fault_message", "Result", "Chunk", "simulate", "iterate", "rollout", "init_carry", "OBSERVABLE_UNITS"]


class Result(NamedTuple):
    """state: final State; observables: dict of time series (see module docstring);
    totals: cumulative ledger dict; stop_reason: why the run ended; n_steps: steps taken."""

    state: State
    observables: dict
    totals: dict
    stop_reason: str
    n_steps: int


class Chunk(NamedTuple):
    """One compiled chunk of a run (what :func:`iterate` yields)."""

    state: State
    observables: dict
    dt: Any
    done: bool
    stop_reason: Optional[str]
    carry: dict
    units: dict = OBSERVABLE_UNITS


#: Relative closure beyond which :func:`iterate` warns (once per run) that a ledger drifts.
LEDGER_RTOL = {"energy": 1e-4, "charge": 1e-9}


def ledger_closure(scene: Scene, state: State, carry: dict, obs: Optional[dict] = None) -> dict:
    """Relative closure of the two ledgers (host floats; None where not computable).

    charge: |Q_final - Q_initial - e sum_s z_s created_s + Q_outflow| / (sum |terms| + sum|Q_k|)
    (per species summed; C); energy: |ledger_residual| / ledger_scale of the last observable row.
    """
    out = {"charge": None, "energy": None}
    if "charge0" in carry:
        z = np.asarray(scene.charge_numbers, float)
        q0 = np.asarray(jax.device_get(jax.lax.stop_gradient(carry["charge0"])), float)
        q1 = np.asarray(jax.device_get(jax.lax.stop_gradient(dg.total_charge(scene, state))), float)
        made = ELEMENTARY_CHARGE * z * np.asarray(jax.device_get(
            jax.lax.stop_gradient(carry["chemistry_counts"])), float)
        outq = np.asarray(jax.device_get(jax.lax.stop_gradient(carry["outflow_charge"])), float)
        res = float(np.sum(q1 - q0 - made + outq))
        qk = np.abs(np.asarray(jax.device_get(jax.lax.stop_gradient(
            state.counts * jnp.asarray(scene.charge_numbers, state.counts.dtype)[state.species]
        )), float)) * ELEMENTARY_CHARGE
        scale = float(np.sum(np.abs(q0) + np.abs(q1) + np.abs(made) + np.abs(outq)) + qk.sum())
        out["charge"] = abs(res) / scale if scale > 0 else 0.0
    if obs is not None and "ledger_residual" in obs and len(obs["ledger_residual"]):
        res = float(jax.lax.stop_gradient(obs["ledger_residual"][-1]))
        scale = float(jax.lax.stop_gradient(obs["ledger_scale"][-1]))
        out["energy"] = abs(res) / scale if scale > 0 else 0.0
    return out


def fault_message(carry: dict) -> Optional[str]:
    """The guard's one-line message, or None if no step produced a non-finite value."""
    s = int(carry["fault_step"])
    if s < 0:
        return None
    q = GUARDED_FIELDS[int(carry["fault_quantity"])]
    where = "" if q == "time" else f" of particle {int(carry['fault_particle'])}"
    return (f"non-finite {q}{where} in step {s + 1} (from t = {float(carry['fault_time']):.6g} s); "
            f"the run stopped and keeps the state after step {s}")


@functools.lru_cache(maxsize=64)
def _compiled_init_carry(scene: Scene):
    """init_carry as one compiled call (eagerly its ~20 small ops each compile once per scene)."""
    return jax.jit(functools.partial(init_carry, scene))


@functools.lru_cache(maxsize=64)
def _compiled_chunk(scene: Scene, n_blocks: int, k: int):
    def chunk(state, params, nbrs, carry, t_stop, step_stop):
        return scan_steps(scene, state, params, nbrs, carry, t_stop, n_blocks=n_blocks, k=k,
                          step_stop=step_stop)

    return jax.jit(chunk)


def _overflow(nbrs) -> bool:
    if nbrs is None:
        return False
    from . import neighbors

    return bool(neighbors.overflowed(nbrs))


def _host_ints(x) -> np.ndarray:
    """Concrete int values of a small array, also when it is traced by jax.grad / jvp (whose
    primal values are concrete: bool()/int() work on them, np.asarray does not)."""
    try:
        return np.asarray(jax.device_get(x))
    except jax.errors.TracerArrayConversionError:
        return np.array([int(v) for v in x])


def _flag(carry, name) -> bool:
    """The carry's boolean flag ``name`` on the host (False if absent, or traced by grad)."""
    f = carry.get(name) if isinstance(carry, dict) else None
    if f is None:
        return False
    try:
        return bool(f)
    except jax.errors.ConcretizationTypeError:  # traced by grad: primal not available
        return False


def _without_spare(scene: Scene) -> Scene:
    """``scene`` with Solver.spare_capacity at its default: the compiled step does not depend
    on it, so scenes that differ only there share one compiled chunk."""
    default = next(f.default for f in dataclasses.fields(scene.solver) if f.name == "spare_capacity")
    if scene.solver.spare_capacity == default:
        return scene
    return dataclasses.replace(scene, solver=dataclasses.replace(scene.solver, spare_capacity=default))


def _grow_for_spawns(scene: Scene, state: State, carry, tries: int, max_tries: int, spare: float):
    """(grown State, its neighbour list) after spawned products found no free slot in a chunk
    (jaxspark.products): grown by the factor 1 + ``spare`` (the run's Solver.spare_capacity);
    ValueError naming the reactions and species when ``spare`` is 0. Host function."""
    from . import capacity
    from .products import spawn_error
    from .transport import scene_mechanism

    spare = float(spare)
    if spare <= 0:
        raise ValueError(spawn_error(scene, scene_mechanism(scene),
                                     np.asarray(carry.get("spawn_need", []), bool)))
    if tries > max_tries:
        raise RuntimeError(f"spawned products still find no free slot after {tries} "
                           f"enlargements (step {int(state.step)})")
    n = state.positions.shape[0]
    grown = capacity.grow(state, factor=1.0 + spare)
    _log.info("spawned reaction products overflowed the %d slots in the chunk from step %d: "
              "State grown to %d slots, chunk recomputed", n, int(state.step),
              grown.positions.shape[0])
    return grown, make_step(scene).neighbors(grown)


def grow_tree_capacity(scene: Scene, state: State) -> Scene:
    """``scene`` with Solver.tree_capacity enlarged after an overflow: at least what the tree
    needs at ``state`` (a concrete evaluation grows its lists until they fit), and twice the
    old lists level by level (later states of the chunk needed more). Host function."""
    from .field.tree import TreeCapacity, tree_electric_field
    from .step import self_field_arguments

    kw = self_field_arguments(scene, jax.lax.stop_gradient(state))
    _, info = tree_electric_field(**kw, theta=scene.solver.theta, return_info=True)
    fit = info.capacity
    cur = scene.solver.tree_capacity or fit
    far = tuple(int(min(4**l, 2 * max(a, b))) for l, (a, b) in enumerate(zip(fit.far, cur.far)))
    near = tuple(int(min(4**l, 2 * max(a, b))) for l, (a, b) in enumerate(zip(fit.near, cur.near)))
    solver = dataclasses.replace(scene.solver, tree_capacity=TreeCapacity(far, near))
    return dataclasses.replace(scene, solver=solver)


# =============================================================================================
def iterate(scene: Scene, params=None, *, t_end: Optional[float] = None,
            n_steps: Optional[int] = None, chunk_steps: Optional[int] = None,
            state: Optional[State] = None, carry: Optional[dict] = None,
            max_reallocations: int = 8, stop: Optional[Callable] = None) -> Iterator[Chunk]:
    """Advance ``scene`` chunk by chunk; yield a :class:`Chunk` after each.

    Stops at ``t_end`` [s] or after ``n_steps`` steps (whichever first; neither: scene.t_end),
    or when ``stop(state, observables)`` (called after each chunk with that chunk's
    observables) returns a reason string (``scene.make_stop()``: the scene's own stop
    criteria, e.g. the leader tip's steady state; see jaxspark.stop). ``state``/``carry``
    resume a run (carry as yielded). Observables of a chunk cover only the rows where the run
    advanced.
    """
    if params is None:
        params = scene.default_params()
    if t_end is None and n_steps is None:
        t_end = scene.t_end
    if t_end is not None and not (float(t_end) > 0):
        raise ValueError(f"t_end: got {t_end!r}; expected a time > 0 s")
    if n_steps is not None and int(n_steps) < 1:
        raise ValueError(f"n_steps: got {n_steps!r}; expected an integer >= 1")
    if state is None:
        state = scene.initial_state()
    elif int(state.step) == 0:
        scene.check_state(state)
    refinement = scene.solver.refinement
    if refinement is not None and int(state.step) == 0:
        from .refine import check_start, grown_state, track_lineage

        state = track_lineage(state)  # particle ids through splits / merges (H5MD "lineage")
        need = check_start(refinement, state, scene.geometry)
        if need > state.positions.shape[0]:  # room for what the Regions ask, before compiling
            state = grown_state(refinement, state, 1.25 * need / state.positions.shape[0])
    if carry is None:
        carry = _compiled_init_carry(_without_spare(scene.without_setup()))(state)
    chunk_steps = int(chunk_steps or scene.chunk_steps)
    n_blocks, k = chunk_shape(scene, chunk_steps)
    # compile against the scene's compiled part only: a new seed (or a refitted tip charge)
    # reuses the compiled chunk instead of recompiling it
    dyn, dyn_params = scene.compiled_part(params)
    # the step never reads Solver.spare_capacity (only the driver does, when spawned products
    # overflow): read it from the scene, and key the compiled chunk on the Solver default
    spare = float(scene.solver.spare_capacity)
    dyn = _without_spare(dyn)
    stepper = make_step(dyn)
    nbrs = stepper.neighbors(state)
    t_stop = jnp.asarray(np.inf if t_end is None else float(t_end), state.positions.dtype)
    step0 = int(state.step)
    step_stop = jnp.asarray(np.iinfo(np.int32).max if n_steps is None else step0 + int(n_steps),
                            jnp.int32)
    fn = _compiled_chunk(dyn, n_blocks, k)
    if dyn.has_chemistry and dyn.solver.chemistry_coupling == "kernel_local":
        from .products import check_scene

        check_scene(dyn, state, dyn_params, stepper.environment(state, dyn_params, nbrs))
    warned = False
    while True:
        tries = 0
        while True:
            (new, nbrs_new, carry_new), obs = fn(state, dyn_params, nbrs, carry, t_stop, step_stop)
            if _flag(carry_new, "spawn_overflow"):
                tries += 1
                state, nbrs = _grow_for_spawns(dyn, state, carry_new, tries, max_reallocations,
                                               spare)
                stepper = make_step(dyn)
                continue
            if _flag(carry_new, "field_overflow"):
                tries += 1
                if tries > max_reallocations:
                    raise RuntimeError(f"tree interaction lists still overflow after {tries} "
                                       f"enlargements (step {int(state.step)})")
                dyn = grow_tree_capacity(dyn, state)
                _log.info("tree interaction lists overflowed in the chunk from step %d: enlarged "
                          "to far %s near %s, chunk recomputed", int(state.step),
                          dyn.solver.tree_capacity.far, dyn.solver.tree_capacity.near)
                stepper = make_step(dyn)
                fn = _compiled_chunk(dyn, n_blocks, k)
                continue
            if not _overflow(nbrs_new):
                if _flag(carry_new, "capacity_overflow"):
                    tries += 1
                    if tries > max_reallocations:
                        raise RuntimeError(f"refinement still lacks free slots after {tries} "
                                           f"enlargements (step {int(state.step)})")
                    from .refine import grown_state

                    state = grown_state(refinement, state)
                    nbrs = stepper.neighbors(state)
                    _log.info("refinement ran out of free slots in the chunk from step %d: "
                              "state grown to %d slots, chunk recomputed", int(state.step),
                              state.positions.shape[0])
                    continue
                break
            tries += 1
            if tries > max_reallocations:
                raise RuntimeError(f"neighbour list still overflows after {tries} reallocations "
                                   f"(step {int(state.step)})")
            from .step import reallocate_neighbors

            nbrs = reallocate_neighbors(dyn, state, nbrs_new, new)
            _log.info("neighbour list overflowed in the chunk from step %d: reallocated "
                      "(capacity %s), chunk recomputed", int(state.step),
                      getattr(nbrs, "capacity", "?"))
        nbrs = nbrs_new
        step_before = int(state.step)
        state, carry = new, carry_new
        steps = _host_ints(obs["step"])
        prev = np.concatenate([[step_before], steps[:-1]])
        keep = np.nonzero(steps > prev)[0]
        if len(keep) < len(steps):  # (eager gathers, one per observable: only when needed)
            obs = {name: v[keep] for name, v in obs.items()}
        t_now = float(state.time)
        s_now = int(state.step)
        reason = None
        if t_end is not None and t_now >= float(t_end) * (1 - 1e-12):
            reason = "t_end"
        elif n_steps is not None and s_now >= step0 + int(n_steps):
            reason = "n_steps"
        fault = fault_message(carry)
        if fault is not None:
            # yield the last good state (the CLI writes it as a frame and checkpoint), then stop
            dt_last = obs["dt"][-1] if len(keep) else None
            yield Chunk(state=state, observables=obs, dt=dt_last, done=False, stop_reason=None,
                        carry=carry)
            raise FloatingPointError(fault)
        if not warned:
            try:
                closure = ledger_closure(scene, state, carry, obs)
            except (jax.errors.ConcretizationTypeError,
                    jax.errors.TracerArrayConversionError):  # traced by grad: no host check
                closure = {}
            drift = [f"{k} ledger closes only to {v:.2e} (tolerance {LEDGER_RTOL[k]:.0e})"
                     for k, v in closure.items() if v is not None and v > LEDGER_RTOL[k]]
            if drift:
                warned = True
                warnings.warn(f"at step {s_now} (t = {t_now:.4g} s): " + "; ".join(drift),
                              LedgerDriftWarning, stacklevel=2)
        if reason is None and s_now == step_before:
            reason = "stalled (no step advanced)"
        elif reason is None and stop is not None:
            reason = stop(state, obs)
        dt_last = obs["dt"][-1] if len(keep) else None
        yield Chunk(state=state, observables=obs, dt=dt_last, done=reason is not None,
                    stop_reason=reason, carry=carry)
        if reason is not None:
            return


def simulate(scene: Scene, params=None, *, t_end: Optional[float] = None,
             n_steps: Optional[int] = None, state: Optional[State] = None,
             chunk_steps: Optional[int] = None, stop: Optional[Callable] = None) -> Result:
    """Run ``scene`` to ``t_end`` [s] or for ``n_steps`` (default: scene.t_end).

    Returns Result(state, observables, totals, stop_reason, n_steps). ``params`` defaults to
    ``scene.default_params()``; ``stop``: see :func:`iterate`; gradients w.r.t. params flow
    through the whole run (use
    ``scene.solver.dt_fixed`` for a fixed-step run when the step-size control should not
    depend on params).
    """
    rows = []
    last = None
    for chunk in iterate(scene, params, t_end=t_end, n_steps=n_steps, chunk_steps=chunk_steps,
                         state=state, stop=stop):
        rows.append(chunk.observables)
        last = chunk
    obs = rows[0] if len(rows) == 1 else {
        k: jnp.concatenate([r[k] for r in rows], axis=0) for k in rows[0]}
    totals = {k: last.carry[k] for k in dg.LEDGER_TERMS + ("outflow_charge", "outflow_counts",
                                                          "chemistry_counts", "spawned")
              if k in last.carry}
    return Result(state=last.state, observables=obs, totals=totals, stop_reason=last.stop_reason,
                  n_steps=int(last.state.step))


def rollout(scene: Scene, state: State, params, n_steps: int, nbrs=None, t_stop=jnp.inf):
    """Pure fixed-length rollout: ``n_steps`` steps (a multiple of scene.observe_every or
    fewer), returns (final state, observables). No host checks: allocate ``nbrs`` with
    ``make_step(scene).neighbors(state)`` beforehand (with room to spare) and check
    ``neighbors.overflowed`` afterwards if the scene uses neighbours. jit / vmap / grad-able.
    Nor does it grow the State: with Solver.refinement or spawned products give it spare slots
    beforehand (jaxspark.capacity.grow); a slot overflow is not reported here (a refinement
    pass then splits only what fits; jaxspark.ensemble raises, jaxspark.simulate grows).
    """
    n_blocks, k = chunk_shape(scene, int(n_steps))
    carry = init_carry(scene, state)
    (state, nbrs, carry), obs = scan_steps(scene, state, params, nbrs, carry,
                                           jnp.asarray(t_stop, state.positions.dtype),
                                           n_blocks=n_blocks, k=k,
                                           step_stop=jnp.asarray(np.iinfo(np.int32).max, jnp.int32))
    return state, obs
