"""Validation scenes with analytic answers: ``gaussian-drift``, ``dielectric-relaxation``,
``avalanche`` (registered in jaxspark.scenes). Each has ``scene.analytic(t) -> dict`` and a
``measure(scene, state) -> dict`` helper with the same keys, so a test, a notebook or an outside
check runs::

    scene = jaxspark.scenes.get("gaussian-drift")
    res = jaxspark.simulate(scene)
    got, want = measure(scene, res.state), scene.analytic(float(res.state.time))

Sources of the reference numbers: docs/physics/air.md section 4 (Morrow & Lowke 1997 at
50 kV/cm: v = 2.19e5 m/s, D = 0.1651 m^2/s; dielectric relaxation tau = eps0 / (e n mu) with
n = 1e20 m^-3, mu = 0.0438 m^2/(V s): 12.6 ps; avalanche growth exp((alpha - eta) |W_e| t)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import units
from ..state import make_state
from ..scene import ExternalField, Gas, ParticleSpecies, Safety, Scene, Solver, Transport
from . import register

__all__ = [
    "GaussianLattice", "GaussianDriftReference", "PairedSphere", "DielectricReference",
    "UniformPlasma", "AvalancheReference", "measure", "cloud_moments",
    "interior_charge_density", "gaussian_drift", "dielectric_relaxation", "avalanche",
]

ML_50KV_SPEED = 2.19e5  # m/s, Morrow-Lowke |W_e| at 50 kV/cm, N = 2.5e25 m^-3 (docs/physics/air.md 4.1)
ML_50KV_DIFFUSION = 0.1651  # m^2/s (docs/physics/air.md 4.1)
ML_50KV_FIELD = 5e6  # V/m


def _lattice(n_per_axis, lo, hi):
    axes = [np.linspace(a, b, n) for a, b, n in zip(lo, hi, n_per_axis)]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], axis=1)


# =============================================================================================
# Gaussian drift + diffusion
# =============================================================================================
@dataclass(frozen=True)
class GaussianLattice:
    """A Gaussian cloud of one species sampled on a regular lattice (counts = n(x) cell volume).

    center (d,) m; sigma0 m (per-axis standard deviation); total: entities (per metre in 2d);
    half_width m: lattice from center - half_width to center + half_width on every axis
    (axisym: r in (0, half_width], each ring's count weighted by its volume 2 pi r dr dz);
    n_per_axis: lattice points per axis; h_factor: h = h_factor * spacing.
    """

    center: tuple
    sigma0: float
    total: float
    half_width: float
    n_per_axis: int
    h_factor: float = 1.3
    species: int = 0

    def __call__(self, scene: Scene, key):
        d = scene.dim
        c = np.asarray(self.center, float)
        n = int(self.n_per_axis)
        if scene.geometry == "axisym":
            dr = self.half_width / n
            r = (np.arange(n) + 0.5) * dr
            z = np.linspace(c[1] - self.half_width, c[1] + self.half_width, 2 * n + 1)
            dz = z[1] - z[0]
            R, Z = np.meshgrid(r, z, indexing="ij")
            pos = np.stack([R.ravel(), Z.ravel()], axis=1)
            dens = np.exp(-(pos[:, 0] ** 2 + (pos[:, 1] - c[1]) ** 2) / (2 * self.sigma0**2))
            w = dens * 2 * np.pi * pos[:, 0] * dr * dz
            spacing = dr
        else:
            lo = c - self.half_width
            hi = c + self.half_width
            pos = _lattice([n] * d, lo, hi)
            spacing = 2 * self.half_width / (n - 1)
            w = np.exp(-np.sum((pos - c) ** 2, axis=1) / (2 * self.sigma0**2))
        counts = self.total * w / w.sum()
        return make_state(pos, counts, geometry=scene.geometry, species=self.species,
                          h=self.h_factor * spacing, key=key)


@dataclass(frozen=True)
class GaussianDriftReference:
    """centroid(t) = x0 + v t, variance(t) = sigma0^2 + 2 D t per axis, counts constant."""

    center: tuple
    sigma0: float
    total: float
    velocity: tuple
    diffusion: float

    def __call__(self, scene: Scene, t):
        c = np.asarray(self.center) + np.asarray(self.velocity) * t
        var = self.sigma0**2 + 2.0 * self.diffusion * t
        out = {"total": self.total, "centroid": c, "variance": np.full(len(c), var)}
        if scene.geometry == "axisym":
            out["centroid"] = c[1:]  # z only; r-centroid is not a Gaussian mean
            out["variance"] = np.array([var, var])  # (<r^2>/2, var_z)
        return out


def cloud_moments(scene: Scene, state, species: int = 0) -> dict:
    """Total count, centroid and per-axis variance of one species' counts (alive particles).

    axisym: centroid = (z,), variance = (<r^2>/2, var_z) (<r^2> = 2 sigma^2 for a 3-D Gaussian).
    """
    pos = np.asarray(state.positions, float)
    m = np.asarray(state.alive) & (np.asarray(state.species) == species)
    c = np.asarray(state.counts, float)[m]
    x = pos[m]
    tot = c.sum()
    if scene.geometry == "axisym":
        zc = np.sum(c * x[:, 1]) / tot
        vz = np.sum(c * (x[:, 1] - zc) ** 2) / tot
        vr = np.sum(c * x[:, 0] ** 2) / tot / 2.0
        return {"total": tot, "centroid": np.array([zc]), "variance": np.array([vr, vz])}
    cen = np.sum(c[:, None] * x, axis=0) / tot
    var = np.sum(c[:, None] * (x - cen) ** 2, axis=0) / tot
    return {"total": tot, "centroid": cen, "variance": var}


@register("gaussian-drift")
def gaussian_drift(*, geometry: str = "2d", n_per_axis: int = 41, sigma0: float = 5e-6,
                   field: float = ML_50KV_FIELD, mobility: float = ML_50KV_SPEED / ML_50KV_FIELD,
                   diffusion: float = ML_50KV_DIFFUSION, t_end: float = 0.0,
                   total: float = 1e6, h_factor: float = 1.3, cfl: float = 0.25,
                   seed: int = 0) -> Scene:
    """Electron cloud drifting and diffusing in a uniform field (docs/physics/air.md 4.1; no space charge).

    Defaults: Morrow-Lowke at 50 kV/cm (v = 2.19e5 m/s, D = 0.1651 m^2/s), sigma0 = 5 um,
    t_end = 0 -> 1.5 sigma0^2 / D (the variance grows 4x). The lattice spans +-5 final sigmas.
    """
    if t_end <= 0:
        t_end = 1.5 * sigma0**2 / diffusion
    sig_f = math.sqrt(sigma0**2 + 2 * diffusion * t_end)
    half = 5.0 * sig_f
    d = {"2d": 2, "3d": 3, "axisym": 2}.get(geometry)
    if d is None:
        raise ValueError(f"geometry: got {geometry!r}; expected '2d', '3d' or 'axisym'")
    # the field points along the last axis (z); electrons drift against it
    E = (0.0,) * (d - 1) + (field,)
    v = (0.0,) * (d - 1) + (-mobility * field,)
    center = (0.0,) * d
    drift = mobility * field * t_end
    margin = half + 4 * h_factor * half / max(n_per_axis - 1, 1)
    dom = [(-margin, margin)] * (d - 1) + [(-margin - drift, margin)]
    if geometry == "axisym":
        dom[0] = (0.0, margin)
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS,
                               Transport(motion="drift", mobility=mobility, diffusion=diffusion))
    return Scene(
        name="gaussian-drift", geometry=geometry, domain=tuple(dom), species=(electron,),
        initial=GaussianLattice(center, sigma0, total, half, n_per_axis, h_factor),
        external=ExternalField.uniform(E), space_charge=False,
        solver=Solver(field_kernel=None, safety=Safety(cfl=cfl)),
        t_end=t_end, observe_every=10, chunk_steps=100, seed=seed,
        reference=GaussianDriftReference(center, sigma0, total, v, diffusion),
        description="Gaussian electron cloud, uniform field, constant mu and D (docs/physics/air.md 4.1).",
    )


# =============================================================================================
# Dielectric relaxation
# =============================================================================================
@dataclass(frozen=True)
class PairedSphere:
    """Electron and ion particles at the same lattice sites inside a sphere (3d) of radius
    radius_cells * spacing; ions carry n Delta^3, electrons (1 - delta) of that, so the net
    charge density e n delta is uniform inside (a net positive plasma ball)."""

    spacing: float
    radius_cells: float
    density: float
    delta: float
    h_factor: float = 1.3
    jitter: float = 0.0  # random displacement of each site, fraction of the spacing (PRNG key)

    def __call__(self, scene: Scene, key):
        import jax

        R = self.radius_cells * self.spacing
        m = int(math.ceil(self.radius_cells))
        ax = np.arange(-m, m + 1) * self.spacing
        pts = _lattice([len(ax)] * 3, [ax[0]] * 3, [ax[-1]] * 3)
        pts = pts[np.sum(pts**2, axis=1) <= R**2 * (1 + 1e-12)]
        if self.jitter > 0:
            u = np.asarray(jax.random.uniform(key, pts.shape, minval=-0.5, maxval=0.5))
            pts = pts + self.jitter * self.spacing * u
        n = pts.shape[0]
        c_ion = self.density * self.spacing**3
        pos = np.concatenate([pts, pts], axis=0)
        species = np.concatenate([np.zeros(n, int), np.ones(n, int)])
        counts = np.concatenate([np.full(n, c_ion * (1 - self.delta)), np.full(n, c_ion)])
        return make_state(pos, counts, geometry="3d", species=species,
                          h=self.h_factor * self.spacing, key=key)


@dataclass(frozen=True)
class DielectricReference:
    """Net charge density inside a uniformly charged, conducting plasma ball.

    Electrons (mobility mu, density u) move in the field of the net charge rho = e (n_i - u):
    du/dt = u mu rho / eps0 (Lagrangian), i.e. d rho/dt = -(e u mu / eps0) rho, logistic:
    u(t) = n_i / (1 + (n_i/u0 - 1) exp(-t/tau_i)), tau_i = eps0 / (e n_i mu), and
    rho(t) -> rho0 exp(-t/tau) with tau = eps0/(e u0 mu) for small delta. Returns rho(t), tau,
    rate = 1/tau.
    """

    density: float
    delta: float
    mobility: float

    def __call__(self, scene: Scene, t):
        e = units.ELEMENTARY_CHARGE
        ni = self.density
        u0 = ni * (1 - self.delta)
        tau_i = units.EPS0 / (e * ni * self.mobility)
        u = ni / (1 + (ni / u0 - 1) * math.exp(-t / tau_i))
        tau = units.EPS0 / (e * u0 * self.mobility)
        return {"rho": e * (ni - u), "tau": tau, "rate": 1.0 / tau}


def interior_charge_density(scene: Scene, state, fraction: float = 0.5) -> float:
    """rho [C/m^3] from the field at the (immobile) ion particles inside r < fraction * R:
    least squares of E . r = rho r^2 / (3 eps0) (Gauss's law for a uniform ball)."""
    from ..step import make_step

    stepper = make_step(scene)
    env = stepper.environment(state, scene.default_params(), stepper.neighbors(state))
    pos = np.asarray(state.positions)
    E = np.asarray(env.E)
    ions = np.asarray(state.species) == 1
    r = np.linalg.norm(pos, axis=1)
    R = np.max(r[ions])
    sel = ions & (r < fraction * R) & (r > 0)
    er = np.sum(E[sel] * pos[sel], axis=1)
    return float(3 * units.EPS0 * np.sum(er * r[sel] ** 2) / np.sum(r[sel] ** 4))


@register("dielectric-relaxation")
def dielectric_relaxation(*, radius_cells: float = 6.0, spacing: float = 1e-5,
                          density: float = 1e20, mobility: float = 0.0438, delta: float = 1e-3,
                          integrator: str = "midpoint", drift_scheme: str = "explicit",
                          safety: float = 0.1, dt_fixed: float = 0.0, t_end: float = 0.0,
                          h_factor: float = 1.3, jitter: float = 0.0, seed: int = 0) -> Scene:
    """Net charge in a uniform plasma ball decays as exp(-t/tau), tau = eps0/(e n mu) (docs/physics/air.md 4.5).

    Electrons drift (mu = 438 cm^2/(V s)), ions immobile, n = 1e14 cm^-3 (tau = 12.6 ps);
    t_end = 0 -> 3 tau. ``dt_fixed`` > 0 switches the limiters off (stability study); ``jitter``
    displaces the lattice sites randomly (PRNG key from ``seed``) for ensembles.
    """
    tau = units.EPS0 / (units.ELEMENTARY_CHARGE * density * (1 - delta) * mobility)
    if t_end <= 0:
        t_end = 3.0 * tau
    R = radius_cells * spacing
    L = R + 4 * spacing
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=mobility))
    ion = ParticleSpecies("M+", +1, 28.85 * units.AMU, Transport(motion="immobile"))
    solver = Solver(field_kernel="cubic", transport_integrator=integrator, drift_scheme=drift_scheme,
                    safety=Safety(dielectric=safety),
                    dt_fixed=dt_fixed if dt_fixed > 0 else None)
    return Scene(
        name="dielectric-relaxation", geometry="3d", domain=((-L, L),) * 3,
        species=(electron, ion),
        initial=PairedSphere(spacing, radius_cells, density, delta, h_factor, jitter),
        space_charge=True, solver=solver, t_end=t_end, observe_every=5, chunk_steps=50,
        seed=seed, reference=DielectricReference(density, delta, mobility),
        description="Uniform plasma ball with a small net charge; dielectric relaxation.",
    )


# =============================================================================================
# Avalanche
# =============================================================================================
@dataclass(frozen=True)
class UniformPlasma:
    """Each species uniform on a regular lattice (spacing ``spacing``, aligned at the origin)
    over its own box ``regions[s] = ((lo, hi), ...)``; ``densities`` (S,) m^-3 (counts = n times
    the cell volume, per metre in 2d)."""

    spacing: float
    densities: tuple
    regions: tuple
    h_factor: float = 1.3

    def points(self, region):
        axes = []
        for lo, hi in region:
            k0 = math.ceil(lo / self.spacing - 0.5 - 1e-9)
            k1 = math.floor(hi / self.spacing - 0.5 + 1e-9)
            axes.append((np.arange(k0, k1 + 1) + 0.5) * self.spacing)
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)

    def __call__(self, scene: Scene, key):
        cell = self.spacing**scene.dim
        pos, species, counts = [], [], []
        for s, (dens, region) in enumerate(zip(self.densities, self.regions)):
            pts = self.points(region)
            pos.append(pts)
            species.append(np.full(len(pts), s))
            counts.append(np.full(len(pts), dens * cell))
        return make_state(np.concatenate(pos), np.concatenate(counts), geometry=scene.geometry,
                          species=np.concatenate(species), h=self.h_factor * self.spacing, key=key)


@dataclass(frozen=True)
class AvalancheReference:
    """Totals at fixed field: N_e = N_e0 e^{nu t}, N_+ = N_+0 + nu_i N_e0 (e^{nu t} - 1)/nu,
    N_- = N_-0 + nu_a N_e0 (e^{nu t} - 1)/nu, nu = nu_i - nu_a (Morrow-Lowke, no detachment or
    recombination); nu_eff(50 kV/cm) = 2.680e9 1/s (docs/physics/air.md 4.2)."""

    field: float
    gas_density: float
    totals0: tuple

    def frequencies(self):
        from ..chemistry.air import morrow_lowke

        c = morrow_lowke(self.field, self.gas_density)
        return float(c.ionization_frequency), float(c.attachment_frequency)

    def __call__(self, scene: Scene, t):
        nu_i, nu_a = self.frequencies()
        nu = nu_i - nu_a
        e0, p0, m0 = self.totals0
        g = math.expm1(nu * t) / nu
        return {"totals": np.array([e0 * math.exp(nu * t), p0 + nu_i * e0 * g, m0 + nu_a * e0 * g]),
                "nu_eff": nu, "nu_i": nu_i, "nu_a": nu_a}


@register("avalanche")
def avalanche(*, field: float = ML_50KV_FIELD, n_per_axis: int = 16, size: float = 2e-3,
              electron_density: float = 1e14, seed_ion_fraction: float = 1e-3,
              t_end: float = 1e-9, chemistry_method: str = "exponential",
              chemistry_substeps: int = 2, coupling: str = "conservative",
              seed: int = 0) -> Scene:
    """Electron avalanche in a uniform field with Morrow-Lowke ionisation and attachment
    (no detachment, recombination or space charge): N_e = N0 exp((alpha - eta)|W_e| t)."""
    from ..chemistry import air_morrow_lowke, Mechanism

    full = air_morrow_lowke()
    keep = tuple(r for r in full.reactions if r.name in ("ionization", "attachment2", "attachment3"))
    mech = Mechanism(full.species, keep, name="air_morrow_lowke[ionization+attachment]",
                     background=full.background)
    from ..chemistry.air import N0_MORROW_LOWKE

    N = N0_MORROW_LOWKE  # 2.5e25 m^-3: the density of docs/physics/air.md's check values
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility="morrow_lowke"))
    pos_ion = ParticleSpecies("M+", +1, 28.85 * units.AMU, Transport(motion="immobile"))
    neg_ion = ParticleSpecies("M-", -1, 32.0 * units.AMU, Transport(motion="immobile"))
    dens = (electron_density, electron_density * seed_ion_fraction, electron_density * seed_ion_fraction)
    spacing = size / n_per_axis
    h_factor = 1.3
    # the electrons drift against E (along -z): the ions fill the electrons' whole path and
    # reach 3 h beyond the electron cloud on every side, so SPH sums at the ions see all of it
    v = 2.2e5 * field / ML_50KV_FIELD
    drift = 1.2 * v * t_end
    pad = 3 * h_factor * spacing
    e_region = ((-size / 2, size / 2), (-size / 2, size / 2))
    ion_region = ((-size / 2 - pad, size / 2 + pad), (-size / 2 - drift - pad, size / 2 + pad))
    dom = tuple((lo - spacing, hi + spacing) for lo, hi in ion_region)
    init = UniformPlasma(spacing, dens, (e_region, ion_region, ion_region), h_factor)
    totals0 = tuple(float(d * spacing**2 * len(init.points(reg)))
                    for d, reg in zip(dens, (e_region, ion_region, ion_region)))
    return Scene(
        name="avalanche", geometry="2d", domain=dom, species=(electron, pos_ion, neg_ion),
        initial=init, external=ExternalField.uniform((0.0, field)), space_charge=False,
        chemistry=mech, gas=Gas(number_density=N),
        solver=Solver(field_kernel=None, chemistry_method=chemistry_method,
                      chemistry_substeps=chemistry_substeps, chemistry_coupling=coupling),
        t_end=t_end, observe_every=5, chunk_steps=50, seed=seed,
        reference=AvalancheReference(field, N, totals0),
        plot_observables=(("counts", "particles of each species"),
                          ("chemistry_counts", "created by ionisation / attachment"),
                          ("charge", "charge of each species"),
                          ("n_alive", "model particles alive")),
        plot_references=(("field", float(field), "applied field"),),
        description="Electron avalanche, uniform field, Morrow-Lowke ionisation + attachment.",
    )


def measure(scene: Scene, state) -> dict:
    """The measured counterpart of ``scene.analytic(t)`` for the validation scenes."""
    if scene.name == "gaussian-drift":
        return cloud_moments(scene, state)
    if scene.name == "dielectric-relaxation":
        return {"rho": interior_charge_density(scene, state)}
    if scene.name == "avalanche":
        from ..diagnostics import total_counts

        return {"totals": np.asarray(total_counts(scene, state))}
    raise ValueError(f"measure: no measurement for scene {scene.name!r}")
