"""jaxspark.neighbors with a per-particle radius: pair sets against a brute-force numpy set,
the skin and radius-growth rebuild rules, overflow, jit / vmap, SPH sums on a two-resolution
cloud against dense sums, and the step on a uniform-h scene against a scalar-cutoff list."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from jaxspark import neighbors, sph
from jaxspark.kernels import CUBIC


def _pair_set(nbrs):
    idx = np.asarray(nbrs.idx)
    keep = idx[0] < nbrs.n_particles
    return set(zip(idx[0, keep].tolist(), idx[1, keep].tolist()))


def _brute(x, R, alive):
    """{(k, j): k != j, both alive, |x_k - x_j| < max(R_k, R_j)} by a dense distance matrix."""
    r = cdist(x, x)
    ok = (r < np.maximum(R[:, None], R[None, :])) & ~np.eye(len(x), dtype=bool)
    ok &= alive[:, None] & alive[None, :]
    k, j = np.nonzero(ok)
    return set(zip(k.tolist(), j.tolist()))


def _cloud(n, geometry, seed):
    """Positions in [0, 1]^d and h log-uniform over 1:16 (0.01 .. 0.16)."""
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    x = rng.uniform(0.0, 1.0, (n, d))
    h = 0.01 * 16.0 ** rng.uniform(0.0, 1.0, n)
    return x, h


def _two_resolution(n_fine, n_coarse, geometry, seed):
    """A fine patch (h 0.02) inside a coarse cloud (h 0.16): 1:8 in h."""
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    xf = 0.3 + 0.4 * rng.uniform(size=(n_fine, d))
    xc = rng.uniform(size=(n_coarse, d))
    x = np.concatenate([xf, xc])
    h = np.concatenate([np.full(n_fine, 0.02), np.full(n_coarse, 0.16)])
    return x, h


@pytest.mark.parametrize("geometry", ["3d", "2d", "axisym"])
def test_pairs_equal_brute_force_set(geometry):
    n = 400
    x, h = _cloud(n, geometry, seed=1)
    alive = np.ones(n, bool)
    alive[::9] = False
    R = CUBIC.support * h
    nbrs = neighbors.allocate(x, radius=R, geometry=geometry, mask=alive, backend="kdtree")
    assert nbrs.per_particle and not bool(neighbors.overflowed(nbrs))
    np.testing.assert_array_equal(np.asarray(nbrs.radius)[alive], R[alive])
    assert nbrs.cutoff == pytest.approx(R[alive].max(), rel=1e-15)
    got = _pair_set(nbrs)
    assert got == _brute(x, R, alive)  # no skin: exactly the set
    assert int(nbrs.n_pairs) == len(got)
    idx = np.asarray(nbrs.idx)
    assert np.all((idx[0] < n) == (idx[1] < n)) and idx.max() == n
    assert np.all(np.diff(idx[0]) >= 0)  # sorted by the particle a term belongs to
    # far fewer pairs than one global cutoff support * max(h)
    assert len(got) < 0.5 * len(_brute(x, np.full(n, R[alive].max()), alive))


def test_pairs_with_skin_and_many_radius_classes():
    """A skin fraction: pairs within max(R)(1 + sigma) listed, nothing beyond; > 16 distinct radii
    (log-binned classes) give the same exact set."""
    x, h = _cloud(300, "3d", seed=2)
    R = CUBIC.support * h
    sigma = 0.2
    nbrs = neighbors.allocate(x, radius=R, skin_fraction=sigma, backend="kdtree")
    got = _pair_set(nbrs)
    alive = np.ones(300, bool)
    assert got == _brute(x, R * (1 + sigma), alive)
    assert _brute(x, R, alive) <= got


@pytest.mark.slow  # jax-md compiles its cell list (~15 s on 2 cores)
def test_jax_md_per_particle_masks_far_pairs():
    x, h = _cloud(200, "2d", seed=3)
    alive = np.ones(200, bool)
    alive[:7] = False
    R = CUBIC.support * h
    nbrs = neighbors.allocate(x, radius=R, geometry="2d", mask=alive, backend="jax_md")
    assert not bool(neighbors.overflowed(nbrs))
    assert _pair_set(nbrs) == _brute(x, R, alive)
    assert int(nbrs.n_pairs) == len(_brute(x, R, alive))
    # idx holds the per-particle pairs only: a smaller capacity than jax-md's candidate list
    assert nbrs.idx.shape == (2, nbrs.capacity) and nbrs.capacity < nbrs.jmd.idx.shape[1]
    update = jax.jit(neighbors.update)
    y = x + 1e-3
    up = update(jnp.asarray(y), nbrs, jnp.asarray(alive), jnp.asarray(R))
    assert _pair_set(up) == _brute(y, R, alive) and not bool(neighbors.overflowed(up))
    # larger radii (within the cutoff): more pairs than the compacted capacity, flagged
    grown = np.minimum(2.0 * R, nbrs.cutoff)
    up = update(jnp.asarray(y), nbrs, jnp.asarray(alive), jnp.asarray(grown))
    assert bool(up.capacity_overflow)
    fixed = neighbors.reallocate(y, up, mask=alive, radius=grown)
    assert not bool(neighbors.overflowed(fixed)) and fixed.capacity > nbrs.capacity
    assert _pair_set(fixed) == _brute(y, grown, alive)


def test_update_skin_rule_and_radius_growth():
    x, h = _cloud(300, "2d", seed=4)
    R = CUBIC.support * h
    sigma = 0.5
    nbrs = neighbors.allocate(x, radius=R, geometry="2d", skin_fraction=sigma, growth=2.0,
                              backend="kdtree", capacity_multiplier=3.0)
    assert nbrs.cutoff == pytest.approx(2.0 * R.max())
    np.testing.assert_allclose(np.asarray(nbrs.radius), 2.0 * R, rtol=1e-15)
    step = jax.jit(neighbors.update)
    alive = np.ones(300, bool)
    # every particle moves by 0.4 x its own skin / 2: no rebuild, still every needed pair
    rng = np.random.default_rng(5)
    u = rng.normal(size=x.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    y = x + 0.4 * 0.5 * sigma * np.asarray(nbrs.radius)[:, None] * u
    up = step(jnp.asarray(y), nbrs, None, jnp.asarray(R))
    assert int(up.n_rebuilds) == 0
    assert _brute(y, np.asarray(nbrs.radius), alive) <= _pair_set(up)
    # one fine particle moves past its skin / 2: rebuild
    k = int(np.argmin(h))
    z = y.copy()
    z[k] += 0.6 * sigma * np.asarray(nbrs.radius)[k]
    assert int(step(jnp.asarray(z), nbrs, None, jnp.asarray(R)).n_rebuilds) == 1
    # h grows by 1.3 < sqrt(2): no rebuild; by 1.5 > sqrt(2): rebuild and R = 2 x new radius
    grown = R.copy()
    grown[k] *= 1.3
    assert int(step(jnp.asarray(y), nbrs, None, jnp.asarray(grown)).n_rebuilds) == 0
    grown[k] = 1.5 * R[k]
    up = step(jnp.asarray(y), nbrs, None, jnp.asarray(grown))
    assert int(up.n_rebuilds) == 1 and not bool(neighbors.overflowed(up))
    assert float(up.radius[k]) == pytest.approx(3.0 * R[k])
    assert _brute(y, np.asarray(up.radius), alive) <= _pair_set(up)
    # a radius beyond the cutoff: flagged, never a truncated sum
    big = R.copy()
    big[k] = 1.01 * nbrs.cutoff
    assert bool(neighbors.overflowed(step(jnp.asarray(y), nbrs, None, jnp.asarray(big))))
    fixed = neighbors.reallocate(y, nbrs, radius=big)
    assert fixed.cutoff >= big[k] and not bool(neighbors.overflowed(fixed))
    assert _brute(y, big, alive) <= _pair_set(fixed)


def test_overflow_flag_and_reallocation():
    x, h = _cloud(300, "3d", seed=6)
    R = CUBIC.support * h
    nbrs = neighbors.allocate(x, radius=R, growth=4.0, cutoff=4.0 * R.max(),
                              capacity_multiplier=1.0, backend="kdtree")
    # every h grows x3 (radius still below the cutoff): many more pairs than the capacity
    up = jax.jit(neighbors.update)(jnp.asarray(x), nbrs, None, jnp.asarray(3.0 * R))
    assert bool(up.capacity_overflow) and int(up.n_pairs) > up.capacity
    fixed = neighbors.reallocate(x, up, radius=3.0 * R)
    assert fixed.capacity > nbrs.capacity and not bool(neighbors.overflowed(fixed))
    assert _brute(x, 3.0 * R, np.ones(300, bool)) <= _pair_set(fixed)


def test_vmap_update_over_members():
    x, h = _cloud(150, "axisym", seed=7)
    R = CUBIC.support * h
    nbrs = neighbors.allocate(x, radius=R, geometry="axisym", backend="kdtree",
                              capacity_multiplier=2.0)
    shifts = jnp.asarray([0.0, 1e-3, 2e-3])
    ups = jax.jit(jax.vmap(lambda s: neighbors.update(jnp.asarray(x) + s, nbrs, None,
                                                       jnp.asarray(R))))(shifts)
    for i, s in enumerate(np.asarray(shifts)):
        one = jax.tree_util.tree_map(lambda a: a[i], ups)
        assert _pair_set(one) == _brute(x + s, R, np.ones(150, bool))


@pytest.mark.parametrize("geometry", ["3d", "axisym"])
def test_sph_sums_on_two_resolution_cloud_equal_dense_sums(geometry):
    """Density (gather h_k) and the symmetric h_kj kernel sums on the per-particle list equal
    the sums over every pair; in 3-D the density also equals the numpy brute-force sum."""
    from jaxspark import sph_engine

    x, h = _two_resolution(150, 150, geometry, seed=8)
    n = len(h)
    nbrs = neighbors.allocate(x, radius=CUBIC.support * h, geometry=geometry, backend="kdtree")
    k, j = np.nonzero(~np.eye(n, dtype=bool))
    dense = jnp.asarray(np.stack([k, j]).astype(np.int32))
    dens = np.asarray(sph.density(x, h, nbrs, geometry=geometry))
    ref = np.asarray(sph.density(x, h, dense, geometry=geometry))
    np.testing.assert_allclose(dens, ref, rtol=1e-12, atol=0)
    if geometry == "3d":
        w = np.asarray(CUBIC.w(jnp.asarray(cdist(x, x)), jnp.asarray(h)[:, None], 3))
        np.testing.assert_allclose(dens, w.sum(axis=1), rtol=1e-12, atol=0)
    alive = jnp.ones(n, bool)

    def sym_sum(idx):
        pg = sph_engine.pair_geometry(jnp.asarray(x), jnp.asarray(h), idx, alive,
                                      geometry=geometry, gather=False, symmetric=True)
        return np.asarray(jax.ops.segment_sum(jnp.where(pg.valid, pg.w, 0.0), pg.seg, n + 1)[:n])

    got, want = sym_sum(nbrs.idx), sym_sum(dense)
    assert np.count_nonzero(want) > 0.9 * n  # the test can see missing pairs
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    # the fine particles see a few dozen neighbours, not the coarse cutoff's count
    fine = np.asarray(nbrs.idx[0])[np.asarray(nbrs.idx[0]) < 150]
    coarse_cut = _brute(x, np.full(n, CUBIC.support * 0.16), np.ones(n, bool))
    assert fine.size < 0.5 * sum(1 for a, _ in coarse_cut if a < 150)


def _scalar_list(scene, state, capacity_multiplier=1.0):
    """The step's list as a scalar cutoff support x max(h) (x h_max_factor with adaptive h)."""
    from jaxspark.step import _neighbor_cutoff, neighbor_backend

    cutoff = _neighbor_cutoff(scene, state.h)
    span = max(hi - lo for lo, hi in scene.domain)
    return neighbors.allocate(
        state.positions, cutoff, geometry=scene.geometry,
        capacity_multiplier=scene.solver.neighbor_capacity * capacity_multiplier,
        skin=scene.solver.neighbor_skin * cutoff, mask=state.alive,
        backend=neighbor_backend(scene), box_margin=span + cutoff)


def _run_both(monkeypatch, scene):
    import jaxspark
    import jaxspark.step as stepmod

    stepmod.make_step.cache_clear()
    per = jaxspark.simulate(scene)
    assert stepmod.make_step(scene).neighbors(scene.initial_state()).per_particle
    monkeypatch.setattr(stepmod, "_allocate_neighbors", _scalar_list)
    stepmod.make_step.cache_clear()
    try:
        scalar = jaxspark.simulate(scene)
    finally:
        stepmod.make_step.cache_clear()
    return per, scalar


def test_step_uniform_h_scene_equals_scalar_cutoff_list(monkeypatch):
    """Uniform h: the per-particle list is the scalar list's pair set in the same order, so the
    run is bit for bit the same."""
    import jaxspark.scenes as scenes

    sc = scenes.get("gaussian-drift", n_per_axis=9, t_end=1e-11)
    assert np.ptp(np.asarray(sc.initial_state().h)) == 0.0
    per, scalar = _run_both(monkeypatch, sc)
    for name in ("positions", "counts", "h"):
        np.testing.assert_array_equal(np.asarray(getattr(per.state, name)),
                                      np.asarray(getattr(scalar.state, name)))


@pytest.mark.slow  # two step compilations (~40 s on 2 cores)
def test_step_adaptive_h_equals_scalar_cutoff_list_to_round_off(monkeypatch):
    """Adaptive h (h spreads after the first step): the per-particle list holds every pair with
    a nonzero kernel weight, so the run equals the scalar list's to round-off."""
    import dataclasses

    import jaxspark.scenes as scenes

    base = scenes.get("gaussian-drift", n_per_axis=9, t_end=1e-11)
    sc = base.replace(solver=dataclasses.replace(base.solver, adapt_h=True))
    per, scalar = _run_both(monkeypatch, sc)
    assert np.ptp(np.asarray(per.state.h)[np.asarray(per.state.alive)]) > 0
    for name in ("positions", "counts", "h"):
        np.testing.assert_allclose(np.asarray(getattr(per.state, name)),
                                   np.asarray(getattr(scalar.state, name)), rtol=1e-12, atol=0)


def test_adapt_h_clamped_per_particle_and_truncation_refused():
    """sph.adapt_smoothing_length on a per-particle list keeps h_k <= R_k / support (a large
    eta wants every h larger), so the density stays the dense sum; an h beyond R_k raises."""
    x, h = _two_resolution(120, 80, "2d", seed=9)
    n = len(h)
    nbrs = neighbors.allocate(x, radius=CUBIC.support * h, growth=1.5, geometry="2d",
                              backend="kdtree")
    h_new = np.asarray(sph.adapt_smoothing_length(x, h, nbrs, eta=4.0, geometry="2d"))
    cap = np.asarray(nbrs.radius) / CUBIC.support
    assert np.all(h_new <= cap * (1 + 1e-12)) and np.any(h_new > h * 1.4)
    k, j = np.nonzero(~np.eye(n, dtype=bool))
    dense = jnp.asarray(np.stack([k, j]).astype(np.int32))
    np.testing.assert_allclose(np.asarray(sph.density(x, h_new, nbrs, geometry="2d")),
                               np.asarray(sph.density(x, h_new, dense, geometry="2d")),
                               rtol=1e-12, atol=0)
    bad = h.copy()
    bad[3] = 1.6 * h[3]
    with pytest.raises(ValueError, match="exceeds its list radius"):
        sph.density(x, bad, nbrs, geometry="2d")
