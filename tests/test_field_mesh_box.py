"""Cartesian particle-mesh field (jaxspark.field.mesh_box via jaxspark.field.mesh) against
independent references: eigenfunction series of boxes with Dirichlet planes (Dirichlet /
Neumann / periodic / mixed sides across), an Ewald sum (fully periodic), the free-space Coulomb
and Yukawa fields of a point and a Gaussian; convergence order; jit / vmap / grad; errors."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

import jaxspark.field as jf
from jaxspark.field import Boundary, mesh as fm
from jaxspark.units import EPS0

K_E = 1.0 / (4.0 * math.pi * EPS0)
L, Q = 1e-2, 1e-12
NAMES3 = ("x_min", "x_max", "y_min", "y_max", "z_min", "z_max")


# ------------------------------------------------------------------------------------------------
# references (numpy / scipy only)
# ------------------------------------------------------------------------------------------------
def _modes(kind_lo, kind_hi, length, x, x0, n_modes):
    """(k (K,), c (K, M)) with sum_k c_k(x, x0) f(k) the 1-D eigenfunction expansion
    sum X_k(x) X_k(x0) f(k) of -d^2/dx^2 on (0, length) with these sides."""
    x, x0 = np.asarray(x)[None, :], np.asarray(x0)
    m = np.arange(n_modes + 1)[:, None]
    if kind_lo == "periodic":
        k = 2 * np.pi * m / length
        c = np.where(m == 0, 1.0 / length, 2.0 / length * np.cos(k * (x - x0)))
    elif (kind_lo, kind_hi) == ("dirichlet", "dirichlet"):
        k = np.pi * (m + 1) / length
        c = 2.0 / length * np.sin(k * x) * np.sin(k * x0)
    elif (kind_lo, kind_hi) == ("neumann", "neumann"):
        k = np.pi * m / length
        c = np.where(m == 0, 1.0 / length, 2.0 / length * np.cos(k * x) * np.cos(k * x0))
    elif kind_lo == "dirichlet":
        k = np.pi * (m + 0.5) / length
        c = 2.0 / length * np.sin(k * x) * np.sin(k * x0)
    else:
        k = np.pi * (m + 0.5) / length
        c = 2.0 / length * np.cos(k * x) * np.cos(k * x0)
    return k[:, 0], c


def _green_z(kappa, z, z0, length):
    """1-D Green's function of (-d^2/dz^2 + kappa^2) with grounded ends (scaled, no overflow)."""
    zl, zg = np.minimum(z, z0), np.maximum(z, z0)
    with np.errstate(all="ignore"):
        return _green_z_scaled(kappa, zl, zg, length)


def _green_z_scaled(kappa, zl, zg, length):
    kap = np.maximum(kappa, 1e-300)
    e = np.exp(-kap * (zg - zl))
    val = e * (1 - np.exp(-2 * kap * zl)) * (1 - np.exp(-2 * kap * (length - zg))) / (2 * kap * (1 - np.exp(-2 * kap * length)))
    return np.where(kappa > 0, val, zl * (length - zg) / length)


def series_phi_3d(pts, p0, kinds_x, kinds_y, lengths, q=Q, lam=0.0, n_modes=160):
    """phi of a point charge q at p0 in a box [0, Lx] x [0, Ly] x [0, Lz] with grounded z planes and
    the given x / y side kinds: the double eigenfunction series in x, y, closed form in z."""
    kx, cx = _modes(*kinds_x, lengths[0], pts[:, 0], p0[0], n_modes)
    ky, cy = _modes(*kinds_y, lengths[1], pts[:, 1], p0[1], n_modes)
    out = np.zeros(len(pts))
    for i in range(len(kx)):
        kap = np.sqrt(kx[i] ** 2 + ky[:, None] ** 2 + lam**2)
        out += np.sum(cx[i][None, :] * cy * _green_z(kap, pts[None, :, 2], p0[2], lengths[2]), axis=0)
    return q / EPS0 * out


def series_phi_2d(pts, p0, kinds_x, lengths, q, n_modes=4000):
    kx, cx = _modes(*kinds_x, lengths[0], pts[:, 0], p0[0], n_modes)
    return q / EPS0 * np.sum(cx * _green_z(kx[:, None], pts[None, :, 1], p0[1], lengths[1]), axis=0)


def ewald_3d(pts, p0, box, q=Q, alpha=None, n_real=2, n_k=9):
    """(phi (M,), E (M, 3)) of a point charge with a neutralising background in a periodic box."""
    box = np.asarray(box, float)
    vol = np.prod(box)
    alpha = 5.0 / box.min() if alpha is None else alpha
    rr = np.asarray(pts) - np.asarray(p0)
    phi = np.zeros(len(rr))
    e = np.zeros_like(rr)
    rng = range(-n_real, n_real + 1)
    for n in np.array(np.meshgrid(rng, rng, rng, indexing="ij")).reshape(3, -1).T:
        s = rr + n * box
        d = np.linalg.norm(s, axis=1)
        phi += special.erfc(alpha * d) / d
        e += ((special.erfc(alpha * d) / d**2 + 2 * alpha / np.sqrt(np.pi) * np.exp(-(alpha * d) ** 2) / d) / d)[:, None] * s
    kr = range(-n_k, n_k + 1)
    for m in np.array(np.meshgrid(kr, kr, kr, indexing="ij")).reshape(3, -1).T:
        if not m.any():
            continue
        k = 2 * np.pi * m / box
        k2 = k @ k
        a = 4 * np.pi / vol * np.exp(-k2 / (4 * alpha**2)) / k2
        phase = rr @ k
        phi += a * np.cos(phase)
        e += a * np.sin(phase)[:, None] * k[None, :]
    phi -= np.pi / (alpha**2 * vol)
    return q * K_E * phi, q * K_E * e


def shell_targets(p0, dmin, dmax, n, seed=0, dim=3):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, dim))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return np.asarray(p0) + v * rng.uniform(dmin, dmax, n)[:, None]


def box3(kinds_x, kinds_y, kinds_z=(0.0, 0.0), lengths=(L, L, L)):
    sides = dict(zip(NAMES3, tuple(kinds_x) + tuple(kinds_y) + tuple(kinds_z)))
    return Boundary("3d", tuple((0.0, x) for x in lengths), sides)


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


# ------------------------------------------------------------------------------------------------
# 3d boxes with grounded z planes: every kind across
# ------------------------------------------------------------------------------------------------
SIDES = {
    "dirichlet": ("dirichlet", "dirichlet"),
    "neumann": ("neumann", "neumann"),
    "periodic": ("periodic", "periodic"),
    "dirichlet-neumann": ("dirichlet", "neumann"),
    "neumann-dirichlet": ("neumann", "dirichlet"),
}


def _spec(kinds):
    return tuple(0.0 if k == "dirichlet" else k for k in kinds)


def _box_errors(kx, ky, n, h=L / 12, p0=(0.3 * L, 0.55 * L, 0.45 * L)):
    """Max relative errors (phi, E) of a kernel-smeared charge at targets 4.2h-5.5h away, each
    target kernel-weighted with h too (a harmonic field's kernel average is its point value)."""
    b = box3(_spec(SIDES[kx]), _spec(SIDES[ky]))
    p0 = np.asarray(p0)
    tg = shell_targets(p0, 4.2 * h, 5.5 * h, 60, seed=1)
    tg = tg[(np.abs(tg[:, 2] - p0[2]) > 2 * h) & np.all((tg > 0) & (tg < L), axis=1)][:16]
    kw = dict(boundary=b, mesh=(n, n, n), kernel="cubic", h=h, target_h=h)
    pos, q = p0[None], np.array([Q])
    phi = np.asarray(fm.potential_at(tg, pos, q, **kw))
    e = np.asarray(fm.field_at(tg, pos, q, **kw))
    ref = lambda x: series_phi_3d(x, p0, SIDES[kx], SIDES[ky], (L, L, L), n_modes=60)
    eps = 1e-6 * L
    er = np.stack([-(ref(tg + eps * u) - ref(tg - eps * u)) / (2 * eps) for u in np.eye(3)], axis=1)
    return _rel(phi, ref(tg)), _rel(e, er)


@pytest.mark.parametrize("kx,ky", [("dirichlet", "neumann"), ("periodic", "dirichlet-neumann"),
                                   ("neumann-dirichlet", "periodic")])
def test_point_charge_in_3d_box_vs_eigenfunction_series(kx, ky):
    """Point charge (cubic kernel, h = L/12) in a 3d box with grounded z planes and the given x / y
    sides vs the double eigenfunction series (field by central differences of the series).
    48^3 cells (h = 4d): measured phi <= 8.9e-4, E <= 4.0e-3 relative (4.0x less than at 24^3)."""
    ephi, ee = _box_errors(kx, ky, 48)
    assert ephi < 1.5e-3 and ee < 6e-3


@pytest.mark.slow
def test_3d_box_second_order_convergence():
    """Fixed h, mesh 24^3 -> 48^3 (h/d = 2 -> 4): both errors fall by ~4 (second order)."""
    (p1, e1), (p2, e2) = _box_errors("neumann", "periodic", 24), _box_errors("neumann", "periodic", 48)
    assert p1 / p2 > 3.3 and e1 / e2 > 3.3


def test_uniform_field_between_planes_3d_exact():
    """Electrodes at 0 V and 100 V on z, periodic x and Neumann y: E = -100 V / L everywhere, no
    charge (to round-off)."""
    b = box3(("periodic", "periodic"), ("neumann", "neumann"), (0.0, 100.0))
    pos = np.array([[0.5 * L, 0.5 * L, 0.5 * L]])
    tg = np.random.default_rng(0).uniform(0.01 * L, 0.99 * L, (20, 3))
    e = np.asarray(fm.field_at(tg, pos, np.array([0.0]), boundary=b, mesh=(8, 8, 16), kernel="cubic", h=L / 8))
    np.testing.assert_allclose(e[:, 2], -100.0 / L, rtol=1e-10)
    assert np.max(np.abs(e[:, :2])) < 1e-8 * 100 / L
    phi = np.asarray(fm.potential_at(tg, pos, np.array([0.0]), boundary=b, mesh=(8, 8, 16), kernel="cubic", h=L / 8))
    np.testing.assert_allclose(phi, 100.0 * tg[:, 2] / L, rtol=1e-10, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# fully periodic: Ewald
# ------------------------------------------------------------------------------------------------
def test_fully_periodic_3d_vs_ewald():
    """Charge + neutralising background in a periodic box (1 x 1.25 x 0.75 L), near the edges (the
    wrapped stencil matters): field and zero-mean potential at 4.2h-5.5h (targets kernel-weighted
    with h) vs the Ewald sum. h = L/16 = 4d: measured 4.3e-3 (E), 3.3e-3 (phi); 4x that at 2d."""
    lengths = (L, 1.25 * L, 0.75 * L)
    b = Boundary("3d", tuple((0.0, x) for x in lengths), {n: "periodic" for n in NAMES3})
    h = L / 16
    p0 = np.array([0.1 * L, 1.1 * L, 0.4 * L])
    tg = np.mod(shell_targets(p0, 4.2 * h, 5.5 * h, 30, seed=3), lengths)
    pos, q = p0[None], np.array([Q])
    kw = dict(boundary=b, mesh=(64, 80, 48), kernel="cubic", h=h, target_h=h)
    e = np.asarray(fm.field_at(tg, pos, q, **kw))
    phi = np.asarray(fm.potential_at(tg, pos, q, **kw))
    rphi, re = ewald_3d(tg, p0, lengths)
    assert _rel(e, re) < 6e-3
    assert _rel(phi - phi.mean(), rphi - rphi.mean()) < 5e-3


# ------------------------------------------------------------------------------------------------
# free space (all sides open)
# ------------------------------------------------------------------------------------------------
def _open_box(dim, half):
    names = NAMES3[: 2 * dim]
    return Boundary(f"{dim}d", tuple((-half, half) for _ in range(dim)), {n: "open" for n in names})


def _open_errors(n, h=L / 16):
    b = _open_box(3, 0.5 * L)
    p0 = np.array([0.02 * L, -0.03 * L, 0.01 * L])
    tg = shell_targets(p0, 4.2 * h, 5.3 * h, 30, seed=5)
    kw = dict(boundary=b, mesh=(n, n, n), kernel="cubic", h=h, target_h=h)
    phi = np.asarray(fm.potential_at(tg, p0[None], np.array([Q]), **kw))
    e = np.asarray(fm.field_at(tg, p0[None], np.array([Q]), **kw))
    d = tg - p0
    r = np.linalg.norm(d, axis=1)
    return _rel(phi, Q * K_E / r), _rel(e, Q * K_E * d / r[:, None] ** 3)


def test_open_3d_point_charge_is_coulomb_beyond_the_kernel():
    """All sides open: potential and field beyond the kernel supports (4.2h-5.3h, targets
    kernel-weighted with h) are Coulomb's, no walls. h = 2d: measured 1.9e-5 (phi), 4.2e-4 (E);
    h = 4d: 3.5e-7, 2.6e-5 (the cell-integrated Green's function, a fourth-order difference)."""
    ep1, ee1 = _open_errors(32)
    ep2, ee2 = _open_errors(64)
    assert ep1 < 1e-4 and ee1 < 1e-3
    assert ep2 < 2e-6 and ee2 < 1e-4


def test_open_2d_line_charge_and_sheet_1d():
    """Open 2d: -lam ln(r) / (2 pi eps0) exactly (no additive constant) beyond the supports
    (h = 4d: measured 2.6e-7 phi, 8.6e-6 E); open 1d: E = +-sigma / (2 eps0)."""
    b = _open_box(2, 0.5 * L)
    h = L / 20
    p0 = np.array([0.03 * L, 0.0])
    tg = shell_targets(p0, 4.2 * h, 5.5 * h, 40, seed=6, dim=2)
    lam = 1e-10
    kw = dict(boundary=b, mesh=(80, 80), kernel="cubic", h=h, target_h=h)
    phi = np.asarray(jf.potential_at(tg, p0[None], np.array([lam]), method="mesh", **kw))
    e = np.asarray(jf.field_at(tg, p0[None], np.array([lam]), method="mesh", **kw))
    d = tg - p0
    r = np.linalg.norm(d, axis=1)
    assert _rel(phi, -lam / (2 * np.pi * EPS0) * np.log(r)) < 2e-6
    assert _rel(e, lam / (2 * np.pi * EPS0) * d / r[:, None] ** 2) < 5e-5
    b1 = Boundary("1d", ((-L, L),), {"x_min": "open", "x_max": "open"})
    x = np.array([[-0.6 * L], [-0.3 * L], [0.4 * L], [0.7 * L]])
    e1 = np.asarray(fm.field_at(x, np.array([[0.1 * L]]), np.array([1e-9]), boundary=b1, mesh=(64,), kernel="cubic",
                                h=L / 16))
    np.testing.assert_allclose(e1[:, 0], np.sign(x[:, 0] - 0.1 * L) * 1e-9 / (2 * EPS0), rtol=1e-10)


def test_open_helmholtz_3d_gaussian_vs_analytic():
    """(lap - lam^2) phi = -f, f a unit Gaussian (sigma = 2.67 cells), free space: phi(r) =
    e^(lam^2 s^2/2)/(8 pi r) [e^(-lam r) erfc((lam s^2 - r)/(s sqrt2)) - e^(lam r) erfc((lam s^2 + r)/(s sqrt2))].
    Also lam = 0: erf(r / (s sqrt 2)) / (4 pi r)."""
    n = 32
    b = _open_box(3, 0.5 * L)
    xs = fm.mesh_coordinates(b, (n, n, n))
    gx = np.meshgrid(*xs, indexing="ij")
    s = L / 12
    r = np.sqrt(sum(g * g for g in gx))
    f = np.exp(-r * r / (2 * s * s)) / (2 * np.pi * s * s) ** 1.5
    for lam in (0.0, 3.0 / L):  # measured 5.4e-3, 7.4e-3 (sigma = 2.7 cells; 3.8x less at 64^3)
        phi = np.asarray(fm.helmholtz_solve(f, lam, boundary=b, mesh=(n, n, n)))
        if lam == 0:
            ref = special.erf(r / (s * np.sqrt(2))) / (4 * np.pi * r)
        else:
            a = np.exp(lam**2 * s**2 / 2) / (8 * np.pi * r)
            ref = a * (np.exp(-lam * r) * special.erfc((lam * s * s - r) / (s * np.sqrt(2)))
                       - np.exp(lam * r) * special.erfc((lam * s * s + r) / (s * np.sqrt(2))))
        assert _rel(phi, ref) < 1e-2


def test_helmholtz_3d_box_vs_series():
    """Screened solve in a box with grounded z, periodic x, Neumann y: a cell source vs the series
    with kappa^2 + lam^2 at distances >= 4 cells."""
    b = box3(("periodic", "periodic"), ("neumann", "neumann"))
    n = 32
    lam = 4.0 / L
    src = np.zeros((n, n, n))
    i0 = (9, 20, 14)
    d = L / n
    src[i0] = 1.0 / d**3
    phi = np.asarray(fm.helmholtz_solve(src, lam, boundary=b, mesh=(n, n, n)))
    xs = fm.mesh_coordinates(b, (n, n, n))
    idx = np.array([(i0[0] + a, i0[1] + bb, i0[2] + c) for a, bb, c in [(0, 0, 6), (4, -3, 5), (-5, 2, -4), (3, 3, -6)]])
    pts = np.stack([xs[k][idx[:, k]] for k in range(3)], axis=1)
    p0 = np.array([xs[k][i0[k]] for k in range(3)])
    ref = series_phi_3d(pts, p0, SIDES["periodic"], SIDES["neumann"], (L, L, L), q=EPS0, lam=lam)
    got = phi[tuple(idx.T)]
    assert _rel(got, ref) < 2e-2  # a one-cell source at 5-7 cells: the O((d/r)^2) discretisation error


def test_2d_periodic_x_grounded_y_vs_series():
    """2d line charge, periodic x and grounded y planes (the Cartesian solver) vs the Fourier
    series; targets at 4.2h-5.5h kernel-weighted with h = 4d: measured 2.1e-4 (4x less than 2d)."""
    b = Boundary("2d", ((0.0, 2 * L), (0.0, L)), {"x_min": "periodic", "x_max": "periodic", "y_min": 0.0, "y_max": 0.0})
    h = L / 20
    p0 = np.array([0.2 * L, 0.4 * L])
    tg = shell_targets(p0, 4.2 * h, 5.5 * h, 30, seed=7, dim=2)
    tg = tg[(np.abs(tg[:, 1] - p0[1]) > h) & (tg[:, 1] > 0) & (tg[:, 1] < L)]
    tg[:, 0] = np.mod(tg[:, 0], 2 * L)
    phi = np.asarray(fm.potential_at(tg, p0[None], np.array([1e-10]), boundary=b, mesh=(160, 80), kernel="cubic", h=h,
                                     target_h=h))
    ref = series_phi_2d(tg, p0, ("periodic", "periodic"), (2 * L, L), 1e-10)
    assert _rel(phi, ref) < 4e-4


# ------------------------------------------------------------------------------------------------
# self force, jit / vmap / grad
# ------------------------------------------------------------------------------------------------
def test_no_self_force_open_and_periodic():
    h = L / 16
    for b in (_open_box(3, 0.5 * L), Boundary("3d", ((0, L),) * 3, {n: "periodic" for n in NAMES3})):
        p = np.array([[0.013 * L, 0.021 * L, 0.017 * L]]) + (0.0 if b.box[0][0] < 0 else 0.3 * L)
        e = np.asarray(fm.electric_field(p, np.array([Q]), boundary=b, mesh=(24, 24, 24), kernel="cubic", h=h))
        assert np.max(np.abs(e)) < 1e-10 * Q * K_E / (2 * h) ** 2


@pytest.mark.parametrize("which", [pytest.param("open", marks=pytest.mark.slow), "mixed"])
def test_3d_grad_matches_finite_differences_jit_vmap(which):
    if which == "open":
        b = _open_box(3, 0.5 * L)
        lo = -0.2 * L
    else:
        b = box3(("periodic", "periodic"), (0.0, "neumann"), (0.0, 50.0))
        lo = 0.3 * L
    rng = np.random.default_rng(8)
    pos = jnp.asarray(lo + rng.uniform(0, 0.4 * L, (5, 3)))
    q = jnp.asarray(rng.normal(size=5) * 1e-13)
    kw = dict(boundary=b, mesh=(10, 10, 10), kernel="cubic", h=L / 10)

    def loss(p, c):
        e = jf.electric_field(p, c, method="mesh", **kw)
        return jnp.sum(e[:, 0] * jnp.arange(5.0)) + jnp.sum(e[:, 2] ** 2) * 1e-6

    gp, gq = jax.jit(jax.grad(loss, argnums=(0, 1)))(pos, q)
    eps = 1e-8
    for i, c in [(0, 0), (2, 1), (4, 2)]:
        dp = jnp.zeros_like(pos).at[i, c].set(eps)
        fd = (loss(pos + dp, q) - loss(pos - dp, q)) / (2 * eps)
        np.testing.assert_allclose(gp[i, c], fd, rtol=2e-5)
    dq = jnp.zeros_like(q).at[3].set(1e-16)
    np.testing.assert_allclose(gq[3], (loss(pos, q + dq) - loss(pos, q - dq)) / 2e-16, rtol=1e-6)
    qs = jnp.stack([q, -2 * q])
    vm = jax.vmap(lambda c: jf.electric_field(pos, c, method="mesh", **kw))(qs)
    for k in range(2):
        np.testing.assert_allclose(vm[k], jf.electric_field(pos, qs[k], method="mesh", **kw), rtol=1e-12, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------
def test_box_errors():
    q = np.array([Q])
    with pytest.raises(ValueError, match="periodic direction"):
        box3(("periodic", 0.0), ("neumann", "neumann"))
    mixed = box3(("open", "open"), ("open", "open"))
    with pytest.raises(ValueError, match="every side is open"):
        fm.electric_field(np.full((1, 3), 0.5 * L), q, boundary=mixed, mesh=(16, 16, 16), kernel="cubic", h=L / 8)
    ax = Boundary("axisym", ((0.0, L), (0.0, L)), {"r_max": "open", "z_min": 0.0, "z_max": 0.0})
    with pytest.raises(ValueError, match="method='direct' or 'tree'"):
        fm.electric_field(np.array([[0.0, 0.5 * L]]), q, boundary=ax, mesh=(16, 16), kernel="cubic", h=L / 8)
    b = _open_box(3, 0.5 * L)
    with pytest.raises(ValueError, match=r"too coarse .*use mesh >= \(40, 40, 40\)"):
        fm.electric_field(np.zeros((1, 3)), q, boundary=b, mesh=(16, 16, 16), kernel="cubic", h=L / 40)
    with pytest.raises(ValueError, match="kernel support .* must lie inside the box"):
        fm.electric_field(np.array([[0.45 * L, 0.0, 0.0]]), q, boundary=b, mesh=(16, 16, 16), kernel="cubic", h=L / 16)
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        fm.electric_field(np.zeros((1, 2)), q, boundary=b, mesh=(16, 16, 16), kernel="cubic", h=L / 16)
    b2 = _open_box(2, 0.5 * L)
    with pytest.raises(ValueError, match="1d and 3d only"):
        fm.helmholtz_solve(np.zeros((16, 16)), 1.0, boundary=b2, mesh=(16, 16))
    with pytest.raises(ValueError, match="mesh shape"):
        fm.helmholtz_solve(np.zeros((16, 17)), 1.0, boundary=box3(("neumann",) * 2, ("neumann",) * 2), mesh=(16, 16, 16))


def test_deposit_conserves_charge_and_interpolate_is_exact_for_linear():
    """Box deposit: sum(rho) dV = total charge (mirrors at Neumann / periodic sides keep it);
    multilinear interpolation of a linear mesh function is exact."""
    b = box3(("periodic", "periodic"), ("neumann", "neumann"), ("neumann", "neumann"))
    rng = np.random.default_rng(9)
    pos = rng.uniform(0, L, (20, 3))
    q = rng.normal(size=20)
    rho = np.asarray(fm.deposit(pos, q, boundary=b, mesh=(12, 12, 12), kernel="cubic", h=L / 10))
    np.testing.assert_allclose(rho.sum() * (L / 12) ** 3, q.sum(), rtol=1e-12)
    xs = fm.mesh_coordinates(b, (12, 12, 12))
    g = np.meshgrid(*xs, indexing="ij")
    lin = 2.0 * g[0] - 3.0 * g[1] + g[2]
    tg = rng.uniform(0.1 * L, 0.9 * L, (10, 3))
    v = np.asarray(fm.interpolate(lin, tg, boundary=b, mesh=(12, 12, 12)))
    np.testing.assert_allclose(v, 2.0 * tg[:, 0] - 3.0 * tg[:, 1] + tg[:, 2], rtol=1e-12)
