"""Observed data: a :class:`Series` is one time series (or one time average over a window)
of a model observable (:data:`~jaxspark.calibrate.schedule.OBSERVABLES` or an extra
observable), with its 1-sigma uncertainty, in SI units; :func:`parse_data` validates a list
of them against a scene and the run length (ConfigError naming the series otherwise).
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Optional

import numpy as np

from ..scene import Scene
from ..validate import ConfigError, suggest
from ._common import err
from .schedule import OBSERVABLES

__all__ = ["SPECIES_OBSERVABLES", "TRANSFORMS", "Series", "check_series", "parse_data"]

#: per-species observables (a Series selects one column with ``species=``)
SPECIES_OBSERVABLES = ("counts", "charge", "outflow_charge", "chemistry_counts")
TRANSFORMS = ("linear", "log")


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


def check_series(scene: Scene, s: Series, i: int, t_end: float, extra: Mapping) -> Series:
    where = f"data[{i}] ({s.label or s.observable})"
    if not isinstance(s, Series):
        raise err(f"data[{i}]", s, "a jaxspark.calibrate.Series")
    known = list(OBSERVABLES) + list(extra)
    if s.observable not in known:
        raise ConfigError(f"{where}: unknown observable {s.observable!r}"
                          f"{suggest(s.observable, known)} (known: {', '.join(known)})")
    if s.transform not in TRANSFORMS:
        raise err(f"{where} transform", s.transform, f"one of {TRANSFORMS}")
    species = s.species
    if species is not None:
        if s.observable not in SPECIES_OBSERVABLES:
            raise err(f"{where} species", species,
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
            raise err(f"{where} time", time.shape, "a 1-D array of observation times (s)")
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
        raise err(f"{where} component", s.component, "an index >= 0")
    return s._replace(time=time, value=value, sigma=sigma, window=w)


def parse_data(scene: Scene, data, t_end: float, extra: Mapping) -> tuple:
    if isinstance(data, Series):
        data = [data]
    items = []
    for i, d in enumerate(data or ()):
        if isinstance(d, Mapping):
            try:
                d = Series(**dict(d))
            except TypeError as exc:
                raise ConfigError(f"data[{i}]: {exc}") from None
        items.append(check_series(scene, d, i, t_end, extra))
    if not items:
        raise err("data", data, "at least one Series")
    return tuple(items)
