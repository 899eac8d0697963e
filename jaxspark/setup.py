"""How a run of a scene starts and ends: the :class:`Setup` (not part of the compiled step).

A :class:`jaxspark.scene.Scene` is the compiled part (geometry, species, physics switches,
solver, external field) plus one Setup: the initial-condition builder ``initial(scene, key) ->
State``, the PRNG ``seed`` of :meth:`Scene.initial_state`, the default run length ``t_end``
[s], an optional analytic ``reference(scene, t) -> dict`` and the ``stop`` criteria (objects of
:mod:`jaxspark.stop`). Scenes that differ only in their Setup share one compiled step and
chunk (the caches key on :meth:`Scene.without_setup`). All fields are hashable (a frozen
dataclass with ``__call__`` is the house style for the callables).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

from ._checks import err as _err

__all__ = ["Setup", "REFERENCE_QUANTITIES"]

#: what a plot reference line marks: a distance [m] or a field strength [V/m]
REFERENCE_QUANTITIES = ("distance", "field")


@dataclass(frozen=True)
class Setup:
    """initial: hashable callable (scene, key) -> State (None only in a scene's compiled part);
    seed: PRNG seed of the initial state; t_end: default run length [s], > 0; reference:
    optional hashable callable (scene, t) -> dict of analytic values; stop: tuple of stop
    criteria (hashable objects with ``make() -> stop(state, observables) -> reason | None``)."""

    initial: Optional[Callable] = None
    seed: int = 0
    t_end: float = 1e-9
    reference: Optional[Callable] = None
    stop: tuple = ()
    #: the observables that tell the scene's story, in the order observables.png shows them:
    #: (observable name, panel title) pairs (units come from the file)
    plot_observables: tuple = ()
    #: reference lines of the profile figure (Fig. 4): (quantity, value, label) triples with
    #: quantity "distance" [m] (a vertical line on every panel) or "field" [V/m] (a horizontal
    #: line on the field panel), e.g. the tip radius and the breakdown field
    plot_references: tuple = ()

    def __post_init__(self):
        t = float(self.t_end)
        if not (t > 0.0) or math.isnan(t):
            raise _err("Scene.t_end", self.t_end, "a number > 0")
        if self.initial is not None and not callable(self.initial):
            raise _err("Scene.initial", self.initial, "a callable (scene, key) -> State")
        if self.reference is not None and not callable(self.reference):
            raise _err("Scene.reference", self.reference, "a callable (scene, t) -> dict")
        try:
            hash(self.initial)
            hash(self.reference)
        except TypeError as exc:
            raise _err("Scene.initial/reference", self.initial,
                       f"hashable callables (e.g. frozen dataclasses): {exc}") from None
        stop = tuple(self.stop)
        for c in stop:
            if not callable(getattr(c, "make", None)):
                raise _err("Scene.stop", c, "stop criteria with make() (see jaxspark.stop)")
            try:
                hash(c)
            except TypeError as exc:
                raise _err("Scene.stop", c, f"hashable stop criteria: {exc}") from None
        object.__setattr__(self, "stop", stop)
        po = tuple(tuple(p) for p in self.plot_observables)
        if any(len(p) != 2 or not all(isinstance(x, str) for x in p) for p in po):
            raise _err("Scene.plot_observables", self.plot_observables,
                       "(observable name, title) pairs of strings")
        object.__setattr__(self, "plot_observables", po)
        refs = tuple(tuple(p) for p in self.plot_references)
        for p in refs:
            ok = (len(p) == 3 and p[0] in REFERENCE_QUANTITIES and isinstance(p[2], str)
                  and isinstance(p[1], (int, float)) and math.isfinite(float(p[1])))
            if not ok:
                raise _err("Scene.plot_references", self.plot_references,
                           "(quantity, value, label) triples with quantity 'distance' [m] or "
                           "'field' [V/m] and a finite value")
        object.__setattr__(self, "plot_references",
                           tuple((q, float(v), lab) for q, v, lab in refs))

    def make_stop(self) -> Optional[Callable]:
        """A fresh stop callable for one run from ``stop`` (:func:`jaxspark.stop.any_of`);
        None when the setup has no stop criteria (the run ends at t_end / n_steps)."""
        from .stop import any_of

        return any_of(self.stop)
