"""jaxspark.capacity: free-slot allocation under jit, release, growth on the host."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import capacity
from jaxspark.state import make_state


def _state(alive):
    n = len(alive)
    rng = np.random.default_rng(0)
    return make_state(rng.uniform(0, 1, (n, 2)), rng.uniform(1, 2, n), geometry="axisym",
                      h=0.1, alive=np.asarray(alive, bool), species=np.arange(n) % 2)


def test_free_slots_in_order_and_overflow():
    alive = np.array([1, 0, 1, 0, 0, 1], bool)
    slots, ok = jax.jit(capacity.free_slots, static_argnums=1)(alive, 2)
    assert list(np.asarray(slots)) == [1, 3] and bool(ok)
    slots, ok = capacity.free_slots(alive, 4)
    assert list(np.asarray(slots)) == [1, 3, 4, 6] and not bool(ok)   # 6 = sentinel N


def test_assign_slots_distinct_and_overflow_flag():
    rng = np.random.default_rng(1)
    for _ in range(20):
        n = 30
        alive = rng.uniform(size=n) < 0.6
        req = rng.uniform(size=n) < 0.5
        slots, over = jax.jit(capacity.assign_slots)(alive, req)
        slots = np.asarray(slots)
        free = np.nonzero(~alive)[0]
        want = np.nonzero(req)[0]
        got = slots[want]
        m = min(len(free), len(want))
        # the i-th request gets the i-th free slot (numpy reference)
        assert np.array_equal(got[:m], free[:m])
        assert np.all(got[m:] == n)
        assert np.all(slots[~req] == n)
        assert bool(over) == (len(want) > len(free))


def test_fill_and_release_roundtrip():
    st = _state([1, 1, 0, 0, 1])
    rows = _state([1, 1])._replace(counts=jnp.array([7.0, 8.0]))
    slots, over = capacity.assign_slots(st.alive, jnp.array([True, True]))
    new = jax.jit(capacity.fill)(st, slots, rows)
    assert not bool(over)
    assert list(np.asarray(new.alive)) == [True] * 5
    assert np.allclose(np.asarray(new.counts)[[2, 3]], [7.0, 8.0])
    assert np.allclose(np.asarray(new.positions)[2], np.asarray(rows.positions)[0])
    # sentinel slots are dropped
    full = capacity.fill(new, jnp.array([5, 5]), rows)
    assert np.array_equal(np.asarray(full.counts), np.asarray(new.counts))
    back = capacity.release(new, jnp.array([0, 0, 1, 1, 0], bool))
    assert list(np.asarray(back.alive)) == [True, True, False, False, True]
    assert np.all(np.asarray(back.counts)[[2, 3]] == 0)
    assert int(capacity.n_free(back)) == 2


def test_fill_is_differentiable():
    st = _state([1, 0, 0])
    rows = _state([1, 1])

    def f(c):
        r = rows._replace(counts=c * jnp.array([1.0, 2.0]))
        s = capacity.fill(st, jnp.array([1, 2]), r)
        return jnp.sum(jnp.where(s.alive, s.counts, 0.0))

    assert np.isclose(float(jax.grad(f)(1.0)), 3.0)


def test_grow_keeps_particles_and_pads_dead_slots():
    st = _state([1, 0, 1, 1])
    g = capacity.grow(st, 2.0)
    assert g.n_particles == 8
    assert list(np.asarray(g.alive)) == [True, False, True, True] + [False] * 4
    for name in capacity.PER_PARTICLE:
        assert np.array_equal(np.asarray(getattr(g, name))[:4], np.asarray(getattr(st, name)))
    assert np.all(np.asarray(g.counts)[4:] == 0)
    # new dead slots sit on live particles' positions (inside the domain), cycled
    live = np.asarray(st.positions)[[0, 2, 3]]
    assert np.allclose(np.asarray(g.positions)[4:], live[[0, 1, 2, 0]])
    assert np.all(np.asarray(g.h) > 0) and np.all(np.asarray(g.temperature) > 0)
    assert capacity.grow(st, 1.5, min_free=10).n_particles == 3 + 10
    with pytest.raises(ValueError, match="factor"):
        capacity.grow(st, 1.0)
