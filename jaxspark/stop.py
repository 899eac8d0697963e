"""Stop criteria: generic objects a scene hands to the run driver through its Setup.

A stop criterion is a hashable (frozen) object with ``make() -> stop`` where ``stop(state,
observables) -> reason or None`` is a fresh host callable for one run: ``jaxspark.run.iterate``
calls it after each chunk with that chunk's observables and ends the run with the returned
reason string (None: go on). :func:`any_of` combines several (the first reason wins).

:class:`SteadyState` is the paper's steady state (docs/paper.md 3.2): over a trailing window
(a) the field power and the collisional loss agree within ``power_rtol`` and (b) the whole-system
mean particle speed changes by less than ``velocity_rtol``; :func:`steady_state_reached`
evaluates it on observables series (jnp, or numpy with ``xp=numpy``), :func:`steady_state_stop`
is its stop callable.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import err as _err

__all__ = ["StopCriterion", "SteadyState", "SteadyStateCheck", "steady_state_reached", "steady_state_stop",
           "any_of"]


class StopCriterion(abc.ABC):
    """Base of the stop criteria: a hashable (frozen dataclass) subclass whose :meth:`make`
    returns a fresh host callable ``stop(state, observables) -> reason | None`` for one run."""

    @abc.abstractmethod
    def make(self) -> Callable:
        """A fresh stop callable for one run (it may keep a record across chunks)."""


@dataclass(frozen=True)
class SteadyState(StopCriterion):
    """Steady-state criteria (static settings).

    (a) power balance: max over the trailing window of |P_field - P_loss| / |P_field| <=
        power_rtol (P_field: power the charged particles draw from the field, W; P_loss: their
        collisional loss rate, W);
    (b) mean velocity: (max - min) / |mean| of the magnitude of the whole-system mean particle
        velocity over the window <= velocity_rtol.
    window [s]: both must hold over the last ``window`` seconds of recorded observables (the
    record must span at least that long). Keys name the observables series.
    """

    power_rtol: float = 0.05
    velocity_rtol: float = 0.02
    window: float = 1.0e-8
    power_key: str = "power"
    loss_key: str = "collisional_loss"
    velocity_key: str = "mean_velocity"
    time_key: str = "time"

    def __post_init__(self):
        for name in ("power_rtol", "velocity_rtol", "window"):
            v = float(getattr(self, name))
            if not (v > 0) or not math.isfinite(v):
                raise _err(f"SteadyState.{name}", v, "a finite number > 0")

    def make(self) -> Callable:
        """A fresh stop callable for one run (:func:`steady_state_stop`)."""
        return steady_state_stop(self)


class SteadyStateCheck(NamedTuple):
    """reached = power_balanced and velocity_steady; power_imbalance and velocity_change are the
    window maxima (relative); covered: the record spans the window."""

    reached: jax.Array
    power_balanced: jax.Array
    velocity_steady: jax.Array
    power_imbalance: jax.Array
    velocity_change: jax.Array
    covered: jax.Array


def steady_state_reached(observables, settings: SteadyState = SteadyState(), *,
                         valid=None, xp=jnp) -> SteadyStateCheck:
    """Evaluate :class:`SteadyState` on observables series (dict of (T,) arrays: time, power,
    loss, speed). ``valid`` (T,) bool masks unrecorded slots of a fixed-size buffer. Pure jnp:
    works on host arrays and under jit; ``xp=numpy`` evaluates the same expressions on the host
    (no dispatch or compilation: the run's stop criterion)."""
    jnp = xp  # noqa: F811 -- the array module of every expression below
    for k in (settings.time_key, settings.power_key, settings.loss_key, settings.velocity_key):
        if k not in observables:
            raise ValueError(f"observables: missing series {k!r} (have {sorted(observables)})")
    t = jnp.asarray(observables[settings.time_key])
    p = jnp.asarray(observables[settings.power_key])
    loss = jnp.asarray(observables[settings.loss_key])
    v = jnp.asarray(observables[settings.velocity_key])
    if v.ndim > 1:  # a mean velocity vector: use its magnitude
        v = jnp.sqrt(jnp.sum(v * v, axis=tuple(range(1, v.ndim))))
    ok = jnp.ones(t.shape, bool) if valid is None else jnp.asarray(valid, bool)
    t_last = jnp.max(jnp.where(ok, t, -jnp.inf))
    t_first = jnp.min(jnp.where(ok, t, jnp.inf))
    in_win = ok & (t >= t_last - settings.window)
    covered = (t_last - t_first >= settings.window) & (jnp.sum(in_win) >= 2)
    tiny = jnp.finfo(jnp.result_type(p, float)).tiny
    imb = jnp.abs(p - loss) / jnp.maximum(jnp.abs(p), tiny)
    imb_max = jnp.max(jnp.where(in_win, imb, 0.0))
    v_hi = jnp.max(jnp.where(in_win, v, -jnp.inf))
    v_lo = jnp.min(jnp.where(in_win, v, jnp.inf))
    v_mean = jnp.sum(jnp.where(in_win, v, 0.0)) / jnp.maximum(jnp.sum(in_win), 1)
    dv = (v_hi - v_lo) / jnp.maximum(jnp.abs(v_mean), tiny)
    pb = covered & (imb_max <= settings.power_rtol)
    vs = covered & (dv <= settings.velocity_rtol)
    return SteadyStateCheck(reached=pb & vs, power_balanced=pb, velocity_steady=vs,
                            power_imbalance=imb_max, velocity_change=dv, covered=covered)


def steady_state_stop(settings: SteadyState = SteadyState()):
    """A stop criterion for :func:`jaxspark.run.iterate` / :func:`jaxspark.run.simulate`
    (``stop=``): a host callable ``(state, observables) -> reason or None`` that appends each
    chunk's observables rows to its own record and returns a reason string naming both
    criteria and their window values once :func:`steady_state_reached` holds (both (a) and (b));
    None otherwise (the run then goes on to t_end). Stateful: make one per run."""
    keys = (settings.time_key, settings.power_key, settings.loss_key, settings.velocity_key)
    record: dict = {k: [] for k in keys}

    def stop(state, observables) -> Optional[str]:  # noqa: ARG001 -- the state is not needed
        if any(k not in observables for k in keys):
            return None
        for k in keys:
            record[k].append(np.asarray(jax.device_get(observables[k]), dtype=float))
        series = {k: np.concatenate(v, axis=0) for k, v in record.items()}
        if series[settings.time_key].shape[0] < 2:
            return None
        chk = steady_state_reached(series, settings, xp=np)
        if not bool(chk.reached):
            return None
        return (f"steady_state: (a) power balance |P_field - P_loss|/P_field = "
                f"{float(chk.power_imbalance):.3g} <= {settings.power_rtol:g} and (b) mean-velocity "
                f"change {float(chk.velocity_change):.3g} <= {settings.velocity_rtol:g} over the "
                f"last {settings.window:g} s")

    return stop


def any_of(criteria) -> Optional[Callable]:
    """One stop callable for a run from stop criteria (objects with ``make()``): fresh callables
    made from each, asked in order; the first reason returned wins. None if there are none."""
    stops = [c.make() for c in criteria]
    if not stops:
        return None
    if len(stops) == 1:
        return stops[0]

    def stop(state, observables) -> Optional[str]:
        for s in stops:
            reason = s(state, observables)
            if reason is not None:
                return reason
        return None

    return stop
