"""1-D slab geometry (sheets, exact Gauss) and the planar-front scene against the pulled-front
speed v* = mu E+ + 2 sqrt(D mu E+ alpha_eff(E+)) (Ebert, van Saarloos and Caroli 1997) with the
relaxation v(t) = v* - 3 / (2 lambda* t), lambda* = sqrt(nu / D) (Ebert and van Saarloos 2000),
and the positive front into graded pre-ionisation n0 ~ exp(-x / l) against the speed of the
edge's level sets, nu l - v_d + D / l.

Reference coefficients: the analytic air model of Bagheri et al. 2018 written out here with
numpy (mu = 2.3987 E^-0.26, D = 4.3628e-3 E^0.22, alpha = (1.1944e6 + 4.3666e26 / E^3)
exp(-2.73e7 / E), eta = 340.75), not through the package.
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad

import jaxspark
import jaxspark.scenes
from jaxspark.field import electric_field
from jaxspark.validate import ConfigError

EPS0 = 8.8541878128e-12


def _air(E):
    mu = 2.3987 * E**-0.26
    D = 4.3628e-3 * E**0.22
    alpha = (1.1944e6 + 4.3666e26 / E**3) * np.exp(-2.73e7 / E)
    return mu, D, alpha - 340.75


def _pulled(E):
    """(v*, lambda*) of the leading edge: n ~ exp(-lam (x - v t)) solves the linear equation
    n_t = D n_xx + v_d n_x + nu n when v = v_d + D lam + nu / lam; the selected (minimal) speed
    is at lam* = sqrt(nu / D), v* = v_d + 2 sqrt(D nu)."""
    mu, D, a = _air(E)
    vd = mu * E
    nu = a * vd
    return vd + 2.0 * math.sqrt(D * nu), math.sqrt(nu / D)


# ---------------------------------------------------------------------------------------------
def test_slab_field_is_gauss():
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 1e-3, (40, 1))
    sig = rng.normal(size=40) * 1e-6
    E = np.asarray(electric_field(x, sig, geometry="1d"))[:, 0]
    want = [(sig[x[:, 0] < xk].sum() - sig[x[:, 0] > xk].sum()) / (2 * EPS0) for xk in x[:, 0]]
    np.testing.assert_allclose(E, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    # a smeared sheet is a bare sheet beyond its support
    xs = np.arange(10.0)[:, None] * 1e-4
    E2 = np.asarray(electric_field(xs, sig[:10], geometry="1d", kernel="cubic", h=2e-5))
    E1 = np.asarray(electric_field(xs, sig[:10], geometry="1d"))
    np.testing.assert_allclose(E2, E1, rtol=1e-12, atol=1e-9)


def test_smeared_sheet_profile_is_the_kernel_integral():
    from jaxspark.field.slab import sheet_profile

    def w1(u):  # cubic M4 spline in 1-D, support 2, sigma_1 = 2/3 (Monaghan 1992)
        q = abs(u)
        return 2 / 3 * ((1 - 1.5 * q**2 + 0.75 * q**3) if q < 1 else 0.25 * max(2 - q, 0) ** 3)

    u = np.array([-2.5, -1.3, -0.4, 0.0, 0.2, 0.9, 1.7, 3.0])
    want = [quad(w1, -10, v, points=[-2, -1, 0, 1, 2])[0] * 2 - 1 for v in u]
    np.testing.assert_allclose(np.asarray(sheet_profile(u, "cubic")), want, atol=1e-12)


def test_planar_front_bad_input():
    with pytest.raises(ConfigError, match="mechanism"):
        jaxspark.scenes.get("planar-front", mechanism="air_tabulated")
    with pytest.raises(ConfigError, match="polarity"):
        jaxspark.scenes.get("planar-front", polarity="sideways")
    with pytest.raises(ConfigError, match="field"):
        jaxspark.scenes.get("planar-front", field=float("nan"))
    with pytest.raises(ConfigError, match="field"):
        jaxspark.scenes.get("planar-front", field=1e6)  # below breakdown: alpha < eta
    with pytest.raises(ConfigError, match="background_length"):
        jaxspark.scenes.get("planar-front", polarity="positive", background_length=-1e-5)


def test_planar_front_reference_matches_independent_formula():
    for E in (5e6, 1e7):
        ref = jaxspark.scenes.get("planar-front", field=E).analytic(1e-9)
        vs, lam = _pulled(E)
        assert ref["v_star"] == pytest.approx(vs, rel=1e-9)
        assert ref["lambda_star"] == pytest.approx(lam, rel=1e-9)
        pos = jaxspark.scenes.get("planar-front", field=E, polarity="positive").analytic(None)
        assert pos["v_graded"] == pytest.approx(_graded(E)[0], rel=1e-9)


def _front_speed(E, ppe, t_end):
    """(corrected speed, v*, result): least squares of x_f(t) + (3 / (2 lam*)) ln t = x0 + v t
    over the second half of the run."""
    scene = jaxspark.scenes.get("planar-front", field=E, particles_per_efold=ppe, t_end=t_end)
    res = jaxspark.simulate(scene)
    t = np.asarray(res.observables["time"], float)
    x = np.asarray(res.observables["front_position"], float)
    vs, lam = _pulled(E)
    m = t > 0.5 * t[-1]
    A = np.stack([np.ones(m.sum()), t[m]], axis=1)
    v = np.linalg.lstsq(A, x[m] + 1.5 / lam * np.log(t[m]), rcond=None)[0][1]
    return v, vs, res


def test_negative_front_speed_small():
    """Small and short (20 growth times at 15 MV/m): within 4 % of v*; charge conserved."""
    E = 1.5e7
    mu, D, a = _air(E)
    v, vs, res = _front_speed(E, 1.5, 20.0 / (a * mu * E))
    assert abs(v / vs - 1) < 0.04, (v, vs)
    q = np.asarray(res.observables["net_charge"], float)
    qs = np.abs(np.asarray(res.observables["charge"], float)).max()
    assert np.abs(q).max() < 1e-12 * qs


@pytest.mark.slow
@pytest.mark.parametrize("E", [5e6, 1e7])
def test_negative_front_speed_two_percent(E):
    mu, D, a = _air(E)
    v, vs, _ = _front_speed(E, 2.0, 60.0 / (a * mu * E))
    assert abs(v / vs - 1) < 0.02, (v, vs)


def _graded(E):
    """(v, l) of a positive front into pre-ionisation n0 ~ exp(-x / l), l = 2 / alpha_eff (the
    scene's default): electrons drift to -x, n_t = D n_xx + v_d n_x + nu n, and n = exp(-(x -
    v t) / l) solves it for v = nu l - v_d + D / l."""
    mu, D, a = _air(E)
    vd = mu * E
    l = 2.0 / a
    return a * vd * l - vd + D / l, l


def _late_speed(scene):
    """(straight-line slope of front_position over the second half of the run, result)."""
    res = jaxspark.simulate(scene)
    t = np.asarray(res.observables["time"], float)
    x = np.asarray(res.observables["front_position"], float)
    m = t > 0.5 * t[-1]
    return np.polyfit(t[m], x[m], 1)[0], res


def test_positive_front_setup_field():
    """The positive set-up before any step (no compile of the run): E = 0 behind the anode
    layer and E+ from its edge to the far end (1-D Gauss from the sheets, numpy), the graded
    pre-ionisation n0 ~ exp(-x / l) ahead of the layer, and electrons right of the anode."""
    E = 1e7
    _, l = _graded(E)
    scene = jaxspark.scenes.get("planar-front", polarity="positive", field=E)
    st = scene.initial_state()
    x = np.asarray(st.positions[:, 0])
    sp = np.asarray(st.species)
    sig = 1.602176634e-19 * np.asarray(st.counts) * np.array([-1, 1, -1])[sp]
    E_app = scene.external.vector[0]

    def gauss(xa):
        return E_app + (sig[x < xa].sum() - sig[x > xa].sum()) / (2 * EPS0)

    assert gauss(x.min() - 1e-9) == pytest.approx(0.0, abs=1e-6 * E)
    xe = x[sp == 0]
    for xa in np.linspace(xe.min(), x.max(), 7)[:-1] + 0.5 * scene.initial.spacing:
        assert gauss(xa) == pytest.approx(E, rel=1e-9)
    xs = scene.initial.x_seed
    ahead = (sp == 0) & (x > xs + 2 * l) & (x < xs + 8 * l)
    c = np.asarray(st.counts)[ahead]
    slope = np.polyfit(x[ahead], np.log(c), 1)[0]
    assert slope == pytest.approx(-1.0 / l, rel=1e-9)


@pytest.mark.slow
def test_positive_front_propagates_small():
    """Positive front (electrons drift to -x) into graded pre-ionisation at 10 MV/m, one sheet
    per e-fold of it: runs forward (+x) at the speed of the edge's level sets, within 3 %; the
    field ahead of it is E+ (1-D Gauss, nothing leaves); charge is conserved."""
    E = 1e7
    v_ref, l = _graded(E)
    scene = jaxspark.scenes.get("planar-front", polarity="positive", field=E,
                                particles_per_efold=1.0)
    assert scene.analytic(None)["background_length"] == pytest.approx(l, rel=1e-9)
    v, res = _late_speed(scene)
    x = np.asarray(res.observables["front_position"], float)
    assert x[-1] - x[0] > 10 * l
    assert abs(v / v_ref - 1) < 0.03, (v, v_ref)
    # Gauss 15 e-folds ahead of the final front (its positive head charge screens the field
    # over ~8 e-folds ahead of the half-maximum point): applied E+/2 plus every sheet
    st = res.state
    xs = np.asarray(st.positions[:, 0])
    sig = 1.602176634e-19 * np.asarray(st.counts) * np.array([-1, 1, -1])[np.asarray(st.species)]
    sig = np.where(np.asarray(st.alive), sig, 0.0)
    xa = x[-1] + 15 * l
    E_ahead = 0.5 * E + (sig[xs < xa].sum() - sig[xs > xa].sum()) / (2 * EPS0)
    assert E_ahead == pytest.approx(E, rel=1e-3)
    q = np.asarray(res.observables["net_charge"], float)
    np.testing.assert_allclose(q, EPS0 * E, rtol=1e-9)  # the anode's eps0 E+, nothing else


@pytest.mark.slow
def test_positive_front_speed_converges():
    """Speed against sheets per e-fold of the pre-ionisation (1, 2, 4): the error against
    nu l - v_d + D / l shrinks at each doubling and is below 0.5 % at 4."""
    E = 1e7
    v_ref, _ = _graded(E)
    errs = []
    for ppe in (1.0, 2.0, 4.0):
        scene = jaxspark.scenes.get("planar-front", polarity="positive", field=E,
                                    particles_per_efold=ppe)
        errs.append(abs(_late_speed(scene)[0] / v_ref - 1))
    assert errs[2] < errs[1] < errs[0], errs
    assert errs[2] < 0.005, errs


@pytest.mark.parametrize("coupling", ["kernel_local", "conservative"])
def test_reaction_products_stay_in_host_support(coupling):
    """One ionising electron sheet k (off the ion lattice, h_k < the ions' h): with
    "kernel_local" its M+ products land within its own support (2 h_k for the cubic kernel)
    and their centroid within h_k of it; "conservative" (the ions' kernels) reaches beyond.
    Counts close to round-off in both."""
    from jaxspark.step import chemistry_stage, make_step

    scene = jaxspark.scenes.get("planar-front", coupling=coupling)
    st = scene.initial_state()
    sp = np.asarray(st.species)
    x = np.asarray(st.positions[:, 0]).copy()
    h = np.asarray(st.h).copy()
    c = np.asarray(st.counts).copy()
    e = np.flatnonzero(sp == 0)
    k = e[len(e) // 2]
    x[k] += 0.37 * scene.initial.spacing
    h[sp != 0] *= 2.5  # ion kernels wider than the host's
    c[e] = 1e-200
    c[k] = 1e10
    st = st._replace(positions=st.positions.at[:, 0].set(x), h=st.h.at[:].set(h),
                     counts=st.counts.at[:].set(c))
    stepper = make_step(scene)
    params = scene.default_params()
    env = stepper.environment(st, params, stepper.neighbors(st))
    new, _ = chemistry_stage(scene, st, env, params, 1e-12)
    dc = np.asarray(new.counts) - c
    ions = sp == 1
    made = dc[ions]
    # e + M -> 2e + M+ and e + O2 -> M-: M+ made = the electron's change + the M- made
    assert dc[k] > 0 and made.sum() == pytest.approx(dc[k] + dc[sp == 2].sum(), rel=1e-12)
    far = np.abs(x[ions] - x[k])
    reach = far[np.abs(made) > 1e-9 * made.sum()].max()
    centroid = abs((made * x[ions]).sum() / made.sum() - x[k])
    if coupling == "kernel_local":
        assert reach <= 2.0 * h[k] and centroid <= h[k]
    else:
        assert reach > 2.0 * h[k]


def test_h5md_units_for_sheets(tmp_path):
    import h5py

    from jaxspark.io import H5MDWriter
    from jaxspark.state import make_state

    st = make_state(np.array([[0.0], [1e-6]]), [1.0, 2.0], geometry="1d")
    with H5MDWriter(tmp_path / "s.h5", n_particles=2, geometry="1d", species_names=("e",),
                    charge_numbers=[-1]) as w:
        w.append(st)
    with h5py.File(tmp_path / "s.h5") as f:
        units = {k: f[f"particles/all/{k}/value"].attrs["unit"] for k in ("charge", "counts")}
    assert {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in units.items()} == {
        "charge": "C m-2", "counts": "m-2"}
    assert jaxspark.scenes.get("planar-front").observable_units["front_position"] == "m"
