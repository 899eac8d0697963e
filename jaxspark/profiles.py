"""Radial profiles from particle data (the paper's Fig. 4): SPH shell-smoothed curves.

A spherically symmetric quantity about a centre c is estimated from particles at distances
s_k = |x_k - c| by smearing each particle with the 3-D SPH kernel W(d, h) and averaging that
kernel over the sphere of radius s (every point at distance s from c):

    <W>(s; s_k, h) = 1 / (2 s s_k) * integral_{|s - s_k|}^{s + s_k} W(d, h) d dd      [m^-3]
                   = sigma_3 / (2 s s_k h) * (G(q+) - G(q-)),  G(q) = integral_0^q f(u) u du,

q+- = (s +- s_k) / h (clipped to the support). It integrates to 1 over space for each particle
and is finite at s -> 0 (limit W(s_k, h)). In axisymmetry, with c on the axis, a ring (r_k, z_k)
lies entirely at distance s_k from c, so the shell average is exact for rings too.

- :func:`density_profile`: n(s) = sum_k m_k <W>(s; s_k, h_k) [m^-3] for amounts m_k (entities
  per particle, e.g. positive ions).
- :func:`mean_profile`: the Shepard-normalised SPH mean A(s) = sum_k w_k A_k <W> / sum_k w_k <W>
  (w_k: volumes for a field such as |E|, counts for a species temperature).
- :func:`particle_density`: the same estimate at each particle's own radius (the "particle
  values" plotted as points).
- :func:`tip_profiles`: the three curves of Fig. 4 for a leader-tip state.

Pure jnp, jit/vmap-able; memory O(block x N) (the grid is processed in blocks).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_positions
from .kernels import get_kernel

__all__ = [
    "radial_distance",
    "shell_kernel",
    "density_profile",
    "mean_profile",
    "particle_density",
    "RadialProfiles",
    "tip_profiles",
]


def _check_positions(positions, geometry):
    if geometry not in ("axisym", "3d", "2d"):
        raise ValueError(f"geometry: got {geometry!r}; expected 'axisym', '3d' or '2d'")
    check_positions(positions, geometry, values=False)


def radial_distance(positions, center=(0.0, 0.0), geometry: str = "axisym"):
    """Distance s_k = |x_k - c| [m] from the centre c: axisym (r, z) with c = (0, z_c) on the
    axis gives sqrt(r^2 + (z - z_c)^2) (the distance of every point of the ring); 3d/2d plain
    Euclidean. Double-where sqrt: finite gradients at s = 0."""
    _check_positions(positions, geometry)
    x = jnp.asarray(positions)
    c = jnp.asarray(center, dtype=x.dtype)
    if geometry == "axisym":
        if c.shape != (2,):
            raise ValueError(f"center: expected (0, z_c) for axisym, got {center!r}")
        d2 = x[:, 0] ** 2 + (x[:, 1] - c[1]) ** 2
    else:
        if c.shape != (x.shape[1],):
            raise ValueError(f"center: expected {x.shape[1]} coordinates, got {center!r}")
        d2 = jnp.sum((x - c) ** 2, axis=1)
    safe = d2 > 0
    return jnp.where(safe, jnp.sqrt(jnp.where(safe, d2, 1.0)), 0.0)


@functools.lru_cache(maxsize=8)
def _g_table(kernel_name: str):
    """G(q) = integral_0^q f(u) u du on 4001 nodes of [0, support] (composite Simpson on a
    16x finer grid; exact to ~1e-12 for the piecewise-polynomial kernels)."""
    k = get_kernel(kernel_name)
    q_fine = np.linspace(0.0, k.support, 64001)
    with jax.ensure_compile_time_eval():  # concrete even when first called under a trace
        integrand = np.asarray(k.f(jnp.asarray(q_fine), 3)) * q_fine
    # cumulative Simpson in pairs of intervals, sampled every 16 fine nodes
    h = q_fine[1] - q_fine[0]
    pair = h / 3.0 * (integrand[0:-2:2] + 4.0 * integrand[1:-1:2] + integrand[2::2])
    cum = np.concatenate([[0.0], np.cumsum(pair)])  # at q_fine[0::2]
    q_nodes = q_fine[0::16]
    g_nodes = cum[0::8]
    return q_nodes, g_nodes, k.sigma[2], k.support


def shell_kernel(s, s_k, h, kernel: str = "cubic"):
    """<W>(s; s_k, h) [m^-3] (module docstring): s (G,), s_k (N,), h scalar or (N,) ->
    (G, N). The kernel's sphere average; exact W(s_k, h) in the limit s s_k -> 0."""
    q_nodes, g_nodes, sigma3, support = _g_table(get_kernel(kernel).name)
    s = jnp.asarray(s)[:, None]
    sk = jnp.asarray(s_k)[None, :]
    hh = jnp.broadcast_to(jnp.asarray(h, dtype=s.dtype), jnp.shape(s_k))[None, :]
    qn = jnp.asarray(q_nodes, s.dtype)
    gn = jnp.asarray(g_nodes, s.dtype)

    def g(q):
        return jnp.interp(jnp.clip(q, 0.0, support), qn, gn)

    q_hi = (s + sk) / hh
    q_lo = jnp.abs(s - sk) / hh
    prod = s * sk
    small = prod <= (1e-6 * hh) ** 2
    safe_prod = jnp.where(small, 1.0, prod)
    avg = sigma3 / (2.0 * hh * safe_prod) * (g(q_hi) - g(q_lo))
    k = get_kernel(kernel)
    limit = k.w(jnp.abs(s - sk), hh, 3)
    return jnp.where(small, limit, avg)


def _blocked(fn, grid, block: int):
    """Apply fn to blocks of the grid (fixed block size, padded) and concatenate."""
    grid = jnp.asarray(grid)
    g = grid.shape[0]
    nb = -(-g // block)
    pad = nb * block - g
    padded = jnp.concatenate([grid, jnp.full((pad,), grid[-1], grid.dtype)]) if pad else grid
    out = jax.lax.map(fn, padded.reshape(nb, block))
    return out.reshape((nb * block,) + out.shape[2:])[:g]


def _prep(radii, values, h, mask, name):
    s_k = jnp.asarray(radii)
    if s_k.ndim != 1:
        raise ValueError(f"radii: expected shape (N,), got {s_k.shape}")
    v = jnp.asarray(values, dtype=jnp.result_type(s_k, float))
    if v.shape != s_k.shape:
        raise ValueError(f"{name}: expected shape {s_k.shape}, got {v.shape}")
    hh = jnp.asarray(h, dtype=v.dtype)
    if hh.ndim not in (0, 1) or (hh.ndim == 1 and hh.shape != s_k.shape):
        raise ValueError(f"h: expected a scalar or shape {s_k.shape}, got {hh.shape}")
    hc = None if isinstance(hh, jax.core.Tracer) else np.asarray(hh)
    if hc is not None and not np.all(hc > 0):
        raise ValueError(f"h: smoothing lengths must be > 0, got min {float(hc.min())!r}")
    m = jnp.ones(s_k.shape, bool) if mask is None else jnp.asarray(mask, bool)
    return s_k, jnp.where(m, v, 0.0), jnp.broadcast_to(hh, s_k.shape), m


def density_profile(grid, radii, amounts, h, *, kernel: str = "cubic", mask=None,
                    block: int = 64):
    """n(s) = sum_k m_k <W>(s; s_k, h_k) [m^-3] on ``grid`` (G,) m, from particle distances
    ``radii`` (N,) m and ``amounts`` (N,) entities per particle; masked particles count 0."""
    s_k, m_k, hh, _ = _prep(radii, amounts, h, mask, "amounts")

    def blk(sg):
        return shell_kernel(sg, s_k, hh, kernel) @ m_k

    return _blocked(blk, grid, block)


def mean_profile(grid, radii, values, weights, h, *, kernel: str = "cubic", mask=None,
                 block: int = 64):
    """A(s) = sum_k w_k A_k <W> / sum_k w_k <W> on ``grid`` (Shepard-normalised SPH mean; NaN
    where no particle reaches)."""
    s_k, a_k, hh, m = _prep(radii, values, h, mask, "values")
    if jnp.shape(weights) != s_k.shape:
        raise ValueError(f"weights: expected shape {s_k.shape}, got {jnp.shape(weights)}")
    w_k = jnp.where(m, jnp.asarray(weights, dtype=a_k.dtype), 0.0)

    def blk(sg):
        kern = shell_kernel(sg, s_k, hh, kernel)
        return jnp.stack([kern @ (w_k * a_k), kern @ w_k], axis=-1)

    out = _blocked(blk, grid, block)
    den = out[:, 1]
    return jnp.where(den > 0, out[:, 0] / jnp.where(den > 0, den, 1.0), jnp.nan)


def particle_density(radii, amounts, h, *, kernel: str = "cubic", mask=None,
                     n_grid: Optional[int] = 1024):
    """Particle values m_k N_k [m^-3] (N,): each particle's amount over its SPH volume
    V_k = 1/N_k, N_k the shell-smoothed model-particle density at its own radius (the paper's
    V_ik = 1/N_ik). ``n_grid``: N(s) is evaluated on that many grid points from 0 to
    max(s_k + 2 h_k) and interpolated to the particles (O(n_grid N)); None evaluates it at
    every particle directly (O(N^2))."""
    s_k, m_k, hh, m = _prep(radii, amounts, h, mask, "amounts")
    ones = jnp.ones_like(m_k)
    if n_grid is None:
        n_k = density_profile(s_k, s_k, ones, hh, kernel=kernel, mask=m)
    else:
        top = jnp.max(jnp.where(m, s_k + get_kernel(kernel).support * hh, 0.0))
        grid = jnp.linspace(0.0, 1.0, int(n_grid), dtype=s_k.dtype) * top
        n_k = jnp.interp(s_k, grid, density_profile(grid, s_k, ones, hh, kernel=kernel, mask=m))
    return jnp.where(m, m_k * n_k, 0.0)


class RadialProfiles(NamedTuple):
    """Fig. 4 data (SI). ``radius`` (G,) m with the smoothed curves ``positive_density`` (m^-3),
    ``ion_temperature`` (K), ``field_strength`` (V/m); ``particle_radius`` (N,) m with the
    particle values ``particle_positive_density``, ``particle_temperature``, ``particle_field``;
    ``ion_mask`` (N,) marks the particles that carry positive ions."""

    radius: jax.Array
    positive_density: jax.Array
    ion_temperature: jax.Array
    field_strength: jax.Array
    particle_radius: jax.Array
    particle_positive_density: jax.Array
    particle_temperature: jax.Array
    particle_field: jax.Array
    ion_mask: jax.Array


def tip_profiles(positions, positive_counts, temperature, field_strength, h, *,
                 ion_mask=None, alive=None, species=None, center=(0.0, 0.0), grid=None,
                 geometry: str = "axisym", kernel: str = "cubic",
                 r_max: Optional[float] = None, n_grid: int = 200) -> RadialProfiles:
    """Radial profiles about the tip at ``center`` from particle data.

    positive_counts (N,): positive ions carried by each particle (the positive species' counts
    in a multi-species run; max(net count, 0) in the one-species net-charge model);
    temperature (N,) K and field_strength (N,) V/m at the particles; h (N,) m.
    ion_mask (N,) bool: particles whose temperature is an ion temperature (default: those with
    positive_counts > 0). The ion temperature is the count-weighted SPH mean over ion
    particles; the field strength the volume-weighted (h^3) SPH mean over all live particles.
    species (N,) int (host array, optional): a particle's volume V_k = 1/N_k for its particle
    value counts only the model particles of its own species (the paper's N_ik); default all.
    grid: radii [m] of the curves (default n_grid points spanning the live particles' radii,
    up to r_max if given).
    """
    _check_positions(positions, geometry)
    s_k = radial_distance(positions, center, geometry)
    alive = jnp.ones(s_k.shape, bool) if alive is None else jnp.asarray(alive, bool)
    pc = jnp.where(alive, jnp.asarray(positive_counts, s_k.dtype), 0.0)
    ions = (pc > 0) if ion_mask is None else (jnp.asarray(ion_mask, bool) & alive)
    hh = jnp.broadcast_to(jnp.asarray(h, s_k.dtype), s_k.shape)
    if grid is None:  # the radii the particles cover (no extrapolation by kernel tails)
        live = np.asarray(s_k)[np.asarray(alive)]
        top = float(np.max(live)) if r_max is None else float(r_max)
        grid = jnp.linspace(min(float(np.min(live)), top), top, int(n_grid))
    grid = jnp.asarray(grid, s_k.dtype)
    n_pos = density_profile(grid, s_k, pc, hh, kernel=kernel, mask=alive)
    t_ion = mean_profile(grid, s_k, temperature, pc, hh, kernel=kernel, mask=ions)
    e_abs = mean_profile(grid, s_k, field_strength, hh**3, hh, kernel=kernel, mask=alive)
    if species is None:
        p_pos = particle_density(s_k, pc, hh, kernel=kernel, mask=alive)
    else:
        sp = np.asarray(species)
        p_pos = jnp.zeros_like(pc)
        for k in np.unique(sp):  # a handful of species: host loop, not over particles
            sel = jnp.asarray(sp == k) & alive
            p_pos = p_pos + particle_density(s_k, pc, hh, kernel=kernel, mask=sel)
    return RadialProfiles(radius=grid, positive_density=n_pos, ion_temperature=t_ion,
                          field_strength=e_abs, particle_radius=s_k,
                          particle_positive_density=p_pos,
                          particle_temperature=jnp.asarray(temperature),
                          particle_field=jnp.asarray(field_strength), ion_mask=ions)
