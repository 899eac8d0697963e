"""The split kernel sum (jaxspark.field.near: capped bare sum over all pairs + kernel correction
over near pairs) against the all-pairs kernel sum (direct_sum with the kernel pair model, an
independent code path), against scipy's quadrature of the ring of 3-D softened points at
a / h in {0.1, 0.5, 1, 2, 20}, at coincident and near-coincident particles (values and
gradients finite), and the overflow flags: a near pair missing from a list is detected and the
public field falls back to the all-pairs sum."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import neighbors
from jaxspark.field import direct, electric_field, near
from jaxspark.field.pair import PairModel, coulomb_constant

from test_axis_ring import _ring_reference, _targets


def _cloud(geometry, n, seed=0):
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    x = rng.uniform(0.0, 1.0, (n, d))
    if geometry == "axisym":
        x[:, 0] *= 0.5
        x[3, 0] = 0.0  # a ring on the axis
    x[5] = x[6]  # coincident particles
    x[7] = x[8] + 1e-9  # near-coincident
    q = rng.uniform(-1.0, 1.0, n) * 1e-12
    return jnp.asarray(x), jnp.asarray(q)


def _dense(model, x, q, h):
    if np.ndim(h) == 0:
        return direct.direct_sum(model, x, x, q, h)
    return direct.direct_sum(model, x, x, q, source_h=h, target_h=h)


@pytest.mark.parametrize("geometry", ["3d", "2d", pytest.param("axisym", marks=pytest.mark.slow)])
@pytest.mark.parametrize("per_particle", [False, True])
def test_split_equals_all_pairs_kernel_sum(geometry, per_particle):
    """Host k-d tree list, a neighbour list and the device cell list all give the all-pairs
    kernel sum to rounding (1e-12 of max |E|), coincident particles included."""
    n = 120
    x, q = _cloud(geometry, n)
    h = jnp.asarray(np.random.default_rng(1).uniform(0.04, 0.09, n)) if per_particle else 0.06
    model = PairModel(geometry, "kernel", "cubic")
    ref = np.asarray(_dense(model, x, q, h))
    scale = np.max(np.abs(ref))
    E_kd, ovf = near.kernel_field(model, x, q, h)
    assert not bool(ovf)
    np.testing.assert_allclose(np.asarray(E_kd), ref, rtol=0, atol=1e-12 * scale)
    nb = neighbors.allocate(np.asarray(x), 2.0 * float(np.max(h)), geometry=geometry, skin=0.0)
    E_nb, ovf = near.kernel_field(model, x, q, h, neighbors=nb)
    assert not bool(ovf)
    np.testing.assert_allclose(np.asarray(E_nb), ref, rtol=0, atol=1e-12 * scale)
    hv = jnp.broadcast_to(jnp.asarray(h), (n,))
    E_c, ovf = near._near_candidates(model, x, q * coulomb_constant(geometry), hv, n, 2.0)
    far = _dense(PairModel(geometry, "capped"), x, q, 2.0 * h)
    assert not bool(ovf)
    np.testing.assert_allclose(np.asarray(E_c + far), ref, rtol=0, atol=1e-12 * scale)
    assert np.all(np.isfinite(np.asarray(E_kd)))


@pytest.mark.slow  # compiles the kernel ring twice (near pass and all-pairs fallback)
@pytest.mark.parametrize("a_over_h", [0.1, 0.5, 1.0, 2.0, 20.0])
def test_split_ring_matches_quadrature_of_softened_points(a_over_h):
    """A unit ring at (a, 0) and zero-charge probes at the targets of test_axis_ring (its own
    wire, inside and at the edge of the support, the axis, outside): electric_field (split) at
    the probes and at the ring itself (its own ring field) equals scipy's quadrature of the
    3-D cubic-softened points to 1e-6 of |E| (float64)."""
    h = 0.01
    a = a_over_h * h
    t = _targets(a, h)
    x = jnp.asarray([(a, 0.0)] + t)
    q = jnp.asarray([1.0] + [0.0] * len(t))
    E = np.asarray(electric_field(x, q, geometry="axisym", kernel="cubic", h=h))
    c = coulomb_constant("axisym")
    for i, (r, z) in enumerate([(a, 0.0)] + t):
        _, er, ez = _ring_reference("cubic", r, z, a, h)
        scale = math.hypot(er, ez) * c
        assert abs(E[i, 0] - c * er) < 1e-6 * scale and abs(E[i, 1] - c * ez) < 1e-6 * scale, (r, z)


@pytest.mark.parametrize("geometry", ["3d", pytest.param("axisym", marks=pytest.mark.slow)])
def test_coincident_values_and_gradients_finite(geometry):
    """Coincident and near-coincident particles (and rings): field and its gradient w.r.t.
    positions, charges and h are finite and equal the all-pairs kernel sum's (1e-9)."""
    x, q = _cloud(geometry, 40, seed=3)
    h = jnp.full((40,), 0.15)
    model = PairModel(geometry, "kernel", "cubic")

    def loss_split(x, q, h):
        return jnp.sum(jnp.sin(1e-3 * electric_field(x, q, geometry=geometry, kernel="cubic", h=h)))

    def loss_dense(x, q, h):
        return jnp.sum(jnp.sin(1e-3 * _dense(model, x, q, h)))

    g1 = jax.grad(loss_split, (0, 1, 2))(x, q, h)
    g0 = jax.grad(loss_dense, (0, 1, 2))(x, q, h)
    for a, b in zip(g1, g0):
        assert np.all(np.isfinite(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-9 * float(jnp.max(jnp.abs(b))))


def test_jit_and_vmap():
    """jit (traced positions: default capacity) and vmap over charge sets equal the loop."""
    x, q = _cloud("3d", 60)
    qs = jnp.stack([q, -0.5 * q + 1e-13])
    f = jax.jit(jax.vmap(lambda qq: electric_field(x, qq, kernel="cubic", h=0.08)))
    out = f(qs)
    model = PairModel("3d", "kernel", "cubic")
    for k in range(2):
        ref = _dense(model, x, qs[k], 0.08)
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref), rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(ref))))


@pytest.mark.slow
def test_missing_near_pairs_are_flagged_and_fall_back():
    """Too few slots, a list shorter than the kernel support, or an overflowed neighbour list:
    the split sum reports overflow (its value is then wrong: the check can fail), and
    electric_field returns the all-pairs kernel sum instead."""
    geometry = "axisym"
    x, q = _cloud(geometry, 80)
    h = 0.08
    model = PairModel(geometry, "kernel", "cubic")
    ref = np.asarray(_dense(model, x, q, h))
    tol = 1e-12 * np.max(np.abs(ref))
    # (a) host list with too small a capacity
    E, ovf = near.kernel_field(model, x, q, h, capacity=64)
    assert bool(ovf) and np.max(np.abs(np.asarray(E) - ref)) > 1e3 * tol
    # (b) a neighbour list whose cutoff is below support x h
    short = neighbors.allocate(np.asarray(x), 1.5 * h, geometry=geometry, skin=0.0)
    E, ovf = near.kernel_field(model, x, q, h, neighbors=short)
    assert bool(ovf) and np.max(np.abs(np.asarray(E) - ref)) > 1e3 * tol
    np.testing.assert_allclose(np.asarray(electric_field(x, q, geometry=geometry, kernel="cubic", h=h,
                                                         neighbors=short)), ref, rtol=0, atol=tol)
    # (c) a list flagged as overflowed by its own update
    ok = neighbors.allocate(np.asarray(x), 2.0 * h, geometry=geometry, skin=0.0)
    bad = ok.__class__(**{**{f: getattr(ok, f) for f in ok.__dataclass_fields__},
                          "capacity_overflow": jnp.asarray(True)})
    assert bool(near.kernel_field(model, x, q, h, neighbors=bad)[1])
    assert not bool(near.kernel_field(model, x, q, h, neighbors=ok)[1])
    # (d) the device cell list with too few slots
    hv = jnp.full((80,), h)
    _, ovf = near._near_candidates(model, x, q, hv, 4, 2.0)
    assert bool(ovf)
    # electric_field under jit with the default capacity still gives the right answer
    np.testing.assert_allclose(np.asarray(jax.jit(lambda x: electric_field(
        x, q, geometry=geometry, kernel="cubic", h=0.5))(x)), np.asarray(_dense(model, x, q, 0.5)),
        rtol=0, atol=1e-12 * float(np.max(np.abs(np.asarray(_dense(model, x, q, 0.5))))))
