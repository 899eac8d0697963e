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
from .blocked import default_block, direct_sum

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

    if model.form == "kernel" and neighbors is not None:
        # capped all-pairs sum + near correction over the given list (jaxspark.field.near)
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
