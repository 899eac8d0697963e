"""Field of charged sheets in the 1-D slab geometry (``geometry="1d"``): exact Gauss.

A particle at x_j is an infinite sheet with charge sigma_j [C/m^2]. Its field at x is
E_j(x) = sigma_j / (2 eps0) G((x - x_j) / h_j) with G(u) = sign(u) for a bare sheet and
G(u) = sign(u) M(|u|), M(q) = int_{-q}^{q} W_1, for a sheet smeared over the 1-D SPH kernel
(exactly sign(u) beyond the support). The total at particle k, without applied field::

    E(x_k) = (1 / (2 eps0)) [ sum_{x_j < x_k} sigma_j - sum_{x_j > x_k} sigma_j ]   (bare)

Bare sheets: a sort and a cumulative sum, O(N log N); a sheet at the same position as x_k
(itself included) contributes nothing. Smeared sheets: all pairs, O(N^2), with h_kj =
(h_k + h_j) / 2 as in the point and line sums. Potential: phi(x) = -sum_j sigma_j
|x - x_j| / (2 eps0) (bare; referenced so that phi = 0 at a sheet with no charge about it).
Shapes: positions (N, 1) m, charges (N,) C/m^2, result (N, 1) V/m. jit / grad-able.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from ..units import EPS0

__all__ = ["slab_field", "slab_field_at", "slab_potential", "sheet_profile"]


@functools.lru_cache(maxsize=16)
def _sheet_pieces(kernel: str):
    """(breaks, coefficient tuples) of M(q) = 2 sigma_1 int_0^q f on each kernel piece."""
    from ..kernels import kernel_pieces, get_kernel

    k = get_kernel(kernel)
    breaks, fs = kernel_pieces(k.name, 1)
    s1 = k._sigma(1)
    out, m_lo = [], 0.0
    for i, f in enumerate(fs):
        mp = (2.0 * s1 * f).integ(lbnd=breaks[i]) + m_lo
        out.append(tuple(float(c) for c in mp.coef))
        m_lo = float(mp(breaks[i + 1]))
    if abs(m_lo - 1.0) > 1e-12:
        raise AssertionError(f"kernel {kernel!r} in 1-D encloses {m_lo!r}, not 1")
    return tuple(float(b) for b in breaks), tuple(out)


def sheet_profile(u, kernel):
    """G(u) = sign(u) M(|u|): the field of a unit smeared sheet in units of sigma / (2 eps0);
    u = (x - x_j) / h (dimensionless). kernel None: sign(u)."""
    u = jnp.asarray(u)
    if kernel is None:
        return jnp.sign(u)
    breaks, pieces = _sheet_pieces(kernel)
    q = jnp.abs(u)
    out = jnp.ones_like(q)
    for i in range(len(pieces) - 1, -1, -1):
        v = jnp.polyval(jnp.asarray(pieces[i][::-1], q.dtype), q)
        out = jnp.where(q < breaks[i + 1], v, out)
    return jnp.sign(u) * out


def _sigma_masked(charges, mask):
    charges = jnp.asarray(charges)
    return charges if mask is None else jnp.where(mask, charges, 0.0)


def _bare_sorted(x_src, sigma, x_tgt):
    """(1/(2 eps0)) [sum_{x_j < x} sigma_j - sum_{x_j > x} sigma_j] at every target x."""
    order = jnp.argsort(x_src)
    xs = x_src[order]
    cs = jnp.concatenate([jnp.zeros((1,), sigma.dtype), jnp.cumsum(sigma[order])])
    left = cs[jnp.searchsorted(xs, x_tgt, side="left")]
    right = cs[-1] - cs[jnp.searchsorted(xs, x_tgt, side="right")]
    return (left - right) / (2.0 * EPS0)


def _smeared_pairs(x_src, sigma, h_src, x_tgt, h_tgt, kernel):
    hp = 0.5 * (h_tgt[:, None] + h_src[None, :])
    g = sheet_profile((x_tgt[:, None] - x_src[None, :]) / hp, kernel)
    return (g @ sigma) / (2.0 * EPS0)


def _check(positions, charges, name="positions"):
    positions = jnp.asarray(positions)
    if positions.ndim != 2 or positions.shape[1] != 1:
        raise ValueError(f"{name}: expected shape (N, 1) of x for geometry '1d', got shape "
                         f"{tuple(positions.shape)}")
    if jnp.shape(charges) != (positions.shape[0],):
        raise ValueError(f"charges: expected shape ({positions.shape[0]},) (C/m^2, one per "
                         f"sheet), got shape {tuple(jnp.shape(charges))}")
    return positions


def _h(h, n, dtype, kernel):
    if kernel is None:
        return None
    if h is None:
        raise ValueError(f"h: a smoothing length (scalar or ({n},)) is required with kernel={kernel!r}")
    return jnp.broadcast_to(jnp.asarray(h, dtype), (n,))


def slab_field(positions, charges, *, kernel=None, h=None, mask=None):
    """E (N, 1) V/m at every sheet from all the sheets (module docstring); mask: dead sheets
    carry no charge."""
    x = _check(positions, charges)[:, 0]
    sigma = _sigma_masked(charges, mask).astype(x.dtype)
    if kernel is None:
        return _bare_sorted(x, sigma, x)[:, None]
    hv = _h(h, x.shape[0], x.dtype, kernel)
    return _smeared_pairs(x, sigma, hv, x, hv, kernel)[:, None]


def slab_field_at(targets, positions, charges, *, kernel=None, h=None, target_h=None, mask=None):
    """E (M, 1) V/m at arbitrary targets (M, 1) from the sheets; target_h (smeared): scalar or
    (M,), defaults to the sources' mean h."""
    x = _check(positions, charges)[:, 0]
    t = _check(targets, jnp.zeros(jnp.shape(targets)[:1]), name="targets")[:, 0]
    sigma = _sigma_masked(charges, mask).astype(x.dtype)
    if kernel is None:
        return _bare_sorted(x, sigma, t)[:, None]
    hv = _h(h, x.shape[0], x.dtype, kernel)
    th = jnp.broadcast_to(jnp.mean(hv) if target_h is None else jnp.asarray(target_h, x.dtype),
                          t.shape)
    return _smeared_pairs(x, sigma, hv, t, th, kernel)[:, None]


def slab_potential(positions, charges, *, mask=None):
    """phi (N,) V at every sheet: -sum_j sigma_j |x_k - x_j| / (2 eps0) (bare sheets)."""
    x = _check(positions, charges)[:, 0]
    sigma = _sigma_masked(charges, mask).astype(x.dtype)
    return -(jnp.abs(x[:, None] - x[None, :]) @ sigma) / (2.0 * EPS0)

