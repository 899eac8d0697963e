"""SPH pair engine: the per-pair geometry of a configuration computed once, and the SPH operators
as small terms over it (density, interpolation, gradient, Laplacian, diffusion, the smoothing
density of the h rule). Conventions, units and formulas are those of :mod:`jaxspark.sph`, whose
public functions are thin validated wrappers over this module.

Contract of :class:`PairGeometry`: it is a pure function of (positions, h, pair indices, alive)
and of the static (geometry, kernel, n_phi); it may be reused for any operator evaluated at the
same four arrays and must be rebuilt when any of them changes (a move, a new neighbour list, a
new h from adapt_h, a particle masked out). Values, volumes, counts and D are operator inputs,
not part of the geometry. ``pair_mask`` (C,) bool restricts a sum to some pairs (e.g.
:func:`same_group`: a per-species sum for every species in one pass); self terms always count
at alive particles.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .geometry import smoothing_dim
from .kernels import Kernel, get_kernel

__all__ = [
    "PairGeometry",
    "pair_geometry",
    "same_group",
    "density_from",
    "count_density_from",
    "count_volume_from",
    "interpolate_from",
    "gradient_from",
    "laplacian_from",
    "diffusion_from",
    "smoothing_density_from",
    "adapt_from",
    "ring_kernel",
]

# breakpoints of the piecewise kernel shapes (in q), for the ring quadrature panels
_BREAKS = {"cubic": (1.0,), "quintic": (1.0, 2.0), "wendland_c2": (), "wendland_c4": ()}
_DET_MIN = 1e-3
# the least-squares Laplacian falls back to Brookshaw where det of its unit-diagonal normal
# matrix is below this (fewer neighbours than unknowns, all neighbours on a line, ...)
_LSQ_DET_MIN = 1e-10


def _safe_sqrt(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _f_over_q(kernel: Kernel, q, dim):
    """f'(q)/q, finite at q -> 0 (0 exactly at q = 0; f'(0) = 0 for every kernel here)."""
    pos = q > 0
    qs = jnp.where(pos, q, 1.0)
    return jnp.where(pos, kernel.df(qs, dim) / qs, 0.0)


# =============================================================================================
# the ring-averaged kernel (axisym)
# =============================================================================================
def _ring_nodes(K: Kernel, r_a, r_b, dz, h, n_phi):
    """Gauss-Legendre nodes of the ring average: (phi, weights, rho), each (..., P, n)."""
    d02 = (r_a - r_b) ** 2 + dz**2
    ab4 = 4.0 * r_a * r_b
    pos = ab4 > 0
    ab4s = jnp.where(pos, ab4, 1.0)

    def phi_at(qb):
        rb2 = (qb * h) ** 2
        s2 = jnp.where(pos, (rb2 - d02) / ab4s, jnp.where(rb2 > d02, 1.0, 0.0))
        u = jnp.clip(s2, 0.0, 1.0)
        inner = (u > 0) & (u < 1)
        us = jnp.where(inner, u, 0.25)
        return jnp.where(inner, 2.0 * jnp.arcsin(jnp.sqrt(us)), jnp.where(u >= 1, jnp.pi, 0.0))

    edges = [jnp.zeros_like(h)] + [phi_at(b) for b in _BREAKS.get(K.name, ())] + [phi_at(K.support)]
    # (..., P + 1): all panels in one vectorised pass. No gradient through the panel edges: the
    # integrand is continuous at the breakpoints and vanishes with its derivative at the
    # support, so the exact integral's derivative has no edge terms, and autodiff then equals
    # the quadrature of the differentiated integrand (d Wbar/d r_a = r_a F0 - r_b F1 exactly).
    edges = lax.stop_gradient(jnp.stack(edges, axis=-1))
    t, w = np.polynomial.legendre.leggauss(int(n_phi))
    t = jnp.asarray(0.5 * (t + 1.0), h.dtype)
    w = jnp.asarray(0.5 * w, h.dtype)
    width = (edges[..., 1:] - edges[..., :-1])[..., None]  # (..., P, 1)
    phi = edges[..., :-1, None] + width * t  # (..., P, n)
    wt = width * w
    rho = _safe_sqrt(d02[..., None, None] + ab4[..., None, None] * jnp.sin(0.5 * phi) ** 2)
    return phi, wt, rho


@functools.partial(jax.jit, static_argnames=("kernel", "n_phi", "derivatives"))
def ring_kernel(r_a: Float[ArrayLike, "..."], r_b: Float[ArrayLike, "..."], dz: Float[ArrayLike, "..."],
                h: Float[ArrayLike, "..."], kernel="cubic", n_phi: int = 6, derivatives: bool = False):
    """Ring-averaged 3-D kernel between a point on ring a and ring b (axisymmetric SPH).

    Wbar = (1/pi) int_0^pi W_3(rho, h) dphi, rho^2 = (r_a - r_b)^2 + dz^2 + 4 r_a r_b sin^2(phi/2)
    [m^-3]; symmetric in a <-> b. With ``derivatives`` also returns the moments of
    F = W_3'(rho)/rho: F0 = <F>, F1 = <F cos phi>, F3 = <F cos^2 phi> [m^-5] and
    F2 = <F rho^2> [m^-3], as (wbar, F0, F1, F2, F3): d Wbar/d r_a = r_a F0 - r_b F1,
    d Wbar/d z_a = dz F0.
    Arguments broadcast; Gauss-Legendre with ``n_phi`` nodes per panel between the kernel's
    breakpoints (see :mod:`jaxspark.sph` for the measured accuracy).
    """
    K = get_kernel(kernel)
    r_a, r_b, dz, h = jnp.broadcast_arrays(*map(jnp.asarray, (r_a, r_b, dz, h)))
    sigma = K._sigma(3)
    phi, wt, rho = _ring_nodes(K, r_a, r_b, dz, h, n_phi)
    q = rho / h[..., None, None]
    red = lambda x: jnp.sum(x, axis=(-2, -1))  # noqa: E731
    s_w = red(wt * K.f(q, 3))
    if derivatives:
        g = wt * _f_over_q(K, q, 3)
        cos = jnp.cos(phi)
        s_f0, s_f1 = red(g), red(g * cos)
        s_f2, s_f3 = red(g * rho**2), red(g * cos**2)
    wbar = sigma / (jnp.pi * h**3) * s_w
    if not derivatives:
        return wbar
    c = sigma / (jnp.pi * h**5)
    return wbar, c * s_f0, c * s_f1, c * s_f2, c * s_f3


# =============================================================================================
# the pair geometry
# =============================================================================================
@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["k", "j", "valid", "seg", "alive", "positions", "h", "dx", "r", "w", "w_gather", "w_self",
                 "grad_w", "f", "m2", "mm"],
    meta_fields=["geometry", "kernel", "n_phi"],
)
@dataclasses.dataclass(frozen=True)
class PairGeometry:
    """Everything per pair that the SPH operators need at one configuration.

    k, j (C,) int32: row / neighbour index (clipped into range); valid (C,): both indices in
    range (padding = N is not); seg (C,): k, or N for invalid pairs (dropped by the sums);
    alive (N,); positions (N, d) m; h (N,) m; dx (C, d) x_k - x_j [m]; r (C,) |dx| [m] ((r, z)-plane distance in
    axisym). Kernel terms (None where not asked for), with the symmetric h_kj = (h_k + h_j)/2
    unless noted: w (C,) W_kj; w_gather (C,) W(r_kj, h_k) (the density's gather form); w_self
    (N,) W_kk(h_k); grad_w (C, d) grad_k W_kj; f (C,) the Brookshaw factor F_kj = W'(r)/r
    [m^-(D+2)]; m2 (C,) <F |Y - x_k|^2>; mm (C, d, d) <grad_k W (x) (Y - x_k)> (the gradient
    correction term); in axisym every kernel term is the ring average over the source ring j
    (points Y), the (r, z) block of the 3-D quantities. Static: geometry, kernel, n_phi.
    """

    k: Int[Array, " C"]
    j: Int[Array, " C"]
    valid: Bool[Array, " C"]
    seg: Int[Array, " C"]
    alive: Bool[Array, " N"]
    positions: Float[Array, "N d"]
    h: Float[Array, " N"]
    dx: Float[Array, "C d"]
    r: Float[Array, " C"]
    w: Optional[Float[Array, " C"]]
    w_gather: Optional[Float[Array, " C"]]
    w_self: Optional[Float[Array, " N"]]
    grad_w: Optional[Float[Array, "C d"]]
    f: Optional[Float[Array, " C"]]
    m2: Optional[Float[Array, " C"]]
    mm: Optional[Float[Array, "C d d"]]
    geometry: str
    kernel: Kernel
    n_phi: int

    @property
    def n(self) -> int:
        return self.alive.shape[0]

    @property
    def d(self) -> int:
        return self.dx.shape[1]

    @property
    def use(self) -> Bool[Array, " C"]:
        """Pairs a gather sum at k takes: in range and j alive."""
        return self.valid & self.alive[self.j]

    def segsum(self, x):
        """sum over pairs onto row k: (C, ...) -> (N, ...)."""
        return jax.ops.segment_sum(x, self.seg, num_segments=self.n)


@functools.partial(jax.jit, static_argnames=("geometry", "kernel", "n_phi", "gather", "symmetric",
                                             "derivatives"))
def pair_geometry(positions: Float[Array, "N d"], h: Float[Array, " N"], idx: Int[Array, "2 C"],
                  alive: Bool[Array, " N"], *, geometry: str, kernel="cubic", n_phi: int = 6,
                  gather: bool = True, symmetric: bool = True, derivatives: int = 0) -> PairGeometry:
    """The pair geometry of one configuration (see :class:`PairGeometry`).

    h (N,) m; idx (2, C) a symmetric pair list, padding = N; alive (N,) bool. Asks: ``gather``:
    w_gather; ``symmetric``: w; ``derivatives`` 0 / 1 (w, grad_w, f) / 2 (also m2, mm); w_self
    with any of them (nothing asked: separations only, for the h rule). In axisym the symmetric kernel and its derivatives come from one ring
    quadrature, the gather kernel from a second one (h_k != h_kj in general).
    """
    K = get_kernel(kernel)
    n, d = positions.shape
    k = jnp.clip(idx[0], 0, n - 1).astype(jnp.int32)
    j = jnp.clip(idx[1], 0, n - 1).astype(jnp.int32)
    valid = (idx[0] < n) & (idx[1] < n) & (idx[0] >= 0) & (idx[1] >= 0)
    seg = jnp.where(valid, idx[0], n)
    dx = positions[k] - positions[j]
    r2 = jnp.sum(dx**2, axis=-1)
    r = _safe_sqrt(r2)
    hk = h[k]
    hp = 0.5 * (hk + h[j])
    w = w_gather = w_self = grad_w = f = m2 = mm = None
    if geometry == "axisym":
        a, b = positions[k, 0], positions[j, 0]
        dz = positions[k, 1] - positions[j, 1]
        if gather:
            w_gather = ring_kernel(a, b, dz, hk, K, n_phi)
        if derivatives:
            w, f0, f1, f2, f3 = ring_kernel(a, b, dz, hp, K, n_phi, derivatives=True)
            gr = a * f0 - b * f1  # <F (r_a - r_b cos phi)> = d Wbar / d r_a
            grad_w = jnp.stack([gr, dz * f0], axis=-1)
            f = f0
            if derivatives >= 2:
                # <F (r_a - r_b cos)^2>, <F (r_a - r_b cos) dz>, <F dz^2>
                xx = a * a * f0 - 2.0 * a * b * f1 + b * b * f3
                xz = dz * gr
                zz = dz * dz * f0
                mm = -jnp.stack([jnp.stack([xx, xz], -1), jnp.stack([xz, zz], -1)], -2)
                m2 = f2
        elif symmetric:
            w = ring_kernel(a, b, dz, hp, K, n_phi)
        if gather or symmetric or derivatives:
            rr = positions[:, 0]
            w_self = ring_kernel(rr, rr, jnp.zeros_like(rr), h, K, n_phi)
    else:
        sig = K._sigma(d)
        if gather:
            w_gather = sig / hk**d * K.f(r / hk, d)
        if symmetric or derivatives:
            w = sig / hp**d * K.f(r / hp, d)
        if derivatives:
            f = sig / hp ** (d + 2) * _f_over_q(K, r / hp, d)
            grad_w = f[:, None] * dx
            if derivatives >= 2:
                m2 = f * r2
                mm = -grad_w[:, :, None] * dx[:, None, :]
        if gather or symmetric or derivatives:
            w_self = sig / h**d * K.f(jnp.zeros_like(h), d)
    return PairGeometry(k=k, j=j, valid=valid, seg=seg, alive=alive, positions=positions, h=h, dx=dx, r=r, w=w,
                        w_gather=w_gather, w_self=w_self, grad_w=grad_w, f=f, m2=m2, mm=mm,
                        geometry=geometry, kernel=K, n_phi=int(n_phi))


def same_group(pg: PairGeometry, groups: Int[Array, " N"]) -> Bool[Array, " C"]:
    """Pair mask: k and j in the same group (e.g. species), for per-group sums in one pass."""
    return groups[pg.k] == groups[pg.j]


def _use(pg: PairGeometry, pair_mask):
    u = pg.use
    return u if pair_mask is None else u & pair_mask


def _need(pg: PairGeometry, name: str):
    x = getattr(pg, name)
    if x is None:
        raise ValueError(f"pair geometry: {name!r} was not computed (ask pair_geometry for it)")
    return x


# =============================================================================================
# terms
# =============================================================================================
def density_from(pg: PairGeometry, pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, " N"]:
    """N_k = sum_j W(r_kj, h_k) over alive j (and pair_mask), self term at alive k  [m^-D]."""
    w = _need(pg, "w_gather")
    contrib = jnp.where(_use(pg, pair_mask), w, 0.0)
    return pg.segsum(contrib) + jnp.where(pg.alive, pg.w_self, 0.0)


def count_density_from(pg: PairGeometry, counts: Float[Array, " N"], groups: Int[Array, " N"],
                       n_groups: int, absolute: bool = False) -> Float[Array, "N G"]:
    """n_g(x_k) = sum_{j in g} c_j W_kj over alive j, self term c_k W_kk at alive k (symmetric
    h_kj, the kernel of :func:`interpolate_from`), every group g < n_groups in one pass
    [entities m^-D]; absolute: |c_j| instead of c_j."""
    c = jnp.abs(counts) if absolute else counts
    vals = jnp.where(groups[:, None] == jnp.arange(n_groups)[None, :], c[:, None], 0.0)
    return interpolate_from(pg, vals, jnp.ones_like(counts))


@jax.custom_jvp
def quotient(x, y):
    """x / y whose derivative is (dx - (x / y) dy) / y: finite wherever x / y and 1 / y are
    (the default rule forms x / y^2, which overflows for |y| < 1e-154)."""
    return x / y


@quotient.defjvp
def _quotient_jvp(primals, tangents):
    x, y = primals
    dx, dy = tangents
    q = x / y
    return q, (dx - q * dy) / y


def count_volume_from(pg: PairGeometry, counts: Float[Array, " N"], groups: Int[Array, " N"],
                      n_groups: int, number_density: Optional[Float[Array, " N"]] = None):
    """The count-weighted SPH volumes and group densities, in one pass over the pairs.

    Returns (volume (N,), densities (N, G)): V_k = |c_k| / A_k with A_k = sum_{j in g_k} |c_j|
    W_kj (self included; :func:`count_density_from`), so sum_k V_k n(x_k) is the SPH quadrature
    of the count-weighted density; densities[:, g] = sum_{j in g} c_j W_kj, the own column
    g_k replaced by c_k / V_k = sign(c_k) A_k (equal to the signed sum unless a group mixes
    count signs). Where A_k = 0 (a particle with no counts among neighbours with none) V_k is
    the particle form 1 / N_k (:func:`density_from` over same-group pairs, or
    ``number_density`` when given); dead particles get V = 1. Needs w (and w_gather unless
    number_density is given). Scale-safe derivatives (counts ~1e-250 are fine).
    """
    G = int(n_groups)
    onehot = groups[:, None] == jnp.arange(G)[None, :]
    cols = jnp.concatenate([jnp.where(onehot, counts[:, None], 0.0),
                            jnp.where(onehot, jnp.abs(counts)[:, None], 0.0)], axis=1)
    got = interpolate_from(pg, cols, jnp.ones_like(counts))  # (N, 2G): signed, absolute
    signed = got[:, :G]
    A = jnp.sum(jnp.where(onehot, got[:, G:], 0.0), axis=1)
    ok = pg.alive & (A > 0)
    n_own = (density_from(pg, groups[pg.k] == groups[pg.j]) if number_density is None
             else number_density)
    n_own = jnp.where(pg.alive & (n_own > 0), n_own, 1.0)
    volume = jnp.where(ok, quotient(jnp.abs(counts), jnp.where(ok, A, 1.0)), 1.0 / n_own)
    volume = jnp.where(pg.alive, volume, 1.0)
    own = jnp.where(ok, jnp.sign(counts) * A, counts * n_own)
    densities = jnp.where(onehot, own[:, None], signed)
    return volume, densities


def interpolate_from(pg: PairGeometry, values: Float[Array, "N F"], volumes: Float[Array, " N"],
                     normalize: bool = False,
                     pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, "N F"]:
    """A_k = sum_j V_j A_j W_kj + V_k A_k W_kk for values (N, F) (all fields in one pass);
    normalize: divided by sum_j V_j W_kj + V_k W_kk (Shepard; 0 where that is 0)."""
    w = _need(pg, "w")
    wv = jnp.where(_use(pg, pair_mask), volumes[pg.j] * w, 0.0)
    own = jnp.where(pg.alive, volumes * pg.w_self, 0.0)
    num = pg.segsum(wv[:, None] * values[pg.j]) + own[:, None] * values
    if normalize:
        den = pg.segsum(wv) + own
        ok = den > 0
        num = jnp.where(ok[:, None], num / jnp.where(ok, den, 1.0)[:, None], 0.0)
    return num


def _det_adjugate(m):
    """det and adjugate of (N, d, d) matrices, d = 2 or 3, in closed form (cheap to compile,
    smooth for autodiff; inverse = adj / det)."""
    if m.shape[-1] == 2:
        a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
        adj = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2)
        return a * d - b * c, adj
    c0 = jnp.cross(m[:, 1], m[:, 2])
    c1 = jnp.cross(m[:, 2], m[:, 0])
    c2 = jnp.cross(m[:, 0], m[:, 1])
    adj = jnp.stack([c0, c1, c2], axis=-1)  # columns: adj[:, :, i] = row-cofactors
    return jnp.sum(m[:, 0] * c0, axis=-1), adj


def _corrected_gradient(pg: PairGeometry, vals, vj, correct: bool):
    """M_k^-1 sum_j V_j (A_j - A_k) grad_k W_kj: (N, K, d); correct False: M = I."""
    gw = _need(pg, "grad_w")
    wv = vj[:, None] * gw  # (C, d)
    diff = vals[pg.j] - vals[pg.k]  # (C, K)
    s = pg.segsum(diff[:, :, None] * wv[:, None, :])  # (N, K, d)
    if not correct:
        return s
    m = pg.segsum(vj[:, None, None] * _need(pg, "mm"))  # (N, d, d)
    det, adj = _det_adjugate(m)
    ok = jnp.isfinite(det) & (det > _DET_MIN)
    inv = jnp.where(ok[:, None, None], adj / jnp.where(ok, det, 1.0)[:, None, None],
                    jnp.eye(pg.d, dtype=m.dtype))
    return jnp.einsum("nab,nkb->nka", inv, s)


def gradient_from(pg: PairGeometry, values: Float[Array, "N F"], volumes: Float[Array, " N"],
                  correct: bool = True,
                  pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, "N F d"]:
    """grad A_k = M_k^-1 sum_j V_j (A_j - A_k) grad_k W_kj (M = I where det M < 1e-3 or
    correct=False); needs derivatives=2 (1 if not correct)."""
    vj = jnp.where(_use(pg, pair_mask), volumes[pg.j], 0.0)
    if correct and pg.geometry == "axisym":
        # the first-order part of the least-squares quadratic fit over the source rings: exact
        # for a + b z + c z^2 + e r^2 + f r z up to the axis (the matrix-corrected form is only
        # first-order consistent there: 15 % off for grad r^2 at r = 0.4 h)
        u, ok = _lsq_fit(pg, values, vj)
        g = jnp.stack([u[:, 0], u[:, 1]], axis=-1) / pg.h[:, None, None]  # (N, K, 2)
        return jnp.where(ok[:, None, None], g, _corrected_gradient(pg, values, vj, correct))
    return _corrected_gradient(pg, values, vj, correct)


def _brookshaw(pg, values, vj):
    wv = 2.0 * vj * _need(pg, "f")
    return pg.segsum(wv[:, None] * (values[pg.k] - values[pg.j]))


def laplacian_from(pg: PairGeometry, values: Float[Array, "N F"], volumes: Float[Array, " N"],
                   correct: bool = False,
                   pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, "N F"]:
    """Laplacian (N, F): Brookshaw (correct=False; derivatives=1) or the least-squares quadratic
    fit (correct=True; any derivatives level, see :func:`jaxspark.sph.laplacian`)."""
    vj = jnp.where(_use(pg, pair_mask), volumes[pg.j], 0.0)
    if not correct:
        return _brookshaw(pg, values, vj)
    return _lsq_laplacian(pg, values, vj)


def _features(pg: PairGeometry):
    """Per pair, the kernel-weighted features of the quadratic fit about x_k, lengths in units
    of h_k: fw (C, M) = <F P> and pp (C, M, M) = <F P P^T>, F = W'(rho)/rho at h_kj; and the
    trace selector tr (M,) (1 on the 1/2 y_a^2 features). P(y) = (y_a; 1/2 y_a^2; y_a y_b,
    a < b), y = (Y - x_k) / h_k. In axisym Y runs over the points of ring j in 3-D (x radial,
    y azimuthal, z axial at x_k) and P = (y_x, y_z, 1/2 y_x^2, 1/2 y_y^2, 1/2 y_z^2, y_x y_z):
    the terms odd in y_y vanish on the full ring for an axisymmetric field."""
    K = pg.kernel
    hk = pg.h[pg.k]
    hp = 0.5 * (hk + pg.h[pg.j])
    if pg.geometry == "axisym":
        a, b = pg.positions[pg.k, 0], pg.positions[pg.j, 0]
        dz = pg.dx[:, 1]
        phi, wt, rho = _ring_nodes(K, a, b, dz, hp, pg.n_phi)  # (C, P, n)
        c = K._sigma(3) / (jnp.pi * hp**5)
        g = c[:, None, None] * wt * _f_over_q(K, rho / hp[:, None, None], 3)
        s = 1.0 / hk[:, None, None]
        yx = (b[:, None, None] * jnp.cos(phi) - a[:, None, None]) * s
        yy = b[:, None, None] * jnp.sin(phi) * s
        yz = jnp.broadcast_to(-dz[:, None, None] * s, phi.shape)
        P = jnp.stack([yx, yz, 0.5 * yx**2, 0.5 * yy**2, 0.5 * yz**2, yx * yz], axis=-1)
        fw = jnp.einsum("cpn,cpna->ca", g, P)
        pp = jnp.einsum("cpn,cpna,cpnb->cab", g, P, P)
        return fw, pp, np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    d = pg.d
    y = -pg.dx / hk[:, None]  # (C, d) (x_j - x_k) / h_k
    lin = [y[:, i] for i in range(d)]
    sq = [0.5 * y[:, i] ** 2 for i in range(d)]
    cross = [y[:, i] * y[:, m] for i in range(d) for m in range(i + 1, d)]
    P = jnp.stack(lin + sq + cross, axis=-1)  # (C, M)
    f = K._sigma(d) / hp ** (d + 2) * _f_over_q(K, pg.r / hp, d)
    fw = f[:, None] * P
    pp = fw[:, :, None] * P[:, None, :]
    return fw, pp, np.array([0.0] * d + [1.0] * d + [0.0] * len(cross))


def _lsq_laplacian(pg: PairGeometry, values, vj):
    """tr H_k of the weighted least-squares fit A_j - A_k ~ g.y + 1/2 y^T H y (weights
    -V_j F_kj >= 0, ring-averaged in axisym); Brookshaw where the fit is ill-posed."""
    u, ok = _lsq_fit(pg, values, vj)
    _, _, tr = _features_trace(pg)
    hk2 = pg.h**2
    lap = jnp.einsum("m,nmk->nk", jnp.asarray(tr, u.dtype), u) / hk2[:, None]
    return jnp.where(ok[:, None], lap, _brookshaw(pg, values, vj))


def _features_trace(pg: PairGeometry):
    if pg.geometry == "axisym":
        return None, None, np.array([0.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    d = pg.d
    return None, None, np.array([0.0] * d + [1.0] * d + [0.0] * (d * (d - 1) // 2))


def _lsq_fit(pg: PairGeometry, values, vj):
    """(u, ok): the coefficients (N, M, K) of the weighted least-squares fit (features of
    :func:`_features`, lengths in units of h_k) and where it is well posed (N,)."""
    fw, pp, tr = _features(pg)
    A = -pg.segsum(vj[:, None, None] * pp)  # (N, M, M), positive semi-definite
    diff = values[pg.j] - values[pg.k]  # (C, K)
    rhs = -pg.segsum((vj[:, None] * fw)[:, :, None] * diff[:, None, :])  # (N, M, K)
    dg = jnp.diagonal(A, axis1=-2, axis2=-1)
    okd = dg > 0
    s = jnp.where(okd, 1.0 / jnp.sqrt(jnp.where(okd, dg, 1.0)), 0.0)  # Jacobi scaling
    An = s[:, :, None] * A * s[:, None, :]
    det = jnp.linalg.det(An)
    ok = jnp.all(okd, axis=-1) & jnp.isfinite(det) & (det > _LSQ_DET_MIN)
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    u = jnp.linalg.solve(jnp.where(ok[:, None, None], An, eye), s[:, :, None] * rhs)
    u = s[:, :, None] * u  # (N, M, K): (g h, H h^2)
    return u, ok


def diffusion_from(pg: PairGeometry, counts: Float[Array, " N"], D: Float[Array, " N"],
                   volumes: Float[Array, " N"], mean: str = "arithmetic",
                   pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, " N"]:
    """dm_k/dt = sum_j 2 D_kj F_kj (m_k V_j - m_j V_k) over pairs with k and j alive (and
    pair_mask)  [1/s]; D_kj arithmetic or harmonic mean; needs derivatives >= 1."""
    F = _need(pg, "f")
    da, db = D[pg.k], D[pg.j]
    if mean == "arithmetic":
        dkj = 0.5 * (da + db)
    else:
        s = da + db
        ok = s > 0
        dkj = jnp.where(ok, 2.0 * da * db / jnp.where(ok, s, 1.0), 0.0)
    flux = 2.0 * dkj * F * (counts[pg.k] * volumes[pg.j] - counts[pg.j] * volumes[pg.k])
    use = pg.valid & pg.alive[pg.k] & pg.alive[pg.j]
    if pair_mask is not None:
        use = use & pair_mask
    return pg.segsum(jnp.where(use, flux, 0.0))


# =============================================================================================
# the smoothing-length rule
# =============================================================================================
def smoothing_density_from(pg: PairGeometry, h: Float[Array, " N"],
                           pair_mask: Optional[Bool[Array, " C"]] = None):
    """(density, d density / d h_k) of the h rule at smoothing lengths h (gather h_k, self term
    included; plane kernel W_2 in "2d" and "axisym", W_3 in "3d"). Uses only the separations of
    ``pg`` (its own h and kernel values are not read), so h may differ from pg.h."""
    K = pg.kernel
    dim = smoothing_dim(pg.geometry)
    hk = h[pg.k]
    ok = _use(pg, pair_mask)
    z = jnp.zeros_like(h)
    dens = pg.segsum(jnp.where(ok, K.w(pg.r, hk, dim), 0.0)) + jnp.where(pg.alive, K.w(z, h, dim), 0.0)
    ddens = pg.segsum(jnp.where(ok, K.dw_dh(pg.r, hk, dim), 0.0)) + jnp.where(
        pg.alive, K.dw_dh(z, h, dim), 0.0)
    return dens, ddens


def adapt_from(pg: PairGeometry, h0: Float[Array, " N"], eta: float, n_iter: int,
               lo: float = -math.inf, hi: float = math.inf,
               pair_mask: Optional[Bool[Array, " C"]] = None) -> Float[Array, " N"]:
    """h_k = eta (1 / N_k(h_k))^(1/d) by n_iter safeguarded Newton steps on log h (see
    :func:`jaxspark.sph.adapt_smoothing_length`); lo, hi: log h clamps; pair_mask: e.g.
    same_group(pg, species) adapts every species' h from its own particles in one loop.
    Uses the separations of pg only (a geometry built with any h)."""
    alive = pg.alive
    dim = smoothing_dim(pg.geometry)
    x0 = jnp.log(h0)

    def body(_, x):
        h = jnp.exp(x)
        dens, ddens = smoothing_density_from(pg, h, pair_mask)
        ok = dens > 0
        dens_s = jnp.where(ok, dens, 1.0)
        g = x - math.log(eta) + jnp.log(dens_s) / dim
        dg = 1.0 + h * ddens / (dim * dens_s)
        step = jnp.clip(-g / jnp.maximum(dg, 0.2), -1.0, 1.0)
        x_new = jnp.clip(x + jnp.where(ok, step, 0.0), lo, hi)
        return jnp.where(alive, x_new, x0)

    start = jnp.where(alive, jnp.clip(x0, lo, hi), x0) if n_iter else x0
    return jnp.exp(lax.fori_loop(0, n_iter, body, start))
