"""The closed-form derivative rule of the ring field (jaxspark.field.axisym.ring_field's
custom JVP: second derivatives of the lifted ring potential) against JAX differentiating the
same formula op by op (axisym._ring_field_plain) and against central finite differences;
through the blocked direct sum (electric_field) too. float64; jit, vmap, grad, jvp, hessian."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import units
from jaxspark.field import axisym, electric_field

_SLOW = pytest.mark.slow
# default suite: the Plummer ring, which keeps the closed-form rule (kernel rings are the rings of
# 3-D kernel-softened points, jaxspark.field.ring_points, differentiated by JAX and checked
# against central differences in tests/test_axis_ring.py); the others are slow
FORMS = [("plummer", None), pytest.param("kernel", "cubic", marks=_SLOW), pytest.param("coulomb", None, marks=_SLOW),
         pytest.param("kernel", "wendland_c2", marks=_SLOW), pytest.param("kernel", "quintic", marks=_SLOW),
         pytest.param("kernel", "wendland_c4", marks=_SLOW)]


def _points(n=9, seed=0):
    """Targets and sources in a 5 cm box, with a self pair (target 0 = source 0), a target and a
    source on the axis (r = 0) and a pair inside every kernel support; per-pair lengths."""
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    lo, hi = jnp.array([0.0, -0.05]), jnp.array([0.05, 0.05])
    t = jax.random.uniform(k1, (n, 2), minval=lo, maxval=hi)
    s = jax.random.uniform(k2, (n, 2), minval=lo, maxval=hi)
    t = t.at[0].set(s[0]).at[1, 0].set(0.0).at[2].set(s[3] + jnp.array([1e-3, -2e-3]))
    s = s.at[4, 0].set(0.0)
    h = jax.random.uniform(k3, (n,), minval=0.004, maxval=0.03)
    return t, s, h


def _pair_sum(fn, form, kernel, t, s, h, w):
    """sum_ij w_ij . E(t_i; s_j, L_ij), L_ij = (h_i + h_j)/2 (the direct sum's pair length)."""
    L = 0.5 * (h[:, None] + h[None, :])
    er, ez = fn(t[:, 0][:, None], t[:, 1][:, None], s[:, 0][None, :], s[:, 1][None, :],
                form=form, kernel=kernel, length=L)
    return jnp.sum(w[0] * er + w[1] * ez)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("form,kernel", FORMS)
def test_ring_field_derivatives_match_autodiff_of_the_formula(form, kernel):
    """grad (w.r.t. targets, sources, h) and jvp of the custom rule equal JAX's derivative of
    the plain formula to 1e-10 relative (max norm over all entries); values are bit-identical."""
    t, s, h = _points()
    if form == "coulomb":  # the bare ring diverges on its own wire: move target 0 off it
        t = t.at[0].add(1e-3)
    w = jax.random.normal(jax.random.PRNGKey(5), (2,) + (t.shape[0], s.shape[0]))
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    tan = tuple(jax.random.normal(k, x.shape) * 1e-3 for k, x in zip(keys, (t, s, h)))

    def derivatives(fn):  # value, grad and jvp in one compiled call
        f = lambda t, s, h: _pair_sum(fn, form, kernel, t, s, h, w)  # noqa: E731
        return jax.jit(lambda *p: (f(*p), jax.grad(f, argnums=(0, 1, 2))(*p),
                                   jax.jvp(f, p, tan)[1]))(t, s, h)

    v_new, g_new, j_new = derivatives(axisym.ring_field)
    v_old, g_old, j_old = derivatives(axisym._ring_field_plain)
    assert float(v_new) == float(v_old)
    for a, b in zip(g_new[:2], g_old[:2]):
        assert _rel(a, b) < 1e-10
    if form != "coulomb":  # (bare Coulomb: no length dependence, both exactly 0)
        assert _rel(g_new[2], g_old[2]) < 1e-10
    assert np.all(np.isfinite(np.asarray(g_new[2])))
    assert abs(float(j_new) - float(j_old)) <= 1e-10 * abs(float(j_old))


@pytest.mark.parametrize("form,kernel", [("plummer", None), pytest.param("kernel", "cubic", marks=_SLOW)])
def test_ring_field_gradient_matches_central_differences(form, kernel):
    """jax.grad of a weighted sum of field components vs central differences (step 1e-6 of the
    coordinate scale, 1e-7 relative of the pair length) in every input: relative 1e-6."""
    t, s, h = _points(n=5, seed=3)
    w = jax.random.normal(jax.random.PRNGKey(2), (2, 5, 5))
    f = jax.jit(lambda t, s, h: _pair_sum(axisym.ring_field, form, kernel, t, s, h, w))
    g = jax.grad(f, argnums=(0, 1, 2))(t, s, h)
    for arg, eps in ((0, 1e-7), (1, 1e-7), (2, 1e-9)):
        x = (t, s, h)[arg]
        fd = np.zeros(x.shape)
        for idx in np.ndindex(x.shape):
            xp = [t, s, h]
            xp[arg] = x.at[idx].add(eps)
            fp = float(f(*xp))
            xp[arg] = x.at[idx].add(-eps)
            fd[idx] = (fp - float(f(*xp))) / (2 * eps)
        assert _rel(g[arg], fd) < 1e-6, arg


def test_ring_field_derivative_under_vmap():
    """vmap over sets of targets of jax.grad equals the per-set gradients (1e-12)."""
    t, s, h = _points(n=6, seed=1)
    w = jnp.ones((2, 6, 6))
    g = jax.jit(jax.grad(lambda t: _pair_sum(axisym.ring_field, "plummer", None, t, s, h, w)))
    ts = jnp.stack([t, t * 1.1, t.at[:, 1].add(0.01)])
    gv = jax.jit(jax.vmap(g))(ts)
    for i in range(3):
        assert _rel(gv[i], g(ts[i])) < 1e-12


@pytest.mark.slow
def test_ring_field_second_order_matches_plain():
    """The hessian of a quadratic in the field through the rule (JAX differentiates the rule)
    equals the plain formula's, 1e-9 relative."""
    t, s, h = _points(n=6, seed=1)

    def quad(fn):
        def L(t, h):
            Lh = 0.5 * (h[:, None] + h[None, :])
            er, ez = fn(t[:, 0][:, None], t[:, 1][:, None], s[:, 0][None, :], s[:, 1][None, :],
                        form="kernel", kernel="cubic", length=Lh)
            return jnp.sum(er * er + er * ez)
        return L

    H_new = jax.jit(jax.hessian(quad(axisym.ring_field), argnums=(0, 1)))(t, h)
    H_old = jax.jit(jax.hessian(quad(axisym._ring_field_plain), argnums=(0, 1)))(t, h)
    for a, b in zip(jax.tree_util.tree_leaves(H_new), jax.tree_util.tree_leaves(H_old)):
        assert _rel(a, b) < 1e-9


def test_electric_field_axisym_gradient_matches_plain_pair_sum():
    """The blocked direct sum (electric_field, axisym, Plummer rings, per-particle h, a masked
    particle): grad of sum(G . E) w.r.t. positions, charges and h equals JAX's derivative of an
    explicit all-pairs sum of the plain formula, 1e-10 relative; jacfwd agrees too."""
    n = 12
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(11), 4)
    x = jax.random.uniform(k1, (n, 2), minval=jnp.array([0.0, -0.03]), maxval=jnp.array([0.03, 0.03]))
    q = jax.random.normal(k2, (n,)) * 1e-9
    h = jax.random.uniform(k3, (n,), minval=0.003, maxval=0.01)
    G = jax.random.normal(k4, (n, 2))
    mask = jnp.arange(n) != 5
    ke = 1.0 / (4.0 * math.pi * units.EPS0)

    def new(x, q, h):
        E = electric_field(x, q, geometry="axisym", kernel="plummer", h=h, mask=mask)
        return jnp.sum(G * E)

    def old(x, q, h):
        qm = jnp.where(mask, q, 0.0)
        L = 0.5 * (h[:, None] + h[None, :])
        er, ez = axisym._ring_field_plain(x[:, 0][:, None], x[:, 1][:, None], x[:, 0][None, :],
                                          x[:, 1][None, :], form="plummer", kernel=None, length=L)
        E = ke * jnp.stack([er @ qm, ez @ qm], axis=-1)
        return jnp.sum(G * E)

    both = lambda f: jax.jit(lambda *p: (f(*p), jax.grad(f, argnums=(0, 1, 2))(*p)))(x, q, h)  # noqa: E731
    (v_new, g_new), (v_old, g_old) = both(new), both(old)
    assert _rel(v_new, v_old) < 1e-12
    for a, b in zip(g_new, g_old):
        assert _rel(a, b) < 1e-10
    j_new = jax.jit(jax.jacfwd(new))(x, q, h)
    assert _rel(j_new, g_old[0]) < 1e-10
