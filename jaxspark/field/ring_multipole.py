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
The derivatives of F up to order p are the Taylor coefficients of F(r + u_r, a + u_a,
dz + u_z) from truncated polynomial arithmetic in u (``ring_taylor``): S^2 and 4 a r are
quadratics, 1/S^2, 1/S and K(m) univariate series composed with them, K's Taylor coefficients
from its AGM value and the hypergeometric ODE (series of K below m = 0.2); a few gathered
products, no nested autodiff.
The error per interaction is O(((r_A + r_B)/|t_A - s_B|)^p) (tests/test_tree.py).
"""

from __future__ import annotations

import math
from functools import lru_cache, partial

import jax
import jax.numpy as jnp

from . import axisym
from .multipole import Expansion

__all__ = ["ring_green", "ring_m2l", "ring_table", "ring_taylor"]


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


# Below m0 = _M_SERIES the ODE recurrence for the Taylor coefficients of K divides by
# m0 (1 - m0) after a cancellation (relative error ~ eps / m0^n at order n); there the
# coefficients are summed from K's power series instead: 36 terms reach
# binom(36, 4) 0.2^32 ~ 2e-18 at order 4.
_M_SERIES = 0.2
_N_SERIES = 36
_K_SERIES = [(math.comb(2 * j, j) / 4.0**j) ** 2 for j in range(_N_SERIES)]  # K = pi/2 sum_j c_j m^j


def _compositions(k: int, n: int):
    """Exponent tuples of n variables with total degree k (lexicographic, descending)."""
    if n == 1:
        return [(k,)]
    return [(i,) + rest for i in range(k, -1, -1) for rest in _compositions(k - i, n - 1)]


def _grouped(keys, n_out: int, pad):
    """Static (n_out, width) table of the entries of each output row (padded with ``pad``)."""
    groups = [[] for _ in range(n_out)]
    for out, entry in keys:
        groups[out].append(entry)
    width = max(1, max(len(g) for g in groups))
    return [g + [pad] * (width - len(g)) for g in groups]


class _Taylor:
    """Static tables of truncated Taylor polynomials in u = (u_r, u_a, u_z), degree <= p.

    A polynomial is an array (n, P) of coefficients of u^gamma (``mono``, by degree; row 0 the
    constant). ``mul`` is the Cauchy product truncated at degree p: c_gamma = sum over
    alpha + beta = gamma of a_alpha b_beta, gathered from a padded (n, width) index table.
    """

    def __init__(self, p: int):
        import numpy as np

        self.p = p
        self.mono = [g for k in range(p + 1) for g in _compositions(k, 3)]
        self.n = len(self.mono)
        idx = {g: i for i, g in enumerate(self.mono)}
        pairs = [(idx[g], (idx[a], idx[tuple(x - y for x, y in zip(g, a))]))
                 for g in self.mono for a in self.mono if all(x <= y for x, y in zip(a, g))]
        table = np.asarray(_grouped(pairs, self.n, (self.n, self.n)), np.int32)  # (n, w, 2)
        self.left, self.right = table[..., 0], table[..., 1]
        self.index = idx
        self.factorial = np.asarray([math.prod(math.factorial(x) for x in g) for g in self.mono])

    def mul(self, a, b):
        z = jnp.zeros_like(a[:1])
        return jnp.sum(jnp.concatenate([a, z])[self.left] * jnp.concatenate([b, z])[self.right], axis=1)

    def powers(self, delta):
        """[delta^1, ..., delta^p] of a polynomial without constant term."""
        out = [delta]
        for _ in range(self.p - 1):
            out.append(self.mul(out[-1], delta))
        return out

    def compose(self, coef, pw):
        """sum_k coef[k] delta^k (coef: p + 1 arrays (P,), pw = powers(delta))."""
        out = sum(c[None] * x for c, x in zip(coef[1:], pw))
        return out.at[0].add(coef[0])

    def poly(self, terms: dict, like):
        """The polynomial with the given {exponent tuple: coefficient (P,)} entries (those of
        degree > p dropped)."""
        rows = [jnp.zeros_like(like)] * self.n
        for g, c in terms.items():
            if sum(g) > self.p:
                continue
            rows[self.index[g]] = rows[self.index[g]] + c
        return jnp.stack(rows)


@lru_cache(maxsize=None)
def _taylor(p: int) -> _Taylor:
    return _Taylor(p)


def _k_taylor(m0, kc, p: int, n_iter: int):
    """Taylor coefficients c_n = K^(n)(m0) / n!, n = 0..p, of the complete elliptic integral.

    c_0 = K, c_1 = (K - G) / (2 k'^2) (AGM values, G = (K - E)/m), then the hypergeometric ODE
    m (1 - m) K'' + (1 - 2 m) K' - K / 4 = 0 gives
    c_{n+2} = ((n + 1/2)^2 c_n - (1 - 2 m0) (n + 1)^2 c_{n+1}) / (m0 k'^2 (n + 1) (n + 2));
    below m0 = _M_SERIES: c_n = pi/2 sum_{j >= n} binom(j, n) c_j^K m0^(j - n) instead.
    """
    k, g = _kg(m0, kc, n_iter)
    kc2 = kc * kc
    big = m0 > _M_SERIES
    ms = jnp.where(big, m0, 0.5)
    kcs = jnp.where(big, kc2, 0.5)
    c = [k, (k - g) / (2.0 * kc2)]
    A, B = ms * kcs, kcs - ms
    for n in range(p - 1):
        c.append(((n + 0.5) ** 2 * c[n] - B * (n + 1) ** 2 * c[n + 1]) / (A * ((n + 1) * (n + 2))))
    mm = jnp.where(big, 0.0, m0)
    out = [k]
    for n in range(1, p + 1):
        s = jnp.zeros_like(mm)
        for j in reversed(range(n, _N_SERIES)):
            s = s * mm + (0.5 * math.pi) * math.comb(j, n) * _K_SERIES[j]
        out.append(jnp.where(big, c[n], s))
    return out[: p + 1]


def ring_taylor(p: int, r, a, dz, lift2=0.0, n_iter: int | None = None):
    """Taylor coefficients of F(r + u_r, a + u_a, dz + u_z) (see module), degree <= p, as an
    array (n, ...) over ``_taylor(p).mono``; d^gamma F = gamma! x coefficient.

    Truncated polynomial arithmetic: S^2 and 4 a r are exact quadratics in u, 1 / S^2 and
    1 / S are the binomial series of delta = S^2 - S0^2, m = 4 a r / S^2 and K(m) the series of
    ``_k_taylor`` in m - m0 (each composition sums p powers; 2 (p - 1) + 2 truncated products).
    """
    tay = _taylor(p)
    r, a, dz = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (r, a, dz)))
    shape = r.shape
    r, a, dz = r.reshape(-1), a.reshape(-1), dz.reshape(-1)
    lift2 = jnp.broadcast_to(jnp.asarray(lift2, r.dtype), shape).reshape(-1)
    x0 = r + a
    s0 = x0 * x0 + dz * dz + lift2
    d0 = (r - a) ** 2 + dz * dz + lift2
    one = jnp.ones_like(r)
    delta = tay.poly({(1, 0, 0): 2.0 * x0, (0, 1, 0): 2.0 * x0, (0, 0, 1): 2.0 * dz,
                      (2, 0, 0): one, (0, 2, 0): one, (1, 1, 0): 2.0 * one, (0, 0, 2): one}, r)
    num = tay.poly({(0, 0, 0): 4.0 * a * r, (1, 0, 0): 4.0 * a, (0, 1, 0): 4.0 * r, (1, 1, 0): 4.0 * one}, r)
    pw = tay.powers(delta)
    inv = 1.0 / s0
    inv_s = jnp.sqrt(inv)
    c_inv = [inv ** (k + 1) * (-1.0) ** k for k in range(p + 1)]
    c_isq = [inv_s * inv**k * math.prod(-0.5 - i for i in range(k)) / math.factorial(k) for k in range(p + 1)]
    m = tay.mul(num, tay.compose(c_inv, pw))
    m0 = m[0]
    mu = m.at[0].set(0.0)
    kc = jnp.sqrt(d0 * inv)
    n = axisym.agm_iterations(jnp.result_type(s0)) if n_iter is None else n_iter
    kpoly = tay.compose(_k_taylor(m0, kc, p, n), tay.powers(mu))
    out = (2.0 / math.pi) * tay.mul(kpoly, tay.compose(c_isq, pw))
    return out.reshape((tay.n,) + shape)


@lru_cache(maxsize=None)
def ring_table(ex: Expansion):
    """Static M2L tables: per local row, padded (n_l, width) index arrays of the Taylor
    coefficient of F (``ring_taylor``, both directions) and of the moment, and the coefficients
    (zero in the padding). Term (beta, alpha): (-1)^(|alpha| + alpha_z) gamma! / (alpha! beta!)
    x T_gamma, gamma = (beta_r, alpha_a, beta_z + alpha_z); the swapped direction reads
    gamma_sw = (alpha_a, beta_r, beta_z + alpha_z) with (-1)^(beta_z + alpha_z) more
    (F(a, r, -dz) = F(r, a, dz))."""
    import numpy as np

    p = ex.p
    tay = _taylor(p)
    terms = []
    for bi, b in enumerate(ex.mi_l):
        for ai, al in enumerate(ex.mi_m):
            if sum(al) + sum(b) > p:
                continue
            g = (b[0], al[0], b[1] + al[1])
            g_sw = (al[0], b[0], b[1] + al[1])
            fact = math.prod(math.factorial(x) for x in al) * math.prod(math.factorial(x) for x in b)
            coef = (-1.0) ** (sum(al) + al[1]) * math.prod(math.factorial(x) for x in g) / fact
            coef_sw = coef * (-1.0) ** (b[1] + al[1])
            terms.append((bi, (tay.index[g], tay.index[g_sw], ai, coef, coef_sw)))
    table = _grouped(terms, ex.n_l, (0, 0, 0, 0.0, 0.0))
    cols = list(zip(*[list(zip(*row)) for row in table]))  # 5 x (n_l, width)
    gi, gi_sw, ai = (np.asarray(c, np.int32) for c in cols[:3])
    coef, coef_sw = (np.asarray(c, np.float64) for c in cols[3:])
    return gi, gi_sw, ai, coef, coef_sw


def ring_m2l(ex: Expansion, tA, sB, M, form: str = "coulomb", length=0.0, reverse_moments=None):
    """Local coefficients (n_l, P) about target centres tA (2, P) of source cells at sB (2, P)
    with moments M (n_m, P) (structure of arrays). ``form``: "coulomb" (bare ring) or "plummer"
    (lifted by ``length``^2). With ``reverse_moments`` (n_m, P), also the locals about sB of the
    cells at tA with those moments (the other direction of a symmetric pair), from the same
    derivatives. Units 1/(4 pi eps0), the tree's internal lengths."""
    gi, gi_sw, ai, coef, coef_sw = ring_table(ex)
    dtype = jnp.result_type(tA, sB, M)
    lift2 = 0.0 if form == "coulomb" else jnp.broadcast_to(jnp.asarray(length, dtype) ** 2, tA.shape[1:])
    T = ring_taylor(ex.p, tA[0], sB[0], tA[1] - sB[1], lift2)  # (n, P)
    local = jnp.sum(jnp.asarray(coef, dtype)[..., None] * T[gi] * M[ai], axis=1)
    if reverse_moments is None:
        return local
    back = jnp.sum(jnp.asarray(coef_sw, dtype)[..., None] * T[gi_sw] * reverse_moments[ai], axis=1)
    return local, back
