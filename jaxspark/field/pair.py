"""Pair interactions: the field and potential at a target from one unit source charge.

One static ``PairModel`` (geometry + softening form + kernel name) selects the formula; the
softening length is a traced array (differentiable). Every function broadcasts, so the direct
sum evaluates a (B, N) plane at once and a tree can reuse them for its near field.

The physical field is ``coulomb_constant(geometry) * Q * pair_field(...)``:
C = 1/(4 pi eps0) in "3d" and "axisym", 1/(2 pi eps0) in "2d" (charges per metre).

"3d" (point charges), r_vec = target - source, r = |r_vec|; E = C Q g(r) r_vec, phi = C Q p(r):
  coulomb  g = 1/r^3                         p = 1/r
  alpha    g = 1/(r (r^2 + alpha^2))          p = arctan(alpha/r)/alpha     (the paper's form)
  plummer  g = (r^2 + h^2)^-3/2               p = (r^2 + h^2)^-1/2
  kernel   g = h^-3 M(q)/q^3, q = r/h         p = h^-1 P(q)   (charge smeared over the 3-D kernel;
           M the enclosed kernel mass; exactly Coulomb for r >= support h; jaxspark.kernels)
  capped   g = max(r^2, L^2)^-3/2             p = max(r^2, L^2)^-1/2  (the far part of the kernel
           sum, L = support h: jaxspark.field.near; 2d: 1/max(r^2, L^2), -ln max(r^2, L^2)/2;
           rings: the bare ring with d^2 -> max(d^2, L^2), jaxspark.field.axisym)
"2d" (line charges, lambda in C/m; potential referenced to 1 m):
  coulomb  g = 1/r^2                         p = -ln r
  alpha == plummer   g = 1/(r^2 + alpha^2)    p = -ln(r^2 + alpha^2)/2
  kernel   g = h^-2 M2(q)/q^2                 p = P2(q) - ln h   (line smeared over the 2-D kernel)
"axisym" (rings): see jaxspark.field.axisym (kernel rings are rings of 3-D kernel-softened
points, jaxspark.field.ring_points; the alpha form is refused there: use kernel="plummer").

Pairs with r = 0 (a particle with itself, coincident particles) contribute zero field in 3d/2d
(the direction is undefined; a smeared charge exerts no force on its own centre). Their
potential is finite for every softened form; with bare Coulomb such pairs are skipped (0).
Variable smoothing lengths are symmetrised by the caller: h_ij = (h_i + h_j)/2 (``pair_length``),
which keeps every pair force antisymmetric (Newton's third law, sum_k Q_k E_k = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp

from ..geometry import check_geometry
from ..kernels import SOFTENED_KERNELS, softened_charge
from ..units import EPS0
from . import axisym

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "PairModel",
    "FORMS",
    "KERNEL_CHOICES",
    "coulomb_constant",
    "resolve_pair_model",
    "pair_length",
    "point_field_factor",
    "point_potential_factor",
    "pair_field",
    "pair_potential",
]

FORMS = ("coulomb", "alpha", "plummer", "kernel", "capped")
KERNEL_CHOICES = ("plummer",) + SOFTENED_KERNELS


@dataclass(frozen=True)
class PairModel:
    """Static choice of the pair interaction (hashable; closed over by jit)."""

    geometry: str
    form: str  # one of FORMS
    kernel: Optional[str] = None  # the SPH kernel name when form == "kernel"

    @property
    def softened(self) -> bool:
        return self.form != "coulomb"


def coulomb_constant(geometry: str) -> float:
    """C in E = C Q g r_vec: 1/(4 pi eps0) for points and rings, 1/(2 pi eps0) for lines [m/F]."""
    check_geometry(geometry)
    return 1.0 / ((2.0 if geometry == "2d" else 4.0) * math.pi * EPS0)


def _is_concrete_zero(x) -> bool:
    if isinstance(x, jax.core.Tracer):
        return False
    try:
        import numpy as np

        a = np.asarray(x)
    except Exception:  # pragma: no cover
        return False
    return a.shape == () and float(a) == 0.0


def resolve_pair_model(geometry: str, softening=0.0, kernel=None) -> PairModel:
    """The PairModel for the public (softening, kernel) arguments.

    kernel None: bare Coulomb if ``softening`` is a concrete 0, else the alpha form (a traced
    softening that happens to be 0 gives bare Coulomb values through the same formula).
    kernel "plummer": Plummer with length h.  kernel "cubic" | "wendland_c2" | "quintic" |
    "wendland_c4": the charge smeared over that kernel with smoothing length h.
    """
    check_geometry(geometry)
    if kernel is None:
        return PairModel(geometry, "coulomb" if _is_concrete_zero(softening) else "alpha")
    if not isinstance(kernel, str) or kernel not in KERNEL_CHOICES:
        raise ValueError(f"kernel: unknown value {kernel!r}; expected None or one of {list(KERNEL_CHOICES)}")
    if kernel == "plummer":
        return PairModel(geometry, "plummer")
    return PairModel(geometry, "kernel", kernel)


def pair_length(h_i: Float[ArrayLike, "*s"], h_j: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """Symmetrised pair smoothing length h_ij = (h_i + h_j)/2  [m]."""
    return 0.5 * (h_i + h_j)


def _safe_sqrt(x2):
    pos = x2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x2, 1.0)), 0.0), pos


def point_field_factor(model: PairModel, r2: Float[ArrayLike, "*s"],
                       length: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """g(r) with E = C Q g r_vec (3d: m^-3, 2d: m^-2), from r2 = |r_vec|^2; finite at r2 = 0."""
    form = model.form
    dim = 2 if model.geometry == "2d" else 3
    if form == "kernel":
        sc = softened_charge(model.kernel, dim)
        inv = 1.0 / length  # one division per pair length, none per pair when h is a scalar
        return sc.field_factor(r2 * (inv * inv)) * inv**dim
    if form == "capped":  # the bare factor of max(r^2, L^2) (jaxspark.field.near)
        t = jnp.maximum(r2, length * length)
        if dim == 2:
            return 1.0 / t
        y = jax.lax.rsqrt(t)
        return y * y * y
    if dim == 3:
        if form == "plummer":
            y = jax.lax.rsqrt(r2 + length * length)
            return y * y * y
        pos = r2 > 0
        y = jax.lax.rsqrt(jnp.where(pos, r2, 1.0))  # 1/r
        if form == "coulomb":
            g = y * y * y
        else:  # alpha
            g = y / (r2 + length * length)
        return jnp.where(pos, g, 0.0)
    # 2d lines
    den = r2 if form == "coulomb" else r2 + length * length
    ok = den > 0
    return jnp.where(ok, 1.0 / jnp.where(ok, den, 1.0), 0.0)


def point_potential_factor(model: PairModel, r2: Float[ArrayLike, "*s"],
                           length: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """p(r) with phi = C Q p (3d: m^-1; 2d: dimensionless, 1 m reference); see module table."""
    form = model.form
    dim = 2 if model.geometry == "2d" else 3
    if form == "kernel":
        sc = softened_charge(model.kernel, dim)
        inv = 1.0 / length
        p = sc.potential(r2 * (inv * inv))
        return p * inv if dim == 3 else p - jnp.log(length)
    if form == "capped":
        t = jnp.maximum(r2, length * length)
        return jax.lax.rsqrt(t) if dim == 3 else -0.5 * jnp.log(t)
    if dim == 3:
        if form == "plummer":
            return jax.lax.rsqrt(r2 + length * length)
        r, pos = _safe_sqrt(r2)
        rs = jnp.where(pos, r, 1.0)
        if form == "coulomb":
            return jnp.where(pos, 1.0 / rs, 0.0)
        # alpha: arctan(alpha/r)/alpha = arctan2(alpha, r)/alpha, -> 1/r as alpha -> 0
        apos = length > 0
        la = jnp.where(apos, length, 1.0)
        soft = jnp.arctan2(la, r) / la
        return jnp.where(apos, soft, jnp.where(pos, 1.0 / rs, 0.0))
    x = r2 if form == "coulomb" else r2 + length * length
    ok = x > 0
    return jnp.where(ok, -0.5 * jnp.log(jnp.where(ok, x, 1.0)), 0.0)


def pair_field(model: PairModel, target: tuple[Float[ArrayLike, "*s"], ...], source: tuple[Float[ArrayLike, "*s"], ...],
               length: Float[ArrayLike, "*s"]) -> tuple[Float[Array, "*s"], ...]:
    """Field components at ``target`` of a unit charge at ``source``, without the constant C.

    target, source: tuples of per-coordinate arrays ((x, y, z) in 3d, (x, y) in 2d, (r, z) in
    axisym) that broadcast against each other (e.g. (B, 1) and (1, N)). Returns a tuple of the
    same length; multiply by C * Q_source (``coulomb_constant``).
    """
    if model.geometry == "axisym":
        r, z = target
        a, z0 = source
        return axisym.ring_field(r, z, a, z0, form=model.form, kernel=model.kernel, length=length)
    dx = tuple(t - s for t, s in zip(target, source))
    r2 = dx[0] * dx[0]
    for c in dx[1:]:
        r2 = r2 + c * c
    g = point_field_factor(model, r2, length)
    return tuple(g * c for c in dx)


def pair_potential(model: PairModel, target: tuple[Float[ArrayLike, "*s"], ...], source: tuple[Float[ArrayLike, "*s"], ...],
                   length: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """Potential at ``target`` of a unit charge at ``source``, without the constant C."""
    if model.geometry == "axisym":
        r, z = target
        a, z0 = source
        return axisym.ring_potential(r, z, a, z0, form=model.form, kernel=model.kernel, length=length)
    dx = tuple(t - s for t, s in zip(target, source))
    r2 = dx[0] * dx[0]
    for c in dx[1:]:
        r2 = r2 + c * c
    return point_potential_factor(model, r2, length)
