"""Blocked direct (all-pairs) sums for the field and the potential, and the public entry points.

    E_i = C sum_j Q_j pair_field(x_i, x_j),   phi_i = C sum_j Q_j pair_potential(x_i, x_j)

(C and the pair functions: jaxspark.field.pair). Layout: structure of arrays, one (B, N) plane
per coordinate, targets in row blocks of B, row sums; memory O(B N) forward, and O(B N) in
reverse mode too because each block is wrapped in ``jax.checkpoint`` (its (B, N) residuals are
recomputed in the backward pass instead of stored for all N^2 pairs).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp

from .._checks import concrete
from .pair import PairModel, coulomb_constant, pair_field, pair_length, pair_potential
from .pair import point_field_factor
from .pair import resolve_pair_model
from ._inputs import METHODS, check_common, check_targets, masked, softening_lengths

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = [
    "electric_field",
    "electric_potential",
    "field_at",
    "potential_at",
    "direct_sum",
    "default_block",
    "METHODS",
]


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


def _slab_field(positions, charges, softening, kernel, h, mask):
    """geometry "1d": sheets, exact Gauss (jaxspark.field.slab); any method gives the same sum."""
    from .slab import slab_field

    if kernel == "plummer":
        raise ValueError("kernel: 'plummer' has no sheet form in geometry '1d'; use None or an "
                         "SPH kernel (cubic, quintic, wendland_c2)")
    sv = concrete(softening)
    if kernel is None and (sv is None or float(sv) != 0.0):
        raise ValueError(f"softening: sheets in geometry '1d' are bare or kernel-smeared; got "
                         f"softening={softening!r} (give kernel=... and h instead)")
    return slab_field(positions, charges, kernel=kernel, h=h, mask=mask)


def _resolve_method(method, n, geometry):
    if method != "auto":
        return method
    from . import tree

    return tree.choose_method(n, geometry)


# ------------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------------
def electric_field(
    positions: Float[ArrayLike, "n d"],
    charges: Float[ArrayLike, " n"],
    *,
    geometry: str = "3d",
    softening: Float[ArrayLike, ""] = 0.0,
    kernel: Optional[str] = None,
    h: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " n"]] = None,
    method: str = "direct",
    theta: float = 0.5,
    mask: Optional[Bool[ArrayLike, " n"]] = None,
    neighbors=None,
) -> Float[Array, "n d"]:
    """Electric field at each particle from all the others, E (N, d) [V/m].

    positions (N, 3) m in "3d"; (N, 2) m in "2d" (line charges, ``charges`` in C/m) and in
    "axisym" ((r, z), r >= 0, each particle a ring); charges (N,) C; "1d": (N, 1) m, sheets
    with charges in C/m^2, exact Gauss (jaxspark.field.slab).
    softening: the paper's alpha (kernel None), E_pair = Q r_vec / (4 pi eps0 |r| (r^2 + alpha^2));
    kernel: None | "plummer" (Q r_vec / (4 pi eps0 (r^2 + h^2)^1.5)) | "cubic" | "wendland_c2" |
    "quintic" | "wendland_c4" (charge smeared over the kernel: exactly Coulomb beyond the support)
    with h scalar or (N,) m (pairs use h_ij = (h_i + h_j)/2); ``softening`` must be 0 then.
    2d/axisym forms: see jaxspark.field.pair and jaxspark.field.axisym. In axisym with any
    softening the particle's own (finite) ring field is included; without softening that
    diverging self term is left out. mask (N,) bool: dead particles carry no charge (their own
    field is still computed). method "direct" (blocked all pairs), "tree" (jaxspark.field.tree),
    "auto" (tree.choose_method). Works under jit / vmap / grad.
    SPH kernels with method "direct": the capped bare sum over all pairs plus the kernel
    correction over the near pairs (jaxspark.field.near): ``neighbors`` a
    jaxspark.neighbors.NeighborList whose radius covers support x h (the particles it leaves
    out, e.g. dead ones, get the far part only), or None (a candidate list is built here). An
    overflowed or too short list falls back to the all-pairs kernel sum.
    """
    n = check_common(positions, charges, geometry, softening, kernel, h, mask, method, theta)
    if geometry == "1d":
        return _slab_field(positions, charges, softening, kernel, h, mask)
    method = _resolve_method(method, n, geometry)
    if method == "tree":
        from . import tree

        return tree.tree_electric_field(
            positions, charges, geometry=geometry, softening=softening, kernel=kernel, h=h, theta=theta, mask=mask
        )
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    q = masked(charges, mask)

    def dense():
        return direct_sum(model, positions, positions, q, length,
                          kind="field", source_h=hv, target_h=hv, exclude_self=False)

    if model.form == "kernel":  # capped all-pairs sum + near correction (jaxspark.field.near)
        from .near import kernel_field

        return kernel_field(model, positions, q, h, neighbors=neighbors)[0]
    return dense()


def electric_potential(
    positions: Float[ArrayLike, "n d"],
    charges: Float[ArrayLike, " n"],
    *,
    geometry: str = "3d",
    softening: Float[ArrayLike, ""] = 0.0,
    kernel: Optional[str] = None,
    h: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " n"]] = None,
    method: str = "direct",
    theta: float = 0.5,
    mask: Optional[Bool[ArrayLike, " n"]] = None,
) -> Float[Array, " n"]:
    """Potential at each particle from all the others, phi (N,) [V]; E = -grad phi.

    Same arguments as ``electric_field``. In 3d/2d the particle's own term is left out; in
    axisym with softening the finite potential of its own ring is included (so the self-ring
    field is -grad of it), without softening it is left out. "2d" potentials are referenced to
    1 m: a line charge gives -lam ln(r / 1 m) / (2 pi eps0). The interaction energy is
    U = 1/2 sum_k Q_k phi_k.
    """
    n = check_common(positions, charges, geometry, softening, kernel, h, mask, method, theta)
    method = _resolve_method(method, n, geometry)
    if method == "tree":
        from . import tree

        if not hasattr(tree, "tree_electric_potential"):
            raise ValueError("method: 'tree' has no potential (jaxspark.field.tree.tree_electric_potential missing); use method='direct'")
        return tree.tree_electric_potential(
            positions, charges, geometry=geometry, softening=softening, kernel=kernel, h=h, theta=theta, mask=mask
        )
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    return direct_sum(
        model, positions, positions, masked(charges, mask), length,
        kind="potential", source_h=hv, target_h=hv, exclude_self=geometry != "axisym",
    )


def field_at(
    targets: Float[ArrayLike, "m d"],
    positions: Float[ArrayLike, "n d"],
    charges: Float[ArrayLike, " n"],
    *,
    geometry: str = "3d",
    softening: Float[ArrayLike, ""] = 0.0,
    kernel: Optional[str] = None,
    h: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " n"]] = None,
    mask: Optional[Bool[ArrayLike, " n"]] = None,
    target_h: Optional[Float[ArrayLike, " m"]] = None,
) -> Float[Array, "m d"]:
    """Field at arbitrary target points (M, d) from all particles, (M, d) [V/m]; no self exclusion.

    Per-particle h: the pair uses the source's h_j (the exact field of the smeared charges), or
    (h_i + h_j)/2 with ``target_h`` (M,) given (then it matches ``electric_field`` at the
    particles). With bare Coulomb a target exactly on a source skips that pair.
    """
    check_common(positions, charges, geometry, softening, kernel, h, mask, "direct", 0.5)
    check_targets(targets, positions, geometry, target_h, h)
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    return direct_sum(
        model, targets, positions, masked(charges, mask), length,
        kind="field", source_h=hv, target_h=target_h, exclude_self=False,
    )


def potential_at(
    targets: Float[ArrayLike, "m d"],
    positions: Float[ArrayLike, "n d"],
    charges: Float[ArrayLike, " n"],
    *,
    geometry: str = "3d",
    softening: Float[ArrayLike, ""] = 0.0,
    kernel: Optional[str] = None,
    h: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " n"]] = None,
    mask: Optional[Bool[ArrayLike, " n"]] = None,
    target_h: Optional[Float[ArrayLike, " m"]] = None,
) -> Float[Array, " m"]:
    """Potential at arbitrary target points (M,) [V] from all particles (see ``field_at``)."""
    check_common(positions, charges, geometry, softening, kernel, h, mask, "direct", 0.5)
    check_targets(targets, positions, geometry, target_h, h)
    model = resolve_pair_model(geometry, softening, kernel)
    length, hv = softening_lengths(model, softening, h)
    return direct_sum(
        model, targets, positions, masked(charges, mask), length,
        kind="potential", source_h=hv, target_h=target_h, exclude_self=False,
    )
