"""Derivatives of every registered scene with respect to every float leaf of its params.

For each name in ``jaxspark.scenes.names()`` (a scene registered later is covered without
anyone remembering): the scene at a small size, a few fixed steps through
``jaxspark.calibrate.schedule_rollout``, a scalar loss mixing every observable and the final
positions (each term scaled by its value at the defaults, random fixed weights, so no term
dominates or cancels), and a perturbation theta added to every scalar entry of
``scene.default_params()``. Reverse mode (jax.grad) and forward mode (jax.jacfwd) agree, and
both equal central differences at two step sizes that agree with each other (the differences
have converged); the reference is their Richardson extrapolation. Relative error <= 1e-6.

Non-differentiable inputs: none of the params leaves (every leaf is a float). The discrete
choices live in the Scene (builder keywords: n, n_per_axis, seed, model, field_method,
chemistry_method, motion, ...) and are not params; see README ("Gradients"). One method limit:
chemistry_method="exponential" (the avalanche default) is forward-mode only (a data-dependent
while_loop; jaxspark.calibrate picks forward mode for it): its scene is checked with that
method in forward mode and with "rosenbrock" in both modes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import calibrate as cal
from jaxspark import scenes
from jaxspark.step import make_step

# small sizes, a fixed step and a step count per scene; a scene not listed runs at its defaults
SMALL = {
    "avalanche": dict(n_per_axis=3, t_end=4e-11, chemistry_method="rosenbrock"),
    "dielectric-relaxation": dict(radius_cells=2.0),
    "gaussian-drift": dict(n_per_axis=5),
    "leader-tip": dict(n=12),
    "planar-front": dict(particles_per_efold=0.5),
}
DT = {"avalanche": 1e-11, "dielectric-relaxation": 1e-13, "gaussian-drift": 1e-11,
      "leader-tip": 1e-10}
N_STEPS = 3
RTOL = 1e-6
H = (1e-3, 5e-4)  # central-difference steps in theta (log units for log_* leaves)
SKIP_OBS = ("time", "dt")  # fixed by the schedule


def _setup(scene, dt, n_steps, state=None):
    state = scene.initial_state() if state is None else state
    sch = cal.make_schedule(scene, n_steps * dt, dt=dt)
    ss = cal.schedule_scene(scene, sch)
    nbrs = make_step(ss).neighbors(state, 1.0)
    # a restarted state: the same steps, after its own time
    sch = sch._replace(t_stop=sch.t_stop + float(state.time)) if float(state.time) else sch
    return ss, state, sch, nbrs


def _loss_and_names(scene, dt, n_steps=N_STEPS, state=None, window=None):
    """(loss(theta), parameter names, parts) for the scene; theta (P,) adds to every entry."""
    ss, state, sch, nbrs = _setup(scene, dt, n_steps, state)
    base = scene.default_params()
    leaves, treedef = jax.tree_util.tree_flatten_with_path(base)
    names, sizes = [], []
    for path, leaf in leaves:
        assert jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating), path  # no discrete leaf
        key = ".".join(str(getattr(k, "key", k)) for k in path)
        n = int(np.size(leaf))
        sizes.append(n)
        names += [key] if np.ndim(leaf) == 0 else [f"{key}[{i}]" for i in range(n)]
    # the same entries jaxspark.calibrate addresses
    assert len(names) == len(cal.param_names(scene, base)), (names, cal.param_names(scene, base))
    offsets = np.cumsum([0] + sizes)

    def params_at(theta):
        new = [jnp.asarray(leaf) + theta[offsets[j]:offsets[j + 1]].reshape(np.shape(leaf))
               for j, (_, leaf) in enumerate(leaves)]
        return jax.tree_util.tree_unflatten(treedef, new)

    def parts(theta):
        fs, _, obs = cal.schedule_rollout(ss, state, params_at(theta), sch.t_stop, nbrs,
                                          checkpoint="none", gradient_window=window)
        out = {k: v for k, v in obs.items() if k not in SKIP_OBS
               and jnp.issubdtype(jnp.asarray(v).dtype, jnp.floating)}
        out["positions"] = fs.positions - state.positions
        return out

    ref = {k: np.asarray(v) for k, v in jax.jit(parts)(jnp.zeros(len(names))).items()}
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in ref.items()}
    # quantities that vanish by symmetry or conservation (net charge, mean velocity of a
    # symmetric cloud) are round-off: scale them by the quantity they cancel out of, or their
    # round-off noise, divided by its own size, would swamp the differences
    rms["net_charge"] = max(rms.get("net_charge", 0.0), 1e-3 * rms.get("charge", 0.0))
    rms["outflow_charge"] = max(rms.get("outflow_charge", 0.0), 1e-3 * rms.get("charge", 0.0))
    rms["mean_velocity"] = max(rms.get("mean_velocity", 0.0),
                               1e-3 * rms["positions"] / (n_steps * dt))
    rng = np.random.default_rng(0)
    weights = {}
    for k, v in ref.items():
        if not (np.isfinite(rms[k]) and rms[k] > 0):
            continue
        weights[k] = jnp.asarray(rng.uniform(0.5, 1.5, v.shape) / (rms[k] * v.size))

    def loss(theta):
        p = parts(theta)
        return sum(jnp.sum(p[k] * w) for k, w in weights.items())

    return loss, names, weights


def _check(loss, names, theta0=None, modes=("reverse", "forward"), label=""):
    theta0 = jnp.zeros(len(names)) if theta0 is None else theta0
    f = jax.jit(loss)
    eye = np.eye(len(names))
    fd = [np.array([(float(f(theta0 + h * e)) - float(f(theta0 - h * e))) / (2 * h) for e in eye])
          for h in H]
    ref = (4 * fd[1] - fd[0]) / 3  # Richardson: O(h^4)
    scale = np.maximum(np.abs(ref), 1e-3 * np.abs(ref).max())
    # converged: the two step sizes agree to the O(h^2) truncation, well below the check
    assert np.all(np.abs(fd[0] - fd[1]) <= 1e-4 * scale), (label, fd)
    assert np.abs(ref).max() > 0, label
    out = {}
    if "reverse" in modes:
        out["reverse"] = np.asarray(jax.jit(jax.grad(loss))(theta0))
    if "forward" in modes:
        out["forward"] = np.asarray(jax.jit(jax.jacfwd(loss))(theta0))
    assert np.all(np.isfinite(ref)), f"{label}: central differences not finite: {ref}"
    for mode, g in out.items():
        assert np.all(np.isfinite(g)), f"{label} {mode}: derivatives not finite: {g}"
        err = np.abs(g - ref) / scale
        bad = [(names[i], g[i], ref[i]) for i in np.nonzero(err > RTOL)[0]]
        assert not bad, f"{label} {mode}: {bad}"
    return out, ref


# scenes whose check costs > ~30 s of CPU (chemistry, the leader tip's momentum transport and
# ring field, the planar front's 585 sheets with chemistry, the streamer benchmark's mesh field
# over 2000 particles: 337 s): slow set; every other registered
# scene, including any added later, runs by default
SLOW_SCENES = ("avalanche", "leader-tip", "planar-front", "streamer-benchmark")


# known failures, each with its reason (strict: the test fails once the scene is fixed, so the
# entry must then be removed)
XFAIL_SCENES: dict = {}


def _scene_param(n):
    marks = [pytest.mark.slow] if n in SLOW_SCENES or n in XFAIL_SCENES else []
    if n in XFAIL_SCENES:
        marks.append(pytest.mark.xfail(strict=True, reason=XFAIL_SCENES[n]))
    return pytest.param(n, marks=marks)


@pytest.mark.parametrize("name", [_scene_param(n) for n in scenes.names()])
def test_every_param_of_every_scene(name):
    """Reverse and forward mode against converged central differences, every params entry."""
    sc = scenes.get(name, **SMALL.get(name, {}))
    dt = DT.get(name, sc.solver.dt_fixed or 1e-12)
    loss, names, weights = _loss_and_names(sc, dt)
    assert "positions" in weights or name == "avalanche"  # the avalanche's particles move
    out, _ = _check(loss, names, label=name)
    np.testing.assert_allclose(out["forward"], out["reverse"], rtol=1e-10,
                               atol=1e-12 * np.abs(out["reverse"]).max())


@pytest.mark.slow
def test_avalanche_default_chemistry_forward_mode():
    """The avalanche's default chemistry_method ("exponential") in forward mode."""
    sc = scenes.get("avalanche", n_per_axis=3, t_end=4e-11)
    assert sc.solver.chemistry_method == "exponential"
    loss, names, _ = _loss_and_names(sc, DT["avalanche"])
    _check(loss, names, modes=("forward",), label="avalanche/exponential")


@pytest.mark.slow
def test_through_calibrate_build_problem():
    """The gradient jaxspark.calibrate's problem returns (its compiled vg, forward mode here)
    equals converged central differences of its own loss, and reverse mode agrees."""
    sc = scenes.get("avalanche", n_per_axis=1, chemistry_substeps=1, t_end=1e-9,
                    chemistry_method="rosenbrock")
    times = np.arange(1, 4) * 1e-9 / 3
    data = [cal.Series("counts", times, np.full(3, 1e9), np.full(3, 1e8), species="e",
                       transform="log")]
    fit = {"ionization": {"targets": "ionization", "bounds": (0.1, 10.0)},
           "mobility": {"targets": "log_mobility.e", "bounds": (0.1, 10.0)}}
    grads = {}
    for mode in ("forward", "reverse"):
        prob = cal.build_problem(sc, data, fit, t_end=1e-9, dt=1e-9 / 3, mode=mode)
        th = jnp.asarray(prob.theta0) + jnp.array([0.1, -0.05])
        grads[mode] = np.asarray(prob.vg(th)[1])
    loss = lambda t: prob.vg(t)[0]  # noqa: E731
    fd = [np.array([(float(loss(th + h * e)) - float(loss(th - h * e))) / (2 * h)
                    for e in np.eye(2)]) for h in H]
    ref = (4 * fd[1] - fd[0]) / 3
    assert np.all(np.abs(fd[0] - fd[1]) <= 1e-4 * np.abs(ref))
    for mode, g in grads.items():
        np.testing.assert_allclose(g, ref, rtol=RTOL, err_msg=mode)


@pytest.mark.slow
def test_ensemble_mean_gradient_is_mean_of_member_gradients():
    """jaxspark.ensemble runs the members the calibrate rollout runs (same final positions);
    the gradient of the ensemble mean of the loss (vmapped over the members' initial states)
    equals the mean of the members' gradients, each checked against central differences."""
    from jaxspark.ensemble import ensemble

    name, dt = "gaussian-drift", DT["gaussian-drift"]
    sc = scenes.get(name, **SMALL[name])
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    states = [sc.initial_state(k) for k in keys]
    # jitter each member so they differ (the lattice scene ignores the key)
    states = [s._replace(positions=s.positions + 1e-7 * i) for i, s in enumerate(states)]
    res = ensemble(sc, states=states, dt=dt, n_steps=N_STEPS, shard=False)
    member = []
    for i, st in enumerate(states):
        loss, names, _ = _loss_and_names(sc, dt, state=st)
        ss, _, sch, nbrs = _setup(sc, dt, N_STEPS, st)
        fs, _, _ = cal.schedule_rollout(ss, st, sc.default_params(), sch.t_stop, nbrs)
        np.testing.assert_allclose(np.asarray(res.states.positions[i]), np.asarray(fs.positions),
                                   rtol=1e-12, atol=1e-18)
        member.append(loss)
    th = jnp.zeros(len(names))
    g_members = [np.asarray(jax.grad(f)(th)) for f in member]
    g_mean = np.asarray(jax.grad(lambda t: sum(f(t) for f in member) / len(member))(th))
    np.testing.assert_allclose(g_mean, np.mean(g_members, 0), rtol=1e-12,
                               atol=1e-14 * np.abs(g_mean).max())
    out, _ = _check(lambda t: sum(f(t) for f in member) / len(member), names,
                    modes=("reverse",), label="ensemble mean")


@pytest.mark.slow
def test_leader_tip_late_window_is_well_conditioned():
    """The leader tip (n = 46, its own 1 ns step) after 190 steps, where the rollout's
    sensitivities have grown by ~e^27 (e-folding ~7 ns, docs/gradients.md): the last 10 steps
    restarted from the (undifferentiated) state after 190 steps are well conditioned:
    reverse and forward mode equal converged central differences to 1e-6."""
    sc = scenes.get("leader-tip")
    dt = 1e-9
    ss, st, sch, nbrs = _setup(sc, dt, 190)
    late, _, _ = jax.jit(lambda s: cal.schedule_rollout(ss, s, sc.default_params(), sch.t_stop,
                                                        nbrs, checkpoint="none"))(st)
    loss, names, _ = _loss_and_names(sc, dt, n_steps=10, state=late)
    _check(loss, names, label="leader-tip steps 191-200")
