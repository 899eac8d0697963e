"""Differentiable calibration of scene parameters (rate multipliers, mobilities, ...) against
observed time series, with an uncertainty and identifiability report.

The pieces, each usable alone::

    names = param_names(scene)                       # "chemistry.ionization", "log_mobility.e", ...
    fit   = [FitParam("ionization", "chemistry.ionization", bounds=(0.1, 10)),
             FitParam("attachment", ("chemistry.attachment2", "chemistry.attachment3"))]
    data  = [Series("counts", time, value, sigma, species="e", transform="log"), ...]
    res   = calibrate(scene, data, fit, t_end=1e-9, dt=1e-10, optimizer="lbfgs",
                      history="fit.h5")
    res.multipliers, res.report["params"]["ionization"]["std_log"], res.report["unidentified"]

Model. Each fitted parameter theta_i is a *log-multiplier*: it is added to every params leaf it
targets (params are log-multipliers already: 0 = nominal, so multiplier = exp(theta)); one
theta may drive several leaves (tied parameters, e.g. two- and three-body attachment). Bounds
are given as multipliers (lo > 0). The forward model is a fixed-length rollout on a step
*schedule* (the end time of every step, see :func:`make_schedule`):

- ``dt_mode="fixed"``: steps of ``dt`` (plus the data times inserted as step ends);
- ``dt_mode="frozen"``: the adaptive steps of an undifferentiated run at the starting params,
  then held fixed -- the same as ``jax.lax.stop_gradient`` on the adaptive dt;
- ``dt_mode="adaptive"``: the scene's own step-size control inside the differentiated run
  (gradients flow through dt; observables are interpolated to the data times). Kept for the
  study in docs/gradients.md, not recommended for fitting.

Loss. Residuals r = (f(model) - f(data)) / sigma_f with f the identity or log (then
sigma_f = sigma / data), plus optional Gaussian priors on theta; loss = mean(r^2) (about 1 for
a fit within the noise). Derivatives: ``mode="forward"`` (``jax.jacfwd``: one JVP per
parameter, gives the residual Jacobian J directly) or ``"reverse"`` (``jax.grad`` through the
``jax.checkpoint``-ed scan); ``"auto"`` picks forward for <= ``FORWARD_MAX_PARAMS`` parameters.

Optimizers (the whole update inside ``jax.jit``, line search included): ``"adam"`` (default,
projected onto the bounds), ``"lbfgs"`` (optax L-BFGS with zoom line search; bounds by the
smooth map theta = c + w tanh(u / w)), gradient clipping ``clip_norm``. A non-finite loss stops
the fit with the last good parameters saved and the first non-finite model row named.

Uncertainty (Gauss-Newton / Fisher): F = J^T J of the normalised residuals at the optimum;
covariance F^-1 on the identifiable subspace; an eigen-direction of F whose 1-sigma width
exceeds ``identifiability_threshold`` (log units) is reported as not identified, with the
combination of parameters it mixes, instead of a number.

History: loss, gradient and parameters of every iteration and the result go to an HDF5 file
(group ``/calibration``; see :class:`HistoryWriter`).

Gradients through long rollouts: ``checkpoint="step"`` (``jax.checkpoint`` on every step:
memory ~ one state per step) or ``"sqrt"`` (blocks of ~sqrt(T) steps checkpointed again:
memory ~ 2 sqrt(T) states for ~2x the forward work; for small scenes, where sqrt(T) steps'
residuals fit in :data:`SQRT_INNER_BYTES`, the steps inside a block are not checkpointed
again and the block length minimises the memory: one recomputation of each step, as with
"step"); ``gradient_window=W`` cuts the gradient every W steps (truncated back-propagation:
the loss is unchanged, the gradient ignores the influence of states more than W steps back -- the remedy when gradients explode on chaotic
rollouts, see docs/gradients.md).

Neighbour lists: allocated on the host from the initial state; the differentiated run uses that
fixed shape, and an overflow inside it turns the residuals into NaN (never a silently truncated
sum); the fit loop then reallocates a larger list and repeats the iteration.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .scene import Scene
from .validate import ConfigError, suggest

__all__ = [
    "FitParam", "Series", "Schedule", "CalibrationProblem", "FitTrace", "CalibrationResult",
    "param_names", "resolve_param", "get_param", "set_param", "make_schedule",
    "schedule_rollout", "build_problem", "minimize", "uncertainty", "calibrate",
    "synthetic_data", "calibrate_from_config", "calibrate_from_toml", "HistoryWriter",
    "OBSERVABLES", "FORWARD_MAX_PARAMS", "DT_MODES", "OPTIMIZERS", "CHECKPOINTS",
]

#: observables the calibration rollout records every step (names as in jaxspark.run)
OBSERVABLES = ("time", "dt", "counts", "charge", "net_charge", "power", "joule_power",
               "collisional_loss", "mean_velocity", "n_alive", "kinetic", "thermal",
               "vibrational", "outflow_charge", "chemistry_counts", "ledger_work",
               "ledger_joule", "ledger_loss", "ledger_outflow_energy")
#: per-species observables (a Series selects one column with ``species=``)
SPECIES_OBSERVABLES = ("counts", "charge", "outflow_charge", "chemistry_counts")
#: forward mode (jacfwd) up to this many fitted parameters, reverse above (measured in
#: scripts/bench_grad.py, docs/benchmarks/grad.json: "mode_crossover")
FORWARD_MAX_PARAMS = 8
DT_MODES = ("fixed", "frozen", "adaptive")
OPTIMIZERS = ("adam", "lbfgs")
CHECKPOINTS = ("none", "step", "sqrt")
TRANSFORMS = ("linear", "log")
_DIFFRAX_METHODS = ("kvaerno5", "kencarp")  # custom_vjp adjoints: no forward mode
# chemistry paths reverse mode cannot differentiate today: "exponential" squares its matrix
# exponential in a lax.while_loop with a data-dependent count (jaxspark.chemistry.integrate)
_NO_REVERSE_METHODS = ("exponential",)


def _err(name: str, value: Any, expected: str) -> ValueError:
    return ConfigError(f"{name}: got {value!r}; expected {expected}")


# =============================================================================================
# parameter addresses
# =============================================================================================
def _leaf_table(scene: Scene, params) -> dict:
    """{address: (key path, index or None)} for every scalar entry of the params pytree.

    Species-indexed arrays (length = number of species) are addressed by species name
    ("log_mobility.e"); other arrays by position ("key[3]"); nested dicts by dots."""
    out = {}

    def walk(node, path):
        if isinstance(node, Mapping):
            for k in node:
                walk(node[k], path + (k,))
            return
        arr = np.asarray(node)
        base = ".".join(str(p) for p in path)
        if arr.ndim == 0:
            out[base] = (path, None)
        elif arr.ndim == 1:
            for i in range(arr.shape[0]):
                if arr.shape[0] == scene.n_species:
                    out[f"{base}.{scene.species_names[i]}"] = (path, i)
                else:
                    out[f"{base}[{i}]"] = (path, i)
        else:
            raise ValueError(f"params leaf {base!r} has shape {arr.shape}; calibration handles "
                             "scalars and 1-D arrays")

    walk(params, ())
    return out


def param_names(scene: Scene, params=None) -> list:
    """Every parameter address of ``params`` (default ``scene.default_params()``), sorted."""
    params = scene.default_params() if params is None else params
    return sorted(_leaf_table(scene, params))


def resolve_param(scene: Scene, name: str, params=None) -> str:
    """The canonical address of ``name``: an address itself, a species array entry written
    "log_mobility[0]", or a bare last component ("ionization") when unambiguous. ConfigError
    naming the nearest address otherwise."""
    params = scene.default_params() if params is None else params
    table = _leaf_table(scene, params)
    if not isinstance(name, str) or not name:
        raise _err("fit parameter target", name, "a parameter address such as "
                   "'chemistry.ionization'")
    if name in table:
        return name
    for addr, (path, i) in table.items():  # "log_mobility[0]" for a species-indexed entry
        if i is not None and name == f"{'.'.join(map(str, path))}[{i}]":
            return addr
    bare = [a for a in table if a.split(".")[-1] == name]
    if len(bare) == 1:
        return bare[0]
    if len(bare) > 1:
        raise ConfigError(f"fit parameter target {name!r} is ambiguous: {bare}")
    cands = list(table) + sorted({a.split('.')[-1] for a in table})
    raise ConfigError(f"fit parameter target: unknown parameter {name!r}{suggest(name, cands)} "
                      f"for scene {scene.name!r} (known: {', '.join(sorted(table))})")


def get_param(scene: Scene, params, name: str):
    """The value of one params entry (a scalar array)."""
    path, i = _leaf_table(scene, params)[resolve_param(scene, name, params)]
    node = params
    for k in path:
        node = node[k]
    return node if i is None else node[i]


def set_param(scene: Scene, params, name: str, value):
    """A copy of ``params`` with one entry replaced (functional; jit-able in ``value``)."""
    path, i = _leaf_table(scene, params)[resolve_param(scene, name, params)]
    return _set_path(params, path, i, value)


def _set_path(node, path, i, value):
    if not path:
        if i is None:
            return jnp.asarray(value, jnp.result_type(float))
        return jnp.asarray(node).at[i].set(value)
    out = dict(node)
    out[path[0]] = _set_path(node[path[0]], path[1:], i, value)
    return out


def _get_path(node, path, i):
    for k in path:
        node = node[k]
    return node if i is None else node[i]


# =============================================================================================
# what is fitted
# =============================================================================================
@dataclasses.dataclass(frozen=True)
class FitParam:
    """One fitted log-multiplier theta (multiplier exp(theta) on every target).

    name: label used in reports; targets: one params address or a tuple of them (tied);
    initial: starting multiplier (> 0); bounds: (lo, hi) multipliers, 0 < lo < initial < hi;
    prior: optional 1-sigma width of a Gaussian prior on theta about log(prior_center) [log
    units] (regularises directions the data do not constrain).
    """

    name: str
    targets: Any = None
    initial: float = 1.0
    bounds: tuple = (1e-3, 1e3)
    prior: Optional[float] = None
    prior_center: float = 1.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise _err("FitParam.name", self.name, "a non-empty string")
        t = self.targets if self.targets is not None else self.name
        t = (t,) if isinstance(t, str) else tuple(t)
        if not t or not all(isinstance(x, str) for x in t):
            raise _err(f"fit parameter {self.name!r} targets", self.targets,
                       "a parameter address or a list of them")
        object.__setattr__(self, "targets", t)
        b = tuple(self.bounds)
        if len(b) != 2:
            raise _err(f"fit parameter {self.name!r} bounds", self.bounds, "(lo, hi) multipliers")
        lo, hi = (float(x) for x in b)
        if not (lo > 0.0 and math.isfinite(lo)) or not (hi > 0.0 and math.isfinite(hi)):
            raise ConfigError(f"fit parameter {self.name!r} bounds: got {self.bounds!r}; a log "
                              "parameter needs positive, finite multiplier bounds 0 < lo < hi "
                              "(e.g. [0.1, 10])")
        if not hi > lo:
            raise _err(f"fit parameter {self.name!r} bounds", self.bounds, "lo < hi")
        object.__setattr__(self, "bounds", (lo, hi))
        x0 = float(self.initial)
        if not (lo <= x0 <= hi):
            raise _err(f"fit parameter {self.name!r} initial", self.initial,
                       f"a multiplier inside the bounds [{lo:g}, {hi:g}]")
        object.__setattr__(self, "initial", x0)
        if self.prior is not None:
            p = float(self.prior)
            if not (p > 0 and math.isfinite(p)):
                raise _err(f"fit parameter {self.name!r} prior", self.prior,
                           "a positive width in log units")
            object.__setattr__(self, "prior", p)
        if not float(self.prior_center) > 0:
            raise _err(f"fit parameter {self.name!r} prior_center", self.prior_center,
                       "a multiplier > 0")


def _parse_fit(scene: Scene, fit, params) -> tuple:
    """FitParams from a list of FitParam / dicts / addresses or a {name: spec} mapping, with
    every target resolved to its canonical address."""
    items = []
    if isinstance(fit, Mapping):
        for name, spec in fit.items():
            if isinstance(spec, FitParam):
                items.append(spec)
            elif isinstance(spec, (str, list, tuple)):
                items.append(FitParam(name, spec))
            elif isinstance(spec, Mapping):
                items.append(FitParam(name, **dict(spec)))
            else:
                raise _err(f"fit parameter {name!r}", spec, "an address, a list of addresses "
                           "or a table {targets, initial, bounds, prior}")
    else:
        for spec in (fit or ()):
            if isinstance(spec, FitParam):
                items.append(spec)
            elif isinstance(spec, str):
                items.append(FitParam(spec, spec))
            elif isinstance(spec, Mapping):
                items.append(FitParam(**dict(spec)))
            else:
                raise _err("fit", spec, "FitParam entries, addresses or tables")
    if not items:
        raise _err("fit", fit, "at least one parameter to fit")
    names = [p.name for p in items]
    if len(set(names)) != len(names):
        raise _err("fit", names, "unique parameter names")
    out, seen = [], {}
    for p in items:
        targets = tuple(resolve_param(scene, t, params) for t in p.targets)
        for t in targets:
            if t in seen:
                raise ConfigError(f"fit: parameter {t!r} is targeted by both {seen[t]!r} and "
                                  f"{p.name!r}")
            seen[t] = p.name
        out.append(dataclasses.replace(p, targets=targets))
    return tuple(out)


# =============================================================================================
# observed data
# =============================================================================================
class Series(NamedTuple):
    """One observed time series (or one time average) of a model observable.

    observable: a name of :data:`OBSERVABLES` or of the ``extra_observables`` given to
    :func:`calibrate`; time (T,) s, strictly increasing, in (0, t_end]; value (T, ...) in the
    observable's SI unit; sigma: 1-sigma uncertainty (scalar or broadcastable to value, same
    unit, > 0); species: select one species' column of a per-species observable; component:
    select one component of a vector observable (mean_velocity); transform: "linear" or "log"
    (compare log(model) with log(data); needs positive values); window: (t0, t1) -- then
    ``time`` is ignored and value (the observable's shape: a scalar for power) is the time
    average of the observable over [t0, t1].
    """

    observable: str
    time: Any = None
    value: Any = None
    sigma: Any = None
    species: Optional[str] = None
    component: Optional[int] = None
    transform: str = "linear"
    window: Optional[tuple] = None
    label: Optional[str] = None

    def name(self, i: int = 0) -> str:
        if self.label:
            return self.label
        sel = f"[{self.species}]" if self.species is not None else (
            f"[{self.component}]" if self.component is not None else "")
        return f"{self.observable}{sel}" + ("(window)" if self.window is not None else "")


def _check_series(scene: Scene, s: Series, i: int, t_end: float, extra: Mapping) -> Series:
    where = f"data[{i}] ({s.label or s.observable})"
    if not isinstance(s, Series):
        raise _err(f"data[{i}]", s, "a jaxspark.calibrate.Series")
    known = list(OBSERVABLES) + list(extra)
    if s.observable not in known:
        raise ConfigError(f"{where}: unknown observable {s.observable!r}"
                          f"{suggest(s.observable, known)} (known: {', '.join(known)})")
    if s.transform not in TRANSFORMS:
        raise _err(f"{where} transform", s.transform, f"one of {TRANSFORMS}")
    species = s.species
    if species is not None:
        if s.observable not in SPECIES_OBSERVABLES:
            raise _err(f"{where} species", species,
                       f"no species selection (only for {SPECIES_OBSERVABLES})")
        if species not in scene.species_names:
            raise ConfigError(f"{where}: unknown species {species!r}"
                              f"{suggest(str(species), scene.species_names)} (scene species: "
                              f"{', '.join(scene.species_names)})")
    if s.value is None:
        raise ConfigError(f"{where}: value (the observed data) is required")
    if s.window is None and s.time is None:
        raise ConfigError(f"{where}: time (observation times, s) or window (t0, t1) is required")
    value = np.asarray(s.value, float)
    if s.window is not None:
        w = tuple(float(x) for x in s.window)
        if len(w) != 2 or not (0.0 <= w[0] < w[1] <= t_end * (1 + 1e-12)):
            raise ConfigError(f"{where}: window {s.window!r} must be (t0, t1) with "
                              f"0 <= t0 < t1 <= t_end = {t_end:g} s")
        time = np.asarray([w[1]])
        value = value[None]  # the observable's shape (a scalar for power) -> (1, ...)
    else:
        w = None
        time = np.asarray(s.time, float)
        if time.ndim != 1 or time.size == 0:
            raise _err(f"{where} time", time.shape, "a 1-D array of observation times (s)")
        if value.ndim == 0 or value.shape[0] != time.shape[0]:
            raise ConfigError(f"{where}: data time axis mismatch: time has {time.shape[0]} "
                              f"entries but value has shape {value.shape} (its first axis must "
                              "be time)")
        if not np.all(np.isfinite(time)):
            raise ConfigError(f"{where}: time contains non-finite entries")
        if np.any(np.diff(time) <= 0):
            k = int(np.argmax(np.diff(time) <= 0))
            raise ConfigError(f"{where}: data time axis mismatch: times must increase strictly "
                              f"(time[{k}] = {time[k]:g} s, time[{k + 1}] = {time[k + 1]:g} s)")
        if time[0] <= 0.0 or time[-1] > t_end * (1 + 1e-9):
            raise ConfigError(f"{where}: data time axis mismatch: times span [{time[0]:g}, "
                              f"{time[-1]:g}] s but the model runs over (0, {t_end:g}] s "
                              "(times in seconds, after the start, not beyond t_end)")
    bad = ~np.isfinite(value)
    if np.any(bad):
        k = np.unravel_index(int(np.argmax(bad)), value.shape)
        raise ConfigError(f"{where}: value contains NaN/inf (first at index {tuple(int(x) for x in k)}"
                          "); remove or mask the point")
    if s.transform == "log" and np.any(value <= 0):
        k = np.unravel_index(int(np.argmax(value <= 0)), value.shape)
        raise ConfigError(f"{where}: transform 'log' needs positive values; value"
                          f"{list(int(x) for x in k)} = {value[k]:g}")
    if s.sigma is None:
        raise ConfigError(f"{where}: sigma (the 1-sigma uncertainty of the data) is required")
    sigma = np.asarray(s.sigma, float)
    try:
        sigma = np.broadcast_to(sigma, value.shape).copy()
    except ValueError:
        raise ConfigError(f"{where}: sigma shape {sigma.shape} does not broadcast to value shape "
                          f"{value.shape}") from None
    if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
        raise ConfigError(f"{where}: sigma must be finite and > 0 (uncertainties in the "
                          "observable's unit)")
    if s.component is not None and int(s.component) < 0:
        raise _err(f"{where} component", s.component, "an index >= 0")
    return s._replace(time=time, value=value, sigma=sigma, window=w)


def _parse_data(scene: Scene, data, t_end: float, extra: Mapping) -> tuple:
    if isinstance(data, Series):
        data = [data]
    items = []
    for i, d in enumerate(data or ()):
        if isinstance(d, Mapping):
            try:
                d = Series(**dict(d))
            except TypeError as exc:
                raise ConfigError(f"data[{i}]: {exc}") from None
        items.append(_check_series(scene, d, i, t_end, extra))
    if not items:
        raise _err("data", data, "at least one Series")
    return tuple(items)


# =============================================================================================
# the step schedule
# =============================================================================================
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


def _merge_times(grid: np.ndarray, extra: np.ndarray, t_end: float) -> np.ndarray:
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
        raise _err("dt_mode", dt_mode, f"one of {DT_MODES}")
    t_end = float(t_end)
    if not (t_end > 0 and math.isfinite(t_end)):
        raise _err("t_end", t_end, "a run length > 0 s")
    extra = np.asarray([float(t) for t in include_times if 0 < float(t) <= t_end * (1 + 1e-12)],
                       float)
    if dt_mode == "fixed":
        if dt is None or not (float(dt) > 0) or not math.isfinite(float(dt)):
            raise _err("dt", dt, "a fixed time step > 0 s for dt_mode='fixed'")
        n = int(math.ceil(t_end / float(dt) * (1 - 1e-12)))
        grid = np.minimum(np.arange(1, n + 1) * float(dt), t_end)
        grid[-1] = t_end
        return Schedule(_merge_times(grid, extra, t_end), "fixed", t_end)
    from .run import simulate

    sc = scene.replace(observe_every=1, chunk_steps=max(scene.chunk_steps, 1))
    res = simulate(sc, params, t_end=t_end, state=state)
    times = np.array(res.observables["time"], float)
    times[-1] = t_end
    if dt_mode == "frozen":
        return Schedule(_merge_times(times, extra, t_end), "frozen", t_end)
    n = int(math.ceil(margin * times.size))
    return Schedule(np.full((n,), t_end), "adaptive", t_end)


def schedule_scene(scene: Scene, schedule: Schedule) -> Scene:
    """The scene the schedule runs: fixed / frozen modes switch the limiters off (dt_fixed set
    beyond every step, so each step ends exactly at its t_stop)."""
    if schedule.mode == "adaptive":
        return scene
    return scene.replace(solver=dataclasses.replace(scene.solver, dt_fixed=4.0 * schedule.t_end))


# =============================================================================================
# the differentiable rollout
# =============================================================================================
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
    from .scan import init_carry, scan_steps

    if checkpoint not in CHECKPOINTS:
        raise _err("checkpoint", checkpoint, f"one of {CHECKPOINTS}")
    if gradient_window is not None and int(gradient_window) < 1:
        raise _err("gradient_window", gradient_window, "a number of steps >= 1")
    names = tuple(OBSERVABLES if observables is None else observables)
    t_stop = jnp.asarray(t_stop, state.positions.dtype)
    (st, nb, _), obs = scan_steps(scene, state, params, nbrs, init_carry(scene, state), t_stop,
                                  k=1, guard=False, checkpoint=checkpoint,
                                  gradient_window=gradient_window, observables=names,
                                  extra_observables=extra_observables)
    return st, nb, obs


# =============================================================================================
# the calibration problem
# =============================================================================================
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


def _choose_mode(scene: Scene, mode: str, n_params: int) -> str:
    if mode not in ("auto", "forward", "reverse"):
        raise _err("mode", mode, "'auto', 'forward' (jacfwd) or 'reverse' (grad)")
    diffrax_chem = scene.has_chemistry and scene.solver.chemistry_method in _DIFFRAX_METHODS
    no_rev = scene.has_chemistry and scene.solver.chemistry_method in _NO_REVERSE_METHODS
    if mode == "forward" and diffrax_chem:
        raise _err("mode", mode, f"'reverse': chemistry_method {scene.solver.chemistry_method!r} "
                   "uses a custom-VJP adjoint that forward mode cannot differentiate")
    if mode == "reverse" and no_rev:
        raise _err("mode", mode, f"'forward': chemistry_method {scene.solver.chemistry_method!r} "
                   "is not reverse-differentiable (a while loop); use mode='forward' or the "
                   "'rosenbrock' chemistry")
    if mode == "auto":
        if diffrax_chem:
            return "reverse"
        if no_rev:
            return "forward"
        return "reverse" if n_params > FORWARD_MAX_PARAMS else "forward"
    return mode


def _apply_theta(fit: tuple, table: dict, base, theta):
    params = base
    for i, p in enumerate(fit):
        for t in p.targets:
            path, j = table[t]
            params = _set_path(params, path, j, _get_path(base, path, j) + theta[i])
    return params


def _model_series(s: Series, obs: dict, scene: Scene, schedule: Schedule, rows):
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
        raise _err("t_end", t_end, "a run length > 0 s")
    params = scene.default_params() if params is None else params
    table = _leaf_table(scene, params)
    fit = _parse_fit(scene, fit, params)
    extra = dict(extra_observables or {})
    data = _parse_data(scene, data, t_end, extra)
    if dt_mode == "auto":
        dt_mode = "fixed" if dt is not None else "frozen"
    if dt_mode not in DT_MODES:
        raise _err("dt_mode", dt_mode, f"'auto' or one of {DT_MODES}")
    if checkpoint not in CHECKPOINTS:
        raise _err("checkpoint", checkpoint, f"one of {CHECKPOINTS}")
    mode = _choose_mode(scene, mode, len(fit))
    state = scene.initial_state() if state is None else state
    include = []
    for s in data:
        include.extend(s.window if s.window is not None else s.time.tolist())
    theta0 = np.array([math.log(p.initial) for p in fit])
    if schedule is None:
        params0 = _apply_theta(fit, table, params, jnp.asarray(theta0))
        schedule = make_schedule(scene, t_end, dt=dt, dt_mode=dt_mode, params=params0,
                                 state=state, include_times=include)
    sc = schedule_scene(scene, schedule)
    from .step import make_step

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
        p = _apply_theta(fit, table, params, theta)
        st, nb, obs = schedule_rollout(sc, state, p, t_stop, nbrs, checkpoint=checkpoint,
                                       gradient_window=gradient_window, observables=names,
                                       extra_observables=extra_obs)
        return st, nb, obs

    def residuals(theta):
        st, nb, obs = forward(theta)
        rs = []
        for s, r_i, (v, sg) in zip(data, rows, data_d):
            m = _model_series(s, obs, sc, schedule, r_i)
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
            from .neighbors import overflowed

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
        residuals=residuals, forward=forward_obs, vg=jax.jit(_value_and_grad(residuals, mode)), names=tuple(p.name for p in fit),
        theta0=theta0, lower=lower, upper=upper, mode=mode, n_residuals=len(labels),
        labels=tuple(labels), scene=sc, schedule=schedule, state=state, base_scene=scene, nbrs=nbrs,
        params=params, fit=fit, data=data)


# =============================================================================================
# the optimizer loop
# =============================================================================================
class FitTrace(NamedTuple):
    """What :func:`minimize` did: theta (best finite iterate), loss there, status
    ("converged", "max_iter", "nan", "overflow"), message, iterations, the history arrays
    (iteration, loss, grad_norm, theta (n, P)), and r, J at the best iterate when the
    optimizer computed them (forward mode; else None)."""

    theta: np.ndarray
    loss: float
    status: str
    message: str
    iterations: int
    history: dict
    r: Optional[np.ndarray] = None
    J: Optional[np.ndarray] = None


def _value_and_grad(residual_fn, mode: str):
    """(theta) -> (loss, grad, r, J or None, aux); loss = mean(r^2)."""

    def vg_forward(theta):
        def f(th):
            r, aux = residual_fn(th)
            return r, (r, aux)

        J, (r, aux) = jax.jacfwd(f, has_aux=True)(theta)  # one pass: primal + P tangents
        loss = jnp.mean(r * r)
        grad = 2.0 * (J.T @ r) / r.shape[0]
        return loss, grad, r, J, aux

    def vg_reverse(theta):
        def f(th):
            r, aux = residual_fn(th)
            return jnp.mean(r * r), (r, aux)

        (loss, (r, aux)), grad = jax.value_and_grad(f, has_aux=True)(theta)
        return loss, grad, r, None, aux

    return vg_forward if mode == "forward" else vg_reverse


def _loss_for_linesearch(vg, mode):
    """A scalar loss reverse-differentiable by optax's line search; in forward mode its VJP is
    built from jacfwd (custom_vjp), so the line search never runs reverse mode."""
    if mode == "reverse":
        return lambda th: vg(th)[0]

    @jax.custom_vjp
    def loss(th):
        return vg(th)[0]

    def fwd(th):
        out = vg(th)
        return out[0], out[1]

    def bwd(g, ct):
        return (ct * g,)

    loss.defvjp(fwd, bwd)
    return loss


def minimize(residual_fn: Callable, theta0, *, lower=None, upper=None, mode: str = "forward",
             optimizer: str = "adam", learning_rate: Optional[float] = None,
             max_iter: int = 200, tol: float = 1e-7, gtol: float = 1e-8,
             clip_norm: Optional[float] = None, names: Optional[Sequence[str]] = None,
             callback: Optional[Callable] = None, progress: bool = False,
             max_linesearch_steps: int = 20, vg: Optional[Callable] = None,
             lr_schedule: str = "constant") -> FitTrace:
    """Minimise mean(r(theta)^2) for ``residual_fn(theta) -> (r, aux)`` within box bounds.

    optimizer "adam" (projected onto [lower, upper]; learning_rate default 0.05 per iteration
    in theta units, or an optax schedule; lr_schedule "cosine" decays it to 1 % over
    max_iter) or "lbfgs" (optax L-BFGS, zoom line search, bounds via the smooth map
    theta = c + w tanh(u / w)). Stops when the projected gradient norm <= gtol, or the relative
    loss decrease stays <= tol (3 iterations in a row for adam, 1 for lbfgs), or after
    max_iter, or at a non-finite loss / gradient (status "nan"; theta = the last finite
    iterate) or a neighbour-list overflow reported in aux["overflow"] (status "overflow").
    ``callback(k, theta, loss, grad)`` runs every iteration (the history writer). Each update
    is jit-compiled: adam = the compiled value-and-gradient, then the compiled optax update;
    lbfgs = one compiled function holding the L-BFGS update with its line search (each trial
    point runs the model inside it). ``vg`` (a jitted ``_value_and_grad(residual_fn, mode)``)
    may be passed to share its compilation.
    """
    import optax

    if optimizer not in OPTIMIZERS:
        raise _err("optimizer", optimizer, f"one of {OPTIMIZERS}")
    if mode not in ("forward", "reverse"):
        raise _err("mode", mode, "'forward' or 'reverse'")
    if int(max_iter) < 1:
        raise _err("max_iter", max_iter, "an integer >= 1")
    if clip_norm is not None and not float(clip_norm) > 0:
        raise _err("clip_norm", clip_norm, "a gradient norm > 0")
    if learning_rate is not None and not callable(learning_rate) and not float(learning_rate) > 0:
        raise _err("learning_rate", learning_rate, "a step size > 0 (or an optax schedule)")
    if lr_schedule not in ("constant", "cosine"):
        raise _err("lr_schedule", lr_schedule, "'constant' or 'cosine'")
    theta0 = jnp.asarray(theta0, jnp.result_type(float))
    P = theta0.shape[0]
    lo = jnp.full((P,), -jnp.inf) if lower is None else jnp.asarray(lower, theta0.dtype)
    hi = jnp.full((P,), jnp.inf) if upper is None else jnp.asarray(upper, theta0.dtype)
    names = list(names) if names is not None else [f"theta[{i}]" for i in range(P)]
    vg_raw = _value_and_grad(residual_fn, mode)
    vg_jit = vg if vg is not None else jax.jit(vg_raw)
    clip = [optax.clip_by_global_norm(float(clip_norm))] if clip_norm is not None else []
    hist = {"iteration": [], "loss": [], "grad_norm": [], "theta": []}
    state = {"status": "max_iter", "message": f"stopped after max_iter = {max_iter} iterations",
             "best": (np.asarray(theta0), math.inf, -1, None, None)}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=int(max_iter), desc=f"calibrate ({optimizer}, {mode})", leave=False)

    def record(k, th, loss, grad, aux, r=None, J=None) -> bool:
        th = np.asarray(th)
        loss = float(loss)
        g = np.asarray(grad)
        hist["iteration"].append(k)
        hist["loss"].append(loss)
        hist["grad_norm"].append(float(np.linalg.norm(g)) if np.all(np.isfinite(g)) else math.nan)
        hist["theta"].append(th)
        if callback is not None:
            callback(k, th, loss, g)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4g}")
        if aux is not None and bool(aux["overflow"]):
            state["status"] = "overflow"
            state["message"] = (f"neighbour list overflowed at iteration {k} (theta = "
                                f"{th.tolist()}); reallocate with a larger capacity")
            return False
        if not math.isfinite(loss) or not np.all(np.isfinite(g)):
            what = "loss" if not math.isfinite(loss) else (
                "gradient of " + ", ".join(n for n, x in zip(names, g) if not np.isfinite(x)))
            state["status"] = "nan"
            state["message"] = (
                f"{what} became non-finite at iteration {k} ("
                + ", ".join(f"{n} = {math.exp(t):.6g}" for n, t in zip(names, th))
                + f"); kept the last good parameters (iteration {state['best'][2]})")
            return False
        if loss <= state["best"][1]:
            state["best"] = (th, loss, k, None if r is None else np.asarray(r),
                             None if J is None else np.asarray(J))
        return True

    def projected_grad_norm(th, g):
        th, g = np.asarray(th), np.asarray(g)
        free = ~(((th <= np.asarray(lo)) & (g > 0)) | ((th >= np.asarray(hi)) & (g < 0)))
        return float(np.linalg.norm(np.where(free, g, 0.0)))

    def converged(k, th, g, loss, prev, stall, patience):
        if projected_grad_norm(th, g) <= gtol:
            state["status"], state["message"] = "converged", f"gradient norm <= {gtol:g} (iteration {k})"
            return True, stall
        stall = stall + 1 if abs(prev - loss) <= tol * max(abs(loss), 1e-300) else 0
        if stall >= patience:
            state["status"], state["message"] = "converged", (
                f"relative loss decrease <= {tol:g} for {patience} iteration(s) (iteration {k})")
            return True, stall
        return False, stall

    try:
        if optimizer == "adam":
            lr = 0.05 if learning_rate is None else learning_rate
            if lr_schedule == "cosine" and not callable(lr):
                lr = optax.cosine_decay_schedule(float(lr), int(max_iter), alpha=0.01)
            opt = optax.chain(*clip, optax.adam(lr))

            @jax.jit
            def update(th, s, grad):  # the whole optax update, compiled
                upd, s = opt.update(grad, s, th)
                return jnp.clip(optax.apply_updates(th, upd), lo, hi), s

            th, s = theta0, opt.init(theta0)
            prev, stall = math.inf, 0
            for k in range(int(max_iter)):
                loss, grad, r, J, aux = vg_jit(th)  # compiled once, shared with the Fisher step
                new, s = update(th, s, grad)
                if not record(k, th, loss, grad, aux, r, J):
                    break
                done, stall = converged(k, th, grad, float(loss), prev, stall, 3)
                if done:
                    break
                prev, th = float(loss), new
        else:
            c = (hi + lo) / 2.0
            w = (hi - lo) / 2.0
            finite_box = bool(np.all(np.isfinite(np.asarray(w))))

            def to_theta(u):
                return c + w * jnp.tanh(u / w) if finite_box else u

            def dtheta_du(u):
                return 1.0 / jnp.cosh(u / w) ** 2 if finite_box else jnp.ones_like(u)

            def to_u(th):
                if not finite_box:
                    return th
                return w * jnp.arctanh(jnp.clip((th - c) / w, -1 + 1e-12, 1 - 1e-12))

            def vg_u(u):
                loss, grad, r, J, aux = vg_raw(to_theta(u))
                return loss, dtheta_du(u) * grad, r, J, aux

            loss_u = _loss_for_linesearch(vg_u, mode)
            # initial step 1 at every iteration (the quasi-Newton step; optax's own lbfgs
            # default -- the function's default "keep" degrades L-BFGS to linear convergence)
            ls = optax.scale_by_zoom_linesearch(max_linesearch_steps=int(max_linesearch_steps),
                                                initial_guess_strategy="one")
            opt = optax.chain(*clip, optax.lbfgs(learning_rate=learning_rate, linesearch=ls))

            @jax.jit
            def step(u, s):
                value = optax.tree.get(s, "value")
                grad = optax.tree.get(s, "grad")
                upd, s = opt.update(grad, s, u, value=value, grad=grad, value_fn=loss_u)
                u = optax.apply_updates(u, upd)
                gu = optax.tree.get(s, "grad")
                d = dtheta_du(u)
                return u, s, optax.tree.get(s, "value"), gu, to_theta(u), gu / jnp.where(d > 0, d, 1.0)

            u = to_u(theta0)
            th = to_theta(u)
            loss, g, r, J, aux = vg_jit(th)  # the shared compiled value-and-gradient
            ok = record(0, th, loss, g, aux, r, J)
            s = opt.init(u)
            s = optax.tree.set(s, value=loss, grad=dtheta_du(u) * g)
            # give the initial state the dtypes (and strong types) the step returns, so the
            # compiled step is not traced and compiled a second time at iteration 2
            s_out = jax.eval_shape(step, u, s)[1]
            s = jax.tree_util.tree_map(
                lambda a, o: a if o.weak_type else jnp.asarray(a, dtype=o.dtype), s, s_out)
            prev, stall, k = float(loss), 0, 0
            while ok and k + 1 < int(max_iter):
                k += 1
                u, s, loss, gu, th, g = step(u, s)
                if not record(k, th, loss, g, None):
                    break
                done, stall = converged(k, th, g, float(loss), prev, stall, 1)
                if done:
                    break
                prev = float(loss)
    finally:
        if bar is not None:
            bar.close()
    h = {"iteration": np.asarray(hist["iteration"], np.int64),
         "loss": np.asarray(hist["loss"], float),
         "grad_norm": np.asarray(hist["grad_norm"], float),
         "theta": np.asarray(hist["theta"], float).reshape(len(hist["theta"]), P)}
    th_b, loss_b, k_b, r_b, J_b = state["best"]
    if k_b < 0:  # not one finite evaluation
        return FitTrace(np.asarray(theta0), math.nan, state["status"], state["message"],
                        len(h["loss"]), h)
    return FitTrace(np.asarray(th_b), float(loss_b), state["status"], state["message"],
                    len(h["loss"]), h, r_b, J_b)


# =============================================================================================
# uncertainty and identifiability
# =============================================================================================
def uncertainty(J, theta, names: Sequence[str], *, r=None, n_data: Optional[int] = None,
                threshold: float = 1.0, rcond: float = 1e-12) -> dict:
    """Gauss-Newton / Fisher analysis of the normalised residual Jacobian J (R, P) at theta.

    F = J^T J (Fisher information of theta, in log-multiplier units when the residuals are
    data / sigma). Eigen-directions with lambda < rcond lambda_max or 1/sqrt(lambda) >
    ``threshold`` (log units; 1.0 = a factor e) are *not identified*: they are listed with the
    parameter combination they mix, and every parameter with weight > 0.1 in one of them gets
    no standard deviation (None). The covariance is the pseudo-inverse of F on the identified
    subspace. Returns a dict (JSON-ready).
    """
    J = np.asarray(J, float)
    theta = np.asarray(theta, float)
    F = J.T @ J
    lam, V = np.linalg.eigh(F)
    lam_max = float(max(lam.max(), 0.0)) if lam.size else 0.0
    width = np.where(lam > 0, 1.0 / np.sqrt(np.maximum(lam, 1e-300)), np.inf)
    ident = (lam > rcond * lam_max) & (width <= threshold) if lam_max > 0 else np.zeros_like(lam, bool)
    Vi = V[:, ident]
    cov = (Vi / lam[ident]) @ Vi.T if np.any(ident) else np.zeros_like(F)
    bad_dirs = []
    weak = np.zeros(len(names), bool)
    for k in np.nonzero(~ident)[0]:
        v = V[:, k]
        comp = {n: round(float(x), 4) for n, x in zip(names, v) if abs(x) > 0.1}
        weak |= np.abs(v) > 0.1
        bad_dirs.append({"eigenvalue": float(lam[k]),
                         "std_log": float(width[k]) if np.isfinite(width[k]) else None,
                         "combination": comp})
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = {"params": {}, "fisher": F.tolist(), "eigenvalues": lam.tolist(),
           "eigenvectors": V.tolist(), "covariance": cov.tolist(),
           "eigenvalue_span_decades": (float(np.log10(lam_max / max(lam.min(), 1e-300)))
                                       if lam_max > 0 else None),
           "unidentified": bad_dirs, "threshold": threshold}
    for i, n in enumerate(names):
        m = math.exp(theta[i])
        if weak[i]:
            entry = {"multiplier": m, "log_multiplier": float(theta[i]), "std_log": None,
                     "interval_68": None, "identifiable": False}
        else:
            s = float(std[i])
            entry = {"multiplier": m, "log_multiplier": float(theta[i]), "std_log": s,
                     "interval_68": [m * math.exp(-s), m * math.exp(s)], "identifiable": True}
        out["params"][n] = entry
    if r is not None:
        r = np.asarray(r, float)
        chi2 = float(np.sum(r * r))
        dof = max((n_data if n_data is not None else r.size) - len(names), 1)
        out.update(chi2=chi2, reduced_chi2=chi2 / dof, dof=dof)
    return out


# =============================================================================================
# HDF5 history
# =============================================================================================
class HistoryWriter:
    """Calibration history in HDF5, written as the fit goes (flushed every iteration).

    Layout: /calibration (attrs: jaxspark version, created, scene, param_names JSON, targets
    JSON, optimizer, mode, dt_mode, status, message, config);
    /calibration/history/{iteration, loss, grad_norm, log_multipliers (n, P), multipliers};
    /calibration/data/<k>/{time, value, sigma} (attrs observable, species, transform);
    /calibration/result/{log_multipliers, multipliers, std_log, covariance, fisher,
    eigenvalues, eigenvectors} + attrs (report JSON). A NaN stop leaves the last good
    parameters in result/ with status "nan".
    """

    def __init__(self, path: str | os.PathLike, names: Sequence[str], *, attrs: Optional[dict] = None,
                 data: Sequence[Series] = ()):
        import h5py

        from . import __version__

        self.path = os.fspath(path)
        d = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(d):
            raise ConfigError(f"history: directory {d!r} does not exist")
        self.f = h5py.File(self.path, "w")
        g = self.f.create_group("calibration")
        g.attrs["jaxspark_version"] = __version__
        g.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        g.attrs["param_names"] = json.dumps(list(names))
        g.attrs["status"] = "running"
        for k, v in (attrs or {}).items():
            g.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)
        P = len(names)
        h = g.create_group("history")
        self.ds = {
            "iteration": h.create_dataset("iteration", (0,), maxshape=(None,), dtype="i8"),
            "loss": h.create_dataset("loss", (0,), maxshape=(None,), dtype="f8"),
            "grad_norm": h.create_dataset("grad_norm", (0,), maxshape=(None,), dtype="f8"),
            "log_multipliers": h.create_dataset("log_multipliers", (0, P), maxshape=(None, P),
                                                dtype="f8"),
            "multipliers": h.create_dataset("multipliers", (0, P), maxshape=(None, P), dtype="f8"),
        }
        dg = g.create_group("data")
        for k, s in enumerate(data):
            sg = dg.create_group(str(k))
            sg.create_dataset("time", data=np.asarray(s.time, float))
            sg.create_dataset("value", data=np.asarray(s.value, float))
            sg.create_dataset("sigma", data=np.asarray(s.sigma, float))
            sg.attrs["observable"] = s.observable
            sg.attrs["species"] = s.species or ""
            sg.attrs["transform"] = s.transform
            if s.window is not None:
                sg.attrs["window"] = np.asarray(s.window, float)
        self.f.flush()

    def append(self, k: int, theta, loss: float, grad) -> None:
        n = self.ds["iteration"].shape[0]
        for ds in self.ds.values():
            ds.resize(n + 1, axis=0)
        th = np.asarray(theta, float)
        self.ds["iteration"][n] = k
        self.ds["loss"][n] = loss
        g = np.asarray(grad, float)
        self.ds["grad_norm"][n] = float(np.linalg.norm(g)) if np.all(np.isfinite(g)) else np.nan
        self.ds["log_multipliers"][n] = th
        self.ds["multipliers"][n] = np.exp(th)
        self.f.flush()

    def finish(self, theta, status: str, message: str, report: Optional[dict] = None) -> None:
        g = self.f["calibration"]
        g.attrs["status"] = status
        g.attrs["message"] = message
        r = g.require_group("result")
        th = np.asarray(theta, float)
        for name, val in (("log_multipliers", th), ("multipliers", np.exp(th))):
            if name in r:
                del r[name]
            r.create_dataset(name, data=val)
        if report is not None:
            for key in ("covariance", "fisher", "eigenvalues", "eigenvectors"):
                if key in report:
                    if key in r:
                        del r[key]
                    r.create_dataset(key, data=np.asarray(report[key], float))
            std = [report["params"][n]["std_log"] for n in json.loads(g.attrs["param_names"])]
            if "std_log" in r:
                del r["std_log"]
            r.create_dataset("std_log", data=np.asarray([np.nan if s is None else s for s in std]))
            r.attrs["report"] = json.dumps({k: v for k, v in report.items()
                                            if k not in ("fisher", "eigenvectors", "covariance")})
        self.f.flush()

    def close(self) -> None:
        if self.f:
            self.f.close()
            self.f = None


# =============================================================================================
# the whole fit
# =============================================================================================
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
    """Fit log-multipliers of ``scene``'s params to ``data`` (see the module docstring).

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
    table = _leaf_table(scene, problem.params)
    fitted = _apply_theta(problem.fit, table, problem.params, jnp.asarray(theta))
    mult = {n: math.exp(t) for n, t in zip(problem.names, theta)}
    return CalibrationResult(np.asarray(theta), mult, fitted, report, trace, problem)


# =============================================================================================
# synthetic data (planted truth, examples)
# =============================================================================================
def synthetic_data(scene: Scene, specs: Sequence[Mapping], truth: Mapping[str, Any], *,
                   t_end: Optional[float] = None, dt: Optional[float] = None,
                   dt_mode: str = "auto", noise: float = 0.0, seed: int = 0, params=None,
                   state=None, extra_observables=None) -> list:
    """Series computed by the model at known multipliers plus Gaussian noise.

    specs: dicts with ``observable``, ``time`` (or ``window``) and optional ``species``,
    ``component``, ``transform``; truth: {params address or bare name (or a tuple of them):
    multiplier}; noise: relative 1-sigma noise (value -> value (1 + noise N(0, 1)), sigma =
    noise |value|; absolute floor 1e-300). Uses the same rollout as the fit.
    """
    params = scene.default_params() if params is None else params
    t_end = float(scene.t_end if t_end is None else t_end)
    fit = [FitParam(f"truth{i}", k if isinstance(k, (str, tuple)) else tuple(k),
                    initial=float(v), bounds=(min(float(v), 1.0) * 1e-3, max(float(v), 1.0) * 1e3))
           for i, (k, v) in enumerate(truth.items())]
    dummy = [Series(**{**dict(sp), "value": 1.0 if sp.get("window") is not None
                       else np.ones(_n_times(sp)), "sigma": 1.0, "transform": "linear"})
             for sp in specs]
    prob = build_problem(scene, dummy, fit, t_end=t_end, dt=dt, dt_mode=dt_mode, params=params,
                         state=state, mode="forward", extra_observables=extra_observables)
    theta = jnp.asarray(prob.theta0)
    obs = jax.jit(prob.forward)(theta)
    rng = np.random.default_rng(seed)
    out = []
    for s, sp in zip(prob.data, specs):
        m = np.asarray(_model_series(s, obs, prob.scene, prob.schedule,
                                     None if (s.window is not None or prob.schedule.mode == "adaptive")
                                     else np.searchsorted(prob.schedule.t_stop, s.time)))
        val = m * (1.0 + noise * rng.standard_normal(m.shape))
        sig = np.maximum(noise * np.abs(m), 1e-300) if noise > 0 else np.maximum(1e-6 * np.abs(m), 1e-300)
        win = s.window is not None
        out.append(Series(observable=s.observable, time=sp.get("time") if win else s.time,
                          value=val[0] if win else val, sigma=sig[0] if win else sig,
                          species=s.species, component=s.component,
                          transform=sp.get("transform", "linear"), window=s.window,
                          label=sp.get("label")))
    return out


def _n_times(sp: Mapping) -> int:
    if sp.get("window") is not None:
        return 1
    return len(np.atleast_1d(np.asarray(sp["time"], float)))


# =============================================================================================
# TOML configuration (jaxspark calibrate CONFIG.toml)
# =============================================================================================
CONFIG_KEYS = ("scene", "overrides", "run", "fit", "optimizer", "data", "output", "synthetic")
RUN_KEYS = ("t_end", "dt", "dt_mode", "checkpoint", "gradient_window", "precision")
OPT_KEYS = ("name", "learning_rate", "lr_schedule", "max_iter", "tol", "gtol", "clip_norm", "mode",
            "identifiability_threshold", "progress")
FIT_KEYS = ("targets", "initial", "bounds", "prior", "prior_center")
SERIES_KEYS = ("observable", "time", "value", "sigma", "species", "component", "transform",
               "window", "label", "file")
SYNTH_KEYS = ("truth", "noise", "seed")
OUTPUT_KEYS = ("history", "report")


def _read_series_file(path: str, where: str) -> dict:
    """time, value[, sigma] columns from a CSV (header optional) or .npz file."""
    if not os.path.isfile(path):
        raise ConfigError(f"{where}: data file {path!r} not found")
    if path.endswith(".npz"):
        z = np.load(path)
        return {k: z[k] for k in ("time", "value", "sigma") if k in z}
    try:
        arr = np.genfromtxt(path, delimiter=",", names=True)
        cols = arr.dtype.names
        if cols is None or "time" not in cols or "value" not in cols:
            raise ValueError
        out = {"time": np.asarray(arr["time"], float), "value": np.asarray(arr["value"], float)}
        if "sigma" in cols:
            out["sigma"] = np.asarray(arr["sigma"], float)
        return out
    except ValueError:
        raise ConfigError(f"{where}: {path!r} is not a CSV with a header row naming the columns "
                          "time, value (and optionally sigma)") from None


def load_config(path: str | os.PathLike, *, synthesize: bool = True) -> dict:
    """Parse and validate a calibration TOML file (layout: examples/calibrate_avalanche.toml).

    Returns the keyword arguments of :func:`calibrate` plus ``scene`` (built), ``data`` and,
    if the file has a [synthetic] table, ``truth``. synthesize=False skips running the model
    for synthetic data (``data`` is then None; a quick validity check of a file)."""
    import tomllib

    from . import scenes
    from .validate import check_keys, check_readable_file

    path = check_readable_file("calibrate", path)
    where = os.path.basename(path)
    try:
        with open(path, "rb") as fh:
            cfg = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None
    check_keys(cfg, CONFIG_KEYS, where=where)
    if "scene" not in cfg:
        raise ConfigError(f"{where}: missing key 'scene' (a registered scene name)")
    base = os.path.dirname(os.path.abspath(path))
    run = dict(cfg.get("run", {}))
    check_keys(run, RUN_KEYS, where=f"{where}[run]")
    if run.get("precision", "float64") == "float64":
        jax.config.update("jax_enable_x64", True)
    scene = scenes.get(cfg["scene"], **dict(cfg.get("overrides", {})))
    fit_tab = cfg.get("fit")
    if not isinstance(fit_tab, Mapping) or not fit_tab:
        raise ConfigError(f"{where}: [fit] must list the parameters to fit, e.g. "
                          "ionization = { targets = 'chemistry.ionization', bounds = [0.1, 10] }")
    fit = {}
    for name, spec in fit_tab.items():
        if isinstance(spec, Mapping):
            check_keys(spec, FIT_KEYS, where=f"{where}[fit.{name}]")
            fit[name] = FitParam(name, **dict(spec))
        else:
            fit[name] = spec
    opt = dict(cfg.get("optimizer", {}))
    check_keys(opt, OPT_KEYS, where=f"{where}[optimizer]")
    out = dict(t_end=run.get("t_end"), dt=run.get("dt"), dt_mode=run.get("dt_mode", "auto"),
               checkpoint=run.get("checkpoint", "step"), gradient_window=run.get("gradient_window"),
               optimizer=opt.get("name", "adam"), learning_rate=opt.get("learning_rate"),
               lr_schedule=opt.get("lr_schedule", "constant"),
               max_iter=int(opt.get("max_iter", 200)), tol=float(opt.get("tol", 1e-7)),
               gtol=float(opt.get("gtol", 1e-8)), clip_norm=opt.get("clip_norm"),
               mode=opt.get("mode", "auto"), progress=bool(opt.get("progress", True)),
               identifiability_threshold=float(opt.get("identifiability_threshold", 1.0)))
    data_tab = cfg.get("data", {})
    if not isinstance(data_tab, Mapping) or "series" not in data_tab:
        raise ConfigError(f"{where}: [[data.series]] tables are required (observable, time, "
                          "value, sigma or file)")
    check_keys(data_tab, ("series",), where=f"{where}[data]")
    specs = []
    for i, sp in enumerate(data_tab["series"]):
        check_keys(sp, SERIES_KEYS, where=f"{where}[data.series][{i}]")
        sp = dict(sp)
        if "file" in sp:
            f = sp.pop("file")
            f = f if os.path.isabs(f) else os.path.join(base, f)
            sp.update(_read_series_file(f, f"{where}[data.series][{i}]"))
        if "window" in sp:
            sp["window"] = tuple(sp["window"])
        specs.append(sp)
    synth = cfg.get("synthetic")
    if synth is not None:
        check_keys(synth, SYNTH_KEYS, where=f"{where}[synthetic]")
        if not isinstance(synth.get("truth"), Mapping) or not synth["truth"]:
            raise ConfigError(f"{where}[synthetic]: 'truth' = {{param = multiplier}} is required")
        check_keys(synth["truth"], list(fit), where=f"{where}[synthetic.truth]")
    if synth is not None and not synthesize:
        data = None
        out["truth"] = dict(synth.get("truth", {}))
    elif synth is not None:
        truth = {}
        for name, v in synth["truth"].items():
            spec = fit.get(name)
            tgt = spec.targets if isinstance(spec, FitParam) else (spec if spec is not None else name)
            truth[tuple(tgt) if isinstance(tgt, (list, tuple)) else tgt] = float(v)
        data = synthetic_data(scene, [{k: v for k, v in sp.items() if k not in ("value", "sigma")}
                                      for sp in specs], truth, t_end=out["t_end"], dt=out["dt"],
                              dt_mode=out["dt_mode"], noise=float(synth.get("noise", 0.01)),
                              seed=int(synth.get("seed", 0)))
        out["truth"] = dict(synth["truth"])
    else:
        data = []
        for i, sp in enumerate(specs):
            for k in ("value", "sigma"):
                if k not in sp:
                    raise ConfigError(f"{where}[data.series][{i}]: missing {k!r} (or give file = "
                                      "'x.csv' / a [synthetic] table)")
            data.append(Series(**sp))
    output = dict(cfg.get("output", {}))
    check_keys(output, OUTPUT_KEYS, where=f"{where}[output]")
    hist = output.get("history", os.path.splitext(path)[0] + "_history.h5")
    out["history"] = hist if os.path.isabs(hist) else os.path.join(base, hist)
    rep = output.get("report")
    out["report_path"] = None if rep is None else (rep if os.path.isabs(rep) else os.path.join(base, rep))
    with open(path, encoding="utf-8") as fh:
        out["config_text"] = fh.read()
    out.update(scene=scene, data=data, fit=fit)
    return out


def calibrate_from_config(path: str | os.PathLike) -> dict:
    """Run the calibration a TOML file describes; returns the report dict (JSON-ready).

    The report (fitted multipliers with 68 % intervals or "not identifiable", chi2,
    eigenvalues of J^T J, status, history path, and the planted truth if the data were
    synthetic) is also written as JSON to [output] report if given."""
    cfg = load_config(path)
    truth = cfg.pop("truth", None)
    report_path = cfg.pop("report_path", None)
    scene, data, fit = cfg.pop("scene"), cfg.pop("data"), cfg.pop("fit")
    res = calibrate(scene, data, fit, **cfg)
    rep = {k: v for k, v in res.report.items() if k not in ("fisher", "eigenvectors", "covariance")}
    rep["scene"] = scene.name
    if truth is not None:
        rep["truth"] = truth
    if report_path is not None:
        with open(report_path, "w", encoding="utf-8") as fh:
            json.dump(rep, fh, indent=2, default=float)
    return rep


#: the name the CLI (jaxspark calibrate CONFIG.toml) looks up
calibrate_from_toml = calibrate_from_config
