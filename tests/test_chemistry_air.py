"""Dry-air coefficients against the check values of docs/physics/air.md (derived from the fits)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark.chemistry import air

N_CM3 = 2.5e19
N_SI = N_CM3 * 1e6

# E (kV/cm): |W_e| (cm/s), D_e (cm^2/s), alpha, eta2, eta3 (1/cm)  -- docs/physics/air.md section 1
CHECK = [
    (5, 3.360e6, 729.4, 1.19e-9, 0.0, 3.088),
    (10, 5.420e6, 855.8, 1.40e-3, 0.0, 1.276),
    (20, 9.540e6, 1096, 1.522, 4.945, 0.527),
    (30, 1.366e7, 1302, 15.65, 9.084, 0.3145),
    (50, 2.190e7, 1651, 133.4, 10.86, 0.164),
    (100, 3.670e7, 2012, 816.6, 15.31, 0.0678),
    (150, 5.150e7, 2344, 1494, 19.75, 0.0404),
]


@pytest.mark.parametrize("row", CHECK, ids=[f"{r[0]}kVcm" for r in CHECK])
def test_morrow_lowke_check_table(row):
    """rtol 1e-3 on every printed value (one exception: alpha at 5 kV/cm, 1.19e-9/cm deep in
    the exp(-27.97) tail, is printed to 3 digits and the fit gives 1.1849e-9: rtol 5e-3)."""
    e_kv, w, d, a, e2, e3 = row
    c = air.morrow_lowke(e_kv * 1e5, N_SI)
    got = {
        "W": float(c.drift_velocity) * 100,
        "D": float(c.diffusion) * 1e4,
        "alpha": float(c.alpha) / 100,
        "eta2": float(c.eta2) / 100,
        "eta3": float(c.eta3) / 100,
    }
    ref = {"W": w, "D": d, "alpha": a, "eta2": e2, "eta3": e3}
    for key in ref:
        rtol = 5e-3 if (key == "alpha" and e_kv == 5) else 1e-3
        if ref[key] == 0.0:
            assert got[key] == 0.0, key
        else:
            assert got[key] == pytest.approx(ref[key], rel=rtol), key


def test_breakdown_field_26_91_kv_per_cm():
    eb = air.breakdown_field(N_SI)
    assert abs(eb / 1e5 - 26.91) <= 0.05
    # same from the reduced field: 107.7 Td
    assert abs(eb / (N_SI * 1e-21) - 107.7) < 0.2


def test_eta2_continuous_at_branch_point():
    """Both branches give 3.50e-19 cm^2 at x = 1.05e-15 V cm^2 (105 Td); the published
    (rounded) coefficients leave a jump of 3.0e-5 relative: assert < 1e-4 (the wrong sign on
    the low branch would give a jump of ~170 %)."""
    td = np.array([105.0 - 1e-9, 105.0, 105.0 + 1e-9])
    e = td * 1e-21 * N_SI
    eta2_over_n_cm2 = np.asarray(air.morrow_lowke(e, N_SI).eta2) / N_SI * 1e4
    assert eta2_over_n_cm2 == pytest.approx(3.50e-19, rel=2e-3)
    assert np.ptp(eta2_over_n_cm2) < 1e-4 * eta2_over_n_cm2[1]


def _published_attachment_frequency(e_v_cm, n_cm3):
    """nu_a = (eta2 + eta3) |W_e| [1/s] from the fits as published in Morrow R and Lowke J J 1997
    J. Phys. D 30 614, appendix (dry air; x = E/N in V cm^2, W_e in cm/s, eta in 1/cm, N in cm^-3):
    |W_e| = 6.87e22 x + 3.38e4 (x <= 2.6e-17), 7.2973e21 x + 1.63e6 (x <= 1e-16),
            1.03e22 x + 1.3e6 (x <= 2e-15), 7.4e21 x + 7.1e6 (x > 2e-15);
    eta2/N = 6.089e-4 x - 2.893e-19 (x <= 1.05e-15, and >= 0), 8.889e-5 x + 2.567e-19 (above);
    eta3/N^2 = 4.7778e-59 x^-1.2749."""
    x = e_v_cm / n_cm3
    w = (6.87e22 * x + 3.38e4 if x <= 2.6e-17 else 7.2973e21 * x + 1.63e6 if x <= 1e-16
         else 1.03e22 * x + 1.3e6 if x <= 2e-15 else 7.4e21 * x + 7.1e6)
    eta2 = max(6.089e-4 * x - 2.893e-19, 0.0) if x <= 1.05e-15 else 8.889e-5 * x + 2.567e-19
    eta3 = 4.7778e-59 * x**-1.2749
    return (eta2 * n_cm3 + eta3 * n_cm3**2) * w


def test_frequencies_and_times():
    """docs/physics/air.md section 4: nu_eff(50 kV/cm) = 2.680e9 1/s (x14.58 in 1 ns), tau_a at
    5 kV/cm (three-body attachment only, 96.4 ns) and 20 kV/cm (both, 19.2 ns) from the fits as
    published (:func:`_published_attachment_frequency`; 1e-9: away from the blended branch
    switches the package evaluates the same fits), Raether-Meek ~0.15-0.16 cm at 50 kV/cm."""
    c = air.morrow_lowke(50e5, N_SI)
    assert float(c.effective_ionization_frequency) == pytest.approx(2.680e9, rel=1e-3)
    assert np.exp(float(c.effective_ionization_frequency) * 1e-9) == pytest.approx(14.58, rel=1e-3)
    for e_kv in (5.0, 20.0):
        nu_a = float(air.morrow_lowke(e_kv * 1e5, N_SI).attachment_frequency)
        assert nu_a == pytest.approx(_published_attachment_frequency(e_kv * 1e3, N_CM3), rel=1e-9), e_kv
    x_rm = 18.0 / float(c.alpha - c.eta)
    assert 0.12e-2 < x_rm < 0.16e-2


def test_ion_mobilities_and_recombination():
    c = air.morrow_lowke(jnp.array([10e5, 150e5]), N_SI)
    np.testing.assert_allclose(c.mobility_positive, 2.34e-4, rtol=1e-12)
    np.testing.assert_allclose(c.mobility_negative, [1.86e-4, 2.7e-4], rtol=1e-12)
    np.testing.assert_allclose(c.recombination_electron_ion, 2e-13)
    # mobilities scale as N0/N (the fit's P0/P at fixed T)
    c2 = air.morrow_lowke(20e5, 2 * N_SI)
    assert float(c2.mobility_positive) == pytest.approx(1.17e-4, rel=1e-12)


def test_similarity_in_e_over_n():
    """Townsend coefficients scale as N at fixed E/N (alpha/N, eta2/N depend on E/N only) and
    the three-body eta3 as N^2; drift speed depends on E/N only."""
    c1 = air.morrow_lowke(3e6, N_SI)
    c2 = air.morrow_lowke(6e6, 2 * N_SI)
    assert float(c2.alpha) == pytest.approx(2 * float(c1.alpha), rel=1e-12)
    assert float(c2.eta2) == pytest.approx(2 * float(c1.eta2), rel=1e-12)
    assert float(c2.eta3) == pytest.approx(4 * float(c1.eta3), rel=1e-12)
    assert float(c2.drift_velocity) == pytest.approx(float(c1.drift_velocity), rel=1e-12)


def test_analytic_model_check_values():
    """docs/physics/air.md section 2: at 5 MV/m mu = 0.04348, v = 2.174e5, D = 0.1299, alpha - eta =
    1.960e4 1/m; alpha = eta at 2.372 MV/m (rtol 1e-3)."""
    c = air.analytic_air(5e6)
    assert float(c.mobility) == pytest.approx(0.04348, rel=1e-3)
    assert float(c.drift_velocity) == pytest.approx(2.174e5, rel=1e-3)
    assert float(c.diffusion) == pytest.approx(0.1299, rel=1e-3)
    assert float(c.alpha - c.eta) == pytest.approx(1.960e4, rel=1e-3)
    assert air.breakdown_field(air.N1_ANALYTIC, "analytic", (1e6, 5e6)) == pytest.approx(2.372e6, rel=1e-3)


def test_finite_at_zero_field_and_gradients():
    """E = 0 gives finite coefficients and finite gradients (floored E/N with where)."""
    def f(e):
        c = air.morrow_lowke(e, N_SI)
        return c.alpha + c.eta + c.diffusion + c.drift_velocity + c.mobility_electron

    assert np.isfinite(float(f(0.0)))
    g = jax.grad(f)(0.0)
    assert np.isfinite(float(g))
    g = jax.vmap(jax.grad(f))(jnp.array([1e5, 1e6, 3e6, 1e7]))
    assert np.all(np.isfinite(np.asarray(g)))
    ga = jax.grad(lambda e: air.analytic_air(e).alpha)(0.0)
    assert np.isfinite(float(ga))


def test_float32_safe():
    """float32 inputs give float32, finite results equal to float64 to 2e-5 wherever the
    float64 value is above 1e-30 (alpha below that underflows float32 to 0, harmlessly)."""
    e = np.geomspace(1e5, 2e7, 40)
    c32 = air.morrow_lowke(jnp.asarray(e, jnp.float32), jnp.float32(N_SI))
    c64 = air.morrow_lowke(e, N_SI)
    for name in ("drift_velocity", "diffusion", "alpha", "eta2", "eta3"):
        a = np.asarray(getattr(c32, name))
        b = np.asarray(getattr(c64, name))
        assert a.dtype == np.float32
        assert np.all(np.isfinite(a)), name
        big = b > 1e-30
        np.testing.assert_allclose(a[big], b[big], rtol=2e-5, err_msg=name)


def test_breakdown_bad_model():
    with pytest.raises(ValueError, match="model"):
        air.breakdown_field(model="nope")
