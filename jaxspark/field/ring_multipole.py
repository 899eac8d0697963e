"""Ring multipoles for the axisymmetric tree: Taylor expansion of the ring kernel.

A ring (a, z0) of unit charge has, at t = (r, z), the potential (units 1/(4 pi eps0))

    Phi = (2/pi) K(m) / S,   S^2 = (r + a)^2 + dz^2 + e^2,   D^2 = (r - a)^2 + dz^2 + e^2,
    m = 4 a r / S^2 = 1 - D^2 / S^2,   dz = z - z0,

(e = 0: the bare ring; e > 0: the ring lifted by e^2, the far field of the alpha / Plummer
softenings; both as in ``jaxspark.field.axisym``). Phi = F(r, a, dz) depends on z and z0 only
through dz, is symmetric in r <-> a and even in dz. The kernel is not translation invariant in
r, so the expansion is a double Taylor series in the source offset u (about the source cell
centre s_B) and the target offset v (about the target cell centre t_A):

    phi(t_A + v) = sum_beta v^beta L_beta,
    L_beta = sum_alpha (-1)^|alpha| / (alpha! beta!) d_t^beta d_s^alpha Phi(t_A; s_B) M_alpha,
    |alpha| + |beta| <= p,

with the ring moments M_alpha = sum_j q_j (-u_j)^alpha (in (a, z0)) and local coefficients in
(r, z) of ``multipole`` (d = 2): moments, M2M, L2L and L2P are shared with the 3-D code, and
d_t^beta d_s^alpha Phi = (-1)^alpha_z d_r^beta_r d_a^alpha_a d_dz^(beta_z + alpha_z) F.
The derivatives of F up to order p come from nested forward-mode autodiff (``jax.jacfwd``) of
``ring_green``, whose K(m) has a custom JVP with the closed-form dK/dm, dG/dm (the AGM loop
itself is never differentiated). The error per interaction is O(((r_A + r_B)/|t_A - s_B|)^p)
(tests/test_tree.py). Nested jacfwd builds the full 3^k derivative tensors (121 entries at
p = 4 for 35 distinct ones): that sets the ring M2L's cost and its compile time, which grows
steeply with p (docs/benchmarks/tree.json).
"""

from __future__ import annotations

import math
from functools import lru_cache, partial

import jax
import jax.numpy as jnp

from . import axisym
from .multipole import Expansion

__all__ = ["ring_green", "ring_m2l", "ring_table"]


# Below m = _M_SMALL the closed-form dG/dm cancels (relative error ~ eps / m per derivative
# order); there its series (``jaxspark.field.axisym``'s coefficients) is summed instead: 10 terms
# reach 0.03^10 ~ 6e-16. A short series keeps the nested derivatives (order 4-5) compact.
_M_SMALL = 0.03
_N_SMALL = 10


@partial(jax.custom_jvp, nondiff_argnums=(2,))
def _kg(m, kc, n_iter: int):
    """K(m), G(m) = (K - E)/m by the (non-differentiated) AGM of ``jaxspark.field.axisym``."""
    return axisym.agm_kg(m, kc, n_iter)


@_kg.defjvp
def _kg_jvp(n_iter, primals, tangents):
    """dK/dm = (K - G)/(2 k'^2), dG/dm = (K - G (1 + k'^2))/(2 m k'^2) (series for small m);
    the tangent comes from m (k' = sqrt(1 - m) is consistent with it)."""
    m, kc = primals
    dm, _ = tangents
    k, g = _kg(m, kc, n_iter)
    kc2 = kc * kc
    big = m > _M_SMALL
    ms = jnp.where(big, m, 1.0)
    dg_closed = (k - g * (1.0 + kc2)) / (2.0 * ms * kc2)
    mm = jnp.where(big, 0.0, m)
    dg_series = jnp.zeros_like(mm)
    for c in reversed(axisym.DG_SERIES[:_N_SMALL]):
        dg_series = dg_series * mm + c
    return (k, g), ((k - g) / (2.0 * kc2) * dm, jnp.where(big, dg_closed, dg_series) * dm)


def ring_green(r, a, dz, lift2=0.0, n_iter: int | None = None):
    """F(r, a, dz) = (2/pi) K(m) / S of a unit ring, lifted by ``lift2`` = e^2 (see module).

    The far-field Green's function of the tree (same formula as
    ``jaxspark.field.axisym.ring_potential`` with form "coulomb" / "plummer"), with
    m = 4 a r / S^2 and k' = D / S from the geometry. K and G = (K - E)/m come from the AGM with
    a custom JVP (closed-form dK/dm, dG/dm): nested forward mode differentiates a few
    arithmetic expressions in (K, G), never the AGM loop itself (differentiating the loop to
    order 4 ran ~5x slower).
    """
    s2 = (r + a) ** 2 + dz * dz + lift2
    d2 = (r - a) ** 2 + dz * dz + lift2
    kc = jnp.sqrt(d2 / s2)
    m = 4.0 * a * r / s2
    n = axisym.agm_iterations(jnp.result_type(s2)) if n_iter is None else n_iter
    k, _ = _kg(m, kc, n)
    return (2.0 / math.pi) * k / jnp.sqrt(s2)


@lru_cache(maxsize=None)
def ring_table(ex: Expansion):
    """Static M2L terms: (beta row, derivative order k, flat index into the k-th derivative
    tensor of F(r, a, dz), flat index for the swapped direction, alpha row, coefficient,
    coefficient for the swapped direction)."""
    p = ex.p
    terms = []
    for bi, b in enumerate(ex.mi_l):
        for ai, al in enumerate(ex.mi_m):
            k = sum(al) + sum(b)
            if k > p:
                continue
            axes = [0] * b[0] + [1] * al[0] + [2] * (b[1] + al[1])
            swapped = [{0: 1, 1: 0, 2: 2}[x] for x in axes]
            flat = 0
            for x in axes:
                flat = flat * 3 + x
            flat_sw = 0
            for x in swapped:
                flat_sw = flat_sw * 3 + x
            fact = math.prod(math.factorial(x) for x in al) * math.prod(math.factorial(x) for x in b)
            coef = (-1.0) ** (sum(al) + al[1]) / fact
            # swapped direction: F(a, r, -dz) = F(r, a, dz): a dz-derivative of order n flips by (-1)^n
            coef_sw = coef * (-1.0) ** (b[1] + al[1])
            terms.append((bi, k, flat, flat_sw, ai, coef, coef_sw))
    return tuple(terms)


def _derivatives(fn, w, p: int):
    """[F, dF (3,), d2F (3, 3), ..., d^pF] at w (3,), flattened, by nested forward mode."""
    out = [fn(w).reshape(1)]
    g = fn
    for _ in range(p):
        g = jax.jacfwd(g)
        out.append(g(w).reshape(-1))
    return out


def ring_m2l(ex: Expansion, tA, sB, M, form: str = "coulomb", length=0.0, reverse_moments=None):
    """Local coefficients (n_l, P) about target centres tA (2, P) of source cells at sB (2, P)
    with moments M (n_m, P) (structure of arrays). ``form``: "coulomb" (bare ring) or "plummer"
    (lifted by ``length``^2). With ``reverse_moments`` (n_m, P), also the locals about sB of the
    cells at tA with those moments (the other direction of a symmetric pair), from the same
    derivatives. Units 1/(4 pi eps0), the tree's internal lengths."""
    p = ex.p
    table = ring_table(ex)
    lift2 = jnp.zeros(tA.shape[1:], tA.dtype) if form == "coulomb" else jnp.broadcast_to(
        jnp.asarray(length, tA.dtype) ** 2, tA.shape[1:]
    )

    def one(t, s, m, l2, mr):
        ders = _derivatives(lambda w: ring_green(w[0], w[1], w[2], l2), jnp.stack([t[0], s[0], t[1] - s[1]]), p)
        rows = [None] * ex.n_l
        rows_r = [None] * ex.n_l
        for bi, k, flat, flat_sw, ai, c, c_sw in table:
            t1 = c * ders[k][flat] * m[ai]
            rows[bi] = t1 if rows[bi] is None else rows[bi] + t1
            if mr is not None:
                t2 = c_sw * ders[k][flat_sw] * mr[ai]
                rows_r[bi] = t2 if rows_r[bi] is None else rows_r[bi] + t2
        if mr is None:
            return jnp.stack(rows)
        return jnp.stack(rows), jnp.stack(rows_r)

    if reverse_moments is None:
        return jax.vmap(lambda t, s, m, l2: one(t, s, m, l2, None), in_axes=(1, 1, 1, 0), out_axes=1)(tA, sB, M, lift2)
    return jax.vmap(one, in_axes=(1, 1, 1, 0, 1), out_axes=1)(tA, sB, M, lift2, reverse_moments)
