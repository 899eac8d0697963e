"""Tabulated E/N data: readers, the packaged tables, the interpolant, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from jaxspark.chemistry import air, get_mechanism, tables
from jaxspark.chemistry.mechanisms import AIR_TABLE_AFIVO, DATA_DIR

N0 = air.N0_MORROW_LOWKE
BOLSIG = f"{DATA_DIR}/air_morrow_lowke_bolsig.txt"
TDCOLS = f"{DATA_DIR}/air_morrow_lowke_td.tsv"
# E/N where the Morrow-Lowke fits change branch (a kink or a small jump): PCHIP smooths them
KINKS = np.array([10.0, 47.51, 105.0, 150.0, 200.0])


def _away_from_kinks(td, width=0.07):  # ~3 node spacings (201 nodes over 2 decades)
    return np.all(np.abs(np.log(td[:, None] / KINKS[None])) > width, axis=1)


def test_packaged_tables_reproduce_the_fits():
    """At the nodes the packaged files give the fit to print precision (rtol 1e-8, 1e-7 across
    files);
    between nodes PCHIP in log-log is within 1e-5 away from the fits' branch points."""
    a = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_alpha[1/m]", gas_number_density=N0)
    mu = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_mu[m2/Vs]", gas_number_density=N0)
    d = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_dif[m2/s]", gas_number_density=N0)
    eta = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_eta[1/m]", gas_number_density=N0)
    td_n = np.asarray(a.td)
    c_nodes = air.morrow_lowke_raw(td_n * 1e-21 * N0, N0)  # the tables hold the published fit
    np.testing.assert_allclose(np.asarray(a(td_n)) * N0, c_nodes.alpha, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(mu(td_n)) / N0, c_nodes.mobility_electron, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(d(td_n)) / N0, c_nodes.diffusion, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(eta(td_n)) * N0, c_nodes.eta, rtol=1e-8)

    b_alpha = tables.read_bolsig_table(BOLSIG, "Townsend ioniz. coef. alpha/N (m2)")
    b_mu = tables.read_bolsig_table(BOLSIG, "Mobility *N (1/m/V/s)")
    cols = tables.read_td_columns(TDCOLS)
    assert set(cols) == {"alpha/N (m2)", "eta2/N (m2)", "mu*N (1/m/V/s)", "D*N (1/m/s)"}
    # across files: the nodes are printed to 10 digits in different units (E vs E/N), and
    # alpha is steep (d ln alpha / d ln E/N = 56 at 10 Td): rtol 1e-7
    np.testing.assert_allclose(b_alpha(td_n), a(td_n), rtol=1e-7)
    np.testing.assert_allclose(b_mu(td_n), mu(td_n), rtol=1e-7)
    np.testing.assert_allclose(cols["alpha/N (m2)"](td_n), a(td_n), rtol=1e-7)
    np.testing.assert_allclose(cols["eta2/N (m2)"](td_n), c_nodes.eta2 / N0, rtol=1e-8, atol=1e-40)

    td = np.geomspace(10.5, 990.0, 3000)
    td = td[_away_from_kinks(td)]
    c = air.morrow_lowke_raw(td * 1e-21 * N0, N0)
    assert np.max(np.abs(np.asarray(a(td)) * N0 / c.alpha - 1)) < 1e-5
    assert np.max(np.abs(np.asarray(mu(td)) / N0 / c.mobility_electron - 1)) < 1e-5
    assert np.max(np.abs(np.asarray(d(td)) / N0 / c.diffusion - 1)) < 1e-5


def test_interpolant_matches_scipy_pchip_and_is_c1():
    """The JAX interpolant equals scipy's PchipInterpolator in (log x, log y) to 1e-12, is
    monotone where the data are, and its derivative (jax.grad) is continuous across nodes."""
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.uniform(0.2, 1.0, 30)) + 1.0
    y = np.exp(np.cumsum(rng.uniform(-0.5, 1.0, 30)))
    t = tables.make_table(x, y, "test", "1", "random")
    xs = np.geomspace(x[0], x[-1], 2001)
    ref = np.exp(PchipInterpolator(np.log(x), np.log(y))(np.log(xs)))
    np.testing.assert_allclose(np.asarray(t(xs)), ref, rtol=1e-12)
    # linear-y mode (a zero value) against scipy in (log x, y)
    y0 = y.copy()
    y0[:5] = 0.0
    t0 = tables.make_table(x, y0)
    assert not t0.log_values
    ref0 = PchipInterpolator(np.log(x), y0)(np.log(xs))
    np.testing.assert_allclose(np.asarray(t0(xs)), ref0, rtol=1e-12, atol=1e-12 * y.max())
    assert np.all(np.asarray(t0(xs)) >= 0)
    # C1: one-sided derivatives at interior nodes agree
    g = jax.vmap(jax.grad(lambda s: t(s)))
    xn = x[1:-1]
    left = np.asarray(g(jnp.asarray(xn * (1 - 1e-13))))
    right = np.asarray(g(jnp.asarray(xn * (1 + 1e-13))))
    np.testing.assert_allclose(left, right, rtol=1e-5, atol=1e-6 * np.abs(left).max())
    # clamped outside the range, zero slope there
    assert float(t(x[0] * 0.5)) == pytest.approx(y[0])
    assert float(jax.grad(lambda s: t(s))(x[-1] * 2.0)) == 0.0


def test_tabulated_mechanism_matches_fits():
    """air_tabulated (packaged afivo table) against air_morrow_lowke at N0: ionisation rate
    within 1e-5 and attachment (eta2 + eta3) within 1e-5 away from the fits' branch points,
    within 2 % at them; recombination and detachment identical."""
    mt = get_mechanism("air_tabulated")
    ml = get_mechanism("air_morrow_lowke")
    td = np.geomspace(20.0, 900.0, 400)
    E = td * 1e-21 * N0
    ka = np.asarray(mt.rate_coefficients(E, N0, 300.0))
    kb = np.asarray(ml.rate_coefficients(E, N0, 300.0))
    ion = np.abs(ka[:, 0] / kb[:, 0] - 1)
    att = np.abs(ka[:, 1] / (kb[:, 1] + kb[:, 2]) - 1)
    ok = _away_from_kinks(td)
    assert ion[ok].max() < 1e-5 and att[ok].max() < 1e-5
    assert ion.max() < 2e-2 and att.max() < 2e-2
    np.testing.assert_allclose(ka[:, 2:], kb[:, 3:], rtol=1e-14)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def test_afivo_roundtrip_and_factor(tmp_path):
    p = _write(tmp_path, "t.txt", "junk before\nefield[V/m]_vs_alpha[1/m]\nFACTOR: 2.0\n"
               "COMMENT: made up\n-----\n1e6 1.0\n2e6 4.0\n# a comment\n3e6 9.0\n-----\n")
    t = tables.read_afivo_table(p, "efield[V/m]_vs_alpha[1/m]", gas_number_density=2.5e25)
    np.testing.assert_allclose(t.td, np.array([1e6, 2e6, 3e6]) / (2.5e25 * 1e-21))
    np.testing.assert_allclose(t.values, np.array([2.0, 8.0, 18.0]) / 2.5e25)
    assert t.quantity == "alpha/N"
    # afivo tables often start at E = 0: interpolated in linear E/N then
    p0 = _write(tmp_path, "t0.txt", "efield[V/m]_vs_mu[m2/Vs]\n-----\n0 0.1\n1e6 0.05\n2e6 0.04\n-----\n")
    t0 = tables.read_afivo_table(p0, "efield[V/m]_vs_mu[m2/Vs]", gas_number_density=2.5e25)
    assert not t0.log_td
    assert float(t0(40.0)) == pytest.approx(0.05 * 2.5e25)


@pytest.mark.parametrize(
    "text, match",
    [
        ("efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1.0\n1e6 2.0\n-----\n", r"t\.txt.*line 4.*not strictly increasing"),
        ("efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1.0\n2e6 abc\n-----\n", r"t\.txt, line 4: cannot parse"),
        ("efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1.0\n2e6 -3.0\n-----\n", r"t\.txt.*line 4.*negative value"),
        ("efield[V/m]_vs_alpha[1/m]\nHELLO\n-----\n1e6 1.0\n-----\n", r"t\.txt, line 2: unknown statement"),
        ("efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1.0\n2e6 2.0\n", r"without its closing line"),
        ("efield[V/m]_vs_eta[1/m]\n-----\n1e6 1.0\n2e6 2.0\n-----\n", r"no block named.*blocks found.*eta"),
        ("efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1.0\n-----\n", r"at least 2 rows"),
    ],
)
def test_afivo_bad_input(tmp_path, text, match):
    p = _write(tmp_path, "t.txt", text)
    with pytest.raises(ValueError, match=match):
        tables.read_afivo_table(p, "efield[V/m]_vs_alpha[1/m]", gas_number_density=2.5e25)


def test_other_readers_bad_input(tmp_path):
    with pytest.raises(ValueError, match="gas_number_density"):
        p = _write(tmp_path, "g.txt", "efield[V/m]_vs_alpha[1/m]\n-----\n1e6 1\n2e6 2\n-----\n")
        tables.read_afivo_table(p, "efield[V/m]_vs_alpha[1/m]")
    with pytest.raises(ValueError, match="does not exist"):
        tables.read_afivo_table(str(tmp_path / "missing.txt"), "x")
    p = _write(tmp_path, "b.txt", "E/N (Td)\tMobility *N (1/m/V/s)\n1 2\n3 x\n\n")
    with pytest.raises(ValueError, match=r"b\.txt, line 3: cannot parse"):
        tables.read_bolsig_table(p, "Mobility *N (1/m/V/s)")
    with pytest.raises(ValueError, match="no BOLSIG"):
        tables.read_bolsig_table(p, "Mean energy (eV)")
    p = _write(tmp_path, "c.tsv", "# c\nE/N (Td)\tk\n2\t1\n1\t2\n")
    with pytest.raises(ValueError, match=r"c\.tsv \[k\], line 4: E/N column is not strictly"):
        tables.read_td_columns(p)
    p = _write(tmp_path, "d.tsv", "E (V/m)\tk\n2\t1\n3\t2\n")
    with pytest.raises(ValueError, match=r"d\.tsv, line 1: first column must be 'E/N \(Td\)'"):
        tables.read_td_columns(p)
    with pytest.raises(ValueError, match="strictly increasing"):
        tables.make_table([1.0, 3.0, 2.0], [1.0, 2.0, 3.0])


def test_tables_are_hashable_static():
    a = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_alpha[1/m]", gas_number_density=N0)
    b = tables.read_afivo_table(AIR_TABLE_AFIVO, "efield[V/m]_vs_alpha[1/m]", gas_number_density=N0)
    assert a == b and hash(a) == hash(b)
    f = jax.jit(lambda td: a(td))
    np.testing.assert_allclose(f(jnp.array([50.0, 100.0])), a(jnp.array([50.0, 100.0])), rtol=1e-14)
