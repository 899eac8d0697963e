"""The registered validation scenes against their analytic answers (docs/physics/air.md section 4).

Default sizes are small (tests must stay fast on 2 shared cores); the @slow tests run the
sizes the issue asks for (>= 1e4 particles for the Gaussian) and print their numbers.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxspark
import jaxspark.scenes as scenes
from jaxspark.diagnostics import net_charge
from jaxspark.scene import LIMITERS
from jaxspark.scenes.validation import measure


def _limiters(res):
    counts = np.asarray(res.observables["limiter_counts"]).sum(axis=0)
    return {LIMITERS[i] for i in np.nonzero(counts)[0]}


def _check_gaussian(sc, var_tol):
    res = jaxspark.simulate(sc)
    got = measure(sc, res.state)
    want = sc.analytic(float(res.state.time))
    drift = np.max(np.abs(want["centroid"]))
    # centroid: relative to the drift distance v t (docs/physics/air.md 4.1: rel 1e-3)
    assert np.max(np.abs(got["centroid"] - want["centroid"])) <= 1e-3 * drift
    np.testing.assert_allclose(got["variance"], want["variance"], rtol=var_tol)
    # without chemistry the total count and charge are conserved to round-off at every
    # observation (conservative SPH diffusion, nobody left the domain)
    assert abs(got["total"] - want["total"]) <= 1e-12 * want["total"]
    counts = np.asarray(res.observables["counts"])[:, 0]
    assert np.max(np.abs(counts - want["total"])) <= 1e-12 * want["total"]
    q = np.asarray(res.observables["net_charge"])
    assert np.max(np.abs(q - q[0])) <= 1e-12 * abs(q[0])
    assert "cfl" in _limiters(res)
    return got, want


def test_gaussian_drift_diffusion_2d():
    """2-D cloud (41 x 41 lattice, h = 1.3 spacing): variance within 2 % (measured 0.8 %: the
    lattice-sum error of the Brookshaw second moment at h/spacing = 1.3; it does not shrink at
    fixed h/spacing, see the convergence test), centroid to 1e-3 of the drift."""
    sc = scenes.get("gaussian-drift", n_per_axis=41)
    _check_gaussian(sc, 0.02)


@pytest.mark.slow
def test_gaussian_drift_diffusion_1e4_particles():
    """>= 1e4 particles (101 x 101 in 2d): variance within 3 %, centroid 1e-3 (the issue's)."""
    sc = scenes.get("gaussian-drift", n_per_axis=101)
    assert sc.initial_state().positions.shape[0] >= 10_000
    got, want = _check_gaussian(sc, 0.03)
    print("1e4 gaussian: variance rel err", got["variance"] / want["variance"] - 1)


def test_gaussian_drift_axisym_small():
    """Axisymmetric drift-diffusion in the default set: a 15 x 15 lattice in (r, z) with the
    axis reflection; centroid to 1e-3 of the drift, count and charge to round-off, per-axis
    variance within 5 % (the 25 x 25 slow test: 2 %)."""
    sc = scenes.get("gaussian-drift", geometry="axisym", n_per_axis=15)
    got, want = _check_gaussian(sc, 0.05)
    print("axisym 15x15 gaussian: variance rel err", got["variance"] / want["variance"] - 1)


@pytest.mark.slow
def test_gaussian_drift_axisym():
    sc = scenes.get("gaussian-drift", geometry="axisym", n_per_axis=25)
    got, want = _check_gaussian(sc, 0.02)
    print("axisym gaussian: variance rel err", got["variance"] / want["variance"] - 1)


@pytest.mark.slow
def test_gaussian_drift_convergence_with_particle_number():
    """Fixed physical h (that of the coarsest lattice), finer lattices: the variance error falls
    with particle number; print the observed order (reported in the notes)."""
    ns = [21, 31, 41, 61]
    coarse = scenes.get("gaussian-drift", n_per_axis=ns[0])
    h0 = float(coarse.initial_state().h[0])
    errs, counts = [], []
    for n in ns:
        sc = scenes.get("gaussian-drift", n_per_axis=n)
        spacing = float(sc.initial_state().h[0]) / 1.3
        sc = scenes.get("gaussian-drift", n_per_axis=n, h_factor=h0 / spacing)
        res = jaxspark.simulate(sc)
        got = measure(sc, res.state)
        want = sc.analytic(float(res.state.time))
        errs.append(abs(got["variance"][0] / want["variance"][0] - 1))
        counts.append(n * n)
    order = -np.polyfit(np.log(counts), np.log(errs), 1)[0]
    print("gaussian convergence: N", counts, "variance error", errs, "order in N", order)
    assert errs[-1] < errs[0] and order > 0.5


def test_dielectric_relaxation_rate_with_limiter():
    """Decay rate of the net charge within 1 % of 1/tau (docs/physics/air.md 4.5: tau = 12.6 ps), the
    time step set by the dielectric limiter (safety 0.1, midpoint transport)."""
    sc = scenes.get("dielectric-relaxation", radius_cells=5.0)
    tau = sc.analytic(0.0)["tau"]
    assert tau == pytest.approx(12.63e-12, rel=1e-3)
    st0 = sc.initial_state()
    rho0 = measure(sc, st0)["rho"]
    # the field of the discrete ball matches Gauss's law to 0.2 % at t = 0
    assert rho0 == pytest.approx(sc.analytic(0.0)["rho"], rel=2e-3)
    res = jaxspark.simulate(sc, t_end=tau)
    rho1 = measure(sc, res.state)["rho"]
    rate = math.log(rho0 / rho1) / float(res.state.time)
    assert rate * tau == pytest.approx(1.0, abs=0.01)
    assert "dielectric" in _limiters(res)
    dts = np.asarray(res.observables["dt"])
    assert np.all(dts <= 0.1 * tau * 1.01)  # local SPH density 0.2 % below n in the ball


def _field_rms(sc, st):
    from jaxspark.step import make_step

    stp = make_step(sc)
    env = stp.environment(st, sc.default_params(), stp.neighbors(st))
    return float(np.sqrt(np.mean(np.sum(np.asarray(env.E) ** 2, axis=1))))


def test_dielectric_relaxation_stability_at_dt_above_tau():
    """dt = 3 tau: explicit drift multiplies the net charge by 1 - 3 = -2 per step (unstable:
    the rms field grows ~10x in 10 steps); the semi-implicit drift by 1/(1 + 3) (stable: the
    field decays). The limiter keeps the explicit scheme at dt <= 0.1 tau (previous test)."""
    base = dict(radius_cells=4.0)
    tau = scenes.get("dielectric-relaxation", **base).analytic(0.0)["tau"]
    factors = {"explicit": -2.0, "semi_implicit": 0.25}
    for scheme, factor in factors.items():
        sc = scenes.get("dielectric-relaxation", drift_scheme=scheme, integrator="euler",
                        dt_fixed=3 * tau, t_end=100 * tau, **base)
        st0 = sc.initial_state()
        one = jaxspark.simulate(sc, n_steps=1, state=st0)
        # the first step's amplification of the interior charge (linear theory; 8 % for the
        # discrete ball's surface)
        ratio = measure(sc, one.state)["rho"] / measure(sc, st0)["rho"]
        assert ratio == pytest.approx(factor, rel=0.08)
        res = jaxspark.simulate(sc, n_steps=9, state=one.state)
        growth = _field_rms(sc, res.state) / _field_rms(sc, st0)
        if scheme == "explicit":
            assert growth > 5.0
        else:
            assert growth < 0.2
        assert np.all(np.isfinite(np.asarray(res.state.positions)))


def test_avalanche_morrow_lowke_exact_growth_and_charge():
    """Uniform 50 kV/cm: N_e = N0 exp(nu_eff t), nu_eff = 2.680e9 1/s (docs/physics/air.md 4.2), ions
    N_+ and N_- from the ionisation / attachment integrals; conservative coupling: totals to
    1e-9 and net charge to 1e-12 relative to the largest species charge."""
    sc = scenes.get("avalanche", n_per_axis=8)
    st0 = sc.initial_state()
    res = jaxspark.simulate(sc)
    want = sc.analytic(float(res.state.time))
    assert want["nu_eff"] == pytest.approx(2.680e9, rel=1e-3)
    got = measure(sc, res.state)["totals"]
    # the numerics against the model they integrate (exact in the step's exponential form)
    np.testing.assert_allclose(got, want["totals"], rtol=1e-9)
    assert math.exp(want["nu_eff"] * 1e-9) == pytest.approx(14.58, rel=2e-3)
    # the growth against the literature's tabulated coefficients at 50 kV/cm, N = 2.5e19 cm^-3
    # (Morrow & Lowke 1997 as tabulated in docs/physics/air.md: |W_e| = 2.190e7 cm/s, alpha = 133.4,
    # eta2 = 10.86, eta3 = 0.164 1/cm; 4 digits: rtol 2e-3 on exp(2.68)):
    # N_e = N_e0 e^(nu t), N_+ = N_+0 + nu_i N_e0 (e^(nu t) - 1)/nu, N_- likewise with nu_a
    w, a, e2, e3 = 2.190e7, 133.4, 10.86, 0.164
    nu_i, nu_a = a * w, (e2 + e3) * w
    nu = nu_i - nu_a
    t = float(res.state.time)
    n0 = np.asarray(measure(sc, st0)["totals"])
    g = (math.exp(nu * t) - 1.0) / nu
    lit = [n0[0] * math.exp(nu * t), n0[1] + nu_i * n0[0] * g, n0[2] + nu_a * n0[0] * g]
    np.testing.assert_allclose(got, lit, rtol=2e-3)
    q0 = float(net_charge(sc, st0))
    q = np.asarray(res.observables["net_charge"])
    scale = np.max(np.abs(np.asarray(res.observables["charge"])))
    assert np.max(np.abs(q - q0)) <= 1e-12 * scale
    assert "chemistry" in _limiters(res) or "cfl" in _limiters(res)


@pytest.mark.slow
def test_field_work_equals_electrostatic_energy_drop_second_order():
    """Dielectric relaxation: the field work recorded by the ledger equals the drop of the
    electrostatic energy 1/2 sum Q phi to O(dt^2) with midpoint transport (measured 1.2e-3 at
    dt = 0.1 tau, 3.0e-4 at 0.05 tau: order 2.0; explicit Euler: 3.3 %, 1.6 %: order 1)."""
    from jaxspark.field import electric_potential
    from jaxspark.step import particle_charges

    errs = []
    for safety in (0.1, 0.05):
        sc = scenes.get("dielectric-relaxation", radius_cells=4.0, safety=safety)
        tau = sc.analytic(0.0)["tau"]

        def w_es(st):
            q = particle_charges(sc, st)
            phi = electric_potential(st.positions, q, geometry="3d", kernel="cubic", h=st.h)
            return 0.5 * float(jnp.sum(q * phi))

        st0 = sc.initial_state()
        res = jaxspark.simulate(sc, t_end=tau)
        work = float(res.totals["work"])
        errs.append(abs(work + (w_es(res.state) - w_es(st0))) / work)
    order = math.log(errs[0] / errs[1]) / math.log(2.0)
    print("electrostatic ledger errors", errs, "order", order)
    assert errs[0] < 5e-3 and order > 1.5
