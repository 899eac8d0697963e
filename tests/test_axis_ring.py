"""The ring of 3-D kernel-softened points (jaxspark.field.ring_points, used by axisym for every
SPH kernel) against scipy's adaptive quadrature of the 3-D softened point charge over the ring,
written in Cartesian coordinates from the kernel formula (tests/_kernel_reference.py), at
a / h in {0.1, 0.5, 1, 2} (and 20); float64 and float32; Carlson's R_F, R_D against scipy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special

from jaxspark.field import axisym, ring_points

from _kernel_reference import softened as _softened


def _ring_reference(kernel, r, z, a, h):
    """(phi, E_r, E_z) of a unit ring of softened points (units of 1/(4 pi eps0)): the mean over
    the azimuth of the 3-D point field at (r, 0, z) from (a cos t, a sin t, 0)."""

    def point(t, comp):
        dx, dy = r - a * math.cos(t), -a * math.sin(t)
        rho = math.sqrt(dx * dx + dy * dy + z * z)
        g, p = (float(v[0]) for v in _softened(kernel, 3, np.array([rho / h])))
        return (p / h, g / h**3 * dx, g / h**3 * z)[comp]

    # azimuths where rho crosses h and 2h (the kernel's breakpoints), for scipy's subdivision
    u, c = (r - a) ** 2 + z * z, 4 * a * r
    pts = [2 * math.asin(math.sqrt((b * b * h * h - u) / c)) for b in (1.0, 2.0)
           if c > 0 and 0 < b * b * h * h - u < c]
    return [integrate.quad(point, 0, math.pi, args=(k,), points=pts or None, epsabs=0,
                           epsrel=1e-12, limit=400)[0] / math.pi for k in range(3)]


def _targets(a, h):
    """The ring itself, points inside and at the edge of the support, on the axis, far away."""
    return [(a, 0.0), (a + 0.3 * h, 0.2 * h), (a + 0.9 * h, 0.5 * h), (0.5 * a, h),
            (a + 1.5 * h, 0.3 * h), (0.0, 0.7 * h), (a + 1.99 * h, 0.0), (a + 3 * h, h)]


@pytest.mark.parametrize("kernel", ["cubic", "wendland_c2"])
@pytest.mark.parametrize("a_over_h", [0.1, 0.5, 1.0, 2.0, 20.0])
def test_kernel_ring_matches_quadrature_of_softened_points(kernel, a_over_h):
    """float64: potential to 1e-7 relative, field to 1e-6 of |E| (observed <= 6e-8 for the
    cubic: 8 Gauss-Legendre nodes per kernel piece); E_r = 0 on the axis."""
    h = 0.01
    a = a_over_h * h
    t = np.array(_targets(a, h))
    phi = np.asarray(axisym.ring_potential(t[:, 0], t[:, 1], a, 0.0, form="kernel", kernel=kernel, length=h))
    er, ez = (np.asarray(v) for v in axisym.ring_field(t[:, 0], t[:, 1], a, 0.0, form="kernel",
                                                          kernel=kernel, length=h))
    for i, (r, z) in enumerate(t):
        p_ref, er_ref, ez_ref = _ring_reference(kernel, r, z, a, h)
        scale = math.hypot(er_ref, ez_ref)
        assert abs(phi[i] / p_ref - 1) < 1e-7, (r, z, phi[i], p_ref)
        assert abs(er[i] - er_ref) < 1e-6 * scale and abs(ez[i] - ez_ref) < 1e-6 * scale, (r, z)
        if r == 0.0:
            assert abs(er[i]) < 1e-12 * scale


def test_kernel_ring_float32():
    """float32 inputs: 5 nodes per piece and 7 Carlson steps, field within 3e-4 of |E| and
    potential within 1e-4 of the float64 reference quadrature (observed <= 7e-5)."""
    h = 0.01
    for a_over_h in (0.1, 1.0, 2.0):
        a = a_over_h * h
        t = np.array(_targets(a, h), np.float32)
        args = (jnp.asarray(t[:, 0]), jnp.asarray(t[:, 1]), jnp.float32(a), jnp.float32(0.0))
        phi = axisym.ring_potential(*args, form="kernel", kernel="cubic", length=jnp.float32(h))
        er, ez = axisym.ring_field(*args, form="kernel", kernel="cubic", length=jnp.float32(h))
        assert phi.dtype == jnp.float32 and er.dtype == jnp.float32
        for i, (r, z) in enumerate(t):
            p_ref, er_ref, ez_ref = _ring_reference("cubic", float(r), float(z), a, h)
            scale = math.hypot(er_ref, ez_ref)
            assert abs(float(phi[i]) / p_ref - 1) < 1e-4
            assert abs(float(er[i]) - er_ref) < 3e-4 * scale and abs(float(ez[i]) - ez_ref) < 3e-4 * scale


def test_carlson_matches_scipy():
    """R_F(x, y, z) and R_D(x, z, y) (y distinguished) vs scipy.special.elliprf/elliprd, 1e-14,
    including x = 0 and very disparate arguments (the near-wire bare ring)."""
    args = np.array([[0.3, 1.7, 0.02], [0.0, 1e-14, 1.0], [0.0, 1.0, 1e-10], [2.0, 2.0, 2.0],
                     [1e-6, 3.0, 7.0], [0.0, 0.5, 0.5]])
    rf, rd = ring_points.carlson_rf_rd(*(jnp.asarray(args[:, k]) for k in range(3)))
    np.testing.assert_allclose(np.asarray(rf), special.elliprf(args[:, 0], args[:, 1], args[:, 2]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(rd), special.elliprd(args[:, 0], args[:, 2], args[:, 1]), rtol=1e-13)


def test_kernel_ring_derivatives_jit_vmap():
    """jax.grad of E_r + E_z w.r.t. (r, z, a, h) equals central differences (1e-6) inside the
    support, on the ring itself and across the support edge; vmap of grad equals the loop."""
    h = 0.01

    def f(p):
        er, ez = axisym.ring_field(p[0], p[1], p[2], 0.0, form="kernel", kernel="cubic", length=p[3])
        return er + 0.7 * ez

    pts = jnp.array([[0.015, 0.002, 0.01, h], [0.01, 0.0, 0.01, h], [0.003, 0.004, 0.001, h],
                     [0.031, 0.001, 0.012, h], [0.02, 0.019, 0.02, h]])
    g = jax.jit(jax.vmap(jax.grad(f)))(pts)
    assert np.all(np.isfinite(np.asarray(g)))
    fj = jax.jit(f)
    for i in range(pts.shape[0]):
        for k in range(4):
            eps = 1e-7 * float(pts[i, k]) if float(pts[i, k]) != 0 else 1e-9
            fd = (float(fj(pts[i].at[k].add(eps))) - float(fj(pts[i].at[k].add(-eps)))) / (2 * eps)
            assert abs(float(g[i, k]) - fd) <= 1e-6 * float(jnp.max(jnp.abs(g[i]))), (i, k)
        np.testing.assert_allclose(np.asarray(g[i]), np.asarray(jax.grad(f)(pts[i])), rtol=1e-9)
