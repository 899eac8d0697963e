"""A balanced binary tree on the Hilbert order, rebuilt from scratch inside jit.

Construction (fixed shapes, no Python recursion, no data-dependent sizes):

1. Normalise positions into the unit cube of their bounding box (``morton.bounding_cube``) and
   sort them along the Hilbert curve (``hilbert.hilbert_order``, ``lax.sort``). The Hilbert
   curve, not the Z-curve: runs of equal count rarely end on a cell boundary, and on the
   Z-curve the particles a run takes from the next cell can be far away; measured at N = 1e5
   (uniform, leaves of 25) this made the mean leaf r^3 5.6x that of a cube (1.15x on the
   Hilbert curve) and the tree 2-2.5x slower (3d and axisym) at the same error.
2. Spread the sorted particles over ``G = 2**n_levels`` leaves of ``leaf_size`` slots, leaf g
   taking sorted particles [floor(g n / G), floor((g + 1) n / G)) (so leaves differ by at most
   one particle), and fill the spare slots of a leaf with zero-charge copies of its last
   particle (copies leave every bounding box unchanged).
3. Level l (0 = root, L = ``n_levels`` = leaves) has ``2**l`` nodes; node k of level l holds the
   contiguous sorted slots [k n_pad / 2^l, (k + 1) n_pad / 2^l); its children are 2k and 2k + 1.
   Every node of a level holds the same number of particles, so the tree adapts to clustering
   by construction: it is the linear octree (quadtree) of the curve order cut by particle count
   instead of by cell boundaries - each node is a run of the space-filling curve.
4. Per node: the axis-aligned bounding box of its particles, its geometric centre (the
   expansion centre - never a centre of charge, undefined for a neutral cell), a radius bound
   ``r >= max |x - centre|`` (exact at the leaves; above, the smaller of the half diagonal and
   ``max_child (|c_child - c| + r_child)``) and the largest softening length (``hmax``).

Node arrays are stored level-major as (L + 1, G, ...) with G = 2**L: level l uses rows
[0, 2**l). The bottom-up pass is one ``lax.scan`` over levels (a fixed-shape body), which keeps
the compiled program small. Geometry carries no gradient (it is piecewise constant in the
positions); the sorted positions, charges and lengths do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .hilbert import hilbert_order
from .morton import bounding_cube

__all__ = ["TreeLayout", "Tree", "tree_layout", "build_tree", "upward", "slot_sources", "real_slots", "DEFAULT_LEAF_SIZE", "MAX_LEAF_SIZE"]

# Largest leaf per spatial dimension (3: "3d", 2: axisym rings), measured on 2 CPU cores
# (uniform cloud, cubic kernel, h = half the spacing, theta 0.5, N = 1e4 .. 1e5): point pairs
# are cheap next to the M2L of a node pair, so 3-D leaves of ~25 particles balance the near and
# far sums (4.4x faster than leaves of 8 at 1e4); ring pairs cost ~25x a point pair, so
# axisym leaves are smaller (16: 1.8x faster than 8, 1.4x faster than 32 at 1e4).
DEFAULT_LEAF_SIZE = {3: 32, 2: 16}
MAX_LEAF_SIZE = 256


@dataclass(frozen=True)
class TreeLayout:
    """Static shape of a tree: ``n`` particles in ``2**n_levels`` leaves of ``leaf_size`` slots."""

    n: int
    dim: int
    leaf_size: int
    n_levels: int

    @property
    def n_pad(self) -> int:
        return self.leaf_size * 2**self.n_levels

    @property
    def n_leaves(self) -> int:
        return 2**self.n_levels


def tree_layout(n: int, dim: int, leaf_size: Optional[int] = None, max_depth: Optional[int] = None) -> TreeLayout:
    """The layout for ``n`` particles: the fewest levels whose leaves hold <= ``leaf_size``.

    ``leaf_size`` (default ``DEFAULT_LEAF_SIZE``) is the largest leaf; the actual leaf size is
    ``ceil(n / 2**n_levels)`` (padding wastes less than one slot per leaf). ``max_depth`` caps the
    number of levels; ValueError if that depth cannot hold ``n`` particles in leaves of at most
    ``MAX_LEAF_SIZE``.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"positions: the tree needs at least 1 particle, got {n}")
    s0 = DEFAULT_LEAF_SIZE[dim] if leaf_size is None else leaf_size
    if isinstance(s0, bool) or not isinstance(s0, int) or not (1 <= s0 <= MAX_LEAF_SIZE):
        raise ValueError(f"leaf_size: expected an integer in [1, {MAX_LEAF_SIZE}], got {leaf_size!r}")
    levels = 0
    while s0 * 2**levels < n:
        levels += 1
    if max_depth is not None:
        if isinstance(max_depth, bool) or not isinstance(max_depth, int) or max_depth < 0:
            raise ValueError(f"max_depth: expected an integer >= 0, got {max_depth!r}")
        if levels > max_depth:
            need = math.ceil(n / 2**max_depth)
            if need > MAX_LEAF_SIZE:
                raise ValueError(
                    f"max_depth: {max_depth} levels cannot hold {n} particles (leaves would need "
                    f"{need} > {MAX_LEAF_SIZE} slots); use max_depth >= "
                    f"{math.ceil(math.log2(n / MAX_LEAF_SIZE))} or leave it None"
                )
            levels = max_depth
    size = math.ceil(n / 2**levels)
    return TreeLayout(n=n, dim=dim, leaf_size=int(size), n_levels=int(levels))


class Tree(NamedTuple):
    """Arrays of one tree (a pytree). Lengths are in units of ``scale``, measured from ``origin``.

    perm (n_pad,) int32       slot -> input index (a pad repeats the last particle of its leaf)
    x (n_pad, d)              sorted, normalised positions (differentiable)
    q (n_pad,)                sorted charges, 0 in the pads (differentiable)
    hp (n_pad,) or None       sorted per-particle softening lengths, normalised (differentiable)
    centres (L+1, G, d)       node expansion centres (bounding-box centres), no gradient
    radii (L+1, G)            radius bounds, no gradient
    hmax, hmean (L+1, G)      largest / mean hp per node (None without hp), no gradient
    origin (d,), scale ()     x_input = origin + scale * x
    half (G, d)               half-widths of the leaf bounding boxes (about ``centres[L]``)
    """

    perm: jax.Array
    x: jax.Array
    q: jax.Array
    hp: Optional[jax.Array]
    centres: jax.Array
    radii: jax.Array
    hmax: Optional[jax.Array]
    hmean: Optional[jax.Array]
    origin: jax.Array
    scale: jax.Array
    half: Optional[jax.Array] = None


def slot_sources(layout: TreeLayout):
    """Static (numpy) maps: slot -> sorted particle index (n_pad,), and the pad flags (n_pad,).

    Leaf g holds sorted particles [floor(g n / G), floor((g + 1) n / G)); its spare slots repeat
    its last particle. ``real_slots(layout)`` lists the n slots holding real particles in order.
    """
    import numpy as np

    n, G, S = layout.n, layout.n_leaves, layout.leaf_size
    start = (np.arange(G + 1) * n) // G
    count = np.diff(start)
    s = np.arange(S)[None, :]
    src = start[:-1, None] + np.minimum(s, np.maximum(count[:, None] - 1, 0))
    pad = s >= count[:, None]
    return src.reshape(-1).astype(np.int32), pad.reshape(-1)


def real_slots(layout: TreeLayout):
    """The slots (n,) holding sorted particles 0 .. n-1 (static numpy)."""
    import numpy as np

    src, pad = slot_sources(layout)
    return np.nonzero(~pad)[0].astype(np.int32)


def upward(leaf_vals, combine, n_levels: int):
    """Bottom-up pass: level-major stacks (L+1, G, ...) from leaf values (G, ...).

    ``combine(children)`` maps a pytree of (G/2, 2, ...) child pairs to (G/2, ...) parents.
    One ``lax.scan`` over levels; rows >= 2**l of level l are zero padding.
    """
    if n_levels == 0:
        return jax.tree.map(lambda a: a[None], leaf_vals)
    G = 2**n_levels

    def body(carry, _):
        pairs = jax.tree.map(lambda a: a.reshape((G // 2, 2) + a.shape[1:]), carry)
        parent = combine(pairs)
        new = jax.tree.map(lambda p: jnp.concatenate([p, jnp.zeros_like(p)], axis=0), parent)
        return new, new

    _, outs = jax.lax.scan(body, leaf_vals, None, length=n_levels)
    return jax.tree.map(lambda o, leaf: jnp.concatenate([o[::-1], leaf[None]], axis=0), outs, leaf_vals)


def build_tree(layout: TreeLayout, positions, charges, lengths=None, axisym: bool = False) -> Tree:
    """The tree of ``positions`` (n, d) [m] with ``charges`` (n,) and optional per-particle
    softening ``lengths`` (n,) [m]. ``axisym``: (r, z) rings, whose kernel depends on r itself,
    so the normalisation keeps the axis (origin r = 0, scale >= r_max)."""
    n, d = positions.shape
    assert n == layout.n and d == layout.dim, (positions.shape, layout)
    origin, side = bounding_cube(positions)
    if axisym:
        rmax = jnp.max(jax.lax.stop_gradient(positions[:, 0]))
        side = jnp.maximum(side, rmax)
        origin = origin.at[0].set(0.0)
    scale = jnp.where(side > 0, side, 1.0)
    order = hilbert_order(positions, origin, side).astype(jnp.int32)
    n_pad, G, S, L = layout.n_pad, layout.n_leaves, layout.leaf_size, layout.n_levels
    src, is_pad = slot_sources(layout)
    perm = order[src]
    xs = (positions[perm] - origin) / scale
    qs = jnp.where(is_pad, 0.0, charges[perm])
    hp = None if lengths is None else lengths[perm] / scale

    xg = jax.lax.stop_gradient(xs).reshape(G, S, d)
    lo = xg.min(axis=1)
    hi = xg.max(axis=1)
    c = 0.5 * (lo + hi)
    r = jnp.sqrt(jnp.max(jnp.sum((xg - c[:, None, :]) ** 2, axis=-1), axis=1))
    leaf = {"lo": lo, "hi": hi, "c": c, "r": r}
    if hp is not None:
        hg = jax.lax.stop_gradient(hp).reshape(G, S)
        leaf["hmax"] = hg.max(axis=1)
        leaf["hmean"] = hg.mean(axis=1)

    def combine(ch):
        lo = ch["lo"].min(axis=1)
        hi = ch["hi"].max(axis=1)
        c = 0.5 * (lo + hi)
        diag = 0.5 * jnp.sqrt(jnp.sum((hi - lo) ** 2, axis=-1))
        reach = jnp.sqrt(jnp.sum((ch["c"] - c[:, None, :]) ** 2, axis=-1)) + ch["r"]
        out = {"lo": lo, "hi": hi, "c": c, "r": jnp.minimum(diag, reach.max(axis=1))}
        if "hmax" in ch:
            out["hmax"] = ch["hmax"].max(axis=1)
            out["hmean"] = ch["hmean"].mean(axis=1)
        return out

    st = upward(leaf, combine, L)
    return Tree(
        perm, xs, qs, hp, st["c"], st["r"], st.get("hmax"), st.get("hmean"), origin, scale, 0.5 * (hi - lo)
    )
