"""jaxspark.neighbors: pair lists against brute force, skin, overflow -> reallocation, box checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.distance import cdist

from jaxspark import neighbors, sph
from jaxspark.kernels import CUBIC


def _pair_set(nbrs):
    idx = np.asarray(nbrs.idx)
    n = nbrs.n_particles
    keep = idx[0] < n
    return set(zip(idx[0, keep].tolist(), idx[1, keep].tolist()))


def _brute_pairs(x, cutoff, alive=None):
    r = cdist(x, x)
    ok = (r < cutoff) & ~np.eye(len(x), dtype=bool)
    if alive is not None:
        ok &= alive[:, None] & alive[None, :]
    k, j = np.nonzero(ok)
    return set(zip(k.tolist(), j.tolist()))


def _brute_density(x, h, dim, alive=None):
    """N_k = sum_j W(r_kj, h) over alive j (self included), by a dense distance matrix."""
    w = np.asarray(CUBIC.w(jnp.asarray(cdist(x, x)), h, dim))
    if alive is not None:
        w = w * alive[None, :]
    return w.sum(axis=1)


def _cloud(n, d, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * scale
    return x


@pytest.mark.parametrize(
    "backend, geometry",
    [("kdtree", "3d"), ("kdtree", "2d"), ("kdtree", "axisym")],
)
def test_pairs_equal_brute_force(backend, geometry):
    d = 3 if geometry == "3d" else 2
    x = _cloud(300, d, seed=1)
    if geometry == "axisym":
        x[:, 0] = np.abs(x[:, 0])
    alive = np.ones(300, bool)
    alive[::7] = False
    cutoff = 0.6
    nbrs = neighbors.allocate(x, cutoff, geometry=geometry, backend=backend, mask=alive)
    assert not bool(neighbors.overflowed(nbrs))
    assert nbrs.idx.shape == (2, nbrs.capacity)
    got = _pair_set(nbrs)
    want = _brute_pairs(x, cutoff, alive)
    # every pair closer than the cutoff is present; nothing beyond cutoff (+ the float32 pad)
    assert want <= got
    r = cdist(x, x)
    assert all(r[k, j] < cutoff * (1 + 1e-5) for k, j in got)
    # symmetric, no self pairs, padding = N
    assert all((j, k) in got for k, j in got)
    assert all(k != j for k, j in got)
    idx = np.asarray(nbrs.idx)
    assert np.all((idx[0] < 300) == (idx[1] < 300)) and idx.max() == 300


def test_neighbor_pairs_convenience_and_ladder():
    x = _cloud(200, 2, seed=2)
    nbrs = neighbors.neighbor_pairs(x, 0.5, geometry="2d")
    assert not bool(nbrs.did_buffer_overflow)
    assert _brute_pairs(x, 0.5) <= _pair_set(nbrs)
    # capacities sit on the 2^(1/4) ladder from 32
    k = np.log(nbrs.capacity / 32) / np.log(2**0.25)
    assert abs(k - round(k)) < 0.05 or nbrs.capacity == int(np.ceil(32 * 2 ** (round(k) / 4)))
    assert neighbors.ladder(1000) >= 1000 and neighbors.ladder(1000) < 1000 * 2**0.25 + 1
    # same need -> same capacity and static config (no recompilation after a reallocation)
    again = neighbors.reallocate(x + 1e-3, nbrs, capacity_multiplier=1.0)
    assert again.capacity == nbrs.capacity and again.box_size == nbrs.box_size


@pytest.mark.parametrize("backend", ["kdtree"])
def test_skin_skips_rebuilds_and_stays_exact(backend):
    x = _cloud(250, 2, seed=3)
    h = 0.2
    cutoff = CUBIC.support * h
    nbrs = neighbors.allocate(x, cutoff, geometry="2d", skin=0.1, backend=backend)
    step = jax.jit(neighbors.update)
    rng = np.random.default_rng(4)
    y = x.copy()
    rebuilds = []
    for _ in range(12):
        y = y + rng.normal(size=y.shape) * 0.004  # ~2 % of the skin per step
        nbrs = step(jnp.asarray(y), nbrs)
        rebuilds.append(int(nbrs.n_rebuilds))
        dens = np.asarray(sph.density(y, h, nbrs, geometry="2d"))
        np.testing.assert_allclose(dens, _brute_density(y, h, 2), rtol=1e-12, atol=0)
    assert not bool(neighbors.overflowed(nbrs))
    assert rebuilds[0] == 0  # first small moves reuse the list
    assert rebuilds[-1] < 12  # most steps skip the rebuild
    # a big move triggers a rebuild
    nbrs = step(jnp.asarray(y + np.array([0.2, 0.0])), nbrs)
    assert int(nbrs.n_rebuilds) == rebuilds[-1] + 1


@pytest.mark.parametrize("backend", ["kdtree", "jax_md"])
def test_overflow_is_detected_and_run_checked_recovers(backend):
    """Tiny capacity + a chunk that compresses the cloud: overflow flagged, list reallocated,
    chunk recomputed; the final density equals the brute-force sum (rtol 1e-12)."""
    x = _cloud(200, 2, seed=5, scale=1.0)
    h = 0.1
    cutoff = CUBIC.support * h
    nbrs = neighbors.allocate(x, cutoff, geometry="2d", capacity_multiplier=1.0, backend=backend)
    cap0 = nbrs.capacity

    @jax.jit
    def chunk(pos, nbrs):
        def body(i, c):
            p, nb = c
            p = p * 0.9  # contract: more and more pairs
            return p, neighbors.update(p, nb)

        return jax.lax.fori_loop(0, 6, body, (pos, nbrs))

    pos_end, nb_end = chunk(jnp.asarray(x), nbrs)
    assert bool(neighbors.overflowed(nb_end)) and bool(nb_end.capacity_overflow)

    pos_end, nb_end, n_realloc = neighbors.run_checked(
        chunk, jnp.asarray(x), nbrs, positions_of=lambda p: p
    )
    assert n_realloc >= 1 and nb_end.capacity > cap0
    assert not bool(neighbors.overflowed(nb_end))
    y = np.asarray(pos_end)
    np.testing.assert_allclose(x * 0.9**6, y, rtol=1e-14)
    dens = np.asarray(sph.density(y, h, nb_end, geometry="2d"))
    np.testing.assert_allclose(dens, _brute_density(y, h, 2), rtol=1e-12, atol=0)
    if backend == "jax_md":  # the box check, with the chunk already compiled for this list
        out = y / 0.9**6 + 1.01 * np.array(nb_end.box_size) * (np.arange(200) < 3)[:, None]
        assert bool(chunk(jnp.asarray(out), nb_end)[1].out_of_box)
        nan = y.copy()
        nan[7] = np.nan
        assert bool(chunk(jnp.asarray(nan), nb_end)[1].out_of_box)


@pytest.mark.slow
def test_jax_md_3d_box_check_dead_particles_and_brute_force():
    """jax-md hashes cells with a modulo: a particle outside the box would silently lose its
    neighbours. update must flag it (and NaN); the reallocated list holds every brute-force pair.
    Dead particles are held at their last position (no false alarm) and their pairs dropped."""
    x = _cloud(150, 3, seed=6)
    h = 0.25
    alive = np.ones(150, bool)
    alive[-5:] = False
    nbrs = neighbors.allocate(x, CUBIC.support * h, geometry="3d", backend="jax_md", mask=alive)
    assert _brute_pairs(x, CUBIC.support * h, alive) <= _pair_set(nbrs)
    update = jax.jit(neighbors.update)
    mask = jnp.asarray(alive)
    lo = np.asarray(nbrs.origin)
    far = x.copy()
    far[-5:] = 1e6  # dead particles flew away: no alarm
    up = update(jnp.asarray(far), nbrs, mask)
    assert not bool(neighbors.overflowed(up))
    assert all(k < 145 and j < 145 for k, j in _pair_set(up))
    far[:20] += np.array(nbrs.box_size) * 1.01  # alive ones beyond the upper faces
    up = update(jnp.asarray(far), nbrs, mask)
    assert bool(up.out_of_box) and bool(neighbors.overflowed(up))
    assert np.all(far[:20] - lo > np.array(nbrs.box_size) * 0.99)
    nan = x.copy()
    nan[3] = np.nan
    assert bool(update(jnp.asarray(nan), nbrs, mask).out_of_box)
    fixed = neighbors.reallocate(far, up, mask=alive)
    assert not bool(neighbors.overflowed(fixed))
    assert _brute_pairs(far, CUBIC.support * h, alive) <= _pair_set(fixed)  # = brute-force sums


@pytest.mark.parametrize("backend, per_particle", [("kdtree", False), ("kdtree", True),
                                                    ("jax_md", True)])
def test_inert_pairs_are_left_out_and_follow_update(backend, per_particle):
    """A pair of two inert particles is never listed, every other pair is (brute force), after
    allocation, after a rebuild by update, and with new flags given to update."""
    x = _cloud(200, 2, seed=3)
    alive = np.ones(200, bool)
    alive[::9] = False
    inert = np.zeros(200, bool)
    inert[::2] = True  # a quarter of the pairs: more than one 2^(1/4) capacity rung
    cutoff = 0.6
    kw = dict(radius=np.full(200, cutoff)) if per_particle else dict(cutoff=cutoff)
    nbrs = neighbors.allocate(x, geometry="2d", backend=backend, mask=alive, inert=inert, **kw)

    def want(p, flags):
        return {(k, j) for k, j in _brute_pairs(p, cutoff, alive) if not (flags[k] and flags[j])}

    def close(p, got):  # the float32 pad of the jax-md box may add pairs at the cutoff
        r = cdist(p, p)
        return {(k, j) for k, j in got if r[k, j] < cutoff * (1 - 1e-5)}

    assert not bool(neighbors.overflowed(nbrs))
    got = _pair_set(nbrs)
    assert want(x, inert) <= got and not any(inert[k] and inert[j] for k, j in got)
    assert close(x, got) == close(x, want(x, inert))
    full = neighbors.allocate(x, geometry="2d", backend=backend, mask=alive, **kw)
    assert nbrs.capacity < full.capacity  # the list is smaller, not only padded
    y = x + 0.05 * _cloud(200, 2, seed=4)
    up = jax.jit(neighbors.update)(jnp.asarray(y), nbrs, jnp.asarray(alive))
    assert not bool(neighbors.overflowed(up))
    got = _pair_set(up)
    assert want(y, inert) <= got and close(y, got) == close(y, want(y, inert))
    flags = np.roll(inert, 1)
    up2 = jax.jit(neighbors.update)(jnp.asarray(y), nbrs, jnp.asarray(alive), None,
                                     jnp.asarray(flags))
    got = _pair_set(up2)
    assert want(y, flags) <= got and not any(flags[k] and flags[j] for k, j in got)
    np.testing.assert_array_equal(np.asarray(up2.inert), flags)


def test_grad_through_kdtree_update_and_density():
    """Indices carry no gradient; d(sum N)/dx through update + density matches finite differences."""
    x = _cloud(60, 2, seed=8)
    h = 0.4
    nbrs = neighbors.allocate(x, 2 * h, geometry="2d", skin=0.2, backend="kdtree")

    @jax.jit
    def loss(p):
        nb = neighbors.update(p, nbrs)
        return jnp.sum(sph.density(p, h, nb.idx, geometry="2d") ** 2)

    g = jax.grad(loss)(jnp.asarray(x))
    assert np.all(np.isfinite(np.asarray(g)))
    e = np.zeros_like(x)
    e[5, 1] = 1e-6
    fd = (loss(jnp.asarray(x + e)) - loss(jnp.asarray(x - e))) / 2e-6
    np.testing.assert_allclose(float(g[5, 1]), float(fd), rtol=1e-6)


def test_bad_input():
    x = _cloud(20, 3)
    with pytest.raises(ValueError, match="backend"):
        neighbors.allocate(x, 1.0, backend="octree")
    with pytest.raises(ValueError, match="geometry"):
        neighbors.allocate(x, 1.0, geometry="4d")
    with pytest.raises(ValueError, match="cutoff"):
        neighbors.allocate(x, -1.0)
    with pytest.raises(ValueError, match="skin"):
        neighbors.allocate(x, 1.0, skin=-0.1)
    with pytest.raises(ValueError, match="capacity_multiplier"):
        neighbors.allocate(x, 1.0, capacity_multiplier=0.5)
    with pytest.raises(ValueError, match=r"positions: expected shape \(N, 2\)"):
        neighbors.allocate(x, 1.0, geometry="2d")
    bad = x.copy()
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite value at particle 4"):
        neighbors.allocate(bad, 1.0)
    ax = np.abs(_cloud(20, 2))
    ax[3, 0] = -0.1
    with pytest.raises(ValueError, match="r must be >= 0"):
        neighbors.allocate(ax, 1.0, geometry="axisym")
    with pytest.raises(ValueError, match="mask"):
        neighbors.allocate(x, 1.0, mask=np.ones(5, bool))
    nbrs = neighbors.allocate(x, 1.0, backend="kdtree")
    with pytest.raises(ValueError, match="positions"):
        neighbors.update(jnp.zeros((21, 3)), nbrs)


def test_importing_jaxspark_asks_for_synchronous_cpu_dispatch():
    """The host searches inside compiled chunks need synchronous CPU dispatch (a chunk of the
    streamer benchmark at 17 685 particles hung with JAX's asynchronous default): the first
    State made through jaxspark sets it, in a fresh interpreter, before the CPU client exists."""
    import subprocess
    import sys

    code = ("import jax, jaxspark; sc = jaxspark.scenes.get('gaussian-drift'); sc.initial_state(); "
            "print(jax.config.read('jax_cpu_enable_async_dispatch'))")
    out = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-c", code],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
