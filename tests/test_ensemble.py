"""Ensembles (jaxspark.ensemble): vmapped members equal sequential runs, mean / spread are the
member statistics, params ensembles with a neighbour list, sharding over 4 fake CPU devices
gives the same numbers, and bad input is named."""

import json
import os
import subprocess
import sys
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspark.scenes as scenes
from jaxspark import units
from jaxspark.ensemble import ensemble, member_keys, stack_params
from jaxspark.run import rollout
from jaxspark.scene import ExternalField, ParticleSpecies, Scene, Solver, Transport
from jaxspark.state import make_state

DT = 1e-11


@dataclass(frozen=True)
class Cloud:
    """n particles uniform in [-w, w]^2 from the PRNG key (the paper's random placement)."""

    n: int = 12
    w: float = 1e-4

    def __call__(self, scene, key):
        x = np.asarray(jax.random.uniform(key, (self.n, 2), minval=-self.w, maxval=self.w))
        return make_state(x, 3e9, geometry="2d", species=np.arange(self.n) % 2, h=self.w / 4,
                          key=key)


def tiny_scene() -> Scene:
    """Electrons + ions in 2-D, applied field plus their own space charge, fixed dt."""
    e = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=0.04))
    ion = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="drift", mobility=2e-4))
    return Scene(name="tiny", geometry="2d", domain=((-1e-2, 1e-2), (-1e-2, 1e-2)),
                 species=(e, ion), initial=Cloud(), external=ExternalField.uniform((1e5, 3e5)),
                 space_charge=True, solver=Solver(field_kernel=None, softening=2e-5, dt_fixed=DT),
                 t_end=20 * DT, observe_every=5, chunk_steps=10)


@pytest.fixture(scope="module")
def keyed():
    sc = tiny_scene()
    return sc, ensemble(sc, keys=3)


def test_key_ensemble_equals_sequential_runs(keyed):
    """Member i of a 3-key ensemble is the run of scene.initial_state(key_i), bit for bit
    (1e-13 relative); members differ (random placement); all reach t_end."""
    sc, res = keyed
    assert res.n_members == 3 and res.n_steps == 20 and res.reached_t_end.all()
    p = sc.default_params()
    seq = jax.jit(lambda st: rollout(sc, st, p, 20, t_stop=sc.t_end))
    for i in range(3):
        st, obs = seq(sc.initial_state(res.keys[i]))
        for k in ("power", "mean_velocity", "charge", "time"):
            np.testing.assert_allclose(res.observables[k][i], np.asarray(obs[k]), rtol=1e-13,
                                       atol=0, err_msg=k)
        np.testing.assert_allclose(np.asarray(res.states.positions[i]), np.asarray(st.positions),
                                   rtol=1e-13)
    assert not np.allclose(res.observables["power"][0], res.observables["power"][1])


def test_mean_and_spread_are_member_statistics(keyed):
    """mean / std (ddof = 1) over the member axis, exactly numpy's."""
    _, res = keyed
    for k in ("power", "mean_velocity"):
        np.testing.assert_allclose(res.mean[k], res.observables[k].mean(axis=0), rtol=1e-14)
        np.testing.assert_allclose(res.std[k], res.observables[k].std(axis=0, ddof=1), rtol=1e-14)
    assert np.all(res.std["power"] > 0)


def test_adaptive_ensemble_runs_in_chunks_until_every_member_is_done():
    """Adaptive steps (CFL h / (mu |E|)), no dt, 3 members with electron mobility x0.6, 1, 1.5
    (so each takes its own number of steps): each equals its own jaxspark.simulate run (final
    positions and time to 1e-12 relative, same step count), all reach t_end, and the ensemble
    stops within one chunk (10 steps) of the slowest member instead of a fixed step margin."""
    from jaxspark.run import simulate
    from jaxspark.scene import Safety

    sc = tiny_scene().replace(space_charge=False, t_end=2e-9,
                              solver=Solver(field_kernel=None, safety=Safety(cfl=0.05)))
    base = sc.default_params()
    ps = [dict(base, log_mobility=base["log_mobility"].at[0].add(np.log(m))) for m in (0.6, 1.0, 1.5)]
    res = ensemble(sc, params=ps, chunk_steps=10)
    assert res.reached_t_end.all()
    steps = []
    for i, p in enumerate(ps):
        ref = simulate(sc, p)
        steps.append(ref.n_steps)
        np.testing.assert_allclose(np.asarray(res.states.positions[i]),
                                   np.asarray(ref.state.positions), rtol=1e-12)
        assert float(res.states.time[i]) == pytest.approx(float(ref.state.time), rel=1e-12)
        assert int(res.states.step[i]) == ref.n_steps
    assert len(set(steps)) == 3 and max(steps) > 10, steps  # own step counts, several chunks
    assert max(steps) <= res.n_steps < max(steps) + 10, (steps, res.n_steps)


@pytest.mark.slow
def test_params_ensemble_with_neighbour_list():
    """gaussian-drift (SPH diffusion, neighbour list) over 3 diffusion multipliers: each member
    equals its own sequential run (1e-12); the cloud's variance grows with the multiplier."""
    sc = scenes.get("gaussian-drift", n_per_axis=7, total=1e6)
    dt = sc.t_end / 10
    base = sc.default_params()
    ps = [dict(base, log_diffusion=base["log_diffusion"] + np.log(m)) for m in (0.5, 1.0, 2.0)]
    res = ensemble(sc, params=ps, dt=dt)
    assert res.n_members == 3 and res.reached_t_end.all()
    from jaxspark.step import make_step

    scf = sc.replace(solver=sc.solver.__class__(**{**sc.solver.__dict__, "dt_fixed": dt}))
    st0 = scf.initial_state()
    nb = make_step(scf).neighbors(st0)
    seq = jax.jit(lambda p: rollout(scf, st0, p, res.n_steps, nbrs=nb, t_stop=sc.t_end))
    var = []
    for i, p in enumerate(ps):
        st, obs = seq(p)
        np.testing.assert_allclose(np.asarray(res.states.counts[i]), np.asarray(st.counts),
                                   rtol=1e-12)
        c = np.asarray(st.counts)
        x = np.asarray(st.positions)[:, 0]
        var.append(np.sum(c * x**2) / np.sum(c))
    assert var[0] < var[1] < var[2]


_SHARD_SCRIPT = r"""
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
sys.path.insert(0, {tests!r})
from test_ensemble import tiny_scene
from jaxspark.ensemble import ensemble
a = ensemble(tiny_scene(), keys=3, shard=True)
print(json.dumps({{"devices": len(jax.devices()), "n_devices": a.n_devices,
                  "members": a.n_members,
                  "obs": {{k: np.asarray(a.observables[k]).tolist()
                          for k in ("power", "mean_velocity", "charge")}},
                  "positions": np.asarray(a.states.positions).tolist()}}))
"""


def test_sharded_over_4_fake_devices_matches_unsharded(keyed):
    """In a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=4: 3 members
    (padded to 4) sharded over 4 CPU devices give this process's unsharded numbers (the
    module's 3-key ensemble, one device) to 1e-13 relative (positions to 1e-18 m)."""
    _, ref = keyed
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    code = _SHARD_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    rep = json.loads(out.stdout.strip().splitlines()[-1])
    assert rep["devices"] == 4 and rep["n_devices"] == 4 and rep["members"] == 3
    for k, v in rep["obs"].items():
        b = ref.observables[k]
        rel = np.max(np.abs(np.asarray(v) - b) / np.maximum(np.abs(b), 1e-300))
        assert rel <= 1e-13, (k, rel)
    assert np.max(np.abs(np.asarray(rep["positions"]) - np.asarray(ref.states.positions))) <= 1e-18


def test_light_jax_md_import_keeps_the_full_package_reachable():
    """jaxspark.neighbors imports jax_md.partition without jax_md/__init__ (which compiles at
    import); the rest of jax_md still loads on attribute access (a peer reference needs it)."""
    import jaxspark.neighbors  # noqa: F401
    import jax_md

    assert callable(jax_md.partition.neighbor_list)
    assert callable(jax_md.interpolate.spline)  # a submodule not imported by partition


def test_bad_input():
    sc = tiny_scene()
    p = sc.default_params()
    with pytest.raises(ValueError, match="same member count"):
        ensemble(sc, keys=3, params=[p, p])
    with pytest.raises(ValueError, match="nothing to vmap"):
        ensemble(sc)
    with pytest.raises(ValueError, match="keys and states"):
        ensemble(sc, keys=2, states=[sc.initial_state()])
    with pytest.raises(ValueError, match="dt"):
        ensemble(sc, keys=2, dt=0.0)
    with pytest.raises(ValueError, match="keys"):
        member_keys(0)
    with pytest.raises(ValueError, match="chunk_steps"):
        ensemble(sc.replace(solver=Solver(field_kernel=None)), keys=2, chunk_steps=0)
    with pytest.raises(ValueError, match="leading"):
        stack_params({**p, "log_external": jnp.zeros((3,)), "log_mobility": jnp.zeros((4, 2))},
                     None, p)
