"""The composed step without SPH terms: momentum with drag, energy equation, vibrational
reservoir, open boundaries, the energy ledger, time-step control, jit / vmap / grad."""

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspark
import jaxspark.scenes as scenes
from jaxspark import units
from jaxspark.run import rollout
from jaxspark.scene import (LIMITERS, ExternalField, Gas, ParticleSpecies, Safety, Scene, Solver,
                            Transport)
from jaxspark.state import make_state


@dataclass(frozen=True)
class RandomCloud:
    """n particles uniform in the box [-w, w]^d, species alternating, counts 1e6 (test IC)."""

    n: int
    w: float
    n_species: int = 2

    def __call__(self, scene, key):
        x = np.asarray(jax.random.uniform(key, (self.n, scene.dim), minval=-self.w, maxval=self.w))
        sp = np.arange(self.n) % self.n_species
        counts = np.full(self.n, 1e6)
        # species 2 (if any) is a signed net-charge species: alternate the sign of its counts
        net = np.nonzero(sp == 2)[0]
        counts[net[::2]] = -1e6
        return make_state(x, counts, geometry=scene.geometry, species=sp, h=self.w / 5, key=key,
                          temperature=300.0 + 100.0 * sp)


def _momentum_scene(**kw):
    electron = ParticleSpecies("e", -1, units.m_e,
                               Transport(motion="momentum", collision_frequency=2e12,
                                         energy_exchange_frequency=5e10))
    ion = ParticleSpecies("M+", +1, 28.85 * units.AMU,
                          Transport(motion="drift", mobility=2.34e-4, energy_exchange_frequency=1e9))
    net = ParticleSpecies("net", +1, 28.85 * units.AMU,
                          Transport(motion="drift", mobility=2.34e-4, energy_exchange_frequency=1e9),
                          signed_counts=True)
    base = dict(
        name="ledger", geometry="2d", domain=((-1e-4, 1e-4), (-1e-4, 1e-4)),
        species=(electron, ion, net), initial=RandomCloud(96, 9e-5, 3),
        external=ExternalField.uniform((2e6, 5e6)), space_charge=False, energy=True,
        gas=Gas(vibrational_fraction=0.3, vibrational_relaxation_time=2e-11),
        solver=Solver(field_kernel=None, safety=Safety(cfl=0.5, acceleration=0.5)),
        t_end=2e-10, observe_every=10, chunk_steps=50,
    )
    base.update(kw)
    return Scene(**base)


def test_momentum_energy_ledger_closes_with_outflow():
    """Momentum electrons (nu = 2e12 1/s) and drift ions heated in a uniform field, with the
    energy equation, the vibrational reservoir and particles leaving through open boundaries:
    Delta(K + U + V) = W_field - E_gas - E_outflow to 1e-6 relative (every observation)."""
    sc = _momentum_scene()
    assert not sc.needs_neighbors
    res = jaxspark.simulate(sc)
    obs = {k: np.asarray(v) for k, v in res.observables.items()}
    assert res.stop_reason == "t_end"
    assert obs["n_alive"][-1] < 96  # some electrons left through the boundary
    assert np.all(obs["ledger_outflow_energy"][-1] > 0)
    rel = np.abs(obs["ledger_residual"]) / obs["ledger_scale"]
    assert np.max(rel) < 1e-6, np.max(rel)
    # the stores really moved: kinetic, thermal and vibrational energy all changed
    assert obs["vibrational"][-1] > 0 and obs["kinetic"][-1] > 0
    # with drag, electrons reach the terminal velocity e E / (m nu) after ~1/nu = 0.5 ps
    st = res.state
    e_alive = np.asarray(st.alive) & (np.asarray(st.species) == 0)
    v_term = -units.e * np.array([2e6, 5e6]) / (units.m_e * 2e12)
    np.testing.assert_allclose(np.asarray(st.velocities)[e_alive], np.broadcast_to(v_term, (e_alive.sum(), 2)),
                               rtol=1e-9)
    # the paper's net-charge species: signed counts drift along E where q > 0, against it where
    # q < 0 (v = sign(z c) mu E), both heated by |Q| mu E^2
    st0 = sc.initial_state()
    is_net = np.asarray(st.species) == 2
    dz = np.asarray(st.positions)[:, 1] - np.asarray(st0.positions)[:, 1]
    qpos = np.asarray(st0.counts) > 0
    alive = np.asarray(st.alive)
    assert np.all(dz[is_net & qpos & alive] > 0) and np.all(dz[is_net & ~qpos & alive] < 0)
    # the ion temperature relaxes to T_gas + (1-g) mu E^2 e / (nu' k) (eq. 3 steady state)
    i_alive = np.asarray(st.alive) & (np.asarray(st.species) >= 1)
    E2 = 2e6**2 + 5e6**2
    T_eq = 300.0 + 0.7 * units.e * 2.34e-4 * E2 / (1e9 * units.k_B)
    T = np.asarray(st.temperature)[i_alive]
    T0 = 300.0 + 100.0 * np.asarray(st.species)[i_alive]
    want = T_eq + (T0 - T_eq) * math.exp(-(2.0 / 3.0) * 1e9 * float(st.time))
    np.testing.assert_allclose(T, want, rtol=1e-9)


@pytest.mark.slow
def test_power_equals_loss_in_steady_state_and_limiter_recorded():
    """After the transients the power drawn from the field equals the power to the gas plus the
    growth of the stores; the recorded limiter names a real limit (acceleration / CFL here)."""
    sc = _momentum_scene(domain=((-1.0, 1.0), (-1.0, 1.0)), energy=False, gas=Gas(), t_end=5e-11,
                         solver=Solver(field_kernel=None, safety=Safety(cfl=0.02, acceleration=0.5)))
    res = jaxspark.simulate(sc)
    obs = {k: np.asarray(v) for k, v in res.observables.items()}
    # energy off: all Joule heating goes straight to the gas; after ~10/nu the kinetic energy is
    # constant, so the field power equals the collisional loss
    np.testing.assert_allclose(obs["power"][-1], obs["collisional_loss"][-1], rtol=1e-9)
    names = {LIMITERS[i] for i in obs["limiter"]}
    assert names <= {"cfl", "acceleration", "t_end"} and ("cfl" in names or "acceleration" in names)


# --- jit / vmap over PRNG keys / grad through a 100-step run ----------------------------------
def _small_plasma(**kw):
    return scenes.get("dielectric-relaxation", radius_cells=2.5, integrator="euler",
                      dt_fixed=1e-13, t_end=1e-11, jitter=0.3, **kw)


def test_jit_vmap_over_keys_matches_single_runs():
    """A jitted 100-step rollout vmapped over 3 PRNG keys (jittered initial lattices) equals the
    three runs done one by one, to 1e-12."""
    sc = _small_plasma()
    assert not sc.needs_neighbors  # dt_fixed: no dielectric limiter, no SPH
    params = sc.default_params()
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    states = [sc.initial_state(k) for k in keys]
    batch = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
    run = jax.jit(lambda st: rollout(sc, st, params, 100))
    out, obs = jax.vmap(run)(batch)
    assert obs["time"].shape == (3, 20)  # observe_every = 5
    for i, st in enumerate(states):
        one, obs1 = run(st)
        np.testing.assert_allclose(np.asarray(out.positions[i]), np.asarray(one.positions), rtol=1e-12,
                                   atol=1e-20)
        np.testing.assert_allclose(np.asarray(obs["ledger_work"][i]), np.asarray(obs1["ledger_work"]),
                                   rtol=1e-12)
    # different keys give different runs
    assert not np.allclose(np.asarray(out.positions[0]), np.asarray(out.positions[1]))


def test_dt_fixed_overrides_limiters_and_t_end_is_hit_exactly():
    sc = _small_plasma().replace(t_end=1.05e-12)
    res = jaxspark.simulate(sc)
    assert float(res.state.time) == pytest.approx(1.05e-12, rel=1e-14)
    lim = [LIMITERS[i] for i in np.asarray(res.observables["limiter"])]
    assert res.n_steps == 11 and lim[-1] == "t_end"
    counts = np.asarray(res.observables["limiter_counts"]).sum(axis=0)
    assert counts[LIMITERS.index("fixed")] == 10 and counts[LIMITERS.index("t_end")] == 1
    res = jaxspark.simulate(sc, n_steps=3)
    assert res.n_steps == 3 and float(res.state.time) == pytest.approx(3e-13, rel=1e-14)
    assert res.stop_reason == "n_steps"


def test_grad_through_100_steps_matches_finite_differences():
    """d(field work over 100 steps)/d(log mobility of the electrons): jax.grad through the
    checkpointed scan equals a central finite difference to 1e-5."""
    sc = _small_plasma()
    st = sc.initial_state()
    p0 = sc.default_params()

    def loss(logmu):
        p = dict(p0, log_mobility=p0["log_mobility"].at[0].set(logmu))
        _, obs = rollout(sc, st, p, 100)
        return obs["ledger_work"][-1]

    g = jax.jit(jax.grad(loss))(0.0)
    eps = 1e-4
    f = jax.jit(loss)
    fd = (f(eps) - f(-eps)) / (2 * eps)
    assert np.isfinite(float(g)) and float(g) != 0.0
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


@pytest.mark.slow
def test_grad_through_simulate_equals_rollout_grad():
    """jax.grad through the host-driven jaxspark.simulate (chunked, with its host checks)."""
    sc = _small_plasma()
    st = sc.initial_state()
    p0 = sc.default_params()

    def loss(logmu):
        p = dict(p0, log_mobility=p0["log_mobility"].at[0].set(logmu))
        _, obs = rollout(sc, st, p, 100)
        return obs["ledger_work"][-1]

    g = jax.jit(jax.grad(loss))(0.0)

    def loss_sim(logmu):
        p = dict(p0, log_mobility=p0["log_mobility"].at[0].set(logmu))
        return jaxspark.simulate(sc, p, n_steps=100, state=st).totals["work"]

    np.testing.assert_allclose(float(jax.grad(loss_sim)(0.0)), float(g), rtol=1e-10)


@pytest.mark.slow
def test_pressure_driven_expansion_is_einstein_diffusion():
    """Momentum electrons with the pressure term, no field, strong drag (nu = 1e12 1/s), and the
    paper's SPH velocity smoothing: in the drag-dominated limit v = -(kT/(m nu)) grad ln n, so
    a Gaussian cloud spreads as sigma^2 + 2 D t with the Einstein D = kT/(m nu) = 4.55e-3
    m^2/s. 21 x 21 lattice over +-4 sigma0, variance x4: within 3 % (measured 1.15 %); the
    energy ledger (pressure work, drag dissipation, smoothing) closes to 1e-6."""
    from jaxspark.scenes.validation import GaussianDriftReference, GaussianLattice, cloud_moments

    nu, s0 = 1e12, 5e-6
    D = units.k_B * 300.0 / (units.m_e * nu)
    t_end = 1.5 * s0**2 / D
    half = 4 * s0
    e = ParticleSpecies("e", -1, units.m_e,
                        Transport(motion="momentum", collision_frequency=nu, pressure=True))
    sc = Scene(name="pressure", geometry="2d", domain=((-12 * s0, 12 * s0),) * 2, species=(e,),
               initial=GaussianLattice((0.0, 0.0), s0, 1e6, half, 21), space_charge=False,
               solver=Solver(field_kernel=None, smoothing=True), t_end=t_end,
               reference=GaussianDriftReference((0.0, 0.0), s0, 1e6, (0.0, 0.0), D))
    res = jaxspark.simulate(sc)
    got = cloud_moments(sc, res.state)
    want = sc.analytic(float(res.state.time))
    np.testing.assert_allclose(got["variance"], want["variance"], rtol=0.03)
    assert np.max(np.abs(got["centroid"])) < 1e-3 * s0
    obs = {k: np.asarray(v) for k, v in res.observables.items()}
    assert np.max(np.abs(obs["ledger_residual"]) / obs["ledger_scale"]) < 1e-6
    assert abs(obs["ledger_pressure_work"][-1]) > 0 and abs(obs["ledger_smoothing_energy"][-1]) > 0


@pytest.mark.slow
def test_gas_heating_and_adaptive_h_keep_the_ledger():
    """Energy equation with gas heating and adaptive smoothing lengths (SPH volumes needed):
    the gas temperature rises, h adapts, the ledger still closes to 1e-6."""
    sc = _momentum_scene(gas=Gas(vibrational_fraction=0.3, vibrational_relaxation_time=2e-11,
                                 heating=True, number_density=1e22),
                         solver=Solver(field_kernel=None, adapt_h=True,
                                       safety=Safety(cfl=0.5, acceleration=0.5)),
                         t_end=5e-11)
    assert sc.needs_neighbors
    st0 = sc.initial_state()
    res = jaxspark.simulate(sc)
    obs = {k: np.asarray(v) for k, v in res.observables.items()}
    assert np.max(np.abs(obs["ledger_residual"]) / obs["ledger_scale"]) < 1e-6
    alive = np.asarray(res.state.alive)
    assert np.all(np.asarray(res.state.gas_temperature)[alive] > 300.0)
    assert not np.allclose(np.asarray(res.state.h), np.asarray(st0.h))


def test_neighbor_overflow_is_detected_reallocated_and_recomputed(monkeypatch):
    """A neighbour list allocated too small (from a stretched copy of the cloud) overflows at the
    first in-jit rebuild; the driver reallocates from the chunk's start and recomputes it: the
    run equals one that never overflowed (to 1e-12), never a silently truncated sum."""
    import jaxspark.step as stepmod

    sc = scenes.get("gaussian-drift", n_per_axis=11, t_end=2e-11)
    ref = jaxspark.simulate(sc)
    real = stepmod._allocate_neighbors
    calls = []

    def too_small(scene, state, capacity_multiplier=1.0):
        calls.append(1)
        stretched = state._replace(positions=state.positions * 3.0)
        return real(scene, stretched, capacity_multiplier)

    monkeypatch.setattr(stepmod, "_allocate_neighbors", too_small)
    stepmod.make_step.cache_clear()
    try:
        st0 = sc.initial_state()
        nb = stepmod.make_step(sc).neighbors(st0)
        assert int(nb.capacity) < int(ref_pairs(sc, st0))
        res = jaxspark.simulate(sc)
    finally:
        stepmod.make_step.cache_clear()
    assert calls  # the small list was used
    np.testing.assert_allclose(np.asarray(res.state.counts), np.asarray(ref.state.counts), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.state.positions), np.asarray(ref.state.positions),
                               rtol=1e-12)


def ref_pairs(sc, st):
    from jaxspark import neighbors
    from jaxspark.step import _neighbor_cutoff

    nb = neighbors.neighbor_pairs(st.positions, _neighbor_cutoff(sc, st.h), geometry=sc.geometry)
    return int(nb.n_pairs)


@pytest.mark.slow
def test_vmap_over_params():
    """vmap of the rollout over a batch of mobility log-multipliers equals the single runs."""
    sc = _small_plasma()
    st = sc.initial_state()
    p0 = sc.default_params()
    logs = jnp.asarray([-0.2, 0.0, 0.3])

    def run(logmu):
        p = dict(p0, log_mobility=p0["log_mobility"].at[0].set(logmu))
        return rollout(sc, st, p, 50)[1]["ledger_work"][-1]

    batch = jax.jit(jax.vmap(run))(logs)
    single = [float(jax.jit(run)(x)) for x in logs]
    np.testing.assert_allclose(np.asarray(batch), single, rtol=1e-12)
    assert batch[2] > batch[1] > batch[0]  # higher mobility, more field work in 50 steps


def test_run_to_t_end_balances_its_last_steps_and_ignores_chunking():
    """A run to t_end whose limiter (dt_max = 1 ps) does not divide t_end ends without a sliver:
    the last step is >= 0.4 of the one before (the last two share the remainder); a remainder
    of 5e-13 relative is absorbed by the last step, so the step count does not depend on how
    the run is chunked (the CLI's --frame-every)."""
    solver = Solver(field_kernel=None, dt_max=1e-12)
    sc = _momentum_scene(t_end=3.705e-11, observe_every=1, solver=solver)
    dt = np.asarray(jaxspark.simulate(sc).observables["dt"])
    assert dt[-1] >= 0.4 * dt[-2], dt[-3:]
    t37 = float(jaxspark.simulate(sc, n_steps=37).state.time)
    sc = sc.replace(t_end=t37 * (1 + 5e-13))
    runs = [jaxspark.simulate(sc, chunk_steps=c) for c in (50, 37)]
    for res in runs:
        assert res.stop_reason == "t_end"
        assert float(res.state.time) == pytest.approx(sc.t_end, rel=1e-14)
        dt = np.asarray(res.observables["dt"])
        assert dt[-1] >= 0.4 * dt[-2], dt[-3:]
    assert runs[0].n_steps == runs[1].n_steps == 37
