"""The positive-streamer benchmark (``streamer-benchmark``): Bagheri, Teunissen, Ebert et al.,
"Comparison of six simulation codes for positive streamers in air", PSST 27, 095002 (2018).

Axisymmetric box 0 <= r, z <= 1.25 cm: z = 0 grounded, z = 1.25 cm at ``voltage`` (+18.75 kV:
a background field of 1.5 MV/m pointing -z), homogeneous Neumann at r = R, the axis a
symmetry line (the mesh field of jaxspark.bounded). Species e (drift and diffusion of the
analytic air model, local field approximation), M+ and M- (immobile); mechanism
``air_analytic`` (ionisation alpha mu E, attachment eta mu E; no recombination, no detachment).
Gas: 1 bar, 300 K (the analytic model's own density N1).

Initial state (:class:`StreamerSeed`): positive ions n_+ = n_bg + n_seed exp(-(r^2 + (z -
z0)^2) / w^2), n_seed = 5e18 m^-3, w = 0.4 mm, z0 = 1.0 cm; electrons n_bg uniform; n_bg =
1e13 m^-3 (case 1) or 1e9 m^-3 (cases 2, 3). Particles on a nonuniform lattice of bands in r
(:func:`band_lattice`): spacing ``spacing`` for r < ``fine_radius``, doubling band by band
(band l is fine_radius 2^l wide) up to ``levels`` bands, the last reaching R; every band spans
all z. One particle of each species per lattice cell, counts = cell average of n x ring
volume 2 pi r dr dz (3 x 3 Gauss points per cell), h = ``h_factor`` x the cell's larger side.
M- particles start with a negligible count (carriers for the attachment products).

Species boundaries: particles reaching an electrode are absorbed (charge booked per electrode),
the Neumann wall at r = R reflects them (jaxspark.walls); no particles are injected, so the
background electrons drift away from the cathode (z = 0) and leave a depleted layer there
instead of the zero-gradient inflow of the benchmark's fluid models.

Time step: the CFL and diffusion limits and dt_max (default 20 ps, which keeps the ionisation
growth nu_i dt below ~2 at the head fields; the chemistry limit is off: the nearly empty M-
particles would make it meaningless). The electron drift is semi-implicit (``drift_scheme``,
Solver.drift_scheme: mu / (1 + tau sigma / eps0), sigma after the chemistry stage in the
second half step), so the dielectric-relaxation limit, which falls below 4 ps once the seed is
ionised, does not apply; ``drift_scheme="explicit"`` keeps it. Observables (every ``observe_every`` = 5
steps, so at least every 0.1 ns): ``max_field`` max |E| on the mesh [V/m], ``max_field_z`` its z [m] (parabolic refinement
between mesh nodes), ``streamer_length`` L = 1.25 cm - z(max|E|) [m], ``max_electron_density``
(electrons deposited on the mesh) [m^-3], and from the run driver ``electrode_current`` (A, per
electrode z_min, z_max; the absorbed charge per second, not the induced current) and
``electrode_charge`` (C). A compiled chunk is one observation block (``chunk_steps`` = 5, a
frame of ``jaxspark run`` every 5 steps): chunks of four blocks hung for good at 17 685 and
35 925 particles (every thread waiting, in the first or second chunk, 3 of 3 runs), chunks of
one block did not (see jaxspark._dispatch).

Numerics of the pair sums and the mesh: ``ring_nodes`` (default 3) Gauss nodes per panel of
the ring-averaged SPH kernel; ``pair_list`` "mobile" (cases 1 and 2): the neighbour list leaves
out the pairs of two ions (about 4/9 of all pairs), which only ion-on-ion sums would read and
which no operator of these cases uses (Solver.pair_list; case 3's photoionisation places ions
by their volumes, so it keeps "all"); ``mesh_h_max``: the largest smoothing length of the mesh
deposit (0: twice the mesh spacing). With a mesh finer than the particles, set it to the
finest particles' h (h_factor x spacing): a smaller cap deposits each particle narrower than
the particle spacing and the mesh field sees the particles one by one.

Case 3 adds photoionisation (jaxspark.photo: the three-term Helmholtz fit of
jaxspark.field.photoionisation, p_O2 = 150 Torr at 750 Torr, quenching 40 mbar, xi nu_u / nu_i
= 0.075; electron-ion pairs after each chemistry stage). Adaptive particles (jaxspark.refine)
are not used yet (``refinement`` is the hook: only "none").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from .. import units
from ..scene import Gas, ParticleSpecies, Safety, Scene, Solver, Transport
from ..state import make_state
from . import register

__all__ = ["StreamerSeed", "MaxField", "max_field_on_mesh", "MaxElectronDensity", "band_lattice", "streamer_benchmark",
           "CASES", "LENGTH", "BACKGROUND", "T_END"]

LENGTH = 1.25e-2  # m, R = L
VOLTAGE = 18.75e3  # V at z = L
SEED_PEAK = 5e18  # m^-3
SEED_WIDTH = 0.4e-3  # m
SEED_Z = 1.0e-2  # m
CASES = (1, 2, 3)
BACKGROUND = {1: 1e13, 2: 1e9, 3: 1e9}  # m^-3
T_END = {1: 16e-9, 2: 24e-9, 3: 15e-9}  # s
#: M- count per ring volume at the start [m^-3]: far below anything that matters
M_MINUS_FLOOR = 1e-3
SPECIES = ("e", "M+", "M-")


def band_lattice(R: float, L: float, spacing: float, fine_radius: float, levels: int):
    """Cells of the nonuniform (r, z) lattice: (r_lo, r_hi, z_lo, z_hi) arrays (numpy, m).

    Band l (l = 0 .. levels-1) covers r in [r_l, r_{l+1}), r_{l+1} = r_l + fine_radius 2^l (the
    last band reaches R), with about spacing 2^l square cells (counts rounded so the cells
    tile the band and [0, L] exactly)."""
    out = []
    r0 = 0.0
    for lev in range(levels):
        s = spacing * 2.0**lev
        r1 = R if lev == levels - 1 else min(R, r0 + fine_radius * 2.0**lev)
        nr = max(1, int(round((r1 - r0) / s)))
        nz = max(1, int(round(L / s)))
        re = np.linspace(r0, r1, nr + 1)
        ze = np.linspace(0.0, L, nz + 1)
        a, b = np.meshgrid(np.arange(nr), np.arange(nz), indexing="ij")
        out.append(np.stack([re[a.ravel()], re[a.ravel() + 1], ze[b.ravel()], ze[b.ravel() + 1]], 1))
        r0 = r1
        if r0 >= R:
            break
    return out and np.concatenate(out, 0)


@dataclass(frozen=True)
class StreamerSeed:
    """Initial particles (see the module docstring): n_bg [m^-3], the seed (peak m^-3, width
    m, z0 m), the lattice (spacing m, fine_radius m, levels) and h_factor."""

    background: float
    peak: float = SEED_PEAK
    width: float = SEED_WIDTH
    z0: float = SEED_Z
    spacing: float = 1e-4
    fine_radius: float = 1e-3
    levels: int = 3
    h_factor: float = 1.3

    def ion_density(self, r, z):
        return self.background + self.peak * np.exp(-(r**2 + (z - self.z0) ** 2) / self.width**2)

    def cells(self, scene):
        (_, R), (_, L) = scene.domain
        return band_lattice(R, L, self.spacing, self.fine_radius, self.levels)

    def __call__(self, scene: Scene, key):
        c = self.cells(scene)
        r_lo, r_hi, z_lo, z_hi = c.T
        x, wq = np.polynomial.legendre.leggauss(3)
        dr, dz = r_hi - r_lo, z_hi - z_lo
        # ring volumes and the ion count: 2 pi int int n r dr dz over each cell (3 x 3 Gauss)
        ions = np.zeros(len(c))
        vol = np.zeros(len(c))
        for xi, wi in zip(x, wq):
            r = r_lo + 0.5 * (xi + 1.0) * dr
            for xj, wj in zip(x, wq):
                z = z_lo + 0.5 * (xj + 1.0) * dz
                wgt = 2.0 * math.pi * r * 0.25 * wi * wj * dr * dz
                ions += wgt * self.ion_density(r, z)
                vol += wgt
        rc = 0.5 * (r_lo + r_hi)
        zc = 0.5 * (z_lo + z_hi)
        pos = np.stack([rc, zc], 1)
        h = self.h_factor * np.maximum(dr, dz)
        n = len(c)
        positions = np.concatenate([pos, pos, pos])
        counts = np.concatenate([self.background * vol, ions, M_MINUS_FLOOR * vol])
        species = np.repeat(np.arange(3, dtype=np.int32), n)
        return make_state(positions, counts, geometry="axisym", species=species,
                          h=np.concatenate([h, h, h]), key=key)


def max_field_on_mesh(scene, state, voltage_scale=None):
    """(max |E| V/m, its z m): the mesh field's largest magnitude (electrode potentials x
    ``voltage_scale``), z refined by a parabola through the node and its two z neighbours."""
    from ..bounded import mesh_field

    (e0, e1), (_, x1) = mesh_field(scene, state, voltage_scale)
    mag = jnp.sqrt(e0 * e0 + e1 * e1)
    k = jnp.argmax(mag)
    i, j = jnp.unravel_index(k, mag.shape)
    nz = mag.shape[1]
    jm, jp = jnp.clip(j - 1, 0, nz - 1), jnp.clip(j + 1, 0, nz - 1)
    a, b, c = mag[i, jm], mag[i, j], mag[i, jp]
    den = a - 2.0 * b + c
    interior = (j > 0) & (j < nz - 1) & (den < 0)
    dz = x1[1] - x1[0]
    shift = jnp.where(interior, 0.5 * (a - c) / jnp.where(interior, den, -1.0), 0.0)
    return b, x1[j] + jnp.clip(shift, -0.5, 0.5) * dz


@dataclass(frozen=True)
class MaxField:
    """Observable: quantity "value" -> max|E| on the mesh [V/m]; "z" -> its z [m]; "length" ->
    L - z(max|E|) [m] (the streamer length, L the gap). With params, the electrode potentials
    are scaled by exp(params["log_external"]) as in the step."""

    quantity: str = "value"
    name: str = "max_field"
    unit: str = "V/m"
    #: the step scales the electrode potentials by exp(params["log_external"]): so does this
    uses_params = True

    def __call__(self, scene, state, params=None):
        scale = None if params is None else jnp.exp(params["log_external"])
        val, z = max_field_on_mesh(scene, state, scale)
        if self.quantity == "value":
            return val
        if self.quantity == "z":
            return z
        return scene.domain[1][1] - z


@dataclass(frozen=True)
class MaxElectronDensity:
    """Observable ``max_electron_density``: the largest electron density on the mesh [m^-3]
    (electron counts deposited with the mesh kernel; nodes between the electrodes)."""

    species: int = 0
    name: str = "max_electron_density"
    unit: str = "m^-3"

    def __call__(self, scene, state):
        from ..bounded import mesh_density

        # interior z nodes only: the electrode nodes hold half a cell of the domain
        return jnp.max(mesh_density(scene, state, self.species)[:, 1:-1])


def _fail(msg):
    from ..validate import ConfigError

    raise ConfigError(f"streamer-benchmark {msg}")


@register("streamer-benchmark")
def streamer_benchmark(*, case: int = 1, voltage: float = VOLTAGE, spacing: float = 2e-4,
                       fine_radius: float = 1.2e-3, levels: int = 3, h_factor: float = 1.3,
                       mesh: int = 64, mesh_h_max: float = 0.0, t_end: float = 0.0, dt_max: float = 2e-11,
                       drift_scheme: str = "semi_implicit", ring_nodes: int = 3,
                       neighbor_capacity: float = 1.2, pair_list: str = "",
                       refinement: str = "none",
                       seed: int = 0) -> Scene:
    """Positive streamer in air between two planes (Bagheri et al. 2018 benchmark, case 1|2|3):
    axisym, bounded mesh field; observables max_field, max_field_z, streamer_length."""
    from ..chemistry import get_mechanism
    from ..chemistry.air import N1_ANALYTIC
    from ..field import Boundary
    from ..photo import Photoionisation

    if isinstance(case, bool) or case not in CASES:
        _fail(f"case: got {case!r}; expected 1, 2 or 3 (1: n_bg = 1e13 m^-3; 2: 1e9 m^-3; "
              "3: 1e9 m^-3 with photoionisation)")
    case = int(case)
    V = float(voltage)
    if not math.isfinite(V) or V <= 0.0:
        _fail(f"voltage: got {voltage!r} V; expected > 0 V at z = 1.25 cm (the upper plane the "
              "anode, the field pointing -z toward the grounded plane). A voltage <= 0 makes the "
              "upper plane the cathode: electrons drift from the seed toward z = 0, a negative "
              "(anode-directed) streamer or none, not this positive-streamer benchmark")
    s = float(spacing)
    fr = float(fine_radius)
    if not (math.isfinite(s) and 0 < s <= LENGTH / 8):
        _fail(f"spacing: got {spacing!r} m; expected 0 < spacing <= {LENGTH / 8:g} m")
    if not (math.isfinite(fr) and s <= fr <= LENGTH):
        _fail(f"fine_radius: got {fine_radius!r} m; expected spacing <= fine_radius <= {LENGTH:g} m")
    if isinstance(levels, bool) or int(levels) != levels or not 1 <= int(levels) <= 6:
        _fail(f"levels: got {levels!r}; expected an integer in 1..6")
    if isinstance(mesh, bool) or int(mesh) != mesh or int(mesh) < 16:
        _fail(f"mesh: got {mesh!r}; expected an integer >= 16 (cells along r and intervals along z)")
    if drift_scheme not in ("explicit", "semi_implicit"):
        _fail(f"drift_scheme: got {drift_scheme!r}; expected 'semi_implicit' (mu / (1 + dt "
              "sigma / eps0), no dielectric-relaxation limit) or 'explicit'")
    if isinstance(ring_nodes, bool) or int(ring_nodes) != ring_nodes or int(ring_nodes) < 1:
        _fail(f"ring_nodes: got {ring_nodes!r}; expected an integer >= 1")
    if not float(neighbor_capacity) >= 1.0:
        _fail(f"neighbor_capacity: got {neighbor_capacity!r}; expected a multiplier >= 1")
    if pair_list not in ("", "all", "mobile"):
        _fail(f"pair_list: got {pair_list!r}; expected 'mobile' (pairs of two ions left out of "
              "the neighbour list), 'all', or '' (the case's default: 'mobile' for cases 1 and 2, "
              "'all' for case 3, whose photoionisation places ions by their volumes)")
    pairs = pair_list or ("all" if case == 3 else "mobile")
    if case == 3 and pairs == "mobile":
        _fail("pair_list: 'mobile' is not available for case 3 (photoionisation places its ions "
              "by their SPH volumes, sums over ion pairs); use 'all'")
    if refinement != "none":
        _fail(f"refinement: got {refinement!r}; only 'none' for now (adaptive particles: "
              "jaxspark.refine, not yet coupled)")
    m = int(mesh)
    d = LENGTH / m
    if h_factor * s < d * (1 - 1e-12):
        _fail(f"mesh: {m} cells give a spacing of {d:g} m, coarser than the smallest h = "
              f"{h_factor * s:g} m; use mesh >= {math.ceil(LENGTH / (h_factor * s))}")
    hm = float(mesh_h_max)
    if not (math.isfinite(hm) and (hm == 0.0 or hm >= d * (1 - 1e-12))):
        _fail(f"mesh_h_max: got {mesh_h_max!r} m; expected 0 (twice the mesh spacing, {2 * d:g} m) "
              f"or a length >= the mesh spacing {d:g} m (the largest h the mesh deposit uses)")
    T = float(t_end) if t_end else T_END[case]
    bnd = Boundary("axisym", ((0.0, LENGTH), (0.0, LENGTH)),
                   {"r_max": "neumann", "z_min": 0.0, "z_max": V})
    mech = get_mechanism("air_analytic")
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS,
                               Transport(motion="drift", mobility="air_analytic",
                                         diffusion="air_analytic"))
    pos_ion = ParticleSpecies("M+", +1, 28.85 * units.AMU, Transport(motion="immobile"))
    neg_ion = ParticleSpecies("M-", -1, 32.0 * units.AMU, Transport(motion="immobile"))
    init = StreamerSeed(background=BACKGROUND[case], spacing=s, fine_radius=fr,
                        levels=int(levels), h_factor=float(h_factor))
    solver = Solver(field_method="auto", mesh=(m, m), mesh_h_max=hm or None,
                    field_kernel="cubic", sph_kernel="cubic",
                    chemistry_method="exponential", chemistry_substeps=1,
                    chemistry_coupling="conservative", limit_chemistry=False,
                    dt_max=float(dt_max), drift_scheme=str(drift_scheme),
                    ring_nodes=int(ring_nodes), neighbor_capacity=float(neighbor_capacity),
                    pair_list=pairs,
                    safety=Safety(cfl=0.25, dielectric=0.5, diffusion=0.2, chemistry=0.3))
    observers = (MaxField("value", "max_field", "V/m"), MaxField("z", "max_field_z", "m"),
                 MaxField("length", "streamer_length", "m"), MaxElectronDensity())
    return Scene(
        name="streamer-benchmark", geometry="axisym", domain=bnd.box,
        species=(electron, pos_ion, neg_ion), initial=init, boundary=bnd, space_charge=True,
        chemistry=mech, gas=Gas(number_density=N1_ANALYTIC), solver=solver, t_end=T,
        photoionisation=Photoionisation() if case == 3 else None,
        observe_every=5, chunk_steps=5, seed=seed, observers=observers,
        plot_observables=(("max_field", "max |E|"), ("max_field_z", "z of max |E|"),
                          ("max_electron_density", "max n_e"),
                          ("electrode_current", "current into the electrodes")),
        description=(f"Positive streamer benchmark case {case} (Bagheri et al. 2018): "
                     f"{V:g} V over 1.25 cm, n_bg = {BACKGROUND[case]:g} m^-3."),
    )
