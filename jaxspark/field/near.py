"""Kernel-softened direct sums as a capped far sum over all pairs plus a near correction.

A kernel-softened pair field F_K (point, line or ring; jaxspark.field.pair, axisym) equals the
bare field wherever the pair is farther apart than L_ij = support x h_ij (h_ij = (h_i + h_j)/2;
for rings: the closest approach in (r, z)). Split

    E_i = C sum_j Q_j F_cap(x_i, x_j; L_ij)  +  C sum_{j near i} Q_j [F_K - F_cap](x_i, x_j)

F_cap (PairModel form "capped") is the bare pair field with the squared separation capped from
below at L^2 (3d g = max(r^2, L^2)^-3/2, 2d g = 1/max(r^2, L^2), rings d^2 -> max(d^2, L^2)):
finite and continuous everywhere and equal to the bare field, hence to F_K, for r >= L. So the
all-pairs sum costs what the bare sum costs, and the correction vanishes beyond the support: it
runs over the pairs closer than L_ij only (the own ring included in axisym). Coincident particles
give finite terms on both sides (no inf - inf); a pair near r = L contributes ~0 to the
correction, so the split is continuous. L enters under stop_gradient: the sum does not depend on
it (every pair it affects is in the near list), so gradients are exact.

Near lists (fixed shapes, padding masked):
- a neighbour list (jaxspark.neighbors.NeighborList: ``idx`` (2, P) int32, padding N, both orders,
  no self pairs) whose radius covers support x h_k for every particle; its overflow flag and that
  coverage make the ``overflow`` flag;
- else built here: particles sorted by a cell of side support x max(h); a particle's candidates
  are the sources in the 3^(d-1) rows of three adjacent cells, ``capacity`` slots per particle
  (static; :func:`near_capacity` picks it from the counts when the positions are concrete).
  More candidates than slots, or a cell grid beyond int32 keys, sets ``overflow``.
An overflowed list is never used silently: :func:`kernel_field` then returns the all-pairs kernel
sum (jax.lax.cond; under vmap both branches run).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..kernels import get_kernel
from .pair import PairModel, coulomb_constant, pair_field, point_field_factor
from .._dispatch import synchronous_cpu_dispatch

synchronous_cpu_dispatch()  # its host pair search runs inside compiled steps

__all__ = ["kernel_field", "near_capacity", "default_capacity", "build_candidates", "cap_lengths"]

_SIDE_PAD = 1.0 + 2.0**-10  # cell side over the largest support radius (rounding margin)
_MAX_KEYS = 2.0**30


def cap_lengths(kernel: str, h):
    """support x h [m]: the radius beyond which the kernel pair field is the bare one."""
    return get_kernel(kernel).support * h


def default_capacity(n: int, d: int) -> int:
    """Candidate slots per particle when the positions are traced (no counts to look at)."""
    return int(min(n, 1024 if d == 3 else 256))


# ------------------------------------------------------------------------------------------------
# the cell-sorted candidate list
# ------------------------------------------------------------------------------------------------
def _ranges(x, radius):
    """(order, start (N, R), count (N, R), key_overflow): particles sorted by cell key; for the
    i-th sorted particle, R = 3^(d-1) runs [start, start + count) of sorted sources covering
    every particle within ``radius``."""
    n, d = x.shape
    side = jnp.maximum(radius * _SIDE_PAD, jnp.finfo(x.dtype).tiny)
    lo = jnp.min(x, axis=0)
    nf = jnp.floor((jnp.max(x, axis=0) - lo) / side) + 1.0
    key_overflow = jnp.prod(jnp.minimum(nf, _MAX_KEYS)) >= _MAX_KEYS
    ncell = jnp.clip(nf, 1.0, _MAX_KEYS).astype(jnp.int32)
    c = jnp.clip(jnp.floor((x - lo) / side), 0.0, _MAX_KEYS).astype(jnp.int32)
    c = jnp.minimum(c, ncell - 1)
    stride = [jnp.int32(1)]
    for a in range(1, d):
        stride.append(stride[-1] * ncell[a - 1])
    key = sum(c[:, a] * stride[a] for a in range(d))
    order = jnp.argsort(key)
    ks = key[order]
    cs = c[order]
    lo0 = jnp.maximum(cs[:, 0] - 1, 0)
    hi0 = jnp.minimum(cs[:, 0] + 1, ncell[0] - 1)
    starts, counts = [], []
    offsets = [()]
    for _ in range(1, d):
        offsets = [o + (k,) for o in offsets for k in (-1, 0, 1)]
    for off in offsets:
        ok = jnp.ones((n,), bool)
        row = jnp.zeros((n,), jnp.int32)
        for a, da in enumerate(off, start=1):
            ca = cs[:, a] + da
            ok = ok & (ca >= 0) & (ca < ncell[a])
            row = row + ca * stride[a]
        s = jnp.searchsorted(ks, lo0 + row, side="left")
        e = jnp.searchsorted(ks, hi0 + row, side="right")
        starts.append(jnp.where(ok, s, 0).astype(jnp.int32))
        counts.append(jnp.where(ok, e - s, 0).astype(jnp.int32))
    return order, jnp.stack(starts, 1), jnp.stack(counts, 1), key_overflow


def build_candidates(x, radius, capacity: int):
    """(order (N,), src (N, K) int32, valid (N, K) bool, overflow () bool): sorted particle i
    (= x[order[i]]) has candidate sources src[i, k] (sorted indices) where valid; every particle
    within ``radius`` of it is among them unless ``overflow``. The particle itself is included."""
    order, start, count, key_overflow = _ranges(x, radius)
    cum = jnp.cumsum(count, axis=1)
    total = cum[:, -1]
    k = jnp.arange(capacity, dtype=jnp.int32)[None, :]
    src = start[:, :1] + k
    for r in range(start.shape[1] - 1):  # jump from the end of run r to the start of run r + 1
        jump = start[:, r + 1] - (start[:, r] + count[:, r])
        src = src + jnp.where(k >= cum[:, r:r + 1], jump[:, None], 0)
    valid = k < total[:, None]
    n = x.shape[0]
    src = jnp.where(valid, jnp.clip(src, 0, n - 1), jnp.arange(n, dtype=jnp.int32)[:, None])
    return order, src, valid, key_overflow | jnp.any(total > capacity)


@jax.jit
def _max_candidates(x, radius):
    _, _, count, key_overflow = _ranges(x, radius)
    return jnp.max(jnp.sum(count, axis=1)), key_overflow


def near_capacity(positions, h, kernel: str) -> Optional[int]:
    """Slots per particle for the candidate list of concrete ``positions`` (the largest count,
    rounded up to a power-of-two ladder so that shapes are reused); None if traced."""
    from .._checks import concrete

    x, hv = concrete(positions), concrete(h)
    if x is None or hv is None:
        return None
    radius = float(np.max(cap_lengths(kernel, hv)))
    m, bad = _max_candidates(jnp.asarray(x), jnp.asarray(radius, jnp.asarray(x).dtype))
    if bool(bad):
        return None
    m = max(int(m), 1)
    return int(min(x.shape[0], 2 ** math.ceil(math.log2(m)) if m > 16 else 16))


# ------------------------------------------------------------------------------------------------
# the near correction
# ------------------------------------------------------------------------------------------------
def _correction(model: PairModel, tgt, src, L, Lc):
    """[F_K - F_cap] components at ``tgt`` from unit sources at ``src`` (tuples of coordinate
    arrays), kernel length L and cap length Lc (both broadcast)."""
    fk = pair_field(model, tgt, src, L)
    fc = pair_field(PairModel(model.geometry, "capped"), tgt, src, Lc)
    return tuple(a - b for a, b in zip(fk, fc))


def _chunks(total: int, per: int) -> int:
    return max(1, -(-total // max(per, 1)))


def _near_candidates(model, x, q, h, capacity, support):
    """Near correction (N, d) and the overflow flag from the cell-sorted candidate list."""
    n, d = x.shape
    radius = jax.lax.stop_gradient(support * jnp.max(h))
    order, src, valid, overflow = build_candidates(jax.lax.stop_gradient(x), radius, capacity)
    xs, qs, hs = x[order], q[order], h[order]
    k = src.shape[1]
    rows = max(1, min(n, int(2.5e5 // (k * (8 if model.geometry == "axisym" else 1)))))
    nb = _chunks(n, rows)
    pad = nb * rows - n
    tidx = jnp.pad(jnp.arange(n), (0, pad)).reshape(nb, rows)
    srcb = jnp.pad(src, ((0, pad), (0, 0))).reshape(nb, rows, k)
    valb = jnp.pad(valid, ((0, pad), (0, 0))).reshape(nb, rows, k)

    cols = [xs[:, a] for a in range(d)] + [hs, qs]

    def body(args):
        ti, sj, ok = args
        ga = [c[:, None] for c in _gather(cols[:d + 1], ti)]
        gb = _gather(cols, sj)
        w = jnp.where(ok, gb[d + 1], 0.0)
        comps = _pair_terms(model, ga[:d], gb[:d], ga[d], gb[d], w, support)
        return jnp.stack([jnp.sum(c, axis=1) for c in comps], axis=-1)

    body = jax.checkpoint(body)
    out = jax.lax.map(body, (tidx, srcb, valb)).reshape(nb * rows, d)[:n]
    return jnp.zeros_like(out).at[order].set(out), overflow


def _gather(cols, idx):
    """cols[c][idx] for each column, each computed once (see axisym._materialize: XLA:CPU
    otherwise re-runs a gather inside every consumer fusion, 3.5x slower measured)."""
    out = [c[idx] for c in cols]
    one = 1.0 + 0.0 * out[0]
    return [v / one for v in out]


def _pair_terms(model, xa, xb, ha, hb, qb, support):
    """C Q_b [F_K - F_cap] at a from b: tuple of d component arrays."""
    L = 0.5 * (ha + hb)
    Lc = jax.lax.stop_gradient(support * L)
    tgt, src = tuple(xa), tuple(xb)
    if model.geometry == "axisym":
        return tuple(c * qb for c in _correction(model, tgt, src, L, Lc))
    dx = [t - u for t, u in zip(tgt, src)]
    r2 = dx[0] * dx[0]
    for c in dx[1:]:
        r2 = r2 + c * c
    g = point_field_factor(model, r2, L) - point_field_factor(PairModel(model.geometry, "capped"), r2, Lc)
    gq = g * qb
    return tuple(gq * c for c in dx)


def _near_pairs(model, x, q, h, idx, support, sorted_rows: bool = False):
    """Near correction (N, d) over a (2, P) pair list (padding N; row 0 the target), plus the
    own ring in axisym. sorted_rows: row 0 is non-decreasing (a faster segment sum)."""
    n, d = x.shape
    cols = [x[:, c] for c in range(d)] + [h, q]
    ti, sj = idx[0], idx[1]
    ok = (ti < n) & (sj < n)
    ti, sj = jnp.where(ok, ti, n), jnp.where(ok, sj, 0)
    p = ti.shape[0]
    per = int(2**15 // (8 if model.geometry == "axisym" else 1))

    def chunk(a, b):
        ga = _gather(cols[:d + 1], jnp.minimum(a, n - 1))
        gb = _gather(cols, b)
        qb = jnp.where(a < n, gb[d + 1], 0.0)
        terms = _pair_terms(model, ga[:d], gb[:d], ga[d], gb[d], qb, support)
        return [jax.ops.segment_sum(t, a, num_segments=n + 1, indices_are_sorted=sorted_rows)[:n]
                for t in terms]

    if p <= per:
        out = jnp.stack(chunk(ti, sj), axis=1)
    else:  # chunks of pairs, each rematerialised in reverse mode, summed in a scan
        nb = _chunks(p, per)
        per = _chunks(p, nb)
        pad = nb * per - p
        tib = jnp.pad(ti, (0, pad), constant_values=n).reshape(nb, per)
        sjb = jnp.pad(sj, (0, pad)).reshape(nb, per)
        step = jax.checkpoint(lambda acc, ab: (acc + jnp.stack(chunk(*ab), axis=1), None))
        out = jax.lax.scan(step, jnp.zeros((n, d), x.dtype), (tib, sjb))[0]
    if model.geometry == "axisym":  # the own ring (no self pairs in the list)
        xs = [x[:, c] for c in range(d)]
        out = out + jnp.stack(_pair_terms(model, xs, xs, h, h, q, support), axis=1)
    return out


def _host_pairs(x, radius, capacity):
    from scipy.spatial import cKDTree

    x = np.asarray(x, np.float64)
    n = x.shape[0]
    p = cKDTree(x).query_pairs(float(radius), output_type="ndarray")
    k = np.concatenate([p[:, 0], p[:, 1]])
    j = np.concatenate([p[:, 1], p[:, 0]])
    order = np.argsort(k.astype(np.uint16) if n <= 65536 else k, kind="stable")  # radix sort
    idx = np.full((2, capacity), n, np.int32)
    m = min(k.size, capacity)
    idx[0, :m] = k[order][:m]
    idx[1, :m] = j[order][:m]
    return idx, np.int32(k.size)


def kdtree_pairs(x, radius, capacity: int):
    """((2, capacity) int32 pairs closer than ``radius`` (both orders, sorted by row 0, padding
    N), count () int32) by scipy's cKDTree on the host (jax.pure_callback; jit / vmap safe)."""
    out = (jax.ShapeDtypeStruct((2, capacity), jnp.int32), jax.ShapeDtypeStruct((), jnp.int32))
    fn = lambda xx, rr: _host_pairs(xx, rr, capacity)  # noqa: E731
    return jax.pure_callback(fn, out, jax.lax.stop_gradient(x), jax.lax.stop_gradient(radius),
                             vmap_method="sequential")


def pair_capacity(positions, h, kernel: str) -> Optional[int]:
    """Pair slots for :func:`kdtree_pairs` of concrete ``positions`` (the count, rounded up on
    a 2^(1/4) ladder so that shapes are reused, at least 64); None if traced."""
    from .._checks import concrete

    x, hv = concrete(positions), concrete(h)
    if x is None or hv is None:
        return None
    radius = float(np.max(cap_lengths(kernel, hv)))
    _, m = _host_pairs(x, radius, 0)
    return int(math.ceil(2.0 ** (math.ceil(4.0 * math.log2(max(int(m), 64)) - 1e-9) / 4.0)))


def default_pair_capacity(n: int, d: int) -> int:
    """Pair slots when the positions are traced: 128 per particle (3d), 64 (2d / axisym)."""
    return int(max(64, min(n * (n - 1), n * (128 if d == 3 else 64))))


def _list_overflow(nbrs, h, support):
    """The list's own overflow flag, or a particle whose support radius exceeds its coverage."""
    flag = jnp.asarray(False)
    over = getattr(nbrs, "did_buffer_overflow", None)
    if over is not None:
        flag = flag | over
    cover = getattr(nbrs, "radius", None)
    if cover is None:
        cover = getattr(nbrs, "cutoff")
    cover = jnp.asarray(cover, h.dtype)
    # R_k = 0: a particle the list leaves out (dead); it gets the far part only
    ok = (jax.lax.stop_gradient(support * h) <= cover) | (cover <= 0)
    return flag | ~jnp.all(ok)


def _all_pairs(model, x, q, h, scalar_h: bool):
    from .blocked import direct_sum

    if scalar_h:
        return direct_sum(model, x, x, q, h[0])
    return direct_sum(model, x, x, q, source_h=h, target_h=h)


def _split(model, x, q, hv, nbrs, *, scalar_h: bool, capacity: int, host: bool, fallback: bool):
    n, d = x.shape
    support = float(get_kernel(model.kernel).support)
    cap = PairModel(model.geometry, "capped")
    lc = jax.lax.stop_gradient(support * hv)
    far = _all_pairs(cap, x, q, lc, scalar_h)
    qc = q * coulomb_constant(model.geometry)
    if nbrs is not None:
        near = _near_pairs(model, x, qc, hv, getattr(nbrs, "idx", nbrs), support)
        overflow = _list_overflow(nbrs, hv, support)
    elif host:
        idx, count = kdtree_pairs(x, support * jnp.max(hv), capacity)
        near = _near_pairs(model, x, qc, hv, idx, support, sorted_rows=True)
        overflow = count > capacity
    else:
        near, overflow = _near_candidates(model, x, qc, hv, capacity, support)
    E = far + near
    if fallback:
        E = jax.lax.cond(overflow, lambda: _all_pairs(model, x, q, hv, scalar_h), lambda: E)
    return E, overflow


_split_jit = jax.jit(_split, static_argnames=("model", "scalar_h", "capacity", "host", "fallback"))


def kernel_field(model: PairModel, positions, charges, h, *, neighbors: Any = None,
                 capacity: Optional[int] = None, fallback: bool = True):
    """(E (N, d) V/m, overflow () bool): the kernel-softened field at the particles (own ring
    included in axisym) as the capped all-pairs sum plus the near correction.

    model: form "kernel"; charges (N,) C (dead particles already 0); h scalar or (N,) m.
    neighbors: a NeighborList covering support x h (see module docstring), or None: a list is
    built here, on CPU exact pairs from a host k-d tree (``capacity`` pair slots), elsewhere
    cell candidates (``capacity`` slots per particle); capacity None: from the counts when the
    positions are concrete, else :func:`default_pair_capacity` / :func:`default_capacity`.
    fallback: on overflow return the all-pairs kernel sum instead (jax.lax.cond; under vmap both
    branches run); else the split sum and the flag only.
    """
    x = jnp.asarray(positions)
    dtype = jnp.result_type(x, float)
    x = x.astype(dtype)
    n, d = x.shape
    hv = jnp.broadcast_to(jnp.asarray(h, dtype), (n,))
    q = jnp.asarray(charges, dtype)
    host = neighbors is None and jax.default_backend() == "cpu"
    k = 0
    if neighbors is None:
        if host:
            k = capacity or pair_capacity(x, hv, model.kernel) or default_pair_capacity(n, d)
        else:
            k = capacity or near_capacity(x, hv, model.kernel) or default_capacity(n, d)
            k = min(int(k), n)
    return _split_jit(model, x, q, hv, neighbors, scalar_h=jnp.ndim(h) == 0, capacity=int(k),
                      host=host, fallback=bool(fallback))


def listed_kernel_field(positions, charges, *, geometry: str, kernel: str, h, neighbors,
                        mask=None, softening=0.0):
    """The SPH-kernel field at the particles over a neighbour list, without the all-pairs
    fallback: for a caller that checks the list's overflow itself (the step: jaxspark.run
    recomputes a chunk whose list overflowed). Arguments as ``electric_field`` (direct)."""
    from ._inputs import check_common, masked
    from .pair import resolve_pair_model

    check_common(positions, charges, geometry, softening, kernel, h, mask, "direct", 0.5)
    model = resolve_pair_model(geometry, softening, kernel)
    if model.form != "kernel":
        raise ValueError(f"kernel: {kernel!r} is not an SPH kernel (the near split needs one)")
    return kernel_field(model, positions, masked(charges, mask), h, neighbors=neighbors,
                        fallback=False)[0]
