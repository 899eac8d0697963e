"""Axisymmetric SPH at the symmetry axis: the model-particle density of rings from the
meridional (r, z) plane with reflected ghost rings (``meridional_density``).

A ring k at (r_k, z_k) of a set whose (r, z)-plane density is eta (rings per m^2) has the 3-D
ring density n = eta / (2 pi r). eta is estimated with the 2-D kernel and every source ring j
mirrored across the axis, x_j* = (-r_j, z_j) (the even extension that an axisymmetric
distribution has), so the plane sum sees no edge at r = 0:

    n_k = [ sum_j (W_2(|x_k - x_j|, h_k) + W_2(|x_k - x_j*|, h_k)) + W_2(0, h_k) + W_2(2 r_k, h_k) ]
          / (2 pi max(r_k, 0.01 h_k))                                                  [m^-3]

(self term and its own mirror included; the radius is floored at 0.01 h_k so that a ring on
the axis keeps a finite volume). On a lattice of rings at r = (i + 1/2) d this is the exact
1/(2 pi r d^2) to the plane lattice's SPH accuracy in every row, including the first.
A mirror lies within the support only if the pair itself does (|x_k - x_j*| >= |x_k - x_j|),
so the symmetric neighbour list of the (r, z) plane holds every ghost pair.

Which density estimate fits depends on how the rings sample space: this one is exact for rings
spread uniformly over the meridional plane (an (r, z) lattice, counts carrying the 2 pi r
weight), whose ring density is singular at the axis; jaxspark.sph.density (the ring-averaged
3-D kernel) is exact for rings spread uniformly in 3-D (equal-volume annuli), and is off by
-24 % / +18 % in the first two rows of a lattice (h = 1.3 d); this one is off by ~100 % next
to the axis for equal-volume annuli (the even extension of eta ~ r has a kink there).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .kernels import Kernel, get_kernel

__all__ = ["meridional_density", "reflected_density_kernel", "AXIS_RADIUS_FLOOR"]

AXIS_RADIUS_FLOOR = 0.01  # in units of h_k


def _w2(K: Kernel, r2, h):
    pos = r2 > 0
    r = jnp.where(pos, jnp.sqrt(jnp.where(pos, r2, 1.0)), 0.0)
    return K._sigma(2) / (h * h) * K.f(r / h, 2)


def reflected_density_kernel(K: Kernel, r_k, r_j, dz, h, self_term: bool = False):
    """Contribution of ring j (and its mirror) to n_k, [W_2(x_kj) + W_2(x_kj*)] / (2 pi r_k)
    [m^-3] at smoothing length h (= h_k, the gather form); ``self_term``: the pair (k, k)."""
    lo = AXIS_RADIUS_FLOOR * h
    rk = jnp.where(r_k > lo, r_k, lo)
    dz2 = dz * dz
    w = _w2(K, (r_k - r_j) ** 2 + dz2, h) + _w2(K, (r_k + r_j) ** 2 + dz2, h)
    if self_term:
        w = _w2(K, jnp.zeros_like(r_k), h) + _w2(K, 4.0 * r_k * r_k, h)
    return w / (2.0 * math.pi * rk)


def meridional_density(positions, h, pairs, *, kernel="cubic", mask=None):
    """Ring density n_k [m^-3] from the reflected meridional sum (module docstring).

    positions (N, 2) (r, z) m; h scalar or (N,) m (gather: h_k); pairs a symmetric neighbour
    list (``NeighborList`` or its idx (2, C), padding = N, no self pairs) holding every pair
    within support * h_k; mask (N,) bool: dead rings are not counted (their own value is still
    computed). jit / vmap / grad-able.
    """
    from .neighbors import pairs_of

    K = get_kernel(kernel)
    x = jnp.asarray(positions)
    n = x.shape[0]
    hv = jnp.broadcast_to(jnp.asarray(h, x.dtype), (n,))
    idx = jnp.asarray(pairs_of(pairs))
    alive = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    return _meridional_density(x, hv, idx, alive, K)


def _meridional_density(x, hv, idx, alive, K):
    n = x.shape[0]
    k = jnp.clip(idx[0], 0, n - 1)
    j = jnp.clip(idx[1], 0, n - 1)
    use = (idx[0] < n) & (idx[1] < n) & alive[j]
    w = reflected_density_kernel(K, x[k, 0], x[j, 0], x[k, 1] - x[j, 1], hv[k])
    tot = jax.ops.segment_sum(jnp.where(use, w, 0.0), jnp.where(use, k, n), num_segments=n + 1)[:n]
    own = reflected_density_kernel(K, x[:, 0], x[:, 0], jnp.zeros_like(hv), hv, self_term=True)
    return tot + jnp.where(alive, own, 0.0)
