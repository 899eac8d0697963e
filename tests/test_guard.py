"""The NaN / Inf guard of the rollout driver (jaxspark.run): the first step that produces a
non-finite value is not taken, the run stops there naming step, time, particle and quantity,
and the last good state is what the driver hands back."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxspark
import jaxspark.scenes as scenes
from jaxspark import run as jrun
from jaxspark.scan import GUARDED_FIELDS, first_fault


@pytest.fixture(scope="module")
def small():
    return scenes.get("gaussian-drift", n_per_axis=7)


def test_first_fault_names_quantity_and_particle(small):
    s0 = small.initial_state()
    assert not bool(first_fault(s0, s0)[0])
    bad = s0._replace(temperature=s0.temperature.at[5].set(jnp.nan),
                      counts=s0.counts.at[9].set(jnp.inf))
    any_bad, q, k = first_fault(s0, bad)
    # counts come before temperature in GUARDED_FIELDS: the first bad quantity is reported
    assert bool(any_bad) and GUARDED_FIELDS[int(q)] == "counts" and int(k) == 9
    # a dead particle's values are never used, so they do not trip the guard
    dead = s0._replace(alive=s0.alive.at[9].set(False))
    any_bad, q, k = first_fault(dead, bad)
    assert GUARDED_FIELDS[int(q)] == "temperature" and int(k) == 5


def test_run_stops_at_the_first_bad_step_and_keeps_the_last_good_state(small):
    # fixed dt: with adaptive steps an infinite mobility gives dt = 0 (CFL) and the run stalls
    small = dataclasses.replace(small, solver=dataclasses.replace(small.solver, dt_fixed=1e-12))
    params = small.default_params()
    params = dict(params, log_mobility=jnp.full_like(params["log_mobility"], 800.0))  # mu = inf
    s0 = small.initial_state()
    start = s0._replace(step=jnp.asarray(5, s0.step.dtype))
    chunks = []
    with pytest.raises(FloatingPointError) as err:
        for c in jrun.iterate(small, params, n_steps=10, state=start):
            chunks.append(c)
    msg = str(err.value)
    assert "non-finite" in msg and "in step 6" in msg and "particle" in msg
    assert "\n" not in msg
    # the driver yielded the last good state before raising: the state the step started from
    assert len(chunks) == 1 and not chunks[-1].done
    good = chunks[-1].state
    assert int(good.step) == 5
    np.testing.assert_array_equal(np.asarray(good.positions), np.asarray(s0.positions))
    assert np.all(np.isfinite(np.asarray(good.velocities)))
    assert int(chunks[-1].carry["fault_step"]) == 5


def test_healthy_run_records_no_fault(small):
    res = []
    for c in jrun.iterate(small, n_steps=4):
        res.append(c)
    assert jrun.fault_message(res[-1].carry) is None
    assert int(res[-1].carry["fault_step"]) == -1
    assert math.isfinite(float(res[-1].state.time)) and int(res[-1].state.step) == 4


def test_guard_does_not_block_gradients(small):
    """The guard's masks carry no gradient: d(final centroid)/d(log_mobility) stays finite and
    equals the gradient of the same run (the guard never fired)."""
    import jax

    # fixed dt: the documented mode for gradients through the host-driven simulate
    small = dataclasses.replace(small, solver=dataclasses.replace(small.solver, dt_fixed=1e-12))
    params = small.default_params()

    def centroid(lm):
        p = dict(params, log_mobility=lm)
        r = jaxspark.simulate(small, p, n_steps=3)
        w = r.state.counts
        return jnp.sum(w * r.state.positions[:, -1]) / jnp.sum(w)

    g = jax.grad(centroid)(params["log_mobility"])
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) > 0


def test_ledgers_close_and_a_drifting_ledger_warns(small):
    """The charge ledger of a healthy run closes to round-off and iterate stays quiet; a carry
    whose initial charge is off by 1 % (a ledger that no longer closes) gives one warning."""
    import warnings

    s0 = small.initial_state()
    carry = jrun.init_carry(small, s0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", jrun.LedgerDriftWarning)
        chunks = list(jrun.iterate(small, n_steps=4, state=s0, carry=carry))
    closure = jrun.ledger_closure(small, chunks[-1].state, chunks[-1].carry)
    assert closure["charge"] < 1e-12
    bad = dict(carry, charge0=carry["charge0"] * 1.01)
    with pytest.warns(jrun.LedgerDriftWarning, match="charge ledger closes only to"):
        list(jrun.iterate(small, n_steps=4, state=s0, carry=bad))


def test_seeds_share_one_compiled_chunk():
    """Scenes that differ only in seed (and, for the leader tip, the refitted tip charge) compile
    the chunk once: the driver keys compilation on the scene's compiled part (Scene.compiled_part)."""
    a, b = (scenes.get("gaussian-drift", n_per_axis=5, seed=s) for s in (3, 4))
    assert a != b
    jrun._compiled_chunk.cache_clear()
    ra = jaxspark.simulate(a, n_steps=2)
    rb = jaxspark.simulate(b, n_steps=2)
    assert jrun._compiled_chunk.cache_info().misses == 1
    assert int(ra.state.step) == int(rb.state.step) == 2


def test_compiled_part_keeps_the_point_charge_field():
    from jaxspark.step import _external_field

    sc = scenes.get("leader-tip")
    p = sc.default_params()
    dyn, dp = sc.compiled_part(p)
    q = sc.external.charge
    assert q < 0 and dyn.external.charge == -1.0 and dyn.seed == 0
    assert dyn == scenes.get("leader-tip", seed=5).compiled_part(p)[0]
    pts = np.array([[0.0, 0.05], [0.01, 0.1], [0.03, 0.12]])
    e0 = np.asarray(_external_field(sc, p).field(jnp.asarray(pts), "axisym"))
    e1 = np.asarray(_external_field(dyn, dp).field(jnp.asarray(pts), "axisym"))
    np.testing.assert_allclose(e1, e0, rtol=1e-14)


@pytest.mark.slow
def test_tree_list_overflow_is_grown_and_the_chunk_recomputed():
    """A tree field whose interaction lists are far too small overflows in the first chunk
    (its field is NaN under jit); the driver enlarges Solver.tree_capacity, recomputes the chunk,
    and the run equals one that never overflowed (same tree, lists large enough from the start)."""
    from jaxspark.field.tree import TreeCapacity, tree_electric_field
    from jaxspark.step import self_field_arguments

    sc = scenes.get("leader-tip", n=400, field_method="tree")
    st = sc.initial_state()
    _, info = tree_electric_field(**self_field_arguments(sc, st), theta=sc.solver.theta,
                                  return_info=True)
    fits = info.capacity
    big = TreeCapacity(tuple(2 * f for f in fits.far), tuple(2 * f for f in fits.near))
    tiny = TreeCapacity(tuple(max(1, f // 8) for f in fits.far),
                        tuple(max(1, f // 8) for f in fits.near))
    with_cap = lambda c: dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, tree_capacity=c))  # noqa: E731
    ref = jaxspark.simulate(with_cap(big), n_steps=5)
    res = jaxspark.simulate(with_cap(tiny), n_steps=5)
    assert int(res.state.step) == 5
    np.testing.assert_allclose(np.asarray(res.state.positions), np.asarray(ref.state.positions),
                               rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(np.asarray(res.observables["power"]),
                               np.asarray(ref.observables["power"]), rtol=1e-10)
