"""The Scene: a static, hashable description of one simulation (everything but the arrays).

A Scene holds what the step compiles: geometry, domain box, species with their transport data,
which physics terms are on (``space_charge``, ``external``, species ``transport.motion`` in
"drift" | "momentum" | "immobile", diffusion, ``energy``, ``chemistry``, ``solver.smoothing``;
neighbour lists only when a term needs them), solver choices and time-step safety factors, and
scene-specific ``observers``. It is a frozen dataclass closed over by ``jax.jit``: the compiled
step contains only the physics the scene asks for. How a run starts and ends lives in its
:class:`jaxspark.setup.Setup` (``scene.setup``: initial-condition builder, seed, t_end, analytic
reference, stop criteria of :mod:`jaxspark.stop`); scenes that differ only there share one
compiled step (:meth:`Scene.without_setup` is the compile key). The differentiable numbers live
in a separate ``params`` pytree (:meth:`Scene.default_params`). Units: SI (m, s, V/m, m^-3).

    scene = Scene(name="my-scene", geometry="axisym", domain=((0.0, 0.1), (-0.1, 0.1)),
                  species=(electron,), initial=MyInitial(n=1000),
                  external=ExternalField.uniform((0.0, -5e6)), t_end=1e-9)
    state = scene.initial_state(); params = scene.default_params()
    result = jaxspark.simulate(scene, params, t_end=1e-9, stop=scene.make_stop())

``initial`` is a hashable callable ``(scene, key) -> State``; ``reference`` an optional hashable
``(scene, t) -> dict``. Registering: :mod:`jaxspark.scenes`. Every switch: docs/internals/scene.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from . import units
from ._checks import err as _err
from .geometry import check_geometry, spatial_dim
from .setup import Setup

__all__ = [
    "Transport",
    "ParticleSpecies",
    "Gas",
    "ExternalField",
    "Safety",
    "Solver",
    "Scene",
    "Setup",
    "MOTIONS",
    "LIMITERS",
]

MOTIONS = ("drift", "momentum", "immobile")
MOBILITY_MODELS = ("morrow_lowke", "air_analytic")
DIFFUSION_MODELS = ("morrow_lowke", "air_analytic")
FIELD_METHODS = ("direct", "tree", "auto", "mesh")
FIELD_KERNELS = (None, "plummer", "cubic", "wendland_c2")
TRANSPORT_INTEGRATORS = ("euler", "midpoint")
DRIFT_SCHEMES = ("explicit", "semi_implicit")
CHEMISTRY_COUPLINGS = ("conservative", "local", "kernel_local")
DENSITY_FORMS = ("particle", "count_weighted")
PAIR_LISTS = ("all", "mobile")
#: names of the time-step limiters, in the order their index is recorded (StepInfo.limiter)
LIMITERS = ("cfl", "acceleration", "dielectric", "diffusion", "chemistry", "dt_max", "t_end", "fixed",
            "fallback")


def _check_unit_interval(name: str, value: float) -> float:
    v = float(value)
    if not (0.0 < v <= 1.0) or not math.isfinite(v):
        raise _err(name, value, "a safety factor in (0, 1]")
    return v


def _check_nonneg(name: str, value: float) -> float:
    v = float(value)
    if not (v >= 0.0) or math.isnan(v):
        raise _err(name, value, "a number >= 0")
    return v


def _check_pos(name: str, value: float) -> float:
    v = float(value)
    if not (v > 0.0) or math.isnan(v):
        raise _err(name, value, "a number > 0")
    return v


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Transport:
    """How one species moves, diffuses and exchanges energy with the background gas.

    motion: ``"drift"``: local-field drift v = sign(z) mu(|E|) E  [m/s];
        ``"momentum"``: M dv/dt = Q E - M nu v (eq. 2 with drag to the gas at rest; pressure
        gradient optional), integrated exactly over a step for fixed E (stable for any nu dt);
        ``"immobile"``: v = 0.
    mobility: |mu| in m^2/(V s) (a number), or a model name: ``"morrow_lowke"`` (electron drift
        W_e(E/N) of Morrow & Lowke 1997, ion mobilities of the same paper by the species' sign;
        via jaxspark.chemistry.air) or ``"air_analytic"`` (mu_e = 2.3987 E^-0.26, docs/physics/air.md sec. 2).
        Required for drift; for momentum it fixes nu = |z| e / (m mu) if ``collision_frequency``
        is not given.
    diffusion: D in m^2/s (a number, 0 = off) or a model name as for mobility (electrons).
    collision_frequency: nu, the momentum-transfer frequency to the gas [1/s] (momentum only).
    energy_exchange_frequency: nu', the energy-exchange frequency of eq. 3 [1/s]: the species
        loses counts * nu' k_B (T - T_gas) watts to the gas.
    pressure: include -grad(n k T)/(m n) in the momentum equation (momentum only; needs SPH).
    """

    motion: str = "drift"
    mobility: Optional[float | str] = None
    diffusion: float | str = 0.0
    collision_frequency: Optional[float] = None
    energy_exchange_frequency: float = 0.0
    pressure: bool = False

    def __post_init__(self):
        if self.motion not in MOTIONS:
            raise _err("Transport.motion", self.motion, f"one of {MOTIONS}")
        if isinstance(self.mobility, str):
            if self.mobility not in MOBILITY_MODELS:
                raise _err("Transport.mobility", self.mobility,
                           f"a number in m^2/(V s) or one of {MOBILITY_MODELS}")
        elif self.mobility is not None:
            object.__setattr__(self, "mobility", _check_pos("Transport.mobility", self.mobility))
        if isinstance(self.diffusion, str):
            if self.diffusion not in DIFFUSION_MODELS:
                raise _err("Transport.diffusion", self.diffusion,
                           f"a number in m^2/s or one of {DIFFUSION_MODELS}")
        else:
            object.__setattr__(self, "diffusion", _check_nonneg("Transport.diffusion", self.diffusion))
        if self.collision_frequency is not None:
            object.__setattr__(self, "collision_frequency",
                               _check_pos("Transport.collision_frequency", self.collision_frequency))
        object.__setattr__(self, "energy_exchange_frequency",
                           _check_nonneg("Transport.energy_exchange_frequency",
                                         self.energy_exchange_frequency))
        if self.motion == "drift" and self.mobility is None:
            raise _err("Transport.mobility", None, "a mobility (number or model name) for motion='drift'")
        if self.motion == "momentum" and self.mobility is None and self.collision_frequency is None:
            raise _err("Transport.collision_frequency", None,
                       "a collision frequency or a mobility for motion='momentum'")
        if self.pressure and self.motion != "momentum":
            raise _err("Transport.pressure", True, "pressure only with motion='momentum'")

    @property
    def has_diffusion(self) -> bool:
        return isinstance(self.diffusion, str) or self.diffusion > 0.0


@dataclass(frozen=True)
class ParticleSpecies:
    """One species carried by its own model particles.

    name: unique within the scene (and, with chemistry, a species name of the mechanism).
    charge_number: z (Q_k = e z counts_k); mass: kg per entity (> 0).
    transport: required (a species without transport data is an error when the Scene is built).
    signed_counts: counts may be negative (the paper's one-species net-charge model).
    """

    name: str
    charge_number: int
    mass: float
    transport: Optional[Transport] = None
    signed_counts: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise _err("ParticleSpecies.name", self.name, "a non-empty string")
        if int(self.charge_number) != self.charge_number:
            raise _err(f"species {self.name!r} charge_number", self.charge_number, "an integer")
        object.__setattr__(self, "charge_number", int(self.charge_number))
        m = float(self.mass)
        if not (m > 0.0) or not math.isfinite(m):
            raise _err(f"species {self.name!r} mass", self.mass, "a mass > 0 in kg")
        object.__setattr__(self, "mass", m)


@dataclass(frozen=True)
class Gas:
    """The background neutral gas (at rest).

    number_density N [m^-3] (default 1 atm, 300 K); temperature T_gas at the start [K];
    heat_capacity c_v per molecule in units of k_B (5/2 for diatomic air);
    vibrational_fraction g: the fraction of Joule heating stored in the vibrational reservoir
    (State.vib_energy) instead of heating the species at once (paper, after eq. 3);
    vibrational_relaxation_time tau_VT [s]: the reservoir relaxes to the gas as vib/tau_VT
    (inf: never); heating: whether the gas temperature at the particles evolves from the energy
    the particles give it (needs SPH volumes).
    """

    number_density: float = units.gas_number_density(units.ATM, 300.0)
    temperature: float = 300.0
    heat_capacity: float = 2.5
    vibrational_fraction: float = 0.0
    vibrational_relaxation_time: float = math.inf
    heating: bool = False

    def __post_init__(self):
        _check_pos("Gas.number_density", self.number_density)
        _check_pos("Gas.temperature", self.temperature)
        _check_pos("Gas.heat_capacity", self.heat_capacity)
        g = float(self.vibrational_fraction)
        if not (0.0 <= g < 1.0):
            raise _err("Gas.vibrational_fraction", self.vibrational_fraction, "g in [0, 1)")
        _check_pos("Gas.vibrational_relaxation_time", self.vibrational_relaxation_time)


@dataclass(frozen=True)
class ExternalField:
    """An applied field added to the particles' own field.

    kind ``"none"``; ``"uniform"`` with ``vector`` (d components, V/m); ``"point_charge"`` with
    ``charge`` Q [C], ``position`` (d coordinates; on the axis, r = 0, in axisym) and
    ``softening`` [m] (the field Q r_vec / (4 pi eps0 (r^2 + a^2)^1.5)).
    Use the constructors :meth:`uniform` and :meth:`point_charge`.
    """

    kind: str = "none"
    vector: tuple = ()
    charge: float = 0.0
    position: tuple = ()
    softening: float = 0.0

    def __post_init__(self):
        if self.kind not in ("none", "uniform", "point_charge"):
            raise _err("ExternalField.kind", self.kind, "'none', 'uniform' or 'point_charge'")
        object.__setattr__(self, "vector", tuple(float(v) for v in self.vector))
        object.__setattr__(self, "position", tuple(float(v) for v in self.position))
        if self.kind == "uniform" and not self.vector:
            raise _err("ExternalField.vector", self.vector, "the field vector (V/m) for kind='uniform'")
        if self.kind == "point_charge" and not self.position:
            raise _err("ExternalField.position", self.position, "the charge position for kind='point_charge'")
        _check_nonneg("ExternalField.softening", self.softening)

    @classmethod
    def uniform(cls, vector) -> "ExternalField":
        return cls(kind="uniform", vector=tuple(vector))

    @classmethod
    def point_charge(cls, charge: float, position, softening: float = 0.0) -> "ExternalField":
        return cls(kind="point_charge", charge=float(charge), position=tuple(position),
                   softening=float(softening))

    @property
    def is_on(self) -> bool:
        return self.kind != "none"


@dataclass(frozen=True)
class Safety:
    """Safety factors (each in (0, 1]) on the time-step limits.

    dt = min(cfl h/|v|, acceleration max(sqrt(h/|a|), h nu/|a|), dielectric 1/max(sigma/eps0,
             omega_p^2/max(nu, omega_p)),
             diffusion h^2/D, chemistry / max relative rate), over alive particles.
    """

    cfl: float = 0.25
    acceleration: float = 0.25
    dielectric: float = 0.5
    diffusion: float = 0.2
    chemistry: float = 0.3

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _check_unit_interval(f"Safety.{f.name}", getattr(self, f.name)))


@dataclass(frozen=True)
class Solver:
    """Numerical choices (all static).

    field_method: "direct" | "tree" | "auto" | "mesh" (a Scene with a ``boundary``: "auto"
    means "mesh", the particle-mesh field with the electrodes; "direct" / "tree" are free space
    and refused there); mesh: (n0, n1) cells along r / x and intervals along z / y of the mesh
    field; mesh_h_max: the largest smoothing length the mesh deposit uses [m] (h is clipped to
    [largest mesh spacing, mesh_h_max] for the mesh only; None: 4 largest spacings; sets the
    static stencil); theta: tree opening angle;
    softening: the paper's alpha [m] for the pair field; field_kernel: None | "plummer" |
    "cubic" | "wendland_c2" (charge smeared over the kernel with the particles' h);
    sph_kernel: kernel of SPH sums; adapt_h: h_k = h_eta (1/N_k)^(1/d) of the particle's own
    species each step (h_iterations Newton iterations), capped at h_max_factor x the largest h
    at the last neighbour-list allocation (the list's cutoff); neighbor_capacity: multiplier on the allocated neighbour capacity;
    neighbor_skin: skin as a fraction of the cutoff (0: rebuild every step); neighbor_backend:
    "auto" (scipy cKDTree on CPU, jax-md cell lists on accelerators) | "kdtree" | "jax_md";
    transport_integrator: "euler" (one field evaluation per transport stage) or "midpoint"
    (RK2: two); drift_scheme: "explicit" or "semi_implicit" (v / (1 + dt sigma_k / eps0), the
    linearly implicit dielectric-relaxation correction, stable for any dt); ring_nodes: Gauss
    nodes per panel of the axisymmetric ring-averaged SPH kernel (jaxspark.sph_engine.ring_kernel);
    pair_list: "all" (the neighbour list holds every pair within the kernel supports) or
    "mobile" (pairs of two particles of immobile species are left out: their kernel terms feed
    only sums at an immobile particle over immobile neighbours, which no operator of such a
    scene reads; allowed only where that holds, see Scene: conservative coupling, no reactant
    of an immobile species, no chemistry time-step limit, photoionisation, adapt_h,
    refinement, smoothing or count-weighted density. The volumes and own densities the environment reports at
    immobile particles then come from their self term and mobile neighbours only);
    chemistry_method / chemistry_substeps: passed to jaxspark.chemistry.integrate;
    chemistry_coupling: "local" (eq. 5 as written: each particle's count changes by
    (n_new - n_old) V of its own species, the other species' densities SPH-interpolated; charge
    conserved only to SPH quadrature accuracy between species) or "conservative" (each reaction
    is counted once, at the particles of its first tracked reactant, as xi V events; the other
    species' changes are scattered onto their particles within the kernel support with
    normalised weights -- kernel weights for products, kernel x count for consumed reactants --
    so every species change of an event adds up exactly and a charge-conserving mechanism
    conserves the total charge to round-off; an event with no carrier of a needed species within
    the support is not made); "kernel_local": as "conservative", but the weights are the
    host particle's own kernel W(|x_k - x_l|, h_k), so a reaction's products land within its
    host's support (not in the product particles' supports), and where no particle of a
    product species is there the product becomes a new particle at the host's position, from
    a free slot (jaxspark.products; every geometry); its chemistry limiter is the own-species
    growth rate |dS_s/dn_s|; limit_chemistry: include the chemistry time-step limit (with
    chemistry and space charge the dielectric limit also resolves the conductivity the
    chemistry makes within the step, jaxspark.chemistry_coupling);
    smoothing: the paper's SPH smoothing of velocity and field;
    dt_fixed: a fixed time step [s] (no limiters; used for gradients and stability studies);
    dt_max: an upper bound [s]; safety: :class:`Safety`; tree_capacity: static interaction-list
    sizes of the tree field (a ``jaxspark.field.tree.TreeCapacity``; None: the default for
    theta). The driver grows it automatically when a chunk's tree lists overflow.
    refinement: None or a :class:`jaxspark.refine.Refinement` (adaptive splitting / merging of
    particles every ``refinement.every`` steps; the driver grows the state's spare slots).
    density: the SPH volume and own-species density of the step: "particle" (V_k = 1 / N_k,
    N_k = sum_j W_kj over same-species particles; own density c_k N_k) or "count_weighted"
    (n_s(x_k) = sum_{j in s} c_j W_kj, V_k = |c_k| / sum_{j in s_k} |c_j| W_kj: smooth where
    counts jump, e.g. at a refinement boundary; jaxspark.sph_engine.count_volume_from; its
    diffusion acts on the kernel-smoothed density, docs/benchmarks/refinement_convergence.json);
    None: "particle" (``density_form``).
    spare_capacity: when spawned reaction products ("kernel_local") find no free slot, the
    driver grows the State to (1 + spare_capacity) x its size and recomputes the chunk; 0: no
    growth, such a reaction is an error naming it and its species (jaxspark.products).
    product_companion ("kernel_local"): a reaction's product of another species goes whole onto
    the host's companion, the nearest particle of that species with the host's h within
    |x_l - x_k| <= f h_k (f = product_companion); a host without one whose product is
    significant spawns it at x_k with h_k, so the charge an avalanche makes is neutral where it
    forms (jaxspark.products.companions); 0 (default): the kernel-weighted placement only.
    """

    field_method: str = "direct"
    mesh: Optional[tuple] = None
    mesh_h_max: Optional[float] = None
    theta: float = 0.5
    softening: float = 0.0
    field_kernel: Optional[str] = "cubic"
    sph_kernel: str = "cubic"
    adapt_h: bool = False
    h_eta: float = 1.2
    h_iterations: int = 2
    h_max_factor: float = 2.0
    neighbor_capacity: float = 1.5
    neighbor_skin: float = 0.0
    neighbor_backend: str = "auto"
    transport_integrator: str = "euler"
    drift_scheme: str = "explicit"
    chemistry_method: str = "rosenbrock"
    chemistry_substeps: int = 4
    chemistry_coupling: str = "conservative"
    limit_chemistry: bool = True
    smoothing: bool = False
    dt_fixed: Optional[float] = None
    dt_max: float = math.inf
    safety: Safety = field(default_factory=Safety)
    tree_capacity: Optional[Any] = None
    refinement: Optional[Any] = None
    spare_capacity: float = 1.0
    density: Optional[str] = None
    product_companion: float = 0.0
    ring_nodes: int = 6
    pair_list: str = "all"

    @property
    def density_form(self) -> str:
        """The density the step uses: ``density``, or its default (see the class docstring)."""
        return "particle" if self.density is None else self.density

    def __post_init__(self):
        if self.refinement is not None:
            from .refine import Refinement

            if not isinstance(self.refinement, Refinement):
                raise _err("Solver.refinement", self.refinement, "None or a jaxspark.refine.Refinement")
        if self.tree_capacity is not None and not (hasattr(self.tree_capacity, "far")
                                                   and hasattr(self.tree_capacity, "near")):
            raise _err("Solver.tree_capacity", self.tree_capacity,
                       "None or a jaxspark.field.tree.TreeCapacity")
        if self.field_method not in FIELD_METHODS:
            raise _err("Solver.field_method", self.field_method, f"one of {FIELD_METHODS}")
        if self.field_kernel not in FIELD_KERNELS:
            raise _err("Solver.field_kernel", self.field_kernel, f"one of {FIELD_KERNELS}")
        if self.transport_integrator not in TRANSPORT_INTEGRATORS:
            raise _err("Solver.transport_integrator", self.transport_integrator,
                       f"one of {TRANSPORT_INTEGRATORS}")
        if self.drift_scheme not in DRIFT_SCHEMES:
            raise _err("Solver.drift_scheme", self.drift_scheme, f"one of {DRIFT_SCHEMES}")
        if self.density is not None and self.density not in DENSITY_FORMS:
            raise _err("Solver.density", self.density, f"None or one of {DENSITY_FORMS}")
        if self.chemistry_coupling not in CHEMISTRY_COUPLINGS:
            raise _err("Solver.chemistry_coupling", self.chemistry_coupling, f"one of {CHEMISTRY_COUPLINGS}")
        _check_nonneg("Solver.softening", self.softening)
        _check_nonneg("Solver.spare_capacity", self.spare_capacity)
        _check_nonneg("Solver.product_companion", self.product_companion)
        if self.mesh is not None:
            m = tuple(self.mesh)
            if len(m) != 2 or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                                      and v >= 4 for v in m):
                raise _err("Solver.mesh", self.mesh, "(n0, n1): two integers >= 4")
            object.__setattr__(self, "mesh", tuple(int(v) for v in m))
        if self.mesh_h_max is not None:
            object.__setattr__(self, "mesh_h_max", _check_pos("Solver.mesh_h_max", self.mesh_h_max))
        _check_pos("Solver.theta", self.theta)
        _check_pos("Solver.h_eta", self.h_eta)
        if not float(self.h_max_factor) >= 1.0:
            raise _err("Solver.h_max_factor", self.h_max_factor, "a factor >= 1")
        if not float(self.neighbor_capacity) >= 1.0:
            raise _err("Solver.neighbor_capacity", self.neighbor_capacity, "a multiplier >= 1")
        if self.neighbor_backend not in ("auto", "kdtree", "jax_md"):
            raise _err("Solver.neighbor_backend", self.neighbor_backend, "'auto', 'kdtree' or 'jax_md'")
        _check_nonneg("Solver.neighbor_skin", self.neighbor_skin)
        if int(self.chemistry_substeps) < 1:
            raise _err("Solver.chemistry_substeps", self.chemistry_substeps, "an integer >= 1")
        if isinstance(self.ring_nodes, bool) or int(self.ring_nodes) != self.ring_nodes or int(self.ring_nodes) < 1:
            raise _err("Solver.ring_nodes", self.ring_nodes, "an integer >= 1")
        if self.pair_list not in PAIR_LISTS:
            raise _err("Solver.pair_list", self.pair_list, f"one of {PAIR_LISTS}")
        if int(self.h_iterations) < 0:
            raise _err("Solver.h_iterations", self.h_iterations, "an integer >= 0")
        if self.dt_fixed is not None:
            object.__setattr__(self, "dt_fixed", _check_pos("Solver.dt_fixed", self.dt_fixed))
        _check_pos("Solver.dt_max", self.dt_max)
        if not isinstance(self.safety, Safety):
            raise _err("Solver.safety", self.safety, "a jaxspark.scene.Safety")


# ---------------------------------------------------------------------------------------------
def _compiled_part_only(scene, key):  # never called: the driver has its state
    raise RuntimeError(f"scene {scene.name!r}: the compiled part (Scene.without_setup()) has no "
                       "initial condition")


#: the keyword arguments of Scene(...) that go into its Setup
SETUP_KEYS = ("initial", "seed", "t_end", "reference", "stop")


@dataclass(frozen=True, init=False)
class Scene:
    """A complete static simulation description (hashable; see the module docstring): the part
    the step compiles plus a :class:`jaxspark.setup.Setup` (how a run starts and ends).

    name; geometry "3d" | "2d" | "axisym"; domain: ((lo, hi), ...) one pair per coordinate [m]
    (axisym: the first pair is r, with lo = 0 the symmetry axis). Without a ``boundary`` the
    sides are open: a particle that leaves the box is masked (alive = False) and its charge
    tallied as outflow; in axisym a particle crossing r = 0 is reflected (r -> -r, v_r -> -v_r).
    boundary: None or a ``jaxspark.field.Boundary`` with the domain as its box: the field is
    the particle-mesh field with its electrodes (``Solver.mesh``), and particles reaching a
    Dirichlet side are absorbed by that electrode, Neumann sides reflect, open sides let
    particles out (jaxspark.walls).
    photoionisation: None or a ``jaxspark.photo.Photoionisation`` (needs a boundary and a
    mechanism with its ionisation reaction): electron-ion pairs from the photoionisation source
    after each chemistry stage.
    species: tuple of :class:`ParticleSpecies` (State.species indexes it).
    observe_every K: observables every K steps; chunk_steps: steps per compiled chunk (a
    multiple of K); description: one paragraph for users (not compiled).
    setup: the Setup; ``Scene(..., initial=, seed=, t_end=, reference=, stop=)`` fill it (and
    ``scene.initial``, ``scene.seed``, ``scene.t_end``, ``scene.reference``, ``scene.stop``
    read it): initial: hashable callable (scene, key) -> State; reference: optional hashable
    callable (scene, t) -> dict of analytic values; t_end [s]: default run length; seed: PRNG
    seed for :meth:`initial_state`; stop: stop criteria (:mod:`jaxspark.stop`) for
    :meth:`make_stop`.
    observers: scene-specific observables, hashable callables ``ob(scene, state) -> array``
    with attributes ``name`` and ``unit`` (SI), recorded by jaxspark.run beside the built-in ones.
    """

    name: str
    geometry: str
    domain: tuple
    species: tuple
    gas: Gas = field(default_factory=Gas)
    external: ExternalField = field(default_factory=ExternalField)
    space_charge: bool = True
    energy: bool = False
    chemistry: Optional[str] = None
    solver: Solver = field(default_factory=Solver)
    observe_every: int = 10
    chunk_steps: int = 100
    description: str = ""
    observers: tuple = ()
    boundary: Optional[Any] = None
    photoionisation: Optional[Any] = None
    setup: Setup = field(default_factory=Setup)

    def __init__(self, name: str, geometry: str, domain: tuple, species: tuple,
                 initial: Optional[Callable] = None, gas: Optional[Gas] = None,
                 external: Optional[ExternalField] = None, space_charge: bool = True,
                 energy: bool = False, chemistry: Optional[str] = None,
                 solver: Optional[Solver] = None, t_end: Optional[float] = None,
                 observe_every: int = 10, chunk_steps: int = 100, seed: Optional[int] = None,
                 reference: Optional[Callable] = None, description: str = "", *,
                 setup: Optional[Setup] = None, stop: Optional[tuple] = None,
                 observers: tuple = (), plot_observables: Optional[tuple] = None,
                 plot_references: Optional[tuple] = None, boundary: Optional[Any] = None,
                 photoionisation: Optional[Any] = None):
        if setup is None:
            setup = Setup()
        elif not isinstance(setup, Setup):
            raise _err("Scene.setup", setup, "a jaxspark.setup.Setup")
        given = {"initial": initial, "seed": seed, "t_end": t_end, "reference": reference,
                 "stop": stop, "plot_observables": plot_observables,
                 "plot_references": plot_references}
        given = {k: v for k, v in given.items() if v is not None}
        if given:
            setup = dataclasses.replace(setup, **given)
        for k, v in (("name", name), ("geometry", geometry), ("domain", domain),
                     ("species", species), ("gas", Gas() if gas is None else gas),
                     ("external", ExternalField() if external is None else external),
                     ("space_charge", space_charge), ("energy", energy),
                     ("chemistry", chemistry), ("solver", Solver() if solver is None else solver),
                     ("observe_every", observe_every), ("chunk_steps", chunk_steps),
                     ("description", description), ("observers", observers),
                     ("boundary", boundary), ("photoionisation", photoionisation),
                     ("setup", setup)):
            object.__setattr__(self, k, v)
        self.__post_init__()

    # --- the setup ----------------------------------------------------------------------
    @property
    def initial(self) -> Callable:
        return self.setup.initial

    @property
    def seed(self) -> int:
        return self.setup.seed

    @property
    def t_end(self) -> float:
        return self.setup.t_end

    @property
    def plot_observables(self) -> tuple:
        return self.setup.plot_observables

    @property
    def plot_references(self) -> tuple:
        return self.setup.plot_references

    @property
    def reference(self) -> Optional[Callable]:
        return self.setup.reference

    @property
    def stop(self) -> tuple:
        return self.setup.stop

    def make_stop(self) -> Optional[Callable]:
        """A fresh stop callable ``(state, observables) -> reason | None`` for one run of this
        scene from its stop criteria (``jaxspark.run.iterate(..., stop=scene.make_stop())``;
        ``jaxspark run`` does that); None if the scene has none."""
        return self.setup.make_stop()

    def without_setup(self) -> "Scene":
        """The compiled part: this scene with a blank Setup (no initial condition, seed 0, no
        reference, no stop criteria) and no description. ``t_end`` stays: the step's fallback
        time step (when nothing else limits it) is t_end / 100. The compile caches key on it,
        so scenes that differ only in their Setup share the compiled step and chunk."""
        return dataclasses.replace(
            self, description="", setup=Setup(initial=_compiled_part_only, t_end=self.t_end))

    def compiled_part(self, params):
        """(:meth:`without_setup` with an external point charge Q as sign(Q) x 1 C, ``params``
        with ``log_external`` shifted by ln|Q|): the same dynamics (the step scales the point
        charge by exp(log_external); gradients w.r.t. log_external are unchanged, a shift),
        so scenes whose only other difference is the point charge's magnitude (the leader tip's
        charge is refitted per seed) share one compiled chunk."""
        model = self.without_setup()
        ext = model.external
        if (ext.kind == "point_charge" and ext.charge != 0.0 and isinstance(params, dict)
                and "log_external" in params):
            model = dataclasses.replace(
                model, external=dataclasses.replace(ext, charge=math.copysign(1.0, ext.charge)))
            params = dict(params, log_external=params["log_external"] + math.log(abs(ext.charge)))
        return model, params

    def __post_init__(self):
        check_geometry(self.geometry)
        d = spatial_dim(self.geometry)
        dom = tuple(tuple(float(v) for v in pair) for pair in self.domain)
        if len(dom) != d or any(len(p) != 2 for p in dom):
            raise _err("Scene.domain", self.domain, f"{d} (lo, hi) pairs for geometry {self.geometry!r}")
        for i, (lo, hi) in enumerate(dom):
            if not (hi > lo) or not (math.isfinite(lo) and math.isfinite(hi)):
                raise _err(f"Scene.domain[{i}]", (lo, hi), "finite lo < hi")
        if self.geometry == "axisym" and dom[0][0] < 0.0:
            raise _err("Scene.domain[0]", dom[0], "r range with lo >= 0 (lo = 0 is the axis)")
        object.__setattr__(self, "domain", dom)
        sp = tuple(self.species)
        if not sp:
            raise _err("Scene.species", self.species, "at least one ParticleSpecies")
        names = [s.name for s in sp]
        for s in sp:
            if not isinstance(s, ParticleSpecies):
                raise _err("Scene.species", s, "ParticleSpecies entries")
            if s.transport is None:
                raise ValueError(f"species {s.name!r}: no transport data; give "
                                 "ParticleSpecies(..., transport=Transport(...))")
        if len(set(names)) != len(names):
            raise _err("Scene.species", names, "unique species names")
        object.__setattr__(self, "species", sp)
        if self.solver.refinement is not None:
            self.solver.refinement.check(self.geometry, self.solver.adapt_h)
        if self.external.kind == "uniform" and len(self.external.vector) != d:
            raise _err("ExternalField.vector", self.external.vector, f"{d} components")
        if self.external.kind == "point_charge":
            if len(self.external.position) != d:
                raise _err("ExternalField.position", self.external.position, f"{d} coordinates")
            if any(v != 0.0 for v in self.external.position[:-1]):
                raise _err("ExternalField.position", self.external.position,
                           "a point on the z axis (all coordinates but the last 0)")
        if self.chemistry is not None and not isinstance(self.chemistry, str):
            from .chemistry.mechanism import Mechanism

            if not isinstance(self.chemistry, Mechanism):
                raise _err("Scene.chemistry", self.chemistry,
                           "None, a mechanism name or a jaxspark.chemistry.Mechanism")
        if self.chemistry is not None:
            from .transport import scene_mechanism

            scene_mechanism(self)  # ValueError now if the species do not fit the mechanism
        if int(self.observe_every) < 1:
            raise _err("Scene.observe_every", self.observe_every, "an integer >= 1")
        if int(self.chunk_steps) < 1 or int(self.chunk_steps) % int(self.observe_every):
            raise _err("Scene.chunk_steps", self.chunk_steps,
                       f"a positive multiple of observe_every = {self.observe_every}")
        obs = tuple(self.observers)
        for ob in obs:
            if not (callable(ob) and isinstance(getattr(ob, "name", None), str)
                    and isinstance(getattr(ob, "unit", None), str)):
                raise _err("Scene.observers", ob, "hashable callables (scene, state) -> array "
                           "with str attributes name and unit")
        object.__setattr__(self, "observers", obs)
        self._check_boundary(dom)
        self._check_pair_list()
        if self.photoionisation is not None:
            from .photo import Photoionisation

            if not isinstance(self.photoionisation, Photoionisation):
                raise _err("Scene.photoionisation", self.photoionisation,
                           "None or a jaxspark.photo.Photoionisation")
            self.photoionisation.check(self)
        if not callable(self.initial):
            raise _err("Scene.initial", self.initial, "a callable (scene, key) -> State")
        try:
            hash(self.observers)
        except TypeError as exc:
            raise _err("Scene.observers", self.observers,
                       f"hashable callables (e.g. frozen dataclasses): {exc}") from None

    def _check_pair_list(self) -> None:
        """Solver.pair_list "mobile" only where no operator sums immobile particles over
        immobile neighbours (see Solver)."""
        sv = self.solver
        if sv.pair_list != "mobile":
            return
        still = {i for i, s in enumerate(self.species) if s.transport.motion == "immobile"}

        def refuse(why):
            raise _err("Solver.pair_list", "mobile", f"'all' here: {why} (pairs of immobile "
                       "particles are needed)")

        if sv.adapt_h:
            refuse("adapt_h sets h from the own-species density")
        if sv.refinement is not None:
            refuse("refinement")
        if sv.smoothing:
            refuse("smoothing interpolates over all neighbours")
        if sv.density_form != "particle":
            refuse(f"density {sv.density_form!r}")
        if self.photoionisation is not None:
            refuse("photoionisation places ions by their volumes")
        if self.chemistry is not None:
            if sv.chemistry_coupling != "conservative":
                refuse(f"chemistry_coupling {sv.chemistry_coupling!r}")
            if sv.limit_chemistry:
                refuse("limit_chemistry evaluates each particle's own-species rate, ions included")
            from .transport import scene_mechanism

            mech = scene_mechanism(self)
            for name, ix in zip(mech.reaction_names, mech.reactant_indices):
                hit = [self.species[i].name for i in ix if i in still]
                if hit:
                    refuse(f"reaction {name!r} has the immobile reactant(s) {hit}")

    def _check_boundary(self, dom) -> None:
        """A ``boundary`` must be a jaxspark.field.Boundary of the scene's geometry whose box is
        the domain; its field is the mesh field (Solver.mesh given; "auto" or "mesh")."""
        sv = self.solver
        if self.boundary is None:
            if sv.field_method == "mesh":
                raise _err("Solver.field_method", "mesh", "a Scene with a boundary "
                           "(Scene(boundary=jaxspark.field.Boundary(...))) for 'mesh'")
            return
        from .field.boundary import Boundary
        from .field.mesh import check_solver_support

        b = self.boundary
        if not isinstance(b, Boundary):
            raise _err("Scene.boundary", b, "None or a jaxspark.field.Boundary")
        if b.geometry != self.geometry:
            raise _err("Scene.boundary", b.geometry, f"a Boundary of the scene's geometry {self.geometry!r}")
        if any(abs(a - c) > 1e-12 * max(1.0, abs(c)) for p, q in zip(b.box, dom) for a, c in zip(p, q)):
            raise _err("Scene.boundary", b.box, f"a box equal to Scene.domain {dom}")
        if sv.field_method in ("direct", "tree"):
            raise _err("Solver.field_method", sv.field_method,
                       "'auto' or 'mesh' in a Scene with a boundary (direct / tree are free space "
                       "and cannot impose the electrodes)")
        if sv.mesh is None:
            raise _err("Solver.mesh", None, "(n0, n1) mesh cells for the field of a Scene with a boundary")
        check_solver_support(b)
        b.check_mesh(sv.mesh)
        if sv.field_kernel not in ("cubic", "wendland_c2"):
            raise _err("Solver.field_kernel", sv.field_kernel,
                       "'cubic' or 'wendland_c2' (the mesh deposits with a compact kernel)")
        if self.external.is_on:
            raise _err("Scene.external", self.external.kind, "no ExternalField in a Scene with a "
                       "boundary (the applied field follows from the electrode potentials)")
        if sv.softening != 0.0:
            raise _err("Solver.softening", sv.softening, "0 with a boundary (the mesh smooths with the kernel)")

    @property
    def electrodes(self) -> tuple:
        """Names of the Dirichlet sides of ``boundary`` (the electrodes; () without one), in the
        order of StepInfo.electrode_charge and the electrode observables."""
        if self.boundary is None:
            return ()
        return tuple(n for n, k, _ in self.boundary.sides if k == "dirichlet")

    @property
    def uses_mesh(self) -> bool:
        """The step's field is the particle-mesh field of ``boundary``."""
        return self.boundary is not None

    # --- derived static facts ------------------------------------------------------------
    @property
    def dim(self) -> int:
        return spatial_dim(self.geometry)

    @property
    def box_edges(self) -> list:
        """Edge lengths of the domain box, [hi - lo per coordinate] m (H5MD box/edges)."""
        return [hi - lo for lo, hi in self.domain]

    @property
    def observable_units(self) -> dict:
        """Units of the observables jaxspark.run records."""
        from .observables import OBSERVABLE_UNITS

        return {**OBSERVABLE_UNITS, **{ob.name: ob.unit for ob in self.observers}}

    @property
    def n_species(self) -> int:
        return len(self.species)

    @property
    def species_names(self) -> tuple:
        return tuple(s.name for s in self.species)

    @property
    def charge_numbers(self) -> tuple:
        return tuple(s.charge_number for s in self.species)

    @property
    def masses(self) -> tuple:
        return tuple(s.mass for s in self.species)

    def species_index(self, name: str) -> int:
        if name not in self.species_names:
            raise _err("species name", name, f"one of {self.species_names}")
        return self.species_names.index(name)

    @property
    def has_diffusion(self) -> bool:
        return any(s.transport.has_diffusion for s in self.species)

    @property
    def has_pressure(self) -> bool:
        return any(s.transport.pressure for s in self.species)

    @property
    def has_chemistry(self) -> bool:
        """A mechanism is named and, restricted to the scene's species, has reactions (the
        net_charge mechanism has none: such a scene compiles no chemistry)."""
        if self.chemistry is None:
            return False
        from .transport import scene_mechanism

        return scene_mechanism(self).n_reactions > 0

    @property
    def has_field(self) -> bool:
        return self.space_charge or self.external.is_on or bool(self.electrodes)

    @property
    def needs_density(self) -> bool:
        """Whether the step needs SPH densities / volumes (hence a neighbour list)."""
        sv = self.solver
        mobile_charged = any(s.transport.motion != "immobile" and s.charge_number != 0
                             for s in self.species)
        dielectric_limit = (self.space_charge and mobile_charged and sv.dt_fixed is None)
        return bool(
            self.has_diffusion or self.has_pressure or self.has_chemistry
            or sv.smoothing or sv.adapt_h or sv.drift_scheme == "semi_implicit"
            or dielectric_limit or self.gas.heating
        )

    @property
    def needs_neighbors(self) -> bool:
        return self.needs_density

    # --- params, states, analytic answers -------------------------------------------------
    def default_params(self) -> dict:
        """The differentiable parameters (a dict pytree of float arrays; 0 = nominal).

        log_mobility (S,): mu -> mu exp(p) (momentum species: nu -> nu exp(-p));
        log_diffusion (S,): D -> D exp(p); log_energy_exchange (S,): nu' -> nu' exp(p);
        log_external: external field scaled by exp(p) (a bounded scene: its electrode potentials);
        chemistry: the restricted mechanism's default_params() (only with chemistry).
        """
        import jax.numpy as jnp

        s = self.n_species
        params = {
            "log_mobility": jnp.zeros((s,)),
            "log_diffusion": jnp.zeros((s,)),
            "log_energy_exchange": jnp.zeros((s,)),
            "log_external": jnp.zeros(()),
        }
        if self.has_chemistry:
            from .transport import scene_mechanism

            params["chemistry"] = scene_mechanism(self).default_params()
        return params

    def initial_state(self, key=None):
        """Build the initial State with ``initial(scene, key)`` and validate it against the scene.

        ``key`` defaults to PRNGKey(seed). Raises ValueError for particles outside the domain,
        unknown species indices, non-positive counts of an unsigned species, or a shape that
        does not match the geometry.
        """
        import jax

        if key is None:
            key = jax.random.PRNGKey(int(self.seed))
        state = self.initial(self, key)
        self.check_state(state)
        return state

    def check_state(self, state) -> None:
        """ValueError unless ``state`` is a valid starting state for this scene (host check)."""
        pos = np.asarray(state.positions)
        d = self.dim
        if pos.ndim != 2 or pos.shape[1] != d:
            raise _err("state.positions shape", pos.shape, f"(N, {d}) for geometry {self.geometry!r}")
        alive = np.asarray(state.alive)
        lo = np.array([p[0] for p in self.domain])
        hi = np.array([p[1] for p in self.domain])
        outside = alive & np.any((pos < lo) | (pos > hi), axis=1)
        if np.any(outside):
            k = int(np.argmax(outside))
            raise ValueError(f"state.positions: particle {k} at {pos[k].tolist()} is outside the "
                             f"domain {self.domain} at the start")
        spc = np.asarray(state.species)
        if np.any(spc < 0) or np.any(spc >= self.n_species):
            k = int(np.argmax((spc < 0) | (spc >= self.n_species)))
            raise _err(f"state.species[{k}]", int(spc[k]), f"an index in [0, {self.n_species})")
        counts = np.asarray(state.counts)
        if not np.all(np.isfinite(counts)):
            raise _err("state.counts", "non-finite", "finite counts")
        unsigned = np.array([not s.signed_counts for s in self.species])[spc]
        bad = alive & unsigned & ~(counts > 0)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ValueError(f"state.counts: particle {k} of species {self.species[spc[k]].name!r} "
                             f"has count {counts[k]!r}; expected > 0 (only species with "
                             "signed_counts=True may carry zero or negative counts)")
        if np.any(np.asarray(state.h) <= 0):
            raise _err("state.h", float(np.min(state.h)), "smoothing lengths > 0")

    def analytic(self, t):
        """The analytic answer at time ``t`` [s] (a dict), if the scene has a ``reference``."""
        if self.reference is None:
            raise ValueError(f"scene {self.name!r} has no analytic reference")
        return self.reference(self, t)

    def replace(self, **changes) -> "Scene":
        """A copy with fields replaced (dataclasses.replace; validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """A plain nested dict of the scene (for TOML / H5MD parameters): its fields with the
        Setup's flattened in (initial, t_end, seed, reference, stop). Callables and stop
        criteria appear as ``{"type": qualified name, **their dataclass fields}``."""

        def conv(x):
            if type(x).__name__ == "Mechanism":
                return {"type": "Mechanism", "name": x.name,
                        "reactions": [r.name for r in x.reactions]}
            if dataclasses.is_dataclass(x) and not isinstance(x, type):
                out = {"type": type(x).__qualname__} if not isinstance(
                    x, (Transport, ParticleSpecies, Gas, ExternalField, Safety, Solver)) else {}
                for f in dataclasses.fields(x):
                    out[f.name] = conv(getattr(x, f.name))
                return out
            if isinstance(x, (tuple, list)):
                return [conv(v) for v in x]
            if x is None:
                return "none"
            if isinstance(x, float) and math.isinf(x):
                return "inf"
            if callable(x):
                return {"type": getattr(x, "__qualname__", repr(x))}
            return x

        order = ("name", "geometry", "domain", "species", "initial", "gas", "external",
                 "space_charge", "energy", "chemistry", "solver", "t_end", "observe_every",
                 "chunk_steps", "seed", "reference", "description", "stop", "plot_observables",
                 "plot_references", "boundary", "photoionisation")
        return {"type": type(self).__qualname__, **{k: conv(getattr(self, k)) for k in order}}
