"""Particle-mesh field in a bounded box: deposit, fast Poisson / Helmholtz solve, interpolate.

Equation (SI): (lap - lambda^2) phi = -f on the Boundary's box with its side conditions;
Poisson is lambda = 0, f = rho / eps0 (rho in C/m^3, phi in V, E = -grad phi in V/m).

Mesh (``mesh = (n0, n1)``, coordinate 0 = r or x, coordinate 1 = z or y):
- coordinate 0 is cell-centred: x0_i = lo0 + (i + 1/2) d0, i < n0, d0 = L0 / n0; its sides are
  faces (the axis r = 0 in axisym: zero face area, the finite-volume symmetry row);
- coordinate 1 is node-centred between the electrodes: x1_k = lo1 + k d1, k <= n1, d1 = L1 / n1;
  both its sides must be Dirichlet planes (the fast solve: a discrete sine transform).
Discrete operator, second order, finite-volume form in coordinate 0 with metric g (g = r in
axisym, 1 in 2d):
    [g_{i+1/2}(phi_{i+1} - phi_i) - g_{i-1/2}(phi_i - phi_{i-1})] / (g_i d0^2)
    + (phi_{k+1} - 2 phi_k + phi_{k-1}) / d1^2 - lambda^2 phi = -f,
with g_{-1/2} = 0 at the axis, zero flux at a Neumann face and a ghost value 2V - phi at a
Dirichlet face. Solved directly: DST-I along coordinate 1 (jnp.fft on the odd extension), then
one tridiagonal system along coordinate 0 per sine mode (jax.lax.linalg.tridiagonal_solve).

Particles. In axisym a particle (a, z0) with smoothing length h and charge Q is the ring of
points smeared over the 3-D kernel: density Q K(r, z), K the kernel averaged over the ring
(``ring_kernel``; exactly the 3-D kernel blob on the axis, and outside the support exactly the
thin ring's field). Cell charges Q r_i K_i / sum_j r_j K_j (normalised: charge is conserved).
In 2d a line is spread with w_ij = f(|x_ij - p| / h) / sum. Mirror nodes beyond a side carry
the image: even (charge +) at Neumann faces, odd (charge -) at Dirichlet sides. The field at a
particle is the same weighted sum of the mesh field (E_r with the ring-averaged cos(phi)
weights, so E_r = 0 on the axis), the potential the same sum of the mesh potential: a
particle's own charge exerts no force on it in free space (images in the walls do act).
Everything is linear in the charges and smooth in the positions: jit, vmap and grad go
through. Arbitrary points (``field_at`` without ``target_h``) use bilinear interpolation.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..kernels import get_kernel
from ..units import EPS0
from .._checks import concrete
from . import mesh_box as _box
from ._mesh_inputs import (check_particles, check_screening, check_source, check_stencil,
                           check_targets, masked, smoothing_bound)
from .boundary import Boundary

__all__ = [
    "MeshLayout",
    "mesh_coordinates",
    "deposit",
    "helmholtz_solve",
    "poisson_solve",
    "mesh_field",
    "interpolate",
    "electric_field",
    "electric_potential",
    "field_at",
    "potential_at",
    "MESH_KERNELS",
]

MESH_KERNELS = ("cubic", "quintic", "wendland_c2", "wendland_c4")
_GEOMETRIES = ("axisym", "2d")


@dataclass(frozen=True)
class MeshLayout:
    """Static mesh description: the Boundary and the cell / interval counts (n0, n1)."""

    boundary: Boundary
    mesh: tuple

    @property
    def geometry(self) -> str:
        return self.boundary.geometry

    @property
    def spacing(self) -> tuple:
        return self.boundary.spacing(self.mesh)

    @property
    def shape(self) -> tuple:
        """Shape of every mesh array: (n0 cells, n1 + 1 nodes)."""
        return (self.mesh[0], self.mesh[1] + 1)


def check_solver_support(boundary: Boundary) -> None:
    """ValueError unless the fast solver handles this Boundary: geometry axisym or 2d, both
    coordinate-1 sides Dirichlet, coordinate-0 sides axis / Neumann / Dirichlet."""
    if not isinstance(boundary, Boundary):
        raise ValueError(f"boundary: expected a jaxspark.field.Boundary, got {type(boundary).__name__}")
    if boundary.geometry not in _GEOMETRIES:
        raise ValueError(
            f"method='mesh': geometry {boundary.geometry!r} is not supported by the mesh solver yet "
            f"(supported: {list(_GEOMETRIES)}); use method='direct' or 'tree' (free space)"
        )
    if boundary.geometry == "axisym":
        bad = [n for n, k, _ in boundary.sides if k in ("open", "periodic")]
        if bad:
            raise ValueError(
                f"method='mesh': side(s) {bad} are open / periodic, which the axisymmetric mesh does not solve (no "
                "fast free-space ring convolution). For free space use method='direct' or 'tree' (ring sums); for "
                "a bounded problem give Dirichlet z planes and a Neumann / Dirichlet r_max (a finite box: make it "
                "several times the charge's extent and measure the wall effect)"
            )
    c0, c1 = boundary.coords
    for (kind, _), name in zip(boundary.axis_sides(1), (f"{c1}_min", f"{c1}_max")):
        if kind != "dirichlet":
            raise ValueError(
                f"method='mesh': side {name} is {kind!r}; the mesh solver needs Dirichlet planes (a potential "
                f"in V) on both {c1} sides"
            )
    for (kind, _), name in zip(boundary.axis_sides(0), (f"{c0}_min", f"{c0}_max")):
        if kind not in ("axis", "neumann", "dirichlet"):
            raise ValueError(
                f"method='mesh': side {name} is {kind!r}; the mesh solver supports 'neumann' or a Dirichlet "
                f"potential there"
            )


def mesh_coordinates(boundary: Boundary, mesh) -> tuple:
    """(x0 cell centres (n0,), x1 nodes (n1 + 1,)) in m (numpy)."""
    if _box.handles(boundary):
        return _box.mesh_coordinates(boundary, mesh)
    (lo0, hi0), (lo1, hi1) = boundary.box
    n0, n1 = mesh
    d0, d1 = (hi0 - lo0) / n0, (hi1 - lo1) / n1
    return lo0 + (np.arange(n0) + 0.5) * d0, lo1 + np.arange(n1 + 1) * d1


# ------------------------------------------------------------------------------------------------
# the transforms and the solve
# ------------------------------------------------------------------------------------------------
def _dst1(x):
    """DST-I along the last axis: y_m = sum_{k=1}^{M} x_k sin(pi m k / (M + 1)), m = 1..M."""
    m = x.shape[-1]
    z = jnp.zeros(x.shape[:-1] + (1,), x.dtype)
    v = jnp.concatenate([z, x, z, -x[..., ::-1]], axis=-1)
    return -0.5 * jnp.imag(jnp.fft.rfft(v, axis=-1))[..., 1 : m + 1]


def _metric(layout: MeshLayout):
    """(g at centres (n0,), g at faces (n0 + 1,)) as numpy: r in axisym, 1 in 2d."""
    n0 = layout.mesh[0]
    lo0 = layout.boundary.box[0][0]
    d0 = layout.spacing[0]
    if layout.geometry == "axisym":
        return (np.arange(n0) + 0.5) * d0, np.arange(n0 + 1) * d0
    return np.ones(n0), np.ones(n0 + 1)


def _tridiagonal(layout: MeshLayout):
    """The coordinate-0 operator rows (lower, diag, upper) (n0,) and the Dirichlet-face
    right-hand-side coefficients (c_lo, c_hi) (n0,) such that a face potential V enters as
    + c V (numpy, float64)."""
    n0 = layout.mesh[0]
    d0 = layout.spacing[0]
    gc, gf = _metric(layout)
    lower = gf[:-1] / (gc * d0 * d0)
    upper = gf[1:] / (gc * d0 * d0)
    diag = -(lower + upper)
    lower = lower.copy()
    upper = upper.copy()
    c_lo, c_hi = np.zeros(n0), np.zeros(n0)
    (klo, _), (khi, _) = layout.boundary.axis_sides(0)
    # face lo (row 0): the ghost value phi_-1 = 2V - phi_0 (Dirichlet) or phi_0 (zero flux)
    if klo == "dirichlet":
        diag[0] -= lower[0]  # -g(phi_0 - (2V - phi_0)) = -2 g phi_0 + 2 g V
        c_lo[0] = 2.0 * lower[0]
    else:
        diag[0] += lower[0]
    if khi == "dirichlet":
        diag[-1] -= upper[-1]
        c_hi[-1] = 2.0 * upper[-1]
    else:
        diag[-1] += upper[-1]
    lower[0] = 0.0
    upper[-1] = 0.0
    return lower, diag, upper, c_lo, c_hi


def solve_modes(f, lam2, layout: MeshLayout):
    """phi (n0, n1 + 1) with (L - lam2) phi = -f on the interior, walls at their potentials."""
    n0, n1 = layout.mesh
    d1 = layout.spacing[1]
    dtype = f.dtype
    (_, v0lo), (_, v0hi) = layout.boundary.axis_sides(0)
    (_, v1lo), (_, v1hi) = layout.boundary.axis_sides(1)
    lower, diag, upper, c_lo, c_hi = _tridiagonal(layout)
    g = f[:, 1:n1]
    # known boundary values moved to the right-hand side (the equation is L phi = -g)
    g = g.at[:, 0].add(v1lo / d1**2).at[:, -1].add(v1hi / d1**2)
    if v0lo != 0.0 or v0hi != 0.0:
        g = g + jnp.asarray(c_lo * v0lo + c_hi * v0hi, dtype)[:, None]
    gh = _dst1(g)  # (n0, M)
    m = np.arange(1, n1)
    mu = -(4.0 / d1**2) * np.sin(np.pi * m / (2.0 * n1)) ** 2  # (M,)
    dl = jnp.broadcast_to(jnp.asarray(lower, dtype), (n1 - 1, n0))
    du = jnp.broadcast_to(jnp.asarray(upper, dtype), (n1 - 1, n0))
    dd = jnp.asarray(diag, dtype)[None, :] + jnp.asarray(mu, dtype)[:, None] - lam2
    ph = jax.lax.linalg.tridiagonal_solve(dl, dd, du, -gh.T[:, :, None])[:, :, 0]  # (M, n0)
    phi = _dst1(ph.T) * (2.0 / n1)  # (n0, M)
    lo = jnp.full((n0, 1), v1lo, dtype)
    hi = jnp.full((n0, 1), v1hi, dtype)
    return jnp.concatenate([lo, phi, hi], axis=1)


def _gradient(phi, layout: MeshLayout):
    """(E0, E1) = -grad phi on the mesh (n0, n1 + 1) each, second-order differences (one-sided
    at the walls, the axis / Neumann ghost phi_-1 = phi_0, a quadratic through the Dirichlet
    face value)."""
    d0, d1 = layout.spacing
    (klo, vlo), (khi, vhi) = layout.boundary.axis_sides(0)
    inner = phi[2:] - phi[:-2]
    if klo == "dirichlet":
        first = (-4.0 / 3.0 * vlo + phi[0] + phi[1] / 3.0) * 2.0  # 2 d0 * dphi/dx at the cell centre
    else:
        first = phi[1] - phi[0]
    if khi == "dirichlet":
        last = (4.0 / 3.0 * vhi - phi[-1] - phi[-2] / 3.0) * 2.0
    else:
        last = phi[-1] - phi[-2]
    e0 = -jnp.concatenate([first[None], inner, last[None]], axis=0) / (2.0 * d0)
    mid = phi[:, 2:] - phi[:, :-2]
    lo = -3.0 * phi[:, 0] + 4.0 * phi[:, 1] - phi[:, 2]
    hi = 3.0 * phi[:, -1] - 4.0 * phi[:, -2] + phi[:, -3]
    e1 = -jnp.concatenate([lo[:, None], mid, hi[:, None]], axis=1) / (2.0 * d1)
    return e0, e1


# ------------------------------------------------------------------------------------------------
# stencils: indices, mirrors, weights
# ------------------------------------------------------------------------------------------------
def _mirror(idx, n, side_lo, side_hi, centred: bool, drop_axis: bool = False):
    """Mapped index and the mirror signs for one coordinate.

    Returns (index, s_charge, s_normal, s_tangential, s_phi, o_phi): the image's charge sign,
    the signs of the field component along / across this coordinate and of the potential
    (phi_image = s_phi phi + o_phi). centred: cells (mirror -i-1, 2n-1-i) else nodes
    (0..n; mirror -k, 2n-k). drop_axis: points beyond the axis get weight 0 (the ring-averaged
    kernel already covers them) instead of the even mirror."""
    last = n - 1 if centred else n
    below = idx < 0
    above = idx > last
    if centred:
        mapped = jnp.where(below, -idx - 1, jnp.where(above, 2 * n - 1 - idx, idx))
    else:
        mapped = jnp.where(below, -idx, jnp.where(above, 2 * n - idx, idx))
    mapped = jnp.clip(mapped, 0, last)

    def signs(side):
        kind, v = side
        if kind == "axis" and drop_axis:
            return (0.0, 0.0, 0.0, 0.0, 0.0)
        if kind == "dirichlet":
            return (-1.0, 1.0, -1.0, -1.0, 2.0 * v)
        return (1.0, -1.0, 1.0, 1.0, 0.0)

    sl, sh = signs(side_lo), signs(side_hi)
    inside = (1.0, 1.0, 1.0, 1.0, 0.0)
    out = tuple(jnp.where(below, a, jnp.where(above, b, c)) for a, b, c in zip(sl, sh, inside))
    return (mapped,) + tuple(out)


def stencil_width(layout: MeshLayout, support_radius: float) -> tuple:
    """Static stencil widths (w0, w1) covering a kernel of radius support_radius (m)."""
    return tuple(2 * int(math.ceil(support_radius / d - 1e-12)) for d in layout.spacing)


RING_QUADRATURE = 6  # Gauss-Legendre points of the azimuthal ring average (K within ~3e-4)


def _sin_quadrant(t):
    """sin t for t in [0, pi/2]: odd Taylor polynomial, truncation below the dtype's round-off
    (polynomial arithmetic vectorises; XLA's general sin does a range reduction per element)."""
    nt = 12 if t.dtype == jnp.float64 else 7
    coefs = [(-1.0) ** k / math.factorial(2 * k + 1) for k in range(nt)]
    t2 = t * t
    v = jnp.full_like(t, coefs[-1])
    for c in reversed(coefs[:-1]):
        v = v * t2 + c
    return v * t


def _arcsin_unit(u):
    """arcsin u for u in [0, 1): arctan(u / sqrt(1 - u^2)) with three half-angle reductions
    (tan(t/8) <= tan(pi/16)) and the arctan series (round-off accuracy, cheap vector ops)."""
    nt = 12 if u.dtype == jnp.float64 else 6
    x = u / (1.0 + jnp.sqrt((1.0 - u) * (1.0 + u)))  # tan(t/2)
    x = x / (1.0 + jnp.sqrt(1.0 + x * x))  # tan(t/4)
    x = x / (1.0 + jnp.sqrt(1.0 + x * x))  # tan(t/8)
    x2 = x * x
    coefs = [(-1.0) ** k / (2 * k + 1) for k in range(nt)]
    v = jnp.full_like(x, coefs[-1])
    for c in reversed(coefs[:-1]):
        v = v * x2 + c
    return 8.0 * x * v


def ring_kernel(kernel, r, dz, a, h, n_quad: int = RING_QUADRATURE):
    """Azimuthal averages of the 3-D kernel over a ring of radius a, seen from (r, dz):

        K  = (1/pi) int_0^pi W3(rho(phi), h) dphi,  Kc = (1/pi) int_0^pi W3 cos(phi) dphi,
        rho^2 = (r - a)^2 + dz^2 + 4 a r sin^2(phi / 2)                      [m^-3]

    K is the density of a unit ring of kernel-smeared points (the particle's charge, exactly
    the 3-D kernel at a = 0); Kc weights E_r (the radial field averaged over the smeared point
    at phi = 0). Gauss-Legendre in t = phi/2 on [0, t_max], t_max where rho reaches the
    support (finite gradients: the integrand vanishes smoothly there)."""
    dtype = jnp.result_type(r, dz, a, h, float)
    args = tuple(jnp.asarray(x, dtype) for x in (r, dz, a, h))
    return _ring_kernel(get_kernel(kernel).name, int(n_quad), *args)


def _cos_quadrant(t):
    """cos t for t in [0, pi/2]: even Taylor polynomial (truncation below round-off)."""
    nt = 12 if t.dtype == jnp.float64 else 8
    coefs = [(-1.0) ** k / math.factorial(2 * k) for k in range(nt)]
    t2 = t * t
    v = jnp.full_like(t, coefs[-1])
    for c in reversed(coefs[:-1]):
        v = v * t2 + c
    return v


def _ring_setup(k, r, dz, a, h):
    """The quadrature's per-point constants: d2 = (r - a)^2 + dz^2, P = 4 a r, the support test,
    u2 = (rs^2 - d2) / P (2 where unused), full (the whole ring inside the support), tmax."""
    rs = k.support * h
    d2 = (r - a) ** 2 + dz**2
    four_ar = 4.0 * a * r
    room = rs * rs - d2
    inside = room > 0
    pos = four_ar > 0
    u2 = jnp.where(inside & pos, room / jnp.where(pos, four_ar, 1.0), 2.0)
    full = u2 >= 1.0
    u = jnp.sqrt(jnp.where(full, 0.25, u2))
    tmax = jnp.where(full, 0.5 * math.pi, _arcsin_unit(jnp.where(full, 0.5, u)))
    return d2, four_ar, inside, u2, full, u, tmax


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _ring_kernel(kname, n_quad, r, dz, a, h):
    k = get_kernel(kname)
    d2, four_ar, inside, _, _, _, tmax = _ring_setup(k, r, dz, a, h)
    inv_h2 = 1.0 / (h * h)
    x, w = np.polynomial.legendre.leggauss(n_quad)
    f0 = k.f(jnp.zeros((), d2.dtype), 3)
    kk = jnp.zeros_like(d2)
    kc = jnp.zeros_like(d2)
    for xi, wi in zip(x, w):
        st = _sin_quadrant(tmax * (0.5 * (xi + 1.0)))
        s2 = st * st
        q2 = (d2 + four_ar * s2) * inv_h2
        qq = jnp.sqrt(jnp.where(q2 > 0, q2, 1.0))
        wk = jnp.where(q2 > 0, k.f(qq, 3), f0) * (wi * 0.5)
        kk = kk + wk
        kc = kc + wk * (1.0 - 2.0 * s2)
    scale = jnp.where(inside, tmax * (2.0 / math.pi), 0.0) * (k.sigma[2] / h**3)
    return kk * scale, kc * scale


@_ring_kernel.defjvp
def _ring_kernel_jvp(kname, n_quad, primals, tangents):
    """Exact derivative of the discrete quadrature (nodes t_j = c_j tmax move with tmax), one
    pass beside the values: reverse mode then only transposes products with these partials,
    instead of differentiating every quadrature operation."""
    r, dz, a, h = primals
    dr, ddz, da, dh = tangents
    k = get_kernel(kname)
    d2, four_ar, inside, u2, full, u, tmax = _ring_setup(k, r, dz, a, h)
    inv_h2 = 1.0 / (h * h)
    # tangents of the setup: d2, P = 4 a r, tmax (zero where the whole ring is inside, or unused)
    dd2 = 2.0 * (r - a) * (dr - da) + 2.0 * dz * ddz
    dp = 4.0 * (a * dr + r * da)
    droom = 2.0 * k.support**2 * h * dh - dd2
    live = inside & ~full
    den = jnp.where(live, 2.0 * u * jnp.sqrt(jnp.where(live, 1.0 - u2, 1.0)) * four_ar, 1.0)
    dtmax = jnp.where(live, (droom - u2 * dp) / den, 0.0)
    x, w = np.polynomial.legendre.leggauss(n_quad)
    f0 = k.f(jnp.zeros((), d2.dtype), 3)
    kk = jnp.zeros_like(d2)
    kc = jnp.zeros_like(d2)
    dkk = jnp.zeros_like(d2)
    dkc = jnp.zeros_like(d2)
    for xi, wi in zip(x, w):
        c = 0.5 * (xi + 1.0)
        t = tmax * c
        st = _sin_quadrant(t)
        s2 = st * st
        q2 = (d2 + four_ar * s2) * inv_h2
        nz = q2 > 0
        qq = jnp.sqrt(jnp.where(nz, q2, 1.0))
        wk = jnp.where(nz, k.f(qq, 3), f0) * (wi * 0.5)
        g = jnp.where(nz, k.df(qq, 3) / (2.0 * qq), 0.0) * (wi * 0.5)  # d wk / d q2
        ds2 = 2.0 * st * _cos_quadrant(t) * c * dtmax  # d sin^2(t_j)
        dq2 = (dd2 + s2 * dp + four_ar * ds2) * inv_h2 - 2.0 * q2 * dh / h
        m = 1.0 - 2.0 * s2
        kk = kk + wk
        kc = kc + wk * m
        dkk = dkk + g * dq2
        dkc = dkc + g * dq2 * m - 2.0 * wk * ds2
    norm = k.sigma[2] / h**3
    scale = jnp.where(inside, tmax * (2.0 / math.pi), 0.0) * norm
    dscale = jnp.where(inside, (2.0 / math.pi) * norm * (dtmax - 3.0 * tmax * dh / h), 0.0)
    return (kk * scale, kc * scale), (dkk * scale + kk * dscale, dkc * scale + kc * dscale)


def _rows(x, n: int):
    """x (M,) repeated as n rows (n, M). Explicit stacking rather than broadcasting, so that
    reverse mode sums the n cotangent rows elementwise (XLA's CPU reduction over a leading
    axis is far slower than the adds)."""
    return jnp.stack([x] * n)


def _sum_rows(x):
    """sum over the leading axis of x (S, M) as unrolled row adds (M,) (see ``_rows``)."""
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i]
    return acc


def stencil_weights(points, layout: MeshLayout, widths, h, kernel, bilinear: bool):
    """Per point, stencil-major (S = w0 w1 rows, row s = (s // w1, s % w1); M points, the
    contiguous axis, so the kernel arithmetic vectorises over points): flat mesh indices
    (S, M), weights (S, M) summing to 1 over S, the E0 weights (the ring's E_r average in
    axisym, else the same weights), and the mirror sign arrays (charge, E0, E1, phi sign,
    phi offset), each (S, M)."""
    (lo0, _), (lo1, _) = layout.boundary.box
    d0, d1 = layout.spacing
    n0, n1 = layout.mesh
    w0, w1 = widths
    ns = w0 * w1
    dtype = points.dtype
    u0 = (points[:, 0] - lo0) / d0 - 0.5
    u1 = (points[:, 1] - lo1) / d1
    b0 = jnp.floor(jax.lax.stop_gradient(u0)).astype(jnp.int32) - w0 // 2 + 1
    b1 = jnp.floor(jax.lax.stop_gradient(u1)).astype(jnp.int32) - w1 // 2 + 1
    i0 = jnp.arange(w0, dtype=jnp.int32)[:, None] + b0[None, :]  # (w0, M)
    i1 = jnp.arange(w1, dtype=jnp.int32)[:, None] + b1[None, :]  # (w1, M)
    s0 = i0.astype(dtype) - _rows(u0, w0)  # offsets in cells (x_i - p) / d
    s1 = i1.astype(dtype) - _rows(u1, w1)
    axis_drop = (not bilinear) and layout.geometry == "axisym"
    hh = _rows(h, ns) if jnp.ndim(h) else h
    if bilinear:
        a0 = jnp.maximum(1.0 - jnp.abs(s0), 0.0)
        a1 = jnp.maximum(1.0 - jnp.abs(s1), 0.0)
        w = jnp.repeat(a0, w1, axis=0) * jnp.concatenate([a1] * w0)
        wr = w
    elif layout.geometry == "axisym":
        r = jnp.repeat((i0.astype(dtype) + 0.5) * d0 + lo0, w1, axis=0)  # cell centres (r < 0 dropped)
        dz = jnp.concatenate([s1 * d1] * w0)
        a = _rows(points[:, 0], ns)
        rpos = jnp.maximum(r, 0.0)
        kk, kc = ring_kernel(kernel, rpos, dz, a, hh)
        keep = (r > 0).astype(dtype)
        # materialise the quadrature once (XLA would otherwise re-fuse it into every consumer)
        kk, kc = jax.lax.optimization_barrier((kk * rpos * keep, kc * rpos * keep))
        inv = _rows(1.0 / _sum_rows(kk), ns)
        w, wr = jax.lax.optimization_barrier((kk * inv, kc * inv))
    else:
        k = get_kernel(kernel)
        dx0 = jnp.repeat(s0 * d0, w1, axis=0)
        dx1 = jnp.concatenate([s1 * d1] * w0)
        rho2 = (dx0 * dx0 + dx1 * dx1) / (hh * hh)
        qd = jnp.sqrt(jnp.where(rho2 > 0, rho2, 1.0))
        qd = jnp.where(rho2 > 0, qd, 0.0)
        fk = jax.lax.optimization_barrier(k.f(qd, 2))
        w = jax.lax.optimization_barrier(fk * _rows(1.0 / _sum_rows(fk), ns))
        wr = w
    side0 = layout.boundary.axis_sides(0)
    side1 = layout.boundary.axis_sides(1)
    m0 = _mirror(i0, n0, side0[0], side0[1], centred=True, drop_axis=axis_drop)
    m1 = _mirror(i1, n1, side1[0], side1[1], centred=False)
    shape = (w0 * w1, points.shape[0])

    def outer(x0, x1):
        return (x0[:, None, :] * x1[None, :, :]).reshape(shape)

    flat = (m0[0][:, None, :] * (n1 + 1) + m1[0][None, :, :]).reshape(shape)
    qsign = outer(m0[1], m1[1])
    e0sign = outer(m0[2], m1[3])
    e1sign = outer(m0[3], m1[2])
    # phi_image = s0 (s1 phi + o1) + o0
    psign = outer(m0[4], m1[4])
    poff = (m0[4][:, None, :] * m1[5][None, :, :] + m0[5][:, None, :]).reshape(shape)
    return flat, w, wr, qsign, e0sign, e1sign, psign, poff


def deposit_values(points, values, h, layout, widths, kernel, stencil=None):
    """Mesh density (n0, n1 + 1): values (M,) spread with the kernel weights, per unit volume
    (2 pi r d0 d1 in axisym, d0 d1 in 2d). ``stencil``: a precomputed ``stencil_weights`` of points."""
    st = stencil_weights(points, layout, widths, h, kernel, bilinear=False) if stencil is None else stencil
    flat, w, _, qs = st[:4]
    n = layout.shape[0] * layout.shape[1]
    amt = (_rows(values, w.shape[0]) * w * qs).reshape(-1)
    cells = jnp.zeros((n,), amt.dtype).at[flat.reshape(-1)].add(amt, mode="promise_in_bounds").reshape(layout.shape)
    d0, d1 = layout.spacing
    gc, _ = _metric(layout)
    vol = gc * d0 * d1 * (2.0 * math.pi if layout.geometry == "axisym" else 1.0)
    return cells / jnp.asarray(vol, cells.dtype)[:, None]


def gather_weighted(values_flat, flat, w, sign, offset=None):
    """Stencil sums (M,): sum_s w_sm sign_sm (values_flat[flat_sm] + offset_sm) (mesh -> points;
    the stencil-major (S, M) arrays of ``stencil_weights``)."""
    v = values_flat.at[flat].get(mode="promise_in_bounds") * sign
    if offset is not None:
        v = v + offset
    return _sum_rows(v * w)


# ------------------------------------------------------------------------------------------------
# jitted pipelines
# ------------------------------------------------------------------------------------------------
def _pipeline(positions, charges, h, targets, target_h, *, layout, kernel, widths, twidths, bilinear,
              same=False):
    """(phi (M,), E (M, 2)) at the targets: both from one compiled pipeline (one compile per
    mesh and stencil, whichever the caller needs). same: the targets are the particles (one
    stencil for deposit and interpolation)."""
    sp = stencil_weights(positions, layout, widths, h, kernel, bilinear=False)
    rho = deposit_values(positions, charges, h, layout, widths, kernel, stencil=sp)
    phi = solve_modes(rho / EPS0, 0.0, layout)
    st = sp if same else stencil_weights(targets, layout, twidths, target_h, kernel, bilinear)
    flat, w, wr, _, e0s, e1s, ps, po = st
    e0, e1 = _gradient(phi, layout)
    pot = gather_weighted(phi.reshape(-1), flat, w, ps, po)
    e = jnp.stack([gather_weighted(e0.reshape(-1), flat, wr, e0s), gather_weighted(e1.reshape(-1), flat, w, e1s)],
                  axis=1)
    return pot, e


_pipeline_jit = jax.jit(_pipeline, static_argnames=("layout", "kernel", "widths", "twidths", "bilinear", "same"))


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------
def check_mesh_args(positions, charges, boundary, mesh, kernel, h, h_max, mask, name="positions"):
    """Validate and return (layout, kernel name, stencil widths)."""
    check_solver_support(boundary)
    check_particles(positions, charges, kernel, h, mask, dim=2, geometry=boundary.geometry,
                    kernels=MESH_KERNELS, name=name)
    boundary.check_mesh(mesh)
    layout = MeshLayout(boundary, tuple(int(m) for m in mesh))
    k = get_kernel(kernel)
    _, hmax = smoothing_bound(boundary, mesh, h, h_max)
    widths = stencil_width(layout, k.support * hmax)
    check_stencil(widths, layout.mesh, boundary.coords)
    boundary.check_contains(positions, name)
    return layout, k.name, widths


def _dtype(positions):
    return jnp.result_type(positions, float)


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------
def _at_particles(positions, charges, boundary, mesh, kernel, h, h_max, mask, geometry):
    """(potential (N,), field (N, d)) at the particles themselves (targets = sources)."""
    _check_geometry_arg(geometry, boundary)
    layout, kname, widths = check_mesh_args(positions, charges, boundary, mesh, kernel, h, h_max, mask)
    dt = _dtype(positions)
    pos = jnp.asarray(positions, dt)
    hh = jnp.asarray(h, dt)
    return _pipeline_jit(pos, jnp.asarray(masked(charges, mask), dt), hh, pos, hh, layout=layout, kernel=kname,
                         widths=widths, twidths=widths, bilinear=False, same=True)


def electric_field(positions, charges, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
                   h_max: Optional[float] = None, mask=None, geometry: Optional[str] = None):
    """Field at each particle, E (N, 2) [V/m], from the particles' charge and the electrodes.

    positions (N, 2) m ((r, z) rings in axisym, (x, y) lines in 2d; inside ``boundary.box``);
    charges (N,) C (C/m in 2d); kernel, h (scalar or (N,) m): the deposit / interpolation
    kernel; mesh (n0, n1) cells x intervals, spacing <= min h. The particle's own charge is on
    the mesh too: by the symmetric deposit / interpolation it exerts no force on itself in free
    space, only its images in the walls do. h_max: static bound on h (needed when h is traced).
    mask (N,) bool: dead particles carry no charge. Works under jit / vmap / grad.
    Geometries "1d" / "3d", and "2d" boxes without Dirichlet planes on both y sides (periodic,
    Neumann or mixed sides; all sides open = free space): the Cartesian solver
    ``jaxspark.field.mesh_box`` (cell-centred mesh, mesh = cells per coordinate, E (N, D)).
    """
    if _box.handles(boundary):
        _check_geometry_arg(geometry, boundary)
        return _box.electric_field(positions, charges, boundary=boundary, mesh=mesh, kernel=kernel, h=h, h_max=h_max,
                                   mask=mask, kernels=MESH_KERNELS)
    return _at_particles(positions, charges, boundary, mesh, kernel, h, h_max, mask, geometry)[1]


def electric_potential(positions, charges, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
                       h_max: Optional[float] = None, mask=None, geometry: Optional[str] = None):
    """Potential at each particle (N,) [V]: the kernel-weighted mesh potential (own charge and
    electrodes included; see ``electric_field``)."""
    if _box.handles(boundary):
        _check_geometry_arg(geometry, boundary)
        return _box.electric_potential(positions, charges, boundary=boundary, mesh=mesh, kernel=kernel, h=h,
                                       h_max=h_max, mask=mask, kernels=MESH_KERNELS)
    return _at_particles(positions, charges, boundary, mesh, kernel, h, h_max, mask, geometry)[0]


def _targets_args(targets, positions, layout, kname, h, target_h, h_max):
    t, _, hm = check_targets(targets, _dtype(positions), 2, layout.boundary, layout.mesh, target_h, h_max)
    if hm is None:
        return t, jnp.asarray(1.0, t.dtype), (2, 2), True
    return t, jnp.asarray(target_h, t.dtype), stencil_width(layout, get_kernel(kname).support * hm), False


def field_at(targets, positions, charges, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
             target_h=None, h_max: Optional[float] = None, mask=None, geometry: Optional[str] = None):
    """Field (M, 2) [V/m] at target points inside the box: bilinear interpolation of the mesh
    field, or the kernel-weighted sum with smoothing length ``target_h`` (as at particles)."""
    if _box.handles(boundary):
        _check_geometry_arg(geometry, boundary)
        return _box.field_at(targets, positions, charges, boundary=boundary, mesh=mesh, kernel=kernel, h=h,
                             target_h=target_h, h_max=h_max, mask=mask, kernels=MESH_KERNELS)
    _check_geometry_arg(geometry, boundary)
    layout, kname, widths = check_mesh_args(positions, charges, boundary, mesh, kernel, h, h_max, mask)
    t, th, tw, bil = _targets_args(targets, positions, layout, kname, h, target_h, h_max)
    dt = _dtype(positions)
    return _pipeline_jit(jnp.asarray(positions, dt), jnp.asarray(masked(charges, mask), dt), jnp.asarray(h, dt), t,
                         th, layout=layout, kernel=kname, widths=widths, twidths=tw, bilinear=bil)[1]


def potential_at(targets, positions, charges, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
                 target_h=None, h_max: Optional[float] = None, mask=None, geometry: Optional[str] = None):
    """Potential (M,) [V] at target points (see ``field_at``)."""
    if _box.handles(boundary):
        _check_geometry_arg(geometry, boundary)
        return _box.potential_at(targets, positions, charges, boundary=boundary, mesh=mesh, kernel=kernel, h=h,
                                 target_h=target_h, h_max=h_max, mask=mask, kernels=MESH_KERNELS)
    _check_geometry_arg(geometry, boundary)
    layout, kname, widths = check_mesh_args(positions, charges, boundary, mesh, kernel, h, h_max, mask)
    t, th, tw, bil = _targets_args(targets, positions, layout, kname, h, target_h, h_max)
    dt = _dtype(positions)
    return _pipeline_jit(jnp.asarray(positions, dt), jnp.asarray(masked(charges, mask), dt), jnp.asarray(h, dt), t,
                         th, layout=layout, kernel=kname, widths=widths, twidths=tw, bilinear=bil)[0]


def _check_geometry_arg(geometry, boundary):
    if geometry is not None and isinstance(boundary, Boundary) and geometry != boundary.geometry:
        raise ValueError(f"geometry: {geometry!r} differs from the Boundary's geometry {boundary.geometry!r}")


# --- mesh-level building blocks -------------------------------------------------------------------
def deposit(positions, values, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
            h_max: Optional[float] = None):
    """Density on the mesh (n0, n1 + 1) [values / m^3 in axisym (values per ring), / m^2 in 2d]:
    each particle's value spread with its kernel weights (see the module docstring; Cartesian
    boxes: the mesh shape, per m^D)."""
    if _box.handles(boundary):
        return _box.deposit(positions, values, boundary=boundary, mesh=mesh, kernel=kernel, h=h, h_max=h_max,
                            kernels=MESH_KERNELS)
    layout, kname, widths = check_mesh_args(positions, values, boundary, mesh, kernel, h, h_max, None)
    dt = _dtype(positions)
    return _deposit_jit(jnp.asarray(positions, dt), jnp.asarray(values, dt), jnp.asarray(h, dt), layout, widths, kname)


_deposit_jit = jax.jit(deposit_values, static_argnums=(3, 4, 5))


def helmholtz_solve(source, lam, *, boundary: Boundary, mesh):
    """phi (n0, n1 + 1) with (lap - lam^2) phi = -source on the box, the Boundary's side
    conditions (its Dirichlet values, in the units of phi; ``boundary.homogeneous()`` for zero).

    source (n0, n1 + 1) on the mesh points (``mesh_coordinates``; wall-node values unused);
    lam >= 0 [1/m] (traced allowed). lam = 0 is Poisson. Linear, differentiable in source and lam.
    """
    if _box.handles(boundary):
        return _box.helmholtz_solve(source, lam, boundary=boundary, mesh=mesh)
    check_solver_support(boundary)
    boundary.check_mesh(mesh)
    layout = MeshLayout(boundary, tuple(int(m) for m in mesh))
    src = check_source(source, layout.shape, "n0 cells, n1 + 1 nodes")
    check_screening(lam)
    lam = jnp.asarray(lam, src.dtype)
    return _solve_jit(src, lam * lam, layout)


_solve_jit = jax.jit(solve_modes, static_argnums=(2,))


def poisson_solve(rho, *, boundary: Boundary, mesh):
    """phi (n0, n1 + 1) [V] with lap phi = -rho / eps0 (rho C/m^3 on the mesh; electrodes at
    their potentials)."""
    return helmholtz_solve(jnp.asarray(rho) / EPS0, 0.0, boundary=boundary, mesh=mesh)


def mesh_field(phi, *, boundary: Boundary, mesh):
    """(E0, E1) = -grad phi on the mesh, each (n0, n1 + 1) [V/m] (second-order differences)."""
    if _box.handles(boundary):
        return _box.gradient(jnp.asarray(phi), _box.BoxLayout(boundary, tuple(int(m) for m in mesh)))
    layout = MeshLayout(boundary, tuple(int(m) for m in mesh))
    return _gradient(jnp.asarray(phi), layout)


def interpolate(values, points, *, boundary: Boundary, mesh, kind: str = "scalar", kernel: Optional[str] = None,
                h=None, h_max: Optional[float] = None):
    """Mesh values (n0, n1 + 1) at points (M, 2): bilinear (kernel None) or kernel-weighted with h.

    kind: "scalar" (a density-like field, even mirrors), "potential" (Dirichlet mirrors 2V - phi)."""
    if _box.handles(boundary):
        return _box.interpolate(values, points, boundary=boundary, mesh=mesh, kind=kind, kernel=kernel, h=h,
                                h_max=h_max)
    layout = MeshLayout(boundary, tuple(int(m) for m in mesh))
    pts = jnp.asarray(points)
    pts = pts.astype(jnp.result_type(pts, float))
    if kernel is None:
        widths, bil, hh = (2, 2), True, jnp.asarray(1.0, pts.dtype)
    else:
        hv = concrete(h)
        hm = float(np.max(hv)) if hv is not None else float(h_max)
        widths, bil, hh = stencil_width(layout, get_kernel(kernel).support * hm), False, jnp.asarray(h, pts.dtype)
    flat, w, _, qs, _, _, ps, po = stencil_weights(pts, layout, widths, hh, kernel, bil)
    v = jnp.asarray(values).reshape(-1)
    if kind == "potential":
        return gather_weighted(v, flat, w, ps, po)
    return gather_weighted(v, flat, w, jnp.abs(qs))
