"""Axisymmetric particle fields on an (r, z) grid: the SPH reconstruction the figures draw.

A ring particle j at (r_j, z_j) with amount N_j (entities) and smoothing length h_j holds
N_j / (2 pi r_j) entities per unit area of the meridional (r, z) plane; the volume density is
their 2-D kernel interpolation, each ring and its mirror x_j* = (-r_j, z_j) (n is even in r, so
the plane sum sees no edge at the axis), in scatter form (each particle's own h):

    n(r, z) = sum_j N_j / (2 pi r_j) [W_2(|x - x_j|, h_j) + W_2(|x - x_j*|, h_j)]   [m^-3]

With ``normalize`` (default) the sum is divided by sum_j A_j [W_2 + W_2*], A_j the ring's SPH
share of the plane (:func:`plane_areas`): a uniform density is then reproduced across changes
of the particle spacing too (where the bare scatter sum over- and undershoots), and on an
(r, z) lattice of rings, first row at the axis included. :func:`shepard_map` interpolates a per-particle value
f_j with the same kernel sums, sum_j f_j W / sum_j W (a kernel-weighted mean).

Vectorised and chunked (numpy): points are processed in z-sorted blocks; per block only the
particles whose support reaches it take part, and the dense (block points x particles) kernel
matrix is split so that no array exceeds ``chunk`` entries.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["grid_centres", "plane_areas", "sph_density_map", "shepard_map"]

#: points per block (z-sorted): the particles reaching a block are selected per block
POINTS_PER_BLOCK = 512


def grid_centres(lo: float, hi: float, n: int) -> np.ndarray:
    """n cell centres of [lo, hi] (m)."""
    e = np.linspace(float(lo), float(hi), int(n) + 1)
    return 0.5 * (e[1:] + e[:-1])


def _w2_table(kernel):
    """(support, w2(q2, h)): the package kernel's 2-D W_2 = sigma_2 / h^2 f(q) evaluated in numpy
    from its piecewise polynomials (jaxspark.kernels.kernel_pieces): no JAX compile per shape."""
    from .kernels import get_kernel, kernel_pieces

    K = get_kernel(kernel)
    sigma = K._sigma(2)
    breaks, polys = kernel_pieces(K.name, 2)

    def w2(q2, h):
        q = np.sqrt(q2)
        f = np.zeros_like(q)
        for lo, hi, p in zip(breaks[:-1], breaks[1:], polys):
            sel = (q >= lo) & (q < hi)
            f = np.where(sel, p(q), f)
        return sigma / (h * h) * f

    return K.support, w2


def _point_sums(points, positions, h, columns, kernel, chunk):
    """sum_j col_j [W_2(|x - x_j|, h_j) + W_2(|x - x_j*|, h_j)] at points (P, 2) for each
    column (C, N) -> (C, P). Points are taken in z order in blocks; per block only the
    particles whose support reaches it, in sub-blocks of at most ``chunk`` pair entries."""
    support, w2 = _w2_table(kernel)
    pts = np.asarray(points, float)
    pos = np.asarray(positions, float)
    hh = np.asarray(h, float)
    cols = np.atleast_2d(np.asarray(columns, float))
    out = np.zeros((cols.shape[0], pts.shape[0]))
    if pts.shape[0] == 0 or pos.shape[0] == 0:
        return out
    reach = support * hh
    order = np.argsort(pts[:, 1], kind="stable")
    block = max(1, min(pts.shape[0], POINTS_PER_BLOCK))
    for b0 in range(0, order.size, block):
        sel = order[b0:b0 + block]
        pr, pz = pts[sel, 0], pts[sel, 1]
        near = (pos[:, 1] + reach >= pz.min()) & (pos[:, 1] - reach <= pz.max())
        idx = np.flatnonzero(near)
        per = max(1, int(chunk) // sel.size)  # particles per sub-block
        acc = np.zeros((cols.shape[0], sel.size))
        for j0 in range(0, idx.size, per):
            jj = idx[j0:j0 + per]
            hj = hh[jj][None, :]
            lim = (support * hj) ** 2
            dz2 = (pz[:, None] - pos[jj, 1][None, :]) ** 2
            w = 0.0
            for rj in (pos[jj, 0], -pos[jj, 0]):  # the ring and its mirror
                d2 = (pr[:, None] - rj[None, :]) ** 2 + dz2
                w = w + np.where(d2 < lim, w2(np.minimum(d2, lim) / (hj * hj), hj), 0.0)
            acc += cols[:, jj] @ w.T
        out[:, sel] = acc
    return out


def _grid_points(r_grid, z_grid):
    R, Z = np.meshgrid(np.asarray(r_grid, float), np.asarray(z_grid, float), indexing="ij")
    return np.stack([R.ravel(), Z.ravel()], 1)


def plane_areas(positions, h, *, kernel: str = "cubic", mask=None, chunk: int = 1 << 22):
    """A_j [m^2]: each ring's share of the meridional plane, 1 / sum_k W_2(x_j - x_k, h_k) over
    the (alive) rings and their mirrors (the SPH plane volume)."""
    pos = np.asarray(positions, float)
    m = np.ones(pos.shape[0], bool) if mask is None else np.asarray(mask, bool)
    s = _point_sums(pos, pos, h, (m * 1.0)[None, :], kernel, chunk)[0]
    return np.where(m & (s > 0), 1.0 / np.where(s > 0, s, 1.0), 0.0)


def sph_density_map(r_grid, z_grid, positions, amounts, h, *, kernel: str = "cubic",
                    mask=None, normalize: bool = True, chunk: int = 1 << 22):
    """n(r, z) [m^-3] on the grid (nr, nz) from ring particles (module docstring).

    r_grid (nr,) m, all >= 0; z_grid (nz,) m; positions (N, 2) (r, z) m, rings at r > 0 (one
    on the axis holds no volume and is left out); amounts (N,) entities per ring; h (N,) m;
    mask (N,) bool: particles that count (dead ones do not); normalize: divide by the kernel
    sum of the plane areas, sum_j A_j W_j(x) (:func:`plane_areas`; module docstring).
    """
    rg = np.asarray(r_grid, float)
    if rg.ndim != 1 or np.any(rg < 0):
        raise ValueError("r_grid: expected radii >= 0 m, shape (nr,)")
    a = np.asarray(amounts, float)
    pos = np.asarray(positions, float)
    m = np.ones(a.shape, bool) if mask is None else np.asarray(mask, bool)
    r_j = pos[:, 0]
    m = m & (r_j > 0)
    per_area = np.where(m, a / (2.0 * math.pi * np.where(r_j > 0, r_j, 1.0)), 0.0)
    cols = [per_area]
    if normalize:
        # A_j only where ring j reaches the grid (elsewhere its weight is zero anyway)
        from .kernels import get_kernel

        zg = np.asarray(z_grid, float)
        reach = get_kernel(kernel).support * np.asarray(h, float) * np.ones(a.shape)
        used = m & (pos[:, 1] + reach >= zg.min()) & (pos[:, 1] - reach <= zg.max()) & (
            pos[:, 0] - reach <= rg.max())
        area = np.zeros(a.shape)
        if used.any():
            s_used = _point_sums(pos[used], pos, h, (m * 1.0)[None, :], kernel, chunk)[0]
            area[used] = np.where(s_used > 0, 1.0 / np.where(s_used > 0, s_used, 1.0), 0.0)
        cols.append(area)
    s = _point_sums(_grid_points(rg, z_grid), pos, h, np.stack(cols), kernel, chunk)
    s = s.reshape(len(cols), rg.size, -1)
    if not normalize:
        return s[0]
    ok = s[1] > 0
    return np.where(ok, s[0] / np.where(ok, s[1], 1.0), 0.0)


def shepard_map(r_grid, z_grid, positions, values, h, *, kernel: str = "cubic", mask=None,
                chunk: int = 1 << 22, empty: float = np.nan):
    """Kernel-weighted mean of a per-particle value (N,) on the (r, z) grid (nr, nz); points no
    particle reaches get ``empty``."""
    v = np.asarray(values, float)
    m = np.ones(v.shape, bool) if mask is None else np.asarray(mask, bool)
    rg = np.asarray(r_grid, float)
    s = _point_sums(_grid_points(rg, z_grid), positions, h, np.stack([np.where(m, v, 0.0), m * 1.0]),
                    kernel, chunk).reshape(2, rg.size, -1)
    ok = s[1] > 0
    return np.where(ok, s[0] / np.where(ok, s[1], 1.0), empty)
