"""Input checks shared by the package's modules (internal; not public API).

- :func:`err`: the house ValueError ``"{name}: got {value!r}; expected {expected}"``.
- :func:`concrete`: a value as numpy when it is concrete, None under tracing (so the checks
  that look at values run eagerly and are skipped inside jit / vmap / grad).
- :func:`check_positions`: positions of shape (N, d) for a geometry, optionally finite and
  (axisym) with r >= 0.
- :func:`did_you_mean`: ``" (did you mean 'x'?)"`` for the nearest name, or ``""``.
"""

from __future__ import annotations

from typing import Any, Iterable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .geometry import check_geometry, spatial_dim

__all__ = ["err", "concrete", "check_positions", "did_you_mean"]


def err(name: str, value: Any, expected: str) -> ValueError:
    """ValueError("{name}: got {value!r}; expected {expected}")."""
    return ValueError(f"{name}: got {value!r}; expected {expected}")


def concrete(x) -> Optional[np.ndarray]:
    """``x`` as numpy if it is a concrete value, None under tracing (or for another abstract
    value)."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # pragma: no cover - other abstract values
        return None


def check_positions(positions, geometry: str, *, values: bool = True):
    """``positions`` as a jnp array after checking its shape (N, d) for ``geometry``.

    values: also check, when concrete, that the coordinates are finite and (axisym) that
    r >= 0. ValueError naming what is wrong otherwise.
    """
    check_geometry(geometry)
    d = spatial_dim(geometry)
    if jnp.ndim(positions) != 2 or jnp.shape(positions)[1] != d:
        raise ValueError(f"positions: expected shape (N, {d}) for geometry {geometry!r}, "
                         f"got {jnp.shape(positions)}")
    v = concrete(positions) if values else None
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError("positions: expected finite coordinates, got NaN or inf")
    if v is not None and geometry == "axisym" and np.any(v[:, 0] < 0):
        raise ValueError(f"positions: axisym radius r must be >= 0, got min r = {v[:, 0].min()!r}")
    return jnp.asarray(positions)


def did_you_mean(name: str, candidates: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the candidate nearest ``name``
    (:func:`jaxspark.validate.nearest`), or ``""`` when none is close."""
    from .validate import nearest

    hit = nearest(name, candidates)
    return f" (did you mean {hit!r}?)" if hit is not None else ""
