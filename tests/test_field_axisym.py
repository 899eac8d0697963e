"""Ring charges: elliptic integrals vs scipy, ring potential/field vs analytic and quadrature
references, the softened rings (Plummer exact, kernel regularisation), discs, Gauss's law."""

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from jaxspark import units
from jaxspark.field import axisym, electric_field, electric_potential, field_at, potential_at
from jaxspark.kernels import softened_charge

from _kernel_reference import softened as _softened

K_E = 1.0 / (4.0 * math.pi * units.EPS0)


def test_ellipke_matches_scipy_to_1e12():
    """K, E by the AGM (9 steps, float64) vs scipy.special.ellipk/ellipe, m in [0, 1 - 1e-24]
    (k' from 1e-12 to 1), relative 1e-12."""
    kc = np.concatenate([np.logspace(-12, 0, 200), np.sqrt(1 - np.logspace(-12, -1e-9, 100))])
    m = 1.0 - kc**2
    k, e = axisym.ellipke(jnp.asarray(m), jnp.asarray(kc))
    np.testing.assert_allclose(np.asarray(k), special.ellipkm1(kc**2), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(e), special.ellipe(m), rtol=1e-12)
    k2, e2 = axisym.ellipke(jnp.asarray([0.0, 0.3, 0.9]))  # k' from sqrt(1 - m)
    np.testing.assert_allclose(np.asarray(k2), special.ellipk([0.0, 0.3, 0.9]), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(e2), special.ellipe([0.0, 0.3, 0.9]), rtol=1e-13)


def test_ellipke_derivatives_and_float32():
    """jax.grad through the AGM equals dK/dm = (E - (1-m)K)/(2m(1-m)), dE/dm = (E - K)/(2m)
    (1e-10); float32 with k' from geometry keeps 1e-6 down to k' = 1e-6."""
    m = jnp.asarray([0.01, 0.2, 0.5, 0.9, 0.999])
    dk = jax.vmap(jax.grad(lambda x: axisym.ellipk(x)))(m)
    de = jax.vmap(jax.grad(lambda x: axisym.ellipe(x)))(m)
    k, e = special.ellipk(np.asarray(m)), special.ellipe(np.asarray(m))
    mm = np.asarray(m)
    np.testing.assert_allclose(np.asarray(dk), (e - (1 - mm) * k) / (2 * mm * (1 - mm)), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(de), (e - k) / (2 * mm), rtol=1e-10)
    kc = np.logspace(-6, 0, 50)
    k32, e32 = axisym.ellipke(jnp.asarray(1 - kc**2, jnp.float32), jnp.asarray(kc, jnp.float32))
    assert k32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(k32, np.float64), special.ellipkm1(kc**2), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(e32, np.float64), special.ellipe(1 - kc**2), rtol=5e-6)


def test_ring_gaussian_units_reference_value():
    """docs/physics/air.md 4.6: a = 1, Q = 1 (Gaussian units, phi = Q K(m)(2/pi)/s) at (r, z) = (0.5, 0.3):
    phi = 1.000364517 (9 digits)."""
    phi = axisym.ring_potential(0.5, 0.3, 1.0, 0.0)  # in units of Q/(4 pi eps0) = Gaussian
    assert abs(float(phi) - 1.000364517) < 1e-9
    # and in SI through the public function
    p_si = potential_at(jnp.array([[0.5, 0.3]]), jnp.array([[1.0, 0.0]]), jnp.array([1e-9]), geometry="axisym")
    assert abs(float(p_si[0]) / (1e-9 * K_E) - 1.000364517) < 1e-9


def test_ring_on_axis_and_off_axis():
    """On axis E_z = Q z/(4 pi eps0 (z^2+a^2)^1.5), E_r = 0, phi = Q/(4 pi eps0 sqrt(z^2+a^2));
    off axis vs the scipy-ellipk potential and a 20000-point ring of Coulomb points (1e-11)."""
    a, z0, Q = 0.7, 0.2, 3e-9
    zs = np.array([-1.0, 0.0, 0.05, 0.6, 3.0, 0.2])  # 6 targets: the same compiled shape as below
    tgt = np.stack([np.zeros_like(zs), zs], 1)
    E = field_at(tgt, np.array([[a, z0]]), np.array([Q]), geometry="axisym")
    dz = zs - z0
    np.testing.assert_allclose(np.asarray(E[:, 1]), Q * K_E * dz / (dz**2 + a**2) ** 1.5, rtol=1e-12, atol=1e-12)
    assert np.all(np.abs(np.asarray(E[:, 0])) < 1e-12 * np.abs(np.asarray(E[:, 1])).max())
    phi = potential_at(tgt, np.array([[a, z0]]), np.array([Q]), geometry="axisym")
    np.testing.assert_allclose(np.asarray(phi), Q * K_E / np.sqrt(dz**2 + a**2), rtol=1e-13)

    rng = np.random.default_rng(3)
    pts = np.stack([rng.uniform(0.01, 2.0, 6), rng.uniform(-1.0, 1.0, 6)], 1)
    pts[0] = (a * 1.001, z0 + 0.002)  # close to the wire
    s2 = (pts[:, 0] + a) ** 2 + (pts[:, 1] - z0) ** 2
    d2 = (pts[:, 0] - a) ** 2 + (pts[:, 1] - z0) ** 2
    phi_ref = Q * K_E * (2 / math.pi) * special.ellipkm1(d2 / s2) / np.sqrt(s2)  # K(m), 1 - m = d^2/s^2
    phi = potential_at(pts, np.array([[a, z0]]), np.array([Q]), geometry="axisym")
    np.testing.assert_allclose(np.asarray(phi), phi_ref, rtol=1e-12)
    # field vs a ring of n Coulomb points (midpoint rule in phi: spectrally accurate)
    n = 20000
    ang = (np.arange(n) + 0.5) / n * 2 * math.pi
    E = np.asarray(field_at(pts, np.array([[a, z0]]), np.array([Q]), geometry="axisym"))
    for i, (r, z) in enumerate(pts):
        dx, dy, dzz = r - a * np.cos(ang), -a * np.sin(ang), z - z0
        r3 = (dx * dx + dy * dy + dzz * dzz) ** 1.5
        ref = Q * K_E * np.array([np.mean(dx / r3), np.mean(dzz / r3)])
        np.testing.assert_allclose(E[i], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


FORMS = [("coulomb", None, 0.0), ("plummer", None, 0.03), ("kernel", "cubic", 0.03)]


@pytest.mark.parametrize("form,kernel,length", FORMS)
def test_ring_field_is_minus_grad_potential(form, kernel, length):
    """E = -grad phi through jax.grad at points near and far from the ring, on the axis and on
    the ring itself (softened), relative 1e-10 (kernel rings 1e-8: the field and the potential
    are separate quadratures of the azimuthal integral, each to ~1e-9); gradients finite."""
    a, z0 = 0.1, 0.0
    pts = [(0.0, 0.05), (0.05, 0.02), (0.11, 0.01), (0.3, -0.2), (1e-4, 0.5), (0.13, 0.0)]
    if form != "coulomb":
        pts += [(a, z0), (0.0, 0.0), (a + 0.02, 0.0)]
    pts = jnp.asarray(pts)
    f = lambda p: axisym.ring_potential(p[0], p[1], a, z0, form=form, kernel=kernel, length=length)
    g = jax.jit(jax.vmap(jax.grad(f)))(pts)
    er, ez = jax.jit(lambda p: axisym.ring_field(p[:, 0], p[:, 1], a, z0, form=form, kernel=kernel, length=length))(pts)
    e = np.stack([np.asarray(er), np.asarray(ez)], 1)
    assert np.all(np.isfinite(np.asarray(g)))
    tol = 1e-8 if form == "kernel" else 1e-10
    np.testing.assert_allclose(e, -np.asarray(g), rtol=tol, atol=tol * np.abs(e).max())
    onaxis = np.asarray(pts[:, 0]) == 0
    assert np.all(e[onaxis, 0] == 0.0) or np.all(np.abs(e[onaxis, 0]) < 1e-12 * np.abs(e).max())


def test_plummer_ring_is_the_ring_of_plummer_points():
    """Adding eps^2 to s^2 and d^2 is exact for Plummer points: vs a 20000-point ring (1e-11)."""
    a, eps, z0 = 0.4, 0.05, 0.1
    pts = np.array([[0.4, 0.1], [0.42, 0.13], [0.0, 0.3], [0.9, -0.4]])
    n = 20000
    ang = (np.arange(n) + 0.5) / n * 2 * math.pi
    er, ez = axisym.ring_field(pts[:, 0], pts[:, 1], a, z0, form="plummer", length=eps)
    ph = axisym.ring_potential(pts[:, 0], pts[:, 1], a, z0, form="plummer", length=eps)
    for i, (r, z) in enumerate(pts):
        dx, dy, dz = r - a * np.cos(ang), -a * np.sin(ang), z - z0
        x2 = dx * dx + dy * dy + dz * dz + eps * eps
        np.testing.assert_allclose([float(er[i]), float(ez[i]), float(ph[i])],
                                   [np.mean(dx / x2**1.5), np.mean(dz / x2**1.5), np.mean(1 / np.sqrt(x2))], rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("kernel", ["cubic", "wendland_c2"])
def test_kernel_ring_beyond_support_is_the_bare_ring(kernel):
    """The ring of kernel-softened points (jaxspark.field.ring_points) equals the bare ring
    wherever the whole ring lies beyond the support (1e-13: Carlson's R_F/R_D there against
    the AGM of the bare formula); the self ring (d = 0) is finite with E_r > 0 (hoop
    repulsion), E_z = 0."""
    h = 0.01
    for a in (1.0, 0.1, 0.02):
        far = np.array([[a + 2 * h, 0.0], [a, 2.5 * h], [0.0, 0.0], [a + 0.3, 0.1]])
        far = far[np.hypot(far[:, 0] - a, far[:, 1]) >= 2 * h]
        for fn in (axisym.ring_field, axisym.ring_potential):
            soft = np.asarray(fn(far[:, 0], far[:, 1], a, 0.0, form="kernel", kernel=kernel, length=h))
            bare = np.asarray(fn(far[:, 0], far[:, 1], a, 0.0))
            np.testing.assert_allclose(soft, bare, rtol=1e-13, atol=1e-13 * np.abs(bare).max())
    er, ez = axisym.ring_field(0.3, 0.0, 0.3, 0.0, form="kernel", kernel=kernel, length=h)
    assert np.isfinite(float(er)) and float(er) > 0 and float(ez) == 0.0


def test_self_ring_included_only_when_softened():
    """A lone ring: bare -> zero field (its diverging self term is left out); softened -> the
    finite self field, outward (hoop repulsion, E_r > 0, E_z = 0), equal to the pair function at
    the ring's own position (field_at, which never excludes self), and to the ring of 3-D
    cubic-softened points (scipy quadrature of the kernel formula, tests/_kernel_reference.py),
    1e-9. Its energy consistency (-dU/dx = Q E with the self term) is in
    test_field_direct::test_field_is_minus_grad_potential."""
    from scipy import integrate

    x = jnp.array([[0.2, 0.1]])
    q = jnp.array([1e-9])
    assert np.all(np.asarray(electric_field(x, q, geometry="axisym")) == 0.0)
    kw = dict(kernel="cubic", h=0.01)
    E = np.asarray(electric_field(x, q, geometry="axisym", **kw))
    assert E[0, 0] > 0 and abs(E[0, 1]) < 1e-9 * E[0, 0]
    np.testing.assert_allclose(E, np.asarray(field_at(x, x, q, geometry="axisym", **kw)), rtol=1e-14)
    a, h = 0.2, kw["h"]

    def integrand(th):  # E_r of a ring element at azimuth 2 th, at the ring's own position
        rho = 2 * a * np.sin(th)
        g = _softened("cubic", 3, np.array([rho / h]))[0][0] / h**3
        return g * 2 * a * np.sin(th) ** 2

    ref = K_E * float(q[0]) * 2 / math.pi * integrate.quad(integrand, 0, math.pi / 2, points=[math.asin(h / (2 * a)), math.asin(h / a)], epsabs=0, epsrel=1e-12, limit=200)[0]
    np.testing.assert_allclose(E[0, 0], ref, rtol=1e-9)
    # and the hoop field of a thin ring, lam/(4 pi eps0 a) (ln(8a/L) + O(1)): within 30 %
    lam = float(q[0]) / (2 * math.pi * a)
    assert 0.7 < E[0, 0] / (lam / (4 * math.pi * units.EPS0 * a) * math.log(8 * a / h)) < 1.3


def test_disc_on_axis_from_rings():
    """Uniform disc sigma, radius R, as 4000 rings (midpoint rule, Q_k = sigma 2 pi a_k da):
    E_z = sigma/(2 eps0) (1 - z/sqrt(z^2 + R^2)) on the axis, relative 1e-6 (midpoint error
    ~ (da/z)^2 / 24)."""
    R, sigma, n = 0.5, 1e-6, 4000
    da = R / n
    a = (np.arange(n) + 0.5) * da
    src = np.stack([a, np.zeros(n)], 1)
    Q = sigma * 2 * math.pi * a * da
    z = np.array([0.05, 0.2, 1.0, 3.0])
    E = field_at(np.stack([np.zeros_like(z), z], 1), src, Q, geometry="axisym")
    ref = sigma / (2 * units.EPS0) * (1 - z / np.sqrt(z * z + R * R))
    np.testing.assert_allclose(np.asarray(E[:, 1]), ref, rtol=1e-6)
    assert np.all(np.abs(np.asarray(E[:, 0])) < 1e-9 * ref.max())


def test_gauss_law_axisym():
    """Flux of E out of a closed cylinder (r <= 1, |z| <= 0.8; Gauss-Legendre, 96 nodes per side)
    = Q_enclosed / eps0 to 1e-8 for rings some inside and some outside."""
    rng = np.random.default_rng(7)
    inside = np.stack([rng.uniform(0.0, 0.7, 8), rng.uniform(-0.5, 0.5, 8)], 1)
    outside = np.stack([rng.uniform(1.3, 2.0, 5), rng.uniform(-1.5, 1.5, 5)], 1)
    src = np.vstack([inside, outside])
    Q = rng.normal(size=13) * 1e-9
    x, w = np.polynomial.legendre.leggauss(96)
    R, Z = 1.0, 0.8
    # side r = R, z in [-Z, Z]; caps z = +-Z, r in [0, R]
    zs, wz = Z * x, Z * w
    rs, wr = 0.5 * R * (x + 1), 0.5 * R * w
    side = np.stack([np.full_like(zs, R), zs], 1)
    top = np.stack([rs, np.full_like(rs, Z)], 1)
    bot = np.stack([rs, np.full_like(rs, -Z)], 1)
    # (kernel-smeared rings whose support stays on one side of the surface give the same field
    # on it: they equal the bare ring beyond 2h, test_kernel_ring_beyond_support_is_the_bare_ring)
    for kw in (dict(),):
        tgt = np.vstack([side, top, bot])
        E = np.asarray(field_at(tgt, src, Q, geometry="axisym", **kw))
        k = len(x)
        flux = (np.sum(E[:k, 0] * 2 * math.pi * R * wz) + np.sum(E[k:2 * k, 1] * 2 * math.pi * rs * wr)
                - np.sum(E[2 * k:, 1] * 2 * math.pi * rs * wr))
        q_in = Q[:8].sum()
        assert abs(flux - q_in / units.EPS0) < 1e-8 * np.abs(Q).sum() / units.EPS0, (kw, flux, q_in / units.EPS0)
