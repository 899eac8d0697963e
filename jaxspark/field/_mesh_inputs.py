"""Input checks shared by the two mesh solvers (internal): ``jaxspark.field.mesh`` (axisym /
2-D planes) and ``jaxspark.field.mesh_box`` (Cartesian boxes).

- :func:`check_particles`: shapes of positions (N, dim), charges (N,), h (scalar or (N,)) and
  mask (N,), and the kernel among the compact ones.
- :func:`smoothing_bound`: the largest h [m] that sizes the static stencil (from a concrete h,
  checked finite > 0 and against the mesh spacing, or from ``h_max`` when h is traced).
- :func:`check_stencil`: the stencil (points per coordinate) smaller than the mesh.
- :func:`check_targets`: targets (M, dim) inside the box, target_h and its bound.
- :func:`masked`: charges with the masked (dead) particles' set to 0.

ValueError naming the argument otherwise; the checks that look at values run only on concrete
values (under jit / vmap / grad they are skipped, see ``jaxspark._checks.concrete``).
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax.numpy as jnp
import numpy as np

from .._checks import concrete

__all__ = ["check_particles", "smoothing_bound", "check_stencil", "check_targets", "masked"]


def check_particles(positions, charges, kernel, h, mask, *, dim: int, geometry: str,
                    kernels: Sequence[str], name: str = "positions") -> int:
    """The particle count N after checking the shapes of positions (N, ``dim``), charges (N,),
    h (scalar or (N,), required) and mask (N,) (or None), and ``kernel`` in ``kernels``."""
    shp = tuple(jnp.shape(positions))
    if len(shp) != 2 or shp[1] != dim:
        raise ValueError(f"{name}: expected shape (N, {dim}) for geometry {geometry!r}, got {shp}")
    n = shp[0]
    if tuple(jnp.shape(charges)) != (n,):
        raise ValueError(f"charges: expected shape ({n},), got {tuple(jnp.shape(charges))}")
    if kernel not in kernels:
        raise ValueError(
            f"kernel: method='mesh' deposits with a compact SPH kernel; expected one of {list(kernels)}, got {kernel!r}"
        )
    if h is None:
        raise ValueError("h: method='mesh' needs the smoothing length h (scalar or (N,)) in m")
    if jnp.shape(h) not in ((), (n,)):
        raise ValueError(f"h: expected a scalar or shape ({n},), got shape {jnp.shape(h)}")
    if mask is not None and tuple(jnp.shape(mask)) != (n,):
        raise ValueError(f"mask: expected shape ({n},) of bool, got {tuple(jnp.shape(mask))}")
    return n


def smoothing_bound(boundary, mesh, h, h_max: Optional[float]):
    """(h as numpy or None when traced, the static bound on h [m]): a concrete h must be finite
    and > 0, resolved by the mesh (``boundary.check_mesh(mesh, h_min=min h)``) and <= h_max
    when given; a traced h needs ``h_max``."""
    hv = concrete(h)
    if hv is not None:
        if not (np.all(np.isfinite(hv)) and np.all(hv > 0)):
            raise ValueError(f"h: expected finite smoothing lengths > 0 m, got {np.ravel(hv)[:3].tolist()}")
        boundary.check_mesh(mesh, h_min=float(np.min(hv)))
        hmax = float(np.max(hv))
        if h_max is not None and hmax > float(h_max) * (1 + 1e-12):
            raise ValueError(f"h_max: {h_max!r} m is below the largest h = {hmax!r} m")
        return hv, (hmax if h_max is None else float(h_max))
    if h_max is None:
        raise ValueError(
            "h_max: h is traced (under jit / grad), so the static stencil size cannot be read from it; "
            "pass h_max= (a float >= every h, m)"
        )
    return None, float(h_max)


def check_stencil(widths, mesh, coords) -> None:
    """Every stencil width (points along a coordinate) below that coordinate's mesh count."""
    for w, nn, c in zip(widths, mesh, coords):
        if w >= nn:
            raise ValueError(f"mesh: the kernel stencil ({w} points along {c}) must be smaller than the mesh ({nn})")


def check_targets(targets, dtype, dim: int, boundary, mesh, target_h, h_max: Optional[float]):
    """(targets as a ``dtype`` array (M, ``dim``) inside the box, target_h as numpy or None,
    the static bound on target_h [m] or None without target_h)."""
    t = jnp.asarray(targets, dtype)
    if t.ndim != 2 or t.shape[1] != dim:
        raise ValueError(f"targets: expected shape (M, {dim}), got {tuple(t.shape)}")
    boundary.check_contains(targets, "targets")
    if target_h is None:
        return t, None, None
    if jnp.shape(target_h) not in ((), (t.shape[0],)):
        raise ValueError(f"target_h: expected a scalar or shape ({t.shape[0]},), got {jnp.shape(target_h)}")
    tv = concrete(target_h)
    if tv is not None:
        boundary.check_mesh(mesh, h_min=float(np.min(tv)))
        return t, tv, float(np.max(tv))
    if h_max is not None:
        return t, None, float(h_max)
    raise ValueError("h_max: target_h is traced; pass h_max= (a float >= every target_h, m)")


def masked(charges, mask):
    """``charges`` as an array, 0 where ``mask`` is False (unchanged without a mask)."""
    charges = jnp.asarray(charges)
    return charges if mask is None else jnp.where(mask, charges, jnp.zeros_like(charges))


def check_source(source, shape: tuple, layout_words: str):
    """The source as a float array of the mesh shape (``layout_words`` says what the shape
    counts, for the error)."""
    src = jnp.asarray(source)
    src = src.astype(jnp.result_type(src, float))
    if tuple(src.shape) != shape:
        raise ValueError(f"source: expected the mesh shape {shape} ({layout_words}), got {tuple(src.shape)}")
    return src


def check_screening(lam):
    """lam's concrete value (None where traced) after checking a concrete one is a scalar >= 0."""
    lv = concrete(lam)
    if lv is not None and not (np.ndim(lv) == 0 and np.isfinite(lv) and lv >= 0):
        raise ValueError(f"lam: expected a scalar screening constant >= 0 1/m, got {lam!r}")
    return lv
