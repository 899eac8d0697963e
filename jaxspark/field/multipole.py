"""Cartesian multipole and local (Taylor) expansions of order p about geometric cell centres.

Source cell B (centre c_B, charges q_j at c_B + u_j): moments M_alpha = sum_j q_j (-u_j)^alpha,
|alpha| <= p - 1. Target cell A (x = c_A + v): phi(v) = sum_beta L_beta v^beta, truncated at
|alpha| + |beta| <= p. For a translation-invariant G(R), R = c_A - c_B, a_gamma = d^gamma G / gamma!:

    M2L  L_beta = sum_alpha C(alpha + beta, alpha) a_(alpha+beta) M_alpha
    M2M  M'_alpha = sum_(beta <= alpha) C(alpha, beta) (-delta)^(alpha - beta) M_beta
    L2L  L'_beta = sum_(gamma >= beta) C(gamma, beta) delta^(gamma - beta) L_gamma
    L2P  E_i(v) = -sum_beta beta_i L_beta v^(beta - e_i)

For radial G(r) = g(r^2/2) the a_gamma follow from g^(n) (``green_derivatives``: Coulomb,
Plummer, the paper's alpha form). The ring M2L (not translation invariant) is in
``ring_multipole``. Layout: the multi-index is the leading axis and every operator is unrolled
over its static table. Error per interaction O(((r_A + r_B) / |R|)^p) relative.

Notation and the radial Taylor coefficients: docs/internals/field.multipole.md.
"""

from __future__ import annotations

import itertools
import math
from functools import lru_cache

import jax
import jax.numpy as jnp

__all__ = [
    "multi_indices",
    "Expansion",
    "expansion",
    "monomials",
    "leaf_moments",
    "shift_moments",
    "green_derivatives",
    "taylor_coefficients",
    "m2l_radial",
    "m2l_radial_pair",
    "shift_locals",
    "evaluate_locals",
    "tree_moments",
    "locals_to_leaves",
]


@lru_cache(maxsize=None)
def multi_indices(d: int, p: int) -> tuple:
    """All multi-indices of degree <= p in d dimensions, ordered by degree then reverse-lex."""
    out = []
    for deg in range(p + 1):
        for c in itertools.product(range(deg, -1, -1), repeat=d):
            if sum(c) == deg:
                out.append(tuple(c))
    return tuple(out)


def _fact(a) -> int:
    return math.prod(math.factorial(x) for x in a)


def _binom(g, a) -> int:
    return math.prod(math.comb(x, y) for x, y in zip(g, a))


def _sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def _add(a, b):
    return tuple(x + y for x, y in zip(a, b))


def _leq(a, b) -> bool:
    return all(x <= y for x, y in zip(a, b))


def _unit(d, ax):
    return tuple(int(i == ax) for i in range(d))


class Expansion:
    """Static tables of an order-p expansion in d dimensions (hashable, cached).

    mi_m: multipole indices (|alpha| <= p - 1); mi_l: local / Taylor indices (|beta| <= p).
    Tables are tuples of (output row, input rows..., coefficient) terms.
    """

    def __init__(self, d: int, p: int):
        if p < 1:
            raise ValueError(f"order: expected an integer >= 1, got {p!r}")
        self.d, self.p = d, p
        self.mi_l = multi_indices(d, p)
        self.mi_m = multi_indices(d, p - 1)
        il = {k: i for i, k in enumerate(self.mi_l)}
        im = {k: i for i, k in enumerate(self.mi_m)}
        # monomial recursion: row k = row parent * x_axis
        self.mono_rec = tuple(
            (il[_sub(k, _unit(d, ax))], ax)
            for k in self.mi_l[1:]
            for ax in [next(i for i, x in enumerate(k) if x > 0)]
        )
        taylor = []
        for g in self.mi_l:
            for nu in itertools.product(*(range(x // 2 + 1) for x in g)):
                mu = _sub(g, tuple(2 * x for x in nu))
                c = 1.0 / (2.0 ** sum(nu) * _fact(nu) * _fact(mu))
                taylor.append((il[g], sum(g) - sum(nu), il[mu], c))
        self.taylor = tuple(taylor)
        self.m2l = tuple(
            (il[b], il[_add(a, b)], im[a], float(_binom(_add(a, b), a)), sum(a) + sum(b))
            for b in self.mi_l
            for a in self.mi_m
            if sum(a) + sum(b) <= p
        )
        self.m2m = tuple(
            (im[a], im[b], il[_sub(a, b)], float(_binom(a, b)))
            for a in self.mi_m
            for b in self.mi_m
            if _leq(b, a)
        )
        self.l2l = tuple(
            (il[b], il[g], il[_sub(g, b)], float(_binom(g, b)))
            for b in self.mi_l
            for g in self.mi_l
            if _leq(b, g)
        )
        self.l2p = tuple(
            (ax, il[b], il[_sub(b, _unit(d, ax))], float(b[ax]))
            for b in self.mi_l
            for ax in range(d)
            if b[ax] > 0
        )

    @property
    def n_l(self) -> int:
        return len(self.mi_l)

    @property
    def n_m(self) -> int:
        return len(self.mi_m)

    def __hash__(self):
        return hash((self.d, self.p))

    def __eq__(self, other):
        return isinstance(other, Expansion) and (self.d, self.p) == (other.d, other.p)


@lru_cache(maxsize=None)
def expansion(d: int, p: int) -> Expansion:
    """The cached static tables for dimension d and order p."""
    return Expansion(d, p)


def _acc(rows, i, t):
    rows[i] = t if rows[i] is None else rows[i] + t


def monomials(ex: Expansion, x, upto=None):
    """Rows x^k, |k| <= p (or the first ``upto``), of x (d, ...): a list of (...) arrays."""
    n = ex.n_l if upto is None else upto
    rows = [jnp.ones_like(x[0])]
    for parent, ax in ex.mono_rec[: n - 1]:
        rows.append(rows[parent] * x[ax])
    return rows


def leaf_moments(ex: Expansion, x, q, centres):
    """M_alpha of leaves (n_m, G): x (d, G, S), q (G, S), centres (d, G) (no gradient)."""
    mono = monomials(ex, centres[:, :, None] - x, upto=ex.n_m)  # (-u)^alpha
    return jnp.stack([jnp.sum(q * m, axis=-1) for m in mono])


def shift_moments(ex: Expansion, M, delta):
    """M2M of child moments M (n_m, ...) by delta = c_child - c_parent (d, ...)."""
    md = monomials(ex, -delta)
    rows = [None] * ex.n_m
    for a, b, k, c in ex.m2m:
        _acc(rows, a, M[b] if k == 0 else (c * md[k]) * M[b])
    return jnp.stack(rows)


def green_derivatives(kind: str, r2, n_max: int, length=None):
    """[g^(0)(s), .., g^(n_max)(s)] for G(r) = g(s), s = r^2/2 (module docstring).

    kind "coulomb": g = (2 s)^-1/2; "plummer": g = (2 s + e^2)^-1/2 (e = ``length``);
    "alpha": g = arctan(alpha / sqrt(2 s)) / alpha (alpha = ``length`` > 0).
    """
    if kind in ("coulomb", "plummer"):
        w = r2 if kind == "coulomb" else r2 + length * length
        inv = jax.lax.rsqrt(w)
        inv2 = inv * inv
        out = [inv]
        for n in range(1, n_max + 1):  # g^(n) = -(2n - 1) g^(n-1) / w
            out.append(-(2 * n - 1) * out[-1] * inv2)
        return out
    if kind == "alpha":
        a2 = length * length
        r = jnp.sqrt(r2)
        inv_r = 1.0 / r
        inv_w = 1.0 / (r2 + a2)
        # f1 = (2s)^-1/2 = 1/r, f1^(k) = (-1)^k (2k-1)!! r^-(2k+1);
        # f2 = (2s + a^2)^-1, f2^(k) = (-1)^k 2^k k! w^-(k+1);  g' = -f1 f2 (Leibniz)
        f1 = [inv_r]
        f2 = [inv_w]
        for k in range(1, n_max):
            f1.append(-(2 * k - 1) * f1[-1] * inv_r * inv_r)
            f2.append(-2 * k * f2[-1] * inv_w)
        out = [jnp.arctan2(length, r) / length]
        for n in range(1, n_max + 1):
            m = n - 1
            acc = None
            for k in range(m + 1):
                t = math.comb(m, k) * f1[k] * f2[m - k]
                acc = t if acc is None else acc + t
            out.append(-acc)
        return out
    raise ValueError(f"kind: unknown Green's function {kind!r}")


def taylor_coefficients(ex: Expansion, R, gders):
    """Rows a_gamma(R) (list of n_l arrays) from R (d, ...) and the radial derivatives."""
    mono = monomials(ex, R)
    rows = [None] * ex.n_l
    for gi, n, mu, c in ex.taylor:
        _acc(rows, gi, gders[n] * c if mu == 0 else gders[n] * (c * mono[mu]))
    return rows


def m2l_radial(ex: Expansion, a, M, reverse: bool = False):
    """Local coefficients (n_l, ...) from source moments M (n_m, ...) and rows a_gamma(R);
    ``reverse``: the interaction back from the target cell (a_gamma(-R))."""
    rows = [None] * ex.n_l
    for b, g, al, c, deg in ex.m2l:
        cc = -c if (reverse and deg % 2) else c
        _acc(rows, b, (cc * a[g]) * M[al])
    return jnp.stack(rows)


def m2l_radial_pair(ex: Expansion, a, Mb, Ma):
    """Both directions of a symmetric pair in one pass: (locals at A from Mb, locals at B from
    Ma), sharing the products of the Taylor rows a_gamma(R)."""
    ra = [None] * ex.n_l
    rb = [None] * ex.n_l
    for b, g, al, c, deg in ex.m2l:
        cg = c * a[g]
        _acc(ra, b, cg * Mb[al])
        _acc(rb, b, (-cg if deg % 2 else cg) * Ma[al])
    return jnp.stack(ra), jnp.stack(rb)


def shift_locals(ex: Expansion, L, delta):
    """L2L of parent coefficients L (n_l, ...) to children at offsets delta (d, ...)."""
    md = monomials(ex, delta)
    rows = [None] * ex.n_l
    for b, g, k, c in ex.l2l:
        _acc(rows, b, L[g] if k == 0 else (c * md[k]) * L[g])
    return jnp.stack(rows)


def evaluate_locals(ex: Expansion, L, v, potential: bool = False):
    """Field (d, G, S) (or potential (G, S)) at offsets v (d, G, S) from L (n_l, G)."""
    mono = monomials(ex, v)
    if potential:
        out = None
        for k in range(ex.n_l):
            t = L[k][:, None] * mono[k]
            out = t if out is None else out + t
        return out
    comps = [None] * ex.d
    for ax, b, k, c in ex.l2p:
        _acc(comps, ax, (c * L[b][:, None]) * mono[k])
    return -jnp.stack(comps)


def tree_moments(ex: Expansion, x, q, centres):
    """Moments of every node, level-major (L+1, n_m, G): leaves from the particles x (d, G, S),
    q (G, S), then M2M up the tree in one ``lax.scan``; centres (L+1, d, G), no gradient."""
    L = centres.shape[0] - 1
    G = centres.shape[2]
    leaf = leaf_moments(ex, x, q, centres[L])
    if L == 0:
        return leaf[None]

    def body(child, cs):
        c_parent, c_child = cs
        delta = c_child - jnp.repeat(c_parent[:, : G // 2], 2, axis=1)
        par = shift_moments(ex, child, delta)
        par = par.reshape(ex.n_m, G // 2, 2).sum(axis=-1)
        par = jnp.concatenate([par, jnp.zeros_like(par)], axis=1)
        return par, par

    xs = (centres[:-1][::-1], centres[1:][::-1])
    _, outs = jax.lax.scan(body, leaf, xs)
    return jnp.concatenate([outs[::-1], leaf[None]], axis=0)


def locals_to_leaves(ex: Expansion, own, centres):
    """L2L: the local expansion (n_l, G) of every leaf, its own coefficients plus those of all its
    ancestors shifted down (one ``lax.scan``); own (L+1, n_l, G), centres (L+1, d, G)."""
    L = centres.shape[0] - 1
    G = centres.shape[2]
    if L == 0:
        return own[0]

    def body(carry, xs):
        own_l, c_parent, c_child = xs
        parent = jnp.repeat(carry[:, : G // 2], 2, axis=1)
        delta = c_child - jnp.repeat(c_parent[:, : G // 2], 2, axis=1)
        return shift_locals(ex, parent, delta) + own_l, None

    out, _ = jax.lax.scan(body, own[0], (own[1:], centres[:-1], centres[1:]))
    return out
