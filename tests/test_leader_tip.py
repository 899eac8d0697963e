"""The leader-tip scene: initial-condition physics, placement statistics, central-charge fit,
determinism, registry/TOML, bad input and the steady-state criteria."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxspark import units
from jaxspark.chemistry.air import morrow_lowke
from jaxspark.scenes import leader_tip as lt

K = units.COULOMB_CONSTANT


@pytest.fixture(scope="module")
def zone():
    return lt.avalanche_zone(lt.TipPhysics())


@pytest.fixture(scope="module")
def scene():
    import jaxspark.scenes as scenes

    return scenes.get("leader-tip")


# --- the tip and the ionisation radius ------------------------------------------------------
def test_tip_and_ionisation_radius_match_the_formulas(zone):
    u, e_max = 1.0e5, 1.5e7
    a, q = lt.tip_from_potential(u, e_max)
    assert a == pytest.approx(u / e_max, rel=1e-15)
    assert q == pytest.approx(-4 * math.pi * units.EPS0 * u**2 / e_max, rel=1e-15)
    assert zone.charge == q and zone.tip_radius == a
    # r_i = sqrt(|Q| / (4 pi eps0 E_k)) and the bare field there equals E_k (rel 1e-12)
    assert zone.r_i == pytest.approx(math.sqrt(abs(q) / (4 * math.pi * units.EPS0 * zone.breakdown)),
                                     rel=1e-12)
    assert K * abs(q) / zone.r_i**2 == pytest.approx(zone.breakdown, rel=1e-12)
    # E_k is where alpha = eta (Morrow-Lowke at 1 atm, 300 K): |alpha - eta| / alpha < 1e-6
    c = morrow_lowke(jnp.float64(zone.breakdown), lt.TipPhysics().gas_density)
    assert abs(float(c.alpha - c.eta)) < 1e-6 * float(c.alpha)
    # docs/physics/air.md 4.8: Q = 1 uC and E_k = 2.69 MV/m give r_i = 5.8 cm (to the quoted 2 digits)
    assert float(lt.ionisation_radius(1e-6, 2.69e6)) == pytest.approx(0.058, abs=5e-4)
    # same root as the chemistry module's breakdown_field at the ML reference density (1e-9)
    from jaxspark.chemistry.air import breakdown_field as chem_bf

    assert lt.breakdown_field(2.5e25) == pytest.approx(chem_bf(2.5e25), rel=1e-9)


# --- the avalanche ODE -----------------------------------------------------------------------
def test_uncapped_unscreened_avalanche_matches_the_analytic_integral():
    """No cap (K_RM = 40 > K of the zone), bare field: N(rho) = exp(K(rho)) * integral_a^rho
    4 pi rho'^2 n_s exp(-K(rho')) drho', K(rho) = integral_a^rho (alpha - eta); independent
    quadrature (scipy cumulative Simpson on 2e5 nodes) vs the RK4 profile: rel 2e-3."""
    from scipy.integrate import cumulative_simpson

    phys = lt.TipPhysics(tip_potential=1.0e4, raether_meek=40.0, screening=False,
                         outer_radius=0.01)
    z = lt.avalanche_zone(phys)
    assert z.k_bare < 40.0  # the cap never binds
    rho = np.linspace(z.tip_radius, z.r_i, 200001)
    c = morrow_lowke(jnp.asarray(K * abs(z.charge) / rho**2), phys.gas_density)
    g = np.asarray(c.alpha - c.eta)
    kk = cumulative_simpson(g, x=rho, initial=0.0)
    inner = cumulative_simpson(4 * np.pi * rho**2 * phys.seed_density * np.exp(-kk), x=rho,
                               initial=0.0)
    n_ref = np.exp(kk) * inner
    assert kk[-1] == pytest.approx(z.k_bare, rel=1e-6)
    for frac in (0.5, 0.8, 0.95):
        r = z.tip_radius + frac * (z.r_i - z.tip_radius)
        got = np.interp(r, z.rho, z.electrons)
        want = np.interp(r, rho, n_ref)
        assert got == pytest.approx(want, rel=2e-3), frac
    # without screening the zone ends exactly at the bare ionisation radius (one grid cell)
    cell = np.max(np.diff(z.rho)[np.searchsorted(z.rho, z.r_i) - 2:][:3])
    assert abs(z.r_edge - z.r_i) <= cell


def test_raether_meek_cap_and_plateau(zone):
    phys = lt.TipPhysics()
    amp = math.exp(phys.raether_meek)
    # never more than exp(K_RM) electrons per seed (+ round-off)
    assert np.all(zone.electrons <= amp * zone.seeds * (1 + 1e-9) + 1e-6)
    # in the capped plateau the net charge density is e n_s exp(K_RM) (analytic), rel 1e-3
    plateau = (zone.rho > zone.tip_radius + 1e-3) & (zone.rho < 0.5 * (zone.tip_radius + zone.r_edge))
    want = units.ELEMENTARY_CHARGE * phys.seed_density * amp
    np.testing.assert_allclose(zone.rho_q[plateau], want, rtol=1e-3)


def test_net_charge_positive_near_tip_negative_outside_and_conserved(zone):
    near = (zone.rho > zone.tip_radius) & (zone.rho < zone.r_edge)
    assert np.all(zone.rho_q[near][5:] > 0)  # positive in the avalanche zone next to the tip
    # the largest net charge density sits next to the tip (inside the first 20 % of the zone)
    assert zone.rho[np.argmax(zone.rho_q)] < zone.tip_radius + 0.2 * (zone.r_edge - zone.tip_radius)
    outside = zone.rho > zone.r_edge * 1.02
    assert np.min(zone.rho_q[outside]) < 0 and np.all(zone.rho_q[outside] <= 1e-12)
    # total net charge zero: all electrons attach inside the ball (Q_enc(10 cm) / Q+ < 1e-12);
    # the trapezoid integrals of the density balance to 1e-3 (grid quadrature of sharp features)
    assert zone.q_enclosed[-1] < 1e-12 * zone.q_pos
    shell = 4 * np.pi * zone.rho**2
    q_neg_trapz = np.trapezoid(np.minimum(zone.rho_q, 0) * shell, zone.rho)
    assert abs(zone.q_pos + q_neg_trapz) < 1e-3 * zone.q_pos
    # Gauss: Q_enc(rho) = integral of rho_q dV (trapezoid on the grid), rel 2e-3 of max
    from scipy.integrate import cumulative_trapezoid

    q_int = cumulative_trapezoid(zone.rho_q * 4 * np.pi * zone.rho**2, zone.rho, initial=0.0)
    assert np.max(np.abs(q_int - zone.q_enclosed)) < 2e-3 * zone.q_enclosed.max()
    # screening: the field at the zone edge is E_k; the space charge stays below |Q|
    i = np.searchsorted(zone.rho, zone.r_edge)
    assert zone.field[i - 1] >= zone.breakdown > zone.field[i]
    assert zone.q_enclosed.max() < abs(zone.charge)
    # densities: positive ions = negative ions + electrons overall (charge-conserving chemistry)
    n_plus = zone.shell_integral(zone.n_pos)
    n_minus = zone.shell_integral(zone.n_neg) + zone.shell_integral(zone.n_e)
    assert n_plus == pytest.approx(n_minus, rel=1e-3)


def test_profile_grid_convergence(zone):
    coarse = lt.avalanche_zone(lt.TipPhysics(), n_grid=4001)
    assert coarse.q_pos == pytest.approx(zone.q_pos, rel=2e-3)
    assert coarse.r_edge == pytest.approx(zone.r_edge, rel=2e-3)


# --- model particles -------------------------------------------------------------------------
def _marginal_cdfs(zone, weight):
    """Independent r and z marginals (relative to the tip) of the 3-D radial density w(rho):
    F_z(z) = int f(rho) clip((z/rho + 1)/2, 0, 1), F_r(r) = int f(rho) (1 - sqrt(1 - r^2/rho^2)),
    f = w 4 pi rho^2 / int(.), tabulated on 1500 nodes and interpolated."""
    from scipy.integrate import trapezoid

    f = np.maximum(weight, 0) * 4 * np.pi * zone.rho**2
    f = f / trapezoid(f, zone.rho)
    rho = zone.rho
    zz = np.linspace(-0.1, 0.1, 1501)
    rr = np.linspace(0.0, 0.1, 1501)
    fz = trapezoid(f[None, :] * np.clip((zz[:, None] / rho[None, :] + 1) / 2, 0, 1), rho, axis=1)
    fr = trapezoid(f[None, :] * (1 - np.sqrt(1 - np.clip(rr[:, None] / rho[None, :], 0, 1) ** 2)),
                   rho, axis=1)
    return (lambda r: np.interp(r, rr, fr)), (lambda z: np.interp(z, zz, fz))


N_STAT = 2000  # one particle count for the statistical tests (one compile)


def test_placement_follows_the_weight_ks(zone, stat_sample):
    """KS tests (n = 2000, seed 0): r and z marginals match the charged-density weight
    (p > 0.01); the same points are rejected against the |rho_q| weight (p < 1e-3)."""
    s = stat_sample
    pos = np.asarray(s.positions)
    w = zone.n_pos + zone.n_neg + zone.n_e
    cdf_r, cdf_z = _marginal_cdfs(zone, w)
    assert stats.kstest(pos[:, 0], cdf_r).pvalue > 0.01
    assert stats.kstest(pos[:, 1], cdf_z).pvalue > 0.01
    wrong_r, _ = _marginal_cdfs(zone, np.abs(zone.rho_q))
    assert stats.kstest(pos[:, 0], wrong_r).pvalue < 1e-3
    # all inside the domain, none inside the tip sphere
    rho = np.hypot(pos[:, 0], pos[:, 1])
    assert np.all(pos[:, 0] >= 0) and np.all(rho >= zone.tip_radius) and np.all(rho <= 0.1)


def test_particles_carry_the_net_charge(zone):
    s = lt.sample_particles(jax.random.PRNGKey(1), zone, N_STAT)
    q = np.asarray(s.charges)
    assert np.sum(q[q > 0]) == pytest.approx(zone.q_pos, rel=1e-10)
    assert np.sum(q[q < 0]) == pytest.approx(zone.q_neg, rel=1e-10)
    # the physics, without the rescaling: the paper's q_k = rho_q / N_model is an unbiased
    # estimate of the zone's charge. Over 12 seeds the mean positive and negative totals equal
    # the integrals of the net density (trapezoid over the zone's grid, written here) within
    # 3 standard errors, and the standard error is small (< 2 %), so the check is sharp.
    rho_g, rho_q = np.asarray(zone.rho), np.asarray(zone.rho_q)
    shell = 4.0 * np.pi * rho_g**2
    q_pos_ref = np.trapezoid(np.where(rho_q > 0, rho_q, 0.0) * shell, rho_g)
    q_net_ref = np.trapezoid(rho_q * shell, rho_g)
    tot = []
    for seed in range(12):
        raw = lt.sample_particles(jax.random.PRNGKey(100 + seed), zone, N_STAT, exact_charge=False)
        qr = np.asarray(raw.charges)
        tot.append((qr[qr > 0].sum(), qr.sum()))
    tot = np.array(tot)
    mean, se = tot.mean(0), tot.std(0, ddof=1) / np.sqrt(len(tot))
    assert se[0] < 0.02 * q_pos_ref
    assert abs(mean[0] - q_pos_ref) < 3 * se[0], (mean[0], q_pos_ref, se[0])
    assert abs(mean[1] - q_net_ref) < 3 * se[1] + 1e-3 * q_pos_ref, (mean[1], q_net_ref, se[1])
    # sign follows the local net density; h = 1.2 N_model^(-1/3)
    rho = np.hypot(*np.asarray(s.positions).T)
    np.testing.assert_array_equal(np.sign(q), np.sign(np.interp(rho, zone.rho, zone.rho_q)))
    np.testing.assert_allclose(np.asarray(s.h), 1.2 * np.asarray(s.model_density) ** (-1 / 3))


def test_multi_species_sample(zone):
    s = lt.sample_particles(jax.random.PRNGKey(2), zone, 60, model="multi")
    sp = np.asarray(s.species)
    assert set(sp.tolist()) == {0, 1, 2} and sp.size == 60
    c = np.asarray(s.counts)
    assert np.all(c > 0)
    tot = [np.sum(c[sp == k]) for k in range(3)]
    np.testing.assert_allclose(tot, [zone.shell_integral(zone.n_e), zone.shell_integral(zone.n_pos),
                                     zone.shell_integral(zone.n_neg)], rtol=1e-10)
    # electrons lie outside the screened zone edge, negative ions inside
    rho = np.hypot(*np.asarray(s.positions).T)
    assert np.all(rho[sp == 0] > zone.r_edge * 0.999) and np.all(rho[sp == 2] < zone.r_edge * 1.001)


def test_determinism_for_a_fixed_seed(zone):
    a = lt.sample_particles(jax.random.PRNGKey(7), zone, 46)
    b = lt.sample_particles(jax.random.PRNGKey(7), zone, 46)
    c = lt.sample_particles(jax.random.PRNGKey(8), zone, 46)
    np.testing.assert_array_equal(np.asarray(a.positions), np.asarray(b.positions))
    np.testing.assert_array_equal(np.asarray(a.counts), np.asarray(b.counts))
    assert not np.allclose(np.asarray(a.positions), np.asarray(c.positions))


# --- the central charge ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def stat_sample(zone):
    return lt.sample_particles(jax.random.PRNGKey(0), zone, N_STAT)


@pytest.fixture(scope="module")
def fit_fields(zone, stat_sample):
    """(points, particle field, unit tip field) at the fit's sample points (one compile)."""
    pts = lt.fit_sample_points(zone)
    fields = lt._fit_fields(0.0, "cubic", 0.1 * zone.tip_radius, 0.0)
    e_p, e_1 = fields(jnp.asarray(pts), stat_sample.positions, stat_sample.charges, stat_sample.h)
    return pts, np.asarray(e_p), np.asarray(e_1)


def test_central_charge_fit_reproduces_the_field(zone, stat_sample, fit_fields):
    """n = 2000: relative RMS field error at the 960 sample points <= 8 % and Q_c within 3 %
    of the tip charge (the profile's own total net charge is zero, so Gauss gives Q)."""
    s = stat_sample
    fit = lt.fit_central_charge(zone, s.positions, s.charges, s.h, tip_softening=0.1 * zone.tip_radius)
    assert fit.rel_rms <= 0.08
    assert fit.charge == pytest.approx(zone.charge, rel=0.03)
    assert fit.charge_gauss == pytest.approx(zone.charge, rel=1e-9)
    # least squares: moving Q_c by 1 % either way makes the weighted residual larger
    pts, e_p, e_1 = fit_fields
    e_t = lt.target_field(pts, zone)
    w = 1 / np.sum(e_t**2, axis=1)

    def resid(q):
        return float(np.sqrt(np.mean(w * np.sum((e_p + q * e_1 - e_t) ** 2, axis=1))))

    assert resid(fit.charge) == pytest.approx(fit.rel_rms, rel=1e-9)
    assert resid(fit.charge) < min(resid(0.99 * fit.charge), resid(1.01 * fit.charge))
    # the bare tip charge alone (no particles) reproduces the screened field much worse
    assert resid(zone.charge) > 0 and fit.rel_rms < 0.5 * float(
        np.sqrt(np.mean(w * np.sum((zone.charge * e_1 - e_t) ** 2, axis=1))))


def test_central_charge_fit_recovers_a_known_charge(zone, stat_sample, fit_fields):
    """Target = the particles' own field + a 5e-8 C tip: the fit returns 5e-8 C to 1e-10."""
    s = stat_sample
    pts, e_p, e_1 = fit_fields
    fit = lt.fit_central_charge(zone, s.positions, s.charges, s.h, points=pts,
                                target=e_p + 5e-8 * e_1, tip_softening=0.1 * zone.tip_radius)
    assert fit.charge == pytest.approx(5e-8, rel=1e-10)
    assert fit.rel_rms < 1e-10


def test_default_scene(scene):
    assert scene.name == "leader-tip" and scene.geometry == "axisym"
    assert scene.domain == ((0.0, 0.2), (-0.1, 0.1))
    assert scene.t_end == 1.25e-7 and scene.initial.n == 46
    assert scene.species_names == ("net",) and scene.species[0].signed_counts
    ext = scene.external
    assert ext.kind == "point_charge" and ext.position == (0.0, 0.0)
    # the fitted central charge: negative, within 15 % of the tip charge for n = 46
    z = lt.avalanche_zone(scene.initial.physics)
    assert ext.charge < 0 and ext.charge == pytest.approx(z.charge, rel=0.15)
    assert scene.initial.fitted_charge == ext.charge
    st = scene.initial_state()
    assert st.positions.shape == (46, 2) and bool(jnp.all(st.alive))
    assert float(jnp.sum(st.counts)) * units.ELEMENTARY_CHARGE == pytest.approx(0.0, abs=1e-3 * z.q_pos)
    assert lt.steady_state_settings(scene) == lt.SteadyState()


def test_multi_scene_and_registry():
    import jaxspark.scenes as scenes

    assert "leader-tip" in scenes.names()
    sc = scenes.get("leader-tip", model="multi", n=60, seed=1, zone_electrons=-1)
    assert sc.species_names == ("e", "M+", "M-") and sc.chemistry == "air_morrow_lowke"
    st = sc.initial_state()
    alive = np.asarray(st.alive)
    # 60 particles and 30 free slots for spawned products
    assert st.positions.shape == (90, 2) and alive.sum() == 60
    assert np.all(np.asarray(st.counts)[alive] > 0)
    # zone_electrons=-1: seed electrons inside the ionisation zone (max(4, 60 / 20) = 4 of the
    # 60), the rest outside it; the default (0) puts none inside
    zone = lt.avalanche_zone(sc.initial.physics)
    rho = np.hypot(*np.asarray(st.positions).T)
    e = alive & (np.asarray(st.species) == 0)
    assert np.sum(e & (rho < zone.r_edge)) == 4
    assert scenes.defaults("leader-tip")["zone_electrons"] == 0
    hash(sc)
    # a few steps: finite, and every reaction conserves charge, so the total charge is unchanged
    from jaxspark import simulate

    # room up front (slots for the ~60 spawned products, a roomier pair list), so that the driver
    # compiles the step once instead of growing the State and the list and recompiling
    import dataclasses

    from jaxspark import capacity

    roomy = sc.replace(solver=dataclasses.replace(sc.solver, neighbor_capacity=6.0))
    fin = simulate(roomy, n_steps=3, state=capacity.grow(st, 3.0)).state
    assert np.all(np.isfinite(np.asarray(fin.positions))) and np.all(np.isfinite(np.asarray(fin.counts)))
    # the zone electrons' products found no carrier within their hosts' support: spawned
    assert np.asarray(fin.alive).sum() > alive.sum()
    z = np.array([sp.charge_number for sp in sc.species], float)

    def charge(s):
        return z[np.asarray(s.species)] * np.asarray(s.counts) * np.asarray(s.alive if hasattr(s, "alive") else 1.0)

    q0, q1 = charge(st).sum(), charge(fin).sum()
    qabs = np.abs(charge(st)).sum()
    assert abs(q1 - q0) <= 1e-9 * qabs, (q0, q1)


def test_toml_equivalent_matches_the_defaults():
    import jaxspark.scenes as scenes
    from jaxspark.toml_scene import read_scene_toml

    path = os.path.join(os.path.dirname(lt.__file__), "leader_tip.toml")
    spec = read_scene_toml(path, known_scenes=scenes.names(), defaults=scenes.defaults("leader-tip"))
    assert spec["scene"] == "leader-tip"
    assert spec["overrides"] == scenes.defaults("leader-tip")
    assert spec["run"]["t_end"] == lt.T_END


@pytest.mark.parametrize("kwargs, name", [
    (dict(n=0), "n"), (dict(model="x"), "model"), (dict(weight="x"), "weight"),
    (dict(h_eta=-1.0), "h_eta"),
])
def test_bad_sampling_input(zone, kwargs, name):
    args = dict(n=10) | kwargs
    n = args.pop("n")
    with pytest.raises(ValueError, match=name):
        lt.sample_particles(jax.random.PRNGKey(0), zone, n, **args)


@pytest.mark.parametrize("kwargs, name", [
    (dict(tip_potential=-1.0), "tip_potential"), (dict(tip_max_field=0.0), "tip_max_field"),
    (dict(raether_meek=100.0), "raether_meek"), (dict(seed_density=-1.0), "seed_density"),
    (dict(outer_radius=1e-3), "outer_radius"),
])
def test_bad_physics_input(kwargs, name):
    with pytest.raises(ValueError, match=name):
        lt.TipPhysics(**kwargs)


def test_bad_scene_model():
    with pytest.raises(ValueError, match="model"):
        lt.leader_tip(model="three")


# --- steady state ----------------------------------------------------------------------------
def _series(t, p, loss, v):
    return {"time": t, "power": p, "collisional_loss": loss,
            "mean_velocity": np.stack([np.zeros_like(v), v], axis=1)}


def test_steady_state_criteria():
    t = np.linspace(0, 5e-8, 51)
    s = lt.SteadyState(power_rtol=0.05, velocity_rtol=0.02, window=1e-8)
    flat = np.ones_like(t)
    chk = lt.steady_state_reached(_series(t, 2 * flat, 2 * flat * 0.97, 3 * flat), s)
    assert bool(chk.reached) and float(chk.power_imbalance) == pytest.approx(0.03, rel=1e-9)
    # (a) fails: 10 % imbalance inside the window
    assert not bool(lt.steady_state_reached(_series(t, 2 * flat, 1.8 * flat, 3 * flat), s).reached)
    # imbalance only before the window does not matter
    loss = np.where(t < 3.5e-8, 1.0, 2.0)
    assert bool(lt.steady_state_reached(_series(t, 2 * flat, loss, 3 * flat), s).reached)
    # (b) fails: the mean velocity grows 5 % over the window
    v = 3 * (1 + 0.5 * t / 5e-8)  # +7 % over the last 10 ns
    chk = lt.steady_state_reached(_series(t, 2 * flat, 2 * flat, v), s)
    assert bool(chk.power_balanced) and not bool(chk.velocity_steady)
    # record shorter than the window: not reached
    short = t[:5]
    assert not bool(lt.steady_state_reached(_series(short, 2 * flat[:5], 2 * flat[:5], 3 * flat[:5]), s).covered)
    # jit and a validity mask (fixed-size buffer with unrecorded slots)
    valid = t < 4e-8
    f = jax.jit(lambda o, m: lt.steady_state_reached(o, s, valid=m).reached)
    garbage_tail = np.where(valid, 2.0, 0.0)  # unrecorded slots hold zeros
    obs = _series(t, 2 * flat, garbage_tail, 3 * flat)
    assert bool(f(obs, valid))
    assert not bool(f(obs, np.ones_like(valid)))
    with pytest.raises(ValueError, match="collisional_loss"):
        lt.steady_state_reached({"time": t, "power": flat, "mean_velocity": flat}, s)
    with pytest.raises(ValueError, match="power_rtol"):
        lt.SteadyState(power_rtol=0.0)


def test_state_and_params_refits_the_central_charge_per_key(scene):
    """Another key: same physics as building the scene with that seed (charge to 1e-12)."""
    import jaxspark.scenes as scenes

    st0, p0 = lt.state_and_params(scene, jax.random.PRNGKey(0))
    assert float(p0["log_external"]) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(np.asarray(st0.positions), np.asarray(scene.initial_state().positions))
    st1, p1 = lt.state_and_params(scene, jax.random.PRNGKey(1))
    other = scenes.get("leader-tip", seed=1)
    q1 = scene.external.charge * math.exp(float(p1["log_external"]))
    assert q1 == pytest.approx(other.external.charge, rel=1e-12)
    np.testing.assert_array_equal(np.asarray(st1.counts), np.asarray(other.initial_state().counts))


# --- physics of the run: energy exchange, steady-state stop ------------------------------------
def test_ion_energy_exchange_gives_the_wannier_temperature():
    """Eq. 3's steady state with nu' = 3 e / (M_g mu): (3/2) k (T - T_g) = M_g v_d^2 / 2
    (Wannier), through jaxspark.transport.energy_update over a long step (rel 1e-9)."""
    from jaxspark.transport import energy_update

    mu = 2.39e-4
    m_g = 28.96 * units.AMU
    nu = lt.ion_energy_exchange_frequency(mu, m_g)
    assert nu == pytest.approx(3 * units.ELEMENTARY_CHARGE / (m_g * mu), rel=1e-15)
    e_field = jnp.asarray([1e6, 5e6, 1.5e7])
    counts = jnp.asarray([1.0, 1e3, 1e6])
    heat = counts * units.ELEMENTARY_CHARGE * mu * e_field**2  # W: counts x e v_d E
    t1, _ = energy_update(jnp.full(3, 300.0), jnp.full(3, 300.0), heat, counts,
                          jnp.full(3, nu), 0.0, 1e-6)
    wannier = 300.0 + m_g * (mu * e_field) ** 2 / (3 * units.K_BOLTZMANN)
    np.testing.assert_allclose(np.asarray(t1), np.asarray(wannier), rtol=1e-9)
    with pytest.raises(ValueError, match="mobility"):
        lt.ion_energy_exchange_frequency(-1.0)


def test_net_scene_moves_with_momentum_and_the_energy_equation(scene):
    sp = scene.species[0]
    assert sp.transport.motion == "momentum" and scene.energy
    # momentum-transfer frequency nu = e / (m mu) > 1e10 1/s: the drift limit after ~0.1 ns
    mu = sp.transport.mobility
    assert units.ELEMENTARY_CHARGE / (sp.mass * mu) > 1e10
    assert sp.transport.energy_exchange_frequency == pytest.approx(
        lt.ion_energy_exchange_frequency(mu), rel=1e-12)
    drift = lt.leader_tip(motion="drift")
    assert drift.species[0].transport.motion == "drift"
    # no limiter can bind below dt_max = 1 ns (dielectric 185 ns, CFL >= 10 ns): fixed step,
    # no neighbour list; a dt_max near those times keeps the adaptive step
    assert scene.solver.dt_fixed == scene.solver.dt_max == 1e-9 and not scene.needs_neighbors
    adaptive = lt.leader_tip(dt_max=1e-7)
    assert adaptive.solver.dt_fixed is None and adaptive.solver.dt_max == 1e-7
    with pytest.raises(ValueError, match="motion"):
        lt.leader_tip(motion="ballistic")


def test_steady_state_stop_accumulates_chunks_and_names_both_criteria():
    s = lt.SteadyState(power_rtol=0.05, velocity_rtol=0.02, window=1e-8)
    stop = lt.steady_state_stop(s)
    t = np.arange(1, 41) * 1e-9
    p = np.full(40, 2.0)
    loss = np.where(t < 1.5e-8, 1.0, 1.99)  # balanced (0.5 %) from 15 ns on
    v = np.stack([3.0 + 0.0 * t, 0.0 * t], axis=1)
    reasons = []
    for lo in range(0, 40, 5):  # chunks of 5 rows
        sl = slice(lo, lo + 5)
        reasons.append(stop(None, {"time": t[sl], "power": p[sl], "collisional_loss": loss[sl],
                                   "mean_velocity": v[sl]}))
    first = next(i for i, r in enumerate(reasons) if r is not None)
    # the window [t_last - 10 ns, t_last] first lies inside the balanced part at t_last = 25 ns
    assert t[first * 5 + 4] == pytest.approx(2.5e-8)
    assert "(a)" in reasons[first] and "(b)" in reasons[first]
    assert reasons[first].startswith("steady_state")
    # the host (numpy) evaluation the stop uses is the jnp one
    series = _series(t, p, loss, v[:, 0])
    a, b = lt.steady_state_reached(series, s, xp=np), lt.steady_state_reached(series, s)
    for x, y in zip(a, b):
        assert float(x) == pytest.approx(float(y), rel=1e-12)


# --- the run summary (jaxspark summary) ----------------------------------------------------------
def _cap_fraction(s_k, h, radius):
    """Fraction of a 3-D cubic-spline kernel centred at distance s_k from the centre that lies
    inside the ball of ``radius``: integral of W(d) x (area of the sphere of radius d about the
    particle inside the ball) dd (spherical-cap areas; scipy quad)."""
    from scipy.integrate import quad

    from jaxspark.kernels import get_kernel

    kern = get_kernel("cubic")

    def area(d):
        if s_k == 0.0:
            return 4 * np.pi * d * d if d <= radius else 0.0
        if d + s_k <= radius:
            return 4 * np.pi * d * d
        if d >= s_k + radius or s_k >= d + radius:
            return 0.0
        c = (d * d + s_k * s_k - radius * radius) / (2 * d * s_k)
        return 2 * np.pi * d * d * (1 - np.clip(c, -1, 1))

    f = lambda d: float(kern.w(d, h, 3)) * area(d)  # noqa: E731
    pts = sorted({abs(radius - s_k), radius + s_k})
    pts = [x for x in pts if 0 < x < 2 * h]
    return quad(f, 0.0, 2 * h, points=pts or None, limit=200, epsabs=0, epsrel=1e-10)[0]


def test_centre_power_density_against_spherical_caps():
    """Particles inside, straddling and outside the 1 cm ball: the shell-smoothed estimate
    equals the exact kernel fraction inside (spherical caps, scipy quad) to rel 2e-4
    (trapezoid on 4097 radii)."""
    from jaxspark import diagnostics as dg

    pos = np.array([[0.0, 0.0], [0.003, 0.002], [0.006, -0.007], [0.0, 0.0095], [0.02, 0.0]])
    h = np.array([1e-3, 2e-3, 1.5e-3, 1e-3, 2e-3])
    power = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    got = float(dg.centre_power_density(pos, power, h, radius=0.01, n_grid=4097))
    s = np.hypot(pos[:, 0], pos[:, 1])
    frac = np.array([_cap_fraction(float(sk), float(hk), 0.01) for sk, hk in zip(s, h)])
    assert frac[0] == pytest.approx(1.0, rel=1e-9) and frac[-1] == 0.0 and 0.1 < frac[3] < 0.9
    want = float(np.sum(power * frac)) / (4 / 3 * np.pi * 0.01**3)
    assert got == pytest.approx(want, rel=2e-4)
    with pytest.raises(ValueError, match="radius"):
        dg.centre_power_density(pos, power, h, radius=0.0)


def test_charge_density_extremes_single_particle_and_own_species():
    """One particle: rho = Q <W>(s_k; s_k, h) with <W> = 1/(2 s^2) int_0^{2s} W(d) d dd (scipy
    quad, rel 1e-3: 1024-point interpolation grid); a particle of another species does not
    change it; signs: max > 0 > min for a + and a - particle."""
    from scipy.integrate import quad

    from jaxspark import diagnostics as dg
    from jaxspark.kernels import get_kernel

    kern = get_kernel("cubic")
    s_k, h, q = 0.004, 1e-3, 2e-9
    shell = quad(lambda d: float(kern.w(d, h, 3)) * d, 0, 2 * s_k, points=[s_k - 2 * h],
                 epsrel=1e-12)[0] / (2 * s_k**2)
    pos = np.array([[s_k, 0.0], [0.05, 0.03]])
    hi, lo = dg.charge_density_extremes(pos, np.array([q, -q]), np.array([h, h]), np.array([0, 1]))
    assert float(hi) == pytest.approx(q * shell, rel=1e-3) and float(lo) < 0 < float(hi)
    hi1, _ = dg.charge_density_extremes(pos[:1], np.array([q]), np.array([h]), np.array([0]))
    assert float(hi1) == pytest.approx(float(hi), rel=1e-12)


@pytest.fixture(scope="module")
def summary_file(tmp_path_factory, scene):
    """An H5MD file of the default scene's initial particles moving at their drift velocity
    (v = sign(Q) mu E, E as the step evaluates it), plus balanced, steady observables."""
    from jaxspark import io as jio
    from jaxspark.step import environment, make_step
    from jaxspark.toml_scene import dump_toml

    st = scene.initial_state()
    params = scene.default_params()
    env = jax.jit(environment, static_argnums=0)(scene, st, params, make_step(scene).neighbors(st))
    mu = scene.species[0].transport.mobility
    v = np.sign(np.asarray(st.counts))[:, None] * mu * np.asarray(env.E)
    st0 = st
    q0 = units.ELEMENTARY_CHARGE * np.asarray(st.counts)
    st = st._replace(velocities=jnp.asarray(v), step=jnp.asarray(20, st.step.dtype),
                     time=jnp.asarray(2e-8, st.time.dtype))
    path = str(tmp_path_factory.mktemp("summary") / "run.h5")
    toml = dump_toml({"scene": "leader-tip", "resolved": scene.to_dict()})
    w = jio.H5MDWriter(path, n_particles=46, geometry="axisym", species_names=("net",),
                       charge_numbers=(1.0,), scene_toml=toml)
    t = np.arange(1, 21) * 1e-9
    w.append_observable_series({"time": t, "step": np.arange(1, 21), "power": np.full(20, 5.0),
                                "collisional_loss": np.full(20, 4.99),
                                "mean_velocity": np.tile([300.0, 90.0], (20, 1)),
                                "ledger_residual": np.full(20, 1e-20),
                                "ledger_scale": np.full(20, 1e-4),
                                "charge": np.full((20, 1), float(np.sum(q0))),
                                "outflow_charge": np.zeros((20, 1)),
                                "chemistry_counts": np.zeros((20, 1))})
    w.append(st0)
    w.append(st)
    w.set_run_info(stop_reason="steady_state: test", wall_time_s=1.0, completed=True)
    w.close()
    from jaxspark.cli import store_frame_summary

    store_frame_summary(path)  # diagnostics.summary of the last frame, as a run stores it
    q = units.ELEMENTARY_CHARGE * np.asarray(st.counts)
    return path, q, v, np.asarray(env.E), np.asarray(st.positions), np.asarray(st.h)


def test_summary_reproduces_the_step_field_and_the_centre_definition(summary_file):
    from jaxspark import diagnostics as dg
    from jaxspark import io as jio

    from jaxspark.readback import stored_summary

    path, q, v, e, pos, h = summary_file
    s = stored_summary(jio.read_h5md(path))  # diagnostics.summary of the last frame
    assert s is not None
    pk = q * np.sum(v * e, axis=1)  # W, with the step's own field
    assert s["particle_power_W"] == pytest.approx(float(pk.sum()), rel=1e-9)
    dens = float(dg.centre_power_density(pos, pk, h, radius=dg.CENTRE_RADIUS))
    assert s["centre_power_density_W_cm3"] == pytest.approx(dens * 1e-6, rel=1e-9)
    assert s["centre_power_density_erg_s_cm3"] == pytest.approx(dens * 1e-6 * 1e7, rel=1e-12)
    assert s["centre"]["radius_m"] == 0.01 and s["centre"]["center_m"] == [0.0, 0.0]
    assert s["max_charge_density_C_m3"] > 0 > s["min_charge_density_C_m3"]
    assert s["max_charge_density_statC_cm3"] == pytest.approx(
        s["max_charge_density_C_m3"] * 1e-6 / units.STATCOULOMB, rel=1e-12)
    ss = s["steady_state"]
    assert ss["a_held"] and ss["b_held"] and ss["a_power_imbalance"] == pytest.approx(0.002)


def test_cli_summary_prints_every_issue_quantity(summary_file, capsys):
    import json

    from jaxspark.cli import main

    path = summary_file[0]
    assert main(["summary", path]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("total_power_W", "total_power_erg_s", "centre_power_density_W_cm3",
                "centre_power_density_erg_s_cm3", "max_speed_cm_s", "max_charge_density_C_m3",
                "mean_steps_per_particle", "stop_reason", "wall_time_s", "energy_ledger",
                "steady_state"):
        assert key in out, key
    assert out["total_power_W"] == pytest.approx(5.0) and out["total_power_erg_s"] == pytest.approx(5e7)
    assert out["max_speed_cm_s"] == pytest.approx(
        100 * float(np.max(np.linalg.norm(summary_file[2], axis=1))), rel=1e-12)
    assert out["stop_reason"] == "steady_state: test" and "diagnostics_error" not in out
    assert out["energy_ledger"]["relative_residual"] == pytest.approx(1e-16)
    assert out["charge_ledger"]["relative_residual"] < 1e-12
    assert out["mean_steps_per_particle"] == 20.0


def test_multi_sample_with_seed_electrons_inside_the_zone(zone):
    """zone_electrons = 5 of 60: five electrons inside the screened zone edge, carrying together
    the seeds n_s (4/3) pi (r_edge^3 - a^3) (item 3 of the derivation; 1e-3: the grid); the
    other electrons outside it as before."""
    s = lt.sample_particles(jax.random.PRNGKey(2), zone, 60, model="multi", zone_electrons=5)
    sp = np.asarray(s.species)
    c = np.asarray(s.counts)
    rho = np.hypot(*np.asarray(s.positions).T)
    inside = (sp == 0) & (rho < zone.r_edge)
    assert inside.sum() == 5 and sp.size == 60
    seeds = 1e9 * 4.0 / 3.0 * np.pi * (zone.r_edge**3 - zone.tip_radius**3)
    assert c[inside].sum() == pytest.approx(seeds, rel=1e-3)
    assert c[(sp == 0) & ~inside].sum() == pytest.approx(zone.shell_integral(zone.n_e), rel=1e-10)


def _multi_run(n, t_end, zone_electrons):
    from jaxspark import simulate
    import jaxspark.scenes as scenes

    sc = scenes.get("leader-tip", model="multi", n=n, zone_electrons=zone_electrons)
    st = sc.initial_state()
    res = simulate(sc, t_end=t_end, state=st)
    return sc, st, res


def _charge(sc, s):
    z = np.array([sp.charge_number for sp in sc.species], float)
    return (z[np.asarray(s.species)] * np.asarray(s.counts) * np.asarray(s.alive)).sum()


@pytest.mark.slow
def test_multi_short_window_with_space_charge_and_chemistry():
    """Multi-species tip (n = 200, electrons outside the zone edge) for 1 ns with the
    "kernel_local" coupling and the reactive dielectric limit: finite, the step stays above
    1e-12 s, the total charge is unchanged to 1e-9 of the particles' |charge| and the power
    stays below 1e6 W (observed ~5e4 W). (n = 60 runs away near 0.93 ns: not resolved.)"""
    sc, st, res = _multi_run(200, 1e-9, 0)
    fin = res.state
    assert float(fin.time) == pytest.approx(1e-9, rel=1e-9)
    assert np.all(np.isfinite(np.asarray(fin.counts)))
    assert np.min(np.asarray(res.observables["dt"])[:-1]) > 1e-12
    qabs = np.abs(np.asarray(st.counts)).sum()
    assert abs(_charge(sc, fin) - _charge(sc, st)) <= 1e-9 * qabs
    assert np.max(np.abs(np.asarray(res.observables["power"]))) < 1e6


@pytest.mark.slow
def test_multi_n200_runs_to_t_end():
    """n = 200 (electrons outside the zone edge) to t_end = 125 ns without blow-up (observed:
    816 steps, dielectric-limited dt ~1.5e-10 s, power 4.6e3 W at the end, at most 6.9e4 W)."""
    sc, st, res = _multi_run(200, 1.25e-7, 0)
    assert float(res.state.time) == pytest.approx(1.25e-7, rel=1e-9)
    assert np.max(np.abs(np.asarray(res.observables["power"]))) < 1e6
    qabs = np.abs(np.asarray(st.counts)).sum()
    assert abs(_charge(sc, res.state) - _charge(sc, st)) <= 1e-9 * qabs
