"""Dual-tree, level-by-level interaction lists with fixed capacities (jit-able).

The lists are symmetric: only node pairs (A, B) with A <= B are kept, and every far or near
pair acts both ways (A on B and B on A). Starting from the root pair (0, 0), each *near* pair of
level l is split into its child pairs (2A + i, 2B + j) of level l + 1 (for A == B the mirror
child (2A + 1, 2A) is dropped). A child pair is **far** (multipole-to-local both ways) when

    r_A + r_B < theta_l * |c_A - c_B|                                  (1)

(theta_l: the opening angle of level l, one value or one per level)
and, for compact-support softened kernels (support radius ``support * h``), its closest
particles are beyond the support, so that its far field is exactly the bare kernel:

    |c_A - c_B| - r_A - r_B >= support * max(hmax_A, hmax_B)           (2)

Otherwise it stays near and is split again; near pairs left at the leaf level are summed
particle by particle.

Storage per level l: a *dense* level (all pairs fit its capacity) keeps every pair of an
(n_l, n_l) grid with a mask, no compaction; deeper levels compact their far and near pairs into
``caps_far[l]`` / ``caps_near[l]`` slots (one blocked prefix sum and two scatters). A list that
needs more slots than it has sets ``overflow`` and the counts needed are returned, so the caller
can grow the capacities: pairs are never dropped silently.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["InteractionLists", "interaction_lists", "exact_caps", "is_dense", "count_pairs_host", "n_pairs_max", "prefix_sum"]


class InteractionLists(NamedTuple):
    """far: tuple over levels 1..L of (A, B) int32 arrays (A <= B; A = -1: empty slot).
    near: (A, B) leaf pairs (A <= B; A = -1 for empty slots).
    counts_far, counts_near (L + 1,) int32: slots each level needed; overflow: bool scalar."""

    far: tuple
    near: tuple
    counts_far: jax.Array
    counts_near: jax.Array
    overflow: jax.Array


def n_pairs_max(level: int) -> int:
    """Number of node pairs A <= B at a level (n (n + 1) / 2, n = 2^level)."""
    n = 2**level
    return n * (n + 1) // 2


def exact_caps(n_levels: int):
    """Capacities that can never overflow (every pair at every level)."""
    c = tuple(4**l for l in range(n_levels + 1))
    return c, c


def is_dense(level: int, caps_far, caps_near) -> bool:
    return 4**level <= caps_far[level] and 4**level <= caps_near[level]


def prefix_sum(mask, block: int = 1024):
    """Inclusive prefix sum (int32) of a bool vector, blocked (faster on XLA:CPU)."""
    m = mask.shape[0]
    if m <= block:
        return jnp.cumsum(mask, dtype=jnp.int32)
    nb = -(-m // block)
    x = jnp.pad(mask.astype(jnp.int32), (0, nb * block - m)).reshape(nb, block)
    inner = jnp.cumsum(x, axis=1, dtype=jnp.int32)
    offs = jnp.cumsum(inner[:, -1]) - inner[:, -1]
    return (inner + offs[:, None]).reshape(-1)[:m]


def _scatter(mask, pos, cap: int, values):
    """values[i] for mask[i] written to slot pos[i] of a (cap,) array filled with -1."""
    slot = jnp.where(mask, pos, cap)  # out of range: dropped
    return jnp.full((cap,), -1, jnp.int32).at[slot].set(values, mode="drop")


def _mac(dist, rs, theta, support, hm):
    ok = rs < theta * dist
    if support and hm is not None:
        ok = ok & (dist - rs >= support * hm)
    return ok


def interaction_lists(centres, radii, hmax, theta, support, caps_far, caps_near) -> InteractionLists:
    """Symmetric far lists of every level and the near leaf list (module docstring).

    centres (L+1, G, d), radii (L+1, G), hmax (L+1, G) | scalar | None; theta > 0, a scalar or (L+1,) per level;
    support: kernel support in units of h (0 disables condition (2)).
    """
    L = centres.shape[0] - 1
    dtype = centres.dtype
    theta = jnp.broadcast_to(jnp.asarray(theta, dtype), (L + 1,))  # per level
    per_node_h = hmax is not None and jnp.ndim(hmax) == 2
    far = []
    counts_far = [jnp.int32(0)]
    counts_near = [jnp.int32(1)]
    overflow = jnp.bool_(False)
    dense_prev = True
    near_mask = jnp.ones((1, 1), bool)  # level 0: the root pair (0, 0) is near
    nA = nB = None
    ncount = jnp.int32(1)
    for lev in range(1, L + 1):
        n_l = 2**lev
        c = centres[lev][:n_l]
        r = radii[lev][:n_l]
        h = hmax[lev][:n_l] if per_node_h else hmax
        if dense_prev:
            # all pairs of an (n_l, n_l) grid: candidates if A <= B and the parent pair was near
            par = jnp.broadcast_to(near_mask[:, None, :, None], (n_l // 2, 2, n_l // 2, 2)).reshape(n_l, n_l)
            upper = jnp.arange(n_l)[:, None] <= jnp.arange(n_l)[None, :]
            valid = par & upper
            dist = jnp.sqrt(jnp.sum((c[:, None, :] - c[None, :, :]) ** 2, axis=-1))
            rs = r[:, None] + r[None, :]
            hm = jnp.maximum(h[:, None], h[None, :]) if per_node_h else h
            ok = _mac(dist, rs, theta[lev], support, hm)
            acc = valid & ok
            nxt = valid & ~ok
            if is_dense(lev, caps_far, caps_near):
                k = jnp.arange(n_l * n_l, dtype=jnp.int32)
                A = jnp.right_shift(k, lev)
                B = jnp.bitwise_and(k, n_l - 1)
                far.append((jnp.where(acc.reshape(-1), A, -1), B))
                near_mask = nxt
                fcount = jnp.sum(acc, dtype=jnp.int32)
                ncount = jnp.sum(nxt, dtype=jnp.int32)
                counts_far.append(fcount)
                counts_near.append(ncount)
                continue
            # first compacted level: candidates = the grid
            k = jnp.arange(n_l * n_l, dtype=jnp.int32)
            A = jnp.right_shift(k, lev)
            B = jnp.bitwise_and(k, n_l - 1)
            acc, nxt = acc.reshape(-1), nxt.reshape(-1)
            cn = prefix_sum(nxt)
            cf = prefix_sum(acc)
            pos_far, pos_near = cf - 1, cn - 1
            far_keep = acc
            fcount, ncount = cf[-1], cn[-1]
        else:
            # children of the compacted near pairs of the previous level (a valid prefix)
            P = nA.shape[0]
            pvalid = jnp.arange(P) < ncount
            rows = jnp.concatenate([c.reshape(n_l // 2, 2, -1), r.reshape(n_l // 2, 2, 1)], axis=-1)
            if per_node_h:
                rows = jnp.concatenate([rows, h.reshape(n_l // 2, 2, 1)], axis=-1)
            ra = rows[nA]  # (P, 2, k): children 2A, 2A + 1
            rb = rows[nB]
            d = c.shape[-1]
            diff = ra[:, :, None, :d] - rb[:, None, :, :d]
            dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1)).reshape(-1)
            rs = (ra[:, :, None, d] + rb[:, None, :, d]).reshape(-1)
            hm = jnp.maximum(ra[:, :, None, d + 1], rb[:, None, :, d + 1]).reshape(-1) if per_node_h else h
            ok = _mac(dist, rs, theta[lev], support, hm)
            i2 = jnp.array([0, 0, 1, 1], jnp.int32)
            j2 = jnp.array([0, 1, 0, 1], jnp.int32)
            A = (2 * nA[:, None] + i2[None, :]).reshape(-1)
            B = (2 * nB[:, None] + j2[None, :]).reshape(-1)
            valid = jnp.repeat(pvalid, 4)
            mirror = jnp.repeat(nA == nB, 4) & (jnp.tile(i2 > j2, P))  # (2A+1, 2A): dropped
            nxt = valid & ~ok & ~mirror
            # every valid candidate is near or "far": positions of far ones follow from cn
            cn = prefix_sum(nxt)
            idx = jnp.arange(A.shape[0], dtype=jnp.int32)
            pos_far, pos_near = idx - cn, cn - 1
            far_keep = valid & ~nxt
            fcount = 4 * jnp.minimum(ncount, P) - cn[-1]
            ncount = cn[-1]
            acc = valid & ok & ~mirror
        fi = _scatter(far_keep, pos_far, caps_far[lev], jnp.where(acc, jnp.arange(A.shape[0], dtype=jnp.int32), -1))
        ni = _scatter(nxt, pos_near, caps_near[lev], jnp.arange(A.shape[0], dtype=jnp.int32))
        fv = fi >= 0
        fi0 = jnp.maximum(fi, 0)
        far.append((jnp.where(fv, A[fi0], -1), jnp.where(fv, B[fi0], 0)))
        nv = ni >= 0
        ni0 = jnp.maximum(ni, 0)
        nA = jnp.where(nv, A[ni0], 0)
        nB = jnp.where(nv, B[ni0], 0)
        dense_prev = False
        overflow = overflow | (fcount > caps_far[lev]) | (ncount > caps_near[lev])
        counts_far.append(fcount)
        counts_near.append(ncount)
    if L == 0:
        near = (jnp.zeros((1,), jnp.int32), jnp.zeros((1,), jnp.int32))
    elif dense_prev:
        n_l = 2**L
        k = jnp.arange(n_l * n_l, dtype=jnp.int32)
        near = (jnp.where(near_mask.reshape(-1), jnp.right_shift(k, L), -1), jnp.bitwise_and(k, n_l - 1))
    else:
        near = (jnp.where(jnp.arange(nA.shape[0]) < ncount, nA, -1), nB)
    return InteractionLists(tuple(far), near, jnp.stack(counts_far), jnp.stack(counts_near), overflow)


def count_pairs_host(centres, radii, hmax, theta, support: float):
    """Exact far / near slot counts per level (as ``interaction_lists`` needs them; theta a scalar
    or one angle per level), on the host with numpy, without capacities. Returns two int64
    arrays of length L + 1."""
    c_all = np.asarray(centres)
    r_all = np.asarray(radii)
    h_all = None if hmax is None else np.asarray(hmax)
    per_node_h = h_all is not None and h_all.ndim == 2
    L = c_all.shape[0] - 1
    th = np.broadcast_to(np.asarray(theta, float), (L + 1,))
    cf, cn = [0], [1]
    A = np.zeros(1, np.int64)
    B = np.zeros(1, np.int64)
    for lev in range(1, L + 1):
        P = A.shape[0]
        A4 = (2 * A[:, None] + np.array([0, 0, 1, 1])[None, :]).reshape(-1)
        B4 = (2 * B[:, None] + np.array([0, 1, 0, 1])[None, :]).reshape(-1)
        mirror = np.repeat(A == B, 4) & np.tile(np.array([False, False, True, False]), P)
        c, r = c_all[lev], r_all[lev]
        dist = np.sqrt(np.sum((c[A4] - c[B4]) ** 2, axis=-1))
        rs = r[A4] + r[B4]
        ok = rs < th[lev] * dist
        if support and h_all is not None:
            hm = np.maximum(h_all[lev][A4], h_all[lev][B4]) if per_node_h else h_all
            ok &= dist - rs >= support * hm
        near = ~ok & ~mirror
        # a compacted level stores its mirror children as empty far slots
        cf.append(int(4 * P - near.sum()))
        A, B = A4[near], B4[near]
        cn.append(int(A.shape[0]))
    return np.array(cf), np.array(cn)
