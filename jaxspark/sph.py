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
from jaxtyping import Array, ArrayLike, Bool, Float

from . import sph_engine as eng
from ._checks import concrete as _concrete
from .geometry import check_geometry, smoothing_dim, spatial_dim
from .kernels import Kernel, get_kernel
from .sph_engine import ring_kernel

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
                cr = _concrete(getattr(self.nbrs, "radius", None)) if getattr(
                    self.nbrs, "per_particle", False) else None
                if cr is not None:
                    over = ca & (self.kernel.support * ch > cr * (1 + 1e-9))
                    if np.any(over):
                        k = int(np.argmax(over))
                        raise ValueError(
                            f"h: support * h = {self.kernel.support * ch[k]!r} m at particle {k} "
                            f"exceeds its list radius {cr[k]!r} m (sums would be truncated); "
                            "update or reallocate the list with the new radii")
        if int(n_phi) != n_phi or int(n_phi) < 1:
            raise ValueError(f"n_phi: expected an integer >= 1 (Gauss nodes per panel), got {n_phi!r}")
        self.n_phi = int(n_phi)

    @property
    def arrays(self):
        return self.positions, self.h, self.idx, self.alive

    @property
    def static(self):
        return dict(geometry=self.geometry, kernel=self.kernel, n_phi=self.n_phi)


_STATIC = ("geometry", "kernel", "n_phi")


def _jit(*extra):
    return functools.partial(jax.jit, static_argnames=_STATIC + tuple(extra))


def _geometry(positions, h, idx, alive, geometry, kernel, n_phi, **ask):
    return eng.pair_geometry(positions, h, idx, alive, geometry=geometry, kernel=kernel,
                             n_phi=n_phi, **ask)


# =============================================================================================
# density, volume, smoothing length
# =============================================================================================
def density(positions: Float[Array, "N d"], h: float | Float[ArrayLike, " N"], pairs, *,
            geometry: str = "3d", kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
            n_phi: int = 6) -> Float[Array, " N"]:
    """Model-particle number density N_k = sum_j W(r_kj, h_k), self term included.

    [m^-3] in "3d"; [m^-2] in "2d" (lines per area); [m^-3] in "axisym": the 3-D density of
    rings, from the ring-averaged 3-D kernel (module docstring). Returns (N,).
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    return _density(*a.arrays, **a.static)


@_jit()
def _density(positions, h, idx, alive, *, geometry, kernel, n_phi):
    pg = _geometry(positions, h, idx, alive, geometry, kernel, n_phi, symmetric=False)
    return eng.density_from(pg)


def volume(positions: Float[Array, "N d"], h: float | Float[ArrayLike, " N"], pairs, *,
           geometry: str = "3d", kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
           n_phi: int = 6) -> Float[Array, " N"]:
    """V_k = 1 / N_k  [m^3; m^2 in "2d"]; 0 where N_k = 0 (masked-out particle, nobody near)."""
    n = density(positions, h, pairs, geometry=geometry, kernel=kernel, mask=mask, n_phi=n_phi)
    ok = n > 0
    return jnp.where(ok, 1.0 / jnp.where(ok, n, 1.0), 0.0)


def smoothing_density(positions: Float[Array, "N d"], h: float | Float[ArrayLike, " N"], pairs, *,
                      geometry: str = "3d", kernel="cubic",
                      mask: Optional[Bool[ArrayLike, " N"]] = None) -> tuple[Float[Array, " N"], int]:
    """The density that sets h, and its dimension d: (N_k, 3) in "3d", (N_k, 2) in "2d", and in
    "axisym" the (r, z)-plane ring density sigma_k = sum_j W_2(|x_kj|, h_k) [m^-2] with d = 2.
    Self term included; gather h_k.
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, 1, check_cutoff=False)
    dens, _ = _smoothing_density_jit(*a.arrays, **a.static)
    return dens, (smoothing_dim(a.geometry))


@_jit()
def _smoothing_density_jit(positions, h, idx, alive, *, geometry, kernel, n_phi):
    pg = _separations(positions, h, idx, alive, geometry, kernel)
    return eng.smoothing_density_from(pg, h)


def _separations(positions, h, idx, alive, geometry, kernel):
    """A pair geometry with separations only (no kernel terms)."""
    return eng.pair_geometry(positions, h, idx, alive, geometry=geometry, kernel=kernel, n_phi=1,
                             gather=False, symmetric=False)


def adapt_smoothing_length(positions: Float[Array, "N d"], h0: float | Float[ArrayLike, " N"], pairs,
                           eta: float = 1.2, n_iter: int = 4, *, geometry: str = "3d",
                           kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
                           h_min: Optional[float] = None,
                           h_max: Optional[float] = None) -> Float[Array, " N"]:
    """Smoothing lengths h_k = eta (1 / N_k(h_k))^(1/d) by ``n_iter`` Newton steps  [m], (N,).

    Solves g(x) = x - ln eta + ln(N_k(e^x)) / d = 0 for x = ln h_k (gather density, self term
    included; axisym uses the plane ring density, d = 2; see the module docstring). Each step
    divides by max(g', 0.2) and is limited to |dx| <= 1, so an isolated particle (no root: its
    h only grows) moves by at most a factor e per iteration; h is clamped to [h_min, h_max].
    h_max defaults to cutoff / support when ``pairs`` is the NeighborList (R_k / support per
    particle for a per-particle list), so sums are never truncated; pass it yourself with a
    bare index array. Masked-out particles keep h0.
    Fixed iteration count: jit / vmap / grad-able (reverse mode through the loop).
    """
    a = _Inputs(positions, h0, pairs, geometry, kernel, mask, 1, check_cutoff=False)
    eta = float(eta)
    if not (eta > 0 and math.isfinite(eta)):
        raise ValueError(f"eta: expected a positive number (h = eta N^(-1/d)), got {eta!r}")
    if int(n_iter) != n_iter or int(n_iter) < 0:
        raise ValueError(f"n_iter: expected an integer >= 0, got {n_iter!r}")
    lo, hi = smoothing_length_bounds(a.nbrs, a.kernel, h_min, h_max)
    if getattr(a.nbrs, "per_particle", False) and h_max is None:  # h_k <= R_k / support
        positions, h0, idx, alive = a.arrays
        hi_k = jnp.minimum(jnp.log(a.nbrs.radius / a.kernel.support), hi)
        hi_k = jnp.where(alive, hi_k, hi)
        pg = _separations(positions, h0, idx, alive, a.geometry, a.kernel)
        return eng.adapt_from(pg, h0, eta, int(n_iter), lo, hi_k)
    return _adapt(*a.arrays, eta=eta, n_iter=int(n_iter), lo=lo, hi=hi, **a.static)


def smoothing_length_bounds(nbrs, kernel, h_min: Optional[float] = None,
                            h_max: Optional[float] = None) -> tuple[float, float]:
    """(log h_min, log h_max) clamps of :func:`adapt_smoothing_length`; h_max defaults to
    nbrs.cutoff / support when ``nbrs`` is a NeighborList (None: unbounded)."""
    if h_max is None and nbrs is not None and hasattr(nbrs, "cutoff"):
        h_max = nbrs.cutoff / get_kernel(kernel).support
    lo = -math.inf if h_min is None else math.log(_positive("h_min", h_min))
    hi = math.inf if h_max is None else math.log(_positive("h_max", h_max))
    if lo > hi:
        raise ValueError(f"h_min: {h_min!r} m is larger than h_max = {h_max!r} m")
    return lo, hi


@_jit("eta", "n_iter", "lo", "hi")
def _adapt(positions, h0, idx, alive, *, eta, n_iter, lo, hi, geometry, kernel, n_phi):
    pg = _separations(positions, h0, idx, alive, geometry, kernel)
    return eng.adapt_from(pg, h0, eta, n_iter, lo, hi)


def _positive(name, v):
    v = float(v)
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"{name}: expected a positive length in m, got {v!r}")
    return v


# =============================================================================================
# interpolation, gradient, Laplacian, diffusion
# =============================================================================================
def interpolate(values: Float[ArrayLike, "N ..."], positions: Float[Array, "N d"],
                h: float | Float[ArrayLike, " N"], volumes: Float[ArrayLike, " N"], pairs, *,
                geometry: str = "3d", kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
                normalize: bool = False, n_phi: int = 6) -> Float[Array, "N ..."]:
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
    pg = _geometry(positions, h, idx, alive, geometry, kernel, n_phi, gather=False)
    return eng.interpolate_from(pg, vals, vol, normalize=normalize)


def gradient(values: Float[ArrayLike, "N ..."], positions: Float[Array, "N d"],
             h: float | Float[ArrayLike, " N"], volumes: Float[ArrayLike, " N"], pairs, *,
             geometry: str = "3d", kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
             correct: bool = True, n_phi: int = 6) -> Float[Array, "N ... d"]:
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
    pg = _geometry(positions, h, idx, alive, geometry, kernel, n_phi, gather=False,
                   symmetric=False, derivatives=2 if correct else 1)
    return eng.gradient_from(pg, vals, vol, correct=correct)


def laplacian(values: Float[ArrayLike, "N ..."], positions: Float[Array, "N d"],
              h: float | Float[ArrayLike, " N"], volumes: Float[ArrayLike, " N"], pairs, *,
              geometry: str = "3d", kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
              correct: bool = False, n_phi: int = 6) -> Float[Array, "N ..."]:
    """SPH Laplacian of ``values`` (N, ...) -> (N, ...)  [A / m^2].

    correct=False: Brookshaw (1985), lap A_k = 2 sum_j V_j (A_k - A_j) F_kj, F = W'(r)/r.
    correct=True: the trace of H_k in the kernel-weighted least-squares fit
        min over (g_k, H_k) of sum_j V_j (-F_kj) (A_j - A_k - g_k.y - 1/2 y^T H_k y)^2,
        y = x_j - x_k,
    i.e. a second-order consistent Laplacian: exact for every quadratic field on any particle
    arrangement, free boundaries included, wherever the fit is well-posed (elsewhere, e.g.
    with fewer neighbours than its unknowns, 5 in "2d", 9 in "3d", 6 in "axisym", the Brookshaw
    value is returned). In axisym the fit is the 3-D one over the points Y of each source ring
    (ring-averaged, y = Y - x_k), so lap is the 3-D Laplacian d2A/dr2 + (1/r) dA/dr + d2A/dz2
    and exact for a + b z + c z^2 + e r^2 (lap = 2 c + 4 e) up to the axis. Not pairwise
    antisymmetric (not for counts: use :func:`diffusion_rate`).
    """
    a = _Inputs(positions, h, pairs, geometry, kernel, mask, n_phi)
    vals, tail = _values("values", values, a.n, a.dtype)
    vol = _per_particle("volumes", volumes, a.n, a.dtype, allow_scalar=False, nonneg=True)
    out = _laplacian(vals, vol, *a.arrays, correct=bool(correct), **a.static)
    return out.reshape((a.n,) + tail)


@_jit("correct")
def _laplacian(vals, vol, positions, h, idx, alive, *, correct, geometry, kernel, n_phi):
    pg = _geometry(positions, h, idx, alive, geometry, kernel, n_phi, gather=False,
                   symmetric=False, derivatives=1)
    return eng.laplacian_from(pg, vals, vol, correct=correct)


def diffusion_rate(counts: Float[ArrayLike, " N"], D: float | Float[ArrayLike, " N"],
                   positions: Float[Array, "N d"], h: float | Float[ArrayLike, " N"],
                   volumes: Float[ArrayLike, " N"], pairs, *, geometry: str = "3d",
                   kernel="cubic", mask: Optional[Bool[ArrayLike, " N"]] = None,
                   mean: str = "arithmetic", n_phi: int = 6) -> Float[Array, " N"]:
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
    pg = _geometry(positions, h, idx, alive, geometry, kernel, n_phi, gather=False,
                   symmetric=False, derivatives=1)
    return eng.diffusion_from(pg, m, Dk, vol, mean=mean)
