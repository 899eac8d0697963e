"""The whole fit: :func:`calibrate` builds the problem, minimises, retries with a larger
neighbour list after an overflow, names where a non-finite model went non-finite, and reports
the fitted multipliers with their uncertainty (optionally into an HDF5 history).
"""

from __future__ import annotations

import math
import os
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..scene import Scene
from .history import HistoryWriter
from .identifiability import uncertainty
from .optimise import FitTrace, minimize
from .params import leaf_table
from .problem import CalibrationProblem, apply_theta, build_problem

__all__ = ["CalibrationResult", "calibrate"]


class CalibrationResult(NamedTuple):
    """theta (P,) fitted log-multipliers; multipliers exp(theta) as {name: value}; params: the
    fitted params pytree; report: :func:`uncertainty`'s dict plus status, message, loss,
    iterations, history path, where; trace: the :class:`FitTrace`; problem."""

    theta: np.ndarray
    multipliers: dict
    params: Any
    report: dict
    trace: FitTrace
    problem: CalibrationProblem


def _diagnose(problem: CalibrationProblem, theta) -> str:
    """Where the model went non-finite at ``theta``: the first observable row (host run)."""
    try:
        obs = jax.jit(problem.forward)(jnp.asarray(theta))
        t = np.asarray(obs["time"])
        for name in obs:
            a = np.asarray(obs[name], float).reshape(t.shape[0], -1)
            bad = ~np.all(np.isfinite(a), axis=1)
            if np.any(bad):
                i = int(np.argmax(bad))
                return (f"the model observable {name!r} is first non-finite at step {i + 1} "
                        f"(t = {problem.schedule.t_stop[i]:.6g} s)")
        return "the model observables are finite there: the non-finite value is in the loss " \
               "(e.g. log of a non-positive model value)"
    except Exception as exc:  # noqa: BLE001 -- a diagnosis must not hide the real message
        return f"diagnosis run failed: {exc!r}"


def calibrate(scene: Optional[Scene] = None, data=None, fit=None, *, t_end: Optional[float] = None,
              dt: Optional[float] = None, dt_mode: str = "auto", params=None, state=None,
              optimizer: str = "adam", learning_rate: Optional[float] = None,
              lr_schedule: str = "constant", max_iter: int = 200, tol: float = 1e-7, gtol: float = 1e-8,
              clip_norm: Optional[float] = None, mode: str = "auto",
              checkpoint: str = "step", gradient_window: Optional[int] = None,
              extra_observables: Optional[Mapping[str, Callable]] = None,
              history: Optional[str | os.PathLike] = None, progress: bool = True,
              identifiability_threshold: float = 1.0, capacity_multiplier: float = 1.0,
              max_reallocations: int = 3, config_text: str = "",
              problem: Optional[CalibrationProblem] = None) -> CalibrationResult:
    """Fit log-multipliers of ``scene``'s params to ``data`` (see :mod:`jaxspark.calibrate`).

    Returns a :class:`CalibrationResult`. With ``history`` the loss / parameter history, the
    data and the result are written to that HDF5 file. A non-finite loss stops the fit, keeps
    the last good parameters (saved) and names where the model went non-finite in
    ``report["message"]``; a neighbour-list overflow reallocates a larger list and resumes.
    ``problem``: a :func:`build_problem` result to fit again without recompiling (then the
    problem-defining arguments are taken from it).
    """
    if problem is None:
        problem = build_problem(scene, data, fit, t_end=t_end, dt=dt, dt_mode=dt_mode,
                                params=params, state=state, mode=mode, checkpoint=checkpoint,
                                gradient_window=gradient_window,
                                extra_observables=extra_observables,
                                capacity_multiplier=capacity_multiplier)
    scene = problem.base_scene
    data, fit = problem.data, problem.fit
    params, state, t_end = problem.params, problem.state, problem.schedule.t_end
    writer = None
    if history is not None:
        attrs = {"scene": scene.name, "optimizer": optimizer, "mode": problem.mode,
                 "dt_mode": problem.schedule.mode, "n_steps": problem.schedule.n_steps,
                 "targets": {p.name: list(p.targets) for p in problem.fit},
                 "config": config_text}
        writer = HistoryWriter(history, problem.names, attrs=attrs, data=problem.data)
    try:
        theta_start = problem.theta0
        trace = None
        for attempt in range(int(max_reallocations) + 1):
            trace = minimize(problem.residuals, theta_start, lower=problem.lower,
                             upper=problem.upper, mode=problem.mode, optimizer=optimizer,
                             learning_rate=learning_rate, max_iter=max_iter, tol=tol, gtol=gtol,
                             clip_norm=clip_norm, names=problem.names,
                             callback=writer.append if writer is not None else None,
                             progress=progress, vg=problem.vg, lr_schedule=lr_schedule)
            if trace.status != "overflow":
                break
            capacity_multiplier *= 1.5
            problem = build_problem(scene, data, fit, t_end=t_end, dt=dt, dt_mode=dt_mode,
                                    params=params, state=state, mode=mode, checkpoint=checkpoint,
                                    gradient_window=gradient_window,
                                    extra_observables=extra_observables,
                                    capacity_multiplier=capacity_multiplier,
                                    schedule=problem.schedule)
            theta_start = trace.theta
        message = trace.message
        if trace.status == "nan":
            bad = trace.history["theta"][-1]
            message += "; " + _diagnose(problem, bad)
        theta = trace.theta
        if math.isfinite(trace.loss):
            if trace.J is not None and trace.r is not None:
                r, J = trace.r, trace.J
            elif problem.mode == "forward":
                _, _, r, J, _ = problem.vg(jnp.asarray(theta))
            else:
                r = problem.vg(jnp.asarray(theta))[2]
                J = jax.jit(jax.jacrev(lambda th: problem.residuals(th)[0]))(jnp.asarray(theta))
            n_data = sum(int(np.asarray(s.value).size) for s in problem.data)
            report = uncertainty(J, theta, problem.names, r=r, n_data=n_data,
                                 threshold=identifiability_threshold)
        else:
            report = {"params": {n: {"multiplier": math.exp(t), "log_multiplier": float(t),
                                     "std_log": None, "interval_68": None, "identifiable": None}
                                 for n, t in zip(problem.names, theta)}}
        report.update(status=trace.status, message=message, loss=trace.loss,
                      iterations=trace.iterations, optimizer=optimizer, mode=problem.mode,
                      dt_mode=problem.schedule.mode, n_steps=problem.schedule.n_steps,
                      history=os.fspath(history) if history is not None else None)
        if writer is not None:
            writer.finish(theta, trace.status, message, report)
    finally:
        if writer is not None:
            writer.close()
    table = leaf_table(scene, problem.params)
    fitted = apply_theta(problem.fit, table, problem.params, jnp.asarray(theta))
    mult = {n: math.exp(t) for n, t in zip(problem.names, theta)}
    return CalibrationResult(np.asarray(theta), mult, fitted, report, trace, problem)
