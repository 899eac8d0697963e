"""Adaptive particle refinement: split model particles where resolution is needed, merge them
where it is not, conserving counts, charge, momentum and energy exactly, inside jit.

**Split** (:func:`split`): parent p -> k daughters at x_p + eps h_p u_j on a fixed stencil
(unit offsets u_j, in (r, z) for axisym), counts c_j = lambda_j c_p (the last one takes the
remainder, so sum_j c_j = c_p to round-off), smoothing length alpha h_p, the parent's species,
velocity, temperature and gas temperature, vib_energy divided like the counts. The parent's
slot keeps daughter 0 (the centre); the others fill free slots (:mod:`jaxspark.capacity`).
Stencils (:data:`STENCILS`, chosen by the density error they give, measured in
scripts/refine_stencils.py -> docs/benchmarks/refine.json):

| stencil | geometry   | daughters                 | eps   | alpha | lambda_centre | L2 error (1 particle) |
|---------|------------|---------------------------|-------|-------|---------------|-----------------------|
| line3   | 1d         | centre + 2                | 0.425 | 0.825 | 0.4023        | 0.27 %                |
| hex7    | 2d, axisym | centre + hexagon          | 0.4   | 0.9   | 0.1787        | 0.86 %                |
| cube9   | 3d         | centre + 8 cube corners   | 0.325 | 0.95  | 0.0556        | 0.98 %                |

| line2, square4, cube8 | 1d, 2d/axisym, 3d | 2^D at the sub-cell centres | sqrt(D) / (4 h_eta) | 0.5 | 2^-D | - |

The even stencils put the daughters at the centres of the 2^D sub-cells of the parent's cell
(h / h_eta wide): a split lattice becomes the half-spacing lattice, so once ``adapt_h`` sets
h -> h / 2 the density is as smooth as an unsplit lattice's (a fully split lattice: 0.02 % rms
against hex7's 6.2 %, whose daughters of neighbouring parents then sit 0.04 spacing apart; on a
disordered cloud neither helps, 35-38 % rms; docs/benchmarks/refinement_convergence.json).
hex7 is Vacondio et al.'s (2013) choice (the script reproduces their centre weight): on a
lattice it changes the density 3x less than the single-particle optimum of the script's table
(0.04 % against 0.14 %). The others are the table's optimum with every daughter carrying
between 0.5 / k and 2 / k of the parent (the least-squares weights go negative otherwise;
Feldman & Bonet 2007 make the same point). Splitting every particle changes the SPH density at
the original positions by at most :data:`SPLIT_DENSITY_ERROR`.

In axisym every daughter ring carries the plane weight lambda_j (not lambda_j r_j / r): the
stencil is symmetric, so sum_j c_j r_j = c_p r_p and sum_j c_j z_j = c_p z_p (the charge centroid
is kept exactly), and the SPH density, a sum of c_j times ring-averaged kernels, changes as in
the plane to leading order in h / r (r-proportional weights would move the centroid outwards by
lambda eps^2 h^2 / r).

**Merge** (:func:`merge`): pairs (keep_i, drop_i) of same-species particles become one at the
count-weighted centre, counts c = c_a + c_b, velocity (c_a v_a + c_b v_b) / c (momentum kept),
temperature from the thermal energy 3/2 k |c| T plus, for "momentum" species, the kinetic
energy the merge removes, m |c_a c_b| / (2 |c|) |v_a - v_b|^2 (total energy kept), vib_energy
summed, gas temperature count-weighted, h = (h_a^D + h_b^D)^(1/D) (D: kernel dimension), capped
at ``h_max``. Only pairs whose counts have the same sign are merged. :func:`merge_partners`
finds mutual nearest same-species neighbours among candidates on a neighbour list.

**Criteria** (:class:`Refinement`, ``scene.solver.refinement``): a target smoothing length
h_t(x, state) = clip(min(h_max, criteria...), h_min, h_max) with criteria :class:`Region`,
:class:`FieldStrength`, :class:`IonisationLength`, :class:`DensityGradient`. Every ``every``
steps a pass merges candidates with h < merge_below h_t and splits those with
h > split_above h_t (hysteresis: a split daughter, h ~ h / k^(1/D) once h adapts, is not a merge
candidate and a merged particle, h ~ 2^(1/D) h, is not a split candidate; checked when the
setting is built). Decisions are stop-gradient; the operations are differentiable.

**Capacity**: a split that finds too few free slots splits nothing beyond the room it has and
raises ``overflow``; the driver grows the State (jaxspark.capacity.grow, up to
``Refinement.max_particles``) and recomputes the chunk. Parents whose daughters would leave the
domain or cross the axis are not split inside the step (:func:`stencil_fits`); called directly
with concrete arrays, :func:`split` raises ValueError for them.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import capacity
from ._checks import err as _err
from .geometry import kernel_dim, spatial_dim
from .state import State
from .units import K_BOLTZMANN

__all__ = ["Stencil", "STENCILS", "DEFAULT_STENCIL", "stencil_for", "daughters", "stencil_fits",
           "split", "merge", "merge_partners", "Region", "FieldStrength", "IonisationLength",
           "DensityGradient", "Refinement", "target_h", "refine_pass", "PassInfo",
           "check_start", "grown_state", "SPLIT_DENSITY_ERROR", "Local", "grad_ratio",
           "needs_gradient", "track_lineage", "EVEN_STENCILS", "even_stencil"]


class Stencil(NamedTuple):
    """A split stencil: ``offsets`` (k, d) unit vectors (row 0 the centre, 0), ``weights`` (k,)
    count fractions summing to 1, ``eps`` (daughter distance / parent h), ``alpha`` (daughter
    h / parent h)."""

    name: str
    offsets: tuple
    weights: tuple
    eps: float
    alpha: float

    @property
    def k(self) -> int:
        return len(self.offsets)


def _ring(n, d):
    a = np.arange(n) * 2 * np.pi / n
    return [tuple(v) for v in np.c_[np.cos(a), np.sin(a)]] if d == 2 else None


def _make(name, outer, lam_c, eps, alpha, d):
    k = len(outer) + 1
    lam_o = (1.0 - lam_c) / (k - 1)
    return Stencil(name, ((0.0,) * d,) + tuple(tuple(float(x) for x in u) for u in outer),
                   (float(lam_c),) + (float(lam_o),) * (k - 1), float(eps), float(alpha))


_CUBE = [tuple(np.array(c) / math.sqrt(3)) for c in
         [(i, j, l) for i in (-1, 1) for j in (-1, 1) for l in (-1, 1)]]

#: The stencils (eps, alpha, lambda_centre from scripts/refine_stencils.py: the least-squares
#: centre weight at the chosen eps / alpha; hex7 is Vacondio et al.'s (2013) eps = 0.4,
#: alpha = 0.9, whose centre weight 0.1787 the script reproduces).
STENCILS = {
    "line3": _make("line3", [(1.0,), (-1.0,)], 0.402298, 0.425, 0.825, 1),
    "hex7": _make("hex7", _ring(6, 2), 0.178706, 0.4, 0.9, 2),
    "cube9": _make("cube9", _CUBE, 0.0555556, 0.325, 0.95, 3),
}

#: Even stencils: 2^D daughters of weight 2^-D at the centres of the 2^D sub-cells of the
#: parent's cell (side h / h_eta, the spacing adapt_h gives h for), i.e. at eps h with
#: eps = sqrt(D) / (4 h_eta), alpha = 1/2 (the h adapt_h gives them). A lattice split this way is
#: the lattice of half the spacing; the literature stencils above, optimised with the daughters'
#: h held at alpha h, cluster once h adapts (scripts/refine_stencils.py, "adapted").
EVEN_STENCILS = {"line2": 1, "square4": 2, "cube8": 3}


def even_stencil(name: str, h_eta: float = 1.2) -> Stencil:
    """The even stencil ``name`` (:data:`EVEN_STENCILS`) for Solver.h_eta = ``h_eta``."""
    d = EVEN_STENCILS[name]
    corners = [tuple(np.array(c) / math.sqrt(d)) for c in itertools.product((-1.0, 1.0), repeat=d)]
    k = len(corners)
    return Stencil(name, tuple(tuple(float(x) for x in u) for u in corners), (1.0 / k,) * k,
                   float(math.sqrt(d) / (4.0 * float(h_eta))), 0.5)


STENCILS.update({name: even_stencil(name) for name in EVEN_STENCILS})

#: The stencil a geometry uses unless Refinement.stencil names another.
DEFAULT_STENCIL = {"1d": "line3", "2d": "hex7", "axisym": "hex7", "3d": "cube9"}

#: Bound on the relative change of the SPH density a split of every particle makes at the
#: original particle positions (cubic kernel, h = 1.3 spacing, away from the edges) for every
#: stencil: on a lattice, on a disordered cloud (lattice jittered by +-0.3 spacing), and for
#: hex7 rings on an (r, z) lattice (the package's ring-averaged sum). Measured maxima
#: (scripts/refine_stencils.py, docs/benchmarks/refine.json): 0.34 %, 0.49 %, 0.19 %.
SPLIT_DENSITY_ERROR = {"lattice": 0.005, "cloud": 0.01, "axisym_lattice": 0.005}


def stencil_for(geometry: str, name: Optional[str] = None, h_eta: Optional[float] = None
                ) -> Stencil:
    """The stencil ``name`` (default: DEFAULT_STENCIL[geometry]; an even stencil's eps for
    Solver.h_eta = ``h_eta``, default 1.2); ValueError if it does not fit the geometry's
    dimension."""
    name = DEFAULT_STENCIL[geometry] if name is None else name
    if name not in STENCILS:
        raise _err("Refinement.stencil", name, f"one of {tuple(STENCILS)}")
    st = STENCILS[name] if (name not in EVEN_STENCILS or h_eta is None) else \
        even_stencil(name, h_eta)
    if len(st.offsets[0]) != spatial_dim(geometry):
        raise _err("Refinement.stencil", name,
                   f"a stencil for {spatial_dim(geometry)} coordinates (geometry {geometry!r}: "
                   f"{DEFAULT_STENCIL[geometry]!r})")
    return st


def daughters(positions, h, stencil: Stencil):
    """Daughter positions (N, k, d) m: x + eps h u_j."""
    u = jnp.asarray(stencil.offsets, positions.dtype)
    return positions[:, None, :] + stencil.eps * h[:, None, None] * u[None, :, :]


def stencil_fits(positions, h, stencil: Stencil, domain, geometry: str):
    """(N,) bool: every daughter of the particle lies inside ``domain`` (lo <= x <= hi; in axisym
    r >= 0 as well)."""
    x = daughters(positions, h, stencil)
    lo = jnp.asarray([p[0] for p in domain], positions.dtype) if domain is not None else None
    ok = jnp.ones(positions.shape[:1], bool)
    if domain is not None:
        hi = jnp.asarray([p[1] for p in domain], positions.dtype)
        ok = ok & jnp.all((x >= lo) & (x <= hi), axis=(1, 2))
    if geometry == "axisym":
        ok = ok & jnp.all(x[..., 0] >= 0.0, axis=1)
    return ok


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def split(state: State, mask, *, geometry: str, stencil: Optional[Stencil] = None,
          domain=None):
    """Split the alive particles where ``mask`` (N,) into ``stencil.k`` daughters each.

    Returns (state, overflow): overflow True when the free slots (dead particles) did not hold
    every daughter; then the parents that did not fit stay whole (grow the state with
    jaxspark.capacity.grow and split again). With concrete (not traced) inputs a parent whose
    daughters would leave ``domain`` ((lo, hi) per coordinate) or cross the axis (axisym) raises
    ValueError; traced, such parents are skipped. jit-able (geometry, stencil, domain static);
    differentiable w.r.t. positions, counts, h, velocities, temperatures. With State.lineage
    tracked (:func:`track_lineage`) every daughter gets a new id whose parent is the parent's id.
    """
    st = stencil_for(geometry) if stencil is None else stencil
    mask = jax.lax.stop_gradient(jnp.asarray(mask, bool)) & state.alive
    fits = stencil_fits(state.positions, state.h, st, domain, geometry)
    if _concrete(mask) and _concrete(fits):
        bad = np.asarray(mask & ~fits)
        if bad.any():
            p = int(np.argmax(bad))
            where = "across the axis r = 0" if geometry == "axisym" and (
                float(state.positions[p, 0]) - st.eps * float(state.h[p]) < 0) else \
                f"outside the domain {domain}"
            raise ValueError(
                f"split stencil {st.name!r} (eps = {st.eps} h): particle {p} at "
                f"{np.asarray(state.positions[p]).tolist()} with h = {float(state.h[p])!r} would "
                f"put daughters {where}; split only particles at least eps h inside")
    return _split_jit(state, mask & jax.lax.stop_gradient(fits), st)


@functools.partial(jax.jit, static_argnums=(2,))
def _split_jit(state: State, mask, st: Stencil):
    n = state.positions.shape[0]
    k = st.k
    # at most n // (k - 1) parents can find room: compact the mask to that many (index order)
    m = max(1, n // (k - 1))
    parents = jnp.nonzero(mask, size=m, fill_value=n)[0].astype(jnp.int32)
    valid = parents < n
    # k - 1 new slots per parent, parent-major
    slots, _ = capacity.assign_slots(state.alive, jnp.repeat(valid, k - 1))
    slots = slots.reshape(m, k - 1)
    ok = valid & jnp.all(slots < n, axis=1)
    overflow = jnp.sum(mask) > jnp.sum(ok)
    slots = jnp.where(ok[:, None], slots, n)
    p = jnp.where(valid, parents, 0)

    w = jnp.asarray(st.weights, state.counts.dtype)
    h_p = state.h[p]
    x = daughters(state.positions[p], h_p, st)                            # (m, k, d)
    c_outer = state.counts[p][:, None] * w[None, 1:]                      # (m, k-1)
    c_centre = state.counts[p] - jnp.sum(c_outer, axis=1)
    v_outer = state.vib_energy[p][:, None] * w[None, 1:]
    v_centre = state.vib_energy[p] - jnp.sum(v_outer, axis=1)
    h_d = st.alpha * h_p

    def rep(a):
        return jnp.repeat(a[p], k - 1, axis=0)

    lineage = None
    if state.lineage is not None:
        # every daughter (the centre too) a new id; parent: the split particle's id
        ids = capacity.next_id(state) + jnp.arange(m * k, dtype=jnp.int32).reshape(m, k)
        par = jnp.broadcast_to(state.lineage[p, 0][:, None], (m, k))
        lin = jnp.stack([ids, par], axis=-1)                               # (m, k, 2)
        lineage = lin[:, 1:].reshape(m * (k - 1), 2)
    rows = State(
        lineage=lineage,
        positions=x[:, 1:, :].reshape(m * (k - 1), -1),
        velocities=rep(state.velocities), species=rep(state.species),
        counts=c_outer.reshape(-1), temperature=rep(state.temperature),
        gas_temperature=rep(state.gas_temperature), vib_energy=v_outer.reshape(-1),
        h=jnp.repeat(h_d, k - 1), alive=rep(state.alive), time=state.time, step=state.step,
        key=state.key)
    new = capacity.fill(state, slots.reshape(-1), rows)
    at = jnp.where(ok, parents, n)
    new = new._replace(
        positions=new.positions.at[at].set(x[:, 0, :], mode="drop"),
        counts=new.counts.at[at].set(c_centre, mode="drop"),
        vib_energy=new.vib_energy.at[at].set(v_centre, mode="drop"),
        h=new.h.at[at].set(h_d, mode="drop"))
    if state.lineage is not None:
        new = new._replace(lineage=new.lineage.at[at].set(lin[:, 0], mode="drop"))
    return new, overflow


def track_lineage(state: State) -> State:
    """``state`` with particle identity tracked (State.lineage): live slot k gets id k, no
    parent (-1); dead slots (-1, -1). Unchanged if it is tracked already."""
    if state.lineage is not None:
        return state
    n = state.positions.shape[0]
    ids = jnp.where(state.alive, jnp.arange(n, dtype=jnp.int32), -1)
    return state._replace(lineage=jnp.stack([ids, jnp.full_like(ids, -1)], axis=-1))


def merge(state: State, keep, drop, *, masses, kinetic=None, geometry: str = "3d",
          h_max=None) -> State:
    """Merge particle ``drop[i]`` into ``keep[i]`` (M,) int indices (sentinel N: no merge).

    The pair must be alive, of one species, with counts of one sign, and each index may appear
    once. Kept: counts, charge, momentum m c v, and energy 3/2 k |c| T (+ 1/2 m |c| v^2 for the
    species where ``kinetic`` (S,) bool is True, "momentum" species) exactly; vib_energy summed.
    masses (S,) kg per entity; h_max: cap on the merged h [m]. jit-able, differentiable.
    """
    return _merge_jit(state, keep, drop, tuple(float(m) for m in masses),
                      None if kinetic is None else tuple(bool(k) for k in kinetic), geometry,
                      None if h_max is None else float(h_max))


@functools.partial(jax.jit, static_argnums=(3, 4, 5, 6))
def _merge_jit(state, keep, drop, masses, kinetic, geometry, h_max):
    n = state.positions.shape[0]
    keep = jnp.asarray(keep, jnp.int32)
    drop = jnp.asarray(drop, jnp.int32)
    valid = (keep < n) & (drop < n)
    a = jnp.where(valid, keep, 0)
    b = jnp.where(valid, drop, 0)
    ca, cb = state.counts[a], state.counts[b]
    c = ca + cb
    aa, ab = jnp.abs(ca), jnp.abs(cb)
    s = aa + ab
    safe = jnp.where(s > 0, s, 1.0)
    wa, wb = aa / safe, ab / safe
    xa, xb = state.positions[a], state.positions[b]
    pos = wa[:, None] * xa + wb[:, None] * xb
    va, vb = state.velocities[a], state.velocities[b]
    vel = wa[:, None] * va + wb[:, None] * vb
    m = jnp.asarray(masses, state.counts.dtype)[state.species[a]]
    kin = (jnp.zeros_like(m, bool) if kinetic is None
           else jnp.asarray(kinetic, bool)[state.species[a]])
    # kinetic energy removed by the merge (momentum species): m |ca cb| / (2 |c|) |va - vb|^2
    dke = jnp.where(kin, 0.5 * m * aa * ab / safe * jnp.sum((va - vb) ** 2, axis=-1), 0.0)
    temp = (wa * state.temperature[a] + wb * state.temperature[b]
            + dke / (1.5 * K_BOLTZMANN * safe))
    gtemp = wa * state.gas_temperature[a] + wb * state.gas_temperature[b]
    D = kernel_dim(geometry)
    h = (state.h[a] ** D + state.h[b] ** D) ** (1.0 / D)
    if h_max is not None:
        h = jnp.minimum(h, h_max)
    vib = state.vib_energy[a] + state.vib_energy[b]
    ka = jnp.where(valid, keep, n)

    def put(arr, val):
        return arr.at[ka].set(val.astype(arr.dtype), mode="drop")

    out = state._replace(positions=put(state.positions, pos), velocities=put(state.velocities, vel),
                         counts=put(state.counts, c), temperature=put(state.temperature, temp),
                         gas_temperature=put(state.gas_temperature, gtemp),
                         vib_energy=put(state.vib_energy, vib), h=put(state.h, h))
    freed = jnp.zeros((n,), bool).at[jnp.where(valid, drop, n)].set(True, mode="drop")
    out = capacity.release(out, freed)
    return out._replace(vib_energy=jnp.where(freed, 0.0, out.vib_energy))


def merge_partners(state: State, idx, candidate, radius, distance=None):
    """(keep (N,), drop (N,)) int32 for :func:`merge`: candidate particles (N,) bool paired with
    their nearest candidate neighbour on the pair list ``idx`` (2, P) (padding N) of the same
    species and count sign, closer than ``radius`` (N,) m, when the choice is mutual; keep is
    the lower index. Sentinel N elsewhere. ``distance`` (P,) m: the pair distances when known
    (e.g. PairGeometry.r of this configuration; computed from the positions otherwise).
    Integer output (no gradient)."""
    return _partners_jit(state, jnp.asarray(idx), jnp.asarray(candidate, bool),
                         jnp.asarray(radius), distance)


@jax.jit
def _partners_jit(state, idx, candidate, radius, distance=None):
    n = state.positions.shape[0]
    idx = jnp.asarray(idx)
    i, j = idx[0], idx[1]
    ok_pair = (i < n) & (j < n)
    ii = jnp.where(ok_pair, i, 0)
    jj = jnp.where(ok_pair, j, 0)
    # one class per particle: species and count sign of a candidate, -1 for the others, so a
    # pair is checked with two integer gathers
    cand = jax.lax.stop_gradient(candidate & state.alive) & (state.counts != 0)
    cls = jnp.where(cand, 2 * state.species + (state.counts > 0).astype(state.species.dtype), -1)
    ci = cls[ii]
    if distance is None:
        pos = jax.lax.stop_gradient(state.positions)
        d2 = jnp.sum((pos[ii] - pos[jj]) ** 2, axis=-1)
    else:
        d2 = jax.lax.stop_gradient(distance) ** 2
    rad = jax.lax.stop_gradient(radius)
    rad2 = jnp.where(cand, rad * rad, -1.0)
    good = ok_pair & (ci >= 0) & (ci == cls[jj]) & (d2 < jnp.minimum(rad2[ii], rad2[jj]))
    nbits = max(1, int(n).bit_length())
    if d2.dtype == jnp.float64 and nbits <= 24:
        # one segment_min over an int64 key: the bits of d2 >= 0 (ordered like d2) with the
        # low nbits replaced by j (nearest first, the smallest j among ties at 2^(nbits-52))
        bits = jax.lax.bitcast_convert_type(jnp.maximum(d2, 0.0), jnp.int64)
        low = jnp.int64((1 << nbits) - 1)
        packed = (bits & ~low) | jj.astype(jnp.int64)
        top = jnp.iinfo(jnp.int64).max
        best = jax.ops.segment_min(jnp.where(good, packed, top), ii, num_segments=n)
        partner = jnp.where(best < top, best & low, n).astype(jnp.int32)
    else:
        big = jnp.asarray(jnp.inf, d2.dtype)
        key = jnp.where(good, d2, big)
        best = jax.ops.segment_min(key, ii, num_segments=n)
        pick = jnp.where(good & (key <= best[ii]), jj, n)
        partner = jax.ops.segment_min(pick, ii, num_segments=n)     # smallest j among ties
        partner = jnp.where(jnp.isfinite(best), partner, n).astype(jnp.int32)
    ar = jnp.arange(n, dtype=jnp.int32)
    back = partner[jnp.clip(partner, 0, n - 1)]
    mutual = (partner < n) & (back == ar) & (ar < partner)
    keep = jnp.where(mutual, ar, n).astype(jnp.int32)
    drop = jnp.where(mutual, partner, n).astype(jnp.int32)
    return keep, drop


# ---------------------------------------------------------------------------------------------
# criteria: each gives a length (N,) m; the target is the smallest
# ---------------------------------------------------------------------------------------------
class Local(NamedTuple):
    """What criteria may use at each particle: positions (N, d) m, E_abs (N,) V/m, density of
    the particle's own species (N,) m^-3, relative density gradient |grad n|/n (N,) 1/m (None
    unless a DensityGradient criterion needs it: :func:`needs_gradient`), gas number density
    (N,) m^-3."""

    positions: jax.Array
    E_abs: jax.Array
    density: jax.Array
    grad_ratio: jax.Array
    gas_density: jax.Array


@dataclass(frozen=True)
class Region:
    """h <= ``h`` [m] inside the box ``lo`` <= x <= ``hi`` (one value per coordinate, m)."""

    lo: tuple
    hi: tuple
    h: float

    def __post_init__(self):
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
        if not float(self.h) > 0:
            raise _err("Region.h", self.h, "a length > 0 m")
        if len(self.lo) != len(self.hi) or any(b <= a for a, b in zip(self.lo, self.hi)):
            raise _err("Region.lo/hi", (self.lo, self.hi), "lo < hi per coordinate")

    def __call__(self, loc: Local):
        lo = jnp.asarray(self.lo, loc.positions.dtype)
        hi = jnp.asarray(self.hi, loc.positions.dtype)
        inside = jnp.all((loc.positions >= lo) & (loc.positions <= hi), axis=1)
        return jnp.where(inside, self.h, jnp.inf)


@dataclass(frozen=True)
class FieldStrength:
    """h <= h_ref (E_ref / |E|)^power: finer where the field is strong (E_ref V/m, h_ref m)."""

    E_ref: float
    h_ref: float
    power: float = 1.0

    def __call__(self, loc: Local):
        E = jnp.maximum(loc.E_abs, 1e-300)
        return self.h_ref * (self.E_ref / E) ** self.power


@dataclass(frozen=True)
class IonisationLength:
    """h <= factor / alpha_eff(|E|, N): a fraction of the ionisation length, alpha_eff = alpha -
    eta2 - eta3 of air (jaxspark.chemistry.air.morrow_lowke); no bound where alpha_eff <= 0."""

    factor: float = 0.5

    def __call__(self, loc: Local):
        from .chemistry.air import morrow_lowke

        co = morrow_lowke(loc.E_abs, loc.gas_density)
        a = co.alpha - co.eta2 - co.eta3
        return jnp.where(a > 0, self.factor / jnp.where(a > 0, a, 1.0), jnp.inf)


@dataclass(frozen=True)
class DensityGradient:
    """h <= factor n / |grad n| of the particle's own species (|grad n| / n estimated as the
    largest |n_j - n_k| / (n_k r_kj) over same-species neighbours)."""

    factor: float = 0.5

    def __call__(self, loc: Local):
        g = loc.grad_ratio
        return jnp.where(g > 0, self.factor / jnp.where(g > 0, g, 1.0), jnp.inf)


CRITERIA = (Region, FieldStrength, IonisationLength, DensityGradient)


def needs_gradient(ref) -> bool:
    """Whether a criterion of ``ref`` uses Local.grad_ratio (a pass over the pair list)."""
    return any(isinstance(c, DensityGradient) for c in ref.criteria)


@dataclass(frozen=True)
class Refinement:
    """Adaptive refinement of a scene (``Solver(refinement=Refinement(...))``).

    criteria: tuple of :class:`Region` / :class:`FieldStrength` / :class:`IonisationLength` /
    :class:`DensityGradient`; h_min, h_max [m]: bounds of the target h; every: steps between
    passes; split_above / merge_below: hysteresis factors on h / h_target; stencil: a name of
    :data:`STENCILS` (None: the geometry's default); merge_radius: pairs closer than
    merge_radius x h merge; species: indices refined (None: all); max_particles: slots the
    driver may grow the state to (None: no limit). Needs Solver.adapt_h (daughters' h follow
    their density).
    """

    criteria: tuple = ()
    h_min: float = 0.0
    h_max: float = math.inf
    every: int = 10
    split_above: float = 1.5
    merge_below: float = 0.5
    stencil: Optional[str] = None
    merge_radius: float = 1.0
    species: Optional[tuple] = None
    max_particles: Optional[int] = None

    def __post_init__(self):
        crit = tuple(self.criteria)
        for c in crit:
            if not isinstance(c, CRITERIA):
                raise _err("Refinement.criteria", c,
                           "Region / FieldStrength / IonisationLength / DensityGradient entries")
        object.__setattr__(self, "criteria", crit)
        if not (float(self.h_min) > 0):
            raise _err("Refinement.h_min", self.h_min, "a smallest target h > 0 m")
        if not (float(self.h_max) > float(self.h_min)):
            raise _err("Refinement.h_max", self.h_max, f"a largest target h > h_min = {self.h_min}")
        if int(self.every) < 1:
            raise _err("Refinement.every", self.every, "an integer >= 1 (steps between passes)")
        if not float(self.split_above) > 1.0:
            raise _err("Refinement.split_above", self.split_above, "a factor > 1")
        if not (0.0 < float(self.merge_below) < 1.0):
            raise _err("Refinement.merge_below", self.merge_below, "a factor in (0, 1)")
        if self.stencil is not None and self.stencil not in STENCILS:
            raise _err("Refinement.stencil", self.stencil, f"None or one of {tuple(STENCILS)}")
        if not float(self.merge_radius) > 0:
            raise _err("Refinement.merge_radius", self.merge_radius, "a factor > 0")
        if self.species is not None:
            object.__setattr__(self, "species", tuple(int(s) for s in self.species))
        if self.max_particles is not None and int(self.max_particles) < 1:
            raise _err("Refinement.max_particles", self.max_particles, "None or an integer >= 1")

    def check(self, geometry: str, adapt_h: bool) -> None:
        """ValueError naming the setting if it does not fit the scene (stencil dimension,
        hysteresis that would flicker, adapt_h off)."""
        st = stencil_for(geometry, self.stencil)
        D = kernel_dim(geometry)
        after_split = 1.0 / st.k ** (1.0 / D)      # h ratio once h follows the density
        after_merge = 2.0 ** (1.0 / D)
        if self.split_above * after_split <= self.merge_below:
            raise _err("Refinement.merge_below", self.merge_below,
                       f"a factor below split_above / k^(1/D) = "
                       f"{self.split_above * after_split:.3g} (else daughters merge again)")
        if self.merge_below * after_merge >= self.split_above:
            raise _err("Refinement.split_above", self.split_above,
                       f"a factor above merge_below 2^(1/D) = {self.merge_below * after_merge:.3g} "
                       "(else merged particles split again)")
        if not adapt_h:
            raise _err("Solver.adapt_h", adapt_h, "True with Solver.refinement (daughters' "
                       "smoothing lengths follow their density)")


def target_h(ref: Refinement, loc: Local):
    """h_t (N,) m = clip(min(h_max, criteria), h_min, h_max)."""
    h = jnp.full(loc.positions.shape[:1], ref.h_max, loc.positions.dtype)
    for c in ref.criteria:
        h = jnp.minimum(h, c(loc))
    return jnp.clip(h, ref.h_min, ref.h_max)


def grad_ratio(positions, density, species, alive, idx):
    """|grad n| / n estimate (N,) 1/m: max over same-species neighbours j of
    |n_j - n_k| / (n_k r_kj)."""
    n = positions.shape[0]
    i, j = idx[0], idx[1]
    ok = (i < n) & (j < n)
    ii = jnp.where(ok, i, 0)
    jj = jnp.where(ok, j, 0)
    r = jnp.sqrt(jnp.sum((positions[ii] - positions[jj]) ** 2, axis=-1))
    nk = jnp.abs(density[ii])
    g = jnp.abs(density[jj] - density[ii]) / jnp.where((nk > 0) & (r > 0), nk * r, jnp.inf)
    g = jnp.where(ok & alive[ii] & alive[jj] & (species[ii] == species[jj]), g, 0.0)
    return jnp.maximum(jax.ops.segment_max(g, ii, num_segments=n), 0.0)


class PassInfo(NamedTuple):
    """One refinement pass: overflow (bool: too few free slots), n_split, n_merged (int32)."""

    overflow: jax.Array
    n_split: jax.Array
    n_merged: jax.Array


def refine_pass(ref: Refinement, state: State, loc: Local, idx, *, geometry: str, domain,
                masses, kinetic, h_cap=None, distance=None, h_eta=None):
    """One pass: merge candidates (h < merge_below h_t, mutual nearest same-species neighbours
    within merge_radius h on the pair list ``idx``), then split candidates (h > split_above h_t
    whose stencil fits the domain). Merged h is capped at min(h_max, h_cap) (h_cap: what the
    neighbour list's cutoff covers); distance: the pair distances of ``idx`` when known (see
    :func:`merge_partners`); h_eta: Solver.h_eta (an even stencil's eps). Returns (state,
    PassInfo). jit-able."""
    st = stencil_for(geometry, ref.stencil, h_eta)
    h_t = jax.lax.stop_gradient(target_h(ref, loc))
    h = jax.lax.stop_gradient(state.h)
    eligible = state.alive
    if ref.species is not None:
        eligible = eligible & jnp.isin(state.species, jnp.asarray(ref.species))
    merge_c = eligible & (h < ref.merge_below * h_t)
    split_c = eligible & (h > ref.split_above * h_t)
    n = state.positions.shape[0]
    none = jnp.full((n,), n, jnp.int32)
    # the pair search only when some particle is a merge candidate (a pass over the list)
    keep, drop = jax.lax.cond(
        jnp.any(merge_c),
        lambda: merge_partners(state, idx, merge_c, ref.merge_radius * h, distance),
        lambda: (none, none))
    new = merge(state, keep, drop, masses=masses, kinetic=kinetic, geometry=geometry,
                h_max=ref.h_max if h_cap is None else min(ref.h_max, h_cap))
    split_c = split_c & new.alive
    n_free_before = capacity.n_free(new)
    if _concrete(split_c):
        new, overflow = split(new, split_c, geometry=geometry, stencil=st, domain=domain)
    else:  # traced (inside the step): skip the split's full-size fill when nothing splits
        new, overflow = jax.lax.cond(
            jnp.any(split_c),
            lambda s: split(s, split_c, geometry=geometry, stencil=st, domain=domain),
            lambda s: (s, jnp.asarray(False)), new)
    n_split = (n_free_before - capacity.n_free(new)) // (st.k - 1)
    return new, PassInfo(overflow, n_split.astype(jnp.int32),
                         jnp.sum(keep < state.positions.shape[0]).astype(jnp.int32))


# ---------------------------------------------------------------------------------------------
# host side: start check, growth
# ---------------------------------------------------------------------------------------------
def check_start(ref: Refinement, state: State, geometry: str) -> float:
    """The particles the Region criteria ask for at the start: sum_k k^g_k over alive particles,
    g_k = ceil(log_k (h_k / (split_above h_t,k))^D) generations of splits (h shrinks by k^(1/D)
    per split once it follows the density; the other criteria depend on the run); ValueError naming
    Refinement.max_particles if that exceeds it. Host function."""
    pos = np.asarray(jax.device_get(jax.lax.stop_gradient(state.positions)))
    h = np.asarray(jax.device_get(jax.lax.stop_gradient(state.h)))
    alive = np.asarray(state.alive, bool)
    D = kernel_dim(geometry)
    ht = np.full(h.shape, ref.h_max)
    for c in ref.criteria:
        if isinstance(c, Region):
            inside = np.all((pos >= np.asarray(c.lo)) & (pos <= np.asarray(c.hi)), axis=1)
            ht = np.where(inside, np.minimum(ht, c.h), ht)
    ht = np.clip(ht, ref.h_min, ref.h_max)
    k = stencil_for(geometry, ref.stencil).k
    ratio = np.maximum(h[alive] / (ref.split_above * ht[alive]), 1.0)
    gens = np.ceil(np.log(ratio ** D) / math.log(k) - 1e-9)   # splits until h <= split_above h_t
    need = float(np.sum(float(k) ** gens))
    if ref.max_particles is not None and need > ref.max_particles:
        hmin = float(np.min(ht[alive])) if alive.any() else ref.h_min
        raise ValueError(
            f"Refinement: the criteria ask for h down to {hmin:.3g} m, about {need:.3g} particles "
            f"(k^generations summed), more than Refinement.max_particles = {ref.max_particles} "
            "allows; raise max_particles or the Region h / Refinement.h_min")
    return need


def grown_state(ref: Refinement, state: State, factor: float = 2.0) -> State:
    """jaxspark.capacity.grow(state, factor), capped at Refinement.max_particles (RuntimeError
    naming it once the cap is reached). Host function."""
    n = state.positions.shape[0]
    size = capacity.needed_size(n, int(np.sum(np.asarray(state.alive))), 0, factor)
    if ref.max_particles is not None:
        if n >= ref.max_particles:
            raise RuntimeError(
                f"refinement needs more than Refinement.max_particles = {ref.max_particles} "
                f"slots (state has {n}); raise max_particles or coarsen the criteria")
        size = min(size, int(ref.max_particles))
    return capacity.grow(state, 1.0 + (size - n) / n * (1 - 1e-12))
