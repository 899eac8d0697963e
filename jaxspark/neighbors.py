"""Neighbour lists for every short-range sum: a thin layer over ``jax_md.partition``.

A :class:`NeighborList` is a pytree holding a symmetric sparse pair list ``idx`` (2, capacity)
int32 (row 0 = the particle k a pair term belongs to, row 1 = its neighbour j; padding = N), both
orders present, no self pairs, and every pair with |x_k - x_j| < ``cutoff`` [m] guaranteed present
(with a per-particle ``radius`` R (N,) [m]: every pair with |x_k - x_j| < max(R_k, R_j)).

Life cycle (shapes are chosen on the host, updates are jit-able)::

    nbrs = neighbors.allocate(positions, cutoff, geometry="axisym", skin=0.2 * cutoff)   # host
    nbrs = neighbors.update(positions, nbrs)                                             # in jit
    if neighbors.overflowed(nbrs):                                                       # host
        nbrs = neighbors.reallocate(start_positions, nbrs, cover=(end_positions,))

Never a silently truncated sum: ``update`` sets a sticky flag on pair- or cell-capacity overflow,
a particle outside the cell-list box, or a non-finite position; drivers check it after each
compiled chunk and recompute (``run_checked``). Capacities and box sizes climb a 2^(1/4) ladder so
reallocations reuse compiled shapes. Backends: "jax_md" (cell list) and "kdtree" (scipy cKDTree
through ``jax.pure_callback``; the default on CPU, ``backend="auto"``). The list is integer data:
differentiate through the sums that use it.

Details (skin, boxes, dead particles, axisym, per-particle h): docs/internals/neighbors.md.
"""

from __future__ import annotations

import dataclasses as _dc
import functools
import math
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def _light_jax_md() -> None:
    """Let ``from jax_md import partition`` skip jax_md/__init__.py, which imports energy, nn
    and rigid_body and compiles at import time (8.7 s CPU measured on 2 cores, against 0.08 s
    for partition + space + dataclasses). Only when jax_md is not imported yet: a bare package
    module over the same directory, whose other submodules (``jax_md.energy`` ...) still load
    on first attribute access (PEP 562 ``__getattr__``)."""
    import importlib
    import importlib.util
    import sys
    import types

    if "jax_md" in sys.modules:
        return
    spec = importlib.util.find_spec("jax_md")
    if spec is None or not spec.submodule_search_locations:
        return  # let the import below fail with its own message
    pkg = types.ModuleType("jax_md")
    pkg.__path__ = list(spec.submodule_search_locations)
    pkg.__file__ = spec.origin
    pkg.__spec__ = spec
    pkg.__getattr__ = lambda name: importlib.import_module("jax_md." + name)
    sys.modules["jax_md"] = pkg


_light_jax_md()
from jax_md import dataclasses as jdc  # noqa: E402
from jax_md import partition, space  # noqa: E402

from .geometry import check_geometry, spatial_dim  # noqa: E402
from ._dispatch import synchronous_cpu_dispatch  # noqa: E402

synchronous_cpu_dispatch()  # the host searches below run inside compiled chunks

__all__ = [
    "NeighborList",
    "allocate",
    "update",
    "reallocate",
    "overflowed",
    "neighbor_pairs",
    "run_checked",
    "pairs_of",
    "ladder",
    "resolve_backend",
    "BACKENDS",
]

BACKENDS = ("auto", "jax_md", "kdtree")
LADDER_RATIO = 2.0 ** 0.25
_MIN_CAPACITY = 32
_MAX_CELL_ENTRIES = 2.0e8  # cells x cell capacity x dim above which the cell list is refused
_CELL_EPS = 1e-6  # relative pad on the jax-md search radius (its box and cells are float32)


# =============================================================================================
# the list
# =============================================================================================
@jdc.dataclass
class NeighborList:
    """A symmetric sparse pair list and what is needed to update and check it.

    idx (2, capacity) int32: row 0 = particle k, row 1 = neighbour j; padding = N.
    reference_positions (N, d) m: positions at the last rebuild (dead particles are held here).
    origin (d,) m: lower corner of the cell-list box (data: moving it never recompiles).
    capacity_overflow () bool: the pair or cell capacity overflowed at some update (sticky).
    out_of_box () bool: a particle was outside the box or not finite at some update (sticky).
    n_rebuilds () int32: rebuilds done by ``update`` since allocation.
    n_pairs () int32: pairs found at the last rebuild (may exceed capacity if overflowed).
    jmd: the jax-md NeighborList (None for the kdtree backend).
    radius (N,) m: R_k; every pair with |x_k - x_j| < max(R_k, R_j) is present (all = cutoff
    for a scalar-cutoff list).
    inert (N,) bool: a pair of two inert particles is never listed (all False: every pair).
    Static: cutoff (m: a scalar list lists every pair closer than this; a per-particle list
    keeps R_k <= cutoff), skin (m), box_size (tuple, m), capacity, geometry, backend,
    per_particle (R_k set from a radius array), growth (R_k = growth x the radius asked for at
    a rebuild), skin_fraction (a particle's skin is skin + skin_fraction x R_k).
    """

    idx: jax.Array
    reference_positions: jax.Array
    origin: jax.Array
    capacity_overflow: jax.Array
    out_of_box: jax.Array
    n_rebuilds: jax.Array
    n_pairs: jax.Array
    jmd: Any
    radius: jax.Array
    inert: jax.Array
    cutoff: float = jdc.static_field()
    skin: float = jdc.static_field()
    box_size: tuple = jdc.static_field()
    capacity: int = jdc.static_field()
    geometry: str = jdc.static_field()
    backend: str = jdc.static_field()
    per_particle: bool = jdc.static_field(default=False)
    growth: float = jdc.static_field(default=1.0)
    skin_fraction: float = jdc.static_field(default=0.0)

    @property
    def did_buffer_overflow(self) -> jax.Array:
        """True if any sum built on this list since allocation may be incomplete."""
        return self.capacity_overflow | self.out_of_box

    @property
    def n_particles(self) -> int:
        return self.reference_positions.shape[0]

    @property
    def search_radius(self) -> jax.Array:
        """(N,) m: S_k = R_k + skin_k; a rebuild lists the pairs closer than max(S_k, S_j)."""
        return _search(self.radius, self.skin, self.skin_fraction)

    @property
    def particle_skin(self) -> jax.Array:
        """(N,) m: skin_k = skin + skin_fraction R_k; update rebuilds once a particle moved
        more than skin_k / 2 (skin_k grows with R_k, which keeps the rule exact)."""
        return self.skin_fraction * self.radius + self.skin


def overflowed(nbrs: NeighborList) -> jax.Array:
    """() bool: the list overflowed its capacity or a particle left its box (jit-able)."""
    return nbrs.did_buffer_overflow


def pairs_of(pairs) -> jax.Array:
    """The (2, C) index array of a NeighborList (or the array itself)."""
    return getattr(pairs, "idx", pairs)


# =============================================================================================
# ladders and boxes (host)
# =============================================================================================
def ladder(n: float, minimum: float = 1.0, ratio: float = LADDER_RATIO) -> float:
    """Smallest rung minimum * ratio^k >= n (k >= 0 integer): a geometric ladder of sizes."""
    if n <= minimum:
        return float(minimum)
    k = math.ceil(math.log(n / minimum) / math.log(ratio) - 1e-9)
    v = minimum * ratio**k
    while v < n:
        k += 1
        v = minimum * ratio**k
    return float(v)


def _int_ladder(n: float, minimum: int = 1) -> int:
    return int(math.ceil(ladder(float(n), float(minimum)) - 1e-9))


def _float32_up(x: float) -> float:
    """x rounded up to a float32-representable value (jax-md casts the box to float32)."""
    y = np.float32(x)
    if float(y) < x:
        y = np.nextafter(y, np.float32(np.inf))
    return float(y)


def _validate_positions(positions, geometry: str, mask=None, name: str = "positions"):
    d = spatial_dim(geometry)
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != d:
        raise ValueError(
            f"{name}: expected shape (N, {d}) for geometry {geometry!r}, got {pos.shape}"
        )
    n = pos.shape[0]
    if n == 0:
        raise ValueError(f"{name}: need at least one particle, got N = 0")
    if mask is None:
        alive = np.ones(n, bool)
    else:
        alive = np.asarray(mask)
        if alive.shape != (n,):
            raise ValueError(f"mask: expected shape ({n},), got {alive.shape}")
        alive = alive.astype(bool)
    bad = alive & ~np.all(np.isfinite(pos), axis=1)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"{name}: non-finite value at particle {k}: {pos[k]}")
    if geometry == "axisym" and np.any(alive & (pos[:, 0] < 0)):
        k = int(np.argmax(alive & (pos[:, 0] < 0)))
        raise ValueError(f"{name}: axisym radius r must be >= 0, particle {k} has r = {pos[k, 0]!r}")
    return pos, alive


def _choose_box(sets, alive, geometry: str, search_radius: float, margin: Optional[float]):
    """origin (d,), box_size (d,) covering every alive position in ``sets`` with a margin."""
    pts = np.concatenate([p[alive] for p in sets], axis=0)
    if pts.shape[0] == 0:  # nobody alive: any box
        pts = np.zeros((1, sets[0].shape[1]))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = float(np.max(hi - lo))
    if margin is None:
        margin = search_radius + 0.1 * extent
    margin = float(margin)
    if not margin >= 0:
        raise ValueError(f"box_margin: got {margin!r}; expected a length >= 0 m")
    lo = lo - margin
    if geometry == "axisym":  # nothing lives at r < 0: do not waste cells there
        lo[0] = max(lo[0], -1e-6 * search_radius)
    need = (hi + margin) - lo
    # side lengths on a ladder in units of the search radius, >= 3 cells (jax-md's cell list)
    cell = search_radius * (1 + 2 * _CELL_EPS)  # a hair above jax-md's search radius
    sides = np.array([cell * ladder(max(s / cell, 3.0), 3.0) * (1 + 1e-7) for s in need])
    sides = np.array([_float32_up(s) for s in sides])
    # centre the extra room around the particles (lower corner only moves down)
    lo = lo - 0.5 * (sides - need) * (np.arange(len(sides)) >= (1 if geometry == "axisym" else 0))
    return lo, sides


def _inside_bound(box_size) -> np.ndarray:
    """Positions x - origin must lie in [0, bound): a hair inside L (float32 cells)."""
    return np.asarray(box_size) * (1.0 - 4 * _CELL_EPS)


# =============================================================================================
# backends: one rebuild = candidate pairs within the search radius
# =============================================================================================
def _filter_dead(idx: jax.Array, alive: jax.Array, n: int, inert=None) -> jax.Array:
    """Replace pairs touching a dead particle, or joining two inert ones, by padding N (keeps
    the shape)."""
    k = jnp.minimum(idx[0], n - 1)
    j = jnp.minimum(idx[1], n - 1)
    ok = alive[k] & (idx[0] < n) & alive[j] & (idx[1] < n)
    if inert is not None:
        ok = ok & ~(inert[k] & inert[j])
    return jnp.where(ok[None, :], idx, n).astype(jnp.int32)


def _search(radius, skin, skin_fraction):
    """S_k = R_k + skin_fraction R_k + skin (this operation order: a uniform R with
    skin_fraction = sigma gives the float of cutoff + sigma * cutoff, as a scalar list)."""
    return radius + skin_fraction * radius + skin


_EXACT_CLASSES = 16  # at most this many distinct search radii: one tree query per value
_CLASS_RATIO = 2.0 ** 0.125  # else radius classes on this log grid


def _radius_classes(s: np.ndarray) -> np.ndarray:
    """A class label per radius: the distinct values if few, else log-binned."""
    vals, inv = np.unique(s, return_inverse=True)
    if vals.size <= _EXACT_CLASSES:
        return inv
    return np.floor(np.log(s / s.min()) / math.log(_CLASS_RATIO)).astype(np.int64)


def _variable_pairs_host(pos, live, s):
    """Ordered pairs (k, j), k != j, of live particles with |x_k - x_j| < max(S_k, S_j), sorted
    by k. Directed edges k -> j with d < S_k come from one tree query per radius class (radius
    = the class's largest S); a reverse edge j -> k is added where d >= S_j (not found from j)."""
    from scipy.spatial import cKDTree

    p = pos[live]
    sl = s[live]
    tree = cKDTree(p)
    ks, js = [], []
    labels = _radius_classes(sl)
    for c in np.unique(labels):
        members = np.flatnonzero(labels == c)
        r_c = float(sl[members].max()) * (1 + 1e-9)  # a hair above: exact test below
        rec = cKDTree(p[members]).sparse_distance_matrix(tree, r_c, output_type="ndarray")
        ks.append(members[rec["i"]])
        js.append(rec["j"].astype(np.int64))
    k = np.concatenate(ks)
    j = np.concatenate(js)
    d2 = np.sum((p[k] - p[j]) ** 2, axis=1)
    own = (k != j) & (d2 < sl[k] ** 2)
    k, j, d2 = k[own], j[own], d2[own]
    back = d2 >= sl[j] ** 2  # (j, k) not found from j's own radius
    kk = np.concatenate([k, j[back]])
    jj = np.concatenate([j, k[back]])
    order = np.argsort(kk, kind="stable")
    return live[kk[order]], live[jj[order]]


def _drop_inert(k, j, inert):
    """The pairs (k, j) (host arrays) without those joining two inert particles."""
    if inert is None or not np.any(inert):
        return k, j
    keep = ~(inert[k] & inert[j])
    return k[keep], j[keep]


def _pairs_host(pos, alive, s, inert=None):
    """(k, j) ordered pair arrays of the live particles (alive, finite), sorted by k, with
    |x_k - x_j| < max(S_k, S_j), none joining two ``inert`` particles; one query_pairs when
    every live S is the same (the scalar list's search, bit for bit), else
    :func:`_variable_pairs_host`."""
    return _drop_inert(*_all_pairs_host(pos, alive, s), inert)


def _all_pairs_host(pos, alive, s):
    from scipy.spatial import cKDTree

    live = np.flatnonzero(alive & np.all(np.isfinite(pos), axis=1))
    if live.size < 2:
        e = np.zeros(0, np.int64)
        return e, e
    sl = s[live]
    if np.all(sl == sl[0]):
        tree = cKDTree(pos[live])
        p = tree.query_pairs(float(sl[0]), output_type="ndarray")
        k = live[p[:, 0]]
        j = live[p[:, 1]]
        kk = np.concatenate([k, j])
        jj = np.concatenate([j, k])
        order = np.argsort(kk, kind="stable")
        return kk[order], jj[order]
    return _variable_pairs_host(pos, live, s)


def _kdtree_host_var(positions, alive, search, inert, capacity):
    pos = np.asarray(positions, dtype=np.float64)
    n = pos.shape[0]
    kk, jj = _pairs_host(pos, np.asarray(alive, dtype=bool), np.asarray(search, np.float64),
                         np.asarray(inert, dtype=bool))
    idx = np.full((2, capacity), n, dtype=np.int32)
    m = min(kk.size, capacity)
    idx[0, :m] = kk[:m]
    idx[1, :m] = jj[:m]
    return idx, np.int32(kk.size)


def _kdtree_rebuild_var(positions, alive, search, inert, capacity: int):
    out = (jax.ShapeDtypeStruct((2, capacity), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    fn = lambda p, a, r, i: _kdtree_host_var(p, a, r, i, capacity)  # noqa: E731
    return jax.pure_callback(fn, out, lax.stop_gradient(positions), alive,
                             lax.stop_gradient(search), inert, vmap_method="sequential")


def _filter_far(idx: jax.Array, positions: jax.Array, search: jax.Array, n: int) -> jax.Array:
    """Replace pairs with |x_k - x_j| >= max(S_k, S_j) by padding N (keeps the shape)."""
    k = jnp.minimum(idx[0], n - 1)
    j = jnp.minimum(idx[1], n - 1)
    d2 = jnp.sum((positions[k] - positions[j]) ** 2, axis=1)
    s = jnp.maximum(search[k], search[j])
    ok = (idx[0] < n) & (d2 < s * s)
    return jnp.where(ok[None, :], idx, n).astype(jnp.int32)


def _compact(idx: jax.Array, n: int, capacity: int):
    """((2, capacity) the valid pairs of idx moved to the front, padding N; their count)."""
    valid = idx[0] < n
    sel = jnp.nonzero(valid, size=capacity, fill_value=idx.shape[1])[0]
    padded = jnp.concatenate([idx, jnp.full((2, 1), n, idx.dtype)], axis=1)
    return padded[:, sel].astype(jnp.int32), jnp.sum(valid).astype(jnp.int32)


def _kdtree_host(positions, alive, inert, radius, capacity):
    from scipy.spatial import cKDTree

    pos = np.asarray(positions, dtype=np.float64)
    alive = np.asarray(alive, dtype=bool)
    inert = np.asarray(inert, dtype=bool)
    n = pos.shape[0]
    live = np.flatnonzero(alive & np.all(np.isfinite(pos), axis=1))
    idx = np.full((2, capacity), n, dtype=np.int32)
    if live.size < 2:
        return idx, np.int32(0)
    tree = cKDTree(pos[live])
    p = tree.query_pairs(float(radius), output_type="ndarray")
    k = live[p[:, 0]]
    j = live[p[:, 1]]
    k, j = _drop_inert(k, j, inert)
    kk = np.concatenate([k, j])
    jj = np.concatenate([j, k])
    order = np.argsort(kk, kind="stable")
    kk, jj = kk[order], jj[order]
    count = kk.size
    m = min(count, capacity)
    idx[0, :m] = kk[:m]
    idx[1, :m] = jj[:m]
    return idx, np.int32(count)


def _kdtree_rebuild(positions, alive, inert, radius: float, capacity: int):
    out = (jax.ShapeDtypeStruct((2, capacity), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    fn = lambda p, a, i: _kdtree_host(p, a, i, radius, capacity)  # noqa: E731
    idx, count = jax.pure_callback(fn, out, lax.stop_gradient(positions), alive, inert,
                                   vmap_method="sequential")
    return idx, count


def _count_pairs_host(pos, alive, radius) -> int:
    from scipy.spatial import cKDTree

    live = np.flatnonzero(alive)
    if live.size < 2:
        return 0
    tree = cKDTree(pos[live])
    # ordered pairs (k, j), k != j, within radius: count_neighbors also counts the N self pairs
    return int(tree.count_neighbors(tree, float(radius))) - live.size


@functools.lru_cache(maxsize=64)
def _jaxmd_setup(box_size: tuple, search_radius: float):
    """(jax-md NeighborListFns, CellListFns or None, jax-md search radius) for a box: cached, so
    lists with the same box and radius share static functions and hence compiled updates."""
    displacement, _ = space.free()
    r_eff = float(search_radius) * (1 + _CELL_EPS)
    box32 = np.asarray(box_size, dtype=np.float32)
    fns = partition.neighbor_list(
        displacement, box32, r_cutoff=r_eff, dr_threshold=0.0, capacity_multiplier=1.0,
        format=partition.NeighborListFormat.Sparse, mask_self=True,
    )
    cl_fns = None
    if np.all(r_eff < box32 / 3.0):  # jax-md's own condition for using a cell list
        cl_fns = partition.cell_list(jnp.asarray(box32), r_eff, 1.0)
    return fns, cl_fns, r_eff


def _cell_occupancy(shifted: np.ndarray, box_size: tuple, r_eff: float) -> int:
    """Largest number of particles in one cell, hashed exactly as jax-md does."""
    box32 = np.asarray(box_size, dtype=np.float32)
    per_side = np.floor(box32 / np.float32(r_eff))
    cell = box32 / per_side
    ids = np.mod((shifted / cell).astype(np.int64), per_side.astype(np.int64))
    mult = np.cumprod(np.concatenate([[1], per_side[:-1].astype(np.int64)]))
    _, counts = np.unique(ids @ mult, return_counts=True)
    return int(counts.max())


@jax.jit
def _jaxmd_rebuild(shifted, jmd):
    return jmd.update(shifted)


# =============================================================================================
# allocate / update / reallocate
# =============================================================================================
def resolve_backend(backend: str) -> str:
    """"auto" -> "kdtree" on a CPU default device, "jax_md" on accelerators; else checked."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: unknown value {backend!r}; expected one of {list(BACKENDS)}")
    if backend == "auto":
        return "kdtree" if jax.default_backend() == "cpu" else "jax_md"
    return backend


def _positive_length(name, v):
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a positive length in m, got {v!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name}: expected a positive finite length in m, got {v!r}")
    return v


def _radii(radius, cutoff, growth: float, alive: np.ndarray, n: int):
    """(cutoff, R (N,)) of a per-particle list: R = min(growth x radius, cutoff) on alive
    particles (0 on dead ones); cutoff defaults to growth x the largest alive radius."""
    rad = np.asarray(radius, dtype=float)
    if rad.ndim == 0:
        rad = np.full((n,), float(rad))
    if rad.shape != (n,):
        raise ValueError(f"radius: expected shape ({n},) (one radius per particle), got {rad.shape}")
    bad = alive & ~(np.isfinite(rad) & (rad > 0))
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"radius: expected positive finite lengths in m, particle {k} has {rad[k]!r}")
    top = float(np.max(np.where(alive, rad, 0.0))) if np.any(alive) else 0.0
    if cutoff is None:
        cutoff = growth * top if top > 0 else 1.0
    cutoff = _positive_length("cutoff", cutoff)
    if top > cutoff * (1 + 1e-12):
        raise ValueError(f"cutoff: {cutoff!r} m is below the largest radius {top!r} m")
    R = np.where(alive, np.minimum(growth * np.where(alive, rad, 0.0), cutoff), 0.0)
    return cutoff, R


def _count_host(pos, alive, s, inert=None) -> int:
    live = alive & np.all(np.isfinite(pos), axis=1)
    sl = s[live]
    if sl.size < 2:
        return 0
    if inert is not None and np.any(inert):
        return int(_pairs_host(pos, live, s, inert)[0].size)
    if np.all(sl == sl[0]):
        return _count_pairs_host(pos, live, float(sl[0]))
    return int(_pairs_host(pos, live, s)[0].size)


def allocate(
    positions,
    cutoff: Optional[float] = None,
    *,
    radius=None,
    growth: float = 1.0,
    geometry: str = "3d",
    skin: float = 0.0,
    skin_fraction: float = 0.0,
    capacity_multiplier: float = 1.25,
    mask=None,
    backend: str = "auto",
    box_margin: Optional[float] = None,
    min_capacity: int = 0,
    cover: Sequence = (),
    min_candidates: int = 0,
    inert=None,
) -> NeighborList:
    """Build a neighbour list on the host (not jit-able; shapes depend on the data).

    positions (N, d) m. Either a scalar ``cutoff`` m: every pair closer than it is listed (use
    support * max h); or a per-particle ``radius`` (N,) m (use support * h): R_k = min(growth *
    radius_k, cutoff) and every pair with |x_k - x_j| < max(R_k, R_j) is listed, which covers
    the gather h_k and the symmetric (h_k + h_j) / 2 kernels (cutoff then defaults to growth *
    max radius and bounds every later R_k; growth >= 1: room for h to grow between rebuilds).
    skin m >= 0, skin_fraction >= 0: a particle's skin is skin + skin_fraction * R_k; pairs are
    searched within max(S_k, S_j), S = R + skin_k, so ``update`` can skip rebuilds until a
    particle moves skin_k / 2; capacity_multiplier >= 1: room for growth of the pair count
    (then rounded up the 2^(1/4) ladder); mask (N,) bool alive; backend "auto" (kdtree on
    CPU, jax_md on accelerators: the kdtree rebuild is ~10x faster on CPU) | "jax_md" | "kdtree";
    box_margin m: room around the particles (default cutoff + skin + 10 % of the extent);
    min_capacity: lower bound on the pair capacity; cover: more position arrays (N, d) the
    box and the capacity must also accommodate (e.g. the end of a chunk that overflowed).
    A per-particle jax_md list sizes its cells and its candidate list by the largest S (the
    jax-md list's capacity, at least ``min_candidates``), drops the farther pairs at each
    rebuild and compacts the rest into ``idx`` (capacity: the per-particle pair count).
    inert (N,) bool: pairs joining two inert particles are left out (capacity and sums; None:
    none inert); ``update`` keeps the list's ``inert`` unless given a new one.
    """
    check_geometry(geometry)
    backend = resolve_backend(backend)
    per_particle = radius is not None
    if not per_particle:
        if cutoff is None:
            raise ValueError("cutoff: expected a positive length in m (or a per-particle radius=)")
        cutoff = _positive_length("cutoff", cutoff)
    growth = float(growth)
    if not (growth >= 1.0 and math.isfinite(growth)):
        raise ValueError(f"growth: expected a finite factor >= 1, got {growth!r}")
    skin = float(skin)
    if not (skin >= 0 and math.isfinite(skin)):
        raise ValueError(f"skin: expected a finite length >= 0 m, got {skin!r}")
    skin_fraction = float(skin_fraction)
    if not (skin_fraction >= 0 and math.isfinite(skin_fraction)):
        raise ValueError(f"skin_fraction: expected a finite number >= 0, got {skin_fraction!r}")
    capacity_multiplier = float(capacity_multiplier)
    if not capacity_multiplier >= 1.0:
        raise ValueError(f"capacity_multiplier: expected a number >= 1, got {capacity_multiplier!r}")
    pos, alive = _validate_positions(positions, geometry, mask)
    n = pos.shape[0]
    inert_np = np.zeros(n, bool) if inert is None else np.asarray(inert, bool)
    if inert_np.shape != (n,):
        raise ValueError(f"inert: expected shape ({n},) (one flag per particle), got {inert_np.shape}")
    sets = [pos]
    for i, c in enumerate(cover):
        cp, _ = _validate_positions(c, geometry, alive, name=f"cover[{i}]")
        if cp.shape != pos.shape:
            raise ValueError(f"cover[{i}]: expected shape {pos.shape}, got {cp.shape}")
        sets.append(cp)
    n, d = pos.shape
    if per_particle:
        cutoff, R = _radii(radius, cutoff, growth, alive, n)
    else:
        R = np.full((n,), cutoff)
    S = _search(R, skin, skin_fraction)
    s_max = float(_search(np.float64(cutoff), skin, skin_fraction))  # the largest S ever
    dtype = jnp.asarray(positions).dtype if hasattr(positions, "dtype") else jnp.result_type(float)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    statics = dict(cutoff=cutoff, skin=skin, geometry=geometry, backend=backend,
                   per_particle=per_particle, growth=growth, skin_fraction=skin_fraction)
    radius_j = jnp.asarray(R, dtype)

    if backend == "kdtree":
        need = max(_count_host(s, alive, S, inert_np) for s in sets)
        capacity = _int_ladder(max(need * capacity_multiplier, min_capacity, _MIN_CAPACITY),
                               _MIN_CAPACITY)
        ref = jnp.asarray(pos, dtype)
        alive_j = jnp.asarray(alive)
        inert_j = jnp.asarray(inert_np)
        if per_particle:
            idx, count = _kdtree_rebuild_var(ref, alive_j, _search(radius_j, skin, skin_fraction),
                                             inert_j, capacity)
        else:
            idx, count = _kdtree_rebuild(ref, alive_j, inert_j, s_max, capacity)
        return NeighborList(
            idx=idx, reference_positions=ref, origin=jnp.zeros((d,), dtype),
            capacity_overflow=count > capacity, out_of_box=jnp.asarray(False),
            n_rebuilds=jnp.asarray(0, jnp.int32), n_pairs=count, jmd=None, radius=radius_j,
            inert=inert_j, box_size=tuple([math.inf] * d), capacity=capacity, **statics,
        )

    origin, box = _choose_box(sets, alive, geometry, s_max, box_margin)
    box = tuple(float(b) for b in box)
    bound = _inside_bound(box)

    def place(p):  # shift into the box; dead particles clipped inside so they never trip it
        q = p - origin
        q = np.where(np.isfinite(q), q, 0.0)
        return np.where(alive[:, None], q, np.clip(q, 0.0, bound * (1 - 1e-9)))

    fns, cl_fns, r_eff = _jaxmd_setup(box, s_max)
    everyone = np.ones(n, bool)  # jax-md hashes dead particles too (their pairs are dropped later)
    placed = [place(s) for s in sets]
    need_pairs = max(_count_pairs_host(q, everyone, r_eff) for q in placed)
    capacity = _int_ladder(max(need_pairs * capacity_multiplier, min_capacity, min_candidates,
                               _MIN_CAPACITY), _MIN_CAPACITY)
    cell_cap = None
    if cl_fns is not None:
        need_cell = max(_cell_occupancy(q, box, r_eff) for q in placed)
        cell_cap = _int_ladder(need_cell * capacity_multiplier, 1)
        cells = float(np.prod(np.floor(np.asarray(box, np.float32) / np.float32(r_eff))))
        if cells * cell_cap * d > _MAX_CELL_ENTRIES:
            raise ValueError(
                f"cutoff: {cutoff!r} m gives a cell list of {cells:.3g} cells x {cell_cap} slots for "
                f"a box of {box} m (too much memory); use a larger cutoff or backend='kdtree'"
            )
    shifted = jnp.asarray(placed[0], dtype)
    alive_j = jnp.asarray(alive)
    for _ in range(8):  # host counts match jax-md's; the loop only guards float32 edge cases
        seed = partition.NeighborList(
            idx=jnp.full((2, capacity), n, jnp.int32), reference_position=shifted,
            error=partition.PartitionError(jnp.zeros((), jnp.uint8)),
            cell_list_capacity=cell_cap, max_occupancy=capacity,
            format=partition.NeighborListFormat.Sparse,
            cell_size=r_eff if cl_fns is not None else None, cell_list_fn=cl_fns,
            update_fn=fns.update,
        )
        jmd = _jaxmd_rebuild(shifted, seed)
        if not bool(jmd.did_buffer_overflow):
            break
        capacity = _int_ladder(capacity + 1, _MIN_CAPACITY)
        cell_cap = None if cell_cap is None else _int_ladder(cell_cap + 1, 1)
    inert_j = jnp.asarray(inert_np)
    idx = _filter_dead(jmd.idx, alive_j, n, inert_j)
    over = jnp.asarray(jmd.did_buffer_overflow, bool)
    if per_particle:
        need = max(_count_host(s, alive, S, inert_np) for s in sets)
        pair_cap = _int_ladder(max(need * capacity_multiplier, min_capacity, _MIN_CAPACITY),
                               _MIN_CAPACITY)
        idx = _filter_far(idx, shifted, _search(radius_j, skin, skin_fraction), n)
        idx, count = _compact(idx, n, min(pair_cap, int(idx.shape[1])))
        over = over | (count > idx.shape[1])
    else:
        count = jnp.sum(idx[0] < n).astype(jnp.int32)
    return NeighborList(
        idx=idx, reference_positions=shifted + jnp.asarray(origin, dtype),
        origin=jnp.asarray(origin, dtype),
        capacity_overflow=over,
        out_of_box=jnp.asarray(False), n_rebuilds=jnp.asarray(0, jnp.int32),
        n_pairs=count, jmd=jmd, radius=radius_j, inert=inert_j,
        box_size=box, capacity=int(idx.shape[1]), **statics,
    )


def _radius_update(nbrs: NeighborList, radius, alive):
    """(R at a rebuild (N,), h grew: rebuild (), a radius beyond the cutoff ()) for the radius
    (N,) m a particle needs now (support * h). A per-particle list rebuilds once some R_k is
    below min(sqrt(growth) radius_k, cutoff) and then sets R = min(growth radius, cutoff)."""
    no = jnp.asarray(False)
    if radius is None:
        return nbrs.radius, no, no
    need = jnp.where(alive, jnp.broadcast_to(jnp.asarray(radius, nbrs.radius.dtype),
                                             nbrs.radius.shape), 0.0)
    need = lax.stop_gradient(need)
    too_big = jnp.any(alive & ~(need <= nbrs.cutoff * (1 + 1e-9)))
    if not nbrs.per_particle:
        return nbrs.radius, no, too_big
    target = jnp.where(alive, jnp.minimum(nbrs.growth * need, nbrs.cutoff), nbrs.radius)
    grew = jnp.any(alive & (jnp.minimum(math.sqrt(nbrs.growth) * need, nbrs.cutoff) > nbrs.radius))
    return target, grew, too_big


def update(positions: jax.Array, nbrs: NeighborList, mask: Optional[jax.Array] = None,
           radius: Optional[jax.Array] = None, inert: Optional[jax.Array] = None) -> NeighborList:
    """Update ``nbrs`` for new positions (N, d) m: jit-able, fixed shapes.

    Rebuilds the pairs only if some (alive) particle moved more than skin_k / 2 since the last
    rebuild (always if the skin is 0), or, for a per-particle list given ``radius`` (N,) m (the
    radius each particle needs now: support * h), if some radius grew past R_k / sqrt(growth);
    a rebuild sets R = min(growth * radius, cutoff). Sets the sticky flags on capacity overflow,
    a radius beyond the cutoff, or a particle outside the box / not finite; never resizes (that
    is :func:`reallocate`'s job, on the host). mask (N,) bool alive: dead particles are held at
    their last reference position and their pairs are dropped at the rebuild. inert (N,) bool:
    the flags a rebuild uses from now on (None: the list's own, ``nbrs.inert``).
    """
    n = nbrs.n_particles
    inert = nbrs.inert if inert is None else jnp.asarray(inert, bool)
    if positions.shape != nbrs.reference_positions.shape:
        raise ValueError(
            f"positions: expected shape {nbrs.reference_positions.shape} (the list's), got {positions.shape}"
        )
    positions = positions.astype(nbrs.reference_positions.dtype)
    positions = lax.stop_gradient(positions)
    if mask is None:
        alive = jnp.ones((n,), bool)
        pos = positions
    else:
        alive = jnp.asarray(mask, bool)
        pos = jnp.where(alive[:, None], positions, nbrs.reference_positions)
    finite = jnp.all(jnp.isfinite(pos))
    # a non-finite position must not poison the list's reference: fall back to the old one
    pos = jnp.where(jnp.isfinite(pos), pos, nbrs.reference_positions)
    if nbrs.skin > 0 or nbrs.skin_fraction > 0:
        moved2 = jnp.sum((pos - nbrs.reference_positions) ** 2, axis=1)
        rebuild = jnp.any(moved2 > (0.5 * nbrs.particle_skin) ** 2)
    else:
        rebuild = jnp.asarray(True)
    target, grew, too_big = _radius_update(nbrs, radius, alive)
    rebuild = rebuild | grew

    if nbrs.backend == "kdtree":
        def do_rebuild(_):
            if nbrs.per_particle:
                idx, count = _kdtree_rebuild_var(
                    pos, alive, _search(target, nbrs.skin, nbrs.skin_fraction), inert,
                    nbrs.capacity)
            else:
                idx, count = _kdtree_rebuild(pos, alive, inert, nbrs.cutoff + nbrs.skin,
                                             nbrs.capacity)
            return idx, pos, count, count > nbrs.capacity, target

        def keep(_):
            return (nbrs.idx, nbrs.reference_positions, nbrs.n_pairs, jnp.asarray(False),
                    nbrs.radius)

        idx, ref, count, over, rad = lax.cond(rebuild, do_rebuild, keep, None)
        return _dc.replace(
            nbrs, idx=idx, reference_positions=ref, n_pairs=count, radius=rad, inert=inert,
            capacity_overflow=nbrs.capacity_overflow | over | too_big,
            out_of_box=nbrs.out_of_box | ~finite,
            n_rebuilds=nbrs.n_rebuilds + rebuild.astype(jnp.int32),
        )

    shifted = pos - nbrs.origin
    bound = jnp.asarray(_inside_bound(nbrs.box_size), pos.dtype)
    inside = jnp.all((shifted >= 0) & (shifted < bound))

    def do_rebuild(_):
        jmd = nbrs.jmd.update(shifted)
        idx = _filter_dead(jmd.idx, alive, n, inert)
        if nbrs.per_particle:
            idx = _filter_far(idx, pos, _search(target, nbrs.skin, nbrs.skin_fraction), n)
            idx, count = _compact(idx, n, nbrs.capacity)
        else:
            count = jnp.sum(idx[0] < n).astype(jnp.int32)
        return idx, pos, jmd, count, target, count > nbrs.capacity

    def keep(_):
        return (nbrs.idx, nbrs.reference_positions, nbrs.jmd, nbrs.n_pairs, nbrs.radius,
                jnp.asarray(False))

    idx, ref, jmd, count, rad, over = lax.cond(rebuild, do_rebuild, keep, None)
    return _dc.replace(
        nbrs, idx=idx, reference_positions=ref, jmd=jmd, n_pairs=count, radius=rad, inert=inert,
        capacity_overflow=(nbrs.capacity_overflow | jnp.asarray(jmd.did_buffer_overflow, bool)
                           | over | too_big),
        out_of_box=nbrs.out_of_box | ~inside | ~finite,
        n_rebuilds=nbrs.n_rebuilds + rebuild.astype(jnp.int32),
    )


def reallocate(positions, nbrs: NeighborList, *, mask=None, cover: Sequence = (), radius=None,
               capacity_multiplier: float = 1.25, box_margin: Optional[float] = None,
               inert=None) -> NeighborList:
    """A fresh list for ``positions`` with ``nbrs``'s cutoff, skin, geometry and backend (host).

    If ``nbrs`` overflowed its capacity, the new capacity is at least one ladder rung above
    the old one even if ``positions`` need fewer pairs (the overflow happened later in a chunk);
    ``cover``: the chunk's failed end positions, so the box and capacity include them too.
    A per-particle list takes ``radius`` (N,) m (default: R / growth of ``nbrs``); its cutoff
    grows to growth * max radius where a radius exceeds it.
    Raises ValueError if positions are not finite (a real blow-up, not an overflow).
    inert: as in :func:`allocate` (None: ``nbrs.inert``).
    """
    min_cap = 0
    if bool(nbrs.capacity_overflow):
        min_cap = max(int(nbrs.capacity) + 1, int(nbrs.n_pairs))
    cover = [c for c in cover if np.all(np.isfinite(np.asarray(c)[np.asarray(mask, bool)]
                                                  if mask is not None else np.asarray(c)))]
    cutoff, rad, extra = nbrs.cutoff, None, {}
    if nbrs.per_particle and nbrs.jmd is not None and bool(nbrs.capacity_overflow):
        extra["min_candidates"] = int(nbrs.jmd.idx.shape[1]) + 1  # the candidates may have overflowed
    if nbrs.per_particle:
        rad = np.asarray(nbrs.radius) / nbrs.growth if radius is None else np.asarray(radius, float)
        alive = np.ones(rad.shape, bool) if mask is None else np.asarray(mask, bool)
        top = float(np.max(np.where(alive & np.isfinite(rad), rad, 0.0)))
        if top > cutoff:
            cutoff = nbrs.growth * top
        extra.update(radius=rad, growth=nbrs.growth)
    return allocate(
        positions, cutoff, geometry=nbrs.geometry, skin=nbrs.skin,
        skin_fraction=nbrs.skin_fraction, capacity_multiplier=capacity_multiplier, mask=mask,
        backend=nbrs.backend, box_margin=box_margin, min_capacity=min_cap, cover=cover,
        inert=np.asarray(nbrs.inert if inert is None else inert, bool), **extra,
    )


def neighbor_pairs(positions, cutoff: Optional[float] = None, *, radius=None,
                   geometry: str = "3d", mask=None, backend: str = "auto",
                   capacity_multiplier: float = 1.0) -> NeighborList:
    """Host convenience: a ready list for ``positions`` whose overflow flag is checked (False).

    Every pair closer than ``cutoff`` [m] (or than max(radius_k, radius_j) with a per-particle
    ``radius`` (N,) m) is in ``result.idx`` (2, capacity); pads are N.
    """
    nbrs = allocate(positions, cutoff, radius=radius, geometry=geometry, mask=mask,
                    backend=backend, capacity_multiplier=max(1.0, capacity_multiplier))
    if bool(overflowed(nbrs)):  # cannot happen by construction; never hand out a bad list
        raise RuntimeError("neighbor_pairs: freshly allocated list overflowed (a bug)")
    return nbrs


def run_checked(
    chunk_fn: Callable,
    carry,
    nbrs: NeighborList,
    *,
    positions_of: Callable,
    mask_of: Optional[Callable] = None,
    max_reallocations: int = 6,
    capacity_multiplier: float = 1.25,
):
    """Run ``carry, nbrs = chunk_fn(carry, nbrs)`` and redo it until the list did not overflow.

    ``chunk_fn`` is typically jit-compiled and calls :func:`update` inside (the list is part of
    its carried state). After an overflow the list is reallocated from the chunk's *starting*
    positions (``positions_of(carry)``), with a box and capacity that also cover the failed
    end positions, and the chunk is recomputed from the same starting carry. Returns
    (carry, nbrs, n_reallocations). Raises RuntimeError after ``max_reallocations``.
    """
    n_realloc = 0
    while True:
        new_carry, new_nbrs = chunk_fn(carry, nbrs)
        if not bool(overflowed(new_nbrs)):
            return new_carry, new_nbrs, n_realloc
        if n_realloc >= max_reallocations:
            raise RuntimeError(f"neighbour list still overflows after {n_realloc} reallocations")
        mask = None if mask_of is None else np.asarray(mask_of(carry))
        end = np.asarray(positions_of(new_carry))
        grown = _dc.replace(nbrs, capacity_overflow=new_nbrs.capacity_overflow,
                            n_pairs=jnp.maximum(nbrs.n_pairs, new_nbrs.n_pairs))
        nbrs = reallocate(positions_of(carry), grown, mask=mask, cover=(end,),
                          capacity_multiplier=capacity_multiplier)
        n_realloc += 1
