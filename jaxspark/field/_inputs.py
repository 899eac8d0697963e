"""Argument checks shared by the field entry points (``jaxspark.field.direct`` and
``jaxspark.field.tree``): a ValueError naming the argument; values are checked only when
concrete, so jit / vmap / grad with tracers still work (shapes are always checked)."""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import concrete
from ..geometry import check_geometry, spatial_dim
from .pair import KERNEL_CHOICES, PairModel

__all__ = ["METHODS", "shape", "check_points", "check_common", "check_targets",
           "softening_lengths", "masked"]

#: the ``method`` values of jaxspark.field.electric_field / electric_potential
METHODS = ("direct", "tree", "auto")


def shape(x) -> tuple:
    return tuple(jnp.shape(x))


def check_points(name: str, x, geometry: str) -> int:
    """Check ``x`` is (N, d) finite coordinates for ``geometry`` (r >= 0 in axisym); returns N."""
    d = spatial_dim(geometry)
    shp = shape(x)
    if len(shp) != 2 or shp[1] != d:
        coords = {"3d": "(x, y, z)", "2d": "(x, y)", "axisym": "(r, z)", "1d": "(x,)"}[geometry]
        raise ValueError(f"{name}: expected shape (N, {d}) of {coords} for geometry {geometry!r}, got shape {shp}")
    v = concrete(x)
    if v is not None:
        if not np.all(np.isfinite(v)):
            bad = int(np.argwhere(~np.isfinite(v))[0][0])
            raise ValueError(f"{name}: expected finite coordinates, got {v[bad].tolist()} at row {bad}")
        if geometry == "axisym" and np.any(v[:, 0] < 0):
            bad = int(np.argmax(v[:, 0] < 0))
            raise ValueError(f"{name}: axisym radius r must be >= 0, got r = {v[bad, 0]!r} at row {bad}")
    return shp[0]


def check_common(positions, charges, geometry, softening, kernel, h, mask, method, theta) -> int:
    """Check the arguments of electric_field / electric_potential; returns N."""
    check_geometry(geometry)
    n = check_points("positions", positions, geometry)
    if shape(charges) != (n,):
        raise ValueError(f"charges: expected shape ({n},) (one per position), got shape {shape(charges)}")
    cv = concrete(charges)
    if cv is not None and not np.all(np.isfinite(cv)):
        raise ValueError(f"charges: expected finite values, got {cv[~np.isfinite(cv)][:3].tolist()}")
    if method not in METHODS:
        raise ValueError(f"method: unknown value {method!r}; expected one of {list(METHODS)}")
    if shape(softening) != ():
        raise ValueError(f"softening: expected a scalar length in m, got shape {shape(softening)}")
    sv = concrete(softening)
    if sv is not None and not (np.isfinite(sv) and sv >= 0):
        raise ValueError(f"softening: expected a finite length >= 0 m, got {float(sv)!r}")
    if geometry == "axisym" and kernel is None and (sv is None or float(sv) != 0.0):
        raise ValueError(
            f"softening: the paper's alpha form has no ring form in geometry 'axisym' (got "
            f"softening={softening!r}); use kernel='plummer' with h=alpha (the exact ring of "
            f"Plummer points) or an SPH kernel (the ring of kernel-softened points)")
    if kernel is not None and (not isinstance(kernel, str) or kernel not in KERNEL_CHOICES):
        raise ValueError(f"kernel: unknown value {kernel!r}; expected None or one of {list(KERNEL_CHOICES)}")
    if kernel is not None:
        if sv is None or float(sv) != 0.0:
            raise ValueError(
                f"softening: must be 0 when kernel={kernel!r} is given (the kernel sets the softening "
                f"through h), got {softening!r}"
            )
        if h is None:
            raise ValueError(f"h: a smoothing length (scalar or ({n},)) is required with kernel={kernel!r}")
        if shape(h) not in ((), (n,)):
            raise ValueError(f"h: expected a scalar or shape ({n},), got shape {shape(h)}")
        hv = concrete(h)
        if hv is not None and not (np.all(np.isfinite(hv)) and np.all(hv > 0)):
            bad = hv[~(np.isfinite(hv) & (hv > 0))] if hv.ndim else hv
            raise ValueError(f"h: expected finite smoothing lengths > 0 m, got {np.ravel(bad)[:3].tolist()}")
    if mask is not None:
        if shape(mask) != (n,):
            raise ValueError(f"mask: expected shape ({n},) of bool, got shape {shape(mask)}")
        if jnp.result_type(mask) != jnp.bool_:
            raise ValueError(f"mask: expected dtype bool, got {jnp.result_type(mask)}")
    tv = concrete(theta)
    if tv is not None and not (np.ndim(tv) == 0 and np.isfinite(tv) and tv > 0):
        raise ValueError(f"theta: expected a scalar opening angle > 0, got {theta!r}")
    return n


def softening_lengths(model: PairModel, softening, h):
    """(scalar length, per-particle h or None) for the pair model."""
    if model.form == "coulomb":
        return 0.0, None
    if model.form == "alpha":
        return softening, None
    if shape(h) == ():
        return h, None
    return 0.0, h


def masked(charges, mask):
    """Charges with the dead particles (mask False) set to 0."""
    charges = jnp.asarray(charges)
    return charges if mask is None else jnp.where(mask, charges, jnp.zeros_like(charges))


def check_targets(targets, positions, geometry, target_h, h) -> int:
    """Check the targets of field_at / potential_at (and target_h); returns M."""
    check_geometry(geometry)
    m = check_points("targets", targets, geometry)
    if target_h is not None:
        if h is None or shape(h) == ():
            raise ValueError("target_h: only meaningful with a per-particle h of shape (N,)")
        if shape(target_h) != (m,):
            raise ValueError(f"target_h: expected shape ({m},), got shape {shape(target_h)}")
    return m
