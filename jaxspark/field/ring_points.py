"""The ring of 3-D kernel-softened point charges: potential and field by an azimuthal integral.

A unit ring of radius a at z0, each element a point charge smeared over the 3-D SPH kernel
(jaxspark.kernels.softened_charge(kernel, 3): phi = P(q)/h, E = h^-3 [M(q)/q^3] x_vec,
q = rho/h, exactly Coulomb for rho >= support h). At (r, z), with theta = phi_azimuth / 2,
u = (r - a)^2 + dz^2, c = 4 a r, v = u + c:

    rho^2(theta) = u + c sin^2(theta)
    phi  = (2/pi) int_0^{pi/2} P(rho/h)/h dtheta                              [1/m]
    E_r  = (2/pi) int_0^{pi/2} g(rho) (r - a + 2 a sin^2 theta) dtheta          [1/m^2]
    E_z  = (2/pi) int_0^{pi/2} g(rho) dz dtheta,   g = h^-3 M(q)/q^3            [1/m^2]

(units of Q/(4 pi eps0)). The range splits at theta_c, where rho = support h:
- near part, theta < theta_c: Gauss-Legendre on each polynomial piece of the kernel (the
  sub-intervals end where rho crosses a breakpoint of the kernel, so every piece is smooth);
- far part, theta > theta_c: the bare ring, in closed form by Carlson's symmetric integrals
  (psi = pi/2 - theta, Delta^2 = 1 - m sin^2 psi, m = c/v, S = sin psi_c, x_c = sin^2 theta_c,
  X = v x_c, Y = u + c x_c = rho_c^2):
      int dtheta/rho           = S R_F(X, Y, v)
      int dtheta/rho^3         = S R_F(X, Y, v)/v + (c/v) (S^3/3) R_D(X, v, Y)
      int sin^2psi dtheta/rho^3 = (S^3/3) R_D(X, v, Y)
  (rho^2 = v Delta^2, r - a cos(2 theta) = r + a - 2 a sin^2 psi). Where rho >= support h on the
  whole ring (x_c = 0) this is the complete bare ring.
The integrands are continuous at theta_c (the kernel is Coulomb there), so E = -grad phi and
the derivatives need no boundary terms; JAX differentiates the whole construction (jit, vmap,
grad, jvp). Finite on the particle's own ring; E_r = 0 on the axis.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..kernels import horner, laurent_value, softened_charge

__all__ = ["carlson_rf_rd", "kernel_ring_potential", "kernel_ring_field", "ring_nodes"]


def ring_nodes(dtype) -> int:
    """Gauss-Legendre nodes per kernel piece: 8 in float64, 5 in float32."""
    return 5 if jnp.dtype(dtype).itemsize <= 4 else 8


def _carlson_iterations(dtype) -> int:
    return 7 if jnp.dtype(dtype).itemsize <= 4 else 12


def _safe_sqrt(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def carlson_rf_rd(x, y, z, n_iter: int | None = None):
    """Carlson's R_F(x, y, z) and R_D(x, z, y) (the third argument of R_D is ``y``) by one shared
    duplication loop (Carlson, Numer. Algorithms 10, 13 (1995)); x >= 0, y > 0, z > 0."""
    n = _carlson_iterations(jnp.result_type(x, y, z)) if n_iter is None else n_iter
    acc = jnp.zeros_like(y)
    fac = 1.0
    one = 1.0 + 0.0 * y
    for i in range(n):
        sx = _safe_sqrt(x) if i == 0 else jnp.sqrt(x)
        sy, sz = jnp.sqrt(y), jnp.sqrt(z)
        # (each iterate used three times: materialised, or XLA:CPU re-expands the chain, 3^n)
        lam = _materialize(sx * sy + sy * sz + sz * sx, one)
        acc = _materialize(acc + fac / (sy * (y + lam)), one)
        fac = 0.25 * fac
        x, y, z = (_materialize(t + lam, 4.0 * one) for t in (x, y, z))
    # R_F: symmetric series about A = (x + y + z)/3
    a = (x + y + z) / 3.0
    ia = 1.0 / a
    dx, dy = 1.0 - x * ia, 1.0 - y * ia
    dz = -(dx + dy)
    e2 = dx * dy - dz * dz
    e3 = dx * dy * dz
    rf = (1.0 - e2 / 10.0 + e3 / 14.0 + e2 * e2 / 24.0 - 3.0 * e2 * e3 / 44.0) * jax.lax.rsqrt(a)
    # R_D(x, z; y): series about A = (x + z + 3 y)/5, y the distinguished argument
    ad = (x + z + 3.0 * y) / 5.0
    iad = 1.0 / ad
    X, Z = 1.0 - x * iad, 1.0 - z * iad
    Y = -(X + Z) / 3.0
    xz = X * Z
    e2 = xz - 6.0 * Y * Y
    e3 = (3.0 * xz - 8.0 * Y * Y) * Y
    e4 = 3.0 * (xz - Y * Y) * Y * Y
    e5 = xz * Y * Y * Y
    ser = (1.0 - 3.0 * e2 / 14.0 + e3 / 6.0 + 9.0 * e2 * e2 / 88.0 - 3.0 * e4 / 22.0
           - 9.0 * e2 * e3 / 52.0 + 3.0 * e5 / 26.0)
    rd = 3.0 * acc + fac * ser * iad * jax.lax.rsqrt(ad)
    return rf, rd


def _materialize(x, one):
    """x, computed once (``x / one``, one = 1 + 0 u): XLA:CPU duplicates cheap producers into
    every consumer fusion, but not through a floating division (see axisym._materialize)."""
    return x / one


def _piece_value(sc, pieces, k, q2):
    """Piece k of a softened-charge function at q2 = rho^2/h^2 (q2 inside that piece)."""
    piece = pieces[k]
    if k == 0:
        c = (0.0,) * piece.pmin + piece.coefs
        out = horner(c[0::2], q2)
        if len(c) > 1:
            pos = q2 > 0
            q = jnp.where(pos, q2 * jax.lax.rsqrt(jnp.where(pos, q2, 1.0)), 0.0)
            out = out + q * horner(c[1::2], q2)
        return out
    b2 = sc.breaks[k] ** 2
    q2 = jnp.where(q2 > b2, q2, b2)  # rounding at the piece's lower end
    y = jax.lax.rsqrt(q2)
    return laurent_value(piece, q2 * y, y)


def _angle(x):
    """theta = asin(sqrt(x)) for x in [0, 1], with finite derivatives at the ends."""
    inner = (x > 0) & (x < 1)
    xs = jnp.where(inner, x, 0.5)
    return jnp.where(x <= 0, 0.0, jnp.where(x >= 1, 0.5 * math.pi, jnp.arcsin(jnp.sqrt(xs))))


def _setup(r, z, a, z0, h, kernel):
    sc = softened_charge(kernel, 3)
    dt = jnp.result_type(r, z, a, z0, h, float)
    r, z, a, z0, h = jnp.broadcast_arrays(*(jnp.asarray(x, dt) for x in (r, z, a, z0, h)))
    dz = z - z0
    u = (r - a) ** 2 + dz * dz
    c = 4.0 * a * r
    cpos = c > 0
    cs = jnp.where(cpos, c, 1.0)

    def frac(b):  # sin^2 theta where rho = b h (0 if the ring is farther, 1 if wholly closer)
        R2 = (b * b) * h * h
        inside = u < R2
        return jnp.where(cpos, jnp.clip((R2 - u) / cs, 0.0, 1.0), jnp.where(inside, 1.0, 0.0))

    xs = [frac(b) for b in sc.breaks[1:]]
    return sc, dz, u, c, xs


def _near(sc, u, c, h, xs, n_nodes, with_field):
    """(2/pi) int over theta < theta_c of P/h, g and g sin^2 theta, piece by piece."""
    nodes, weights = np.polynomial.legendre.leggauss(n_nodes)
    ih = 1.0 / h
    ih2 = ih * ih
    lo = jnp.zeros_like(u)
    pot = jnp.zeros_like(u)
    g0 = jnp.zeros_like(u)
    g2 = jnp.zeros_like(u)
    one = 1.0 + 0.0 * u
    for k, x_hi in enumerate(xs):
        hi = _materialize(_angle(x_hi), one)
        half = _materialize(0.5 * (hi - lo), one)
        mid = _materialize(0.5 * (hi + lo), one)
        for t, w in zip(nodes, weights):
            s = jnp.sin(mid + half * float(t))
            s2 = s * s
            q2 = (u + c * s2) * ih2
            ww = half * float(w)
            if with_field:
                g = _materialize(_piece_value(sc, sc.force, k, q2) * ww, one)
                g0 = g0 + g
                g2 = g2 + g * s2
            else:
                pot = pot + _piece_value(sc, sc.pot, k, q2) * ww
        lo = hi
    scale = 2.0 / math.pi
    if with_field:
        return scale * g0 * ih * ih2, scale * g2 * ih * ih2
    return scale * pot * ih


def _far_terms(u, c, x_c):
    """Carlson forms of the bare ring beyond theta_c (see module docstring)."""
    v = u + c
    X = v * x_c
    Y = u + c * x_c
    S = _safe_sqrt(1.0 - x_c)
    ok = S > 0
    Ys = jnp.where(ok, Y, 1.0)
    vs = jnp.where(ok, v, 1.0)
    rf, rd = carlson_rf_rd(jnp.where(ok, X, 0.0), Ys, vs)
    return ok, S, rf, rd, vs


def kernel_ring_potential(r, z, a, z0, kernel: str, h, n_nodes: int | None = None):
    """phi at (r, z) of a unit ring at (a, z0) of 3-D ``kernel``-softened points, smoothing
    length h, in units of 1/(4 pi eps0)  [1/m]. Broadcasts."""
    sc, dz, u, c, xs = _setup(r, z, a, z0, h, kernel)
    n = ring_nodes(u.dtype) if n_nodes is None else n_nodes
    near = _near(sc, u, c, h, xs, n, with_field=False)
    ok, S, rf, _, _ = _far_terms(u, c, xs[-1])
    far = jnp.where(ok, (2.0 / math.pi) * S * rf, 0.0)
    return near + far


def kernel_ring_field(r, z, a, z0, kernel: str, h, n_nodes: int | None = None):
    """(E_r, E_z) at (r, z) of a unit ring at (a, z0) of 3-D ``kernel``-softened points,
    smoothing length h, in units of 1/(4 pi eps0)  [1/m^2]. Broadcasts."""
    sc, dz, u, c, xs = _setup(r, z, a, z0, h, kernel)
    r = jnp.broadcast_to(r, u.shape)
    a = jnp.broadcast_to(a, u.shape)
    n = ring_nodes(u.dtype) if n_nodes is None else n_nodes
    one = 1.0 + 0.0 * u
    g0, g2 = (_materialize(t, one) for t in _near(sc, u, c, h, xs, n, with_field=True))
    ok, S, rf, rd, vs = _far_terms(u, c, xs[-1])
    rf, rd = _materialize(rf, one), _materialize(rd, one)
    j2 = S * S * S / 3.0 * rd
    j0 = S * rf / vs + (c / vs) * j2
    k = 2.0 / math.pi
    j0 = jnp.where(ok, k * j0, 0.0)
    j2 = jnp.where(ok, k * j2, 0.0)
    # near: g (r - a + 2 a sin^2 theta); far: (r + a) / rho^3 - 2 a sin^2 psi / rho^3
    er = (r - a) * g0 + 2.0 * a * g2 + (r + a) * j0 - 2.0 * a * j2
    ez = dz * (g0 + j0)
    return er, ez
