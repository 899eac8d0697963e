"""SPH operators on a neighbour list: density, volume, smoothing length, interpolation,
gradient, Laplacian and conservative diffusion. SI units; pure, jit / vmap / grad-able.

- density:      N_k = sum_j W(r_kj, h_k) (self term included)                      [m^-d]
- volume:       V_k = 1 / N_k
- adapt_smoothing_length: h_k = eta (1 / N_k(h_k))^(1/d) (axisym: the (r, z)-plane density, d = 2)
- interpolate:  A_k = sum_j V_j A_j W_kj (``normalize=True``: divided by sum_j V_j W_kj)
- gradient:     grad A_k = M_k^-1 sum_j V_j (A_j - A_k) grad_k W_kj (exact for linear fields)
- laplacian:    lap A_k = 2 sum_j V_j (A_k - A_j) F_kj,  F_kj = W'(r_kj)/r_kj  (Brookshaw 1985)
- diffusion_rate: dm_k/dt = sum_j 2 D_kj F_kj (m_k V_j - m_j V_k) [1/s]; sum_k dm_k/dt = 0 exactly

Contract: ``pairs`` is a symmetric neighbour list (``jaxspark.neighbors.NeighborList`` or its
``idx`` (2, C), padding = N, no self pairs) holding every pair within support * h; ``h`` scalar or
(N,) m (density gathers with h_k, the other operators use h_kj = (h_k + h_j) / 2); ``mask`` (N,)
bool removes particles from every sum; ``volumes`` (N,) in m^3 ("3d", "axisym") or m^2 ("2d").
In "axisym" each particle is a ring and W is the 3-D kernel averaged over the source ring
(Gauss–Legendre in phi, ``ring_kernel``), so N_k is the 3-D density of rings. Reverse mode is
NaN-free at r = 0.

Conventions, the ring average's accuracy and derivations: docs/internals/sph.md.
"""

from __future__ import annotations

import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._checks import concrete as _concrete
from .geometry import check_geometry, smoothing_dim, spatial_dim
from .kernels import Kernel, get_kernel

__all__ = [
    "density",
    "volume",
    "adapt_smoothing_length",
    "interpolate",
    "gradient",
    "laplacian",
    "diffusion_rate",
    "ring_kernel",
    "smoothing_density",
]

# breakpoints of the piecewise kernel shapes (in q), for the ring quadrature panels
_BREAKS = {"cubic": (1.0,), "quintic": (1.0, 2.0), "wendland_c2": (), "wendland_c4": ()}
_DET_MIN = 1e-3


# =============================================================================================
# input handling
# =============================================================================================
def _per_particle(name, x, n, dtype, allow_scalar=True, nonneg=False):
    x = jnp.asarray(x, dtype)
    if x.ndim == 0 and allow_scalar:
        x = jnp.full((n,), x, dtype)
    if x.shape != (n,):
        raise ValueError(f"{name}: expected {'a scalar or ' if allow_scalar else ''}shape ({n},), got {x.shape}")
    cx = _concrete(x)
    if cx is not None:
        if not np.all(np.isfinite(cx)):
            raise ValueError(f"{name}: non-finite value at particle {int(np.argmax(~np.isfinite(cx)))}")
        if nonneg and np.any(cx < 0):
            raise ValueError(f"{name}: expected values >= 0, got {cx[cx < 0][0]!r}")
    return x


def _values(name, x, n, dtype):
    """(N, ...) -> (N, K) and the trailing shape."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(dtype)
    if x.ndim == 0 or x.shape[0] != n:
        raise ValueError(f"{name}: expected shape ({n}, ...), got {x.shape}")
    return x.reshape(n, -1), x.shape[1:]


class _Inputs:
    """Validated operator inputs (host side: raises ValueError naming the argument)."""

    def __init__(self, positions, h, pairs, geometry, kernel, mask, n_phi, check_cutoff=True):
        self.geometry = check_geometry(geometry)
        self.kernel: Kernel = get_kernel(kernel)
        d = spatial_dim(geometry)
        positions = jnp.asarray(positions)
        if not jnp.issubdtype(positions.dtype, jnp.floating):
            positions = positions.astype(jnp.result_type(float))
        if positions.ndim != 2 or positions.shape[1] != d:
            raise ValueError(
                f"positions: expected shape (N, {d}) for geometry {geometry!r}, got {positions.shape}"
            )
        n = positions.shape[0]
        if n == 0:
            raise ValueError("positions: need at least one particle, got N = 0")
        cp = _concrete(positions)
        if cp is not None:
            if not np.all(np.isfinite(cp)):
                k = int(np.argmax(~np.all(np.isfinite(cp), axis=1)))
                raise ValueError(f"positions: non-finite value at particle {k}: {cp[k]}")
            if self.geometry == "axisym" and np.any(cp[:, 0] < 0):
                k = int(np.argmax(cp[:, 0] < 0))
                raise ValueError(
                    f"positions: axisym radius r must be >= 0, particle {k} has r = {cp[k, 0]!r}"
                )
        self.positions, self.n, self.d, self.dtype = positions, n, d, positions.dtype

        h = jnp.asarray(h, self.dtype)
        if h.ndim == 0:
            h = jnp.full((n,), h, self.dtype)
        if h.shape != (n,):
            raise ValueError(f"h: expected a scalar or shape ({n},), got {h.shape}")
        ch = _concrete(h)
        if ch is not None and not np.all((ch > 0) & np.isfinite(ch)):
            bad = ch[~((ch > 0) & np.isfinite(ch))]
            raise ValueError(f"h: smoothing lengths must be finite and > 0 m, got {bad[0]!r}")
        self.h = h

        if mask is None:
            alive = jnp.ones((n,), bool)
        else:
            alive = jnp.asarray(mask)
            if alive.shape != (n,):
                raise ValueError(f"mask: expected shape ({n},), got {alive.shape}")
            alive = alive.astype(bool)
        self.alive = alive

        self.nbrs = pairs if hasattr(pairs, "idx") else None
        idx = jnp.asarray(getattr(pairs, "idx", pairs))
        if idx.ndim != 2 or idx.shape[0] != 2:
            raise ValueError(f"pairs: expected an index array of shape (2, C), got {idx.shape}")
        if not jnp.issubdtype(idx.dtype, jnp.integer):
            raise ValueError(f"pairs: expected integer indices, got dtype {idx.dtype}")
        self.idx = idx
        if self.nbrs is not None:
            nl = self.nbrs.reference_positions.shape[0]
            if nl != n:
                raise ValueError(f"pairs: the neighbour list is for N = {nl} particles, positions have N = {n}")
            if self.nbrs.geometry != self.geometry:
                raise ValueError(
                    f"geometry: {geometry!r} but the neighbour list was built for {self.nbrs.geometry!r}"
                )
            if ch is not None and check_cutoff:
                ca = _concrete(alive)
                ca = np.ones(n, bool) if ca is None else ca.astype(bool)
                hm = float(np.max(np.where(ca, ch, 0.0)))
                if self.kernel.support * hm > self.nbrs.cutoff * (1 + 1e-9):
                    raise ValueError(
                        f"h: support * max(h) = {self.kernel.support * hm!r} m exceeds the neighbour "
                        f"list cutoff {self.nbrs.cutoff!r} m (sums would be truncated); reallocate "
                        "the list with a larger cutoff"
                    )
        if int(n_phi) != n_phi or int(n_phi) < 1:
            raise ValueError(f"n_phi: expected an integer >= 1 (Gauss nodes per panel), got {n_phi!r}")
        self.n_phi = int(n_phi)

    @property
    def arrays(self):
        return self.positions, self.h, self.idx, self.alive

    @property
    def static(self):
        return dict(geometry=self.geometry, kernel=self.kernel, n_phi=self.n_phi)


class _Ctx:
    """Pair bookkeeping inside the jitted operator bodies."""

    def __init__(self, positions, h, idx, alive, geometry, kernel, n_phi):
        self.positions, self.h, self.alive = positions, h, alive
        self.geometry, self.kernel, self.n_phi = geometry, kernel, n_phi
        self.n, self.d = positions.shape
        self.dtype = positions.dtype
        n = self.n
        self.k = jnp.clip(idx[0], 0, n - 1).astype(jnp.int32)
        self.j = jnp.clip(idx[1], 0, n - 1).astype(jnp.int32)
        self.valid = (idx[0] < n) & (idx[1] < n) & (idx[0] >= 0) & (idx[1] >= 0)
        self.seg = jnp.where(self.valid, idx[0], n)  # dropped by segment_sum

    def segsum(self, x):
        return jax.ops.segment_sum(x, self.seg, num_segments=self.n)

    def pair_h(self):
        return 0.5 * (self.h[self.k] + self.h[self.j])

    def dx(self):
        """x_k - x_j per pair (C, d)."""
        return self.positions[self.k] - self.positions[self.j]


_STATIC = ("geometry", "kernel", "n_phi")


def _jit(*extra):
    return functools.partial(jax.jit, static_argnames=_STATIC + tuple(extra))


def _safe_sqrt(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _f_over_q(kernel: Kernel, q, dim):
    """f'(q)/q, finite at q -> 0 (0 exactly at q = 0; f'(0) = 0 for every kernel here)."""
    pos = q > 0
    qs = jnp.where(pos, q, 1.0)
    return jnp.where(pos, kernel.df(qs, dim) / qs, 0.0)


# =============================================================================================
# kernels per pair
# =============================================================================================
@functools.partial(jax.jit, static_argnames=("kernel", "n_phi", "derivatives"))
def ring_kernel(r_a, r_b, dz, h, kernel="cubic", n_phi: int = 6, derivatives: bool = False):
    """Ring-averaged 3-D kernel between a point on ring a and ring b (axisymmetric SPH).

    Wbar = (1/pi) int_0^pi W_3(rho, h) dphi, rho^2 = (r_a - r_b)^2 + dz^2 + 4 r_a r_b sin^2(phi/2)
    [m^-3]; symmetric in a <-> b. With ``derivatives`` also returns the moments of
    F = W_3'(rho)/rho: F0 = <F>, F1 = <F cos phi>, F3 = <F cos^2 phi> [m^-5] and
    F2 = <F rho^2> [m^-3], as (wbar, F0, F1, F2, F3): d Wbar/d r_a = r_a F0 - r_b F1,
    d Wbar/d z_a = dz F0.
    Arguments broadcast; Gauss-Legendre with ``n_phi`` nodes per panel between the kernel's
    breakpoints (see the module docstring for the measured accuracy).
    """
    K = get_kernel(kernel)
    r_a, r_b, dz, h = jnp.broadcast_arrays(*map(jnp.asarray, (r_a, r_b, dz, h)))
    sigma = K._sigma(3)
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


def _pair_w(ctx: _Ctx, hp):
    """W_kj with per-pair smoothing length hp (C,)."""
    K = ctx.kernel
    if ctx.geometry == "axisym":
        p = ctx.positions
        return ring_kernel(p[ctx.k, 0], p[ctx.j, 0], p[ctx.k, 1] - p[ctx.j, 1], hp, K, ctx.n_phi)
    dim = ctx.d
    r = _safe_sqrt(jnp.sum(ctx.dx() ** 2, axis=-1))
    return K._sigma(dim) / hp**dim * K.f(r / hp, dim)


def _self_w(ctx: _Ctx, h):
    """W_kk (N,): the particle's own kernel value (the ring's own average in axisym)."""
    K = ctx.kernel
    if ctx.geometry == "axisym":
        r = ctx.positions[:, 0]
        return ring_kernel(r, r, jnp.zeros_like(r), h, K, ctx.n_phi)
    return K._sigma(ctx.d) / h**ctx.d * K.f(jnp.zeros_like(h), ctx.d)


def _pair_grad(ctx: _Ctx, hp, full=False):
    """Per pair: grad_k W_kj (C, d), the Brookshaw factor F_kj = W'(r)/r (C,), and with
    ``full`` the first moment m1 (C, d) = <F (Y - x_k)> over the source, the second moment
    <F |Y - x_k|^2> (C,) and the correction-matrix term mm (C, d, d) = <grad_k W (x) (Y - x_k)>.
    Off axisym Y = x_j (m1 = -F dx, mm = -F dx dx). In axisym Y runs over ring j in 3-D and the
    (r, z) block of the 3-D moments is returned (the azimuthal rows/columns vanish)."""
    K = ctx.kernel
    p = ctx.positions
    if ctx.geometry == "axisym":
        a, b = p[ctx.k, 0], p[ctx.j, 0]
        dz = p[ctx.k, 1] - p[ctx.j, 1]
        _, f0, f1, f2, f3 = ring_kernel(a, b, dz, hp, K, ctx.n_phi, derivatives=True)
        gr = a * f0 - b * f1  # <F (r_a - r_b cos phi)> = d Wbar / d r_a
        gw = jnp.stack([gr, dz * f0], axis=-1)
        if not full:
            return gw, f0
        m1 = -gw
        # <F (r_a - r_b cos)^2>, <F (r_a - r_b cos) dz>, <F dz^2>
        xx = a * a * f0 - 2.0 * a * b * f1 + b * b * f3
        xz = dz * gr
        zz = dz * dz * f0
        mm = -jnp.stack([jnp.stack([xx, xz], -1), jnp.stack([xz, zz], -1)], -2)
        return gw, f0, m1, f2, mm
    dim = ctx.d
    dx = ctx.dx()
    r2 = jnp.sum(dx**2, axis=-1)
    r = _safe_sqrt(r2)
    F = K._sigma(dim) / hp ** (dim + 2) * _f_over_q(K, r / hp, dim)
    gw = F[:, None] * dx
    if not full:
        return gw, F
    return gw, F, -gw, F * r2, -gw[:, :, None] * dx[:, None, :]


# =============================================================================================
# density, volume, smoothing length
# =============================================================================================
def density(positions, h, pairs, *, geometry: str = "3d", kernel="cubic", mask=None,
            n_phi: int = 6) -> jax.Array:
    """Model-particle number density N_k = sum_j W(r_kj, h_k), self term included.

    [m^-3] in "3d"; [m^-2] in "2d" (lines per area); [m^-3] in "axisym": the 3-D density of
    rings, from the ring-averaged 3-D kernel (module docstring). Returns (N,).
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    return _density(*a.arrays, **a.static)


@_jit()
def _density(positions, h, idx, alive, *, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h, idx, alive, geometry, kernel, n_phi)
    w = _pair_w(ctx, ctx.h[ctx.k])
    contrib = jnp.where(ctx.valid & ctx.alive[ctx.j], w, 0.0)
    return ctx.segsum(contrib) + jnp.where(ctx.alive, _self_w(ctx, ctx.h), 0.0)


def volume(positions, h, pairs, *, geometry: str = "3d", kernel="cubic", mask=None,
           n_phi: int = 6) -> jax.Array:
    """V_k = 1 / N_k  [m^3; m^2 in "2d"]; 0 where N_k = 0 (masked-out particle, nobody near)."""
    n = density(positions, h, pairs, geometry=geometry, kernel=kernel, mask=mask, n_phi=n_phi)
    ok = n > 0
    return jnp.where(ok, 1.0 / jnp.where(ok, n, 1.0), 0.0)


def smoothing_density(positions, h, pairs, *, geometry: str = "3d", kernel="cubic", mask=None):
    """The density that sets h, and its dimension d: (N_k, 3) in "3d", (N_k, 2) in "2d", and in
    "axisym" the (r, z)-plane ring density sigma_k = sum_j W_2(|x_kj|, h_k) [m^-2] with d = 2.
    Self term included; gather h_k.
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, 1, check_cutoff=False)
    dens, _ = _smoothing_density_jit(*a.arrays, **a.static)
    return dens, (smoothing_dim(a.geometry))


def _smoothing_density(ctx: _Ctx, h):
    """(density, d density / d h_k) for the smoothing-length rule."""
    K = ctx.kernel
    dim = smoothing_dim(ctx.geometry)
    r = _safe_sqrt(jnp.sum(ctx.dx() ** 2, axis=-1))
    hk = h[ctx.k]
    ok = ctx.valid & ctx.alive[ctx.j]
    z = jnp.zeros_like(h)
    dens = ctx.segsum(jnp.where(ok, K.w(r, hk, dim), 0.0)) + jnp.where(ctx.alive, K.w(z, h, dim), 0.0)
    ddens = ctx.segsum(jnp.where(ok, K.dw_dh(r, hk, dim), 0.0)) + jnp.where(
        ctx.alive, K.dw_dh(z, h, dim), 0.0)
    return dens, ddens


@_jit()
def _smoothing_density_jit(positions, h, idx, alive, *, geometry, kernel, n_phi):
    return _smoothing_density(_Ctx(positions, h, idx, alive, geometry, kernel, n_phi), h)


def adapt_smoothing_length(positions, h0, pairs, eta: float = 1.2, n_iter: int = 4, *,
                           geometry: str = "3d", kernel="cubic", mask=None,
                           h_min: Optional[float] = None, h_max: Optional[float] = None) -> jax.Array:
    """Smoothing lengths h_k = eta (1 / N_k(h_k))^(1/d) by ``n_iter`` Newton steps  [m], (N,).

    Solves g(x) = x - ln eta + ln(N_k(e^x)) / d = 0 for x = ln h_k (gather density, self term
    included; axisym uses the plane ring density, d = 2; see the module docstring). Each step
    divides by max(g', 0.2) and is limited to |dx| <= 1, so an isolated particle (no root: its
    h only grows) moves by at most a factor e per iteration; h is clamped to [h_min, h_max].
    h_max defaults to cutoff / support when ``pairs`` is the NeighborList (so sums are never
    truncated); pass it yourself with a bare index array. Masked-out particles keep h0.
    Fixed iteration count: jit / vmap / grad-able (reverse mode through the loop).
    """
    a = _Inputs(positions, h0, pairs, geometry, kernel, mask, 1, check_cutoff=False)
    eta = float(eta)
    if not (eta > 0 and math.isfinite(eta)):
        raise ValueError(f"eta: expected a positive number (h = eta N^(-1/d)), got {eta!r}")
    if int(n_iter) != n_iter or int(n_iter) < 0:
        raise ValueError(f"n_iter: expected an integer >= 0, got {n_iter!r}")
    if h_max is None and a.nbrs is not None:
        h_max = a.nbrs.cutoff / a.kernel.support
    lo = -math.inf if h_min is None else math.log(_positive("h_min", h_min))
    hi = math.inf if h_max is None else math.log(_positive("h_max", h_max))
    if lo > hi:
        raise ValueError(f"h_min: {h_min!r} m is larger than h_max = {h_max!r} m")
    return _adapt(*a.arrays, eta=eta, n_iter=int(n_iter), lo=lo, hi=hi, **a.static)


@_jit("eta", "n_iter", "lo", "hi")
def _adapt(positions, h0, idx, alive, *, eta, n_iter, lo, hi, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h0, idx, alive, geometry, kernel, n_phi)
    dim = smoothing_dim(geometry)
    x0 = jnp.log(h0)

    def body(_, x):
        h = jnp.exp(x)
        dens, ddens = _smoothing_density(ctx, h)
        ok = dens > 0
        dens_s = jnp.where(ok, dens, 1.0)
        g = x - math.log(eta) + jnp.log(dens_s) / dim
        dg = 1.0 + h * ddens / (dim * dens_s)
        step = jnp.clip(-g / jnp.maximum(dg, 0.2), -1.0, 1.0)
        x_new = jnp.clip(x + jnp.where(ok, step, 0.0), lo, hi)
        return jnp.where(alive, x_new, x0)

    start = jnp.where(alive, jnp.clip(x0, lo, hi), x0) if n_iter else x0
    return jnp.exp(lax.fori_loop(0, n_iter, body, start))


def _positive(name, v):
    v = float(v)
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name}: expected a positive length in m, got {v!r}")
    return v


# =============================================================================================
# interpolation, gradient, Laplacian, diffusion
# =============================================================================================
def interpolate(values, positions, h, volumes, pairs, *, geometry: str = "3d", kernel="cubic",
                mask=None, normalize: bool = False, n_phi: int = 6) -> jax.Array:
    """SPH interpolant at the particles: A_k = sum_j V_j A_j W(r_kj, h_kj), self term included.

    values (N, ...) any trailing shape; volumes (N,) V_j. normalize=True divides by
    sum_j V_j W_kj (Shepard), which is exact for constants (use it to smooth a field or a
    velocity; keep normalize=False for a density-like sum such as sum_j counts_j W_kj).
    Returns (N, ...) in the units of ``values``.
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    vals, tail = _values("values", values, a.n, a.dtype)
    vol = _per_particle("volumes", volumes, a.n, a.dtype, allow_scalar=False, nonneg=True)
    out = _interpolate(vals, vol, *a.arrays, normalize=bool(normalize), **a.static)
    return out.reshape((a.n,) + tail)


@_jit("normalize")
def _interpolate(vals, vol, positions, h, idx, alive, *, normalize, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h, idx, alive, geometry, kernel, n_phi)
    w = _pair_w(ctx, ctx.pair_h())
    wv = jnp.where(ctx.valid & ctx.alive[ctx.j], vol[ctx.j] * w, 0.0)
    own = jnp.where(ctx.alive, vol * _self_w(ctx, ctx.h), 0.0)
    num = ctx.segsum(wv[:, None] * vals[ctx.j]) + own[:, None] * vals
    if normalize:
        den = ctx.segsum(wv) + own
        ok = den > 0
        num = jnp.where(ok[:, None], num / jnp.where(ok, den, 1.0)[:, None], 0.0)
    return num


def gradient(values, positions, h, volumes, pairs, *, geometry: str = "3d", kernel="cubic",
             mask=None, correct: bool = True, n_phi: int = 6) -> jax.Array:
    """SPH gradient grad A_k = M_k^-1 sum_j V_j (A_j - A_k) grad_k W(r_kj, h_kj).

    M_k = sum_j V_j grad_k W_kj (x) (x_j - x_k) makes it exact for linear fields (falls back to
    M = I where det M < 1e-3; correct=False always uses I, the plain difference form). In
    axisym the result is (dA/dr, dA/dz) and M is built from the 3-D displacements to the ring
    points (ring-averaged), so it is exact for A = a + c z and, like 3-D SPH on the rings,
    consistent for fields smooth in 3-D (r^2, z^2, ...) up to the axis; a field linear in r
    (a cone on the axis, not smooth there) is exact only far from the axis (error O(h^2 / r)).
    values (N, ...) -> (N, ..., d)  [units of A / m].
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    vals, tail = _values("values", values, a.n, a.dtype)
    vol = _per_particle("volumes", volumes, a.n, a.dtype, allow_scalar=False, nonneg=True)
    out = _gradient(vals, vol, *a.arrays, correct=bool(correct), **a.static)
    return out.reshape((a.n,) + tail + (a.d,))


@_jit("correct")
def _gradient(vals, vol, positions, h, idx, alive, *, correct, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h, idx, alive, geometry, kernel, n_phi)
    vj = jnp.where(ctx.valid & ctx.alive[ctx.j], vol[ctx.j], 0.0)
    if correct:
        gw, _, _, _, mm = _pair_grad(ctx, ctx.pair_h(), full=True)
    else:
        (gw, _), mm = _pair_grad(ctx, ctx.pair_h()), None
    return _corrected_gradient(ctx, vals, vj, gw, mm)


def _corrected_gradient(ctx: _Ctx, vals, vj, gw, mm=None):
    """M_k^-1 sum_j V_j (A_j - A_k) grad_k W_kj: (N, K, d); mm None: no correction (M = I)."""
    wv = vj[:, None] * gw  # (C, d)
    diff = vals[ctx.j] - vals[ctx.k]  # (C, K)
    s = ctx.segsum(diff[:, :, None] * wv[:, None, :])  # (N, K, d)
    if mm is None:
        return s
    m = ctx.segsum(vj[:, None, None] * mm)  # (N, d, d)
    det, adj = _det_adjugate(m)
    ok = jnp.isfinite(det) & (det > _DET_MIN)
    inv = jnp.where(ok[:, None, None], adj / jnp.where(ok, det, 1.0)[:, None, None],
                    jnp.eye(ctx.d, dtype=m.dtype))
    return jnp.einsum("nab,nkb->nka", inv, s)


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


def laplacian(values, positions, h, volumes, pairs, *, geometry: str = "3d", kernel="cubic",
              mask=None, correct: bool = False, n_phi: int = 6) -> jax.Array:
    """SPH Laplacian of ``values`` (N, ...) -> (N, ...)  [A / m^2].

    correct=False: Brookshaw (1985), lap A_k = 2 sum_j V_j (A_k - A_j) F_kj, F = W'(r)/r.
    correct=True: the first-moment-corrected, renormalised form
        lap A_k = 2 sum_j V_j (A_k - A_j + g_k . (x_j - x_k)) F_kj / (tr T_k / D),
        T_k = -sum_j V_j (x_j - x_k)(x_j - x_k) F_kj,   g_k = gradient(A) (corrected),
    exact for quadratics on lattices and far less sensitive to disorder (Brookshaw's error
    grows like |grad A| / h there), but not pairwise antisymmetric (not for counts: use
    :func:`diffusion_rate`). D is the kernel dimension (3 in axisym: the 3-D Laplacian of the
    axisymmetric field, with ring-averaged moments).
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    vals, tail = _values("values", values, a.n, a.dtype)
    vol = _per_particle("volumes", volumes, a.n, a.dtype, allow_scalar=False, nonneg=True)
    out = _laplacian(vals, vol, *a.arrays, correct=bool(correct), **a.static)
    return out.reshape((a.n,) + tail)


@_jit("correct")
def _laplacian(vals, vol, positions, h, idx, alive, *, correct, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h, idx, alive, geometry, kernel, n_phi)
    use = ctx.valid & ctx.alive[ctx.j]
    if not correct:
        _, F = _pair_grad(ctx, ctx.pair_h())
        wv = jnp.where(use, 2.0 * vol[ctx.j] * F, 0.0)
        return ctx.segsum(wv[:, None] * (vals[ctx.k] - vals[ctx.j]))
    gw, F, m1, m2, mm = _pair_grad(ctx, ctx.pair_h(), full=True)
    vj = jnp.where(use, vol[ctx.j], 0.0)
    g = _corrected_gradient(ctx, vals, vj, gw, mm)  # (N, K, d)
    # sum_j V_j [(A_k - A_j) F + g_k . <F (Y - x_k)>]
    s = ctx.segsum((vj * F)[:, None] * (vals[ctx.k] - vals[ctx.j])
                   + vj[:, None] * jnp.einsum("ckd,cd->ck", g[ctx.k], m1))
    dim = 3 if geometry == "axisym" else ctx.d
    tr = -ctx.segsum(vj * m2) / dim
    ok = tr > 0
    return jnp.where(ok[:, None], 2.0 * s / jnp.where(ok, tr, 1.0)[:, None], 0.0)


def diffusion_rate(counts, D, positions, h, volumes, pairs, *, geometry: str = "3d",
                   kernel="cubic", mask=None, mean: str = "arithmetic", n_phi: int = 6) -> jax.Array:
    """dm_k/dt for counts m (entities per particle) diffusing with coefficient D  [1/s], (N,).

    dm_k/dt = V_k div(D grad c)_k, c = m / V, in the conservative Brookshaw form
    sum_j 2 D_kj F_kj (m_k V_j - m_j V_k), F_kj = W'(r_kj)/r_kj (ring-averaged in axisym);
    D scalar or (N,) m^2/s; mean "arithmetic" (D_k + D_j)/2 or "harmonic" 2 D_k D_j/(D_k + D_j).
    Pair terms are antisymmetric bit for bit, so sum_k dm_k/dt = 0 to round-off; masked-out
    particles neither give nor receive.
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    m = _per_particle("counts", counts, a.n, a.dtype, allow_scalar=False)
    Dk = _per_particle("D", D, a.n, a.dtype, nonneg=True)
    vol = _per_particle("volumes", volumes, a.n, a.dtype, allow_scalar=False, nonneg=True)
    if mean not in ("arithmetic", "harmonic"):
        raise ValueError(f"mean: unknown value {mean!r}; expected 'arithmetic' or 'harmonic'")
    return _diffusion(m, Dk, vol, *a.arrays, mean=mean, **a.static)


@_jit("mean")
def _diffusion(m, Dk, vol, positions, h, idx, alive, *, mean, geometry, kernel, n_phi):
    ctx = _Ctx(positions, h, idx, alive, geometry, kernel, n_phi)
    _, F = _pair_grad(ctx, ctx.pair_h())
    da, db = Dk[ctx.k], Dk[ctx.j]
    if mean == "arithmetic":
        dkj = 0.5 * (da + db)
    else:
        s = da + db
        ok = s > 0
        dkj = jnp.where(ok, 2.0 * da * db / jnp.where(ok, s, 1.0), 0.0)
    flux = 2.0 * dkj * F * (m[ctx.k] * vol[ctx.j] - m[ctx.j] * vol[ctx.k])
    use = ctx.valid & ctx.alive[ctx.k] & ctx.alive[ctx.j]
    return ctx.segsum(jnp.where(use, flux, 0.0))
