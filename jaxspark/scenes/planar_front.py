"""Planar ionisation fronts in air (``planar-front``): electrons (drift + diffusion, local field
approximation), immobile positive and negative ions, ionisation and attachment from the
mechanism, space charge on, in the 1-D slab geometry (sheets, exact Gauss field).

The applied field points along -x for ``polarity="negative"`` (electrons drift to +x, the
negative front runs with them) and along +x for ``"positive"`` (electrons drift to -x, the front
runs against them): both fronts move to +x. The negative front starts from a Gaussian seed of
neutral plasma at ``x_seed``. The positive front starts from an anode layer (ion sheets carrying
sigma = eps0 E+ at the left end, E+/2 applied, so that the field is 0 behind it and E+ ahead),
a plasma layer, and graded pre-ionisation n0 ~ exp(-x / l), l = ``background_length`` (default
2 / alpha_eff): it moves at v = nu l - v_d + D / l, the speed at which exp(-(x - v t) / l)
solves n_t = D n_xx + v_d n_x + nu n (a uniform background, l = inf, grows everywhere at once
and has no front); its sheets are kernel-smeared. Ahead of a negative front the field is the applied one,
E+ = ``field``, and the pulled front moves at v* = v_d(E+) + 2 sqrt(D(E+) nu(E+)) with
nu = (alpha - eta) v_d (Ebert, van Saarloos and Caroli, PRE 55, 1530 (1997)); from a steep seed
v(t) = v* - 3 / (2 lambda* t), lambda* = sqrt(nu / D) (Ebert and van Saarloos, Physica D 146, 1
(2000)). ``particles_per_efold`` = 1 / (lambda* spacing) sets the electron lattice.

Observable ``front_position`` [m]: the largest x where the electron density (SPH scatter density
at the electron sheets) crosses half its maximum, linearly interpolated between sheets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .. import units
from ..scene import ExternalField, Gas, ParticleSpecies, Safety, Scene, Solver, Transport
from ..state import make_state
from . import register

__all__ = ["FrontSeed", "FrontPosition", "front_density", "leading_edge", "planar_front",
           "MECHANISMS", "POLARITIES"]

MECHANISMS = ("air_analytic", "air_morrow_lowke")
POLARITIES = ("negative", "positive")
SPECIES = ("e", "M+", "M-")
#: smallest count per sheet relative to the seed's peak: grown by e^(nu t) over a run it stays
#: ~1e-200 of the front's density, so it neither pre-ionises nor truncates the leading edge
COUNT_FLOOR = 1e-260


def _lattice(lo, hi, spacing):
    k0 = math.ceil(lo / spacing - 1e-9)
    k1 = math.floor(hi / spacing + 1e-9)
    return np.arange(k0, k1 + 1) * spacing


@dataclass(frozen=True)
class FrontSeed:
    """Sheets on one lattice (spacing [m], aligned at x = 0): electrons over ``e_region``, M+ and
    M- over ``ion_region`` ((lo, hi) m). Electron and M+ densities n(x) = peak exp(-(x -
    x_seed)^2 / (2 width^2)) (none for width 0) + n_bg(x) [m^-3] (neutral), with n_bg =
    background (uniform, background_length 0) or background min(1, exp(-(x - x_seed) / l)),
    l = background_length [m] (a plasma layer up to x_seed, then graded); M- empty. ``anode`` = (lo, hi, charge per area C/m^2):
    extra M+ spread evenly over the ion sheets in [lo, hi] (M+ left of the first electron: the anode's only). counts = n spacing per m^2;
    h = h_factor spacing."""

    spacing: float
    x_seed: float
    width: float
    peak: float
    background: float
    e_region: tuple
    ion_region: tuple
    h_factor: float = 1.3
    background_length: float = 0.0
    anode: tuple = ()

    def density(self, x):
        bg = self.background
        if self.background_length > 0:
            bg = bg * np.exp(-np.maximum(x - self.x_seed, 0.0) / self.background_length)
        if self.width <= 0:
            return bg + 0.0 * x
        return self.peak * np.exp(-0.5 * ((x - self.x_seed) / self.width) ** 2) + bg

    def __call__(self, scene: Scene, key):
        xe = _lattice(*self.e_region, self.spacing)
        xi = _lattice(*self.ion_region, self.spacing)
        pos = np.concatenate([xe, xi, xi])[:, None]
        # neutral where there are electrons; the anode layer carries its own charge only
        n_ion = np.where(xi >= xe[0] - 1e-9 * self.spacing, self.density(xi), 0.0) * self.spacing
        if self.anode:
            lo, hi, sigma = self.anode
            at = (xi >= lo - 1e-9 * self.spacing) & (xi <= hi + 1e-9 * self.spacing)
            n_ion = n_ion + np.where(at, sigma / units.ELEMENTARY_CHARGE / max(at.sum(), 1), 0.0)
        counts = np.concatenate([self.density(xe) * self.spacing, n_ion, 0.0 * xi])
        # counts must be > 0: a floor far below anything the front can grow from (e^-600)
        counts = np.maximum(counts, COUNT_FLOOR * max(self.peak, self.background) * self.spacing)
        species = np.concatenate([np.zeros(len(xe)), np.ones(len(xi)), np.full(len(xi), 2)])
        return make_state(pos, counts, geometry=scene.geometry, species=species.astype(np.int32),
                          h=self.h_factor * self.spacing, key=key)


def front_density(state, species: int = 0, kernel: str = "cubic"):
    """(x sorted (N,), density (N,) m^-3, alive-and-of-species mask (N,)) of one species' sheets:
    the SPH scatter density n(x_k) = sum_j c_j W_1(x_k - x_j, h_j) at its own sorted sheets
    (all pairs of that species: O(N_s^2)); masked rows have density 0 and x = +inf."""
    from ..kernels import get_kernel

    K = get_kernel(kernel)
    m = state.alive & (state.species == species)
    x = jnp.where(m, state.positions[:, 0], jnp.inf)
    order = jnp.argsort(x)
    xs, cs, hs, ms = x[order], state.counts[order], state.h[order], m[order]
    xf = jnp.where(ms, xs, 0.0)
    r = jnp.abs(xf[:, None] - xf[None, :])
    w = jnp.where(ms[None, :], K.w(r, hs[None, :], 1), 0.0)
    dens = jnp.where(ms, w @ jnp.where(ms, cs, 0.0), 0.0)
    return xs, dens, ms


@dataclass(frozen=True)
class FrontPosition:
    """Observable ``front_position`` [m]: the largest x at which the species' density crosses
    half its maximum (linear interpolation to the next sheet); sheets at x < x_min [m] (an
    anode layer) take no part."""

    species: int = 0
    name: str = "front_position"
    unit: str = "m"
    x_min: float = -math.inf

    def __call__(self, scene, state):
        xs, n, ok = front_density(state, self.species, scene.solver.sph_kernel)
        ok = ok & (xs >= self.x_min)
        n = jnp.where(ok, n, 0.0)
        half = 0.5 * jnp.max(n)
        above = ok & (n >= half)
        idx = jnp.arange(n.shape[0])
        i = jnp.max(jnp.where(above, idx, -1))
        i = jnp.maximum(i, 0)
        j = jnp.minimum(i + 1, n.shape[0] - 1)
        has_next = ok[j] & (j > i)
        dn = n[i] - n[j]
        frac = jnp.where(has_next & (dn > 0), (n[i] - half) / jnp.where(dn > 0, dn, 1.0), 0.0)
        # a masked next row sits at x = +inf: take it out before the product (double where),
        # or its cotangent 0 * inf poisons d frac with NaN
        xj = jnp.where(has_next, xs[j], xs[i])
        return xs[i] + jnp.where(has_next, frac * (xj - xs[i]), 0.0)


def _coefficients(mechanism, E, N):
    """(|v_d| m/s, D m^2/s, alpha - eta 1/m) of electrons at |E| (V/m) and N (m^-3)."""
    from ..chemistry import air

    if mechanism == "air_analytic":
        c = air.analytic_air(E, N)
        return c.drift_velocity, c.diffusion, c.alpha - c.eta
    c = air.morrow_lowke(E, N)
    return c.drift_velocity, c.diffusion, c.alpha - c.eta


@dataclass(frozen=True)
class LeadingEdge:
    """Linear leading-edge data at the applied field E+ [V/m]: v_d, D, nu = (alpha - eta) v_d,
    v* = v_d + 2 sqrt(D nu), lambda* = sqrt(nu / D) (from the package's coefficients), and the
    electron density behind a negative front n_behind = eps0 / e int_0^E+ (alpha - eta) dE
    [m^-3] (Ebert, van Saarloos and Caroli 1997, D -> 0). With ``background_length`` l > 0 [m]
    (a positive front into pre-ionisation n0 ~ exp(-x / l)): v_graded = nu l - v_d + D / l, the
    speed at which n = A exp(-(x - v t) / l) solves the positive edge's n_t = D n_xx + v_d n_x
    + nu n (electrons drift to -x, the front runs to +x); t is then ignored ("velocity" is
    v_graded)."""

    mechanism: str
    field: float
    gas_density: float
    background_length: float = 0.0

    def __call__(self, scene=None, t=None):  # doubles as the scene's reference(scene, t)
        v, D, a_eff = _coefficients(self.mechanism, self.field, self.gas_density)
        v, D, nu = float(v), float(D), float(a_eff * v)
        Eg = np.linspace(0.0, self.field, 4001)[1:]
        _, _, ag = _coefficients(self.mechanism, Eg, self.gas_density)
        n_minus = units.EPS0 / units.ELEMENTARY_CHARGE * float(np.trapezoid(np.asarray(ag), Eg))
        out = {"drift_velocity": abs(v), "diffusion": D, "nu_eff": nu, "n_behind": n_minus}
        if nu > 0:
            out["v_star"] = abs(v) + 2.0 * math.sqrt(D * nu)
            out["lambda_star"] = math.sqrt(nu / D)
        l = self.background_length
        if l > 0:
            out["background_length"] = l
            out["v_graded"] = nu * l - abs(v) + D / l
            if t is not None:
                out["velocity"] = out["v_graded"]
        elif t is not None and nu > 0 and t > 0:
            out["velocity"] = out["v_star"] - 1.5 / (out["lambda_star"] * t)
        return out


def leading_edge(mechanism: str, field: float, gas_density: float) -> dict:
    """v_d, D, nu_eff, v_star, lambda_star of the leading edge (see :class:`LeadingEdge`)."""
    return LeadingEdge(mechanism, float(field), float(gas_density))()


def _check_choice(name, value, allowed):
    from ..validate import ConfigError

    if value not in allowed:
        raise ConfigError(f"planar-front {name}: got {value!r}; expected one of {list(allowed)}")
    return value


def _mechanism(name: str):
    from ..chemistry import get_mechanism
    from ..validate import ConfigError

    mech = get_mechanism(name)
    missing = [s for s in SPECIES if s not in mech.species_names]
    if missing:
        raise ConfigError(f"planar-front mechanism: {name!r} lacks the scene's species {missing} "
                          f"(the scene carries {list(SPECIES)})")
    rx = [r.name for r in mech.restrict(SPECIES).reactions]
    if not any("ioniz" in r for r in rx):
        raise ConfigError(f"planar-front mechanism: {name!r} has no ionisation reaction among "
                          f"the species {list(SPECIES)} (reactions: {rx})")
    return mech


@register("planar-front")
def planar_front(*, field: float = 1e7, mechanism: str = "air_analytic",
                 polarity: str = "negative", particles_per_efold: float = 2.0,
                 t_end: float = 0.0, seed_width: float = 0.0, seed_peak: float = 0.0,
                 background: float = 0.0, background_length: float = 0.0,
                 coupling: str = "kernel_local", seed: int = 0) -> Scene:
    """Planar ionisation front in air (1-D slab, space charge): negative fronts at the pulled
    speed v* = mu E+ + 2 sqrt(D mu E+ alpha_eff), positive fronts into graded pre-ionisation at
    v = mu E+ (alpha_eff l - 1) + D / l; observable front_position."""
    from ..chemistry.air import N0_MORROW_LOWKE, N1_ANALYTIC
    from ..validate import ConfigError

    fld = float(field)
    if not (math.isfinite(fld) and fld > 0):
        raise ConfigError(f"planar-front field: got {field!r}; expected a finite field > 0 V/m "
                          "(the field ahead of the front)")
    _check_choice("mechanism", mechanism, MECHANISMS)
    _check_choice("polarity", polarity, POLARITIES)
    ppe = float(particles_per_efold)
    if not (math.isfinite(ppe) and ppe > 0):
        raise ConfigError(f"planar-front particles_per_efold: got {particles_per_efold!r}; "
                          "expected a number > 0")
    bl = float(background_length)
    if not (bl >= 0):
        raise ConfigError(f"planar-front background_length: got {background_length!r}; expected "
                          "a length >= 0 m (0: the default, inf: uniform pre-ionisation)")
    mech = _mechanism(mechanism)
    N = N1_ANALYTIC if mechanism == "air_analytic" else N0_MORROW_LOWKE
    edge = leading_edge(mechanism, fld, N)
    if edge["nu_eff"] <= 0:
        raise ConfigError(f"planar-front field: {fld!r} V/m is below the breakdown field of "
                          f"{mechanism!r} (alpha <= eta): no front")
    lam, vs, vd = edge["lambda_star"], edge["v_star"], edge["drift_velocity"]
    tau = 1.0 / edge["nu_eff"]
    # density behind a negative front, eps0/e int_0^E+ alpha_eff dE (Ebert et al. 1997)
    peak = float(seed_peak) if seed_peak else 0.3 * edge["n_behind"]
    sign = -1.0 if polarity == "negative" else 1.0
    x_min = -math.inf
    if polarity == "negative":
        spacing = 1.0 / (lam * ppe)
        # 60 growth times: the relaxation term 3 / (2 lambda* t) is ~1 % of v*
        T = float(t_end) if t_end else 60.0 * tau
        w = float(seed_width) if seed_width else 2.0 / lam
        bg = float(background)
        l_bg = bl if math.isfinite(bl) else 0.0
        margin = 40.0 / lam  # leading-edge room ahead of the front: e^-40 at the last sheet
        x_seed = 8.0 * w
        e_region = (x_seed - 6.0 * w, x_seed + (vs - vd) * T + margin)
        ion_region = (e_region[0], e_region[1] + vd * T + margin)
        anode, E_applied = (), fld
        reference = LeadingEdge(mechanism, fld, N)
    else:
        # electrons drift to -x, away from the front: it needs pre-ionisation ahead. A uniform
        # one grows everywhere at once (no propagating front); a graded one n0 ~ exp(-x / l)
        # gives a front at v = nu l - v_d + D / l (LeadingEdge), forward when alpha_eff l > 1
        alpha = edge["nu_eff"] / vd
        l = bl if bl else 2.0 / alpha
        graded = math.isfinite(l)
        e_fold = l if graded else 2.0 / alpha  # the leading edge's e-folding length
        spacing = e_fold / ppe
        # 30 growth times: the front forms within ~15 (the layer screens, the edge's level
        # sets settle) and then crosses ~ nu t (1 - 1 / (alpha l)) e-folds of the edge
        T = float(t_end) if t_end else 30.0 * tau
        # no Gaussian seed by default: a plasma layer of density seed_peak from the anode to
        # x_seed, then the graded pre-ionisation (background: its density at x_seed)
        w = float(seed_width)
        bg = float(background) if background else peak
        l_bg = l if graded else 0.0
        reference = LeadingEdge(mechanism, fld, N, l_bg)
        v_front = max(reference()["v_graded"], 0.0) if graded else vd
        # the anode: a layer of 2 e-folds at the left end carrying sigma = eps0 E+ of M+, with
        # half the field applied: E = 0 behind it and E+ ahead; nothing leaves the domain, so
        # the field ahead of the front stays E+ - Q(ahead) / eps0 (1-D Gauss)
        anode_hi = 2.0 * e_fold
        anode = (0.0, anode_hi, units.EPS0 * fld)
        E_applied = 0.5 * fld
        x_seed = anode_hi + 3.0 * max(w, e_fold)
        e_region = (anode_hi + spacing, x_seed + (v_front + vd) * T + 12.0 * e_fold)
        ion_region = (0.0, e_region[1])
        x_min = anode_hi + e_fold  # the anode's stopped electrons take no part in the front
    # positive: sheets smeared over the SPH kernel (a bare sheet's field jumps by sigma / eps0,
    # of the order of E+ at these spacings behind the front, and drives electron-ion sheet pairs
    # apart and together); negative: bare sheets (validated against v*)
    field_kernel = None if polarity == "negative" else "cubic"
    dom = ((ion_region[0] - 4.0 * spacing, ion_region[1] + 4.0 * spacing),)
    model = "air_analytic" if mechanism == "air_analytic" else "morrow_lowke"
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS,
                               Transport(motion="drift", mobility=model, diffusion=model))
    pos_ion = ParticleSpecies("M+", +1, 28.85 * units.AMU, Transport(motion="immobile"))
    neg_ion = ParticleSpecies("M-", -1, 32.0 * units.AMU, Transport(motion="immobile"))
    init = FrontSeed(spacing, x_seed, w, peak, bg, e_region, ion_region,
                     background_length=l_bg, anode=anode)
    # about 100 observations over the run (steps ~ T v_d / (cfl spacing)), at most every 10
    n_obs = int(min(10, max(1, T * vd / (0.5 * spacing) / 100)))
    return Scene(
        name="planar-front", geometry="1d", domain=dom, species=(electron, pos_ion, neg_ion),
        initial=init, external=ExternalField.uniform((sign * E_applied,)), space_charge=True,
        chemistry=mech, gas=Gas(number_density=N),
        solver=Solver(field_kernel=field_kernel, chemistry_method="exponential", chemistry_substeps=1,
                      chemistry_coupling=coupling, limit_chemistry=False,
                      # the sheets share one lattice: the kernel placement (validated against
                      # v*) keeps the deposit smooth; a companion would be nearest-sheet
                      product_companion=0.0,
                      safety=Safety(cfl=0.5, diffusion=0.2)),
        t_end=T, observe_every=n_obs, chunk_steps=200, seed=seed,
        reference=reference, observers=(FrontPosition(x_min=x_min),),
        description=f"Planar {polarity} ionisation front in air ({mechanism}), E+ = {fld:g} V/m.",
    )
