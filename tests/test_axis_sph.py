"""Axisymmetric SPH next to the symmetry axis, on a lattice of rings at r = (i + 1/2) d,
z = j d (a uniform meridional lattice): the model-particle density against the exact
1/(2 pi r d^2), and the gradient and the Laplacian (least-squares forms) of r^2, z^2 and a
Gaussian against their analytic values, at rings with r / h = 0.1, 0.5, 1 and 2."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxspark import sph, sph_axis

D = 1.0e-4  # lattice spacing [m]


def _lattice(h, r0=0.5 * D):
    n_z = int(math.ceil(2.5 * h / D)) + 2
    n_r = int(math.ceil(5.0 * h / D)) + 2
    R, Z = np.meshgrid(r0 + np.arange(n_r) * D, np.arange(-n_z, n_z + 1) * D, indexing="ij")
    x = np.stack([R.ravel(), Z.ravel()], 1)
    pr = cKDTree(x).query_pairs(2.0 * h * (1 + 1e-9), output_type="ndarray")
    idx = jnp.asarray(np.concatenate([pr, pr[:, ::-1]], 0).T)
    return x, idx


# (h / d, lattice row i): r / h = (i + 1/2) d / h
CASES = [(5.0, 0, 0.1), (5.0, 2, 0.5), (1.5, 1, 1.0), (1.25, 2, 2.0), (1.25, 0, 0.4)]


def _fields(x, z0, s):
    r, z = x[:, 0], x[:, 1]
    g = np.exp(-(r * r + (z - z0) ** 2) / s**2)
    return {  # value, (d/dr, d/dz), Laplacian (cylindrical: A_rr + A_r / r + A_zz)
        "r2": (r * r, np.stack([2 * r, 0 * r], 1), 4.0 + 0 * r),
        "z2": (z * z, np.stack([0 * r, 2 * z], 1), 2.0 + 0 * r),
        "gauss": (g, np.stack([-2 * r / s**2 * g, -2 * (z - z0) / s**2 * g], 1),
                  g * (4 * (r * r + (z - z0) ** 2) / s**4 - 6 / s**2)),
    }


@pytest.mark.parametrize("h_over_d,row,r_over_h", CASES)
def test_density_next_to_the_axis(h_over_d, row, r_over_h):
    """sph_axis.meridional_density: n_k V_k = 1 with V_k = 2 pi r_k d^2 the ring's own volume: next to the axis equal to
    its value in the bulk (2.5 h out) to 2e-4, and that within 5e-3 of 1 (the plane lattice's
    own SPH error: observed 5e-5 at h = 1.25 d, 3.4e-3 at h = 1.5 d)."""
    h = h_over_d * D
    x, idx = _lattice(h)
    n = np.asarray(sph_axis.meridional_density(x, h, idx))
    nv = n * 2 * math.pi * x[:, 0] * D * D
    n3 = np.asarray(sph.density(x, h, idx, geometry="axisym")) * 2 * math.pi * x[:, 0] * D * D
    k = int(np.argmin(np.abs(x[:, 0] - (row + 0.5) * D) + np.abs(x[:, 1])))
    assert abs(x[k, 0] / h - r_over_h) < 1e-9
    far = np.argmin(np.abs(x[:, 0] - 2.5 * h) + np.abs(x[:, 1]))  # 2.5 h inside the outer edge
    assert abs(nv[k] / nv[far] - 1.0) < 2e-4
    assert abs(nv[far] - 1.0) < 5e-3
    if r_over_h == 0.4:  # the ring-averaged 3-D density is 0.79x here (it fits 3-D-uniform rings)
        assert n3[k] < 0.85


@pytest.mark.parametrize("r_over_h", [0.1, 0.5, 1.0, 2.0, 6.0])
def test_gradient_and_laplacian_next_to_the_axis(r_over_h):
    """Least-squares gradient and Laplacian (correct=True), h = 1.5 d, a lattice whose rows
    r0 + i d put one ring at r / h, volumes 2 pi r d^2: r^2 and z^2 exact (1e-8 of the field's
    scale), a Gaussian of width 6 h: gradient to 3 %, Laplacian to 6 % of their scales (the fit's
    O(h^2 / s^2) error; observed <= 2.7 % and 2.6 % next to the axis, 0.2 % and 4.9 % at
    r = 6 h in the bulk)."""
    h = 1.5 * D
    rt = r_over_h * h
    x, idx = _lattice(h, r0=rt % D)
    vol = 2 * math.pi * x[:, 0] * D * D
    k = int(np.argmin(np.abs(x[:, 0] - rt) + np.abs(x[:, 1] - D)))
    assert abs(x[k, 0] - rt) < 1e-12
    for name, (a, grad, lap) in _fields(x, z0=0.5 * D, s=6.0 * h).items():
        g = np.asarray(sph.gradient(a, x, h, vol, idx, geometry="axisym", correct=True))[k]
        L = float(np.asarray(sph.laplacian(a, x, h, vol, idx, geometry="axisym", correct=True))[k])
        g_scale, l_scale = np.abs(grad).max(), np.abs(lap).max()
        tg, tl = (1e-8, 1e-8) if name != "gauss" else (3e-2, 6e-2)
        assert np.all(np.abs(g - grad[k]) <= tg * g_scale), (name, g, grad[k])
        assert abs(L - lap[k]) <= tl * l_scale, (name, L, lap[k])
