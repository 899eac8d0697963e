"""Hilbert (Peano-Hilbert) keys and the Hilbert sort of a point cloud, in pure jnp (jit-able).

Why not only Morton: the tree (``spatial_tree``) cuts the sorted particles into runs of equal
count, and a run almost never starts or ends on a cell boundary. On the Z-curve consecutive
cells can be far apart (the curve jumps across the parent cell), so the few particles a run
takes from the next cell stretch its bounding box - measured on a uniform cloud of 1e5 points:
leaf radii 1.26x (median) and up to 13x those of an ideal cube, mean r^3 5.6x, which inflates
the near zone of the dual-tree walk by the same factor. The Hilbert curve is continuous
(consecutive cells share a face), so a run that spills over takes particles from next to its
own cell (the locality that Peano-Hilbert domain decompositions rely on, e.g. GADGET-2,
Springel 2005, MNRAS 364, 1105).

Key: J. Skilling, "Programming the Hilbert curve", AIP Conf. Proc. 707, 381 (2004): the
"axes to transpose" transform of the per-axis cell indices, then the same bit interleave as the
Morton key (``morton.interleave``), split into two uint32 words (works without x64):

    3-D: 20 bits per axis (2 x 30-bit words),  2-D: 30 bits per axis (2 x 30-bit words).
"""

from __future__ import annotations

import jax.numpy as jnp

from .morton import interleave, cell_halves, sort_by_keys

__all__ = ["hilbert_transpose", "hilbert_keys", "hilbert_order"]


def hilbert_transpose(cells, bits: int):
    """Skilling's AxestoTranspose: per-axis uint32 cell indices (each < 2**bits) -> the Hilbert
    index in "transpose" form (bit b of axis i is bit b * d + (d - 1 - i) of the index)."""
    X = list(cells)
    d = len(X)
    # inverse undo of the excess work
    for b in range(bits - 1, 0, -1):
        Q = jnp.uint32(1 << b)
        P = jnp.uint32((1 << b) - 1)
        for i in range(d):
            bit = (X[i] & Q) != 0
            if i == 0:
                X[0] = jnp.where(bit, X[0] ^ P, X[0])
                continue
            t = jnp.where(bit, jnp.uint32(0), (X[0] ^ X[i]) & P)
            X[0] = jnp.where(bit, X[0] ^ P, X[0] ^ t)
            X[i] = X[i] ^ t
    # Gray encode
    for i in range(1, d):
        X[i] = X[i] ^ X[i - 1]
    t = jnp.zeros_like(X[0])
    for b in range(bits - 1, 0, -1):
        t = jnp.where((X[d - 1] & jnp.uint32(1 << b)) != 0, t ^ jnp.uint32((1 << b) - 1), t)
    return [x ^ t for x in X]


def hilbert_keys(positions, origin=None, side=None):
    """(hi, lo) uint32 Hilbert words of ``positions`` (N, d), d in {2, 3}, in the cube (origin, side)."""
    top, bot, half = cell_halves(positions, origin, side, "Hilbert")
    T = hilbert_transpose([(t << half) | b for t, b in zip(top, bot)], 2 * half)
    mask = jnp.uint32((1 << half) - 1)
    return interleave([t >> half for t in T]), interleave([t & mask for t in T])


def hilbert_order(positions, origin=None, side=None):
    """Permutation (N,) int32 sorting ``positions`` along the Hilbert curve (ties: by index)."""
    return sort_by_keys(*hilbert_keys(positions, origin, side))
