"""The calibration problem: residuals of the model against the data as a function of theta.

r = (f(model) - f(data)) / sigma_f with f the identity or log (then sigma_f = sigma / data),
plus (theta_i - log prior_center_i) / prior_i for parameters with a prior. The model is
:func:`~jaxspark.calibrate.schedule.schedule_rollout` at params + theta (log-multipliers) on
the schedule; data times fall on step ends (windows: time averages of the cumulative
integral). A neighbour-list overflow in the run turns r into NaN (never a truncated sum).
``mode="auto"`` picks forward mode for <= :data:`FORWARD_MAX_PARAMS` parameters.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..scan import CHECKPOINTS
from ..scene import Scene
from ..step import make_step
from ..validate import ConfigError
from ._common import err
from .data import Series, parse_data
from .optimise import value_and_grad
from .params import get_path, leaf_table, parse_fit, set_path
from .schedule import DT_MODES, OBSERVABLES, Schedule, make_schedule, schedule_rollout, schedule_scene

__all__ = ["FORWARD_MAX_PARAMS", "CalibrationProblem", "choose_mode", "apply_theta",
           "model_series", "build_problem"]

#: forward mode (jacfwd) up to this many fitted parameters, reverse above (measured in
#: scripts/bench_grad.py, docs/benchmarks/grad.json: "mode_crossover")
FORWARD_MAX_PARAMS = 8
_DIFFRAX_METHODS = ("kvaerno5", "kencarp")  # custom_vjp adjoints: no forward mode
# chemistry paths reverse mode cannot differentiate today: "exponential" squares its matrix
# exponential in a lax.while_loop with a data-dependent count (jaxspark.chemistry.integrate)
_NO_REVERSE_METHODS = ("exponential",)


class CalibrationProblem(NamedTuple):
    """Everything a fit needs, built by :func:`build_problem`.

    residuals(theta) -> (r (R,), aux dict: overflow, t_final); forward(theta) -> the
    observables the data use (plus time, dt); vg: jitted (theta) -> (loss, grad, r, J or None,
    aux) in the problem's mode (compiled once, shared by the fit and the Fisher analysis); names, theta0, lower, upper (log-multiplier bounds); mode "forward" | "reverse";
    n_residuals; labels: (series name, row) per data residual; scene (the schedule scene),
    schedule, state, base_scene (the scene as given), nbrs, params (base), fit, data."""

    residuals: Callable
    forward: Callable
    vg: Callable
    names: tuple
    theta0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    mode: str
    n_residuals: int
    labels: tuple
    scene: Scene
    schedule: Schedule
    state: Any
    base_scene: Scene
    nbrs: Any
    params: Any
    fit: tuple
    data: tuple


def choose_mode(scene: Scene, mode: str, n_params: int) -> str:
    if mode not in ("auto", "forward", "reverse"):
        raise err("mode", mode, "'auto', 'forward' (jacfwd) or 'reverse' (grad)")
    diffrax_chem = scene.has_chemistry and scene.solver.chemistry_method in _DIFFRAX_METHODS
    no_rev = scene.has_chemistry and scene.solver.chemistry_method in _NO_REVERSE_METHODS
    if mode == "forward" and diffrax_chem:
        raise err("mode", mode, f"'reverse': chemistry_method {scene.solver.chemistry_method!r} "
                   "uses a custom-VJP adjoint that forward mode cannot differentiate")
    if mode == "reverse" and no_rev:
        raise err("mode", mode, f"'forward': chemistry_method {scene.solver.chemistry_method!r} "
                   "is not reverse-differentiable (a while loop); use mode='forward' or the "
                   "'rosenbrock' chemistry")
    if mode == "auto":
        if diffrax_chem:
            return "reverse"
        if no_rev:
            return "forward"
        return "reverse" if n_params > FORWARD_MAX_PARAMS else "forward"
    return mode


def apply_theta(fit: tuple, table: dict, base, theta):
    params = base
    for i, p in enumerate(fit):
        for t in p.targets:
            path, j = table[t]
            params = set_path(params, path, j, get_path(base, path, j) + theta[i])
    return params


def model_series(s: Series, obs: dict, scene: Scene, schedule: Schedule, rows):
    """Model values matching one Series (same shape as s.value)."""
    y = obs[s.observable]
    if s.species is not None:
        y = y[:, scene.species_index(s.species)]
    if s.component is not None:
        y = y[:, int(s.component)]
    t = obs["time"]
    if s.window is not None:
        t0, t1 = s.window
        dt = obs["dt"]
        cum = jnp.cumsum(y * dt.reshape((-1,) + (1,) * (y.ndim - 1)), axis=0)
        zero = jnp.zeros_like(cum[:1])
        cum = jnp.concatenate([zero, cum], axis=0)
        tt = jnp.concatenate([jnp.zeros((1,), t.dtype), t])
        interp = jax.vmap(lambda col: jnp.interp(jnp.asarray([t0, t1]), tt, col), in_axes=-1,
                          out_axes=-1)
        flat = cum.reshape(cum.shape[0], -1)
        c = interp(flat)
        return ((c[1] - c[0]) / (t1 - t0)).reshape((1,) + y.shape[1:])
    if rows is not None:
        return y[rows]
    flat = y.reshape(y.shape[0], -1)
    out = jax.vmap(lambda col: jnp.interp(jnp.asarray(s.time), t, col), in_axes=-1,
                   out_axes=-1)(flat)
    return out.reshape((len(s.time),) + y.shape[1:])


def build_problem(scene: Scene, data, fit, *, t_end: Optional[float] = None,
                  dt: Optional[float] = None, dt_mode: str = "auto", params=None, state=None,
                  mode: str = "auto", checkpoint: str = "step",
                  gradient_window: Optional[int] = None,
                  extra_observables: Optional[Mapping[str, Callable]] = None,
                  capacity_multiplier: float = 1.0, schedule: Optional[Schedule] = None
                  ) -> CalibrationProblem:
    """Validate the inputs and build the residual function (see the module docstring).

    dt_mode "auto": "fixed" if ``dt`` is given, else "frozen". ``state`` defaults to
    ``scene.initial_state()``; ``params`` (the base the log-multipliers add to) to
    ``scene.default_params()``.
    """
    t_end = float(scene.t_end if t_end is None else t_end)
    if not (t_end > 0) or not math.isfinite(t_end):
        raise err("t_end", t_end, "a run length > 0 s")
    params = scene.default_params() if params is None else params
    table = leaf_table(scene, params)
    fit = parse_fit(scene, fit, params)
    extra = dict(extra_observables or {})
    data = parse_data(scene, data, t_end, extra)
    if dt_mode == "auto":
        dt_mode = "fixed" if dt is not None else "frozen"
    if dt_mode not in DT_MODES:
        raise err("dt_mode", dt_mode, f"'auto' or one of {DT_MODES}")
    if checkpoint not in CHECKPOINTS:
        raise err("checkpoint", checkpoint, f"one of {CHECKPOINTS}")
    mode = choose_mode(scene, mode, len(fit))
    state = scene.initial_state() if state is None else state
    include = []
    for s in data:
        include.extend(s.window if s.window is not None else s.time.tolist())
    theta0 = np.array([math.log(p.initial) for p in fit])
    if schedule is None:
        params0 = apply_theta(fit, table, params, jnp.asarray(theta0))
        schedule = make_schedule(scene, t_end, dt=dt, dt_mode=dt_mode, params=params0,
                                 state=state, include_times=include)
    sc = schedule_scene(scene, schedule)
    nbrs = make_step(sc).neighbors(state, capacity_multiplier)
    rows = []
    for s in data:
        if s.window is not None or schedule.mode == "adaptive":
            rows.append(None)
            continue
        idx = np.searchsorted(schedule.t_stop, s.time)
        idx = np.clip(idx, 0, schedule.n_steps - 1)
        if not np.allclose(schedule.t_stop[idx], s.time, rtol=0, atol=1e-9 * t_end):
            raise ConfigError(f"data {s.name()}: data time axis mismatch: times not on the step "
                              "schedule (pass the schedule built with these data times)")
        rows.append(jnp.asarray(idx))
    names_needed = sorted({"time", "dt"} | {s.observable for s in data if s.observable in OBSERVABLES})
    extra_needed = {k: extra[k] for k in {s.observable for s in data} if k in extra}
    t_stop = jnp.asarray(schedule.t_stop, state.positions.dtype)
    prior_idx = [i for i, p in enumerate(fit) if p.prior is not None]
    prior_mu = np.array([math.log(fit[i].prior_center) for i in prior_idx])
    prior_sd = np.array([fit[i].prior for i in prior_idx])
    data_d = [(jnp.asarray(s.value), jnp.asarray(s.sigma)) for s in data]

    def forward(theta, names=tuple(names_needed), extra_obs=extra_needed):
        p = apply_theta(fit, table, params, theta)
        st, nb, obs = schedule_rollout(sc, state, p, t_stop, nbrs, checkpoint=checkpoint,
                                       gradient_window=gradient_window, observables=names,
                                       extra_observables=extra_obs)
        return st, nb, obs

    def residuals(theta):
        st, nb, obs = forward(theta)
        rs = []
        for s, r_i, (v, sg) in zip(data, rows, data_d):
            m = model_series(s, obs, sc, schedule, r_i)
            if m.shape != v.shape:
                raise ConfigError(f"data {s.name()}: value shape {tuple(v.shape)} does not match "
                                  f"the model's {tuple(m.shape)} (select species= or component=)")
            if s.transform == "log":
                pos = m > 0
                lm = jnp.where(pos, jnp.log(jnp.where(pos, m, 1.0)), jnp.nan)
                rs.append(((lm - jnp.log(v)) * v / sg).ravel())
            else:
                rs.append(((m - v) / sg).ravel())
        if prior_idx:
            rs.append((theta[jnp.asarray(prior_idx)] - prior_mu) / prior_sd)
        r = jnp.concatenate(rs)
        if nb is not None:
            from ..neighbors import overflowed

            ovf = overflowed(nb)
        else:
            ovf = jnp.asarray(False)
        r = jnp.where(ovf, jnp.nan, r)
        return r, {"overflow": ovf, "t_final": st.time}

    labels = []
    for s in data:
        for k in range(int(np.asarray(s.value).size)):
            labels.append((s.name(), k))
    for i in prior_idx:
        labels.append((f"prior[{fit[i].name}]", 0))
    lower = np.array([math.log(p.bounds[0]) for p in fit])
    upper = np.array([math.log(p.bounds[1]) for p in fit])
    # shape check before any compile
    jax.eval_shape(residuals, jnp.asarray(theta0))

    def forward_obs(theta):
        return forward(theta)[2]

    return CalibrationProblem(
        residuals=residuals, forward=forward_obs, vg=jax.jit(value_and_grad(residuals, mode)), names=tuple(p.name for p in fit),
        theta0=theta0, lower=lower, upper=upper, mode=mode, n_residuals=len(labels),
        labels=tuple(labels), scene=sc, schedule=schedule, state=state, base_scene=scene, nbrs=nbrs,
        params=params, fit=fit, data=data)
