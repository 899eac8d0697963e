"""Calibration: planted truth on the avalanche scene, the Jacobian against the analytic
avalanche, the optimizer loop (adam, lbfgs inside jit, NaN stop), the Fisher /
identifiability analysis, the HDF5 history, the TOML entry and clear errors for bad input."""

import json
import math
import os
from dataclasses import dataclass

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxspark.scenes as scenes
from jaxspark import calibrate as cal
from jaxspark import units
from jaxspark.scene import ExternalField, ParticleSpecies, Safety, Scene, Solver, Transport
from jaxspark.state import make_state
from jaxspark.validate import ConfigError

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "examples", "calibrate_avalanche.toml")
T_END = 1e-9
N_STEPS = 5
TRUTH = {"ionization": 1.7, "attachment": 0.6}
FIT = {"ionization": {"targets": "ionization", "bounds": (0.1, 10.0)},
       "attachment": {"targets": ["attachment2", "attachment3"], "bounds": (0.1, 10.0)}}


def _avalanche():
    return scenes.get("avalanche", n_per_axis=1, chemistry_substeps=1, t_end=T_END)


def _analytic_totals(scene, times, k_ion, k_att):
    """Totals of the avalanche with the rates scaled (docs/physics/air.md 4.2, no space charge):
    N_e = N_e0 e^{nu t}, N_+ = N_+0 + k_i nu_i N_e0 (e^{nu t} - 1)/nu, same for N_- with
    k_a nu_a, nu = k_i nu_i - k_a nu_a (Morrow-Lowke frequencies at 50 kV/cm)."""
    nu_i, nu_a = scene.reference.frequencies()
    e0, p0, m0 = scene.reference.totals0
    nu = k_ion * nu_i - k_att * nu_a
    g = np.expm1(nu * times) / nu
    return {"e": e0 * np.exp(nu * times), "M+": p0 + k_ion * nu_i * e0 * g,
            "M-": m0 + k_att * nu_a * e0 * g}


@pytest.fixture(scope="module")
def avalanche_problem():
    """The planted-truth problem: analytic totals at ionisation x1.7, attachment x0.6 (both
    attachment reactions tied) with 1 % Gaussian noise, 5 fixed steps of 0.2 ns."""
    sc = _avalanche()
    times = np.arange(1, N_STEPS + 1) * T_END / N_STEPS
    rng = np.random.default_rng(1)
    tot = _analytic_totals(sc, times, TRUTH["ionization"], TRUTH["attachment"])
    data = [cal.Series("counts", times, v * (1 + 0.01 * rng.standard_normal(v.shape)), 0.01 * v,
                       species=k, transform="log") for k, v in tot.items()]
    prob = cal.build_problem(sc, data, FIT, t_end=T_END, dt=T_END / N_STEPS)
    return sc, times, prob


def test_planted_truth_avalanche_recovered_within_5_percent(avalanche_problem, tmp_path):
    """Start from multipliers 1.0; adam (the default optimizer, lr 0.1 cosine-decayed over 60
    iterations) recovers ionisation 1.7 and attachment 0.6 each within 5 %; both are reported
    identifiable with finite 68 % intervals; the HDF5 history holds every iteration."""
    sc, times, prob = avalanche_problem
    assert prob.mode == "forward" and prob.schedule.n_steps == N_STEPS
    path = tmp_path / "fit.h5"
    res = cal.calibrate(problem=prob, optimizer="adam", learning_rate=0.1, lr_schedule="cosine",
                        max_iter=60, history=path, progress=False)
    for name, true in TRUTH.items():
        assert abs(res.multipliers[name] / true - 1) < 0.05, (name, res.multipliers)
        p = res.report["params"][name]
        assert p["identifiable"] and p["std_log"] > 0 and p["interval_68"][0] < p["multiplier"]
    assert res.report["unidentified"] == []
    assert res.trace.history["loss"][-1] < 1e-3 * res.trace.history["loss"][0]
    with h5py.File(path) as f:
        g = f["calibration"]
        assert json.loads(g.attrs["param_names"]) == ["ionization", "attachment"]
        n = res.trace.iterations
        assert g["history/loss"].shape == (n,) and g["history/multipliers"].shape == (n, 2)
        np.testing.assert_allclose(g["history/loss"][:], res.trace.history["loss"])
        np.testing.assert_allclose(g["result/multipliers"][:],
                                   [res.multipliers["ionization"], res.multipliers["attachment"]])
        assert g.attrs["status"] in ("converged", "max_iter")
        assert g["result/fisher"].shape == (2, 2)
    fitted = res.params["chemistry"]
    assert float(fitted["attachment2"]) == pytest.approx(float(fitted["attachment3"]))


def test_avalanche_jacobian_matches_analytic_and_central_differences(avalanche_problem):
    """The forward-mode residual Jacobian at multipliers 1: electron rows equal the analytic
    d ln N_e / d theta = (+nu_i t, -nu_a t) times data / sigma (the exponential chemistry is
    exact for this linear mechanism) to 1e-8 relative; every row matches central differences
    of the residuals (h = 1e-4) to relative error <= 1e-5 (of the row's largest entry)."""
    sc, times, prob = avalanche_problem
    th = jnp.zeros(2)
    _, _, r, J, _ = prob.vg(th)
    J = np.asarray(J)
    nu_i, nu_a = sc.reference.frequencies()
    d_e, s_e = prob.data[0].value, prob.data[0].sigma
    want = np.stack([nu_i * times, -nu_a * times], axis=1) * (d_e / s_e)[:, None]
    np.testing.assert_allclose(J[:N_STEPS], want, rtol=1e-8)
    h = 1e-4
    fd = np.stack([(np.asarray(prob.vg(th.at[i].add(h))[2]) - np.asarray(prob.vg(th.at[i].add(-h))[2]))
                   / (2 * h) for i in range(2)], axis=1)
    scale = np.max(np.abs(J), axis=1, keepdims=True)
    assert np.max(np.abs(J - fd) / scale) <= 1e-5


def test_minimize_lbfgs_inside_jit_and_adam_on_a_decay_fit():
    """y = A exp(-k t) fitted in log parameters (theta = log A, log k) from (1, 1) to the truth
    (2.5, 0.4): lbfgs (zoom line search inside one jit) converges in <= 30 iterations to 1e-6
    relative, adam (lr 0.05, 400 iterations) to 1e-3; the residual function is traced a
    bounded number of times however many iterations run (no per-iteration retracing)."""
    t = np.linspace(0.0, 5.0, 20)
    y = 2.5 * np.exp(-0.4 * t)
    traces = []

    def resid(theta):
        traces.append(1)
        m = jnp.exp(theta[0]) * jnp.exp(-jnp.exp(theta[1]) * t)
        return (m - y) / 0.01, {"overflow": jnp.asarray(False)}

    lo, hi = np.log([1e-2, 1e-2]), np.log([1e2, 1e2])
    seen = []  # traces so far, at every iteration: constant after the first compiled step
    tr = cal.minimize(resid, np.zeros(2), lower=lo, upper=hi, optimizer="lbfgs", max_iter=30,
                      tol=1e-14, gtol=1e-10, callback=lambda *a: seen.append(len(traces)))
    np.testing.assert_allclose(np.exp(tr.theta), [2.5, 0.4], rtol=1e-6)
    assert tr.status == "converged" and tr.iterations <= 30
    assert len(set(seen[1:])) == 1, seen
    seen.clear()
    tr2 = cal.minimize(resid, np.zeros(2), lower=lo, upper=hi, optimizer="adam", max_iter=400,
                       tol=0.0, mode="reverse", callback=lambda *a: seen.append(len(traces)))
    np.testing.assert_allclose(np.exp(tr2.theta), [2.5, 0.4], rtol=1e-3)
    assert tr2.iterations == 400 and len(set(seen)) == 1


def test_nan_loss_stops_with_last_good_params_saved(tmp_path):
    """A loss that turns NaN once theta passes 0.5 stops the fit at that iteration, keeps the
    last finite iterate (saved to the history file) and says where."""
    def resid(theta):
        r = theta - 2.0
        return jnp.where(theta[0] > 0.5, jnp.nan, r), {"overflow": jnp.asarray(False)}

    w = cal.HistoryWriter(tmp_path / "h.h5", ["a"])
    tr = cal.minimize(resid, np.zeros(1), optimizer="adam", learning_rate=0.2, max_iter=50,
                      callback=w.append)
    w.finish(tr.theta, tr.status, tr.message)
    w.close()
    assert tr.status == "nan"
    assert "non-finite at iteration" in tr.message and "last good" in tr.message
    k_bad = int(tr.history["iteration"][-1])
    assert 0.0 < tr.theta[0] <= 0.5 and np.isnan(tr.history["loss"][-1])
    assert tr.loss == pytest.approx(tr.history["loss"][k_bad - 1])
    with h5py.File(tmp_path / "h.h5") as f:
        assert f["calibration"].attrs["status"] == "nan"
        np.testing.assert_allclose(f["calibration/result/log_multipliers"][:], tr.theta)
        assert np.isnan(f["calibration/history/loss"][-1])


def test_uncertainty_reports_unidentified_combination():
    """J with the two attachment columns proportional (the data see only their sum): that
    direction is reported unidentified with both names and no std; the ionisation std is
    1 / |its column| exactly (its column is orthogonal to the others)."""
    a = np.array([3.0, 0.0, 4.0, 0.0])
    b = np.array([0.0, 1.0, 0.0, 2.0])
    J = np.stack([a, b, 0.5 * b], axis=1)
    rep = cal.uncertainty(J, np.zeros(3), ["ionization", "attachment2", "attachment3"])
    assert rep["params"]["ionization"]["identifiable"]
    assert rep["params"]["ionization"]["std_log"] == pytest.approx(1 / np.linalg.norm(a), rel=1e-12)
    for n in ("attachment2", "attachment3"):
        assert rep["params"][n]["identifiable"] is False and rep["params"][n]["std_log"] is None
    (bad,) = rep["unidentified"]
    assert set(bad["combination"]) == {"attachment2", "attachment3"}
    # the combination is the null direction (1, -2)/sqrt(5) up to sign
    v = np.array([bad["combination"]["attachment2"], bad["combination"]["attachment3"]])
    np.testing.assert_allclose(np.abs(v), [1 / math.sqrt(5), 2 / math.sqrt(5)], atol=1e-4)
    # a weakly constrained (not singular) direction wider than the threshold is flagged too
    rep2 = cal.uncertainty(np.array([[10.0, 0.0], [0.0, 0.5]]), np.zeros(2), ["x", "y"],
                           threshold=1.0)
    assert rep2["params"]["x"]["std_log"] == pytest.approx(0.1)
    assert rep2["params"]["y"]["identifiable"] is False


@dataclass(frozen=True)
class _Cloud:
    """12 particles uniform in [-w, w]^2 (PRNG key), electrons and ions alternating."""

    n: int = 12
    w: float = 1e-4

    def __call__(self, scene, key):
        x = np.asarray(jax.random.uniform(key, (self.n, 2), minval=-self.w, maxval=self.w))
        return make_state(x, 3e9, geometry="2d", species=np.arange(self.n) % 2, h=self.w / 4,
                          key=key)


def _tiny_adaptive_scene():
    """2-D electrons + ions, applied field + own space charge, adaptive (CFL) steps, no
    space-charge dielectric limiter (so no neighbour list): a cheap scene for the frozen mode."""
    e = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=0.04))
    ion = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="drift", mobility=2e-4))
    return Scene(name="tiny", geometry="2d", domain=((-1e-2, 1e-2), (-1e-2, 1e-2)),
                 species=(e, ion), initial=_Cloud(), external=ExternalField.uniform((1e5, 3e5)),
                 space_charge=False, solver=Solver(field_kernel=None, safety=Safety(cfl=0.05)),
                 t_end=4e-9, observe_every=1, chunk_steps=10)


def test_frozen_schedule_is_the_adaptive_step_ends_plus_data_times():
    """dt_mode 'frozen': the step ends of an undifferentiated adaptive jaxspark.simulate run
    (observe_every = 1) with the data times inserted exactly, increasing, ending at t_end."""
    from jaxspark.run import simulate

    sc = _tiny_adaptive_scene()
    extra = [1e-9, 2.5e-9]
    s = cal.make_schedule(sc, sc.t_end, dt_mode="frozen", include_times=extra)
    ref = np.asarray(simulate(sc.replace(observe_every=1), t_end=sc.t_end).observables["time"])
    assert s.mode == "frozen" and s.t_stop[-1] == sc.t_end and len(ref) > 5
    assert np.all(np.diff(s.t_stop) > 0) and set(extra) <= set(s.t_stop.tolist())
    np.testing.assert_allclose(np.setdiff1d(s.t_stop, extra), ref, rtol=1e-12)


@pytest.mark.slow
def test_frozen_schedule_lbfgs_fit_with_window_average():
    """Frozen adaptive schedule (no dt given), lbfgs: the electron mobility x1.25 and the field
    x0.8 recovered to 1e-3 from synthetic (noise-free) mean-velocity samples and a time-averaged
    power; the data times are step ends of the schedule."""
    sc = _tiny_adaptive_scene()
    t_end = sc.t_end
    specs = [dict(observable="mean_velocity", component=1, time=[1e-9, 2.5e-9, t_end]),
             dict(observable="power", window=(0.5e-9, t_end))]
    truth = {"log_mobility.e": 1.25, "log_external": 0.8}
    data = cal.synthetic_data(sc, specs, truth, t_end=t_end, noise=0.0)
    assert np.isclose(data[1].window[0], 0.5e-9) and np.ndim(data[1].value) == 0
    fit = {"mobility": {"targets": "log_mobility.e", "bounds": (0.2, 5.0)},
           "field": {"targets": "log_external", "bounds": (0.2, 5.0)}}
    res = cal.calibrate(sc, data, fit, t_end=t_end, optimizer="lbfgs", max_iter=40,
                        progress=False)
    assert res.problem.schedule.mode == "frozen"
    assert set([1e-9, 2.5e-9]) <= set(res.problem.schedule.t_stop.tolist())
    assert res.multipliers["mobility"] == pytest.approx(1.25, rel=1e-3)
    assert res.multipliers["field"] == pytest.approx(0.8, rel=1e-3)


def test_param_names_and_addresses():
    """Addresses of the avalanche params: species arrays by name, chemistry by reaction; bare
    and indexed forms resolve; set_param / get_param round-trip."""
    sc = _avalanche()
    names = cal.param_names(sc)
    assert "chemistry.ionization" in names and "log_mobility.e" in names
    assert cal.resolve_param(sc, "ionization") == "chemistry.ionization"
    assert cal.resolve_param(sc, "log_mobility[1]") == "log_mobility.M+"
    p = cal.set_param(sc, sc.default_params(), "log_mobility.M-", 0.3)
    assert float(cal.get_param(sc, p, "log_mobility.M-")) == 0.3
    assert float(p["log_mobility"][0]) == 0.0


# --- bad input ------------------------------------------------------------------------------
def _series(**kw):
    base = dict(observable="counts", time=[2e-10, 4e-10], value=[1e9, 2e9], sigma=1e7,
                species="e", transform="log")
    base.update(kw)
    return cal.Series(**base)


@pytest.mark.parametrize("series, fit, match", [
    (_series(time=[2e-10, 4e-10, 6e-10]), {"ionization": "ionization"}, "time axis mismatch"),
    (_series(time=[2e-10, 4e-9]), {"ionization": "ionization"}, "time axis mismatch"),
    (_series(time=[4e-10, 2e-10]), {"ionization": "ionization"}, "increase strictly"),
    (_series(value=[1e9, np.nan]), {"ionization": "ionization"}, r"NaN/inf \(first at index \(1,\)"),
    (_series(), {"ion": "ionisation"}, "did you mean 'ionization'"),
    (_series(), {"ionization": {"targets": "ionization", "bounds": (0.0, 10.0)}},
     "positive, finite multiplier bounds"),
    (_series(), {"ionization": {"targets": "ionization", "bounds": (-1.0, 10.0)}},
     "positive, finite multiplier bounds"),
    (_series(observable="countz"), {"ionization": "ionization"}, "did you mean 'counts'"),
    (_series(species="E"), {"ionization": "ionization"}, "unknown species 'E'"),
    (_series(value=[1e9, -1.0]), {"ionization": "ionization"}, "needs positive values"),
    (_series(sigma=0.0), {"ionization": "ionization"}, "sigma must be finite and > 0"),
])
def test_bad_input_clear_errors(series, fit, match):
    with pytest.raises(ConfigError, match=match):
        cal.build_problem(_avalanche(), [series], fit, t_end=T_END, dt=2e-10)


def test_bad_optimizer_settings():
    sc = _avalanche()
    with pytest.raises(ValueError, match="optimizer"):
        cal.minimize(lambda th: (th, {"overflow": False}), np.zeros(1), optimizer="sgd")
    with pytest.raises(ValueError, match="mode"):
        cal.build_problem(sc, [_series()], {"i": "ionization"}, t_end=T_END, dt=2e-10,
                          mode="sideways")
    with pytest.raises(ConfigError, match="targeted by both"):
        cal.build_problem(sc, [_series()], {"a": "ionization", "b": "chemistry.ionization"},
                          t_end=T_END, dt=2e-10)


def test_example_config_is_valid_and_bad_config_keys_are_named(tmp_path):
    """examples/calibrate_avalanche.toml parses (without running the model); unknown keys,
    truth for a parameter that is not fitted, and a missing data table are clear errors."""
    cfg = cal.load_config(EXAMPLE, synthesize=False)
    assert cfg["scene"].name == "avalanche" and cfg["optimizer"] == "lbfgs"
    assert cfg["truth"] == {"ionization": 1.7, "attachment": 0.6}
    assert cfg["history"].endswith("calibrate_avalanche_history.h5")
    text = open(EXAMPLE).read()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[optimizer]\nname", "[optimizer]\nnmae"))
    with pytest.raises(ConfigError, match="did you mean 'name'"):
        cal.load_config(bad, synthesize=False)
    bad.write_text(text.replace("truth = { ionization = 1.7", "truth = { ionisation = 1.7"))
    with pytest.raises(ConfigError, match="synthetic.truth"):
        cal.load_config(bad, synthesize=False)
    bad.write_text(text.split("\n[[data.series]]")[0])
    with pytest.raises(ConfigError, match="data.series"):
        cal.load_config(bad, synthesize=False)


@pytest.mark.slow
def test_example_config_end_to_end(tmp_path):
    """jaxspark calibrate on the example (lbfgs, synthetic truth 1.7 / 0.6, 1 % noise, 10 steps):
    recovers both within 5 % and writes the report JSON and the history."""
    text = open(EXAMPLE).read()
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    rep = cal.calibrate_from_config(str(cfg))
    for name, true in TRUTH.items():
        assert abs(rep["params"][name]["multiplier"] / true - 1) < 0.05
    assert os.path.exists(tmp_path / "calibrate_avalanche_report.json")
    with h5py.File(tmp_path / "calibrate_avalanche_history.h5") as f:
        assert f["calibration"].attrs["status"] in ("converged", "max_iter")


@pytest.mark.slow
def test_planted_truth_leader_tip_mobility():
    """Leader tip (net-charge model, n = 46): the ion mobility multiplier 1.3 and the tip
    charge multiplier 0.9 recovered within 5 % from the time-averaged power and the final
    mean velocity (synthetic data, 1 % noise, frozen adaptive schedule)."""
    sc = scenes.get("leader-tip")
    t_end = 2e-7
    specs = [dict(observable="power", window=(0.0, t_end)),
             dict(observable="power", window=(0.5 * t_end, t_end)),
             dict(observable="mean_velocity", component=1, time=[t_end]),
             dict(observable="mean_velocity", component=0, time=[t_end])]
    truth = {"log_mobility.net": 1.3, "log_external": 0.9}
    data = cal.synthetic_data(sc, specs, truth, t_end=t_end, noise=0.01, seed=2)
    fit = {"mobility": {"targets": "log_mobility.net", "bounds": (0.2, 5)},
           "tip": {"targets": "log_external", "bounds": (0.2, 5)}}
    res = cal.calibrate(sc, data, fit, t_end=t_end, optimizer="lbfgs", max_iter=40,
                        progress=False)
    assert abs(res.multipliers["mobility"] / 1.3 - 1) < 0.05
    assert abs(res.multipliers["tip"] / 0.9 - 1) < 0.05


def test_progress_shows_iterations_loss_and_convergence_without_eta(capsys):
    """The calibration bar names the iteration, the loss and both convergence measures with
    their tolerances; it has no ETA / percentage from max_iter and ends with the status when
    the fit converges early (r = theta - 1: lbfgs converges in a few of 60 iterations)."""
    import jax.numpy as jnp

    from jaxspark.calibrate.optimise import minimize

    tr = minimize(lambda th: (th - 1.0, {"overflow": jnp.asarray(False)}), jnp.zeros(2),
                  optimizer="lbfgs", max_iter=60, progress=True)
    assert tr.status == "converged"
    err = capsys.readouterr().err
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert "converged" in last and "(max 60)" in last and "loss=" in last
    assert "|g|=" in last and "(tol" in last
    assert "%" not in err and "<" not in err  # no percentage, no ETA
