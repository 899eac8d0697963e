"""The composed particle step (the paper's Fig. 2: field -> smoothing -> chemistry -> move) and
time-step control.

``stepper = make_step(scene)`` (cached per scene) gives ``stepper.neighbors(state)`` (host: the
neighbour list the scene needs, or None) and ``stepper.step(state, params, nbrs, t_stop=inf) ->
(state, nbrs, StepInfo)``, one pure jit-compiled step (``stepper.step_fn``: the same, un-jitted).

With chemistry the step is Strang-split T(dt/2) C(dt) T(dt/2), else T(dt). T moves drift species
x += sign(q) mu(|E|) E tau, integrates momentum species M dv/dt = Q E - M nu v exactly for fixed E,
diffuses counts through the conservative SPH Laplacian, updates temperatures (eq. 3) if
``scene.energy``, reflects r < 0 in axisym and masks particles that leave the box (outflow
tallied). C integrates each particle's chemistry at its own density and the SPH-interpolated
densities of the other species ("conservative" coupling: charge conserved to round-off).

dt = min over alive particles of the safety-scaled limits: CFL h/|v|, acceleration sqrt(h/|a|),
dielectric 1/max(sigma/eps0, omega_p^2/nu), diffusion h^2/D, chemistry 1/max|S/n|, dt_max and
the time left to t_stop; the binding one is StepInfo.limiter (index into scene.LIMITERS).

Details: docs/internals/step.md.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING, Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
import numpy as np

from . import transport as tr
from .scene import LIMITERS, Scene
from .state import State
from .units import ELEMENTARY_CHARGE, EPS0, K_BOLTZMANN
from .sph_engine import quotient

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = ["StepInfo", "Env", "Stepper", "make_step", "particle_charges", "LIMITER_INDEX"]

LIMITER_INDEX = {name: i for i, name in enumerate(LIMITERS)}


class StepInfo(NamedTuple):
    """What one step did (all scalars unless noted; energies in J, charges in C).

    dt (s), limiter (int32 index into jaxspark.scene.LIMITERS), dt_limits (L,) every candidate,
    work: field work on the particles sum Q E.dx; joule: Joule heating (drift Q v.E dt and drag
    dissipation); loss: energy given to the gas (collisional exchange + vibrational relaxation);
    pressure_work; count_energy: energy carried by count changes (chemistry, diffusion);
    smoothing_energy: kinetic energy change by the SPH velocity smoothing; outflow_energy;
    outflow_charge (S,), outflow_counts (S,), chemistry_counts (S,) count change by chemistry;
    overflow (bool): the neighbour list overflowed (the step must be recomputed);
    field_overflow (bool): the tree field's interaction lists overflowed (its field is NaN; the
    driver grows Solver.tree_capacity and recomputes the chunk);
    capacity_overflow (bool): a refinement pass found too few free slots (the driver grows the
    state, jaxspark.refine.grown_state, and recomputes the chunk); spawned (S,): particles
    spawned by reaction products ("kernel_local" coupling, jaxspark.products); spawn_overflow
    (bool): spawned products found no free slot (the driver grows the State and recomputes);
    spawn_need (P,) bool: which (species, host) pairs of jaxspark.products.spawn_pairs spawned;
    electrode_charge (n_electrodes,): charge absorbed by each electrode (Scene.electrodes
    order; also in outflow_charge) [C].
    """

    dt: Float[Array, ""]
    limiter: Int[Array, ""]
    dt_limits: Float[Array, " limiters"]
    work: Float[Array, ""]
    joule: Float[Array, ""]
    loss: Float[Array, ""]
    pressure_work: Float[Array, ""]
    count_energy: Float[Array, ""]
    smoothing_energy: Float[Array, ""]
    outflow_energy: Float[Array, ""]
    outflow_charge: Float[Array, " species"]
    outflow_counts: Float[Array, " species"]
    chemistry_counts: Float[Array, " species"]
    overflow: Bool[Array, ""]
    field_overflow: Any = False
    capacity_overflow: Any = False
    spawned: Any = None
    spawn_overflow: Any = False
    spawn_need: Any = None
    electrode_charge: Any = None


class Env(NamedTuple):
    """The environment of every particle at one configuration (held fixed over a stage).

    E (N, d) V/m total field (own + external, SPH-smoothed if asked); E_abs (N,);
    number_density (N,) model-particle density of the particle's own species N_k [m^-d_k];
    volume (N,) V_k = 1/N_k, or |c_k| / sum_j |c_j| W_kj with Solver.density "count_weighted"
    (ones when the scene needs no SPH); densities (N, S) entity density of every species at the
    particle [m^-3] (own column = counts_k / V_k); rate_dielectric (N,)
    sigma_k/eps0 (drift) + omega_p^2/max(nu, omega_p) (momentum) [1/s]; nbrs: neighbour list;
    field_overflow: the tree field's lists overflowed (bool; False for the direct sum);
    pairs: the SPH pair geometry of this configuration (:class:`jaxspark.sph_engine.PairGeometry`;
    None without SPH), reused by the stages evaluated at the same positions, h, list and alive.
    """

    E: jax.Array
    E_abs: jax.Array
    number_density: jax.Array
    volume: jax.Array
    densities: jax.Array
    rate_dielectric: jax.Array
    nbrs: Any
    field_overflow: Any = False
    pairs: Any = None


class Stepper(NamedTuple):
    """make_step's result: neighbors(state, capacity_multiplier=1) host allocation (None if the
    scene needs none); step / step_fn (jitted / plain); environment(state, params, nbrs) jitted."""

    scene: Scene
    neighbors: Callable
    step: Callable
    step_fn: Callable
    environment: Callable


def particle_charges(scene: Scene, state: State) -> Float[Array, " n"]:
    """Q_k = e z_{s_k} counts_k, 0 for dead particles  [C] (C/m in 2d)."""
    z = jnp.asarray(scene.charge_numbers, state.counts.dtype)[state.species]
    return jnp.where(state.alive, ELEMENTARY_CHARGE * z * state.counts, 0.0)


# =============================================================================================
# adapters to the SPH / neighbour / field / chemistry modules (owned by other helpers)
# =============================================================================================
def _pairs(nbrs):
    return None if nbrs is None else getattr(nbrs, "idx", nbrs)


def _engine():
    from . import sph_engine

    return sph_engine


def pair_geometry(scene: Scene, state: State, nbrs, *, velocity_smoothing: bool = False):
    """The SPH pair geometry of ``state`` on the list ``nbrs`` (None without a list).

    It depends on (positions, h, pair indices, alive) only, so one geometry serves every SPH sum
    of the step at one configuration: the environment (densities, volumes, species densities,
    field smoothing), the transport stage that starts there (diffusion, pressure) and the
    chemistry coupling. The kernel terms asked for are those the scene's step uses (the ring
    kernel's derivatives only with diffusion or pressure); ``velocity_smoothing``: the Shepard
    kernel alone (the smoothing of moved velocities).
    """
    if nbrs is None:
        return None
    if velocity_smoothing:
        ask = dict(gather=False, symmetric=True, derivatives=0)
    else:
        deriv = 2 if scene.has_pressure else (1 if scene.has_diffusion else 0)
        ask = dict(gather=True, symmetric=True, derivatives=deriv)
    return _engine().pair_geometry(state.positions, state.h, _pairs(nbrs), state.alive,
                                   geometry=scene.geometry, kernel=scene.solver.sph_kernel,
                                   n_phi=int(scene.solver.ring_nodes), **ask)


def _geometry_at(scene: Scene, state: State, env):
    """env.pairs (env must be the environment at ``state``), or a new one on env.nbrs."""
    return env.pairs if env.pairs is not None else pair_geometry(scene, state, env.nbrs)


def _neighbor_cutoff(scene: Scene, h) -> float:
    """support x max(h) [m]; with adaptive h, times solver.h_max_factor (h may grow that much;
    sph.adapt_smoothing_length clamps it at cutoff / support)."""
    from .kernels import get_kernel

    grow = scene.solver.h_max_factor if scene.solver.adapt_h else 1.0
    return float(get_kernel(scene.solver.sph_kernel).support * np.max(np.asarray(h)) * grow)


def neighbor_backend(scene: Scene) -> str:
    """The scene's neighbour backend ("auto": scipy cKDTree on CPU, jax-md cell lists else)."""
    b = scene.solver.neighbor_backend
    if b == "auto":
        return "kdtree" if jax.default_backend() == "cpu" else "jax_md"
    return b


def _neighbor_growth(scene: Scene) -> float:
    """Room for h to grow between list rebuilds: solver.h_max_factor with adaptive h, else 1."""
    return float(scene.solver.h_max_factor) if scene.solver.adapt_h else 1.0


def _neighbor_radius(scene: Scene, h):
    """support x h [m], per particle: the radius each particle's SPH sums need."""
    from .kernels import get_kernel

    return get_kernel(scene.solver.sph_kernel).support * h


def inert_particles(scene: Scene, species):
    """(N,) bool: the particles whose pairs with each other the list leaves out
    (Solver.pair_list "mobile": those of immobile species), or None ("all")."""
    if scene.solver.pair_list != "mobile":
        return None
    still = np.asarray([sp.transport.motion == "immobile" for sp in scene.species])
    return jnp.asarray(still)[jnp.clip(jnp.asarray(species), 0, len(still) - 1)]


def _allocate_neighbors(scene: Scene, state: State, capacity_multiplier: float = 1.0):
    """A per-particle list (R_k = growth x support x h_k, skin neighbor_skin x R_k) whose cutoff
    support x max(h) x growth bounds every later R_k (and, through _adapt_h, h)."""
    from . import neighbors

    cutoff = _neighbor_cutoff(scene, state.h)
    span = max(hi - lo for lo, hi in scene.domain)
    return neighbors.allocate(
        state.positions, cutoff, geometry=scene.geometry,
        radius=_neighbor_radius(scene, np.asarray(state.h)), growth=_neighbor_growth(scene),
        capacity_multiplier=scene.solver.neighbor_capacity * capacity_multiplier,
        skin_fraction=scene.solver.neighbor_skin, mask=state.alive,
        backend=neighbor_backend(scene), box_margin=span + cutoff,
        inert=inert_particles(scene, state.species),
    )


def reallocate_neighbors(scene: Scene, start: State, failed_nbrs, end: State):
    """A larger list for a chunk that overflowed: from its start state, covering its end (radii
    from the larger of the start and end h)."""
    from . import neighbors

    span = max(hi - lo for lo, hi in scene.domain)
    h = np.maximum(np.asarray(start.h), np.asarray(end.h))
    radius = _neighbor_radius(scene, np.where(np.isfinite(h), h, np.asarray(start.h)))
    return neighbors.reallocate(start.positions, failed_nbrs, mask=start.alive,
                                cover=(end.positions,), radius=radius,
                                capacity_multiplier=scene.solver.neighbor_capacity,
                                box_margin=span + failed_nbrs.cutoff,
                                inert=inert_particles(scene, start.species))


def _update_neighbors(nbrs, positions, alive, radius=None, inert=None):
    from . import neighbors

    return neighbors.update(positions, nbrs, mask=alive, radius=radius, inert=inert)


def _overflowed(nbrs):
    from . import neighbors

    return neighbors.overflowed(nbrs)


def _external_field(scene: Scene, params):
    from .field import external

    ext = scene.external
    scale = jnp.exp(params["log_external"])
    if ext.kind == "uniform":
        return external.uniform_field(jnp.asarray(ext.vector) * scale)
    if ext.kind == "point_charge":
        return external.point_charge(ext.charge * scale, ext.position[-1], ext.softening)
    return None


def field_method(scene: Scene, n: int) -> str:
    """The field method the step uses for n particles: "direct", "tree" ("auto" resolved by
    the measured crossover, jaxspark.field.tree.choose_method) or "mesh" (a scene with a
    boundary: jaxspark.bounded)."""
    m = scene.solver.field_method
    if scene.uses_mesh:
        return "mesh"
    if scene.geometry == "1d":
        return "direct"  # sheets: exact Gauss sum (jaxspark.field.slab), no tree
    if m == "auto":
        from .field.tree import choose_method

        m = choose_method(int(n), scene.geometry)
    return m


def self_field_arguments(scene: Scene, state: State) -> dict:
    """Keyword arguments of the particles' own field as the step evaluates it (positions,
    charges [C], geometry, softening [m], kernel, h [m], mask; plus theta for the tree)."""
    sv = scene.solver
    kernel = sv.field_kernel
    return dict(positions=state.positions, charges=particle_charges(scene, state),
                geometry=scene.geometry, softening=sv.softening, kernel=kernel,
                h=state.h if kernel is not None else None, mask=state.alive)


def _self_field(scene: Scene, state: State, params, nbrs=None):
    """(E (N, d) V/m, tree-overflow flag) of the particles' own field (an SPH-kernel direct sum
    takes its near pairs from ``nbrs`` when the list covers the field kernel's support)."""
    from .field import electric_field

    method = field_method(scene, state.positions.shape[0])
    if method == "mesh":
        from .bounded import self_field

        # log_external scales the applied field: in a bounded scene, the electrode potentials
        return self_field(scene, state, jnp.exp(params["log_external"])), jnp.asarray(False)
    kw = self_field_arguments(scene, state)
    if method == "tree":
        from .field.tree import tree_electric_field

        E, info = tree_electric_field(**kw, theta=scene.solver.theta,
                                      capacity=scene.solver.tree_capacity, return_info=True)
        return E, info.overflow
    from .kernels import SOFTENED_KERNELS, get_kernel

    if nbrs is not None and kw["kernel"] in SOFTENED_KERNELS and (
            get_kernel(kw["kernel"]).support <= get_kernel(scene.solver.sph_kernel).support):
        from .field.near import listed_kernel_field  # the list's overflow: checked by run.py

        return listed_kernel_field(**kw, neighbors=nbrs), jnp.asarray(False)
    return electric_field(**kw, method="direct"), jnp.asarray(False)


# =============================================================================================
# environment
# =============================================================================================
def _species_masks(scene: Scene, state: State):
    return [(state.species == i) & state.alive for i in range(scene.n_species)]


def environment(scene: Scene, state: State, params, nbrs, pairs=None) -> Env:
    """Field, SPH volumes and species densities at the particles (see :class:`Env`).

    pairs: the pair geometry of this very configuration (:func:`pair_geometry` of ``state`` on
    ``nbrs``), to reuse; None: built here.
    """
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    d = state.positions.shape[1]
    S = scene.n_species
    sv = scene.solver
    if scene.needs_density and pairs is None:
        pairs = pair_geometry(scene, state, nbrs)

    # --- SPH: per-species model-particle density, volumes, species entity densities ------
    if scene.needs_density:
        eng = _engine()
        masks = _species_masks(scene, state)
        # N_k from the particle's own species: one pass over same-species pairs
        own_N = eng.density_from(pairs, eng.same_group(pairs, state.species))
        own_N = jnp.where(state.alive, own_N, 1.0)
        if sv.density_form == "count_weighted":
            # V_k = |c_k| / sum_j |c_j| W_kj (own species); n_s = sum_{j in s} c_j W_kj
            volume, densities = eng.count_volume_from(pairs, state.counts, state.species, S, own_N)
        else:
            volume = 1.0 / own_N
            # sum_j c_j W_kj over species-i neighbours, all species in one pass: interpolate the
            # columns (c N) [species i] with volumes V (a column is 0 off its species)
            own = state.counts * own_N
            vals = jnp.stack([jnp.where(masks[i], own, 0.0) for i in range(S)], axis=-1)
            ni = eng.interpolate_from(pairs, vals, volume)
            densities = jnp.where(state.species[:, None] == jnp.arange(S)[None, :], own[:, None], ni)
    else:
        own_N = jnp.ones((n,), dtype)
        volume = jnp.ones((n,), dtype)
        densities = jnp.zeros((n, S), dtype)

    # --- field -------------------------------------------------------------------------------
    E = jnp.zeros((n, d), dtype)
    field_overflow = jnp.asarray(False)
    if scene.space_charge or scene.uses_mesh:
        # named so a checkpointed rollout can keep it (policy SAVE_FIELD) instead of
        # recomputing the O(n^2) sum when it rematerialises the step in the backward pass
        E_self, field_overflow = _self_field(scene, state, params)
        E = E + checkpoint_name(E_self, "self_field")
    ext = _external_field(scene, params)
    if ext is not None:
        E = E + ext.field(state.positions, scene.geometry)
    if sv.smoothing and scene.has_field:
        eng = _engine()
        n_all = eng.density_from(pairs)
        v_all = jnp.where(state.alive, 1.0 / jnp.where(state.alive, n_all, 1.0), 0.0)
        E = eng.interpolate_from(pairs, E, v_all, normalize=True)
    E_abs = _norm(E)

    # --- local relaxation rate (dielectric limit / semi-implicit drift) ----------------------
    rate = jnp.zeros((n,), dtype)
    if scene.needs_density and scene.space_charge:
        N_gas = jnp.full((n,), scene.gas.number_density, dtype)
        mobilities = tr.mobility_of_each_species(scene, params, E_abs, N_gas)
        for i, sp in enumerate(scene.species):
            t = sp.transport
            if t.motion == "immobile" or sp.charge_number == 0:
                continue
            ni = jnp.abs(densities[:, i])
            qe = abs(sp.charge_number) * ELEMENTARY_CHARGE
            if t.motion == "drift":
                rate = rate + qe * ni * mobilities[i] / EPS0
            else:
                nu = tr.species_collision_frequency(scene, params, i, E_abs, N_gas)
                wp2 = ni * qe * qe / (EPS0 * sp.mass)
                rate = rate + wp2 / jnp.maximum(nu, jnp.sqrt(wp2))
    return Env(E, E_abs, own_N, volume, densities, rate, nbrs, field_overflow,
               pairs if scene.needs_density else None)


def _norm(v):
    """|v| over the last axis with a zero-safe gradient (double where)."""
    s = jnp.sum(v * v, axis=-1)
    ok = s > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1.0)), 0.0)


# =============================================================================================
# per-particle static tables
# =============================================================================================
class _Tables(NamedTuple):
    z: jax.Array
    mass: jax.Array
    is_drift: jax.Array
    is_mom: jax.Array
    nu_energy: jax.Array


def _tables(scene: Scene, state: State, params) -> _Tables:
    sp = state.species
    f = lambda vals: jnp.asarray(vals, state.counts.dtype)[sp]  # noqa: E731
    z = f(scene.charge_numbers)
    mass = f(scene.masses)
    is_drift = jnp.asarray([s.transport.motion == "drift" for s in scene.species])[sp]
    is_mom = jnp.asarray([s.transport.motion == "momentum" for s in scene.species])[sp]
    nu_e = f([s.transport.energy_exchange_frequency for s in scene.species])
    nu_e = nu_e * jnp.exp(params["log_energy_exchange"])[sp]
    return _Tables(z, mass, is_drift & state.alive, is_mom & state.alive, nu_e)


def _kinetic(scene, state, tab):
    """Directed kinetic energy of momentum species, sum 1/2 m |c| |v|^2  [J]."""
    v2 = jnp.sum(state.velocities**2, axis=-1)
    return jnp.sum(jnp.where(tab.is_mom, 0.5 * tab.mass * jnp.abs(state.counts) * v2, 0.0))


# =============================================================================================
# time-step control
# =============================================================================================
def _inf_like(x):
    return jnp.asarray(jnp.inf, x.dtype)


def _masked_min(values, mask):
    return jnp.min(jnp.where(mask, values, jnp.inf))


def _safe_div(a, b):
    ok = b > 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), jnp.inf)


_quotient = quotient  # x / y with a scale-safe derivative (jaxspark.sph_engine.quotient)


def _ratio(x, y):
    """x / y where y > 0, else 0 (double where; scale-safe derivative, see ``_quotient``)."""
    ok = y > 0
    return jnp.where(ok, _quotient(x, jnp.where(ok, y, 1.0)), 0.0)


def dt_limits(scene: Scene, state: State, env: Env, params, t_stop: Float[ArrayLike, ""]
              ) -> Float[Array, " limiters"]:
    """Candidate time steps, one per jaxspark.scene.LIMITERS entry  [s] (inf where unused)."""
    sv = scene.solver
    sf = sv.safety
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    tab = _tables(scene, state, params)
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    inf = _inf_like(state.time)
    lim = {name: inf for name in LIMITERS}
    remaining = jnp.maximum(t_stop - state.time, 0.0)
    lim["t_end"] = remaining
    if sv.dt_fixed is not None:
        lim["fixed"] = jnp.asarray(sv.dt_fixed, dtype)
        return _balance_last_steps(lim, remaining, halve=False)
    h = state.h
    mu = tr.species_mobility(scene, params, state.species, env.E_abs, N_gas)
    speed = jnp.where(tab.is_drift, mu * env.E_abs, 0.0)
    speed = jnp.where(tab.is_mom, _norm(state.velocities), speed)
    if any(s.transport.motion != "immobile" for s in scene.species):
        lim["cfl"] = sf.cfl * _masked_min(_safe_div(h, speed), state.alive)
    if any(s.transport.motion == "momentum" for s in scene.species):
        nu = tr.species_collision_frequency(scene, params, state.species, env.E_abs, N_gas)
        sgn = jnp.sign(state.counts)
        a = (ELEMENTARY_CHARGE * tab.z * sgn / tab.mass)[:, None] * env.E - nu[:, None] * state.velocities
        if scene.has_pressure:
            a = a + _pressure_acceleration(scene, state, env, tab)
        # displacement error of an unresolved acceleration: |a| dt^2/2 without drag, |a| dt / nu
        # once the drag relaxes v within 1/nu (the exact drag update handles the rest)
        amag = _norm(a)
        dt_acc = jnp.maximum(jnp.sqrt(_safe_div(h, amag)), _safe_div(h * nu, amag))
        lim["acceleration"] = sf.acceleration * _masked_min(dt_acc, tab.is_mom)
    if scene.needs_density and scene.space_charge:
        if scene.has_chemistry:
            from .chemistry_coupling import reactive_dielectric_dt

            dt_d = reactive_dielectric_dt(scene, state, env, params, sf.dielectric)
            lim["dielectric"] = _masked_min(dt_d, state.alive)
        else:
            lim["dielectric"] = sf.dielectric * _masked_min(_safe_div(1.0, env.rate_dielectric), state.alive)
    if scene.has_diffusion:
        D = tr.species_diffusion(scene, params, state.species, env.E_abs, N_gas)
        lim["diffusion"] = sf.diffusion * _masked_min(_safe_div(h * h, D), state.alive)
    if scene.has_chemistry and sv.limit_chemistry:
        if sv.chemistry_coupling == "kernel_local":
            from .chemistry_coupling import own_growth_rate

            rel = own_growth_rate(scene, state, env, params)
        else:
            rel = _chemistry_relative_rate(scene, state, env, params)
        lim["chemistry"] = sf.chemistry * sv.chemistry_substeps * _masked_min(_safe_div(1.0, rel), state.alive)
    lim["dt_max"] = jnp.asarray(sv.dt_max, dtype)
    finite_any = jnp.isfinite(jnp.min(jnp.stack([lim[k] for k in LIMITERS if k != "t_end"])))
    # nothing limits the step (e.g. everything immobile): take t_end/100 so runs still advance
    lim["fallback"] = jnp.where(finite_any, inf, jnp.asarray(scene.t_end / 100.0, dtype))
    return _balance_last_steps(lim, remaining)


# a last step may exceed the binding limiter by this fraction instead of leaving a sliver
LAST_STEP_STRETCH = 1e-6


def _balance_last_steps(lim, remaining, halve=True):
    """Stack the limits, with the t_end entry set so a run ends without a sliver step.

    With dt the smallest other limit and r = t_stop - t the time left: r <= (1 + s) dt takes r
    (s = LAST_STEP_STRETCH; other entries below r are raised just above it for that step); dt < r < 2 dt
    takes r/2, so the last two steps share the remainder (each > dt/2; not with
    ``halve=False``, the dt_fixed case, which keeps its fixed steps); otherwise the t_end entry
    is r and does not bind.
    """
    names = [k for k in LIMITERS if k != "t_end"]
    others = jnp.min(jnp.stack([lim[k] for k in names]))
    stretch = remaining <= others * (1.0 + LAST_STEP_STRETCH)
    halve = (~stretch) & (remaining < 2.0 * others) & halve
    # one ulp above the remainder, so the t_end entry binds that step (the ulp carries no
    # derivative: nextafter has none, d above / d remaining = 1)
    r0 = jax.lax.stop_gradient(remaining)
    above = remaining + (jnp.nextafter(r0, jnp.inf) - r0)
    out = {k: jnp.where(stretch & (lim[k] <= remaining), above, lim[k]) for k in names}
    out["t_end"] = jnp.where(halve, 0.5 * remaining, remaining)
    return jnp.stack([out[k] for k in LIMITERS])


def _chemistry_relative_rate(scene, state, env, params):
    """|dn_s/dt| / |n_s| of each particle's own species [1/s]."""
    mech = tr.scene_mechanism(scene)
    n = state.positions.shape[0]
    src = mech.source(env.densities, env.E_abs, jnp.full((n,), scene.gas.number_density),
                      state.gas_temperature, None, params.get("chemistry"))
    own_src = jnp.take_along_axis(src, state.species[:, None], axis=1)[:, 0]
    own = jnp.take_along_axis(env.densities, state.species[:, None], axis=1)[:, 0]
    return _safe_div(jnp.abs(own_src), jnp.abs(own)) * jnp.where(jnp.abs(own) > 0, 1.0, 0.0)


# =============================================================================================
# transport stage
# =============================================================================================
def _zero_ledger(scene, dtype):
    z = jnp.zeros((), dtype)
    zs = jnp.zeros((scene.n_species,), dtype)
    return dict(work=z, joule=z, loss=z, pressure_work=z, count_energy=z, smoothing_energy=z,
                outflow_energy=z, outflow_charge=zs, outflow_counts=zs, chemistry_counts=zs,
                spawned=zs,
                electrode_charge=jnp.zeros((len(scene.electrodes),), dtype))


def _add(a, b):
    return {k: a[k] + b[k] for k in a}


def _specific_energy(tab, state):
    """Energy carried per entity by particle k: (3/2) k T + (1/2) m |v|^2 (momentum)  [J]."""
    ke = jnp.where(tab.is_mom, 0.5 * tab.mass * jnp.sum(state.velocities**2, axis=-1), 0.0)
    return 1.5 * K_BOLTZMANN * state.temperature + ke


def _move(scene, state, env, params, tau, tab, semi_implicit_tau, pairs=None):
    """Displacements, new velocities, heating and work for one stage (no bookkeeping)."""
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    c = state.counts
    cabs = jnp.abs(c)
    sgn = jnp.sign(tab.z) * jnp.sign(c)
    Q = jnp.where(state.alive, ELEMENTARY_CHARGE * tab.z * c, 0.0)
    E = env.E
    zeros = jnp.zeros_like(state.positions)
    dx = zeros
    v_new = zeros
    heat = jnp.zeros((n,), dtype)
    work = jnp.zeros((n,), dtype)
    pwork = jnp.zeros((n,), dtype)
    if any(s.transport.motion == "drift" for s in scene.species):
        mu = tr.species_mobility(scene, params, state.species, env.E_abs, N_gas)
        if scene.solver.drift_scheme == "semi_implicit":
            mu = mu / (1.0 + semi_implicit_tau * env.rate_dielectric)
        vd = tr.drift_velocity(E, mu, sgn)
        pd = Q * jnp.sum(vd * E, axis=-1)  # W
        m = tab.is_drift
        dx = jnp.where(m[:, None], vd * tau, dx)
        v_new = jnp.where(m[:, None], vd, v_new)
        heat = jnp.where(m, pd * tau, heat)
        work = jnp.where(m, pd * tau, work)
    if any(s.transport.motion == "momentum" for s in scene.species):
        nu = tr.species_collision_frequency(scene, params, state.species, env.E_abs, N_gas)
        a_field = (ELEMENTARY_CHARGE * tab.z * jnp.sign(c) / tab.mass)[:, None] * E
        a_p = _pressure_acceleration(scene, state, env, tab, pairs) if scene.has_pressure else zeros
        a = a_field + a_p
        v1, dxm, diss, _ = tr.exact_drag_update(state.velocities, a, nu, tau)
        M = tab.mass * cabs
        m = tab.is_mom
        dx = jnp.where(m[:, None], dxm, dx)
        v_new = jnp.where(m[:, None], v1, v_new)
        heat = jnp.where(m, M * diss, heat)
        work = jnp.where(m, M * jnp.sum(a_field * dxm, axis=-1), work)
        pwork = jnp.where(m, M * jnp.sum(a_p * dxm, axis=-1), pwork)
    alive = state.alive
    dx = jnp.where(alive[:, None], dx, 0.0)
    v_new = jnp.where(alive[:, None], v_new, state.velocities)
    return dx, v_new, jnp.where(alive, heat, 0.0), jnp.where(alive, work, 0.0), jnp.where(alive, pwork, 0.0)


def _pressure_acceleration(scene, state, env, tab, pairs=None):
    """-grad(n k T) / (m n) per species via the SPH gradient, all species in one pass over
    same-species pairs  [m/s^2]; pairs: the geometry at ``state`` (default env's)."""
    eng = _engine()
    pg = _geometry_at(scene, state, env) if pairs is None else pairs
    S = scene.n_species
    press = jnp.asarray([sp.transport.pressure for sp in scene.species])[state.species] & state.alive
    onehot = state.species[:, None] == jnp.arange(S)[None, :]
    n_own = jnp.abs(jnp.sum(jnp.where(onehot, env.densities, 0.0), axis=-1))
    p = n_own * K_BOLTZMANN * state.temperature
    g = eng.gradient_from(pg, jnp.where(press, p, 0.0)[:, None], env.volume, correct=True,
                          pair_mask=eng.same_group(pg, state.species))[:, 0]
    mass = jnp.asarray(scene.masses, state.positions.dtype)[state.species]
    ok = n_own > 0
    a = -g / (mass * jnp.where(ok, n_own, 1.0))[:, None]
    return jnp.where((press & ok)[:, None], a, jnp.zeros_like(state.positions))


def _diffuse(scene, state, env, params, tau, pairs=None):
    """Explicit conservative SPH diffusion of counts over tau, every diffusing species in one pass
    over same-species pairs: new counts. pairs: the geometry at ``state`` (default env's)."""
    eng = _engine()
    pg = _geometry_at(scene, state, env) if pairs is None else pairs
    n = state.positions.shape[0]
    N_gas = jnp.full((n,), scene.gas.number_density, state.positions.dtype)
    D = tr.species_diffusion(scene, params, state.species, env.E_abs, N_gas)
    diffusing = jnp.asarray([sp.transport.has_diffusion for sp in scene.species])
    mask = diffusing[state.species] & state.alive
    rate = eng.diffusion_from(pg, jnp.where(mask, state.counts, 0.0), jnp.where(mask, D, 0.0),
                              env.volume, pair_mask=eng.same_group(pg, state.species))
    return state.counts + jnp.where(mask, rate * tau, 0.0)


def _boundaries(scene, old: State, new: State, tab, ledger):
    """Axis reflection (axisym) and open boundaries: mask leavers, tally their outflow; with a
    Scene.boundary the side rules of jaxspark.walls (electrodes absorb, Neumann reflects)."""
    pos, vel = new.positions, new.velocities
    absorbed = None
    if scene.boundary is not None:
        from .walls import wall_update

        pos, vel, inside, absorbed = wall_update(scene, pos, vel)
    else:
        if scene.geometry == "axisym":
            neg = pos[:, 0] < 0
            pos = pos.at[:, 0].set(jnp.abs(pos[:, 0]))
            vel = vel.at[:, 0].set(jnp.where(neg, -vel[:, 0], vel[:, 0]))
        lo = jnp.asarray([p[0] for p in scene.domain], pos.dtype)
        hi = jnp.asarray([p[1] for p in scene.domain], pos.dtype)
        inside = jnp.all((pos >= lo) & (pos <= hi), axis=1)
    leaving = new.alive & ~inside
    new = new._replace(positions=pos, velocities=vel)
    cabs = jnp.abs(new.counts)
    e_particle = cabs * _specific_energy(tab, new) + new.vib_energy
    S = scene.n_species
    onehot = (new.species[:, None] == jnp.arange(S)[None, :]) & leaving[:, None]
    z = jnp.asarray(scene.charge_numbers, pos.dtype)
    ledger = dict(ledger)
    ledger["outflow_energy"] = ledger["outflow_energy"] + jnp.sum(jnp.where(leaving, e_particle, 0.0))
    out_counts = jnp.sum(jnp.where(onehot, new.counts[:, None], 0.0), axis=0)
    ledger["outflow_counts"] = ledger["outflow_counts"] + out_counts
    ledger["outflow_charge"] = ledger["outflow_charge"] + ELEMENTARY_CHARGE * z * out_counts
    if absorbed is not None and absorbed.shape[1]:
        q = ELEMENTARY_CHARGE * z[new.species] * new.counts
        hit = absorbed & leaving[:, None]
        ledger["electrode_charge"] = ledger["electrode_charge"] + jnp.sum(
            jnp.where(hit, q[:, None], 0.0), axis=0)
    return new._replace(alive=new.alive & ~leaving), ledger


def transport_stage(scene: Scene, state: State, env: Env, params, tau, pairs=None):
    """One transport stage over tau with the environment ``env`` held fixed.

    pairs: the SPH pair geometry at ``state`` on env.nbrs (diffusion, pressure); default
    env.pairs, which assumes env is the environment at ``state`` (else pass it).
    Returns (new state, ledger dict of this stage's energy/charge terms).
    """
    dtype = state.positions.dtype
    tab = _tables(scene, state, params)
    ledger = _zero_ledger(scene, dtype)
    if scene.needs_density and pairs is None:
        pairs = _geometry_at(scene, state, env)
    dx, v_new, heat, work, pwork = _move(scene, state, env, params, tau, tab, tau, pairs)
    cabs = jnp.abs(state.counts)
    g = scene.gas.vibrational_fraction
    T, vib, Tg = state.temperature, state.vib_energy, state.gas_temperature
    safe_tau = jnp.where(tau > 0, tau, 1.0)
    H = jnp.where(tau > 0, heat / safe_tau, 0.0)  # mean heating power over the stage, W
    if scene.energy:
        T, loss = tr.energy_update(T, Tg, H, cabs, tab.nu_energy, g, tau)
        tau_vt = scene.gas.vibrational_relaxation_time
        if g > 0.0:
            vib, relaxed = tr.vibrational_update(vib, H, g, tau_vt, tau)
        else:
            relaxed = jnp.zeros_like(loss)
        T = jnp.where(state.alive, T, state.temperature)
        vib = jnp.where(state.alive, vib, state.vib_energy)
        to_gas = jnp.where(state.alive, loss + relaxed, 0.0)
    else:
        to_gas = heat
    if scene.gas.heating:
        # the gas in the particle's volume V_k: c_v k N_gas V_k dT_gas = energy received
        cv = scene.gas.heat_capacity * K_BOLTZMANN
        Tg = Tg + jnp.where(state.alive, to_gas / (cv * scene.gas.number_density * env.volume), 0.0)
    moved = state._replace(positions=state.positions + dx, velocities=v_new, temperature=T,
                           vib_energy=vib, gas_temperature=Tg)
    ledger["work"] = jnp.sum(work)
    ledger["joule"] = jnp.sum(heat)
    ledger["loss"] = jnp.sum(to_gas)
    ledger["pressure_work"] = jnp.sum(pwork)
    if scene.has_diffusion:
        new_counts = _diffuse(scene, state, env, params, tau, pairs)
        dabs = jnp.abs(new_counts) - cabs
        ledger["count_energy"] = jnp.sum(jnp.where(state.alive, dabs * _specific_energy(tab, moved), 0.0))
        moved = moved._replace(counts=new_counts)
    if scene.solver.smoothing and any(s.transport.motion == "momentum" for s in scene.species):
        moved, de = _smooth_velocities(scene, moved, env, tab)
        ledger["smoothing_energy"] = de
    moved, ledger = _boundaries(scene, state, moved, tab, ledger)
    return moved, ledger


def _smooth_velocities(scene, state, env, tab):
    """The paper's SPH smoothing of momentum-species velocities (within each species; all
    species in one Shepard pass over same-species pairs, at the moved positions)."""
    eng = _engine()
    pg = pair_geometry(scene, state, env.nbrs, velocity_smoothing=True)
    k0 = _kinetic(scene, state, tab)
    v = state.velocities
    mom = jnp.asarray([sp.transport.motion == "momentum" for sp in scene.species])
    mask = mom[state.species] & state.alive
    vs = eng.interpolate_from(pg, jnp.where(mask[:, None], v, 0.0), env.volume, normalize=True,
                              pair_mask=eng.same_group(pg, state.species))
    state = state._replace(velocities=jnp.where(mask[:, None], vs, v))
    return state, _kinetic(scene, state, tab) - k0


# =============================================================================================
# chemistry stage
# =============================================================================================
def chemistry_stage(scene: Scene, state: State, env: Env, params, dt):
    """Per-particle chemistry over dt (scene.solver.chemistry_coupling: "conservative" or
    "local", see jaxspark.scene.Solver). Returns (state, ledger)."""
    from . import chemistry

    mech = tr.scene_mechanism(scene)
    n = state.positions.shape[0]
    dtype = state.positions.dtype
    sv = scene.solver
    N_gas = jnp.full((n,), scene.gas.number_density, dtype)
    dens = env.densities
    new, amounts = chemistry.integrate(mech, dens, env.E_abs, N_gas, state.gas_temperature, dt,
                                       params.get("chemistry"), method=sv.chemistry_method,
                                       substeps=sv.chemistry_substeps, return_amounts=True)
    if sv.chemistry_coupling == "local":
        own_old = jnp.take_along_axis(dens, state.species[:, None], axis=1)[:, 0]
        own_new = jnp.take_along_axis(new, state.species[:, None], axis=1)[:, 0]
        dc = jnp.where(state.alive, (own_new - own_old) * env.volume, 0.0)
    elif sv.chemistry_coupling == "kernel_local":
        return _local_products_stage(scene, mech, state, env, params, amounts)
    else:
        dc = _conservative_changes(scene, mech, state, env, amounts)
    tab = _tables(scene, state, params)
    counts = state.counts + dc
    ledger = _zero_ledger(scene, dtype)
    dabs = jnp.abs(counts) - jnp.abs(state.counts)
    ledger["count_energy"] = jnp.sum(jnp.where(state.alive, dabs * _specific_energy(tab, state), 0.0))
    onehot = (state.species[:, None] == jnp.arange(scene.n_species)[None, :])
    ledger["chemistry_counts"] = jnp.sum(jnp.where(onehot, dc[:, None], 0.0), axis=0)
    return state._replace(counts=counts), ledger


def _local_products_stage(scene, mech, state, env, params, amounts):
    """chemistry_stage of the "kernel_local" coupling (jaxspark.products): products within the
    host's support, spawned from free slots where no carrier is there."""
    from . import products

    dtype = state.positions.dtype
    dc, spawn, info = products.local_changes(scene, mech, state, env.volume, amounts,
                                             _pairs(env.nbrs))
    tab = _tables(scene, state, params)
    counts = state.counts + dc
    ledger = _zero_ledger(scene, dtype)
    dabs = jnp.abs(counts) - jnp.abs(state.counts)
    e_spec = _specific_energy(tab, state)
    onehot = (state.species[:, None] == jnp.arange(scene.n_species)[None, :])
    changes = jnp.sum(jnp.where(onehot, dc[:, None], 0.0), axis=0)
    new = products.apply_spawns(state._replace(counts=counts), spawn)
    slots, amt, sp = spawn
    if slots.shape[0]:
        placed = slots < state.positions.shape[0]
        got = jnp.where(placed, amt, 0.0)
        changes = changes + jax.ops.segment_sum(got, sp, num_segments=scene.n_species)
        T_new = jnp.repeat(state.gas_temperature, slots.shape[0] // state.positions.shape[0])
        e_new = jnp.sum(got * 1.5 * K_BOLTZMANN * T_new)
    else:
        e_new = jnp.zeros((), dtype)
    ledger["count_energy"] = jnp.sum(jnp.where(state.alive, dabs * e_spec, 0.0)) + e_new
    ledger["chemistry_counts"] = changes
    ledger["spawned"] = info.spawned
    ledger["spawn_overflow"] = info.overflow
    ledger["spawn_need"] = info.need
    return new, ledger


def _photoionisation_stage(scene, state, env, params, dt, ledger):
    """Electron-ion pairs of jaxspark.photo over dt, booked as chemistry (counts, energy)."""
    from .photo import photoionisation_changes

    dc = photoionisation_changes(scene, state, env, params, dt)
    tab = _tables(scene, state, params)
    ledger = dict(ledger)
    ledger["count_energy"] = ledger["count_energy"] + jnp.sum(
        jnp.where(state.alive, jnp.abs(dc) * _specific_energy(tab, state), 0.0))
    onehot = (state.species[:, None] == jnp.arange(scene.n_species)[None, :])
    ledger["chemistry_counts"] = ledger["chemistry_counts"] + jnp.sum(
        jnp.where(onehot, dc[:, None], 0.0), axis=0)
    return state._replace(counts=state.counts + dc), ledger


def _reaction_hosts(mech) -> tuple:
    """Host species index of every reaction: its first tracked reactant (else first product)."""
    nu = np.asarray(mech.stoichiometry)
    hosts = []
    for j, ix in enumerate(mech.reactant_indices):
        if ix:
            hosts.append(int(ix[0]))
        else:
            hosts.append(int(np.argmax(nu[:, j] > 0)))
    return tuple(hosts)


def _conservative_changes(scene, mech, state, env, amounts):
    """Count changes (N,) from per-reaction amounts xi (N, R) m^-3, each reaction counted once
    at its host species' particles and scattered onto the other species with normalised kernel
    weights (see jaxspark.scene.Solver.chemistry_coupling)."""
    eng = _engine()
    pg = _geometry_at(scene, state, env)
    nu = np.asarray(mech.stoichiometry)  # (S, R)
    hosts = _reaction_hosts(mech)
    S, R = nu.shape
    masks = _species_masks(scene, state)
    V = env.volume
    c = state.counts
    ev = jnp.where(state.alive[:, None], amounts * V[:, None], 0.0)  # events in each volume
    ones = jnp.ones_like(c)
    # normalisations at every particle: sum_l W_kl g_l over species-s particles, g = 1 or |c_l|
    # (all species in one pass: a column is 0 off its species, so it sums that species only)
    norm_species = [s for s in range(S) if any(nu[s, j] != 0 and hosts[j] != s for j in range(R))]
    norms = {}
    if norm_species:
        cols = []
        for s in norm_species:
            vals = jnp.stack([jnp.ones_like(c), jnp.abs(c)], axis=-1)
            cols.append(jnp.where(masks[s][:, None], vals, 0.0))
        allv = jnp.concatenate(cols, axis=-1)
        # each column is 0 off its species, so one pass serves every species mask
        got = eng.interpolate_from(pg, allv, ones)
        norms = {s: got[:, 2 * i: 2 * i + 2] for i, s in enumerate(norm_species)}
    # an event needs a carrier of every other species it changes
    feasible = jnp.ones_like(ev, dtype=bool)
    for j in range(R):
        host_ok = state.species == hosts[j]
        ok = host_ok
        for s in range(S):
            if nu[s, j] == 0 or s == hosts[j]:
                continue
            col = 0 if nu[s, j] > 0 else 1
            ok = ok & (norms[s][:, col] > 0)
        feasible = feasible.at[:, j].set(ok)
    ev = jnp.where(feasible, ev, 0.0)
    nu_j = jnp.asarray(nu, ev.dtype)
    # own changes of host particles
    own = jnp.zeros_like(c)
    for j in range(R):
        h = hosts[j]
        if nu[h, j] != 0:
            own = own + jnp.where(state.species == h, nu[h, j] * ev[:, j], 0.0)
    dc = own
    # scatter to the other species: every (receiver s, host hs) pair in one pass
    cols, targets = [], []
    for s in range(S):
        if s not in norms:
            continue
        for hs in sorted({hosts[j] for j in range(R) if nu[s, j] != 0 and hosts[j] != s}):
            js = [j for j in range(R) if hosts[j] == hs and nu[s, j] != 0]
            prod = sum(jnp.where(nu_j[s, j] > 0, nu_j[s, j] * ev[:, j], 0.0) for j in js)
            cons = sum(jnp.where(nu_j[s, j] < 0, nu_j[s, j] * ev[:, j], 0.0) for j in js)
            nk = norms[s]
            a_p, a_c = _ratio(prod, nk[:, 0]), _ratio(cons, nk[:, 1])
            vals = jnp.stack([a_p, a_c], axis=-1)
            cols.append(jnp.where(masks[hs][:, None], vals, 0.0))
            targets.append(s)
    if cols:
        # the interpolation at l sums V_k vals_k W_lk over hosts k: a gather that is the
        # transpose of the normalised scatter, so sum_l of what arrives equals what left
        allv = jnp.concatenate(cols, axis=-1)
        got = eng.interpolate_from(pg, allv, ones)
        for i, s in enumerate(targets):
            recv = got[:, 2 * i] + jnp.abs(c) * got[:, 2 * i + 1]
            dc = dc + jnp.where(masks[s], recv, 0.0)
    return jnp.where(state.alive, dc, 0.0)


# =============================================================================================
# the composed step
# =============================================================================================
def _stage(scene, state, env, params, tau, nbrs):
    """Transport stage with the scene's integrator; returns (state, ledger, nbrs)."""
    if scene.solver.transport_integrator == "midpoint":
        tab = _tables(scene, state, params)
        dx, *_ = _move(scene, state, env, params, 0.5 * tau, tab, 0.5 * tau)
        half = state._replace(positions=_reflect_axis(scene, state.positions + dx))
        nbrs = _maybe_update(scene, nbrs, half.positions, half.alive, half.h, half.species)
        env = environment(scene, half, params, nbrs)
        # diffusion and pressure at the stage start, on the half-step list: a new geometry
        pairs = pair_geometry(scene, state, nbrs) if scene.needs_density else None
        new, ledger = transport_stage(scene, state, env, params, tau, pairs)
        return new, ledger, nbrs, env.field_overflow
    new, ledger = transport_stage(scene, state, env, params, tau)
    return new, ledger, nbrs, env.field_overflow


def _reflect_axis(scene, pos):
    if scene.geometry == "axisym":
        return pos.at[:, 0].set(jnp.abs(pos[:, 0]))
    return pos


def _maybe_update(scene, nbrs, positions, alive, h=None, species=None):
    """The list updated for positions (and, given h, rebuilt where h grew past its radii;
    given species, with the inert flags of Solver.pair_list)."""
    if nbrs is None:
        return None
    radius = None if h is None else _neighbor_radius(scene, h)
    inert = None if species is None else inert_particles(scene, species)
    return _update_neighbors(nbrs, positions, alive, radius, inert)


def _adapt_h(scene, state, nbrs):
    """h_k = eta (1/N_k)^(1/d) from the particle's own species (fixed Newton iterations; every
    species in one loop over same-species pairs; clamped at R_k / support of a per-particle
    list, else at cutoff / support)."""
    if not scene.solver.adapt_h:
        return state
    from . import sph
    from .kernels import get_kernel

    eng = _engine()
    sv = scene.solver
    pg = eng.pair_geometry(state.positions, state.h, _pairs(nbrs), state.alive,
                           geometry=scene.geometry, kernel=sv.sph_kernel, gather=False,
                           symmetric=False)  # separations only
    lo, hi = sph.smoothing_length_bounds(nbrs, sv.sph_kernel)
    if getattr(nbrs, "per_particle", False):  # h_k <= R_k / support: the list stays valid
        hi = jnp.log(jnp.where(state.alive, nbrs.radius, jnp.exp(hi))
                     / get_kernel(sv.sph_kernel).support)
    h = eng.adapt_from(pg, state.h, float(sv.h_eta), int(sv.h_iterations), lo, hi,
                       pair_mask=eng.same_group(pg, state.species))
    return state._replace(h=jnp.where(state.alive, h, state.h))


def _refine(scene, start, state, active, nbrs, env):
    """Every ``refinement.every`` steps, at the end of an active step, one refinement pass
    (jaxspark.refine.refine_pass) on the step's result ``state``: criteria from the environment
    ``env`` of the step's start ``start`` (|E|, densities: a particle's own values, one step
    old; Region criteria at the new positions), merge pairs from env's pair distances. When it
    changed particles the list is marked for a rebuild (reference positions of the living set
    one skin away), which the next step's list update does before its adapt_h and environment: the
    pass step computes no second environment. Returns (state, nbrs, capacity overflow)."""
    ref = scene.solver.refinement
    if ref is None or nbrs is None:
        return state, nbrs, jnp.asarray(False)
    import dataclasses

    from . import refine
    from .kernels import get_kernel

    n = state.positions.shape[0]
    idx = _pairs(env.nbrs)
    dens = env.densities[jnp.arange(n), start.species]
    h_cap = min(ref.h_max, nbrs.cutoff / get_kernel(scene.solver.sph_kernel).support)
    kinetic = tuple(s.transport.motion == "momentum" for s in scene.species)

    def run_pass(st):
        grad = (refine.grad_ratio(start.positions, dens, start.species, start.alive, idx)
                if refine.needs_gradient(ref) else None)
        loc = refine.Local(st.positions, env.E_abs, dens, grad,
                           jnp.full((n,), scene.gas.number_density, st.positions.dtype))
        new, info = refine.refine_pass(ref, st, loc, idx, geometry=scene.geometry,
                                       domain=scene.domain, masses=scene.masses,
                                       kinetic=kinetic, h_cap=h_cap,
                                       distance=None if env.pairs is None else env.pairs.r,
                                       h_eta=float(scene.solver.h_eta))
        return new, info.overflow, (info.n_split + info.n_merged) > 0

    def skip(st):
        return st, jnp.asarray(False), jnp.asarray(False)

    due = jax.lax.stop_gradient(((start.step % int(ref.every)) == 0) & active)
    new, overflow, changed = jax.lax.cond(due, run_pass, skip, state)
    # a daughter may sit within skin / 2 of its slot's old place: force the next rebuild by
    # a reference one skin away on every axis (finite: a step the guard reverts leaves these
    # slots dead, held at their reference, inside the box)
    skin = jnp.broadcast_to(jnp.asarray(nbrs.particle_skin, new.positions.dtype), (n,))
    ref_pos = jnp.where(changed & new.alive[:, None],
                        jax.lax.stop_gradient(new.positions) + skin[:, None],
                        nbrs.reference_positions)
    nbrs = dataclasses.replace(nbrs, reference_positions=ref_pos)
    return new, nbrs, overflow


def make_step_fn(scene: Scene):
    """The un-jitted pure step (state, params, nbrs, t_stop) -> (state, nbrs, StepInfo)."""

    def step(state: State, params, nbrs=None, t_stop=jnp.inf):
        dtype = state.positions.dtype
        t_stop = jnp.asarray(t_stop, dtype)
        nbrs = _maybe_update(scene, nbrs, state.positions, state.alive, state.h, state.species)
        state = _adapt_h(scene, state, nbrs)
        env0 = environment(scene, state, params, nbrs)
        limits = dt_limits(scene, state, env0, params, t_stop)
        limiter = jnp.argmin(limits).astype(jnp.int32)
        dt = limits[limiter]
        active = (dt > 0) & (state.time < t_stop)
        dt = jnp.where(active, dt, 0.0)
        spawn_flags = {}
        if not scene.has_chemistry:
            new, ledger, nbrs, fo = _stage(scene, state, env0, params, dt, nbrs)
            field_overflow = env0.field_overflow | fo
        else:
            s1, l1, nbrs, fo1 = _stage(scene, state, env0, params, 0.5 * dt, nbrs)
            nbrs = _maybe_update(scene, nbrs, s1.positions, s1.alive, s1.h, s1.species)
            env1 = environment(scene, s1, params, nbrs)
            s2, l2 = chemistry_stage(scene, s1, env1, params, dt)
            spawn_flags = {k: l2.pop(k) for k in ("spawn_overflow", "spawn_need") if k in l2}
            if scene.photoionisation is not None:
                s2, l2 = _photoionisation_stage(scene, s2, env1, params, dt, l2)
            if spawn_flags:  # spawned particles: a new list and pair geometry
                nbrs = _maybe_update(scene, nbrs, s2.positions, s2.alive, s2.h, s2.species)
                env2 = environment(scene, s2, params, nbrs)
            else:
                # chemistry changes counts only: s2 has s1's positions, h, alive and list
                env2 = environment(scene, s2, params, nbrs, pairs=env1.pairs)
            new, l3, nbrs, fo3 = _stage(scene, s2, env2, params, 0.5 * dt, nbrs)
            ledger = _add(_add(l1, l2), l3)
            field_overflow = (env0.field_overflow | fo1 | env1.field_overflow
                              | env2.field_overflow | fo3)
        new = new._replace(time=jnp.where(active, state.time + dt, state.time),
                           step=state.step + active.astype(state.step.dtype))
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, state)
        new, nbrs, capacity_overflow = _refine(scene, state, new, active, nbrs, env0)
        ledger = {k: jnp.where(active, v, jnp.zeros_like(v)) for k, v in ledger.items()}
        overflow = jnp.asarray(False) if nbrs is None else _overflowed(nbrs)
        spawn_flags = {k: jnp.where(active, v, jnp.zeros_like(v)) for k, v in spawn_flags.items()}
        info = StepInfo(dt=dt, limiter=limiter, dt_limits=limits, overflow=overflow,
                        field_overflow=jnp.asarray(field_overflow),
                        capacity_overflow=capacity_overflow, **ledger, **spawn_flags)
        return new, nbrs, info

    return step


@functools.lru_cache(maxsize=64)
def make_step(scene: Scene) -> Stepper:
    """The scene's Stepper (cached: the same scene gets the same compiled step)."""
    step_fn = make_step_fn(scene)

    def neighbors(state: State, capacity_multiplier: float = 1.0):
        if not scene.needs_neighbors:
            return None
        if scene.solver.refinement is not None:  # pairs grow as refinement fills the free slots
            alive = max(int(np.sum(np.asarray(state.alive))), 1)
            capacity_multiplier *= max(1.0, state.positions.shape[0] / alive)
        return _allocate_neighbors(scene, state, capacity_multiplier)

    def env_fn(state, params, nbrs=None):
        return environment(scene, state, params, nbrs)

    return Stepper(scene=scene, neighbors=neighbors, step=jax.jit(step_fn), step_fn=step_fn,
                   environment=jax.jit(env_fn))
