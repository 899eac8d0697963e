"""Registry of named scenes: ``get(name, **overrides) -> Scene``, ``names()``, ``defaults(name)``.

A scene module registers a *builder*: a function with keyword-only defaults that returns a
:class:`jaxspark.scene.Scene`. Its keyword names are the scene's overrides (what
``jaxspark run NAME --set key=value`` and a TOML ``[overrides]`` table may set)::

    from jaxspark.scenes import register

    @register("my-scene")
    def my_scene(*, n: int = 1000, seed: int = 0, field: float = 5e6) -> Scene:
        "One-line summary shown by ``jaxspark scenes``."
        return Scene(...)

    jaxspark.scenes.get("my-scene", n=200)    # -> Scene
    jaxspark.scenes.names()                   # sorted names
    jaxspark.scenes.defaults("my-scene")      # {"n": 1000, "seed": 0, "field": 5e6}
    jaxspark.scenes.describe("my-scene")      # the builder's docstring summary

Unknown names and unknown override keys raise ``jaxspark.validate.ConfigError`` (a ValueError)
naming the nearest match. Built-in scene modules are imported on first use of the registry
(an error while importing one propagates).
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Callable, Dict

__all__ = ["register", "get", "names", "defaults", "describe", "BUILTIN_MODULES"]

_REGISTRY: Dict[str, Callable[..., Any]] = {}
#: modules imported on first use of the registry; each registers its scenes on import
BUILTIN_MODULES = ("jaxspark.scenes.validation", "jaxspark.scenes.leader_tip",
                   "jaxspark.scenes.planar_front", "jaxspark.scenes.streamer_benchmark")
_loaded = False


def register(name: str, builder: Callable[..., Any] | None = None):
    """Register ``builder(**overrides) -> Scene`` under ``name`` (usable as a decorator).

    Every parameter of the builder must have a default (those defaults are the overrides).
    Re-registering a name replaces it (module reloads in notebooks).
    """

    def deco(fn):
        if not isinstance(name, str) or not name:
            raise ValueError(f"scene name: got {name!r}; expected a non-empty string")
        sig = inspect.signature(fn)
        for p in sig.parameters.values():
            if p.default is inspect.Parameter.empty or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                raise ValueError(f"scene {name!r}: builder parameter {p.name!r} needs a default "
                                 "value (overrides are keyword arguments with defaults)")
        _REGISTRY[name] = fn
        return fn

    return deco if builder is None else deco(builder)


def _load() -> None:
    global _loaded
    if _loaded:
        return
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)
    _loaded = True


def names() -> list:
    """Sorted names of the registered scenes."""
    _load()
    return sorted(_REGISTRY)


def _builder(name: str):
    _load()
    if name not in _REGISTRY:
        from ..validate import ConfigError, suggest

        raise ConfigError(f"scene: unknown name {name!r}{suggest(name, _REGISTRY)} "
                          f"(known: {', '.join(sorted(_REGISTRY))})")
    return _REGISTRY[name]


def defaults(name: str) -> dict:
    """The scene's override keys and their default values."""
    sig = inspect.signature(_builder(name))
    return {k: p.default for k, p in sig.parameters.items()}


def describe(name: str) -> str:
    """First line of the scene builder's docstring."""
    doc = inspect.getdoc(_builder(name)) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def get(name: str, **overrides):
    """The Scene registered as ``name``, built with ``overrides`` (keyword arguments).

    Unknown override keys or wrongly typed values raise ConfigError naming the key.
    """
    from ..validate import check_overrides

    fn = _builder(name)
    checked = check_overrides(overrides, defaults(name), where=f"scene {name!r} overrides")
    return fn(**checked)
