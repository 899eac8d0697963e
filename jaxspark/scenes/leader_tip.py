"""The paper's case study: the tip of a leader discharge in air (docs/paper.md section 3).

Axisymmetric (r, z) rings in a 20 cm square (r in [0, 0.2] m, z in [-0.1, 0.1] m); the channel
tip is a negative point charge Q on the axis at (0, 0) in dry air at 1 atm, 300 K
(N = 2.446e25 m^-3); t_end = 1.25e-7 s. The initial state is derived, not given by the paper:
a tip of potential U = 100 kV and surface field E_max = 1.5e7 V/m (Q = -4 pi eps0 U^2 / E_max),
seed electrons n_s = 1e9 m^-3 where E > E_k (alpha = eta), Raether–Meek-capped avalanches along
the radial field screened by their own space charge, E(rho) = (|Q| - e N(rho)) / (4 pi eps0
rho^2), and model particles sampled from the resulting charge density with the central charge
refitted to the field (``fit_central_charge``).

Models (``model``): ``"net"`` (default, n = 46) is the paper's one species of net-charge particles
moving with momentum (eq. 2, drag to the gas, ion charge-to-mass ratio) and energy (eq. 3); the
run stops at a steady state (power against collisional loss, mean velocity; ``SteadyState``) or
at t_end. ``"multi"`` carries electrons, positive and negative ions with the Morrow–Lowke
mechanism in the local-field approximation.

The full derivation with every number, the choices behind them and what limits them:
docs/scenes/leader_tip.md. Units: SI throughout (CGS only in comparisons with the paper).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import units
from .._checks import err as _err
from ..scene import ExternalField, Gas, ParticleSpecies, Scene, Solver, Transport
from ..state import State, make_state
from ..stop import SteadyState, SteadyStateCheck, steady_state_reached, steady_state_stop
from . import register

__all__ = [
    "TipPhysics",
    "AvalancheZone",
    "avalanche_zone",
    "zone_seed_density",
    "ionisation_radius",
    "tip_from_potential",
    "breakdown_field",
    "target_field",
    "sample_particles",
    "ParticleSample",
    "CentralChargeFit",
    "fit_central_charge",
    "fit_sample_points",
    "tip_unit_field",
    "LeaderTipInitial",
    "SteadyState",
    "SteadyStateCheck",
    "steady_state_reached",
    "steady_state_settings",
    "steady_state_stop",
    "ion_energy_exchange_frequency",
    "leader_tip",
    "state_and_params",
    "DOMAIN",
    "TIP_POSITION",
]

# --- fixed geometry (the paper) --------------------------------------------------------------
DOMAIN = ((0.0, 0.2), (-0.1, 0.1))  # m: r in [0, 20 cm] (axis = left edge), z in [-10, 10] cm
TIP_POSITION = (0.0, 0.0)  # (r, z) m: on the axis at mid-height
SAMPLE_RADIUS = 0.1  # m: particles are placed inside the ball of this radius about the tip
T_END = 1.25e-7  # s (docs/paper.md 3.3)
N_DEFAULT = 46  # model particles (docs/paper.md 3.3, Fig. 3)

# positive-ion mobility of Morrow & Lowke (1997): 2.34 cm^2/(V s) at N0 = 2.5e25 m^-3
_MU_POS_N0 = 2.34e-4  # m^2/(V s)
_N0_ML = 2.5e25  # m^-3
_ION_MASS = 28.85 * units.AMU  # kg: lumped N2+/O2+ (as jaxspark.chemistry.mechanisms "M+", "net")
_GAS_MASS = 28.96 * units.AMU  # kg: mean molecular mass of dry air (78 % N2, 21 % O2, 1 % Ar)


# =============================================================================================
# 1. the tip and the breakdown field
# =============================================================================================
def tip_from_potential(potential: float, max_field: float) -> tuple[float, float]:
    """Tip sphere of potential U [V] with surface field E_max [V/m]: (a = U/E_max [m],
    Q = -4 pi eps0 U^2 / E_max [C]) -- a negative tip."""
    if not (potential > 0) or not math.isfinite(potential):
        raise _err("tip_potential", potential, "a potential > 0 in V")
    if not (max_field > 0) or not math.isfinite(max_field):
        raise _err("tip_max_field", max_field, "a field > 0 in V/m")
    a = potential / max_field
    q = -4.0 * math.pi * units.EPS0 * a * potential
    return a, q


def ionisation_radius(charge, breakdown):
    """r_i = sqrt(|Q| / (4 pi eps0 E_k)) [m]: where the bare point charge's field equals E_k
    (docs/physics/air.md 4.8)."""
    return np.sqrt(np.abs(charge) / (4.0 * np.pi * units.EPS0 * breakdown))


@functools.lru_cache(maxsize=4)
def _gain_fn(gas_density: float):
    """jit-compiled E [V/m] -> (alpha - eta) [1/m] from ``morrow_lowke`` at N (one compile per
    shape instead of one per primitive in eager mode)."""
    from ..chemistry.air import morrow_lowke

    @jax.jit
    def gain(e_field):
        c = morrow_lowke(e_field, gas_density)
        return c.alpha - c.eta

    return gain


@functools.lru_cache(maxsize=16)
def breakdown_field(gas_density: float) -> float:
    """E_k [V/m] where the Morrow-Lowke alpha equals eta (two- plus three-body) at N [m^-3]:
    bisection on [0.04, 0.4] MV/cm x N/N0-scaled bracket to rel 1e-14 (float64; the same root as
    jaxspark.chemistry.air.breakdown_field, tested; no scipy at run time)."""
    with jax.enable_x64(True):
        gain = _gain_fn(float(gas_density))
        scale = float(gas_density) / _N0_ML
        lo, hi = 4e5 * scale, 4e6 * scale  # alpha < eta at lo, alpha > eta at hi (E/N 16-160 Td)
        g_lo = float(gain(jnp.float64(lo)))
        if not (g_lo < 0 < float(gain(jnp.float64(hi)))):
            raise ValueError(f"gas_density: no breakdown field in [{lo:.3g}, {hi:.3g}] V/m "
                             f"for N = {gas_density!r} m^-3")
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if float(gain(jnp.float64(mid))) < 0:
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-14 * hi:
                break
        return 0.5 * (lo + hi)


# =============================================================================================
# 2. the avalanche zone: a radial ODE about the tip
# =============================================================================================
@dataclass(frozen=True)
class TipPhysics:
    """The physical inputs of the initial state (hashable; see the module docstring).

    tip_potential U [V]; tip_max_field E_max [V/m] (surface field of the tip sphere);
    seed_density n_s [m^-3]; raether_meek K_RM (avalanche cap exp(K_RM)); gas_density N
    [m^-3]; screening: include the avalanches' own space charge in the field they see
    (False: the bare tip field, the zeroth-order model); outer_radius: the profile is computed
    from the tip radius a out to this radius [m].
    """

    tip_potential: float = 1.0e5
    tip_max_field: float = 1.5e7
    seed_density: float = 1.0e9
    raether_meek: float = 18.0
    gas_density: float = units.gas_number_density(units.ATM, 300.0)
    screening: bool = True
    outer_radius: float = SAMPLE_RADIUS

    def __post_init__(self):
        tip_from_potential(self.tip_potential, self.tip_max_field)
        for name in ("seed_density", "raether_meek", "gas_density", "outer_radius"):
            v = getattr(self, name)
            if not (float(v) > 0) or not math.isfinite(float(v)):
                raise _err(name, v, "a finite number > 0")
        if not (1.0 <= self.raether_meek <= 40.0):
            raise _err("raether_meek", self.raether_meek, "K_RM in [1, 40] (docs/physics/air.md 4.7: 18-20)")
        a, _ = tip_from_potential(self.tip_potential, self.tip_max_field)
        if not self.outer_radius > 2.0 * a:
            raise _err("outer_radius", self.outer_radius, f"> 2 x the tip radius a = {a!r} m")


class AvalancheZone(NamedTuple):
    """The radial profile about the tip (numpy, SI). Arrays on the grid ``rho`` (m):

    field: |E| with the avalanches' space charge, V/m (towards the tip); field_bare: the bare
    tip field |Q|/(4 pi eps0 rho^2); seeds S, electrons N (crossed rho), ionisations I,
    attachments A: cumulative numbers inside rho; n_pos, n_neg, n_e: densities m^-3 (the
    multi-species snapshot); rho_q: net charge density C/m^3; q_enclosed = e N, C.
    Scalars: charge Q (C, < 0), tip_radius a (m), breakdown E_k (V/m), r_i (bare ionisation
    radius, m), r_edge (where the screened field falls to E_k, m), q_pos: the positive net
    charge in the ball (trapezoid of rho_q > 0, C), q_neg = Q_enc(outer) - q_pos (so q_pos +
    q_neg is exactly the ball's net charge, C), k_bare: the avalanche integral of
    (alpha - eta) from a to r_i in the bare field.
    """

    rho: np.ndarray
    field: np.ndarray
    field_bare: np.ndarray
    seeds: np.ndarray
    electrons: np.ndarray
    ionisations: np.ndarray
    attachments: np.ndarray
    n_pos: np.ndarray
    n_neg: np.ndarray
    n_e: np.ndarray
    rho_q: np.ndarray
    q_enclosed: np.ndarray
    charge: float
    tip_radius: float
    breakdown: float
    r_i: float
    r_edge: float
    q_pos: float
    q_neg: float
    k_bare: float

    def shell_integral(self, density) -> float:
        """integral of density 4 pi rho^2 drho over the grid (trapezoid)."""
        return float(np.trapezoid(np.asarray(density) * 4.0 * np.pi * self.rho**2, self.rho))


def _zone_rhs(rho, y, pars, screening: bool):
    """Right-hand side of the avalanche ODE in y = (S, N, I, A) (see module docstring), pure jnp.

    pars = (|Q| C, E_k V/m, exp(K_RM), n_s m^-3, N m^-3). Returns (dy/drho, |E|); alpha and
    eta from ``jaxspark.chemistry.air.morrow_lowke``.
    """
    from ..chemistry.air import morrow_lowke

    q_abs, e_k, amp, n_s, n_gas = pars
    s, n_el = y[0], y[1]
    q = q_abs - units.ELEMENTARY_CHARGE * n_el if screening else q_abs + 0.0 * n_el
    e_abs = jnp.maximum(units.COULOMB_CONSTANT * q / rho**2, 1.0)
    c = morrow_lowke(e_abs, n_gas)
    alpha, eta = c.alpha, c.eta
    gain = alpha - eta
    zone = (e_abs > e_k) & (gain > 0.0)
    ds = jnp.where(zone, 4.0 * jnp.pi * rho**2 * n_s, 0.0)
    free = gain * n_el
    capped = jnp.minimum(free, (amp - 1.0) * ds)  # Raether-Meek: exp(K_RM) per avalanche
    growth = jnp.where(zone & (n_el >= amp * s * (1.0 - 1e-9)), capped, free)
    safe_gain = jnp.where(zone, gain, 1.0)
    di = jnp.where(zone, growth * alpha / safe_gain, alpha * n_el)
    da = jnp.where(zone, growth * eta / safe_gain, eta * n_el)
    return jnp.stack([ds, ds + growth, di, da]), e_abs


@functools.partial(jax.jit, static_argnames=("screening",))
def _integrate_zone(rho, pars, *, screening: bool):
    """RK4 of dy/drho = rhs(rho, y) over the grid ``rho`` from y = 0 (``lax.scan``), each step
    projected onto the Raether-Meek constraint N <= exp(K_RM) S (an RK4 step across the switch
    overshoots it by up to 1 %); returns y (4, G), dy/drho (4, G) and |E| (G,) on the grid."""
    amp = pars[2]

    def f(r, yy):
        return _zone_rhs(r, yy, pars, screening)[0]

    def step(y, pair):
        r0, r1 = pair
        hh = r1 - r0
        k1 = f(r0, y)
        k2 = f(r0 + 0.5 * hh, y + 0.5 * hh * k1)
        k3 = f(r0 + 0.5 * hh, y + 0.5 * hh * k2)
        k4 = f(r1, y + hh * k3)
        y1 = jnp.maximum(y + hh / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4), 0.0)
        y1 = y1.at[1].set(jnp.minimum(y1[1], amp * y1[0]))
        return y1, y1

    y0 = jnp.zeros((4,), rho.dtype)
    _, ys = jax.lax.scan(step, y0, (rho[:-1], rho[1:]))
    ys = jnp.concatenate([y0[None], ys], axis=0)
    d, e_abs = jax.vmap(lambda r, yy: _zone_rhs(r, yy, pars, screening))(rho, ys)
    return ys.T, d.T, e_abs


@functools.lru_cache(maxsize=32)
def avalanche_zone(physics: TipPhysics = TipPhysics(), n_grid: int = 8001) -> AvalancheZone:
    """Solve the radial avalanche ODE about the tip (cached per ``physics``; float64).

    Integrated outward from the tip radius a to ``physics.outer_radius`` with classical RK4
    (``lax.scan``) on a grid that is geometric near the tip (the capped avalanches switch on
    within a few gain lengths there); densities come from the right-hand side evaluated on the
    grid. The Raether-Meek switch makes the right-hand side non-smooth: refinement converges at
    first order there (tested: 1e-3 relative between n_grid and 2 n_grid).
    """
    a, q = tip_from_potential(physics.tip_potential, physics.tip_max_field)
    q_abs = abs(q)
    e_k = breakdown_field(physics.gas_density)
    r_i = float(ionisation_radius(q, e_k))
    r_out = physics.outer_radius
    n_grid = int(n_grid)
    if n_grid < 101:
        raise _err("n_grid", n_grid, "an integer >= 101")
    u = np.linspace(0.0, 1.0, n_grid)
    rho = a + (r_out - a) * (np.expm1(6.0 * u) / np.expm1(6.0))
    with jax.enable_x64(True):
        pars = jnp.asarray([q_abs, e_k, math.exp(physics.raether_meek), physics.seed_density,
                            physics.gas_density], jnp.float64)
        y, derivs, e_abs = _integrate_zone(jnp.asarray(rho, jnp.float64), pars,
                                           screening=bool(physics.screening))
        y, derivs, e_abs = (np.asarray(v, dtype=float) for v in (y, derivs, e_abs))
        k_bare = _bare_avalanche_integral(q_abs, a, r_i, physics.gas_density)
    shell = 4.0 * np.pi * rho**2
    ds, dn, di, da = derivs
    n_pos = (ds + di) / shell
    attached = da / shell
    below = e_abs < e_k
    r_edge = float(rho[int(np.argmax(below))]) if np.any(below) else float(rho[-1])
    inside = rho <= r_edge
    e = units.ELEMENTARY_CHARGE
    rho_q = e * dn / shell
    q_pos = float(np.trapezoid(np.maximum(rho_q, 0.0) * shell, rho))
    return AvalancheZone(
        rho=rho, field=e_abs, field_bare=units.COULOMB_CONSTANT * q_abs / rho**2,
        seeds=y[0], electrons=y[1], ionisations=y[2], attachments=y[3],
        n_pos=n_pos, n_neg=np.where(inside, attached, 0.0), n_e=np.where(inside, 0.0, attached),
        rho_q=rho_q, q_enclosed=e * y[1], charge=q, tip_radius=a, breakdown=e_k, r_i=r_i,
        r_edge=r_edge,
        q_pos=q_pos, q_neg=float(e * y[1, -1]) - q_pos,
        k_bare=float(k_bare),
    )


def _bare_avalanche_integral(q_abs: float, r0: float, r1: float, gas_density: float) -> float:
    """K = integral_{r0}^{r1} (alpha - eta)(|Q| / (4 pi eps0 rho^2)) drho (Gauss-Legendre, 2 x
    400 nodes on two halves; float64)."""
    if not r1 > r0:
        return 0.0
    gain = _gain_fn(float(gas_density))
    x, w = np.polynomial.legendre.leggauss(400)
    total = 0.0
    for lo, hi in ((r0, 0.5 * (r0 + r1)), (0.5 * (r0 + r1), r1)):
        r = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
        g = np.asarray(gain(jnp.asarray(units.COULOMB_CONSTANT * q_abs / r**2)))
        total += 0.5 * (hi - lo) * float(np.sum(w * g))
    return total


def target_field(points, zone: AvalancheZone, tip=TIP_POSITION):
    """The initial field (M, 2) [V/m] at (r, z) points: (Q + Q_enc(rho)) (x - x_tip) /
    (4 pi eps0 rho^3), Q_enc(rho) = e N(rho) (Gauss's law for the spherical profile)."""
    x = np.asarray(points, dtype=float)
    d = x - np.asarray(tip, dtype=float)
    rho = np.sqrt(np.sum(d * d, axis=1))
    q_enc = np.interp(rho, zone.rho, zone.q_enclosed, left=0.0, right=zone.q_enclosed[-1])
    rho_safe = np.where(rho > 0, rho, 1.0)
    return (units.COULOMB_CONSTANT * (zone.charge + q_enc) / rho_safe**3)[:, None] * d


# =============================================================================================
# 3. model particles
# =============================================================================================
class ParticleSample(NamedTuple):
    """Sampled model particles: positions (n, 2) (r, z) m; species (n,) int; counts (n,) (signed
    elementary charges for the net model, entities otherwise); charges (n,) C; h (n,) m;
    model_density (n,) m^-3 (N_model at each particle)."""

    positions: jax.Array
    species: jax.Array
    counts: jax.Array
    charges: jax.Array
    h: jax.Array
    model_density: jax.Array


def _ball_cdf(zone: AvalancheZone, weight: np.ndarray):
    """Cumulative integral of weight 4 pi rho^2 drho (trapezoid), and its total."""
    f = np.maximum(np.asarray(weight, dtype=float), 0.0) * 4.0 * np.pi * zone.rho**2
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(zone.rho))])
    return cdf, float(cdf[-1])


@jax.jit
def _place(key, table, rho_grid, cdf, w_grid, totals, n_per, tip_z):
    """Place particles by inverse CDF: particle k of species table[k] gets rho from that
    species' tabulated CDF ``cdf[s]`` (S, G; searchsorted + linear interpolation inside the
    cell, so flat stretches of zero weight are never drawn) and cos(theta) uniform in
    [-1, 1]; (r, z) = (rho sin(theta), tip_z + rho cos(theta)) -- the ring-volume-weighted
    (2 pi r) sampling of the (r, z) half plane. Returns positions (n, 2), rho (n,) and the
    model-particle density N_model = n_s w_s(rho) / total_s (n,) m^-3."""
    n = table.shape[0]
    k_rho, k_mu = jax.random.split(key)
    u = jax.random.uniform(k_rho, (n,), dtype=rho_grid.dtype)
    mu = 2.0 * jax.random.uniform(k_mu, (n,), dtype=rho_grid.dtype) - 1.0
    c = cdf[table]  # (n, G), normalised to [0, 1]
    g = rho_grid.shape[0]
    idx = jax.vmap(lambda row, x: jnp.searchsorted(row, x, side="left"))(c, u)
    idx = jnp.clip(idx, 1, g - 1)
    c_lo = jnp.take_along_axis(c, (idx - 1)[:, None], axis=1)[:, 0]
    c_hi = jnp.take_along_axis(c, idx[:, None], axis=1)[:, 0]
    frac = jnp.clip((u - c_lo) / jnp.where(c_hi > c_lo, c_hi - c_lo, 1.0), 0.0, 1.0)
    rho = rho_grid[idx - 1] + frac * (rho_grid[idx] - rho_grid[idx - 1])
    r = rho * jnp.sqrt(jnp.maximum(1.0 - mu * mu, 0.0))
    z = tip_z + rho * mu
    w_here = jax.vmap(lambda wr, x: jnp.interp(x, rho_grid, wr))(w_grid[table], rho)
    n_model = n_per[table] * w_here / totals[table]
    return jnp.stack([r, z], axis=1), rho, n_model


def _split_counts(totals: np.ndarray, n: int) -> np.ndarray:
    """Particles per species in proportion to ``totals``, at least one per present species
    (largest-remainder rounding); sums to n."""
    present = totals > 0
    if n < int(present.sum()):
        raise _err("n", n, f"at least {int(present.sum())} (one particle per species present)")
    share = np.where(present, totals / totals[present].sum(), 0.0) * n
    m = np.where(present, np.maximum(1, np.floor(share)), 0).astype(int)
    while m.sum() > n:
        m[np.argmax(np.where(m > 1, m - share, -np.inf))] -= 1
    while m.sum() < n:
        m[np.argmax(np.where(present, share - m, -np.inf))] += 1
    return m


def zone_seed_density(zone: AvalancheZone) -> np.ndarray:
    """The seed electrons inside the ionisation zone [m^-3] on zone.rho: n_s where E > E_k
    (dS/drho / (4 pi rho^2), docs/scenes/leader_tip.md item 3), 0 elsewhere."""
    d = np.gradient(zone.seeds, zone.rho)
    return np.where(zone.rho <= zone.r_edge, np.maximum(d, 0.0) / (4.0 * np.pi * zone.rho**2), 0.0)


def sample_particles(key, zone: AvalancheZone, n: int, *, model: str = "net",
                     weight: str = "charged", exact_charge: bool = True, h_eta: float = 1.2,
                     tip=TIP_POSITION, zone_electrons: int = 0) -> ParticleSample:
    """Place ``n`` model particles for ``zone`` (see the module docstring, items 6-7).

    model "net": one species (index 0) carrying signed net elementary charges;
    model "multi": species 0 = electrons, 1 = positive ions, 2 = negative ions, n split in
    proportion to their total numbers (at least one particle per species present), each
    placed with its own density as the weight (so all particles of a species carry the same
    count, total_s / n_s). ``zone_electrons`` (multi) of the n are electrons placed inside the
    ionisation zone with the seed density (:func:`zone_seed_density`) as the weight, each
    carrying (its integral) / zone_electrons.
    """
    if int(n) != n or int(n) < 1:
        raise _err("n", n, "an integer >= 1 (number of model particles)")
    n = int(n)
    if model not in ("net", "multi"):
        raise _err("model", model, "'net' or 'multi'")
    if weight not in ("charged", "net"):
        raise _err("weight", weight, "'charged' (n+ + n- + ne, the paper) or 'net' (|rho_q|)")
    if not (h_eta > 0):
        raise _err("h_eta", h_eta, "a number > 0")
    e = units.ELEMENTARY_CHARGE
    f = jnp.result_type(float)
    if model == "net":
        weights = [(zone.n_pos + zone.n_neg + zone.n_e) if weight == "charged"
                   else np.abs(zone.rho_q)]
        per = np.array([n])
    else:
        weights = [zone.n_e, zone.n_pos, zone.n_neg]
        nz = int(zone_electrons)
        if nz < 0 or nz >= n - 2:
            raise _err("zone_electrons", zone_electrons, f"an integer in [0, n - 3] (n = {n})")
        per = _split_counts(np.array([zone.shell_integral(d) for d in weights]), n - nz)
        if nz:
            weights.append(zone_seed_density(zone))
            per = np.concatenate([per, [nz]])
    cdfs, totals = zip(*(_ball_cdf(zone, w) for w in weights))
    totals = np.array(totals)
    if not np.all(totals[per > 0] > 0):
        raise ValueError("weight: the sampling weight integrates to zero; nothing to place")
    safe = np.where(totals > 0, totals, 1.0)
    table = np.repeat(np.arange(len(weights)), per).astype(np.int32)  # population index
    pos, rho, n_model = _place(
        key, jnp.asarray(table), jnp.asarray(zone.rho, f),
        jnp.asarray(np.stack(cdfs) / safe[:, None], f),
        jnp.asarray(np.stack([np.maximum(w, 0.0) for w in weights]), f),
        jnp.asarray(safe, f), jnp.asarray(per, f), jnp.asarray(float(tip[1]), f))
    if model == "net":
        net = jnp.interp(rho, jnp.asarray(zone.rho, f), jnp.asarray(zone.rho_q, f)) / e  # m^-3
        counts = net / n_model
        if exact_charge:
            pos_sum = jnp.sum(jnp.where(counts > 0, counts, 0.0))
            neg_sum = jnp.sum(jnp.where(counts < 0, counts, 0.0))
            scale_p = jnp.where(pos_sum > 0, zone.q_pos / e / jnp.where(pos_sum > 0, pos_sum, 1.0), 1.0)
            scale_n = jnp.where(neg_sum < 0, zone.q_neg / e / jnp.where(neg_sum < 0, neg_sum, 1.0), 1.0)
            counts = jnp.where(counts > 0, counts * scale_p, counts * scale_n)
        charges = e * counts
    else:
        counts = jnp.asarray((totals / np.maximum(per, 1))[table], f)
        charges = e * jnp.asarray(np.array([-1.0, 1.0, -1.0, -1.0])[table], f) * counts
    h = h_eta * n_model ** (-1.0 / 3.0)
    species = np.array([0, 1, 2, 0])[table] if model == "multi" else table
    return ParticleSample(positions=pos, species=jnp.asarray(species, jnp.int32), counts=counts,
                          charges=charges, h=h, model_density=n_model)


# =============================================================================================
# 4. the central charge
# =============================================================================================
def fit_sample_points(zone: AvalancheZone, n_rho: int = 40, n_theta: int = 24,
                      r_max: float = SAMPLE_RADIUS, tip=TIP_POSITION) -> np.ndarray:
    """Polar grid of (r, z) sample points about the tip: rho geometric in [a, r_max],
    theta (from +z) at the midpoints of n_theta equal intervals of [0, pi]. (M, 2) m."""
    rho = np.geomspace(zone.tip_radius * 1.02, r_max * 0.98, n_rho)
    th = (np.arange(n_theta) + 0.5) * np.pi / n_theta
    rr, tt = np.meshgrid(rho, th, indexing="ij")
    return np.stack([(rr * np.sin(tt)).ravel(), (tip[1] + rr * np.cos(tt)).ravel()], axis=1)


def tip_unit_field(points, z_tip: float = TIP_POSITION[1], softening: float = 0.0):
    """Field (M, 2) [V/m] of a 1 C charge on the axis at z_tip in (r, z), softened exactly as the
    step applies the scene's external point charge: ``jaxspark.field.external.point_charge(Q,
    z0, softening)`` (the paper's alpha form x / (|x| (|x|^2 + a^2)) / (4 pi eps0))."""
    from ..field.external import point_charge

    return point_charge(1.0, z_tip, softening).field(jnp.asarray(points), "axisym")


class CentralChargeFit(NamedTuple):
    """Fitted central charge Q_c [C], the Gauss estimate [C], and the field residual at the
    sample points: rel_rms = sqrt(mean(|E_fit - E_target|^2 / |E_target|^2)), rel_max."""

    charge: float
    charge_gauss: float
    rel_rms: float
    rel_max: float
    n_points: int


@functools.lru_cache(maxsize=16)
def _fit_fields(softening: float, kernel: Optional[str], tip_softening: float, z_tip: float):
    """jit-compiled (points, positions, charges, h) -> (particle field, unit tip field) at the
    points, both (M, 2) V/m (settings static, closed over)."""
    from ..field import field_at

    @jax.jit
    def fields(pts, positions, charges, h):
        e_p = field_at(pts, positions, charges, geometry="axisym", softening=softening,
                       kernel=kernel, h=None if kernel is None else h)
        return e_p, tip_unit_field(pts, z_tip, tip_softening)

    return fields


def fit_central_charge(zone: AvalancheZone, positions, charges, h, *, softening: float = 0.0,
                       kernel: Optional[str] = "cubic", tip_softening: float = 0.0,
                       points=None, target=None, tip=TIP_POSITION) -> CentralChargeFit:
    """Least-squares central charge: minimise sum_j w_j |E_p(x_j) + Q_c e_1(x_j) - E_t(x_j)|^2,
    w_j = 1/|E_t(x_j)|^2, with E_p the particles' field (``jaxspark.field.field_at``), e_1 the
    unit tip field and E_t :func:`target_field` (or ``target`` (M, 2) V/m given with
    ``points``). Closed form: Q_c = sum w (E_t - E_p).e_1 / sum w |e_1|^2."""
    pts = fit_sample_points(zone, tip=tip) if points is None else np.asarray(points, dtype=float)
    if target is not None and points is None:
        raise ValueError("target: give the sample points too (points=...)")
    e_t = target_field(pts, zone, tip) if target is None else np.asarray(target, dtype=float)
    if e_t.shape != pts.shape:
        raise ValueError(f"target: expected shape {pts.shape}, got {e_t.shape}")
    fields = _fit_fields(float(softening), kernel, float(tip_softening), float(tip[1]))
    e_p, e_1 = (np.asarray(v, dtype=float) for v in fields(
        jnp.asarray(pts), jnp.asarray(positions), jnp.asarray(charges), jnp.asarray(h)))
    w = 1.0 / np.maximum(np.sum(e_t * e_t, axis=1), 1e-300)
    resid = e_t - e_p
    q_c = float(np.sum(w * np.sum(resid * e_1, axis=1)) / np.sum(w * np.sum(e_1 * e_1, axis=1)))
    err2 = np.sum((e_p + q_c * e_1 - e_t) ** 2, axis=1) * w
    q_gauss = zone.charge + float(zone.q_enclosed[-1]) - float(np.sum(np.asarray(charges)))
    return CentralChargeFit(charge=q_c, charge_gauss=q_gauss, rel_rms=float(np.sqrt(err2.mean())),
                            rel_max=float(np.sqrt(err2.max())), n_points=int(pts.shape[0]))


def steady_state_settings(scene: Scene) -> Optional[SteadyState]:
    """The scene's SteadyState: the first among its setup's stop criteria; None if none."""
    return next((c for c in scene.setup.stop if isinstance(c, SteadyState)), None)


# =============================================================================================
# 6. the scene
# =============================================================================================
@dataclass(frozen=True)
class LeaderTipInitial:
    """Initial-condition builder ``(scene, key) -> State`` (hashable; fields appear in
    Scene.to_dict). ``fit`` is the central-charge fit made for the scene's own seed (filled in by
    :func:`leader_tip`); a different key gives a different sample (refit with
    :func:`fit_central_charge`)."""

    n: int = N_DEFAULT
    model: str = "net"
    weight: str = "charged"
    exact_charge: bool = True
    physics: TipPhysics = field(default_factory=TipPhysics)
    h_eta: float = 1.2
    fitted_charge: float = 0.0
    fit_rel_rms: float = 0.0
    zone_electrons: int = 0
    spare: int = 0

    def sample(self, key) -> ParticleSample:
        return sample_particles(key, avalanche_zone(self.physics), self.n, model=self.model,
                                weight=self.weight, exact_charge=self.exact_charge,
                                h_eta=self.h_eta, zone_electrons=self.zone_electrons)

    def __call__(self, scene: Scene, key) -> State:
        """The sampled particles, then ``spare`` free slots (alive False, counts 0: room for
        spawned reaction products, jaxspark.products)."""
        s = self.sample(key)
        gas = scene.gas
        m = int(self.spare)
        pos, cnt, spc, h = (np.asarray(a) for a in (s.positions, s.counts, s.species, s.h))
        src = np.arange(m) % pos.shape[0]
        alive = np.concatenate([np.ones(pos.shape[0], bool), np.zeros(m, bool)])
        return make_state(np.concatenate([pos, pos[src]]), np.concatenate([cnt, 0.0 * cnt[src]]),
                          geometry="axisym", species=np.concatenate([spc, spc[src]]),
                          temperature=gas.temperature, gas_temperature=gas.temperature,
                          h=np.concatenate([h, h[src]]), alive=alive, key=key)


def state_and_params(scene: Scene, key, params=None):
    """(initial State for ``key``, params with the central charge refitted for that sample).

    The scene's external charge is the fit for the scene's own seed; another key places other
    particles, whose fitted charge Q_c(key) enters through params["log_external"] =
    log(Q_c(key) / Q_c(scene)) -- the same physics as ``leader_tip(seed=...)`` without building
    (and compiling) a new scene per seed (ensembles, convergence studies, vmap over keys).
    """
    init = scene.initial
    if not isinstance(init, LeaderTipInitial):
        raise _err("scene", scene.name, "a leader-tip scene (jaxspark.scenes.get('leader-tip'))")
    sample = init.sample(key)
    zone = avalanche_zone(init.physics)
    fit = fit_central_charge(zone, sample.positions, sample.charges, sample.h,
                             softening=scene.solver.softening, kernel=scene.solver.field_kernel,
                             tip_softening=scene.external.softening)
    params = scene.default_params() if params is None else dict(params)
    params["log_external"] = jnp.asarray(math.log(fit.charge / scene.external.charge),
                                         dtype=jnp.result_type(float))
    state = init(scene, key)
    scene.check_state(state)
    return state, params


def ion_energy_exchange_frequency(mobility: float, gas_mass: float = _GAS_MASS) -> float:
    """nu' = 3 e / (M_g mu) [1/s]: the energy-exchange frequency that makes eq. 3's steady
    state, e E v_d = nu' k_B (T - T_gas) with v_d = mu E, give Wannier's ion temperature
    (3/2) k_B (T - T_gas) = (1/2) M_g v_d^2 (M_g: the neutral's mass; Wannier 1953, the
    momentum-transfer theory of ions drifting in a gas). mobility mu [m^2/(V s)], M_g [kg]."""
    if not (mobility > 0) or not (gas_mass > 0):
        raise _err("mobility", mobility, "a mobility > 0 in m^2/(V s) and a gas mass > 0 in kg")
    return 3.0 * units.ELEMENTARY_CHARGE / (gas_mass * mobility)


def _species(model: str, gas_density: float, motion: str = "momentum") -> tuple:
    mu_pos = _MU_POS_N0 * _N0_ML / gas_density
    if model == "net":
        return (ParticleSpecies("net", charge_number=1, mass=_ION_MASS,
                                transport=Transport(
                                    motion=motion, mobility=mu_pos,
                                    energy_exchange_frequency=ion_energy_exchange_frequency(mu_pos)),
                                signed_counts=True),)
    return (
        ParticleSpecies("e", charge_number=-1, mass=units.ELECTRON_MASS,
                        transport=Transport(motion="drift", mobility="morrow_lowke",
                                            diffusion="morrow_lowke")),
        ParticleSpecies("M+", charge_number=1, mass=_ION_MASS,
                        transport=Transport(motion="drift", mobility="morrow_lowke")),
        ParticleSpecies("M-", charge_number=-1, mass=32.0 * units.AMU,
                        transport=Transport(motion="drift", mobility="morrow_lowke")),
    )


@register("leader-tip")
def leader_tip(*, n: int = N_DEFAULT, seed: int = 0, model: str = "net", t_end: float = T_END,
               tip_potential: float = 1.0e5, tip_max_field: float = 1.5e7,
               seed_density: float = 1.0e9, raether_meek: float = 18.0,
               weight: str = "charged", exact_charge: bool = True, screening: bool = True,
               softening: float = 0.0, field_kernel: str = "cubic", field_method: str = "auto",
               power_rtol: float = 0.05, velocity_rtol: float = 0.02,
               steady_window: float = 1.0e-8, dt_max: float = 0.0,
               motion: str = "momentum", zone_electrons: int = 0) -> Scene:
    """Leader tip in air (the paper's case): negative tip charge, derived avalanche zone, n = 46.

    dt_max [s]: upper bound on the time step; 0 (default) means steady_window / 10, so the
    steady-state test (power balance held over ``steady_window``) sees at least ten steps per
    window. Without it no physical limiter binds for ion-speed net-charge particles and a
    125 ns run would be a single step.
    motion (net model): "momentum" (default; eq. 2 with the ion mass and drag, plus the energy
    equation eq. 3) or "drift" (the local-field limit of eq. 2; with the energy equation).
    zone_electrons (multi): how many of the n particles are seed electrons inside the
    ionisation zone (-1: max(4, n / 20); 0, the default: none, the electrons only outside the
    zone edge). Their avalanches grow at ~6e10 /s near the tip; with zone electrons the
    "kernel_local" coupling books each one's ions on a companion ring with the electron ring's
    own h and position (Solver.product_companion = 0.25), so the charge they make is neutral
    where it forms; consumed reactants come from the companions too. The run still runs away
    (~1.1 ns at n = 60 before the reactant routing, 0.2 ns without companions).
    """
    if model not in ("net", "multi"):
        raise _err("model", model, "'net' (one net-charge species) or 'multi' (e, M+, M-)")
    if motion not in ("momentum", "drift"):
        raise _err("motion", motion, "'momentum' (eq. 2 with inertia and drag) or 'drift'")
    physics = TipPhysics(tip_potential=float(tip_potential), tip_max_field=float(tip_max_field),
                         seed_density=float(seed_density), raether_meek=float(raether_meek),
                         screening=bool(screening))
    gas = Gas(number_density=physics.gas_density, temperature=300.0)
    zone = avalanche_zone(physics)
    if dt_max < 0:
        raise _err("dt_max", dt_max, "a time step bound >= 0 s (0: steady_window / 10)")
    solver = Solver(field_method=field_method, softening=float(softening),
                    field_kernel=None if field_kernel in ("none", "") else field_kernel,
                    dt_max=float(dt_max) if dt_max > 0 else float(steady_window) / 10.0)
    steady = SteadyState(power_rtol=float(power_rtol), velocity_rtol=float(velocity_rtol),
                         window=float(steady_window))
    if model == "multi":
        # products where the reaction happens (spawned from free slots where no carrier is near)
        solver = dataclasses.replace(solver, chemistry_coupling="kernel_local")
    # multi: optional seed electrons inside the ionisation zone (-1: 1 in 20 particles, at least 4), and
    # n / 2 free slots for spawned products (the driver grows them when they run out)
    if int(zone_electrons) != zone_electrons or zone_electrons < -1:
        raise _err("zone_electrons", zone_electrons, "-1 (n / 20, at least 4), 0 (default) or a number of particles")
    zone_e = (max(4, int(n) // 20) if zone_electrons < 0 else int(zone_electrons)) if model == "multi" else 0
    spare = int(n) // 2 if model == "multi" else 0
    if zone_e:  # avalanches: their ions on companion rings with the electron ring's own h
        solver = dataclasses.replace(solver, product_companion=0.25)
    init = LeaderTipInitial(n=int(n), model=model, weight=weight, exact_charge=bool(exact_charge),
                            physics=physics, h_eta=solver.h_eta, zone_electrons=zone_e,
                            spare=spare)
    sample = init.sample(jax.random.PRNGKey(int(seed)))
    if model == "net":
        # No limiter can bind below dt_max here: the dielectric relaxation time of the largest
        # initial charge density and the CFL time of the smallest particle at the ion drift
        # speed in the tip's surface field are both >= 10 dt_max (checked). The step is then
        # fixed at dt_max, which needs no SPH neighbour list: its one cutoff (2 max h, set by
        # the sparsest outer particle, h ~ 4-7 cm) makes it all-pairs, 25e6 pairs at n = 5000
        # (killed for memory) and 96 GB at n = 1e4 on this project's 2-core machine.
        mu = _MU_POS_N0 * _N0_ML / physics.gas_density
        tau_dielectric = units.EPS0 / (float(np.max(np.abs(zone.rho_q))) * mu)
        t_cfl = float(np.min(np.asarray(sample.h))) / (mu * physics.tip_max_field)
        if solver.dt_max <= 0.1 * min(tau_dielectric, t_cfl):
            solver = dataclasses.replace(solver, dt_fixed=solver.dt_max)
    tip_soft = 0.1 * zone.tip_radius
    fit = fit_central_charge(zone, sample.positions, sample.charges, sample.h,
                             softening=solver.softening, kernel=solver.field_kernel,
                             tip_softening=tip_soft)
    init = LeaderTipInitial(n=init.n, model=model, weight=weight, exact_charge=init.exact_charge,
                            physics=physics, h_eta=init.h_eta,
                            fitted_charge=fit.charge, fit_rel_rms=fit.rel_rms,
                            zone_electrons=zone_e, spare=spare)
    return Scene(
        name="leader-tip",
        geometry="axisym",
        domain=DOMAIN,
        species=_species(model, physics.gas_density, motion),
        initial=init,
        gas=gas,
        external=ExternalField.point_charge(fit.charge, TIP_POSITION, softening=tip_soft),
        space_charge=True,
        energy=model == "net",  # multi: local-field approximation (Joule heat to the gas)
        observe_every=1,  # one observables row per step: the steady-state window sees each
        chunk_steps=10,  # stop criteria checked (and frames written) every 10 steps
        chemistry="air_morrow_lowke" if model == "multi" else None,  # net: no reactions change it
        solver=solver,
        t_end=float(t_end),
        seed=int(seed),
        stop=(steady,),
        plot_observables=(("power", "power drawn from the field"),
                          ("collisional_loss", "power lost to the gas"),
                          ("mean_velocity", "mean particle velocity"),
                          ("n_alive", "model particles alive"),
                          ("net_charge", "net charge in the domain"),
                          ("dt", "time step")),
        plot_references=(("distance", float(zone.tip_radius), "tip radius a"),
                         ("distance", float(zone.r_edge), "ionisation-zone edge"),
                         ("field", float(zone.breakdown), "breakdown field E_k")),
        description=("Tip of a negative leader in dry air (1 atm, 300 K), axisymmetric 20 cm box; "
                     f"tip U = {physics.tip_potential:.3g} V, Q_c = {fit.charge:.4g} C fitted to "
                     f"the avalanche-zone field; {n} {model} particles."),
    )
