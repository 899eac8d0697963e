"""Synthetic data: Series computed by the calibration model at planted multipliers plus
relative Gaussian noise (value (1 + noise N(0, 1)), sigma = noise |value|).
"""

from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..scene import Scene
from .data import Series
from .params import FitParam
from .problem import build_problem, model_series

__all__ = ["synthetic_data"]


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
        m = np.asarray(model_series(s, obs, prob.scene, prob.schedule,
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
