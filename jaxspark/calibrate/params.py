"""Parameter addresses and the fitted parameters.

An address names one scalar entry of a params pytree: nested dict keys joined by dots,
species-indexed arrays by species name ("log_mobility.e"), other arrays by position
("key[3]"). A :class:`FitParam` is one log-multiplier theta added to every params leaf it
targets (params are log-multipliers already: multiplier = exp(theta)); several targets tie
them to one theta. Bounds and the prior centre are multipliers (> 0); the prior width is in
log units.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import jax.numpy as jnp
import numpy as np

from ..scene import Scene
from ..validate import ConfigError, suggest
from ._common import err

__all__ = ["param_names", "resolve_param", "get_param", "set_param", "leaf_table", "set_path",
           "get_path", "FitParam", "parse_fit"]


def leaf_table(scene: Scene, params) -> dict:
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
    return sorted(leaf_table(scene, params))


def resolve_param(scene: Scene, name: str, params=None) -> str:
    """The canonical address of ``name``: an address itself, a species array entry written
    "log_mobility[0]", or a bare last component ("ionization") when unambiguous. ConfigError
    naming the nearest address otherwise."""
    params = scene.default_params() if params is None else params
    table = leaf_table(scene, params)
    if not isinstance(name, str) or not name:
        raise err("fit parameter target", name, "a parameter address such as "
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
    path, i = leaf_table(scene, params)[resolve_param(scene, name, params)]
    node = params
    for k in path:
        node = node[k]
    return node if i is None else node[i]


def set_param(scene: Scene, params, name: str, value):
    """A copy of ``params`` with one entry replaced (functional; jit-able in ``value``)."""
    path, i = leaf_table(scene, params)[resolve_param(scene, name, params)]
    return set_path(params, path, i, value)


def set_path(node, path, i, value):
    if not path:
        if i is None:
            return jnp.asarray(value, jnp.result_type(float))
        return jnp.asarray(node).at[i].set(value)
    out = dict(node)
    out[path[0]] = set_path(node[path[0]], path[1:], i, value)
    return out


def get_path(node, path, i):
    for k in path:
        node = node[k]
    return node if i is None else node[i]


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
            raise err("FitParam.name", self.name, "a non-empty string")
        t = self.targets if self.targets is not None else self.name
        t = (t,) if isinstance(t, str) else tuple(t)
        if not t or not all(isinstance(x, str) for x in t):
            raise err(f"fit parameter {self.name!r} targets", self.targets,
                       "a parameter address or a list of them")
        object.__setattr__(self, "targets", t)
        b = tuple(self.bounds)
        if len(b) != 2:
            raise err(f"fit parameter {self.name!r} bounds", self.bounds, "(lo, hi) multipliers")
        lo, hi = (float(x) for x in b)
        if not (lo > 0.0 and math.isfinite(lo)) or not (hi > 0.0 and math.isfinite(hi)):
            raise ConfigError(f"fit parameter {self.name!r} bounds: got {self.bounds!r}; a log "
                              "parameter needs positive, finite multiplier bounds 0 < lo < hi "
                              "(e.g. [0.1, 10])")
        if not hi > lo:
            raise err(f"fit parameter {self.name!r} bounds", self.bounds, "lo < hi")
        object.__setattr__(self, "bounds", (lo, hi))
        x0 = float(self.initial)
        if not (lo <= x0 <= hi):
            raise err(f"fit parameter {self.name!r} initial", self.initial,
                       f"a multiplier inside the bounds [{lo:g}, {hi:g}]")
        object.__setattr__(self, "initial", x0)
        if self.prior is not None:
            p = float(self.prior)
            if not (p > 0 and math.isfinite(p)):
                raise err(f"fit parameter {self.name!r} prior", self.prior,
                           "a positive width in log units")
            object.__setattr__(self, "prior", p)
        if not float(self.prior_center) > 0:
            raise err(f"fit parameter {self.name!r} prior_center", self.prior_center,
                       "a multiplier > 0")


def parse_fit(scene: Scene, fit, params) -> tuple:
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
                raise err(f"fit parameter {name!r}", spec, "an address, a list of addresses "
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
                raise err("fit", spec, "FitParam entries, addresses or tables")
    if not items:
        raise err("fit", fit, "at least one parameter to fit")
    names = [p.name for p in items]
    if len(set(names)) != len(names):
        raise err("fit", names, "unique parameter names")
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
