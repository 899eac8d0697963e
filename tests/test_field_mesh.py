"""Particle-mesh field in a bounded box (jaxspark.field.mesh, .boundary) against independent
references: image series, a Fourier-Bessel series, free-space Green's functions, the direct ring
sum; convergence order; jit / vmap / grad; input validation."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate, special

import jaxspark.field as jf
from jaxspark.field import Boundary, mesh as fm
from jaxspark.kernels import get_kernel
from jaxspark.units import EPS0

K_E = 1.0 / (4.0 * math.pi * EPS0)


# ------------------------------------------------------------------------------------------------
# independent references (numpy / scipy only)
# ------------------------------------------------------------------------------------------------
def image_series_phi(r, z, z0, q, gap, n_images=20000):
    """Point charge q on the axis at z0 between grounded planes z = 0 and z = gap (images)."""
    n = np.arange(-n_images, n_images + 1)[:, None]
    zp, zm = 2 * n * gap + z0, 2 * n * gap - z0
    r, z = np.asarray(r)[None, :], np.asarray(z)[None, :]
    return q * K_E * np.sum(1 / np.sqrt(r**2 + (z - zp) ** 2) - 1 / np.sqrt(r**2 + (z - zm) ** 2), axis=0)


def image_series_field(r, z, z0, q, gap, n_images=20000):
    n = np.arange(-n_images, n_images + 1)[:, None]
    r, z = np.asarray(r)[None, :], np.asarray(z)[None, :]
    er = np.zeros(r.shape[1])
    ez = np.zeros(r.shape[1])
    for zc, s in ((2 * n * gap + z0, 1.0), (2 * n * gap - z0, -1.0)):
        d3 = (r**2 + (z - zc) ** 2) ** 1.5
        er += s * np.sum(r / d3, axis=0)
        ez += s * np.sum((z - zc) / d3, axis=0)
    return q * K_E * er, q * K_E * ez


def fourier_bessel_phi(r, z, a, z0, q, gap, radius, n_modes=600):
    """Thin rings (a, z0) of charges q between grounded planes z = 0, gap, inside a Neumann
    cylinder of the given radius: sum_m Q/(pi eps0 gap) sin(k z0) sin(k z) I0(k r<) [K0(k r>) +
    K1(k R)/I1(k R) I0(k r>)], k = m pi / gap (scaled Bessels, no overflow). r, z (M,);
    a, z0, q (S,)."""
    k = (np.pi / gap) * np.arange(1, n_modes + 1)[:, None, None]
    r, z = np.asarray(r)[None, :, None], np.asarray(z)[None, :, None]
    a, z0, q = (np.asarray(x)[None, None, :] for x in (a, z0, q))
    rl, rg = np.minimum(r, a), np.maximum(r, a)
    c = special.kve(1, k * radius) / special.ive(1, k * radius)
    radial = special.ive(0, k * rl) * (special.kve(0, k * rg) * np.exp(k * (rl - rg))
                                       + c * special.ive(0, k * rg) * np.exp(k * (rl + rg - 2 * radius)))
    terms = np.sin(k * z0) * np.sin(k * z) * radial * q
    return np.sum(terms, axis=(0, 2)) / (np.pi * EPS0 * gap)


def planes(radius, gap, v_lo=0.0, v_hi=0.0, wall="neumann"):
    return Boundary("axisym", ((0.0, radius), (0.0, gap)), {"r_max": wall, "z_min": v_lo, "z_max": v_hi})


def ring_targets(centre, dmin, dmax, n, seed=0, box=None):
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, 4 * n)
    d = rng.uniform(dmin, dmax, 4 * n)
    r = centre[0] + d * np.cos(ang)
    z = centre[1] + d * np.sin(ang)
    ok = r >= 0
    if box is not None:
        ok &= (r <= box[0]) & (z >= 0) & (z <= box[1])
    return np.stack([r[ok], z[ok]], axis=1)[:n]


# ------------------------------------------------------------------------------------------------
# point charge between grounded planes
# ------------------------------------------------------------------------------------------------
GAP, H, Q = 1e-2, 1e-3, 1e-12


@functools.lru_cache(maxsize=None)
def _point_charge_errors(nz, radius_factor=3.0, n_targets=60):
    radius = radius_factor * GAP
    b = planes(radius, GAP)
    z0 = 0.5 * GAP
    rng = np.random.default_rng(0)
    ang = rng.uniform(0, np.pi, n_targets)
    d = rng.uniform(2 * H, 4.5 * H, n_targets)  # > 2h from the charge
    tg = np.stack([np.abs(d * np.sin(ang)), z0 + d * np.cos(ang)], axis=1)
    pos, q = np.array([[0.0, z0]]), np.array([Q])
    mesh = (int(radius_factor * nz), nz)
    phi = np.asarray(fm.potential_at(tg, pos, q, boundary=b, mesh=mesh, kernel="cubic", h=H))
    e = np.asarray(fm.field_at(tg, pos, q, boundary=b, mesh=mesh, kernel="cubic", h=H))
    ref = image_series_phi(tg[:, 0], tg[:, 1], z0, Q, GAP)
    er, ez = image_series_field(tg[:, 0], tg[:, 1], z0, Q, GAP)
    ephi = np.max(np.abs(phi - ref) / np.abs(ref))
    efield = np.max(np.hypot(e[:, 0] - er, e[:, 1] - ez) / np.hypot(er, ez))
    return ephi, efield


def test_point_charge_between_grounded_planes_vs_images():
    """On-axis point charge (cubic kernel h = gap/10) between grounded planes, Neumann wall at
    3 gaps; potential and field at 2h-4.5h from the charge vs the image series. h/dz = 12.8:
    measured max relative 6.6e-4 (phi), 2.2e-3 (E); second order (see the slow test)."""
    ephi, efield = _point_charge_errors(128)
    assert ephi < 1.0e-3
    assert efield < 3.0e-3


@pytest.mark.slow
def test_point_charge_between_grounded_planes_1e4():
    """Same at h/dz = 51 (a 1536 x 512 mesh): potential within 1e-4 (measured 3.9e-5), field
    within 1.5e-4 (measured 1.2e-4; the bilinear field interpolation near the axis)."""
    ephi, efield = _point_charge_errors(512)
    assert ephi < 1.0e-4
    assert efield < 1.5e-4


def test_second_order_convergence():
    """Halving the spacing divides the point-charge error by ~4 (observed order >= 1.7 over
    h/dz = 3.2, 6.4, 12.8 for the potential and the field)."""
    errs = np.array([_point_charge_errors(nz) for nz in (32, 64, 128)])
    orders = np.log2(errs[:-1] / errs[1:])
    assert np.all(np.mean(orders, axis=0) >= 1.7), orders


# ------------------------------------------------------------------------------------------------
# electrodes alone; ring near a Neumann wall
# ------------------------------------------------------------------------------------------------
def test_uniform_field_between_planes_exact():
    """No charge, planes at 0 V and 10 kV over 1 cm, Neumann outer wall: E = (0, -1e6) V/m at
    every particle and target (to round-off), phi linear in z; Boundary.uniform_field agrees."""
    b = planes(5e-3, 1e-2, 0.0, 1e4)
    rng = np.random.default_rng(1)
    pos = np.stack([rng.uniform(0, 5e-3, 50), rng.uniform(0, 1e-2, 50)], axis=1)
    q = np.zeros(50)
    e = np.asarray(jf.electric_field(pos, q, method="mesh", boundary=b, mesh=(20, 40), kernel="cubic", h=3e-4))
    np.testing.assert_allclose(e[:, 1], -1e6, rtol=1e-10)
    np.testing.assert_allclose(e[:, 0], 0.0, atol=1e-10 * 1e6)
    phi = np.asarray(jf.potential_at(pos, pos, q, boundary=b, mesh=(20, 40), kernel="cubic", h=3e-4))
    np.testing.assert_allclose(phi, 1e4 * pos[:, 1] / 1e-2, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(b.uniform_field(), [0.0, -1e6])


def test_ring_near_neumann_wall_vs_fourier_bessel():
    """A ring 3h from the Neumann wall at R between grounded planes: mesh potential at 2.5h-6h
    from it vs the Fourier-Bessel series of the
    thin ring (the ring of kernel-smeared points is exactly the thin ring beyond 2h), h/d = 8."""
    gap = radius = 1e-2
    h = 5e-4
    a, z0 = radius - 3 * h, 0.45 * gap
    b = planes(radius, gap)
    tg = ring_targets((a, z0), 2.5 * h, 6 * h, 30, box=(radius, gap))
    phi = np.asarray(fm.potential_at(tg, np.array([[a, z0]]), np.array([Q]), boundary=b, mesh=(160, 160),
                                     kernel="cubic", h=h))
    ref = fourier_bessel_phi(tg[:, 0], tg[:, 1], [a], [z0], [Q], gap, radius)
    err = np.max(np.abs(phi - ref) / np.abs(ref))
    print("measured", err)
    assert err < 3e-3, err
    # the wall matters here: the free-space-in-r answer (no wall) differs by much more
    far = fourier_bessel_phi(tg[:, 0], tg[:, 1], [a], [z0], [Q], gap, 10 * radius)
    assert np.max(np.abs(far - ref) / np.abs(ref)) > 10 * err


# ------------------------------------------------------------------------------------------------
# far from walls: the direct ring sum
# ------------------------------------------------------------------------------------------------
def test_large_box_matches_direct_ring_sum():
    """Neutral cluster of 16 rings (h = 0.2 mm, a up to 2 mm) mid-way in a 4 cm box: the mesh
    field at points > 3h from every ring equals jaxspark.field's direct ring sum (free space)
    to the mesh accuracy: h/d = 3, measured median 4.0e-3, max 2.6e-2 of the rms |E| (a 4 cm box
    at h/d = 3 and 6: median 2.5e-3 and 1.5e-3 of the local |E|)."""
    rng = np.random.default_rng(3)
    n = 16
    h = 2e-4
    gap = radius = 2e-2
    pos = np.stack([rng.uniform(0, 2e-3, n), 0.5 * gap + rng.uniform(-1e-3, 1e-3, n)], axis=1)
    q = rng.choice([-1.0, 1.0], n) * 1e-13
    q -= q.mean()
    cand = np.stack([rng.uniform(0, 4e-3, 400), 0.5 * gap + rng.uniform(-3e-3, 3e-3, 400)], axis=1)
    dmin = np.min(np.hypot(cand[:, None, 0] - pos[None, :, 0], cand[:, None, 1] - pos[None, :, 1]), axis=1)
    tg = cand[dmin > 3 * h][:60]
    b = planes(radius, gap)
    e_mesh = np.asarray(jf.field_at(tg, pos, q, method="mesh", boundary=b, mesh=(300, 300), kernel="cubic", h=h))
    e_dir = np.asarray(jf.field_at(tg, pos, q, geometry="axisym", kernel="cubic", h=h))
    rel = np.linalg.norm(e_mesh - e_dir, axis=1) / np.sqrt(np.mean(np.sum(e_dir**2, axis=1)))
    print("large box vs direct: median %.2e max %.2e" % (np.median(rel), np.max(rel)))
    assert np.median(rel) < 6e-3, np.median(rel)
    assert np.max(rel) < 4e-2, np.max(rel)


# ------------------------------------------------------------------------------------------------
# Helmholtz and photoionisation
# ------------------------------------------------------------------------------------------------
def _blob_form_factor(lam, h, kernel="cubic"):
    """int W3(r') sinh(lam r') / (lam r') dV' for the 3-D kernel: the exterior of a spherical
    source of unit strength gives F exp(-lam d) / (4 pi d)."""
    k = get_kernel(kernel)
    sig = k.sigma[2]
    g = lambda r: 4 * np.pi * r**2 * sig / h**3 * float(k.f(r / h, 3)) * np.sinh(lam * r) / (lam * r)
    return integrate.quad(g, 0, h, limit=200)[0] + integrate.quad(g, h, 2 * h, limit=200)[0]


def test_helmholtz_vs_free_space_green_function():
    """Unit on-axis kernel source, lam = 2e3 /m, grounded walls 10 decay lengths away: the
    solution at 2h-6h from the source equals F exp(-lam d) / (4 pi d) (F the kernel's form
    factor, scipy quad); measured max relative 1.2e-3 at h/d = 8."""
    lam, h = 2.0e3, 2.5e-4
    gap = radius = 1e-2
    b = planes(radius, gap).homogeneous()
    z0 = 0.5 * gap
    mesh = (320, 320)
    src = fm.deposit(np.array([[0.0, z0]]), np.array([1.0]), boundary=b, mesh=mesh, kernel="cubic", h=h)
    phi = fm.helmholtz_solve(src, lam, boundary=b, mesh=mesh)
    tg = ring_targets((0.0, z0), 2 * h, 6 * h, 40, seed=5)
    val = np.asarray(fm.interpolate(phi, tg, boundary=b, mesh=mesh, kind="potential"))
    d = np.hypot(tg[:, 0], tg[:, 1] - z0)
    ref = _blob_form_factor(lam, h) * np.exp(-lam * d) / (4 * np.pi * d)
    err = np.max(np.abs(val - ref) / ref)
    print("measured", err)
    assert err < 3e-3, err
    # lam = 0 reduces to Poisson: charge Q gives Q / (4 pi eps0 d) (Coulomb beyond 2h)
    phi0 = fm.poisson_solve(src * Q, boundary=b, mesh=mesh)
    v0 = np.asarray(fm.interpolate(phi0, tg, boundary=b, mesh=mesh, kind="potential"))
    ref0 = fourier_bessel_phi(tg[:, 0], tg[:, 1], [0.0], [z0], [Q], gap, radius)
    assert np.max(np.abs(v0 - ref0) / ref0) < 5e-3


def test_photoionisation_source_vs_three_green_functions():
    """S_ph on the mesh of one on-axis source particle (1e10 ionisations/s) at 1 bar vs the sum
    of the three Bourdon terms A_j p_O2^2 I F_j exp(-lam_j p_O2 d) / (4 pi d) (coefficients typed
    in here from Bourdon et al. 2007, SI conversion by hand), at 3h-10h from it. h/d = 2:
    measured 2.6e-2 (1.9e-2 at h/d = 2.5), limited by lambda_3 d = 0.33 for the shortest term."""
    torr = 101325.0 / 760.0
    p = 1e5
    po2 = 0.2 * p / torr
    a = np.array([1.986e-4, 0.0051, 0.4886]) * po2**2 * 1e4
    lam = np.array([0.0553, 0.1460, 0.8900]) * po2 * 1e2
    pq = 30 * torr
    rate = 1e10
    i0 = 0.075 * pq / (p + pq) * rate
    h = 5e-5
    gap = radius = 1e-2
    b = planes(radius, gap)
    mesh = (400, 400)
    z0 = 0.5 * gap
    tg = ring_targets((0.0, z0), 3 * h, 10 * h, 30, seed=7)
    at, s_mesh = jf.photoionisation_source(np.array([[0.0, z0]]), np.array([rate]), boundary=b, mesh=mesh,
                                           kernel="cubic", h=h, return_mesh=True)
    s = np.asarray(fm.interpolate(s_mesh, tg, boundary=b, mesh=mesh, kind="potential"))
    d = np.hypot(tg[:, 0], tg[:, 1] - z0)
    ref = sum(aj * i0 * _blob_form_factor(lj, h) * np.exp(-lj * d) / (4 * np.pi * d) for aj, lj in zip(a, lam))
    err = np.max(np.abs(s - ref) / ref)
    print("measured", err)
    assert err < 4e-2, err


# ------------------------------------------------------------------------------------------------
# 2d (line charges)
# ------------------------------------------------------------------------------------------------
def test_line_charge_between_planes_2d_vs_images():
    """A line charge between grounded planes y = 0, gap, Neumann sides far away: potential vs the
    2-D image series -lam/(2 pi eps0) sum ln|...| (differences, so the reference drops out)."""
    gap, h, lam = 1e-2, 5e-4, 1e-10
    width = 3 * gap
    b = Boundary("2d", ((-width, width), (0.0, gap)), {"x_min": "neumann", "x_max": "neumann", "y_min": 0.0, "y_max": 0.0})
    y0 = 0.4 * gap
    tg = ring_targets((0.0, y0), 2 * h, 6 * h, 30, seed=2)
    tg = tg[(tg[:, 1] > 0) & (tg[:, 1] < gap)]
    n = np.arange(-4000, 4001)[:, None]

    def ref(x, y):
        d_p = np.hypot(x[None], y[None] - (2 * n * gap + y0))
        d_m = np.hypot(x[None], y[None] - (2 * n * gap - y0))
        return -lam / (2 * np.pi * EPS0) * np.sum(np.log(d_p / d_m), axis=0)

    phi = np.asarray(jf.potential_at(tg, np.array([[0.0, y0]]), np.array([lam]), method="mesh", boundary=b,
                                     mesh=(480, 80), kernel="cubic", h=h))
    r = ref(tg[:, 0], tg[:, 1])
    assert np.max(np.abs(phi - r) / np.abs(r)) < 3e-3


# ------------------------------------------------------------------------------------------------
# self force, differentiability, dispatch
# ------------------------------------------------------------------------------------------------
def test_no_self_force_in_the_midplane_and_on_axis():
    """A lone on-axis particle midway between the planes feels no field from itself (E = 0 to
    round-off relative to its field at 2h); an off-axis ring there feels no E_z."""
    b = planes(1e-2, 1e-2)
    pos = np.array([[0.0, 5e-3], [4e-3, 5e-3]])
    for p in pos:
        e = np.asarray(fm.electric_field(p[None], np.array([Q]), boundary=b, mesh=(80, 80), kernel="cubic", h=5e-4))
        scale = Q * K_E / (2 * 5e-4) ** 2
        assert abs(e[0, 1]) < 1e-10 * scale
        if p[0] == 0.0:
            assert abs(e[0, 0]) < 1e-10 * scale


def test_grad_matches_finite_differences_and_jit_vmap():
    """d/d(positions, charges, V) of a scalar of the mesh field vs central differences (float64),
    under jit; vmap over charge sets equals the loop."""
    b0 = planes(4e-3, 4e-3, 0.0, 100.0)
    rng = np.random.default_rng(4)
    pos = jnp.asarray(np.stack([rng.uniform(0, 2e-3, 6), rng.uniform(1e-3, 3e-3, 6)], axis=1))
    q = jnp.asarray(rng.normal(size=6) * 1e-13)
    kw = dict(boundary=b0, mesh=(32, 32), kernel="cubic", h=2.5e-4)

    def loss(p, c):
        e = jf.electric_field(p, c, method="mesh", **kw)
        return jnp.sum(e[:, 0] * jnp.arange(6.0)) + jnp.sum(e[:, 1] ** 2) * 1e-6

    gp, gq = jax.jit(jax.grad(loss, argnums=(0, 1)))(pos, q)
    lj = jax.jit(loss)  # the differences: one compile instead of op-by-op calls
    eps = 1e-8
    for i, c in [(0, 0), (2, 1), (4, 0)]:
        dp = jnp.zeros_like(pos).at[i, c].set(eps)
        fd = (lj(pos + dp, q) - lj(pos - dp, q)) / (2 * eps)
        np.testing.assert_allclose(gp[i, c], fd, rtol=2e-5)
    dq = jnp.zeros_like(q).at[3].set(1e-16)
    fd = (lj(pos, q + dq) - lj(pos, q - dq)) / 2e-16
    np.testing.assert_allclose(gq[3], fd, rtol=1e-6)
    qs = jnp.stack([q, 2 * q, -q])
    field = jax.jit(lambda c: jf.electric_field(pos, c, method="mesh", **kw))
    vm = jax.jit(jax.vmap(field))(qs)
    for k in range(3):
        np.testing.assert_allclose(vm[k], field(qs[k]), rtol=1e-12, atol=1e-6)


def test_helmholtz_grad_in_lambda():
    """d phi / d lam through the solve vs central differences."""
    b = planes(2e-3, 2e-3).homogeneous()
    src = jnp.asarray(np.random.default_rng(0).uniform(size=(16, 17)))
    f = lambda lam: jnp.sum(fm.helmholtz_solve(src, lam, boundary=b, mesh=(16, 16)) ** 2)
    g = jax.grad(f)(3e3)
    fd = (f(3e3 + 1e-2) - f(3e3 - 1e-2)) / 2e-2
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_dispatch():
    """method='auto' with a Boundary is the mesh; a Boundary with a free-space method is an error;
    free-space calls are unchanged."""
    b = planes(4e-3, 4e-3)
    pos = np.array([[1e-3, 2e-3], [5e-4, 1e-3]])
    q = np.array([1e-13, -2e-13])
    kw = dict(mesh=(32, 32), kernel="cubic", h=2.5e-4)
    e1 = jf.electric_field(pos, q, method="auto", boundary=b, **kw)
    e2 = fm.electric_field(pos, q, boundary=b, **kw)
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))
    with pytest.raises(ValueError, match="only method='mesh'"):
        jf.electric_field(pos, q, method="direct", boundary=b, **kw)
    with pytest.raises(ValueError, match="needs a jaxspark.field.Boundary"):
        jf.electric_field(pos, q, method="mesh", geometry="axisym", kernel="cubic", h=2.5e-4)
    d1 = jf.electric_field(pos, q, geometry="axisym", kernel="cubic", h=2.5e-4)
    d2 = jf.direct.electric_field(pos, q, geometry="axisym", kernel="cubic", h=2.5e-4)
    np.testing.assert_array_equal(np.asarray(d1), np.asarray(d2))


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------
def test_boundary_validation_errors():
    box = ((0.0, 1e-2), (0.0, 1e-2))
    with pytest.raises(ValueError, match="unknown side kind 'metal'"):
        Boundary("axisym", box, {"r_max": "metal", "z_min": 0.0, "z_max": 1.0})
    with pytest.raises(ValueError, match="missing"):
        Boundary("axisym", box, {"z_min": 0.0, "z_max": 1.0})
    with pytest.raises(ValueError, match="symmetry axis"):
        Boundary("axisym", box, {"r_min": 0.0, "r_max": "neumann", "z_min": 0.0, "z_max": 1.0})
    with pytest.raises(ValueError, match="periodic direction"):
        Boundary("2d", box, {"x_min": "periodic", "x_max": 5.0, "y_min": 0.0, "y_max": 1.0})
    with pytest.raises(ValueError, match="r starts at the axis"):
        Boundary("axisym", ((1e-3, 1e-2), (0.0, 1e-2)), {"r_max": "neumann", "z_min": 0.0, "z_max": 1.0})
    b = planes(1e-2, 1e-2)
    assert hash(b) == hash(planes(1e-2, 1e-2)) and b == planes(1e-2, 1e-2)
    pos, q = np.array([[2e-3, 5e-3]]), np.array([1e-13])
    with pytest.raises(ValueError, match=r"too coarse for the smallest h .*use mesh >= \(100, 100\)"):
        fm.electric_field(pos, q, boundary=b, mesh=(50, 50), kernel="cubic", h=1e-4)
    with pytest.raises(ValueError, match="outside the Boundary box"):
        fm.electric_field(np.array([[2e-3, 1.1e-2]]), q, boundary=b, mesh=(100, 100), kernel="cubic", h=1e-4)
    with pytest.raises(ValueError, match="Dirichlet planes"):
        nb = Boundary("axisym", box, {"r_max": "neumann", "z_min": "neumann", "z_max": 1.0})
        fm.electric_field(pos, q, boundary=nb, mesh=(100, 100), kernel="cubic", h=1e-4)
    with pytest.raises(ValueError, match="open / periodic, which the axisymmetric mesh does not solve"):
        ob = Boundary("axisym", box, {"r_max": "open", "z_min": 0.0, "z_max": 1.0})
        fm.electric_field(pos, q, boundary=ob, mesh=(100, 100), kernel="cubic", h=1e-4)
    with pytest.raises(ValueError, match="h_max"):
        jax.jit(lambda hh: fm.electric_field(pos, q, boundary=b, mesh=(100, 100), kernel="cubic", h=hh))(1e-4)
    with pytest.raises(ValueError, match="compact SPH kernel"):
        fm.electric_field(pos, q, boundary=b, mesh=(100, 100), kernel="plummer", h=1e-4)
