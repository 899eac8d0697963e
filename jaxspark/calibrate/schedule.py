"""The step schedule of a calibration run and the differentiable rollout over it.

A :class:`Schedule` is the end time of every step: ``"fixed"`` (steps of dt plus the data
times inserted as step ends), ``"frozen"`` (the adaptive steps of an undifferentiated run at
the starting params, then held fixed: stop_gradient on the adaptive dt) or ``"adaptive"``
(the scene's own step-size control inside the differentiated run; gradients flow through dt;
for the study in docs/gradients.md, not recommended for fitting).
:func:`schedule_rollout` runs one step per entry on ``jaxspark.scan.scan_steps`` (observed
every step, no fault guard: a non-finite value reaches the residuals) with its checkpoint
policy (``jaxspark.scan.CHECKPOINTS``) and ``gradient_window`` (truncated back-propagation;
docs/gradients.md).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Mapping, NamedTuple, Optional, Sequence

import jax.numpy as jnp
import numpy as np

from ..scan import CHECKPOINTS, init_carry, scan_steps
from ..scene import Scene
from ._common import err

__all__ = ["OBSERVABLES", "DT_MODES", "Schedule", "merge_times", "make_schedule",
           "schedule_scene", "schedule_rollout"]

#: observables the calibration rollout records every step (names as in jaxspark.run)
OBSERVABLES = ("time", "dt", "counts", "charge", "net_charge", "power", "joule_power",
               "collisional_loss", "mean_velocity", "n_alive", "kinetic", "thermal",
               "vibrational", "outflow_charge", "chemistry_counts", "ledger_work",
               "ledger_joule", "ledger_loss", "ledger_outflow_energy")
DT_MODES = ("fixed", "frozen", "adaptive")


class Schedule(NamedTuple):
    """Step end times of a calibration rollout.

    t_stop (n,) s: step i ends at t_stop[i] (fixed / frozen) or at the scene's adaptive choice
    capped by t_stop[i] (adaptive: all t_end); mode: the dt mode; t_end s.
    """

    t_stop: np.ndarray
    mode: str
    t_end: float

    @property
    def n_steps(self) -> int:
        return int(self.t_stop.shape[0])


def merge_times(grid: np.ndarray, extra: np.ndarray, t_end: float) -> np.ndarray:
    """Sorted union of the ``grid`` and ``extra`` step ends in (0, t_end]; points closer than
    1e-9 t_end merge into one, keeping the ``extra`` value (data times are hit exactly)."""
    tol = 1e-9 * t_end
    pts = [(float(t), False) for t in grid] + [(float(t), True) for t in extra]
    pts.sort()
    out, is_extra = [], []
    for t, ex in pts:
        if not (0.0 < t <= t_end * (1 + 1e-12)):
            continue
        if out and t - out[-1] <= tol:
            if ex and not is_extra[-1]:
                out[-1], is_extra[-1] = t, True
            continue
        out.append(t)
        is_extra.append(ex)
    return np.asarray(out, float)


def make_schedule(scene: Scene, t_end: float, *, dt: Optional[float] = None,
                  dt_mode: str = "fixed", params=None, state=None,
                  include_times: Sequence = (), margin: float = 1.25) -> Schedule:
    """The step schedule of a calibration run to ``t_end`` [s].

    fixed: ends at dt, 2 dt, ..., t_end plus ``include_times`` (data times, window ends);
    frozen: the step ends of an undifferentiated adaptive ``jaxspark.simulate`` run at
    ``params`` (observe_every = 1) plus ``include_times``; adaptive: ``margin`` x that run's
    step count, every entry t_end (the scene's limiters choose dt inside the differentiated run).
    """
    if dt_mode not in DT_MODES:
        raise err("dt_mode", dt_mode, f"one of {DT_MODES}")
    t_end = float(t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise err("t_end", t_end, "a run length > 0 s")
    extra = np.asarray([float(t) for t in include_times if 0 < float(t) <= t_end * (1 + 1e-12)],
                       float)
    if dt_mode == "fixed":
        if dt is None or not (float(dt) > 0) or not math.isfinite(float(dt)):
            raise err("dt", dt, "a fixed time step > 0 s for dt_mode='fixed'")
        n = int(math.ceil(t_end / float(dt) * (1 - 1e-12)))
        grid = np.minimum(np.arange(1, n + 1) * float(dt), t_end)
        grid[-1] = t_end
        return Schedule(merge_times(grid, extra, t_end), "fixed", t_end)
    from ..run import simulate

    sc = scene.replace(observe_every=1, chunk_steps=max(scene.chunk_steps, 1))
    res = simulate(sc, params, t_end=t_end, state=state)
    times = np.array(res.observables["time"], float)
    times[-1] = t_end
    if dt_mode == "frozen":
        return Schedule(merge_times(times, extra, t_end), "frozen", t_end)
    n = int(math.ceil(margin * times.size))
    return Schedule(np.full((n,), t_end), "adaptive", t_end)


def schedule_scene(scene: Scene, schedule: Schedule) -> Scene:
    """The scene the schedule runs: fixed / frozen modes switch the limiters off (dt_fixed set
    beyond every step, so each step ends exactly at its t_stop)."""
    if schedule.mode == "adaptive":
        return scene
    return scene.replace(solver=dataclasses.replace(scene.solver, dt_fixed=4.0 * schedule.t_end))


def schedule_rollout(scene: Scene, state, params, t_stop, nbrs=None, *,
                     checkpoint: str = "step", gradient_window: Optional[int] = None,
                     observables: Optional[Sequence[str]] = None,
                     extra_observables: Optional[Mapping[str, Callable]] = None):
    """Run one step per entry of ``t_stop`` (n,) [s] and record observables after every step.

    Pure and jit / vmap / grad / jacfwd-able. ``scene`` should be :func:`schedule_scene`'s
    (limiters off) for fixed / frozen schedules. Returns (final state, final nbrs,
    observables dict of (n, ...) arrays): the names of :data:`OBSERVABLES` (``observables``
    restricts them) and ``extra_observables`` {name: fn(scene, state) -> array}.
    checkpoint: "none" | "step" (jax.checkpoint per step) | "sqrt" (blocks of ~sqrt(n) steps
    checkpointed again); gradient_window W: stop_gradient on the state every W steps.
    """
    if checkpoint not in CHECKPOINTS:
        raise err("checkpoint", checkpoint, f"one of {CHECKPOINTS}")
    if gradient_window is not None and int(gradient_window) < 1:
        raise err("gradient_window", gradient_window, "a number of steps >= 1")
    names = tuple(OBSERVABLES if observables is None else observables)
    t_stop = jnp.asarray(t_stop, state.positions.dtype)
    (st, nb, _), obs = scan_steps(scene, state, params, nbrs, init_carry(scene, state), t_stop,
                                  k=1, guard=False, checkpoint=checkpoint,
                                  gradient_window=gradient_window, observables=names,
                                  extra_observables=extra_observables)
    return st, nb, obs
