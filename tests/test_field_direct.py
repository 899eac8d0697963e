"""Direct-sum field and potential in 3d and 2d: analytic fields, Gauss's law, Newton's third law,
E = -grad phi, independent numpy references, blocking, mask, jit / vmap / grad, memory."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import units
from jaxspark.field import direct, electric_field, electric_potential, field_at, potential_at
from jaxspark.field.pair import resolve_pair_model
from jaxspark.kernels import softened_charge

from _kernel_reference import softened as _softened

K3 = 1.0 / (4 * math.pi * units.EPS0)
K2 = 1.0 / (2 * math.pi * units.EPS0)

N = 97  # not a multiple of any block size
RNG = np.random.default_rng(11)
X3 = RNG.uniform(-1.0, 1.0, (N, 3))
X2 = RNG.uniform(-1.0, 1.0, (N, 2))
Q = RNG.normal(size=N) * 1e-9
HV = RNG.uniform(0.05, 0.2, N)

SOFT = {
    "coulomb": dict(),
    "alpha": dict(softening=0.05),
    "plummer": dict(kernel="plummer", h=0.1),
    "cubic": dict(kernel="cubic", h=0.1),
    "wendland_c2_varh": dict(kernel="wendland_c2", h=HV),
}


def _reference(x, q, geometry, kw):
    """Independent numpy all-pairs reference (self excluded) from the formulas in pair.py's table
    (kernel-softened charges from _softened, not from jaxspark.kernels)."""
    d = x.shape[1]
    dx = x[:, None, :] - x[None, :, :]
    r2 = np.sum(dx * dx, -1)
    off = ~np.eye(len(x), dtype=bool)
    h = kw.get("h", None)
    if h is not None and np.ndim(h) == 1:
        h = 0.5 * (h[:, None] + h[None, :])
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(r2)
        kern = kw.get("kernel")
        if d == 3:
            if kern is None and "softening" not in kw:
                g, p = r2**-1.5, 1 / r
            elif kern is None:
                al = kw["softening"]
                g, p = 1 / (r * (r2 + al**2)), np.arctan(al / r) / al
            elif kern == "plummer":
                g, p = (r2 + h**2) ** -1.5, (r2 + h**2) ** -0.5
            else:
                gq, pq = _softened(kern, 3, r / h)
                g, p = gq / h**3, pq / h
            c = K3
        else:
            if kern is None and "softening" not in kw:
                g, p = 1 / r2, -np.log(r)
            elif kern is None or kern == "plummer":
                L = kw.get("softening", h)
                g, p = 1 / (r2 + L**2), -0.5 * np.log(r2 + L**2)
            else:
                gq, pq = _softened(kern, 2, r / h)
                g, p = gq / h**2, pq - np.log(h)
            c = K2
    g = np.where(off, g, 0.0)
    p = np.where(off, p, 0.0)
    E = c * np.einsum("ij,ijk,j->ik", g, dx, q)
    phi = c * p @ q
    return E, phi


REF_CASES = [("3d", k) for k in SOFT] + [("2d", "coulomb"), ("2d", "alpha"), ("2d", "wendland_c2_varh")] + [
    pytest.param("2d", k, marks=pytest.mark.slow) for k in ("plummer", "cubic")]


@pytest.mark.parametrize("geometry,name", REF_CASES)
def test_direct_matches_numpy_reference(geometry, name):
    """electric_field / electric_potential vs an independent all-pairs numpy sum (1e-12), and
    field_at at the particles (with target_h for variable h) equals electric_field."""
    x = X3 if geometry == "3d" else X2
    kw = SOFT[name]
    E = np.asarray(electric_field(x, Q, geometry=geometry, **kw))
    phi = np.asarray(electric_potential(x, Q, geometry=geometry, **kw))
    E_ref, phi_ref = _reference(x, Q, geometry, kw)
    np.testing.assert_allclose(E, E_ref, rtol=1e-12, atol=1e-12 * np.abs(E_ref).max())
    np.testing.assert_allclose(phi, phi_ref, rtol=1e-12, atol=1e-12 * np.abs(phi_ref).max())
    if name != "coulomb":  # bare: field_at would include nothing different either, but skip r=0 by design
        th = HV if np.ndim(kw.get("h", 0.0)) == 1 else None
        E_at = np.asarray(field_at(x, x, Q, geometry=geometry, target_h=th, **kw))
        np.testing.assert_allclose(E_at, E, rtol=1e-13, atol=1e-13 * np.abs(E).max())


@pytest.mark.parametrize("geometry", ["3d", "2d"])
def test_newton_third_law(geometry):
    """sum_k Q_k E_k = 0 to round-off (1e-13 of sum |Q_k E_k|) for every softening, variable h too."""
    x = X3 if geometry == "3d" else X2
    for kw in SOFT.values():
        F = Q[:, None] * np.asarray(electric_field(x, Q, geometry=geometry, **kw))
        assert np.all(np.abs(F.sum(0)) <= 1e-13 * np.abs(F).sum(0)), kw


@pytest.mark.parametrize("geometry", ["3d", pytest.param("2d", marks=pytest.mark.slow), "axisym"])
def test_field_is_minus_grad_potential(geometry):
    """E = -grad phi: jax.grad of potential_at w.r.t. the targets equals -field_at (1e-10), and
    -dU/dx_k = Q_k E_k with U = 1/2 sum Q phi from electric_potential (self terms handled
    consistently: excluded in 3d/2d, the finite self ring included in axisym), variable h."""
    rng = np.random.default_rng(5)
    d = 3 if geometry == "3d" else 2
    n = 24
    x = rng.uniform(0.0, 1.0, (n, d))
    q = rng.normal(size=n) * 1e-9
    tg = jnp.asarray(rng.uniform(0.0, 1.0, (5, d)))
    kws = [dict(kernel="cubic", h=rng.uniform(0.05, 0.2, n))]
    if geometry != "axisym":  # the ring forms are checked pair by pair in test_field_axisym
        kws.append(dict())
        gphi = jax.jit(jax.grad(lambda t: potential_at(t, x, q, geometry=geometry, **kws[0]).sum()))(tg)
        E = field_at(tg, x, q, geometry=geometry, **kws[0])
        np.testing.assert_allclose(np.asarray(-gphi), np.asarray(E), rtol=1e-10, atol=1e-10 * np.abs(E).max())
    for kw in kws:
        U = lambda p: 0.5 * jnp.sum(q * electric_potential(p, q, geometry=geometry, **kw))
        F = q[:, None] * np.asarray(electric_field(x, q, geometry=geometry, **kw))
        # (axisym kernel rings: field and potential are separate quadratures of the ring, ~1e-9 each)
        tol = 1e-8 if geometry == "axisym" else 1e-9
        # jitted: one compile of the gradient instead of its op-by-op dispatch (half the time)
        np.testing.assert_allclose(-np.asarray(jax.jit(jax.grad(U))(jnp.asarray(x))), F, rtol=tol,
                                   atol=1e-10 * np.abs(F).max())


@pytest.mark.parametrize("geometry", ["3d", "2d"])
def test_pair_factors_field_is_minus_grad_potential(geometry):
    """Pair level, every form: g(r) r_vec = -grad p(r) (jax.grad, 1e-11), finite grads at r = 0."""
    from jaxspark.field.pair import point_field_factor, point_potential_factor

    d = 3 if geometry == "3d" else 2
    rng = np.random.default_rng(4)
    dx = jnp.asarray(rng.normal(size=(8, d)) * 0.1)
    cases = ((0.0, None, 0.0), (0.05, None, 0.05), (0.0, "plummer", 0.07), (0.0, "cubic", 0.07), (0.0, "quintic", 0.05))

    @jax.jit
    def check(dx):  # one compilation for all forms
        out = []
        for soft, kern, L in cases:
            model = resolve_pair_model(geometry, soft, kern)
            p = lambda v: point_potential_factor(model, jnp.sum(v * v), L)
            g = jax.vmap(jax.grad(p))(dx)
            f = point_field_factor(model, jnp.sum(dx * dx, 1), L)[:, None] * dx
            gz = jax.grad(lambda v: point_field_factor(model, jnp.sum(v * v), L) + p(v))(jnp.zeros(d))
            out.append((f, g, gz))
        return out

    for f, g, gz in check(dx):
        np.testing.assert_allclose(np.asarray(f), -np.asarray(g), rtol=1e-11, atol=1e-11 * float(jnp.abs(f).max()))
        assert np.all(np.isfinite(np.asarray(gz)))


def test_uniform_sphere_inside_outside():
    """Uniformly charged ball (R = 1, Q = 1 uC) sampled by 20000 random cubic-spline charges
    (h = 0.05). Away from the surface (|r - R| > 2h) the expected field of the smeared sample is
    exactly the analytic one (Q r/(4 pi eps0 R^3) inside, Q/(4 pi eps0 r^2) outside); the test
    allows 5 standard errors of the sample mean, estimated from the per-pair contributions
    (sigma_E = sqrt(N var_j(N E_j))/N...), so it fails only with probability ~1e-6 per component."""
    rng = np.random.default_rng(2024)
    n, R, Qt, h = 20000, 1.0, 1e-6, 0.05
    u = rng.normal(size=(n, 3))
    x = u / np.linalg.norm(u, axis=1, keepdims=True) * R * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    q = np.full(n, Qt / n)
    t = np.array([[0.0, 0.0, 0.3], [0.5, 0.2, -0.1], [0.0, 0.6, 0.0], [1.3, 0.0, 0.0], [0.9, 1.2, 0.8], [0.0, 0.0, -3.0]])
    E = np.asarray(field_at(t, x, q, kernel="cubic", h=h))
    rt = np.linalg.norm(t, axis=1)
    E_ref = np.where(rt[:, None] < R, Qt * K3 * t / R**3, Qt * K3 * t / rt[:, None] ** 3)
    sc = softened_charge("cubic", 3)
    for i in range(len(t)):
        dx = t[i] - x
        g = np.asarray(sc.field_factor(np.sum(dx * dx, 1) / h**2)) / h**3
        contrib = K3 * Qt * g[:, None] * dx  # N times each charge's term
        se = contrib.std(0) / np.sqrt(n)
        assert np.all(np.abs(E[i] - E_ref[i]) < 5 * se + 1e-12 * np.abs(E_ref[i]).max()), (i, E[i], E_ref[i], se)


def test_point_charge_spline_is_coulomb_beyond_support():
    """One smeared charge: field_at equals Q/(4 pi eps0 r^2) exactly beyond 2h, is finite at r = 0
    (zero), with finite gradients there; 2d: lam/(2 pi eps0 r) and -lam ln r/(2 pi eps0)."""
    h, Qc = 0.1, 2e-9
    r = np.array([0.2, 0.25, 1.0, 7.0])
    for d, C, pw, kern in ((3, K3, 2, "cubic"), (2, K2, 1, "wendland_c2")):
        tg = np.zeros((len(r) + 1, d))
        tg[:-1, 0] = r
        if True:
            E = np.asarray(field_at(tg, np.zeros((1, d)), np.array([Qc]), geometry=f"{d}d", kernel=kern, h=h))
            np.testing.assert_allclose(E[:-1, 0], C * Qc / r**pw, rtol=1e-14)
            assert np.all(E[-1] == 0.0)
            phi = np.asarray(potential_at(tg, np.zeros((1, d)), np.array([Qc]), geometry=f"{d}d", kernel=kern, h=h))
            ref = C * Qc * (1 / r if d == 3 else -np.log(r))
            np.testing.assert_allclose(phi[:-1], ref, rtol=1e-14, atol=1e-14 * np.abs(ref).max())
            assert np.isfinite(phi[-1])
            g = jax.grad(lambda s: potential_at(jnp.zeros((1, d)), s, jnp.array([Qc]), geometry=f"{d}d", kernel=kern, h=h)[0])(jnp.zeros((1, d)))
            assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("geometry", ["3d", "2d"])
def test_gauss_law_flux(geometry):
    """Flux through the unit sphere (3d: Gauss-Legendre x trapezoid, 48 x 96) or circle (2d,
    trapezoid, 256 points; per unit length) = Q_inside/eps0 to 1e-8, bare and spline charges."""
    rng = np.random.default_rng(9)
    d = 3 if geometry == "3d" else 2
    xin = rng.uniform(-0.4, 0.4, (10, d))
    xout = rng.uniform(1.4, 2.0, (6, d)) * rng.choice([-1, 1], (6, d))
    x = np.vstack([xin, xout])
    q = rng.normal(size=16) * 1e-9
    if d == 3:
        ct, wt = np.polynomial.legendre.leggauss(48)
        ph = np.arange(96) * 2 * math.pi / 96
        C, P = np.meshgrid(ct, ph, indexing="ij")
        S = np.sqrt(1 - C**2)
        nrm = np.stack([S * np.cos(P), S * np.sin(P), C], -1).reshape(-1, 3)
        w = (wt[:, None] * np.full(96, 2 * math.pi / 96)[None, :]).ravel()
    else:
        ph = np.arange(256) * 2 * math.pi / 256
        nrm = np.stack([np.cos(ph), np.sin(ph)], -1)
        w = np.full(256, 2 * math.pi / 256)
    for kw in (dict(), dict(kernel="cubic", h=0.1)):
        E = np.asarray(field_at(nrm, x, q, geometry=geometry, **kw))
        flux = np.sum(np.sum(E * nrm, 1) * w)
        assert abs(flux - q[:10].sum() / units.EPS0) < 1e-8 * np.abs(q).sum() / units.EPS0


def test_blocking_mask_and_dtype():
    """Block sizes 7, 97 and the default give the same field (1e-13); a mask zeroes the
    dead particles' charges but still computes their field; float32 in -> float32 out."""
    model = resolve_pair_model("3d", 0.0, "cubic")
    ref = np.asarray(direct.direct_sum(model, X3, X3, Q, 0.1, block=97))
    for b in (7, None):
        np.testing.assert_allclose(np.asarray(direct.direct_sum(model, X3, X3, Q, 0.1, block=b)), ref, rtol=1e-13, atol=1e-13 * np.abs(ref).max())
    mask = np.arange(N) % 3 != 0
    Em = np.asarray(electric_field(X3, Q, kernel="cubic", h=0.1, mask=jnp.asarray(mask)))
    E0 = np.asarray(electric_field(X3, np.where(mask, Q, 0.0), kernel="cubic", h=0.1))
    np.testing.assert_array_equal(Em, E0)
    assert np.all(np.abs(Em[~mask]).sum(1) > 0)
    E32 = electric_field(jnp.asarray(X3, jnp.float32), jnp.asarray(Q, jnp.float32), kernel="cubic", h=0.1)
    assert E32.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(E32, np.float64), ref, rtol=1e-4, atol=1e-5 * np.abs(ref).max())


def test_jit_vmap_grad_against_finite_differences():
    """jit of the public function, vmap over 3 charge sets (== one set at a time), and grad of a
    scalar loss w.r.t. positions and charges vs central differences (relative 1e-6): 3d cubic
    kernel with variable h, and axisym (rings, cubic kernel, scalar h)."""
    rng = np.random.default_rng(1)
    for geometry, d in (("3d", 3), ("axisym", 2)):
        n = 16
        x = jnp.asarray(rng.uniform(0.05, 1.0, (n, d)))
        qs = jnp.asarray(rng.normal(size=(3, n)) * 1e-9)
        h = jnp.asarray(rng.uniform(0.1, 0.2, n)) if geometry == "3d" else 0.15
        kw = dict(geometry=geometry, kernel="cubic", h=h)
        f = jax.jit(lambda p, c: electric_field(p, c, **kw))
        if geometry == "3d":
            Ev = jax.vmap(lambda c: f(x, c))(qs)
            for k in range(3):
                one = np.asarray(f(x, qs[k]))  # equal to round-off of the sum's scale
                np.testing.assert_allclose(np.asarray(Ev[k]), one, rtol=1e-13,
                                           atol=1e-13 * np.abs(one).max())
        w = rng.normal(size=(n, d))
        gx, gq = jax.jit(jax.grad(lambda p, c: jnp.sum(w * f(p, c)) * 1e-3, argnums=(0, 1)))(x, qs[0])
        loss = lambda p, c: float(np.sum(w * np.asarray(f(p, c)))) * 1e-3  # reuses f's executable
        xn, qn = np.asarray(x), np.asarray(qs[0])
        for (i, j) in [(0, 0), (5, 1), (11, d - 1)]:
            e = 1e-6
            xp, xm = xn.copy(), xn.copy()
            xp[i, j] += e
            xm[i, j] -= e
            fd = (loss(xp, qn) - loss(xm, qn)) / (2 * e)
            assert abs(float(gx[i, j]) - fd) <= 1e-6 * abs(fd) + 1e-9 * float(jnp.abs(gx).max())
        for i in (2, 9):
            e = 1e-12
            qp, qm = qn.copy(), qn.copy()
            qp[i] += e
            qm[i] -= e
            fd = (loss(xn, qp) - loss(xn, qm)) / (2 * e)
            assert abs(float(gq[i]) - fd) <= 1e-6 * abs(fd)


def test_gradient_memory_is_o_n_times_block():
    """Compiled temporary memory of the field and of its gradient (positions + charges) stays far
    below one N x N float64 array (N = 3000: 72 MB); no N x N residuals are stored."""
    n = 3000
    x = jnp.asarray(np.random.default_rng(0).uniform(size=(n, 3)))
    q = jnp.full((n,), 1e-12)
    nn = n * n * 8
    fwd = jax.jit(lambda p, c: electric_field(p, c, kernel="cubic", h=0.02)).lower(x, q).compile()
    grad = jax.jit(jax.grad(lambda p, c: jnp.sum(electric_field(p, c, kernel="cubic", h=0.02) ** 2), argnums=(0, 1))).lower(x, q).compile()
    for c in (fwd, grad):
        mem = c.memory_analysis()
        assert mem.temp_size_in_bytes < 0.2 * nn, mem.temp_size_in_bytes
