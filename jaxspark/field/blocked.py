"""The blocked all-pairs sum behind the direct field and potential (one engine, used by
``jaxspark.field.direct`` and the near/far split of ``jaxspark.field.near``).

    E_i = C sum_j Q_j pair_field(x_i, x_j),   phi_i = C sum_j Q_j pair_potential(x_i, x_j)

(C and the pair functions: jaxspark.field.pair). Layout: structure of arrays, one (B, N) plane
per coordinate, targets in row blocks of B, row sums; memory O(B N) forward, and O(B N) in
reverse mode too because each block is wrapped in ``jax.checkpoint``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp

from .._checks import concrete
from .pair import PairModel, coulomb_constant, pair_field, pair_length, pair_potential
from .pair import point_field_factor

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = ["direct_sum", "default_block"]


def default_block(n_sources: int, n_targets: int, itemsize: int = 4) -> int:
    """Row-block size B so that one (B, N) plane stays ~1.2 MB (cache-resident): XLA:CPU
    materialises several such planes per block (coordinate differences, pair factor; ~25 for
    rings) before its row reductions, so large blocks become memory-bound (the block sweep of
    scripts/bench_field.py, docs/benchmarks/field_direct.json). 8 <= B <= 256."""
    b = int(3.0e5 * 4 / itemsize) // max(int(n_sources), 1)
    return int(max(1, min(max(b, 8), 256, n_targets)))


# ------------------------------------------------------------------------------------------------
# the jitted core
# ------------------------------------------------------------------------------------------------
def _block_sum(model, kind, exclude_self, tgt, hti, ii, src, q, hs, length, ncols):
    d = tgt.shape[0]
    tc = tuple(tgt[c][:, None] for c in range(d))
    sc = tuple(src[c][None, :] for c in range(d))
    if hs is None:
        L = length
    elif hti is None:  # field_at with per-source h: the source's own length
        L = hs[None, :]
    else:
        L = pair_length(hti[:, None], hs[None, :])
    qq = q[None, :]
    if kind == "field":
        if model.geometry == "axisym":
            comps = pair_field(model, tc, sc, L)
            return jnp.stack([jnp.sum(c * qq, axis=1) for c in comps], axis=0)
        dx = tuple(t - s for t, s in zip(tc, sc))
        r2 = dx[0] * dx[0]
        for c in dx[1:]:
            r2 = r2 + c * c
        gq = point_field_factor(model, r2, L) * qq  # the charge folded in once per pair
        return jnp.stack([jnp.sum(gq * c, axis=1) for c in dx], axis=0)
    p = pair_potential(model, tc, sc, L)
    if exclude_self:
        p = jnp.where(ii[:, None] == jnp.arange(ncols)[None, :], 0.0, p)
    return jnp.sum(p * qq, axis=1)[None, :]


def _direct_core(tgt, src, q, length, hs, ht, *, model, kind, exclude_self, block, checkpoint):
    """tgt (d, M), src (d, N), q (N,) premultiplied by C; returns (k, M) (k = d or 1)."""
    d, m = tgt.shape
    n = src.shape[1]
    nb = -(-m // block)
    pad = nb * block - m
    tgt_p = jnp.pad(tgt, ((0, 0), (0, pad)))
    tb = tgt_p.reshape(d, nb, block).transpose(1, 0, 2)
    idx = jnp.arange(nb * block).reshape(nb, block)
    htb = None if ht is None else jnp.pad(ht, (0, pad), constant_values=1.0).reshape(nb, block)

    def body(args):
        t, hti, ii = args
        return _block_sum(model, kind, exclude_self, t, hti, ii, src, q, hs, length, n)

    if checkpoint and nb > 1:
        # one block (M N <= ~1.5e5 pairs in float64: a few cache-sized planes) needs no
        # rematerialisation; skipping it saves a third pass in reverse mode (the rollout's own
        # per-step checkpoint already bounds memory over time)
        body = jax.checkpoint(body)
    if nb == 1:
        out = body((tb[0], None if htb is None else htb[0], idx[0]))[None]
    else:
        out = jax.lax.map(body, (tb, htb, idx))
    # out (nb, k, B) -> (k, M)
    k = out.shape[1]
    return out.transpose(1, 0, 2).reshape(k, nb * block)[:, :m]


_direct_core_jit = jax.jit(
    _direct_core, static_argnames=("model", "kind", "exclude_self", "block", "checkpoint")
)


def direct_sum(
    model: PairModel,
    targets: Float[ArrayLike, "m d"],
    sources: Float[ArrayLike, "n d"],
    charges: Float[ArrayLike, " n"],
    length: Float[ArrayLike, ""] = 0.0,
    *,
    kind: str = "field",
    source_h: Optional[Float[ArrayLike, " n"]] = None,
    target_h: Optional[Float[ArrayLike, " m"]] = None,
    exclude_self: bool = False,
    block: Optional[int] = None,
    checkpoint: bool = True,
) -> Float[Array, "m d"] | Float[Array, " m"]:
    """Blocked all-pairs sum (no validation; used by the public functions and by the tree).

    targets (M, d), sources (N, d), charges (N,) [C or C/m] (computed in the positions' float
    dtype: float32 positions give a float32 sum); ``length`` the scalar softening
    length (alpha or h), or ``source_h`` (N,) per-source h (then the pair length is h_j, or
    (h_i + h_j)/2 when ``target_h`` (M,) is given too). kind "field" -> (M, d) V/m,
    "potential" -> (M,) V. exclude_self drops pairs with equal target/source index.
    """
    targets = jnp.asarray(targets)
    sources = jnp.asarray(sources)
    dtype = jnp.result_type(targets, sources, float)  # the positions set the precision
    c = coulomb_constant(model.geometry)
    q = jnp.asarray(charges, dtype) * c
    m, n = targets.shape[0], sources.shape[0]
    b = default_block(n, m, jnp.dtype(dtype).itemsize) if block is None else int(block)
    length = jnp.asarray(length, dtype)
    hs = None if source_h is None else jnp.asarray(source_h, dtype)
    ht = None if (target_h is None or hs is None) else jnp.asarray(target_h, dtype)
    out = _direct_core_jit(
        targets.astype(dtype).T,
        sources.astype(dtype).T,
        q,
        length,
        hs,
        ht,
        model=model,
        kind=kind,
        exclude_self=bool(exclude_self),
        block=b,
        checkpoint=bool(checkpoint),
    )
    return out.T if kind == "field" else out[0]
