"""Electric field of the model particles: softened Coulomb sums in 3d, 2d (lines) and axisym (rings).

Public entry points (SI): ``electric_field``, ``electric_potential`` (at the particles, from all
the others), ``field_at``, ``potential_at`` (at arbitrary targets). Pair formulas live in
``jaxspark.field.pair`` (points, lines) and ``jaxspark.field.axisym`` (rings, elliptic
integrals); external fields in ``jaxspark.field.external``; the blocked all-pairs engine in
``jaxspark.field.direct``; the tree (``method="tree"``) in ``jaxspark.field.tree``.
"""

from __future__ import annotations

from . import axisym, external, pair  # noqa: F401
from .axisym import ellipe, ellipk, ellipke, ring_field, ring_potential  # noqa: F401
from .._checks import concrete
from . import direct as _direct
from . import mesh as _mesh_mod
from .boundary import Boundary  # noqa: F401
from .direct import direct_sum  # noqa: F401
from .external import PointCharge, UniformField, point_charge, uniform_field  # noqa: F401
from .mesh import helmholtz_solve, poisson_solve  # noqa: F401
from .photoionisation import photoionisation_source  # noqa: F401
from .pair import PairModel, coulomb_constant, pair_field, pair_potential, resolve_pair_model  # noqa: F401

__all__ = [
    "electric_field",
    "electric_potential",
    "field_at",
    "potential_at",
    "direct_sum",
    "Boundary",
    "helmholtz_solve",
    "poisson_solve",
    "photoionisation_source",
    "uniform_field",
    "point_charge",
    "UniformField",
    "PointCharge",
    "PairModel",
    "resolve_pair_model",
    "coulomb_constant",
    "pair_field",
    "pair_potential",
    "ellipke",
    "ellipk",
    "ellipe",
    "ring_field",
    "ring_potential",
]


# ------------------------------------------------------------------------------------------------
# dispatch: free-space methods (jaxspark.field.direct, .tree) or the bounded mesh (.mesh)
# ------------------------------------------------------------------------------------------------
def _use_mesh(method, boundary) -> bool:
    if method is None:
        return boundary is not None
    if method == "mesh":
        if boundary is None:
            raise ValueError("boundary: method='mesh' needs a jaxspark.field.Boundary (the box and its sides)")
        return True
    if boundary is not None:
        if method == "auto":
            return True
        raise ValueError(
            f"boundary: only method='mesh' (or 'auto') imposes a Boundary; method={method!r} is free space"
        )
    return False


def _mesh_kwargs(geometry, softening, kernel, h, mask, mesh_, h_max, boundary):
    if geometry is not None and geometry != boundary.geometry:
        raise ValueError(f"geometry: {geometry!r} differs from the Boundary's geometry {boundary.geometry!r}")
    if mesh_ is None:
        raise ValueError("mesh: method='mesh' needs mesh=(n0, n1) (cells along r / x, intervals along z / y)")
    sv = concrete(softening)
    if sv is None or float(sv) != 0.0:
        raise ValueError(f"softening: method='mesh' smooths with kernel= and h=, softening must be 0; got {softening!r}")
    return dict(boundary=boundary, mesh=mesh_, kernel=kernel, h=h, h_max=h_max, mask=mask)


def electric_field(positions, charges, *, geometry=None, softening=0.0, kernel=None, h=None, method=None,
                   theta=0.5, mask=None, boundary=None, mesh=None, h_max=None, neighbors=None):
    """Electric field at each particle, E (N, d) [V/m].

    Free space (``method`` "direct" (default without a boundary) | "tree" | "auto", geometry
    default "3d"): see
    ``jaxspark.field.direct.electric_field`` (arguments and forms unchanged).
    Bounded (``method="mesh"``, the default with a ``boundary``, or "auto" with one): particle-mesh field in the
    Boundary's box with its electrodes, mesh=(n0, n1), kernel (compact SPH kernel) and h; see
    ``jaxspark.field.mesh.electric_field``.
    """
    if _use_mesh(method, boundary):
        return _mesh_mod.electric_field(positions, charges, **_mesh_kwargs(geometry, softening, kernel, h, mask, mesh,
                                                                      h_max, boundary))
    return _direct.electric_field(positions, charges, geometry=geometry or "3d", softening=softening, kernel=kernel,
                                  h=h, method=method or "direct", theta=theta, mask=mask, neighbors=neighbors)


def electric_potential(positions, charges, *, geometry=None, softening=0.0, kernel=None, h=None, method=None,
                       theta=0.5, mask=None, boundary=None, mesh=None, h_max=None):
    """Potential at each particle (N,) [V]; dispatch as ``electric_field`` (free space:
    ``jaxspark.field.direct.electric_potential``; bounded: ``jaxspark.field.mesh.electric_potential``)."""
    if _use_mesh(method, boundary):
        return _mesh_mod.electric_potential(positions, charges, **_mesh_kwargs(geometry, softening, kernel, h, mask, mesh,
                                                                          h_max, boundary))
    return _direct.electric_potential(positions, charges, geometry=geometry or "3d", softening=softening,
                                      kernel=kernel, h=h, method=method or "direct", theta=theta, mask=mask)


def field_at(targets, positions, charges, *, geometry=None, softening=0.0, kernel=None, h=None, mask=None,
             target_h=None, method=None, boundary=None, mesh=None, h_max=None):
    """Field (M, d) [V/m] at target points; free space: ``jaxspark.field.direct.field_at``;
    with a ``boundary`` (or method="mesh"): ``jaxspark.field.mesh.field_at``."""
    if _use_mesh(method, boundary):
        return _mesh_mod.field_at(targets, positions, charges, target_h=target_h,
                             **_mesh_kwargs(geometry, softening, kernel, h, mask, mesh, h_max, boundary))
    if method not in (None, "direct", "auto"):
        raise ValueError(f"method: field_at supports 'direct' or 'mesh', got {method!r}")
    return _direct.field_at(targets, positions, charges, geometry=geometry or "3d", softening=softening,
                            kernel=kernel, h=h, mask=mask, target_h=target_h)


def potential_at(targets, positions, charges, *, geometry=None, softening=0.0, kernel=None, h=None, mask=None,
                 target_h=None, method=None, boundary=None, mesh=None, h_max=None):
    """Potential (M,) [V] at target points; dispatch as ``field_at``."""
    if _use_mesh(method, boundary):
        return _mesh_mod.potential_at(targets, positions, charges, target_h=target_h,
                                 **_mesh_kwargs(geometry, softening, kernel, h, mask, mesh, h_max, boundary))
    if method not in (None, "direct", "auto"):
        raise ValueError(f"method: potential_at supports 'direct' or 'mesh', got {method!r}")
    return _direct.potential_at(targets, positions, charges, geometry=geometry or "3d", softening=softening,
                                kernel=kernel, h=h, mask=mask, target_h=target_h)
