"""The scan engine (jaxspark.scan.scan_steps): its checkpoint policies change memory, never
values; blocks of k steps observe what k = 1 observes at every k-th step; without the guard a
non-finite value reaches the observables, with it the run freezes at the last good state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import scan
from test_gradients import DT, tiny_scene


def _run(sc, state, theta, n_blocks, k, **kw):
    p = dict(sc.default_params(), log_external=theta)
    (st, _, _), obs = scan.scan_steps(sc, state, p, None, scan.init_carry(sc, state), jnp.inf,
                                      n_blocks=n_blocks, k=k, **kw)
    return st, obs


@pytest.mark.parametrize("checkpoint", [pytest.param("sqrt", marks=pytest.mark.slow),
                                        "sqrt_small_budget"])
def test_checkpoint_policies_give_the_same_values_and_gradients(checkpoint, monkeypatch):
    """5 blocks of 2 steps (scalar t_stop, so "sqrt" pads a 6th block that must not run): final
    state and observables equal to "step" to round-off, reverse gradients to 1e-12."""
    sc = tiny_scene(observe_every=2)
    st0 = sc.initial_state()
    if checkpoint == "sqrt_small_budget":  # per-block checkpoints inside the sqrt groups
        monkeypatch.setattr(scan, "SQRT_INNER_BYTES", 0)
    ck = checkpoint.split("_")[0]

    def loss(th, ck):
        st, obs = _run(sc, st0, th, 5, 2, checkpoint=ck)
        return jnp.mean(obs["power"]) / 1e-3 + jnp.sum(st.positions) * 1e3, (st, obs)

    (l_ref, (st_ref, obs_ref)), g_ref = jax.jit(jax.value_and_grad(
        lambda th: loss(th, "step"), has_aux=True))(0.1)
    (l, (st, obs)), g = jax.jit(jax.value_and_grad(lambda th: loss(th, ck), has_aux=True))(0.1)
    assert int(st.step) == int(st_ref.step) == 10
    np.testing.assert_allclose(np.asarray(st.positions), np.asarray(st_ref.positions), rtol=1e-13)
    for name in obs_ref:
        np.testing.assert_allclose(np.asarray(obs[name]), np.asarray(obs_ref[name]), rtol=1e-13,
                                   atol=0, err_msg=name)
    assert abs(float(g_ref)) > 1e-3
    np.testing.assert_allclose(float(g), float(g_ref), rtol=1e-12)


def test_blocks_observe_the_state_every_k_steps():
    """k = 3: each row's state observables equal the k = 1 rows 3, 6, 9, ...; the block power is
    the mean of its steps' powers (equal dt)."""
    sc1, sc3 = tiny_scene(observe_every=1), tiny_scene(observe_every=3, chunk_steps=12)
    st0 = sc1.initial_state()
    _, o1 = jax.jit(lambda: _run(sc1, st0, 0.0, 12, 1))()
    _, o3 = jax.jit(lambda: _run(sc3, st0, 0.0, 4, 3))()
    for name in ("time", "step", "counts", "mean_velocity", "ledger_work"):
        np.testing.assert_array_equal(np.asarray(o3[name]), np.asarray(o1[name])[2::3], name)
    np.testing.assert_allclose(np.asarray(o3["power"]),
                               np.asarray(o1["power"]).reshape(4, 3).mean(axis=1), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(o3["time"]), DT * np.arange(3, 13, 3), rtol=1e-12)


def test_guard_freezes_the_run_and_its_absence_lets_nan_through():
    """A NaN planted in one particle's temperature: with the guard no step is taken (fault_step
    = 0, time stays 0); without it the NaN flows into the observables."""
    sc = tiny_scene()
    st0 = sc.initial_state()
    bad = st0._replace(temperature=st0.temperature.at[3].set(jnp.nan))
    p = sc.default_params()
    (st, _, carry), obs = scan.scan_steps(sc, bad, p, None, scan.init_carry(sc, bad), jnp.inf,
                                          n_blocks=4)
    assert int(carry["fault_step"]) == 0 and scan.GUARDED_FIELDS[int(carry["fault_quantity"])] \
        == "temperature" and int(carry["fault_particle"]) == 3
    assert float(st.time) == 0.0 and np.all(np.asarray(obs["dt"]) == 0.0)
    (st, _, _), obs = scan.scan_steps(sc, bad, p, None, scan.init_carry(sc, bad), jnp.inf,
                                      n_blocks=4, guard=False)
    assert float(st.time) > 0.0 and not np.all(np.isfinite(np.asarray(obs["thermal"])))


def test_bad_arguments():
    sc = tiny_scene()
    st0 = sc.initial_state()
    c = scan.init_carry(sc, st0)
    with pytest.raises(ValueError, match="checkpoint: got 'all'"):
        scan.scan_steps(sc, st0, sc.default_params(), None, c, jnp.inf, n_blocks=2,
                        checkpoint="all")
    with pytest.raises(ValueError, match="n_blocks: got None"):
        scan.scan_steps(sc, st0, sc.default_params(), None, c, jnp.inf)
    with pytest.raises(ValueError, match="t_stop: got 5 step ends"):
        scan.scan_steps(sc, st0, sc.default_params(), None, c, jnp.ones(5), n_blocks=2, k=2)
