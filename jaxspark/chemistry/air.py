"""Dry-air electron and ion data: the Morrow–Lowke (1997) fits and the analytic model.

Everything here is SI in and out: E = |E| in V/m, N (gas number density) in m^-3, speeds in
m/s, diffusion in m^2/s, Townsend coefficients in 1/m, mobilities in m^2/(V s), two-body rate
coefficients in m^3/s. Arrays broadcast; every function is pure, jit/vmap/grad-able and safe in
float32 (the fits are written in E/N in Td, so no intermediate leaves the float32 range).
``morrow_lowke`` is C2 in E/N: the published branch switches are blended over narrow windows
(BLEND_WINDOWS; within 0.5 % of the fit, half the step at its two steps: docs/coefficients.md);
``morrow_lowke_raw`` is the fit as published.

Sources
-------
- Morrow R and Lowke J J 1997 J. Phys. D 30 614, appendix (dry air; cross-checked with
  chombo-discharge's Morrow–Lowke model). The fits are given in x = E/N in V cm^2, speeds in
  cm/s; here they are rewritten with td = E/N in Td (x = 1e-17 td):

  ===================================  ==========================================  =========
  |W_e| (cm/s)                         6.87e22 x + 3.38e4                          x <= 2.6e-17
                                       7.2973e21 x + 1.63e6                        x <= 1e-16
                                       1.03e22 x + 1.3e6                           x <= 2e-15
                                       7.4e21 x + 7.1e6                            x > 2e-15
  alpha/N (cm^2)                       6.619e-17 exp(-5.593e-15 / x)               x <= 1.5e-15
                                       2.0e-16 exp(-7.248e-15 / x)                 x > 1.5e-15
  eta2/N (cm^2)                        max(6.089e-4 x - 2.893e-19, 0)              x <= 1.05e-15
                                       8.889e-5 x + 2.567e-19                      x > 1.05e-15
  eta3/N^2 (cm^5)                      4.7778e-59 x^-1.2749   (x floored)
  D_e (cm^2/s)                         0.3341e9 x^0.54069 |W_e| / E   (E in V/cm)
  positive-ion drift (cm/s)            2.34 E (N0/N)
  negative-ion drift (cm/s)            2.7 E (N0/N) for x > 5e-16, 1.86 E (N0/N) otherwise
  e-ion, ion-ion recombination         2.0e-7 cm^3/s each
  ===================================  ==========================================  =========

  N0 = 2.5e19 cm^-3 (the fits' reference density). Sources disagree on which negative-ion
  mobility branch is which; the assignment above is the one in Morrow & Lowke's appendix as
  quoted by chombo-discharge.
- Analytic model (Bagheri et al. 2018 PSST 27 095002; Dutton for drift and diffusion,
  Hartmann for the effective ionisation), given at 1 bar and 300 K (N1 = 1e5 Pa / (k_B 300 K)):
  mu_e = 2.3987 E^-0.26, D_e = 4.3628e-3 E^0.22, alpha = (1.1944e6 + 4.3666e26 / E^3)
  exp(-2.73e7 / E), eta = 340.75 1/m. jaxspark extends it to other densities by E/N
  similarity (E -> E N1/N; mu, D scale as N1/N; alpha, eta as N/N1); at N = N1 it is exact.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import jax.numpy as jnp

from ..units import K_BOLTZMANN, TOWNSEND

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Float

# --- reference densities ---------------------------------------------------------------------
N0_MORROW_LOWKE = 2.5e25  # m^-3 (2.5e19 cm^-3), reference density of the Morrow–Lowke fits
N1_ANALYTIC = 1e5 / (K_BOLTZMANN * 300.0)  # m^-3, 1 bar and 300 K (analytic model)

# Smallest E/N (Td) used where a fit diverges as E/N -> 0 (eta3 ~ x^-1.27, W/E ~ 1/E).
TD_FLOOR = 1e-3

# Recombination coefficients (Morrow & Lowke 1997): 2e-7 cm^3/s = 2e-13 m^3/s.
BETA_ELECTRON_ION = 2.0e-13  # m^3/s
BETA_ION_ION = 2.0e-13  # m^3/s


def reduced_field(E: Float[ArrayLike, "*s"], N: Float[ArrayLike, "*s"]) -> Float[Array, "*s"]:
    """E/N in Td from |E| (V/m) and N (m^-3); float32-safe (never forms E/N in V m^2)."""
    E = jnp.abs(jnp.asarray(E))
    N = jnp.asarray(N)
    return E / (N * TOWNSEND)


def _floor(td, floor=TD_FLOOR):
    """max(td, floor) written with where so the gradient below the floor is exactly zero."""
    return jnp.where(td > floor, td, floor)


# --- joins of the fits' branches -----------------------------------------------------------
# The published fits switch branch with a kink (or a small step) in E/N. The smooth model
# (default) replaces each switch by a C2 blend (1 - s) left + s right, s the smootherstep
# 6 t^5 - 15 t^4 + 10 t^3 of t = (ln td - ln lo) / (ln hi - ln lo) on a window [lo, hi] in Td;
# outside the windows it is the published fit exactly. Windows (Td) and the largest relative
# deviation from the published fit inside them are in docs/coefficients.md and BLEND_WINDOWS.
BLEND_HALF_WIDTH = 0.03  # half-width of the symmetric windows, in ln(E/N)
_CLAMP_WIDTH = 2e-3  # width in ln(E/N) of the one-sided window above the eta2 zero crossing
_TD_ETA2_ZERO = 2.893e-23 / 6.089e-25  # Td, zero of the low eta2 branch (47.511 Td)


def _window(td0, half=BLEND_HALF_WIDTH):
    return (td0 * math.exp(-half), td0 * math.exp(half))


# name -> (lo, hi) in Td; the published fit switches at the geometric centre of each window,
# except eta2_clamp, whose window starts at the zero of the low branch (eta2 = 0 below it)
BLEND_WINDOWS = {
    "drift_2.6Td": _window(2.6),
    "drift_10Td": _window(10.0, 2 * BLEND_HALF_WIDTH),  # wider: keeps |W_e| increasing across the step
    "drift_200Td": _window(200.0),
    "alpha_150Td": _window(150.0),
    "eta2_clamp": (_TD_ETA2_ZERO, _TD_ETA2_ZERO * math.exp(_CLAMP_WIDTH)),
    "eta2_105Td": _window(105.0),
    "mobility_negative_50Td": _window(50.0),
}
# published switch points (Td): the branch on the left holds up to and including td0
_SWITCH = {"drift_2.6Td": 2.6, "drift_10Td": 10.0, "drift_200Td": 200.0, "alpha_150Td": 150.0,
           "eta2_clamp": _TD_ETA2_ZERO, "eta2_105Td": 105.0, "mobility_negative_50Td": 50.0}


def _join(td, name, left, right, published):
    """Branch ``left`` below the switch and ``right`` above: the published switch
    (``published=True``) or the C2 smootherstep blend over BLEND_WINDOWS[name] (ln E/N)."""
    if published:
        return jnp.where(td <= _SWITCH[name], left, right)
    lo, hi = BLEND_WINDOWS[name]
    t = (jnp.log(_floor(td)) - math.log(lo)) / math.log(hi / lo)
    t = jnp.clip(t, 0.0, 1.0)
    s = t * t * t * (t * (6.0 * t - 15.0) + 10.0)
    return (1.0 - s) * left + s * right


# --- Morrow–Lowke fits, in td = E/N [Td] --------------------------------------------------
def _ml_drift_cm_s(td, published=False):
    """|W_e| in cm/s (x = 1e-17 td)."""
    w = _join(td, "drift_200Td", 1.03e5 * td + 1.3e6, 7.4e4 * td + 7.1e6, published)
    w = _join(td, "drift_10Td", 7.2973e4 * td + 1.63e6, w, published)
    return _join(td, "drift_2.6Td", 6.87e5 * td + 3.38e4, w, published)


def _ml_alpha_m(td, n_rel, published=False):
    """alpha in 1/m at N = n_rel N0: (alpha/N in m^2, the cm^2 fit x 1e-4) x N. The prefactor
    is multiplied before the exponential so float32 keeps alpha down to ~1e-38 1/m."""
    t = _floor(td)
    return _join(
        td, "alpha_150Td",
        (6.619e-21 * N0_MORROW_LOWKE) * n_rel * jnp.exp(-559.3 / t),
        (2.0e-20 * N0_MORROW_LOWKE) * n_rel * jnp.exp(-724.8 / t),
        published,
    )


def _ml_eta2_over_n_m2(td, published=False):
    """Two-body attachment eta2/N in m^2; zero below td = 47.511 (the low branch's zero)."""
    low = 6.089e-25 * td - 2.893e-23
    low = _join(td, "eta2_clamp", jnp.zeros_like(low), low, published)
    if published:
        low = jnp.where(low > 0.0, low, 0.0)
    return _join(td, "eta2_105Td", low, 8.889e-26 * td + 2.567e-23, published)


def _ml_mobility_negative(td, n_rel, published=False):
    """Negative-ion mobility in m^2/(V s): 1.86e-4 (N0/N) up to 50 Td, 2.7e-4 (N0/N) above."""
    one = jnp.ones_like(td)
    return _join(td, "mobility_negative_50Td", 1.86e-4 * one, 2.7e-4 * one, published) / n_rel


# eta3/N^2 = 4.7778e-59 cm^5 x^-1.2749 with x = 1e-17 td; in m^5: x 1e-10.
_ETA3_PREF = 4.7778e-59 * 1e-10 * (1e-17) ** -1.2749  # m^5 at td = 1
_ETA3_PREF_NREF = _ETA3_PREF * N0_MORROW_LOWKE**2  # 1/m at td = 1, N = N0


def _ml_eta3_m(td, n_rel):
    """Three-body attachment eta3 in 1/m at density N = n_rel N0 (td floored)."""
    return _ETA3_PREF_NREF * _floor(td) ** -1.2749 * n_rel * n_rel


class MorrowLowkeCoefficients(NamedTuple):
    """Morrow–Lowke electron and ion coefficients at (E, N); all SI.

    drift_velocity: |W_e| m/s (electrons drift against E); diffusion: D_e m^2/s;
    alpha, eta2, eta3, eta = eta2 + eta3: 1/m; mobility_electron = |W_e|/E m^2/(V s) (E floored
    at TD_FLOOR); mobility_positive, mobility_negative m^2/(V s);
    recombination_electron_ion, recombination_ion_ion m^3/s; reduced_field Td.
    """

    drift_velocity: object
    diffusion: object
    alpha: object
    eta2: object
    eta3: object
    eta: object
    mobility_electron: object
    mobility_positive: object
    mobility_negative: object
    recombination_electron_ion: object
    recombination_ion_ion: object
    reduced_field: object

    @property
    def ionization_frequency(self):
        """nu_i = alpha |W_e|  [1/s]."""
        return self.alpha * self.drift_velocity

    @property
    def attachment_frequency(self):
        """nu_a = (eta2 + eta3) |W_e|  [1/s]."""
        return self.eta * self.drift_velocity

    @property
    def effective_ionization_frequency(self):
        """nu_eff = (alpha - eta) |W_e|  [1/s]."""
        return (self.alpha - self.eta) * self.drift_velocity


def morrow_lowke(E: Float[ArrayLike, "*s"], N: Float[ArrayLike, "*s"] = N0_MORROW_LOWKE, *,
                 published: bool = False) -> MorrowLowkeCoefficients:
    """Morrow–Lowke (1997) dry-air coefficients at |E| (V/m) and gas density N (m^-3).

    Returns a MorrowLowkeCoefficients (SI). Default: the smooth (C2 in E/N) model, equal to
    the published fit outside the BLEND_WINDOWS and within the bounds of docs/coefficients.md
    inside them; ``published=True`` (or :func:`morrow_lowke_raw`): the fit as published, with
    its kinks and steps. E may be 0: every output stays finite (the E/N used by the diverging
    eta3 and by D_e = ... |W_e|/E is floored at TD_FLOOR Td, with a zero gradient below the
    floor).
    """
    E = jnp.abs(jnp.asarray(E, dtype=jnp.result_type(E, float)))
    N = jnp.asarray(N, dtype=E.dtype)
    td = reduced_field(E, N)
    n_rel = N / N0_MORROW_LOWKE
    w = 1e-2 * _ml_drift_cm_s(td, published)  # m/s
    alpha = _ml_alpha_m(td, n_rel, published)
    eta2 = _ml_eta2_over_n_m2(td, published) * N
    eta3 = _ml_eta3_m(td, n_rel)
    tdf = _floor(td)
    # W/E with E floored (E_f = tdf * 1e-21 * N); D_e = 0.3341e9 x^0.54069 W/E, x = 1e-17 td
    mob_e = w / (tdf * (TOWNSEND * N))
    diff = 0.3341e9 * (1e-17 * tdf) ** 0.54069 * mob_e
    mob_p = 2.34e-4 / n_rel
    mob_n = _ml_mobility_negative(td, n_rel, published)
    beta = jnp.full_like(td, BETA_ELECTRON_ION)
    return MorrowLowkeCoefficients(
        drift_velocity=w,
        diffusion=diff,
        alpha=alpha,
        eta2=eta2,
        eta3=eta3,
        eta=eta2 + eta3,
        mobility_electron=mob_e,
        mobility_positive=mob_p,
        mobility_negative=mob_n,
        recombination_electron_ion=beta,
        recombination_ion_ion=jnp.full_like(td, BETA_ION_ION),
        reduced_field=td,
    )


def morrow_lowke_raw(E, N=N0_MORROW_LOWKE) -> MorrowLowkeCoefficients:
    """The Morrow–Lowke (1997) fits exactly as published (branch switches with kinks and steps
    in E/N); ``morrow_lowke(E, N, published=True)``. For comparison with literature values."""
    return morrow_lowke(E, N, published=True)


# --- internal helpers used by the rate laws (scaled: td in Td, n_rel = N / N0_MORROW_LOWKE)
def ml_frequencies_per_ns(td, n_rel):
    """(nu_i, nu_a2, nu_a3) in 1/ns from td (Td) and n_rel = N/N0; float32-safe."""
    w_cm_ns = 1e-9 * _ml_drift_cm_s(td)  # cm/ns
    # alpha/N [cm^2] * N [cm^-3] = 1/cm; N [cm^-3] = 2.5e19 n_rel
    n_cm3 = 2.5e19 * n_rel
    a_cm = 1e-2 * _ml_alpha_m(td, n_rel)
    e2_cm = (1e4 * _ml_eta2_over_n_m2(td)) * n_cm3
    e3_cm = 1e-2 * _ml_eta3_m(td, n_rel)
    return a_cm * w_cm_ns, e2_cm * w_cm_ns, e3_cm * w_cm_ns


def ml_drift_m_per_ns(td):
    """|W_e| in m/ns."""
    return 1e-11 * _ml_drift_cm_s(td)


# --- analytic model (docs/physics/air.md section 2) -----------------------------------------------------
class AnalyticAirCoefficients(NamedTuple):
    """Analytic-model coefficients (SI): mobility m^2/(V s), drift_velocity m/s, diffusion
    m^2/s, alpha and eta 1/m, reduced_field Td."""

    mobility: object
    drift_velocity: object
    diffusion: object
    alpha: object
    eta: object
    reduced_field: object

    @property
    def effective_ionization_frequency(self):
        """(alpha - eta) mu E  [1/s]."""
        return (self.alpha - self.eta) * self.drift_velocity


_E_MIN_ANALYTIC = 1.0  # V/m, floor for the E^-0.26 and 1/E^3 terms
_CBRT_43666 = 4.3666e26 ** (1.0 / 3.0)  # so 4.3666e26 / E^3 = (c / E)^3 stays in float32


def _analytic_at_n1(E1):
    """Analytic model at N1 for the equivalent field E1 = E N1/N (V/m, floored)."""
    E1 = jnp.where(E1 > _E_MIN_ANALYTIC, E1, _E_MIN_ANALYTIC)
    mu = 2.3987 * E1**-0.26
    dif = 4.3628e-3 * E1**0.22
    # 4.3666e26 / E^3 written as (7.5826e8 / E)^3 to stay inside the float32 range
    alpha = (1.1944e6 + (_CBRT_43666 / E1) ** 3) * jnp.exp(-2.73e7 / E1)
    return mu, dif, alpha


def analytic_air(E: Float[ArrayLike, "*s"], N: Float[ArrayLike, "*s"] = N1_ANALYTIC) -> AnalyticAirCoefficients:
    """Analytic air model (Bagheri et al. 2018) at |E| (V/m) and N (m^-3), SI out.

    Exact at N = N1 (1 bar, 300 K); other N by E/N similarity (see the module docstring).
    """
    E = jnp.abs(jnp.asarray(E, dtype=jnp.result_type(E, float)))
    N = jnp.asarray(N, dtype=E.dtype)
    n_rel = N / N1_ANALYTIC
    E1 = E / n_rel
    mu1, d1, a1 = _analytic_at_n1(E1)
    mu = mu1 / n_rel
    return AnalyticAirCoefficients(
        mobility=mu,
        drift_velocity=mu * E,
        diffusion=d1 / n_rel,
        alpha=a1 * n_rel,
        eta=340.75 * n_rel + 0.0 * E,
        reduced_field=reduced_field(E, N),
    )


def analytic_frequencies_per_ns(td, n_rel_ml):
    """(nu_i, nu_a) of the analytic model in 1/ns from td (Td) and n_rel_ml = N/N0_ML."""
    n_rel = n_rel_ml * (N0_MORROW_LOWKE / N1_ANALYTIC)  # N / N1
    E1 = td * (TOWNSEND * N1_ANALYTIC)  # V/m at N1 with the same E/N
    mu1, _, a1 = _analytic_at_n1(E1)
    v_m_ns = 1e-9 * mu1 * jnp.where(E1 > _E_MIN_ANALYTIC, E1, _E_MIN_ANALYTIC)
    return a1 * n_rel * v_m_ns, 340.75 * n_rel * v_m_ns


def analytic_drift_m_per_ns(td):
    """Analytic-model drift speed mu E in m/ns (depends on E/N only)."""
    E1 = td * (TOWNSEND * N1_ANALYTIC)
    mu1, _, _ = _analytic_at_n1(E1)
    return 1e-9 * mu1 * jnp.where(E1 > _E_MIN_ANALYTIC, E1, _E_MIN_ANALYTIC)


def breakdown_field(N=N0_MORROW_LOWKE, model: str = "morrow_lowke", bracket=(1e6, 1e7)) -> float:
    """Field (V/m) where alpha = eta (host function, scipy brentq; float64)."""
    from scipy.optimize import brentq
    import numpy as np

    if model == "morrow_lowke":
        f = lambda e: float(np.asarray((lambda c: c.alpha - c.eta)(morrow_lowke(e, N))))  # noqa: E731
    elif model == "analytic":
        f = lambda e: float(np.asarray((lambda c: c.alpha - c.eta)(analytic_air(e, N))))  # noqa: E731
    else:
        raise ValueError(f"model: expected 'morrow_lowke' or 'analytic', got {model!r}")
    return float(brentq(f, bracket[0], bracket[1], xtol=1e-6, rtol=1e-12))
