"""Morton (Z-order) keys and the Morton sort of a point cloud, in pure jnp (jit-able).

Points are mapped into the cube [0, 1)^d spanned by their bounding box (longest side), quantised
to ``2**bits`` cells per axis and the cell indices bit-interleaved. The key is split into two
uint32 words (``hi`` = interleaved top halves of the coordinate bits, ``lo`` = bottom halves), so
it works with and without ``jax_enable_x64``; sorting by (hi, lo) is sorting by the full key.

    3-D: 20 bits per axis (2 x 30-bit words),  2-D: 30 bits per axis (2 x 30-bit words).

Points closer than ``extent / 2**bits`` share a key; the tree built on the order stays correct
(its cells are bounded by the actual particle positions), only their relative order is arbitrary.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["BITS", "bounding_cube", "cell_halves", "sort_by_keys", "interleave", "morton_keys", "morton_order"]

BITS = {2: 30, 3: 20}


def _part1by1(x):
    """Spread the low 16 bits of uint32 x to the even bit positions."""
    x = x & jnp.uint32(0x0000FFFF)
    x = (x | (x << 8)) & jnp.uint32(0x00FF00FF)
    x = (x | (x << 4)) & jnp.uint32(0x0F0F0F0F)
    x = (x | (x << 2)) & jnp.uint32(0x33333333)
    x = (x | (x << 1)) & jnp.uint32(0x55555555)
    return x


def _part1by2(x):
    """Spread the low 10 bits of uint32 x to every third bit position."""
    x = x & jnp.uint32(0x000003FF)
    x = (x | (x << 16)) & jnp.uint32(0x030000FF)
    x = (x | (x << 8)) & jnp.uint32(0x0300F00F)
    x = (x | (x << 4)) & jnp.uint32(0x030C30C3)
    x = (x | (x << 2)) & jnp.uint32(0x09249249)
    return x


def interleave(cells):
    """Bit-interleave per-axis uint32 words (each at most 30/d bits) into one uint32."""
    d = len(cells)
    if d == 3:
        return (_part1by2(cells[0]) << 2) | (_part1by2(cells[1]) << 1) | _part1by2(cells[2])
    if d == 2:
        return (_part1by1(cells[0]) << 1) | _part1by1(cells[1])
    raise ValueError(f"positions: Morton keys need 2 or 3 coordinates, got {d}")


def bounding_cube(positions):
    """(origin (d,), side) of the smallest axis-aligned cube holding ``positions`` (N, d) [m].

    side is the longest bounding-box edge (0 when all points coincide). No gradient flows
    through it (it only defines the ordering and the internal length unit).
    """
    x = jax.lax.stop_gradient(positions)
    lo = jnp.min(x, axis=0)
    hi = jnp.max(x, axis=0)
    return lo, jnp.max(hi - lo)


def cell_halves(positions, origin=None, side=None, curve: str = "Morton"):
    """Per-axis cell indices of ``positions`` (N, d), d in {2, 3}, on a ``2**BITS[d]`` grid of the
    cube (origin, side), as (top, bot, half): uint32 lists of the top and bottom ``half`` bits
    of each axis (split in float, so that no uint32 product overflows). Shared by the Morton and
    Hilbert keys (``curve`` names the key in the error)."""
    x = jax.lax.stop_gradient(positions)
    d = x.shape[1]
    if d not in BITS:
        raise ValueError(f"positions: {curve} keys need 2 or 3 coordinates, got {d}")
    if origin is None or side is None:
        origin, side = bounding_cube(x)
    bits = BITS[d]
    half = bits // 2
    n_cells = 2.0**bits
    safe = jnp.where(side > 0, side, 1.0)
    u = (x - origin) / safe  # in [0, 1]
    cell = jnp.clip(jnp.floor(u * n_cells), 0.0, n_cells - 1.0)
    top = jnp.floor(cell / 2.0**half)
    bot = cell - top * 2.0**half
    top = top.astype(jnp.uint32)
    bot = bot.astype(jnp.uint32)
    return [top[:, k] for k in range(d)], [bot[:, k] for k in range(d)], half


def sort_by_keys(hi, lo):
    """Permutation (N,) int32 sorting by the two-word key (hi, lo) (ties: by index)."""
    idx = jnp.arange(hi.shape[0], dtype=jnp.int32)
    _, _, perm = jax.lax.sort((hi, lo, idx), num_keys=2)
    return perm


def morton_keys(positions, origin=None, side=None):
    """(hi, lo) uint32 Morton words of ``positions`` (N, d), d in {2, 3}, in the cube (origin, side)."""
    top, bot, _ = cell_halves(positions, origin, side, "Morton")
    return interleave(top), interleave(bot)


def morton_order(positions, origin=None, side=None):
    """Permutation (N,) int32 sorting ``positions`` along the Morton curve (ties: by index)."""
    return sort_by_keys(*morton_keys(positions, origin, side))
