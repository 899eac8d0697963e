"""jaxspark.sph: densities, smoothing lengths, interpolation, gradient, Laplacian, diffusion.

Tolerances are stated per test; observed convergence orders are printed (pytest -s).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import neighbors, sph


# ---------------------------------------------------------------------------------------------
# arrangements
# ---------------------------------------------------------------------------------------------
def lattice(n, d, spacing=1.0, jitter=0.0, seed=0):
    """n^d cell-centred lattice of the given spacing, optionally jittered by +-jitter*spacing."""
    g = np.meshgrid(*[(np.arange(n) + 0.5) * spacing] * d, indexing="ij")
    x = np.stack([a.ravel() for a in g], axis=1)
    if jitter:
        x = x + jitter * spacing * np.random.default_rng(seed).uniform(-1, 1, x.shape)
    return x


def uniform_rings(s, a, r_max, z_max):
    """Rings filling r < r_max, |z| <= z_max with a uniform 3-D density 1/(pi s a): rows every
    a in z, in each row rings at r^2 = (m + 1/2) s (equal-volume annuli)."""
    rows = []
    u = (np.arange(int(r_max**2 / s)) + 0.5) * s
    for z in np.arange(-z_max, z_max + 1e-9, a):
        rows.append(np.stack([np.sqrt(u), np.full_like(u, z)], axis=1))
    return np.concatenate(rows), 1.0 / (np.pi * s * a)


def pairs(x, cutoff, geometry, keep=None):
    """Overflow-checked pair indices; keep (N,) bool: only pairs whose row-0 particle is kept
    (enough to evaluate the operators at the kept particles, and much cheaper)."""
    nb = neighbors.neighbor_pairs(x, cutoff, geometry=geometry, backend="kdtree")
    idx = np.asarray(nb.idx)
    if keep is not None:
        n = len(x)
        sel = (idx[0] < n) & keep[np.minimum(idx[0], n - 1)]
        idx = idx[:, sel]
    return jnp.asarray(idx)


# One compiled function per geometry: every test below pads its problem to these shapes (dead
# particles, padded pairs), so resolutions and tests share compilations (CPU compile time is
# what makes SPH tests slow, not the sums).
N_PAD = {"2d": 4096, "3d": 4096, "axisym": 4096}
C_PAD = {"2d": 131072, "3d": 262144, "axisym": 65536}


def padded(x, idx, geometry, mask=None):
    """(x, idx, alive) padded to N_PAD / C_PAD: extra particles are dead, extra pairs are pads."""
    n, d = x.shape
    npad, cpad = N_PAD[geometry], C_PAD[geometry]
    idx = np.asarray(idx)
    idx = idx[:, idx[0] < n]
    assert n <= npad and idx.shape[1] <= cpad, (n, idx.shape)
    xp = np.zeros((npad, d))
    xp[:n] = x
    ip = np.full((2, cpad), npad, np.int32)
    ip[:, : idx.shape[1]] = idx
    alive = np.zeros(npad, bool)
    alive[:n] = True if mask is None else mask
    return jnp.asarray(xp), jnp.asarray(ip), jnp.asarray(alive)


def pad_rows(a, geometry):
    a = np.asarray(a, float)
    out = np.zeros((N_PAD[geometry],) + a.shape[1:])
    out[: len(a)] = a
    return jnp.asarray(out)


@jax.jit
def _ops_2d(x, h, v, f, idx, alive):
    return _ops(x, h, v, f, idx, alive, "2d")


@jax.jit
def _ops_3d(x, h, v, f, idx, alive):
    return _ops(x, h, v, f, idx, alive, "3d")


@jax.jit
def _ops_axisym(x, h, v, f, idx, alive):
    return _ops(x, h, v, f, idx, alive, "axisym")


def _ops(x, h, v, f, idx, alive, geometry):
    kw = dict(geometry=geometry, mask=alive)
    return dict(
        density=sph.density(x, h, idx, **kw),
        interp=sph.interpolate(f, x, h, v, idx, **kw),
        shepard=sph.interpolate(f, x, h, v, idx, normalize=True, **kw),
        grad=sph.gradient(f, x, h, v, idx, **kw),
        lap=sph.laplacian(f, x, h, v, idx, **kw),
        lap_c=sph.laplacian(f, x, h, v, idx, correct=True, **kw),
    )


OPS = {"2d": _ops_2d, "3d": _ops_3d, "axisym": _ops_axisym}


def run_ops(x, h, geometry, idx, volumes=None, f=None, mask=None):
    """All operators at once on the padded problem; results cut back to N (numpy).
    volumes None: SPH volumes 1/N from a first pass (same compilation)."""
    n = len(x)
    xp, ip, alive = padded(x, idx, geometry, mask)
    hp = pad_rows(np.broadcast_to(h, (n,)), geometry) + (np.arange(N_PAD[geometry]) >= n)
    fp = pad_rows(np.zeros((n, 2)) if f is None else f, geometry)
    if volumes is None:
        dens = OPS[geometry](xp, hp, jnp.ones(N_PAD[geometry]), fp, ip, alive)["density"]
        volumes = np.where(np.asarray(dens)[:n] > 0, 1 / np.asarray(dens)[:n], 0.0)
    vp = pad_rows(np.broadcast_to(volumes, (n,)), geometry)
    out = OPS[geometry](xp, hp, vp, fp, ip, alive)
    return {k: np.asarray(v)[:n] for k, v in out.items()}


def orders(h, err):
    h, err = np.asarray(h), np.asarray(err)
    return np.log(err[:-1] / err[1:]) / np.log(h[:-1] / h[1:])


# ---------------------------------------------------------------------------------------------
# the ring kernel
# ---------------------------------------------------------------------------------------------
def test_ring_kernel_matches_brute_force_azimuthal_average():
    """Wbar and its moments vs a 20000-point midpoint rule over the ring (abs tol 1e-5 of the
    kernel peak 1/(pi h^3)); d Wbar/d r_a = r_a F0 - r_b F1 equals jax.grad of Wbar (rtol 1e-12:
    the panel edges carry no gradient, see sph.ring_kernel)."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 4, 60)
    b = np.abs(a + rng.uniform(-2, 2, 60))
    dz = rng.uniform(-2, 2, 60)
    a[:5] = 0.0  # rings on the axis (points)
    h = 1.0
    wbar, f0, f1, f2, f3 = sph.ring_kernel(a, b, dz, h, "cubic", derivatives=True)
    phi = (np.arange(20000) + 0.5) / 20000 * np.pi
    rho = np.sqrt((a - b)[:, None] ** 2 + dz[:, None] ** 2 + 4 * (a * b)[:, None] * np.sin(phi / 2) ** 2)
    q = rho / h  # the M4 spline written out in numpy (independent of jaxspark.kernels)
    w = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.maximum(2 - q, 0) ** 3) / (np.pi * h**3)
    F = np.where(q < 1, -3 * q + 2.25 * q**2, -0.75 * np.maximum(2 - q, 0) ** 2) / (np.pi * h**4) / rho
    peak = 1 / np.pi
    np.testing.assert_allclose(wbar, w.mean(1), atol=1e-5 * peak, rtol=0)
    np.testing.assert_allclose(f0, F.mean(1), atol=1e-5 * peak, rtol=0)
    np.testing.assert_allclose(f1, (F * np.cos(phi)).mean(1), atol=1e-5 * peak, rtol=0)
    np.testing.assert_allclose(f3, (F * np.cos(phi) ** 2).mean(1), atol=1e-5 * peak, rtol=0)
    np.testing.assert_allclose(f2, (F * rho**2).mean(1), atol=1e-5 * peak, rtol=0)
    assert float(np.max(np.abs(wbar - w.mean(1)))) < 3e-6 * peak
    # analytic derivative = autodiff of the quadrature (same nodes)
    da = jax.jit(jax.vmap(jax.grad(lambda p, q, s: sph.ring_kernel(p, q, s, h))))(
        jnp.asarray(a[5:]), jnp.asarray(b[5:]), jnp.asarray(dz[5:]))
    np.testing.assert_allclose(da, a[5:] * f0[5:] - b[5:] * f1[5:], rtol=1e-12, atol=1e-15)
    # symmetric in a <-> b
    np.testing.assert_allclose(sph.ring_kernel(b, a, -dz, h), wbar, rtol=1e-13, atol=1e-16)


# ---------------------------------------------------------------------------------------------
# density
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d, n, eta", [(3, 12, 1.2), (2, 24, 1.3)])
def test_density_of_a_lattice(d, n, eta):
    """Unit lattice, cubic kernel, h = eta * spacing: N = 1 to 1e-3 in the interior."""
    geometry = "3d" if d == 3 else "2d"
    x = lattice(n, d)
    h = eta
    dens = run_ops(x, h, geometry, pairs(x, 2 * h, geometry), volumes=1.0)["density"]
    inner = np.all((x > 2 * h + 0.1) & (x < n - 2 * h - 0.1), axis=1)
    err = np.abs(dens[inner] - 1).max()
    print(f"\n{geometry} lattice density, h = {eta} dx: max |N - 1| = {err:.2e} ({inner.sum()} particles)")
    assert err < 1e-3


def test_density_axisym_uniform_rings_near_and_far_from_axis():
    """3-D density of rings, no axis correction needed: (a) rings of uniform 3-D density
    1/(pi s a) near the axis (r < 2h, including the rings closest to it) to 1e-3; (b) a plain
    (r, z) lattice at r ~ 100 h, whose ring density is 1/(2 pi r dx^2), to 1e-3."""
    a = 1.0
    h = 1.5 * a
    x, n0 = uniform_rings(0.25 * a * a, a, r_max=4 * h, z_max=4 * h)
    ev = (x[:, 0] < 2 * h) & (np.abs(x[:, 1]) < h)
    dens = run_ops(x, h, "axisym", pairs(x, 2 * h, "axisym", ev), volumes=1.0)["density"]
    err_near = np.abs(dens[ev] / n0 - 1).max()
    assert x[ev, 0].min() < 0.4 * a  # the innermost rings are tested
    dx = 1.0
    h = 1.2 * dx
    r0 = 100 * h
    g = np.meshgrid(r0 + np.arange(-8, 9) * dx, np.arange(-8, 9) * dx, indexing="ij")
    y = np.stack([c.ravel() for c in g], axis=1)
    ev2 = (np.abs(y[:, 0] - r0) <= 8 * dx - 2 * h) & (np.abs(y[:, 1]) <= 8 * dx - 2 * h)
    dens2 = run_ops(y, h, "axisym", pairs(y, 2 * h, "axisym", ev2), volumes=1.0)["density"]
    err_far = np.abs(dens2[ev2] * (2 * np.pi * y[ev2, 0] * dx**2) - 1).max()
    print(f"\naxisym density: near axis {err_near:.2e}, far (r = 100 h) {err_far:.2e}")
    assert err_near < 1e-3 and err_far < 1e-3


def test_mask_removes_dead_particles_entirely():
    """Every operator with a mask equals the same operator on the alive subset (rtol 1e-12)."""
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 5, (200, 2))
    alive = rng.uniform(size=200) > 0.3
    h = 0.5
    f = rng.normal(size=(200, 2))
    full = run_ops(x, h, "2d", pairs(x, 2 * h, "2d"), f=f, mask=alive)
    sub = run_ops(x[alive], h, "2d", pairs(x[alive], 2 * h, "2d"), f=f[alive])
    for key in full:
        np.testing.assert_allclose(full[key][alive], sub[key], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# smoothing length
# ---------------------------------------------------------------------------------------------
def test_adapt_smoothing_length_fixed_point_and_clamps():
    """Newton iterations reach h = eta N(h)^(-1/d) to 1e-10 (relative) on a unit lattice from a
    30 % wrong start; the isolated particle stops at h_max = cutoff / support; a dead particle
    keeps h0; vmap over h0 works."""
    x = lattice(20, 2)
    x = np.concatenate([x, [[60.0, 60.0]]])  # an isolated particle
    alive = np.ones(len(x), bool)
    alive[0] = False
    eta = 1.3
    nb = neighbors.allocate(x, 2 * 1.6, geometry="2d", backend="kdtree")
    h0 = np.full(len(x), 0.9)
    h = np.asarray(sph.adapt_smoothing_length(x, h0, nb, eta, 6, geometry="2d", mask=alive))
    dens, d = sph.smoothing_density(x, h, nb, geometry="2d", mask=alive)
    resid = np.abs(h - eta * np.asarray(dens) ** (-1 / d)) / h
    inner = np.all((x > 4) & (x < 16), axis=1)
    assert resid[inner].max() < 1e-10
    np.testing.assert_allclose(h[inner], eta, rtol=1e-4)  # N = 1 on the lattice
    assert h[-1] == pytest.approx(1.6, rel=1e-12)  # clamped at cutoff / support
    assert h[0] == 0.9
    hb = jax.vmap(lambda s: sph.adapt_smoothing_length(x, s * h0, nb.idx, eta, 6, geometry="2d",
                                                       h_max=1.6))(jnp.array([0.8, 1.2]))
    np.testing.assert_allclose(hb[:, inner], eta, rtol=1e-4)


def test_adapt_smoothing_length_axisym_uses_the_plane_density():
    """Far from the axis h -> eta * dx for an (r, z) lattice of spacing dx (rings per area), and
    near the axis h follows the 3-D rule: sigma = sum W_2 is self-consistent to 1e-10."""
    dx = 0.1
    g = np.meshgrid((np.arange(30) + 0.5) * dx, np.arange(-10, 11) * dx, indexing="ij")
    x = np.stack([c.ravel() for c in g], axis=1)
    nb = neighbors.allocate(x, 1.0, geometry="axisym", backend="kdtree")
    h = np.asarray(sph.adapt_smoothing_length(x, 0.1, nb, 1.3, 8, geometry="axisym"))
    sig, d = sph.smoothing_density(x, h, nb, geometry="axisym")
    assert d == 2
    inner = (x[:, 0] > 0.6) & (x[:, 0] < 2.4) & (np.abs(x[:, 1]) < 0.6)
    np.testing.assert_allclose(h[inner], 1.3 * dx, rtol=1e-3)
    resid = np.abs(h - 1.3 / np.sqrt(np.asarray(sig))) / h
    assert resid[np.abs(x[:, 1]) < 0.6].max() < 1e-10


# ---------------------------------------------------------------------------------------------
# interpolation, gradient, Laplacian: convergence
# ---------------------------------------------------------------------------------------------
def _fields(x):
    lin = 1.0 + 2.0 * x[:, 0] - 3.0 * x[:, -1]
    quad = x[:, 0] ** 2 + 0.5 * x[:, 0] * x[:, -1] + 2.0 * x[:, -1] ** 2 + x[:, 0]
    g_quad = np.zeros_like(x)
    g_quad[:, 0] = 2 * x[:, 0] + 0.5 * x[:, -1] + 1
    g_quad[:, -1] += 0.5 * x[:, 0] + 4 * x[:, -1]
    g_lin = np.zeros_like(x)
    g_lin[:, 0] = 2.0
    g_lin[:, -1] += -3.0
    return np.stack([lin, quad], 1), np.stack([g_lin, g_quad], 1), 6.0


@pytest.mark.parametrize("d, ns, eta", [(2, (16, 32, 64), 1.3), (3, (8, 12, 16), 1.2)])
def test_convergence_on_lattices(d, ns, eta):
    """Unit box, spacing 1/n, h = eta/n, exact volumes, interior (> 2h from the faces):
    linear fields Shepard-interpolated and differentiated to 1e-12; the Shepard interpolation
    error of the quadratic falls with order 2 +- 0.1; corrected gradient and Laplacian of the quadratic exact to 1e-9
    (lattice symmetry); Brookshaw's Laplacian within 2.5 % (a resolution-independent lattice
    sum error)."""
    geometry = "3d" if d == 3 else "2d"
    hs, e_quad, e_lap = [], [], []
    for n in ns:
        x = lattice(n, d, 1.0 / n)
        h = eta / n
        f, g, lap = _fields(x)
        out = run_ops(x, h, geometry, pairs(x, 2 * h, geometry), volumes=float(n) ** -d, f=f)
        inner = np.all((x > 2 * h + 0.1 / n) & (x < 1 - 2 * h - 0.1 / n), axis=1)
        assert inner.sum() >= 8
        assert np.abs(out["shepard"][inner, 0] - f[inner, 0]).max() < 1e-12
        # plain sum: off by the lattice's density error only (exact volumes), < 1e-3 relative
        assert np.abs(out["interp"][inner, 0] - f[inner, 0]).max() < 1e-3 * np.abs(f[:, 0]).max()
        assert np.abs(out["grad"][inner] - g[inner]).max() < 1e-9
        assert np.abs(out["lap_c"][inner, 1] - lap).max() < 1e-9
        e_lap.append(np.abs(out["lap"][inner, 1] / lap - 1).max())
        hs.append(h)
        e_quad.append(np.abs(out["shepard"][inner, 1] - f[inner, 1]).max())
    o = orders(hs, e_quad)
    print(f"\n{geometry} lattice: quadratic interpolation errors {np.array(e_quad)}, orders {o}; "
          f"Brookshaw relative error {np.array(e_lap)}")
    assert np.all(np.abs(o - 2) < 0.1)
    assert max(e_lap) < 2.5e-2


def test_convergence_on_a_jittered_lattice_2d():
    """Lattice jittered by +-0.2 spacing, SPH volumes 1/N, h = 1.3 dx. The corrected gradient
    stays exact for linear fields and the corrected Laplacian for the quadratic at EVERY
    particle (boundaries included, 1e-10 and 1e-8 relative). Printed
    (RMS over the interior): observed orders of the Shepard interpolation and of the gradient of
    the quadratic, and of both Laplacians. Asserted: the Shepard and gradient errors fall with
    resolution; the corrected Laplacian error is below Brookshaw's."""
    hs, rows = [], []
    for n in (16, 32, 64):
        x = lattice(n, 2, 1.0 / n, jitter=0.2, seed=n)
        h = 1.3 / n
        f, g, lap = _fields(x)
        out = run_ops(x, h, "2d", pairs(x, 2 * h, "2d"), f=f)
        assert np.abs(out["grad"][:, 0] - g[:, 0]).max() < 1e-10
        # the least-squares Laplacian is exact for the quadratic at every particle
        assert np.abs(out["lap_c"][:, 1] - lap).max() < 1e-8 * lap
        inner = np.all((x > 4 * h) & (x < 1 - 4 * h), axis=1)
        rms = lambda e: float(np.sqrt(np.mean(e[inner] ** 2)))  # noqa: E731
        rows.append([rms(out["shepard"][:, 1] - f[:, 1]), rms(np.linalg.norm(out["grad"][:, 1] - g[:, 1], axis=-1)),
                     rms(out["lap"][:, 1] - lap), rms(out["lap_c"][:, 1] - lap)])
        hs.append(h)
    rows = np.array(rows)
    print("\njittered 2d lattice RMS errors [shepard quad, grad quad, brookshaw, corrected lap]:")
    for hh, r in zip(hs, rows):
        print(f"  h = {hh:.4f}: " + " ".join(f"{v:.2e}" for v in r))
    for i, name in enumerate(["shepard", "grad", "brookshaw", "lap_c"]):
        print(f"  observed orders {name}: {orders(hs, rows[:, i])}")
    assert rows[-1, 0] < rows[0, 0] and rows[-1, 1] < rows[0, 1]
    assert np.all(rows[:, 3] < rows[:, 2])


def _cylindrical_fields(r, z, s):
    """Axisymmetric fields and their 3-D Laplacians in cylindrical coordinates,
    lap A = A_rr + A_r / r + A_zz: z^2 -> 2, r^2 -> 4, G = exp(-(r^2 + z^2) / (2 s^2)) ->
    ((r^2 + z^2) / s^4 - 3 / s^2) G."""
    g = np.exp(-(r**2 + z**2) / (2 * s * s))
    fields = {"z2": (z**2, np.full_like(r, 2.0)), "r2": (r**2, np.full_like(r, 4.0)),
              "gauss": (g, ((r**2 + z**2) / s**4 - 3 / s**2) * g)}
    return fields


def test_axisym_operators_near_the_axis_converge():
    """Rings of uniform 3-D density (exact volumes), h = 1.5 a, a fixed region r < 0.3,
    |z| < 0.15 that holds the axis; references from the formulas (cylindrical coordinates):
    - A = 1 + 2 z: interpolated within the density error (2e-3), gradient exact (1e-10);
    - grad r^2 = (2 r, 0): exact (1e-10; the corrected gradient is the least-squares fit's);
    - corrected Laplacian (least-squares quadratic fit over the rings' points): lap z^2 = 2 and
      lap r^2 = 4 separately, exact (1e-8) at every ring, on the axis included;
    - Brookshaw: z^2 and r^2 within 5 % (its error near the axis; 1.3 % far from it);
    - Gaussian (s = 0.5): the corrected Laplacian's max error < 5 % of max |lap G| at a = 0.1
      (4.1 % measured) and falling with order > 1.7 (1.86 measured, a = 0.2 -> 0.1)."""
    hs, e_quad, e_grad, e_gauss = [], [], [], []
    s = 0.5
    for a in (0.2, 0.1):
        h = 1.5 * a
        x, n0 = uniform_rings(0.25 * a * a, a, r_max=0.3 + 2 * h, z_max=0.15 + 2 * h)
        ev = (x[:, 0] < 0.3) & (np.abs(x[:, 1]) < 0.15)
        r, z = x[:, 0], x[:, 1]
        fl = _cylindrical_fields(r, z, s)
        p = pairs(x, 2 * h, "axisym", ev)
        out1 = run_ops(x, h, "axisym", p, volumes=1 / n0, f=np.stack([1 + 2 * z, fl["gauss"][0]], 1))
        out2 = run_ops(x, h, "axisym", p, volumes=1 / n0, f=np.stack([fl["z2"][0], fl["r2"][0]], 1))
        it, gr = out1["interp"], out1["grad"]
        assert np.abs(it[ev, 0] - 1 - 2 * z[ev]).max() < 2e-3 * np.abs(1 + 2 * z[ev]).max()
        assert np.abs(gr[ev, 0, 0]).max() < 1e-10 and np.abs(gr[ev, 0, 1] - 2).max() < 1e-10
        for col, name in enumerate(("z2", "r2")):
            exact = fl[name][1][ev]
            lc, lb = out2["lap_c"][ev, col], out2["lap"][ev, col]
            print(f"\na = {a}: {name} corrected max rel err {np.abs(lc / exact - 1).max():.2e}, "
                  f"Brookshaw {np.abs(lb / exact - 1).max():.2e}")
            assert np.abs(lc / exact - 1).max() < 1e-8
            assert np.abs(lb / exact - 1).max() < 5e-2
        g_ex = np.stack([2 * r, np.zeros_like(r)], 1)
        hs.append(h)
        e_grad.append(np.abs(out2["grad"][ev, 1] - g_ex[ev]).max())
        assert e_grad[-1] < 1e-10  # the least-squares gradient: exact for r^2 up to the axis
        lg = fl["gauss"][1][ev]
        e_gauss.append(np.abs(out1["lap_c"][ev, 1] - lg).max() / np.abs(lg).max())
        e_quad.append(np.abs(out1["lap"][ev, 1] - lg).max() / np.abs(lg).max())
    print(f"axisym near axis: gradient errors {e_grad} order {orders(hs, e_grad)}; Gaussian "
          f"Laplacian rel errors corrected {e_gauss} order {orders(hs, e_gauss)}, Brookshaw {e_quad}")
    assert e_gauss[1] < 5e-2 and np.all(orders(hs, e_gauss) > 1.7)


# ---------------------------------------------------------------------------------------------
# diffusion
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("geometry, mean", [("3d", "arithmetic"), ("2d", "harmonic"), ("axisym", "arithmetic")])
def test_diffusion_conserves_total_counts(geometry, mean):
    """Random particles, signed random counts, random D, random h, a mask: sum_k dm_k/dt = 0
    to 1e-14 of sum_k |dm_k/dt|; dead particles get 0."""
    d = 3 if geometry == "3d" else 2
    rng = np.random.default_rng(3)
    n = 300
    x = rng.normal(size=(n, d))
    if geometry == "axisym":
        x[:, 0] = np.abs(x[:, 0])
        x[:3, 0] = 0.0  # rings on the axis
    h = rng.uniform(0.2, 0.4, n)
    m = rng.normal(size=n) * 1e6
    D = rng.uniform(0.0, 2.0, n)
    alive = rng.uniform(size=n) > 0.1
    nb = neighbors.allocate(x, 0.8, geometry=geometry, backend="kdtree")
    V = sph.volume(x, h, nb, geometry=geometry, mask=alive)
    rate = np.asarray(sph.diffusion_rate(m, D, x, h, V, nb, geometry=geometry, mask=alive, mean=mean))
    assert np.all(rate[~alive] == 0)
    assert np.abs(rate).sum() > 0
    assert abs(rate.sum()) < 1e-14 * np.abs(rate).sum()


def test_diffusion_spreads_a_gaussian_like_the_heat_kernel():
    """2-D lattice (dx = 1, h = 1.3), D = 1, counts of the Gaussian of variance s0^2 = 16 per
    axis, RK4 to t = 4: total conserved (1e-12), <|x|^2> grows by 4 D t within 1.5 %, and the
    concentration matches the exact Gaussian (s^2 = s0^2 + 2 D t) within 1.5 % of its peak.
    (The variance grows 1.05 % fast: Brookshaw's lattice error for h = 1.3 dx, see the lattice
    Laplacian test; the tolerance is 1.5 %.)"""
    n = 41
    x = lattice(n, 2) - n / 2
    h = 1.3
    p = pairs(x, 2 * h, "2d")
    V = sph.volume(x, h, p, geometry="2d")
    D = 1.0

    def gauss(s2):
        return np.exp(-np.sum(x**2, 1) / (2 * s2)) / (2 * np.pi * s2)

    m0 = jnp.asarray(gauss(16.0) * np.asarray(V))
    xj, Vj = jnp.asarray(x), jnp.asarray(V)
    rhs = jax.jit(lambda m: sph.diffusion_rate(m, D, xj, h, Vj, p, geometry="2d"))
    dt, steps = 0.05, 80

    def rk4(_, m):
        k1 = rhs(m)
        k2 = rhs(m + 0.5 * dt * k1)
        k3 = rhs(m + 0.5 * dt * k2)
        k4 = rhs(m + dt * k3)
        return m + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    m1 = np.asarray(jax.lax.fori_loop(0, steps, rk4, m0))
    t = dt * steps
    assert abs(m1.sum() - float(m0.sum())) < 1e-12 * float(m0.sum())
    var = lambda m: float(np.sum(m * np.sum(x**2, 1)) / np.sum(m))  # noqa: E731
    growth = var(m1) - var(np.asarray(m0))
    c1 = m1 / np.asarray(V)
    exact = gauss(16.0 + 2 * D * t)
    err = np.abs(c1 - exact).max() / exact.max()
    print(f"\nGaussian diffusion: variance growth {growth:.5f} (exact {4 * D * t}), profile error {err:.2e}")
    assert growth == pytest.approx(4 * D * t, rel=1.5e-2)
    assert err < 1.5e-2


# ---------------------------------------------------------------------------------------------
# transformations
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("geometry", ["3d", "axisym"])
def test_jit_vmap_grad(geometry):
    """Inside jit, grads wrt positions (with a coincident pair and, in axisym, rings on the
    axis) are finite and match central differences (rtol 1e-5); grad wrt counts and D, and vmap
    over h batches work. 3d: volume, gradient, Shepard interpolation; axisym: volume + diffusion."""
    d = 3 if geometry == "3d" else 2
    rng = np.random.default_rng(4)
    x = rng.uniform(0, 2, (80, d))
    x[1] = x[0]  # coincident particles
    if geometry == "axisym":
        x[2:4, 0] = 0.0
    h = 0.5
    p = pairs(x, 2 * h, geometry)
    m = rng.uniform(1, 2, 80)

    @jax.jit
    def loss(pos, counts, D):
        V = sph.volume(pos, h, p, geometry=geometry)
        if geometry == "3d":
            g = sph.gradient(counts, pos, h, V, p, geometry=geometry)
            s = sph.interpolate(counts, pos, h, V, p, geometry=geometry, normalize=True)
            return jnp.sum(g**2) + jnp.sum(s**2) + D * jnp.sum(V)
        rate = sph.diffusion_rate(counts, D, pos, h, V, p, geometry=geometry)
        return jnp.sum(rate**2) * 1e-2

    gx, gm, gD = jax.grad(loss, argnums=(0, 1, 2))(jnp.asarray(x), jnp.asarray(m), 0.7)
    assert np.all(np.isfinite(np.asarray(gx))) and np.all(np.isfinite(np.asarray(gm)))
    assert np.isfinite(float(gD))
    for (i, c) in [(5, 0), (7, d - 1)]:
        e = np.zeros_like(x)
        e[i, c] = 1e-6
        fd = (loss(jnp.asarray(x + e), m, 0.7) - loss(jnp.asarray(x - e), m, 0.7)) / 2e-6
        np.testing.assert_allclose(float(gx[i, c]), float(fd), rtol=1e-5)
    dens = jax.vmap(lambda s: sph.density(x, s, p, geometry=geometry))(jnp.array([0.4, 0.5]))
    np.testing.assert_allclose(dens[1], sph.density(x, 0.5, p, geometry=geometry), rtol=1e-14)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_bad_input():
    rng = np.random.default_rng(5)
    x = rng.uniform(0, 1, (30, 3))
    nb = neighbors.allocate(x, 0.5, backend="kdtree")
    p = nb.idx
    V = jnp.ones(30)
    with pytest.raises(ValueError, match="h: smoothing lengths must be finite and > 0"):
        sph.density(x, -0.1, p)
    with pytest.raises(ValueError, match=r"h: expected a scalar or shape \(30,\)"):
        sph.density(x, jnp.ones(7), p)
    with pytest.raises(ValueError, match=r"positions: expected shape \(N, 2\)"):
        sph.density(x, 0.2, p, geometry="axisym")
    with pytest.raises(ValueError, match="geometry: unknown value"):
        sph.density(x, 0.2, p, geometry="4d")
    with pytest.raises(ValueError, match="kernel: unknown value"):
        sph.density(x, 0.2, p, kernel="gaussian")
    bad = x.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="positions: non-finite value at particle 2"):
        sph.density(bad, 0.2, p)
    ax = x[:, :2].copy()
    ax[4, 0] = -1e-3
    with pytest.raises(ValueError, match="r must be >= 0"):
        sph.density(ax, 0.2, p, geometry="axisym")
    with pytest.raises(ValueError, match=r"pairs: expected an index array of shape \(2, C\)"):
        sph.density(x, 0.2, p[0])
    with pytest.raises(ValueError, match="pairs: expected integer"):
        sph.density(x, 0.2, p.astype(float))
    with pytest.raises(ValueError, match=r"mask: expected shape \(30,\)"):
        sph.density(x, 0.2, p, mask=np.ones(3, bool))
    with pytest.raises(ValueError, match="exceeds the neighbour list cutoff"):
        sph.density(x, 0.3, nb)  # support 2 * 0.3 > cutoff 0.5: sums would be truncated
    with pytest.raises(ValueError, match="neighbour list was built for"):
        sph.density(x[:, :2], 0.2, nb, geometry="2d")
    with pytest.raises(ValueError, match=r"values: expected shape \(30, ...\)"):
        sph.interpolate(jnp.ones(29), x, 0.2, V, p)
    with pytest.raises(ValueError, match=r"volumes: expected shape \(30,\)"):
        sph.gradient(jnp.ones(30), x, 0.2, 1.0, p)
    with pytest.raises(ValueError, match="volumes: expected values >= 0"):
        sph.laplacian(jnp.ones(30), x, 0.2, -V, p)
    with pytest.raises(ValueError, match=r"counts: expected shape \(30,\)"):
        sph.diffusion_rate(jnp.ones(31), 1.0, x, 0.2, V, p)
    with pytest.raises(ValueError, match="D: expected values >= 0"):
        sph.diffusion_rate(jnp.ones(30), -1.0, x, 0.2, V, p)
    with pytest.raises(ValueError, match="mean: unknown value"):
        sph.diffusion_rate(jnp.ones(30), 1.0, x, 0.2, V, p, mean="geometric")
    with pytest.raises(ValueError, match="eta: expected a positive number"):
        sph.adapt_smoothing_length(x, 0.2, p, eta=0.0)
    with pytest.raises(ValueError, match="n_iter: expected an integer >= 0"):
        sph.adapt_smoothing_length(x, 0.2, p, 1.2, -1)
    with pytest.raises(ValueError, match="h_min"):
        sph.adapt_smoothing_length(x, 0.2, p, 1.2, 2, h_min=1.0, h_max=0.5)
    with pytest.raises(ValueError, match="n_phi"):
        sph.density(x[:, :2], 0.2, p, geometry="axisym", n_phi=0)
