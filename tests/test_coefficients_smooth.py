"""Every built-in coefficient model is C1 in E/N from 1 to 1000 Td, and the smooth Morrow–Lowke
model stays within its documented bound of the published fit (docs/coefficients.md).

The derivative check: on a fine grid in u = ln(E/N) (plus every former branch switch and every
blend-window edge), the one-sided finite differences (f(u) - f(u - h))/h and (f(u + h) - f(u))/h
and jax.jacrev (jax.grad for a scalar) agree. The same check applied to the published fit finds its kinks (so it can fail).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from jaxspark.chemistry import air, available_mechanisms, get_mechanism, tables
from jaxspark.chemistry.mechanisms import AIR_TABLE_AFIVO, DATA_DIR

N0 = air.N0_MORROW_LOWKE
TOWNSEND = 1e-21
# published branch switches (Td), from the Morrow–Lowke appendix (docs/physics/air.md section 1)
ETA2_ZERO = 2.893e-19 / 6.089e-4 * 1e17  # Td, zero of the low eta2 branch (47.512 Td)
SWITCHES = [2.6, 10.0, ETA2_ZERO, 50.0, 105.0, 150.0, 200.0]
ML_FIELDS = ["drift_velocity", "diffusion", "alpha", "eta2", "eta3", "eta", "mobility_electron",
             "mobility_positive", "mobility_negative"]
AN_FIELDS = ["mobility", "drift_velocity", "diffusion", "alpha", "eta"]
H = 1e-7  # finite-difference step in ln(E/N)


def _grid(lo=1.0, hi=1000.0):
    u = [np.linspace(np.log(lo), np.log(hi), 5001)]
    for a, b in air.BLEND_WINDOWS.values():
        u.append(np.linspace(np.log(a) - 0.01, np.log(b) + 0.01, 401))
    u.append(np.log(SWITCHES))
    u = np.unique(np.concatenate(u))
    return u[(u >= np.log(lo) + 2 * H) & (u <= np.log(hi) - 2 * H)]


def _derivatives(f, u):
    """(left FD, right FD, jax.jacrev, value) of f at the points u; f maps (n,) -> (n,) or
    (n, R) (then each has shape (n, R))."""
    u = jnp.asarray(u)
    fj = jax.jit(f)
    f0, fm, fp = (np.asarray(fj(u + d)) for d in (0.0, -H, H))
    g = np.asarray(jax.jit(jax.vmap(jax.jacrev(lambda s: f(s[None])[0])))(u))
    return (f0 - fm) / H, (fp - f0) / H, g, f0


def _check_c1(f, u, name, rtol=2e-3):
    """Points where the left and right FD derivatives or jax.jacrev disagree by more than
    rtol * scale, the scale being the largest |f| and |f'| within ~0.05 in ln(E/N) (so a
    coefficient crossing zero, like eta2 at 47.5 Td, is judged against its neighbourhood)."""
    left, right, g, f0 = _derivatives(f, u)
    assert np.all(np.isfinite(g)), name
    mag = np.maximum(np.abs(f0), np.abs(g))
    # max over bins of 0.05 in u, then over the neighbouring bins: covers at least +-0.05
    b = np.floor(u / 0.05).astype(int)
    b -= b.min()
    binmax = np.zeros((b.max() + 3,) + mag.shape[1:])
    np.maximum.at(binmax, b + 1, mag)
    scale = np.maximum(np.maximum(binmax[b], binmax[b + 1]), binmax[b + 2])
    bad = (np.abs(left - right) > rtol * scale) | (np.abs(g - 0.5 * (left + right)) > rtol * scale)
    if bad.ndim > 1:
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    return u[bad]


def _ml(fld, published=False):
    return lambda u: 0.0 * u + getattr(air.morrow_lowke(jnp.exp(u) * TOWNSEND * N0, N0,
                                                        published=published), fld)


@pytest.fixture(scope="module")
def grid():
    return _grid()


@pytest.mark.parametrize("fld", ML_FIELDS)
def test_morrow_lowke_is_c1(grid, fld):
    bad = _check_c1(_ml(fld), grid, fld)
    assert bad.size == 0, f"{fld}: derivative discontinuous at E/N = {np.exp(bad[:5])} Td"


def test_the_check_finds_the_published_kinks(grid):
    """The same check on the published fit flags every switch of the coefficient it affects."""
    expect = {"drift_velocity": [2.6, 10.0, 200.0], "alpha": [150.0], "eta2": [ETA2_ZERO, 105.0],
              "mobility_negative": [50.0]}
    for fld, where in expect.items():
        bad = _check_c1(_ml(fld, published=True), grid, fld)
        for td0 in where:
            assert np.any(np.abs(np.exp(bad) / td0 - 1) < 1e-4), (fld, td0, np.exp(bad))


@pytest.mark.parametrize("fld", AN_FIELDS)
def test_analytic_air_is_c1(grid, fld):
    n1 = air.N1_ANALYTIC
    f = lambda u: 0.0 * u + getattr(air.analytic_air(jnp.exp(u) * TOWNSEND * n1, n1), fld)  # noqa: E731
    bad = _check_c1(f, grid, fld)
    assert bad.size == 0, f"{fld}: derivative discontinuous at {np.exp(bad[:5])} Td"


@pytest.mark.parametrize("name", available_mechanisms())
def test_every_mechanism_rate_is_c1(name):
    """Every rate coefficient of every built-in mechanism (at N0, 300 K). Tabulated mechanisms
    are checked over their table's E/N range (outside it the end value is held: a kink at the
    ends, by choice, documented in docs/coefficients.md)."""
    mech = get_mechanism(name)
    lo, hi = 1.0, 1000.0
    if name == "air_tabulated":
        t = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_alpha[1/m]",
                                    gas_number_density=N0)
        lo, hi = t.td[0], t.td[-1]
    u = _grid(lo, hi)
    f = lambda uu: mech.rate_coefficients(jnp.exp(uu) * TOWNSEND * N0, N0, 300.0)  # noqa: E731
    bad = _check_c1(f, u, name)
    assert bad.size == 0, f"{name}: derivative discontinuous at {np.exp(bad[:5])} Td"


def _packaged_tables():
    """The afivo blocks (log-y PCHIP) and the eta2/N column (has zeros: linear-y PCHIP); the
    BOLSIG+ and other column files hold the same data (test_chemistry_tables)."""
    out = {q: tables.read_afivo_table(AIR_TABLE_AFIVO, f"efield[V/m]_vs_{q}", gas_number_density=N0)
           for q in ("alpha[1/m]", "eta[1/m]", "mu[m2/Vs]", "dif[m2/s]")}
    out["eta2/N"] = tables.read_td_columns(f"{DATA_DIR}/air_morrow_lowke_td.tsv")["eta2/N (m2)"]
    return out


def test_packaged_tables_are_c1_pchip_within_bound_of_linear():
    """Each packaged table: C1 inside its range (jit-ed jax.grad and one-sided FDs agree), equal
    to scipy's PchipInterpolator (rtol 1e-12, the independent reference), and within 0.5 % of
    piecewise-linear interpolation in the same coordinates, except next to the eta2 zero crossing
    (docs/coefficients.md)."""
    for name, t in _packaged_tables().items():
        td = np.asarray(t.td)
        u = _grid(td[0], td[-1])
        f = lambda uu, t=t: t(jnp.exp(uu))  # noqa: E731
        bad = _check_c1(f, u, name)
        assert bad.size == 0, f"{name}: derivative discontinuous at {np.exp(bad[:5])} Td"
        y = np.asarray(t.values)
        got = np.asarray(jax.jit(f)(jnp.asarray(u)))
        if t.log_values:
            ref = np.exp(PchipInterpolator(np.log(td), np.log(y))(u))
            lin = np.exp(np.interp(u, np.log(td), np.log(y)))
        else:
            ref = PchipInterpolator(np.log(td), y)(u)
            lin = np.interp(u, np.log(td), y)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * y.max(), err_msg=name)
        # the data's kink at the eta2 zero crossing falls inside one node interval: there the
        # C1 curve leaves the secant by up to 1.3 % of eta (eta2: 6e-26 m^2, ~1.5 % of eta at N0)
        kink = np.abs(u - np.log(ETA2_ZERO)) < 2 * np.diff(np.log(td)).max()
        if name.startswith("eta2"):
            assert np.abs(got - lin)[kink].max() <= 6e-26, name
        elif name.startswith("eta"):
            assert (np.abs(got - lin) / lin)[kink].max() <= 1.3e-2, name
        else:
            kink[:] = False
        dev = (np.abs(got - lin) / np.maximum(np.abs(lin), 1e-300))[~kink]
        assert dev.max() <= 5e-3, (name, dev.max())


def test_smooth_fit_within_documented_bound_of_published():
    """Relative deviation of morrow_lowke from morrow_lowke_raw, 1-1000 Td: <= 0.5 % for every
    coefficient, except inside the windows around the two published steps (the drift's 1.3 %
    at 10 Td: <= 0.65 %, half the step; the negative-ion mobility's 1.86 -> 2.7 at 50 Td:
    <= 23 %, half the step), and eta2 near its zero crossing, bounded against eta. Outside the
    windows the two are identical."""
    td = np.exp(_grid())
    E = td * TOWNSEND * N0
    s = air.morrow_lowke(E, N0)
    r = air.morrow_lowke_raw(E, N0)
    s, r = (type(c)(*(np.broadcast_to(np.asarray(v), td.shape) for v in c)) for c in (s, r))
    inside = np.zeros(td.shape, bool)
    for a, b in air.BLEND_WINDOWS.values():
        inside |= (td >= a * (1 - 1e-12)) & (td <= b * (1 + 1e-12))
    in10 = (td > air.BLEND_WINDOWS["drift_10Td"][0]) & (td < air.BLEND_WINDOWS["drift_10Td"][1])
    in50 = ((td > air.BLEND_WINDOWS["mobility_negative_50Td"][0])
            & (td < air.BLEND_WINDOWS["mobility_negative_50Td"][1]))
    for fld in ML_FIELDS:
        a, b = np.asarray(getattr(s, fld)), np.asarray(getattr(r, fld))
        np.testing.assert_array_equal(a[~inside], b[~inside], err_msg=fld)
        den = np.asarray(r.eta) if fld == "eta2" else np.abs(b)
        dev = np.abs(a - b) / den
        if fld in ("drift_velocity", "diffusion", "mobility_electron"):
            assert dev[in10].max() <= 6.5e-3, fld
            dev = dev[~in10]
        if fld == "mobility_negative":
            assert dev[in50].max() <= 0.23
            dev = dev[~in50]
        assert dev.max() <= 5e-3, (fld, dev.max(), td[np.argmax(dev)])
    assert np.all(np.asarray(s.eta2) >= 0.0)


def test_gradient_at_the_avalanche_field_matches_differences():
    """At 200 Td (the avalanche scene's 50 kV/cm) d ln nu_eff / d ln E by jax.grad equals the
    central difference (the published fit's one-sided derivative differed by ~3 %)."""
    def lnu(le):
        return jnp.log(air.morrow_lowke(50e5 * jnp.exp(le), N0).effective_ionization_frequency)

    g = float(jax.grad(lnu)(0.0))
    fd = [(float(lnu(e)) - float(lnu(-e))) / (2 * e) for e in (1e-4, 1e-5)]
    assert fd[0] == pytest.approx(fd[1], rel=1e-6)
    assert g == pytest.approx(fd[1], rel=1e-7)
