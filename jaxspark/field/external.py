"""External fields: a uniform field and a (softened) point charge on the axis (the channel tip).

Both are pytrees (their numbers are leaves, differentiable; names are static) with
``field(positions, geometry) -> (N, d) V/m`` and ``potential(positions, geometry) -> (N,) V``.

- ``UniformField(E0)``: E = E0 everywhere, phi = -E0 . x (zero at the origin). In axisym E0 is
  (E_r, E_z) and must be axial (E_r = 0): a uniform radial field is not axisymmetric.
- ``PointCharge(Q, z0, softening, kernel, h)``: a point charge Q [C] at x = y = 0, z = z0
  (3d: (0, 0, z0); axisym: (r, z) = (0, z0), the exact 3-D point-charge field in (r, z)).
  In "2d" it is a line charge Q [C/m] through (0, z0), potential referenced to 1 m.
  Softening as for particles (jaxspark.field.pair): the paper's alpha (``softening``),
  ``kernel="plummer"`` or a smeared-charge kernel ("cubic", ...) with scalar h.
"""

from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import check_positions as _check_positions
from .._checks import concrete as _concrete
from ..geometry import spatial_dim
from .pair import PairModel, coulomb_constant, pair_field, pair_potential, resolve_pair_model

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Float

__all__ = ["UniformField", "PointCharge", "uniform_field", "point_charge"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class UniformField:
    """Uniform external field E0 (d,) [V/m]."""

    E0: jax.Array

    def _vec(self, geometry, dtype):
        d = spatial_dim(geometry)
        e0 = jnp.asarray(self.E0, dtype)
        if e0.shape != (d,):
            raise ValueError(f"E0: expected shape ({d},) for geometry {geometry!r}, got {e0.shape}")
        v = _concrete(self.E0)
        if geometry == "axisym" and v is not None and float(v[0]) != 0.0:
            raise ValueError(f"E0: in axisym the uniform field must be axial (E0 = (0, E_z)), got {v.tolist()}")
        return e0

    def field(self, positions: Float[ArrayLike, "n d"], geometry: str = "3d") -> Float[Array, "n d"]:
        """E0 at every position, (N, d) V/m."""
        x = _check_positions(positions, geometry)
        e0 = self._vec(geometry, jnp.result_type(x, float))
        return jnp.broadcast_to(e0, x.shape)

    def potential(self, positions: Float[ArrayLike, "n d"], geometry: str = "3d") -> Float[Array, " n"]:
        """phi = -E0 . x [V]."""
        x = _check_positions(positions, geometry)
        e0 = self._vec(geometry, jnp.result_type(x, float))
        return -(x @ e0)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PointCharge:
    """Softened point charge Q [C] on the axis at z = z0 [m] (see module docstring)."""

    Q: jax.Array
    z0: jax.Array
    softening: jax.Array = 0.0
    h: Optional[jax.Array] = None
    kernel: Optional[str] = dc_field(default=None, metadata=dict(static=True))

    def _model(self, geometry) -> PairModel:
        model = resolve_pair_model(geometry, self.softening, self.kernel)
        # in axisym the tip is a point, not a ring: use the 3-D point formulas in (r, z)
        return PairModel("3d", model.form, model.kernel) if geometry == "axisym" else model

    def _length(self, model):
        if model.form == "coulomb":
            return 0.0
        return self.softening if model.form == "alpha" else self.h

    def _split(self, x, geometry):
        d = x.shape[1]
        tgt = tuple(x[:, c] for c in range(d))
        z0 = jnp.asarray(self.z0, x.dtype)
        src = (0.0,) * (d - 1) + (z0,)
        return tgt, src

    def field(self, positions: Float[ArrayLike, "n d"], geometry: str = "3d") -> Float[Array, "n d"]:
        """E (N, d) V/m of the tip charge at each position."""
        x = _check_positions(positions, geometry)
        x = x.astype(jnp.result_type(x, float))
        model = self._model(geometry)
        tgt, src = self._split(x, geometry)
        comps = pair_field(model, tgt, src, self._length(model))
        return coulomb_constant(geometry) * self.Q * jnp.stack(comps, axis=-1)

    def potential(self, positions: Float[ArrayLike, "n d"], geometry: str = "3d") -> Float[Array, " n"]:
        """phi (N,) V of the tip charge (2d: referenced to 1 m)."""
        x = _check_positions(positions, geometry)
        x = x.astype(jnp.result_type(x, float))
        model = self._model(geometry)
        tgt, src = self._split(x, geometry)
        return coulomb_constant(geometry) * self.Q * pair_potential(model, tgt, src, self._length(model))


def uniform_field(E0: Float[ArrayLike, " d"]) -> UniformField:
    """A uniform external field E0 (d,) V/m."""
    return UniformField(jnp.asarray(E0))


def point_charge(Q: Float[ArrayLike, ""], z0: Float[ArrayLike, ""], softening: Float[ArrayLike, ""] = 0.0,
                 *, kernel: Optional[str] = None, h: Optional[Float[ArrayLike, ""]] = None) -> PointCharge:
    """A point charge Q [C] at (0, 0, z0) (axisym: (0, z0); 2d: line charge Q C/m at (0, z0)).

    softening: the paper's alpha [m] (kernel None); kernel "plummer" | "cubic" | ... with h [m].
    """
    for name, v in (("Q", Q), ("z0", z0), ("softening", softening)):
        if jnp.ndim(v) != 0:
            raise ValueError(f"{name}: expected a scalar, got shape {jnp.shape(v)}")
        c = _concrete(v)
        if c is not None and not np.isfinite(c):
            raise ValueError(f"{name}: expected a finite value, got {float(c)!r}")
    s = _concrete(softening)
    if s is not None and s < 0:
        raise ValueError(f"softening: expected a length >= 0 m, got {float(s)!r}")
    resolve_pair_model("3d", softening, kernel)  # validates the kernel name
    if kernel is not None:
        if s is None or float(s) != 0.0:
            raise ValueError(f"softening: must be 0 when kernel={kernel!r} is given, got {softening!r}")
        if h is None or jnp.ndim(h) != 0:
            raise ValueError(f"h: a scalar smoothing length is required with kernel={kernel!r}, got {h!r}")
        hv = _concrete(h)
        if hv is not None and not (np.isfinite(hv) and hv > 0):
            raise ValueError(f"h: expected a finite length > 0 m, got {float(hv)!r}")
    return PointCharge(jnp.asarray(Q), jnp.asarray(z0), jnp.asarray(softening), None if h is None else jnp.asarray(h), kernel)
