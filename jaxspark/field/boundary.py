"""Bounded domains for the mesh field: the box and what each of its sides imposes.

A ``Boundary`` is static, hashable data (closed over by jit): the geometry, the box
[lo_c, hi_c] per coordinate (m), and for each side one of

- ``"dirichlet"`` with a potential V [V] (an electrode; a plain number means Dirichlet),
- ``"neumann"``   homogeneous Neumann, d phi / dn = 0 (no normal field at the wall),
- ``"open"``      free space beyond the side,
- ``"periodic"``  (both sides of that coordinate, or neither).

Side names: "3d": x_min x_max y_min y_max z_min z_max; "2d": x_min x_max y_min y_max;
"axisym": r_max z_min z_max. In "axisym" the box starts at r = 0 and the axis is always a
symmetry line (no ``r_min`` side). Every side must be given (no silent defaults).

Applied field: with Dirichlet planes on the two sides of one coordinate and Neumann / periodic
sides elsewhere, the electrodes alone give phi = V_lo + (V_hi - V_lo)(x_c - lo_c)/(hi_c - lo_c),
the uniform field E_c = -(V_hi - V_lo)/(hi_c - lo_c) (``uniform_field``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Optional

import jax
import numpy as np

from ..geometry import check_geometry

__all__ = ["Boundary", "SIDE_KINDS", "side_names"]

SIDE_KINDS = ("dirichlet", "neumann", "open", "periodic")

_COORDS = {"3d": ("x", "y", "z"), "2d": ("x", "y"), "axisym": ("r", "z"), "1d": ("x",)}


def side_names(geometry: str) -> tuple:
    """The side names a Boundary in ``geometry`` must give, in coordinate order."""
    check_geometry(geometry)
    names = []
    for c in _COORDS[geometry]:
        if not (geometry == "axisym" and c == "r"):
            names.append(f"{c}_min")
        names.append(f"{c}_max")
    return tuple(names)


def _parse_side(name: str, spec):
    """(kind, potential V) from a side spec: a number (Dirichlet V), a kind name, or
    ("dirichlet", V)."""
    if isinstance(spec, bool):
        raise ValueError(f"sides[{name!r}]: expected a potential in V or one of {list(SIDE_KINDS)}, got {spec!r}")
    if isinstance(spec, (int, float, np.floating, np.integer)):
        v = float(spec)
        if not math.isfinite(v):
            raise ValueError(f"sides[{name!r}]: Dirichlet potential must be finite, got {spec!r}")
        return ("dirichlet", v)
    if isinstance(spec, str):
        if spec not in SIDE_KINDS:
            raise ValueError(f"sides[{name!r}]: unknown side kind {spec!r}; expected a potential in V or one of {list(SIDE_KINDS)}")
        return (spec, 0.0)
    if isinstance(spec, tuple) and len(spec) == 2 and spec[0] == "dirichlet":
        return _parse_side(name, spec[1])
    raise ValueError(f"sides[{name!r}]: expected a potential in V, one of {list(SIDE_KINDS)}, or ('dirichlet', V); got {spec!r}")


@dataclass(frozen=True)
class Boundary:
    """The domain box and its side conditions (see the module docstring).

    ``Boundary(geometry, box, sides)``: box = ((lo, hi), ...) per coordinate in m ("axisym":
    ((0, R), (z_lo, z_hi)); lo must be 0 for r); sides = {name: V | "neumann" | "open" |
    "periodic" | ("dirichlet", V)} for every name in ``side_names(geometry)``. Stored
    normalised: ``box`` a tuple of float pairs, ``sides`` a tuple of (name, kind, V), so the
    object is hashable and can be a static argument.
    """

    geometry: str
    box: tuple
    sides: tuple

    def __init__(self, geometry: str, box, sides: Mapping):
        check_geometry(geometry)
        coords = _COORDS[geometry]
        try:
            bx = tuple((float(lo), float(hi)) for lo, hi in box)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"box: expected ((lo, hi), ...) per coordinate {coords} in m, got {box!r}") from exc
        if len(bx) != len(coords):
            raise ValueError(f"box: expected {len(coords)} (lo, hi) pairs for {coords} in {geometry!r}, got {len(bx)}")
        for c, (lo, hi) in zip(coords, bx):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"box: {c} range must be finite with hi > lo, got ({lo!r}, {hi!r})")
        if geometry == "axisym" and bx[0][0] != 0.0:
            raise ValueError(f"box: in axisym r starts at the axis, r in (0, R); got r from {bx[0][0]!r}")
        if isinstance(sides, tuple) and all(isinstance(s, tuple) and len(s) == 3 for s in sides):
            sides = {n: (k if k != "dirichlet" else ("dirichlet", v)) for n, k, v in sides}
        if not isinstance(sides, Mapping):
            raise ValueError(f"sides: expected a mapping side name -> condition, got {type(sides).__name__}")
        names = side_names(geometry)
        if "r_min" in sides and geometry == "axisym":
            raise ValueError("sides: 'r_min' is the symmetry axis in axisym (always a symmetry line); leave it out")
        unknown = [k for k in sides if k not in names]
        if unknown:
            raise ValueError(f"sides: unknown side name(s) {unknown} for {geometry!r}; expected {list(names)}")
        missing = [k for k in names if k not in sides]
        if missing:
            raise ValueError(f"sides: missing {missing} (every side of the box needs a condition: a potential in V or one of {list(SIDE_KINDS)})")
        parsed = tuple((n,) + _parse_side(n, sides[n]) for n in names)
        kinds = {n: k for n, k, _ in parsed}
        for c in coords:
            lo, hi = kinds.get(f"{c}_min"), kinds[f"{c}_max"]
            if (lo == "periodic") != (hi == "periodic"):
                other = hi if lo == "periodic" else lo
                raise ValueError(
                    f"sides: {c} is periodic on one side and {other!r} on the other; a periodic direction "
                    f"needs 'periodic' on both {c}_min and {c}_max (no Dirichlet or Neumann side in a periodic direction)"
                )
            if lo is None and hi == "periodic":
                raise ValueError("sides: r_max cannot be periodic in axisym (r runs from the axis)")
        object.__setattr__(self, "geometry", geometry)
        object.__setattr__(self, "box", bx)
        object.__setattr__(self, "sides", parsed)

    # --- queries ---------------------------------------------------------------------------------
    @property
    def coords(self) -> tuple:
        return _COORDS[self.geometry]

    def side(self, name: str) -> tuple:
        """(kind, V) of one side; in axisym 'r_min' is ('axis', 0.0)."""
        if self.geometry == "axisym" and name == "r_min":
            return ("axis", 0.0)
        for n, k, v in self.sides:
            if n == name:
                return (k, v)
        raise ValueError(f"side: unknown name {name!r}; expected one of {list(side_names(self.geometry))}")

    def axis_sides(self, c: int) -> tuple:
        """((kind, V) at lo, (kind, V) at hi) of coordinate index c."""
        name = self.coords[c]
        return self.side(f"{name}_min"), self.side(f"{name}_max")

    def lengths(self) -> tuple:
        return tuple(hi - lo for lo, hi in self.box)

    def homogeneous(self) -> "Boundary":
        """The same box and side kinds with every Dirichlet value set to 0 (for Helmholtz
        solves of sources that vanish at the electrodes)."""
        return Boundary(self.geometry, self.box, {n: (0.0 if k == "dirichlet" else k) for n, k, _ in self.sides})

    def uniform_field(self) -> np.ndarray:
        """The electrodes' field (d,) V/m when it is uniform: Dirichlet planes on both sides of
        one coordinate (any potentials) and Neumann / periodic / axis sides elsewhere; also
        zero when every Dirichlet side is at the same potential and none is open. ValueError
        otherwise (then solve with zero charges on the mesh: ``jaxspark.field.mesh.field_at``)."""
        e = np.zeros(len(self.coords))
        dirichlet_axes = []
        for c in range(len(self.coords)):
            (klo, vlo), (khi, vhi) = self.axis_sides(c)
            if "open" in (klo, khi):
                raise ValueError(f"uniform_field: side {self.coords[c]} is open; the electrodes' field is not uniform")
            if klo == "dirichlet" and khi == "dirichlet":
                dirichlet_axes.append(c)
                lo, hi = self.box[c]
                e[c] = -(vhi - vlo) / (hi - lo)
            elif "dirichlet" in (klo, khi):
                dirichlet_axes.append(c)
        values = {v for _, k, v in self.sides if k == "dirichlet"}
        if len(values) <= 1:
            return np.zeros(len(self.coords))
        if len(dirichlet_axes) == 1 and np.count_nonzero(e) == 1:
            return e
        raise ValueError(
            "uniform_field: the electrodes' field is uniform only for Dirichlet planes on both sides of one "
            f"coordinate with Neumann/periodic sides elsewhere; got {self.sides}"
        )

    # --- validation (values only when concrete) --------------------------------------------------
    def check_contains(self, points, name: str = "positions") -> None:
        """ValueError if a (concrete) point lies outside the box; silent under tracing."""
        if isinstance(points, jax.core.Tracer):
            return
        try:
            p = np.asarray(points)
        except Exception:  # pragma: no cover
            return
        for c, (lo, hi) in enumerate(self.box):
            bad = np.flatnonzero((p[:, c] < lo) | (p[:, c] > hi))
            if bad.size:
                i = int(bad[0])
                raise ValueError(
                    f"{name}: {bad.size} point(s) outside the Boundary box, e.g. row {i} at "
                    f"{self.coords[c]} = {float(p[i, c])!r} m not in [{lo!r}, {hi!r}]"
                )

    def spacing(self, mesh) -> tuple:
        """Mesh spacings per coordinate (m): cells in a tridiagonal / Neumann-type direction and
        intervals between nodes in a Dirichlet-plane direction are both L / n."""
        return tuple(l / n for l, n in zip(self.lengths(), mesh))

    def check_mesh(self, mesh, h_min: Optional[float] = None, kernel_support: float = 2.0, ratio: float = 1.0):
        """Validate ``mesh`` (one positive int per coordinate) and, when ``h_min`` is known,
        that the spacing is at most h_min / ratio (the kernel must span >= 2 support cells);
        the error says which mesh is fine enough."""
        if not (isinstance(mesh, (tuple, list)) and len(mesh) == len(self.coords)):
            raise ValueError(f"mesh: expected {len(self.coords)} cell counts {self.coords}, got {mesh!r}")
        if not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 4 for n in mesh):
            raise ValueError(f"mesh: expected integers >= 4, got {mesh!r}")
        if h_min is not None:
            sp = self.spacing(mesh)
            lim = h_min / ratio
            if max(sp) > lim * (1 + 1e-12):
                need = tuple(int(math.ceil(l / lim)) for l in self.lengths())
                raise ValueError(
                    f"mesh: {tuple(mesh)} is too coarse for the smallest h = {h_min!r} m (spacing "
                    f"{tuple(float(s) for s in sp)} m; the spacing must be <= h_min{'' if ratio == 1 else f'/{ratio}'}"
                    f" = {lim!r} m): use mesh >= {need}"
                )
