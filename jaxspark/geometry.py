"""Geometries a scene can live in, and their validation.

- ``"3d"``: positions (N, 3) m; a particle is a point.
- ``"2d"``: planar, positions (N, 2) m; a particle is an infinite line (charges per metre).
- ``"axisym"``: positions (N, 2) = (r, z) m with r >= 0; a particle is a ring about the z axis.
- ``"1d"``: slab, positions (N, 1) m; a particle is an infinite sheet (charges per m^2).
"""

from __future__ import annotations

GEOMETRIES: dict[str, int] = {"3d": 3, "2d": 2, "axisym": 2, "1d": 1}


def spatial_dim(geometry: str) -> int:
    """Number of coordinates a position has in ``geometry``."""
    check_geometry(geometry)
    return GEOMETRIES[geometry]


def kernel_dim(geometry: str) -> int:
    """Dimension of the SPH kernel: 3 for "3d" and "axisym" (rings are 3-D volumes), 2 for "2d",
    1 for "1d".

    In axisymmetry the particle density is a 3-D density; the (r, z) sums are weighted by the
    ring volume (see ``jaxspark.sph``).
    """
    check_geometry(geometry)
    return {"2d": 2, "1d": 1}.get(geometry, 3)


def smoothing_dim(geometry: str) -> int:
    """Dimension of the density that sets h (h = eta N^(-1/d)): 2 in axisym (the (r, z) plane),
    else the spatial dimension."""
    check_geometry(geometry)
    return GEOMETRIES[geometry]


def check_geometry(geometry: str) -> str:
    """Return ``geometry`` if known, else raise a ValueError listing the allowed names."""
    if not isinstance(geometry, str) or geometry not in GEOMETRIES:
        raise ValueError(
            f"geometry: unknown value {geometry!r}; expected one of {sorted(GEOMETRIES)}"
        )
    return geometry
