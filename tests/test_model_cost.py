"""Model no more than a scene needs (issue 8): the compiled step holds only the physics the
scene declares. The avalanche scene (2d: electrons, M+, M-) with its options switched on one at
a time is traced to a jaxpr; the equation count (scan / while / pjit bodies included) grows
strictly with each option: drift only < chemistry only < drift + chemistry < full, and drift
only < drift + diffusion, drift + space charge < full. A scene without reactions traces no
chemistry at all (its step has fewer equations than the chemistry stage alone).
The chart docs/figures/step_cost_per_physics.png (equations and XLA flops per option) is drawn
by scripts/speed_accuracy.py --sections cost from the same functions.
"""

from __future__ import annotations

import importlib.util
import os

import jax
import pytest

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts",
                     "speed_accuracy.py")
_spec = importlib.util.spec_from_file_location("speed_accuracy", _PATH)
sa = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sa)


@pytest.fixture(scope="module")
def costs():
    return {name: sa.step_cost(sc)["jaxpr_eqns"] for name, sc in sa.physics_scenes().items()}


def test_step_cost_strictly_ordered_by_physics(costs):
    c = costs
    assert c["drift only"] < c["chemistry only"] < c["drift + chemistry"] < c["full"], c
    assert c["drift only"] < c["drift + diffusion"] < c["full"], c
    assert c["drift only"] < c["drift + space charge"] < c["full"], c


def test_scene_without_reactions_traces_no_chemistry(costs):
    """The chemistry stage alone costs more equations than the whole drift-only step, so a
    drift-only step cannot contain it."""
    chem = costs["drift + chemistry"] - costs["drift only"]
    assert costs["drift only"] < chem, costs


def test_count_eqns_counts_nested_bodies():
    """count_eqns sees into scan bodies: a scan of 3 ops inside 1 op counts 1 + 3 + its own."""
    import jax
    import jax.numpy as jnp

    def f(x):
        def body(c, _):
            return jnp.sin(c) * 2.0 + 1.0, None
        return jax.lax.scan(body, x, None, length=4)[0]

    flat = sa.count_eqns(jax.make_jaxpr(lambda x: jnp.sin(x) * 2.0 + 1.0)(1.0).jaxpr)
    nested = sa.count_eqns(jax.make_jaxpr(f)(1.0).jaxpr)
    assert flat == 3 and nested >= 1 + flat


def _clear_compiled():
    """Drop the cached steppers and compiled chunks so the next run traces afresh."""
    from jaxspark import run, step

    for f in (step.make_step, run._compiled_init_carry, run._compiled_chunk):
        f.cache_clear()


def test_scene_without_chemistry_never_calls_the_rate_code(monkeypatch):
    """What a user means by "the compiled step holds only the physics the scene asked for":
    the drift-only scene (no chemistry) gives bit-identical numbers with every rate-law entry
    point (Mechanism's rate methods and the rate laws' ``scaled``) made to raise; the same patch makes the scene with
    chemistry fail (so the patch reaches the code a chemistry step runs)."""
    import numpy as np

    import jaxspark
    from jaxspark.chemistry import mechanism

    scs = sa.physics_scenes()
    drift, chem = scs["drift only"], scs["drift + chemistry"]
    _clear_compiled()
    ref = jaxspark.simulate(drift, n_steps=3)

    def boom(*a, **k):
        raise RuntimeError("chemistry rate code called")

    for name in ("scaled_coefficients", "scaled_rates", "scaled_rate_jacobian", "scaled_rhs",
                 "rate_coefficients", "reaction_rates", "source", "charge_source"):
        monkeypatch.setattr(mechanism.Mechanism, name, boom)
    for cls in (mechanism.MorrowLowke, mechanism.Constant, mechanism.Arrhenius):
        monkeypatch.setattr(cls, "scaled", boom)
    _clear_compiled()
    try:
        got = jaxspark.simulate(drift, n_steps=3)
        for a, b in zip(jax.tree_util.tree_leaves(ref.state), jax.tree_util.tree_leaves(got.state)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        for k in ref.observables:
            np.testing.assert_array_equal(np.asarray(ref.observables[k]),
                                          np.asarray(got.observables[k]), err_msg=k)
        with pytest.raises(RuntimeError, match="chemistry rate code called"):
            jaxspark.simulate(chem, n_steps=1)
    finally:
        monkeypatch.undo()
        _clear_compiled()
