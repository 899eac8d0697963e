"""Axisymmetric SPH at the symmetry axis: the model-particle density of rings from the
meridional (r, z) plane with reflected ghost rings.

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
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .kernels import Kernel

__all__ = ["reflected_density_kernel", "AXIS_RADIUS_FLOOR"]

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
