"""Tree (fast multipole / Barnes–Hut family) electric field: ``method="tree"``.

The same softened, kernel-smoothed field as the direct sum, E_i = C sum_j Q_j pair_field(x_i, x_j)
[V/m], in O(N log N) work: a Hilbert-ordered balanced binary tree (``spatial_tree``), Cartesian
moments of order p - 1 per node (``multipole``; ring coordinates in axisym), a level-by-level
dual-tree walk with opening angle ``theta`` (``traversal``; a far pair must also be separated by
more than the kernel support, so the far field is exactly the bare Coulomb or ring field), M2L
into local expansions of total order p (``multipole.m2l_radial``, ``ring_multipole.ring_m2l``),
L2L/L2P down the tree, and exact near sums over leaf pairs with the direct sum's pair kernels.
``theta_decay`` = g opens level-l nodes at theta (n_l / n_leaf)^-g (Dehnen 2002).

Contract: jit-, grad- (positions, charges, softening) and vmap-able; the tree geometry carries no
gradient. Interaction lists have static sizes (``TreeCapacity``): called with concrete arrays the
capacities grow until nothing overflows; under jit/grad/vmap an overflow returns NaN everywhere
(never a truncated sum) and ``return_info=True`` reports the counts needed
(``TreeCapacity.from_info``). Bad input: theta must be a concrete float in (0, 1]; a
``max_depth`` too small for the particles, or all particles at one point, raises.

Derivations, far-field kernels per softening and measured accuracy/cost:
docs/internals/field.tree.md and docs/benchmarks/tree.json.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import partial
from importlib import resources
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import check_geometry
from ..kernels import get_kernel
from ._inputs import check_common, masked, softening_lengths
from .pair import PairModel, coulomb_constant, pair_length, point_field_factor, point_potential_factor
from .pair import resolve_pair_model
from . import axisym
from .multipole import evaluate_locals, expansion, green_derivatives, locals_to_leaves, m2l_radial_pair
from .multipole import taylor_coefficients, tree_moments
from .ring_multipole import ring_m2l
from .spatial_tree import Tree, TreeLayout, build_tree, real_slots, tree_layout
from .traversal import prefix_sum, count_pairs_host, interaction_lists

__all__ = [
    "tree_electric_field",
    "tree_electric_potential",
    "choose_method",
    "crossover",
    "TreeCapacity",
    "TreeInfo",
    "default_capacity",
    "plan_capacity",
    "level_thetas",
    "TREE_GEOMETRIES",
]

TREE_GEOMETRIES = ("3d", "axisym")

# Pairs per node the default (traced-mode) capacities allow for, k(theta) = k0 / theta^dim + k1,
# fitted with margin to counts measured on uniform and Plummer distributions. Far and near lists per level l get min(4^l, ceil(k * 2^l)) slots.
_DEFAULT_K = {
    # dim: (far k0, far k1, near k0, near k1); measured maxima per node (symmetric lists) at
    # N = 2e3 .. 2e5, theta = 0.3 .. 1: 3d 558 / 493 at theta 0.5 (Plummer, 2e5), 2d 64 / 61.
    3: (80.0, 30.0, 70.0, 30.0),
    2: (20.0, 10.0, 20.0, 10.0),
}


# ------------------------------------------------------------------------------------------------
# capacities
# ------------------------------------------------------------------------------------------------
@jax.tree_util.register_static
@dataclass(frozen=True)
class TreeCapacity:
    """Static list sizes: ``far[l]``, ``near[l]`` pair slots at level l = 0 .. n_levels."""

    far: tuple
    near: tuple

    @staticmethod
    def from_factors(layout: TreeLayout, k_far, k_near) -> "TreeCapacity":
        """min(4^l, ceil(k * 2^l)) slots per level (k pairs per node; a float, or one per level)."""
        L = layout.n_levels
        kf = np.broadcast_to(np.asarray(k_far, float), (L + 1,))
        kn = np.broadcast_to(np.asarray(k_near, float), (L + 1,))
        dense = [4**l <= _DENSE_PAIRS for l in range(L + 1)]
        far = tuple(4**l if dense[l] else int(min(4**l, math.ceil(kf[l] * 2**l))) for l in range(L + 1))
        near = tuple(4**l if dense[l] else int(min(4**l, math.ceil(kn[l] * 2**l))) for l in range(L + 1))
        return TreeCapacity(far, near)

    @staticmethod
    def from_info(info: "TreeInfo", margin: float = 1.25) -> "TreeCapacity":
        """Capacities that hold the counts of ``info`` with ``margin``, on a sqrt(2) ladder
        (so that small changes reuse compiled sizes). Outside jit."""
        cf = np.asarray(info.counts_far)
        cn = np.asarray(info.counts_near)
        L = len(cf) - 1
        old = info.capacity
        far = tuple(int(min(4**l, max(old.far[l], _ladder(cf[l] * margin)))) for l in range(L + 1))
        near = tuple(int(min(4**l, max(old.near[l], _ladder(cn[l] * margin)))) for l in range(L + 1))
        if info_overflowed(info):  # counts after the first overflow are lower bounds: grow more
            first = int(np.argmax((cf > np.asarray(old.far)) | (cn > np.asarray(old.near))))
            far = tuple(f if l < first else int(min(4**l, max(f, 2 * old.far[l]))) for l, f in enumerate(far))
            near = tuple(n if l < first else int(min(4**l, max(n, 2 * old.near[l]))) for l, n in enumerate(near))
        return TreeCapacity(far, near)

    def holds(self, info: "TreeInfo") -> bool:
        return bool(
            np.all(np.asarray(info.counts_far) <= np.asarray(self.far))
            and np.all(np.asarray(info.counts_near) <= np.asarray(self.near))
        )


def _ladder(x: float) -> int:
    """Smallest 2^(k/2) (rounded up to an integer) >= x, at least 8."""
    x = max(float(x), 8.0)
    k = math.ceil(2.0 * math.log2(x))
    return int(math.ceil(2.0 ** (k / 2.0)))


def default_capacity(layout: TreeLayout, theta: float, theta_decay: float = 0.0) -> TreeCapacity:
    """The default capacity for ``theta`` (k(theta_l) pairs per node at level l, see ``_DEFAULT_K``
    and ``level_thetas``)."""
    f0, f1, n0, n1 = _DEFAULT_K[layout.dim]
    t = level_thetas(theta, theta_decay, layout.n_levels) ** layout.dim
    return TreeCapacity.from_factors(layout, tuple(f0 / t + f1), tuple(n0 / t + n1))


def level_thetas(theta: float, theta_decay: float, n_levels: int) -> np.ndarray:
    """Opening angle per level (n_levels + 1,): theta_l = theta 2^(-theta_decay (n_levels - l)),
    theta at the leaves (module docstring)."""
    lev = np.arange(n_levels + 1, dtype=float)
    return float(theta) * 2.0 ** (-float(theta_decay) * (n_levels - lev))


class TreeInfo(NamedTuple):
    """Diagnostics of one tree evaluation: overflow (bool), counts_far / counts_near (L + 1,)
    pairs needed per level, and the (static) capacity used."""

    overflow: jax.Array
    counts_far: jax.Array
    counts_near: jax.Array
    capacity: TreeCapacity


def info_overflowed(info: TreeInfo) -> bool:
    return bool(np.asarray(info.overflow))


# ------------------------------------------------------------------------------------------------
# static configuration
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Config:
    layout: TreeLayout
    model: PairModel
    far: str  # "coulomb" | "alpha" | "plummer" | "plummer_mean" | "ring" | "ring_plummer" | "ring_plummer_mean"
    support: float  # compact support in units of h (0: none)
    capacity: TreeCapacity
    kind: str  # "field" | "potential"
    order: int  # expansion order p
    chunk: int  # near pairs per scan step
    m2l_chunk: int  # far pairs per M2L step


def _far_kind(model: PairModel, per_particle_h: bool):
    g = model.geometry
    if model.form in ("coulomb", "kernel"):
        support = get_kernel(model.kernel).support if model.form == "kernel" else 0.0
        return ("coulomb" if g == "3d" else "ring"), float(support)
    if model.form == "alpha":
        return ("alpha" if g == "3d" else "ring_plummer"), 0.0
    base = "plummer" if g == "3d" else "ring_plummer"
    return (base + "_mean" if per_particle_h else base), 0.0


# ------------------------------------------------------------------------------------------------
# near field: exact pair sums over the (symmetric) leaf pairs
# ------------------------------------------------------------------------------------------------
def _near_sum(cfg: _Config, tree: Tree, near, length):
    """Exact near-field contribution, (d, n_pad) field or (n_pad,) potential, in slot order.

    Each leaf pair (A, B), A <= B, is evaluated once and acts both ways (B on A, and A on B
    when A != B). Structure of arrays: one (chunk, S, S) plane per coordinate.
    """
    lay = cfg.layout
    G, S, d = lay.n_leaves, lay.leaf_size, lay.dim
    xs = tree.x.T.reshape(d, G, S)
    qs = tree.q.reshape(G, S)
    hs = None if tree.hp is None else tree.hp.reshape(G, S)
    A_all, B_all = near
    A_all = jnp.where(A_all >= 0, A_all, G)  # empty slot -> out of range (dropped)
    cap = A_all.shape[0]
    split = cfg.support > 0 and cap > cfg.chunk
    if split:
        A_all, B_all, soft_all = _order_near_pairs(cfg, tree, A_all, B_all, length)
    c = max(1, min(cfg.chunk, cap))
    n_chunks = -(-cap // c)
    pad = n_chunks * c - cap
    if pad:
        A_all = jnp.concatenate([A_all, jnp.full((pad,), G, jnp.int32)])
        B_all = jnp.concatenate([B_all, jnp.zeros((pad,), jnp.int32)])
        if split:
            soft_all = jnp.concatenate([soft_all, jnp.zeros((pad,), bool)])
    A_all = A_all.reshape(n_chunks, c)
    B_all = B_all.reshape(n_chunks, c)
    # per chunk: 0 = some pair within the kernel support (softened kernel), 1 = all pairs
    # beyond it (bare kernel, exact there), 2 = no valid pair (skipped)
    valid_chunk = jnp.any(A_all < G, axis=1)
    if split:
        soft_chunk = jnp.any(soft_all.reshape(n_chunks, c), axis=1)
        branch = jnp.where(soft_chunk, 0, jnp.where(valid_chunk, 1, 2)).astype(jnp.int32)
    else:
        branch = jnp.where(valid_chunk, 0, 2).astype(jnp.int32)
    model = cfg.model
    potential = cfg.kind == "potential"
    eye = jnp.eye(S, dtype=bool)

    def block(A, B, model):
        Ac = jnp.minimum(A, G - 1)
        both = (A != B)[:, None]  # off-diagonal pairs act both ways
        xa, xb = xs[:, Ac], xs[:, B]  # (d, c, S)
        qa, qb = qs[Ac], qs[B]
        if hs is None:
            Lp = length
        else:
            Lp = pair_length(hs[Ac][:, :, None], hs[B][:, None, :])
        if d == 3:
            X = [xa[k][:, :, None] - xb[k][:, None, :] for k in range(3)]
            r2 = X[0] * X[0] + X[1] * X[1] + X[2] * X[2]
            if potential:
                p = point_potential_factor(model, r2, Lp)
                p = jnp.where((A == B)[:, None, None] & eye[None], 0.0, p)
                return jnp.sum(p * qb[:, None, :], axis=2), jnp.where(both, jnp.sum(p * qa[:, :, None], axis=1), 0.0)
            g = point_field_factor(model, r2, Lp)
            # the sums as batched mat-vecs (measured ~2x faster on XLA:CPU than two reductions
            # of g * q * X): sum_j g_ij q_j (x_i - x_j) = x_i (g q)_i - (g (q x))_i, with x
            # taken relative to the centre of leaf A so that the difference does not cancel
            # B's sums as row vectors times g, (c, 4, S) = (c, 4, S) @ (c, S, S): the same dot
            # as g^T @ w without a transposed operand (measured 3x faster on XLA:CPU, where
            # batched dots of this size run on one thread)
            o = xa.mean(axis=2, keepdims=True)  # (d, c, 1)
            ua, ub = xa - o, xb - o
            wb = jnp.stack([qb] + [qb * ub[k] for k in range(3)], axis=-1)  # (c, S, 4)
            wa = jnp.stack([qa] + [qa * ua[k] for k in range(3)], axis=1)  # (c, 4, S)
            sa = jnp.einsum("cij,cjk->cik", g, wb)
            sb = jnp.einsum("cki,cij->ckj", wa, g)
            ea = jnp.stack([ua[k] * sa[..., 0] - sa[..., k + 1] for k in range(3)])
            eb = jnp.stack([ub[k] * sb[:, 0] - sb[:, k + 1] for k in range(3)])
            return ea, jnp.where(both[None], eb, 0.0)
        # axisym rings: fields of B's rings at A's points, and of A's rings at B's points
        r, z = xa[0][:, :, None], xa[1][:, :, None]
        a, z0 = xb[0][:, None, :], xb[1][:, None, :]
        kw = dict(form=model.form, kernel=model.kernel, length=Lp)
        if potential:
            p = axisym.ring_potential(r, z, a, z0, **kw)  # symmetric in the two rings
            return jnp.sum(p * qb[:, None, :], axis=2), jnp.where(both, jnp.sum(p * qa[:, :, None], axis=1), 0.0)
        er, ez = axisym.ring_field(r, z, a, z0, **kw)
        er2, ez2 = axisym.ring_field(a, z0, r, z, **kw)
        ea = jnp.stack([jnp.sum(er * qb[:, None, :], axis=2), jnp.sum(ez * qb[:, None, :], axis=2)])
        eb = jnp.stack([jnp.sum(er2 * qa[:, :, None], axis=1), jnp.sum(ez2 * qa[:, :, None], axis=1)])
        return ea, jnp.where(both[None], eb, 0.0)

    bare = PairModel(model.geometry, "coulomb")
    zero = ((jnp.zeros((c, S), tree.x.dtype),) * 2 if potential
            else (jnp.zeros((d, c, S), tree.x.dtype),) * 2)

    @jax.checkpoint
    def body(acc, ab):
        A, B, br = ab
        ea, eb = jax.lax.switch(br, [lambda: block(A, B, model), lambda: block(A, B, bare), lambda: zero])
        Bt = jnp.where(A < G, B, G)
        if not potential:  # leaf-major (G, d, S) accumulator: contiguous scattered rows
            ea, eb = jnp.swapaxes(ea, 0, 1), jnp.swapaxes(eb, 0, 1)
        acc = acc.at[A].add(ea, mode="drop").at[Bt].add(eb, mode="drop")
        return acc, None

    acc0 = jnp.zeros((G, S) if potential else (G, d, S), tree.x.dtype)
    if n_chunks == 1:
        acc, _ = body(acc0, (A_all[0], B_all[0], branch[0]))
    else:
        acc, _ = jax.lax.scan(body, acc0, (A_all, B_all, branch))
    return acc.reshape(lay.n_pad) if potential else jnp.swapaxes(acc, 0, 1).reshape(d, lay.n_pad)


def _order_near_pairs(cfg: _Config, tree: Tree, A, B, length):
    """The near leaf pairs reordered: pairs that come closer than the kernel support first
    (they need the softened kernel), then pairs entirely beyond it (the bare kernel is exact
    there: the far-field condition (2) of ``traversal``), then the empty slots (A == G).
    Returns (A, B, soft) with soft (cap,) bool. A compaction by prefix sums, no sort."""
    lay = cfg.layout
    G, L = lay.n_leaves, lay.n_levels
    Ac = jnp.minimum(A, G - 1)
    cen = jax.lax.stop_gradient(tree.centres[L])
    half = jax.lax.stop_gradient(tree.half)
    # closest approach of the two leaf bounding boxes (tighter than the radius bound of (2))
    sep = jnp.maximum(jnp.abs(cen[Ac] - cen[B]) - half[Ac] - half[B], 0.0)
    gap = jnp.sqrt(jnp.sum(sep * sep, axis=-1))
    if tree.hmax is not None:
        hm = jax.lax.stop_gradient(tree.hmax[L])
        hm = jnp.maximum(hm[Ac], hm[B])
    else:
        hm = jax.lax.stop_gradient(length)
    valid = A < G
    soft = valid & ~(gap >= cfg.support * hm)
    hard = valid & ~soft
    n_soft = jnp.sum(soft, dtype=jnp.int32)
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    pos = jnp.where(soft, prefix_sum(soft) - 1,
                    jnp.where(hard, n_soft + prefix_sum(hard) - 1, n_valid + prefix_sum(~valid) - 1))
    inv = jnp.zeros_like(pos).at[pos].set(jnp.arange(pos.shape[0], dtype=pos.dtype))
    return A[inv], B[inv], soft[inv]


# ------------------------------------------------------------------------------------------------
# far field: moments, M2L over all levels at once (both ways), L2L, L2P
# ------------------------------------------------------------------------------------------------
def _compact_pairs(A, B, empty: int):
    """(A, B) reordered so that the valid pairs (A < empty) come first, in their order: the
    capacities leave empty slots at the end of every level's list, and the M2L chunks that hold
    only empty slots are then skipped. A compaction by prefix sums, no sort."""
    valid = A < empty
    n_valid = jnp.sum(valid, dtype=jnp.int32)
    pos = jnp.where(valid, prefix_sum(valid) - 1, n_valid + prefix_sum(~valid) - 1)
    inv = jnp.zeros_like(pos).at[pos].set(jnp.arange(pos.shape[0], dtype=pos.dtype))
    return A[inv], B[inv]


def _far_sum(cfg: _Config, tree: Tree, far, length):
    lay = cfg.layout
    L, d, G, S = lay.n_levels, lay.dim, lay.n_leaves, lay.leaf_size
    dtype = tree.x.dtype
    ex = expansion(d, cfg.order)
    potential = cfg.kind == "potential"
    centres = jnp.swapaxes(jax.lax.stop_gradient(tree.centres), 1, 2)  # (L+1, d, G)
    xg = tree.x.T.reshape(d, G, S)
    if L == 0:
        return jnp.zeros((lay.n_pad,) if potential else (d, lay.n_pad), dtype)
    mom = tree_moments(ex, xg, tree.q.reshape(G, S), centres)  # (L+1, n_m, G)
    n_rows = (L + 1) * G  # flat node index l * G + k; n_rows marks an empty slot
    c_all = jnp.moveaxis(centres, 1, 0).reshape(d, n_rows)
    M_all = jnp.moveaxis(mom, 1, 0).reshape(ex.n_m, n_rows)
    As, Bs = [], []
    for lev in range(1, L + 1):
        A, B = far[lev - 1]
        As.append(jnp.where(A >= 0, A + lev * G, n_rows))
        Bs.append(B + lev * G)
    A, B = _compact_pairs(jnp.concatenate(As), jnp.concatenate(Bs), n_rows)
    mean_h = cfg.far.endswith("_mean")
    hm = jax.lax.stop_gradient(tree.hmean).reshape(n_rows) if mean_h else None
    P = A.shape[0]
    c = max(1, min(cfg.m2l_chunk, P))
    n_chunks = -(-P // c)
    pad = n_chunks * c - P
    if pad:
        A = jnp.concatenate([A, jnp.full((pad,), n_rows, jnp.int32)])
        B = jnp.concatenate([B, jnp.zeros((pad,), jnp.int32)])

    def m2l_chunk(a, b):
        ok = a < n_rows
        ac = jnp.where(ok, a, 0)
        Mb, Ma = M_all[:, b], M_all[:, ac]
        pl = 0.5 * (hm[ac] + hm[b]) if mean_h else length
        if d == 3:
            R = c_all[:, ac] - c_all[:, b]
            R = jnp.where(ok[None], R, 1.0)  # empty slots: a harmless separation
            r2 = R[0] * R[0] + R[1] * R[1] + R[2] * R[2]
            if cfg.far == "coulomb":
                gd = green_derivatives("coulomb", r2, ex.p)
            elif cfg.far == "alpha":
                gd = _alpha_derivatives(r2, ex.p, length)
            else:
                gd = green_derivatives("plummer", r2, ex.p, pl)
            tc = taylor_coefficients(ex, R, gd)
            return m2l_radial_pair(ex, tc, Mb, Ma)
        tA = c_all[:, ac]
        sB = jnp.where(ok[None], c_all[:, b], tA + 1.0)
        if cfg.far == "ring":
            return ring_m2l(ex, tA, sB, Mb, form="coulomb", reverse_moments=Ma)
        return ring_m2l(ex, tA, sB, Mb, form="plummer", length=pl, reverse_moments=Ma)

    def add_chunk(own, a, b):
        # node-major accumulator (n_rows, n_l): each scattered update is one contiguous row
        # (measured 4x cheaper on XLA:CPU than scattering columns of (n_l, n_rows))
        la, lb = m2l_chunk(a, b)
        own = own.at[a].add(la.T, mode="drop")
        return own.at[jnp.where(a < n_rows, b, n_rows)].add(lb.T, mode="drop")

    def body(own, ab):
        a, b = ab
        # the pairs are compacted (valid first): chunks past the count are skipped
        return jax.lax.cond(a[0] < n_rows, add_chunk, lambda own, a, b: own, own, a, b), None

    Ac, Bc = A.reshape(n_chunks, c), B.reshape(n_chunks, c)
    own0 = jnp.zeros((n_rows, ex.n_l), dtype)
    if n_chunks == 1:
        own, _ = body(own0, (Ac[0], Bc[0]))
    else:
        own, _ = jax.lax.scan(jax.checkpoint(body), own0, (Ac, Bc))
    own = jnp.moveaxis(own.T.reshape(ex.n_l, L + 1, G), 1, 0)  # (L+1, n_l, G)
    leaf_loc = locals_to_leaves(ex, own, centres)
    v = xg - centres[L][:, :, None]
    out = evaluate_locals(ex, leaf_loc, v, potential=potential)
    return out.reshape(lay.n_pad) if potential else out.reshape(d, lay.n_pad)


def _alpha_derivatives(r2, n_max, alpha):
    """alpha Green's function derivatives, bare Coulomb where alpha == 0 (a traced zero)."""
    pos = alpha > 0
    safe = jnp.where(pos, alpha, 1.0)
    ga = green_derivatives("alpha", r2, n_max, safe)
    gc = green_derivatives("coulomb", r2, n_max)
    return [jnp.where(pos, x, y) for x, y in zip(ga, gc)]


# ------------------------------------------------------------------------------------------------
# the jitted core
# ------------------------------------------------------------------------------------------------
@partial(jax.jit, static_argnames=("cfg",))
def _tree_core(positions, charges, length, hvec, theta, *, cfg: _Config):
    lay = cfg.layout
    dtype = positions.dtype
    tree = build_tree(lay, positions, charges, hvec, axisym=cfg.model.geometry == "axisym")
    scale = tree.scale
    length_n = length / scale
    hmax = None
    if cfg.support:
        hmax = tree.hmax if tree.hmax is not None else jax.lax.stop_gradient(length_n)
    lists = interaction_lists(
        tree.centres, tree.radii, hmax, theta, cfg.support, cfg.capacity.far, cfg.capacity.near
    )
    out = _near_sum(cfg, tree, lists.near, length_n) + _far_sum(cfg, tree, lists.far, length_n)
    const = coulomb_constant(cfg.model.geometry)
    power = 1 if cfg.kind == "potential" else 2
    slots = real_slots(lay)
    out = (out[slots] if cfg.kind == "potential" else out[:, slots].T) * (const / scale**power)
    out = jnp.zeros_like(out).at[tree.perm[slots]].set(out)
    out = jnp.where(lists.overflow, jnp.nan, out).astype(dtype)
    return out, (lists.overflow, lists.counts_far, lists.counts_near)


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------
_CAPACITY_CACHE: dict = {}


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs if x is not None)


def _static_float(name: str, value, interval: str, ok, detail: str) -> float:
    """``value`` as a concrete Python float for which ``ok(v)`` holds (it sets static list
    capacities, so a traced value is refused); ValueError naming ``name`` otherwise."""
    if isinstance(value, jax.core.Tracer):
        raise ValueError(f"{name}: must be a concrete Python float (it sets the static list capacities), got a traced value")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a float in {interval}, got {value!r}") from None
    if np.ndim(value) != 0 or not math.isfinite(v) or not ok(v):
        raise ValueError(f"{name}: expected a finite {detail}, got {value!r}")
    return v


def _check_theta(theta) -> float:
    return _static_float("theta", theta, "(0, 1]", lambda t: 0.0 < t <= 1.0,
                         "opening angle in (0, 1] (r_A + r_B < theta * distance; theta > 1 lets the expansions diverge)")


def _check_theta_decay(theta_decay) -> float:
    return _static_float("theta_decay", theta_decay, "[0, 1]", lambda g: 0.0 <= g <= 1.0,
                         "float in [0, 1] (the opening angle shrinks by 2^-theta_decay per level upwards; "
                         "0 = one angle for every level)")


_DEFAULT_ORDER = {3: 4, 2: 4}


def _check_order(order, d):
    if order is None:
        return _DEFAULT_ORDER[d]
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or not (1 <= int(order) <= 8):
        raise ValueError(f"order: expected an integer expansion order in [1, 8], got {order!r}")
    return int(order)


@partial(jax.jit, static_argnames=("layout", "axisym"))
def _build_geometry(positions, lengths, *, layout, axisym):
    tree = build_tree(layout, positions, jnp.zeros(positions.shape[:1], positions.dtype), lengths, axisym)
    return tree.centres, tree.radii, tree.hmax, tree.scale


def _plan_capacity(layout, positions, length, hv, theta, support, margin=1.15, axisym=False) -> TreeCapacity:
    """Exact counts on the host (numpy traversal of the jitted tree geometry), with margin."""
    centres, radii, hmax, scale = _build_geometry(positions, hv, layout=layout, axisym=axisym)
    if support:
        hmax = hmax if hmax is not None else float(np.asarray(length) / np.asarray(scale))
    cf, cn = count_pairs_host(centres, radii, hmax, theta, support)
    return _capacity_from_counts(cf, cn, margin)


_DENSE_PAIRS = 1 << 10  # levels with at most this many node pairs are kept dense (no compaction)


def _capacity_from_counts(cf, cn, margin):
    L = len(cf) - 1
    far, near = [], []
    for l in range(L + 1):
        if 4**l <= _DENSE_PAIRS:
            far.append(4**l)
            near.append(4**l)
        else:
            far.append(int(min(4**l, _ladder(cf[l] * margin))))
            near.append(int(min(4**l, _ladder(cn[l] * margin))))
    return TreeCapacity(tuple(far), tuple(near))


def plan_capacity(
    positions,
    *,
    geometry: str = "3d",
    softening=0.0,
    kernel: Optional[str] = None,
    h=None,
    theta: float = 0.5,
    leaf_size: Optional[int] = None,
    max_depth: Optional[int] = None,
    margin: float = 1.15,
    theta_decay: float = 0.0,
) -> TreeCapacity:
    """The list capacities the tree needs for ``positions`` (host, outside jit), times ``margin``.

    Pass the result as ``capacity=`` to ``tree_electric_field`` inside a jitted loop; recompute
    it (outside jit) when ``TreeInfo.overflow`` reports that the particles moved too far.
    """
    check_geometry(geometry)
    theta = _check_theta(theta)
    decay = _check_theta_decay(theta_decay)
    positions = jnp.asarray(positions)
    n = check_common(positions, jnp.zeros(positions.shape[:1]), geometry, softening, kernel, h, None, "tree", theta)
    dtype = jnp.result_type(positions, float)
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    layout = tree_layout(n, positions.shape[1], leaf_size, max_depth)
    _, support = _far_kind(model, hv is not None)
    hv = None if hv is None else jnp.asarray(hv, dtype)
    thetas = level_thetas(theta, decay, layout.n_levels)
    return _plan_capacity(layout, positions.astype(dtype), jnp.asarray(length, dtype), hv, thetas, support, margin,
                          geometry == "axisym")


def _tree_eval(kind, positions, charges, geometry, softening, kernel, h, theta, mask, leaf_size, max_depth,
               capacity, return_info, chunk, order, theta_decay):
    check_geometry(geometry)
    if geometry not in TREE_GEOMETRIES:
        raise ValueError(
            f"geometry: the tree supports {list(TREE_GEOMETRIES)}, got {geometry!r}; use method='direct'"
        )
    theta = _check_theta(theta)
    decay = _check_theta_decay(theta_decay)
    n = check_common(positions, charges, geometry, softening, kernel, h, mask, "tree", theta)
    positions = jnp.asarray(positions)
    dtype = jnp.result_type(positions, charges, float)
    positions = positions.astype(dtype)
    charges = masked(jnp.asarray(charges, dtype), mask)
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    length = jnp.asarray(length, dtype)
    hv = None if hv is None else jnp.asarray(hv, dtype)
    d = positions.shape[1]
    order = _check_order(order, d)
    layout = tree_layout(n, d, leaf_size, max_depth)
    far, support = _far_kind(model, hv is not None)
    traced = _is_traced(positions, charges, length, hv)
    if not traced:
        xv = np.asarray(positions)
        if n > 1 and np.all(xv == xv[0]):
            raise ValueError(
                f"positions: all {n} particles are at one point {xv[0].tolist()}; no pair can be "
                "separated by the tree (use method='direct')"
            )
    thetas = level_thetas(theta, decay, layout.n_levels)
    key = (layout, theta, decay, far, support)
    if capacity is None:
        capacity = _CAPACITY_CACHE.get(key)
        if capacity is None:
            if traced:
                capacity = default_capacity(layout, theta, decay)
            else:
                capacity = _plan_capacity(layout, positions, length, hv, thetas, support, axisym=geometry == "axisym")
    elif not isinstance(capacity, TreeCapacity):
        raise ValueError(f"capacity: expected a TreeCapacity or None, got {capacity!r}")
    elif len(capacity.far) != layout.n_levels + 1:
        raise ValueError(
            f"capacity: has {len(capacity.far)} levels, the tree of {n} particles has {layout.n_levels + 1}"
        )
    S = layout.leaf_size
    chunk_pairs = int(chunk) if chunk is not None else max(64, (1 << 17) // (S * S))
    m2l_chunk = 1 << 14 if d == 3 else 1 << 10

    def run(cap):
        cfg = _Config(layout, model, far, support, cap, kind, order, chunk_pairs, m2l_chunk)
        out, (ovf, cf, cn) = _tree_core(positions, charges, length, hv, jnp.asarray(thetas, dtype), cfg=cfg)
        return out, TreeInfo(ovf, cf, cn, cap)

    out, info = run(capacity)
    if not traced:
        tries = 0
        while info_overflowed(info):
            tries += 1
            if tries > 8:  # pragma: no cover - exact capacities can never overflow
                raise RuntimeError("tree: list capacities kept overflowing")
            capacity = _plan_capacity(layout, positions, length, hv, thetas, support, axisym=geometry == "axisym") if tries == 1 else TreeCapacity.from_info(info)
            out, info = run(capacity)
        _CAPACITY_CACHE[key] = capacity
    return (out, info) if return_info else out


def tree_electric_field(
    positions,
    charges,
    *,
    geometry: str = "3d",
    softening=0.0,
    kernel: Optional[str] = None,
    h=None,
    theta: float = 0.5,
    mask=None,
    leaf_size: Optional[int] = None,
    max_depth: Optional[int] = None,
    capacity: Optional[TreeCapacity] = None,
    return_info: bool = False,
    chunk: Optional[int] = None,
    order: Optional[int] = None,
    theta_decay: float = 0.0,
):
    """Electric field (N, d) [V/m] at each particle from all the others, by the tree.

    Same arguments and result as ``jaxspark.field.electric_field`` (geometries "3d" and
    "axisym"); ``theta`` in (0, 1] is the opening angle (smaller = more accurate; theta -> 0
    reproduces the direct sum). Tree options: ``leaf_size`` (largest leaf, default 32 in 3d, 16 in axisym),
    ``max_depth`` (cap on the levels; ValueError if it cannot hold the particles),
    ``capacity`` (static list sizes; default from theta, grown automatically when called with
    concrete arrays), ``return_info`` (also return a ``TreeInfo``: overflow flag and the pair
    counts each level needed), ``chunk`` (near leaf pairs per scan step), ``order`` (expansion
    order, default 4), ``theta_decay`` (>= 0: nodes holding more particles are opened at smaller
    angles, theta_l = theta (n_l / n_leaf)^-theta_decay; default 0, see the module docstring).
    Under jit an overflow returns NaN (see the module docstring).
    """
    return _tree_eval("field", positions, charges, geometry, softening, kernel, h, theta, mask, leaf_size,
                      max_depth, capacity, return_info, chunk, order, theta_decay)


def tree_electric_potential(
    positions,
    charges,
    *,
    geometry: str = "3d",
    softening=0.0,
    kernel: Optional[str] = None,
    h=None,
    theta: float = 0.5,
    mask=None,
    leaf_size: Optional[int] = None,
    max_depth: Optional[int] = None,
    capacity: Optional[TreeCapacity] = None,
    return_info: bool = False,
    chunk: Optional[int] = None,
    order: Optional[int] = None,
    theta_decay: float = 0.0,
):
    """Potential (N,) [V] at each particle from all the others, by the tree (see
    ``tree_electric_field``; conventions as ``jaxspark.field.electric_potential``: the own term
    is left out in 3d, the finite own-ring potential included in axisym with softening)."""
    return _tree_eval("potential", positions, charges, geometry, softening, kernel, h, theta, mask, leaf_size,
                      max_depth, capacity, return_info, chunk, order, theta_decay)


# ------------------------------------------------------------------------------------------------
# method="auto"
# ------------------------------------------------------------------------------------------------
_CROSSOVER_FALLBACK = {"3d": 4000, "axisym": 2000}


def crossover() -> dict:
    """The measured crossover record (jaxspark/field/crossover.json, written by
    scripts/bench_tree.py): {"3d": n, "axisym": n, "machine": {...}, ...}."""
    try:
        text = resources.files("jaxspark.field").joinpath("crossover.json").read_text()
        return json.loads(text)
    except (FileNotFoundError, OSError, ValueError):
        return {"crossover_n": dict(_CROSSOVER_FALLBACK), "machine": None, "note": "fallback (no crossover.json)"}


def choose_method(n: int, geometry: str) -> str:
    """"tree" if ``n`` is at or above the measured direct/tree crossover for ``geometry``,
    else "direct" ("2d" always "direct": the tree has no line-charge expansions)."""
    check_geometry(geometry)
    if geometry not in TREE_GEOMETRIES:
        return "direct"
    n_cross = crossover().get("crossover_n", _CROSSOVER_FALLBACK).get(geometry, _CROSSOVER_FALLBACK[geometry])
    return "tree" if int(n) >= int(n_cross) else "direct"
