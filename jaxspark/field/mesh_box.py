"""Particle-mesh field in Cartesian boxes ("1d", "2d", "3d"): per-direction spectral solves or
free space by zero-padded FFT convolution.

Equation (SI): (lap - lambda^2) phi = -f, Poisson is lambda = 0, f = rho / eps0 (rho C/m^d per
unit length^(3-d): C/m^3 in 3d, C/m^2 in 2d (lines), C/m in 1d (sheets)); E = -grad phi.

Mesh: cell-centred in every coordinate, x_i = lo + (i + 1/2) d, d = L / n, shape = mesh.
Second-order operator (phi_{i+1} - 2 phi_i + phi_{i-1}) / d^2 per coordinate with ghost cells
beyond the faces: Dirichlet phi_-1 = 2V - phi_0, Neumann phi_-1 = phi_0, periodic wrap. It is
diagonalised per coordinate (solved exactly, no iteration):
- Neumann-Neumann: DCT-II, eigenvalues -(4/d^2) sin^2(pi m / 2n), m = 0..n-1;
- Dirichlet-Dirichlet: DST-II, -(4/d^2) sin^2(pi (m + 1) / 2n);
- Dirichlet-Neumann (either order): the even reflection about the Neumann face gives a
  Dirichlet-Dirichlet problem on 2n cells;
- periodic: FFT, -(4/d^2) sin^2(pi m / n).
Dirichlet values enter the right-hand side at the face rows (+2V/d^2). With no Dirichlet side
and lambda = 0 the zero mode is singular: it is dropped, i.e. the net charge is neutralised by a
uniform background and phi has zero mean (the standard periodic / Neumann convention).

Open (every side "open", free space): phi = G * f by the Hockney-Eastwood method, the mesh
zero-padded to 2n per coordinate and one circular FFT convolution with the cell-integrated
free-space Green's function G_j = int_cell g(x_j - y) dy, g = 1/(4 pi r) (3d), -ln(r)/(2 pi)
(2d), -|x|/2 (1d); exact cell integrals within NEAR_CELLS of the origin, the point value
d^D g(x_j) beyond (its error is O((d / r)^4): the second moment of a harmonic g vanishes).
Helmholtz in free space (3d: g = exp(-lambda r)/(4 pi r); 1d: exp(-lambda |x|)/(2 lambda))
adds the smooth remainder g_lambda - g_0 at the cell centres. Open sides mixed with other kinds
are refused (no clean fast method here).

Particles carry the kernel weights w_j = f(|x_j - p| / h) / sum (the D-dimensional kernel);
stencil points beyond a side map to their image (Neumann: even, Dirichlet: odd about V,
periodic: wrapped). Deposit and interpolation use the same weights, so in free space or a
periodic box a particle exerts no force on itself. Linear in the charges, smooth in the
positions: jit, vmap and grad go through. Points without a smoothing length (``field_at``
without ``target_h``) use multilinear (cloud-in-cell) interpolation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ..kernels import get_kernel
from ..units import EPS0
from .._checks import concrete
from ._mesh_inputs import (check_particles, check_screening, check_source, check_stencil,
                           check_targets, masked, smoothing_bound)
from .boundary import Boundary

__all__ = [
    "BoxLayout",
    "handles",
    "check_box_support",
    "mesh_coordinates",
    "solve_box",
    "gradient",
    "stencil",
    "deposit_values",
    "gather",
    "electric_field",
    "electric_potential",
    "field_at",
    "potential_at",
    "helmholtz_solve",
    "deposit",
    "interpolate",
    "NEAR_CELLS",
]

NEAR_CELLS = 8  # offsets (per coordinate, in cells) where the free-space G is the exact cell integral
_DIM = {"1d": 1, "2d": 2, "3d": 3}


# ------------------------------------------------------------------------------------------------
# layout and support
# ------------------------------------------------------------------------------------------------
def _legacy_2d(b: Boundary) -> bool:
    """2d boxes with Dirichlet planes in y and Neumann / Dirichlet x sides stay on the
    node-centred DST + tridiagonal solver of jaxspark.field.mesh."""
    (kxl, _), (kxh, _) = b.axis_sides(0)
    (kyl, _), (kyh, _) = b.axis_sides(1)
    return kyl == kyh == "dirichlet" and kxl in ("neumann", "dirichlet") and kxh in ("neumann", "dirichlet")


def handles(boundary) -> bool:
    """True when this module solves the Boundary (1d, 3d, and 2d outside the legacy layout)."""
    if not isinstance(boundary, Boundary):
        return False
    g = boundary.geometry
    return g in ("1d", "3d") or (g == "2d" and not _legacy_2d(boundary))


def check_box_support(boundary: Boundary) -> None:
    """ValueError for side combinations without a clean fast solve: open sides mixed with others."""
    kinds = [k for _, k, _ in boundary.sides]
    if "open" in kinds and any(k != "open" for k in kinds):
        others = sorted({f"{n}={k}" for n, k, _ in boundary.sides if k != "open"})
        raise ValueError(
            "method='mesh': open sides are solved only when every side is open (free space by a zero-padded "
            f"FFT convolution); this Boundary mixes them with {others}. Use Dirichlet / Neumann / periodic far "
            "sides instead (a finite box: its walls act on the field, so make it several times the charge's "
            "extent and measure the wall effect), or all sides open"
        )


@dataclass(frozen=True)
class BoxLayout:
    """Static Cartesian mesh: the Boundary and the cell counts per coordinate."""

    boundary: Boundary
    mesh: tuple

    @property
    def dim(self) -> int:
        return _DIM[self.boundary.geometry]

    @property
    def spacing(self) -> tuple:
        return self.boundary.spacing(self.mesh)

    @property
    def shape(self) -> tuple:
        return tuple(self.mesh)

    @property
    def open(self) -> bool:
        return all(k == "open" for _, k, _ in self.boundary.sides)

    def kinds(self, c: int) -> tuple:
        """((kind, V) lo, (kind, V) hi) of coordinate c."""
        return self.boundary.axis_sides(c)


def mesh_coordinates(boundary: Boundary, mesh) -> tuple:
    """Cell centres per coordinate (numpy arrays, m)."""
    return tuple(lo + (np.arange(n) + 0.5) * (hi - lo) / n for (lo, hi), n in zip(boundary.box, mesh))


# ------------------------------------------------------------------------------------------------
# transforms along one axis (orthonormal, real)
# ------------------------------------------------------------------------------------------------
def _last(fn, x, axis):
    return jnp.moveaxis(fn(jnp.moveaxis(x, axis, -1)), -1, axis)


def _dct(x):
    return jax.scipy.fft.dct(x, type=2, axis=-1, norm="ortho")


def _idct(x):
    return jax.scipy.fft.idct(x, type=2, axis=-1, norm="ortho")


def _alt(n, dtype):
    return jnp.asarray((-1.0) ** np.arange(n), dtype)


def _dst(x):
    """DST-II (basis sin(pi (m + 1)(i + 1/2) / n)) from the DCT-II of (-1)^i x, reversed."""
    return _dct(x * _alt(x.shape[-1], x.dtype))[..., ::-1]


def _idst(y):
    return _idct(y[..., ::-1]) * _alt(y.shape[-1], y.dtype)


def _axis_plan(kinds):
    """(transform name, reflection) of one coordinate: 'fft' | 'dct' | 'dst', None | 'hi' | 'lo'."""
    (klo, _), (khi, _) = kinds
    if klo == "periodic":
        return "fft", None
    if klo == khi == "neumann":
        return "dct", None
    if klo == khi == "dirichlet":
        return "dst", None
    if klo == "dirichlet":  # Neumann at hi: reflect about the hi face
        return "dst", "hi"
    return "dst", "lo"


def _eigenvalues(name, n, d):
    m = np.arange(n, dtype=float)
    if name == "fft":
        return -(4.0 / d**2) * np.sin(np.pi * m / n) ** 2
    if name == "dct":
        return -(4.0 / d**2) * np.sin(np.pi * m / (2 * n)) ** 2
    return -(4.0 / d**2) * np.sin(np.pi * (m + 1) / (2 * n)) ** 2


def _face_rows(layout: BoxLayout, dtype):
    """The Dirichlet values' right-hand-side term (mesh shape): +2V/d^2 in the face rows."""
    out = None
    for c in range(layout.dim):
        n, d = layout.mesh[c], layout.spacing[c]
        for (kind, v), row in zip(layout.kinds(c), (0, n - 1)):
            if kind == "dirichlet" and v != 0.0:
                e = np.zeros(n)
                e[row] = 2.0 * v / d**2
                shp = [1] * layout.dim
                shp[c] = n
                t = e.reshape(shp)
                out = t if out is None else out + t
    return None if out is None else jnp.asarray(np.broadcast_to(out, layout.shape), dtype)


def _spectral_solve(f, lam2, layout: BoxLayout):
    dtype = f.dtype
    rhs = -f
    fr = _face_rows(layout, dtype)
    if fr is not None:
        rhs = rhs - fr
    x = rhs
    eig_axes = []
    plans = [_axis_plan(layout.kinds(c)) for c in range(layout.dim)]
    for c, (name, refl) in enumerate(plans):
        if name == "fft":
            continue
        if refl == "hi":
            x = jnp.concatenate([x, jnp.flip(x, c)], axis=c)
        elif refl == "lo":
            x = jnp.concatenate([jnp.flip(x, c), x], axis=c)
        x = _last(_dct if name == "dct" else _dst, x, c)
    per = [c for c, (name, _) in enumerate(plans) if name == "fft"]
    if per:
        x = jnp.fft.rfftn(x, axes=per)
    den = jnp.zeros((), dtype)
    for c, (name, refl) in enumerate(plans):
        n_eff = x.shape[c] if name != "fft" else layout.mesh[c]
        ev = _eigenvalues(name, n_eff, layout.spacing[c])
        if name == "fft" and c == per[-1]:
            ev = ev[: x.shape[c]]
        shp = [1] * layout.dim
        shp[c] = ev.size
        den = den + jnp.asarray(ev.reshape(shp), dtype)
    den = den - lam2
    if all(name in ("fft", "dct") for name, _ in plans):
        zero = den == 0
        x = jnp.where(zero, 0.0, x / jnp.where(zero, 1.0, den))
    else:
        x = x / den
    if per:
        x = jnp.fft.irfftn(x, s=[layout.mesh[c] for c in per], axes=per).astype(dtype)
    for c in reversed(range(layout.dim)):
        name, refl = plans[c]
        if name == "fft":
            continue
        x = _last(_idct if name == "dct" else _idst, x, c)
        n = layout.mesh[c]
        if refl == "hi":
            x = jax.lax.slice_in_dim(x, 0, n, axis=c)
        elif refl == "lo":
            x = jax.lax.slice_in_dim(x, n, 2 * n, axis=c)
    return x


# ------------------------------------------------------------------------------------------------
# free space: cell-integrated Green's function, zero-padded FFT convolution
# ------------------------------------------------------------------------------------------------
def _stable_log_sum(x, r):
    """log(x + r), r = |(x, y, z)| >= |x|, without cancellation for x < 0."""
    return np.where(x >= 0, np.log(np.abs(x) + r), np.log(np.maximum(r * r - x * x, 1e-300) / (r - x)))


def _prim3(x, y, z):
    """F with d^3 F / dx dy dz = 1 / r (the cube-potential antiderivative)."""
    r = np.sqrt(x * x + y * y + z * z)
    def at(a, b, c):
        return np.where(a == 0, 0.0, 0.5 * a * a * np.arctan(b * c / np.where(a == 0, 1.0, a * r)))
    return (y * z * _stable_log_sum(x, r) + x * z * _stable_log_sum(y, r) + x * y * _stable_log_sum(z, r)
            - at(x, y, z) - at(y, x, z) - at(z, x, y))


def _prim2(x, y):
    """F with d^2 F / dx dy = ln r."""
    r2 = x * x + y * y
    ax = np.where(x == 0, 0.0, x * x * np.arctan(y / np.where(x == 0, 1.0, x)))
    ay = np.where(y == 0, 0.0, y * y * np.arctan(x / np.where(y == 0, 1.0, y)))
    return 0.5 * (x * y * (np.log(r2) - 3.0) + ax + ay)


def _cell_integral_near(dim, spacing, counts):
    """Exact int_cell g(x_j - y) dy (numpy float64) for offsets j in [0, counts) per coordinate."""
    grids = np.meshgrid(*[np.arange(k, dtype=float) for k in counts], indexing="ij")
    acc = np.zeros(tuple(counts))
    if dim == 1:
        d = spacing[0]
        j = grids[0]
        return np.where(j == 0, -d * d / 8.0, -0.5 * d * d * j)
    for corner in np.ndindex(*([2] * dim)):
        sign = (-1.0) ** (dim - sum(corner))
        pts = [(g + (c - 0.5)) * d for g, c, d in zip(grids, corner, spacing)]
        acc = acc + sign * (_prim3(*pts) if dim == 3 else _prim2(*pts))
    return acc / (4.0 * math.pi) if dim == 3 else -acc / (2.0 * math.pi)


def _green_octant(layout: BoxLayout, lam, dtype):
    """G at offsets 0..n per coordinate (the first octant; G is even): point values d^D g beyond
    NEAR_CELLS, exact cell integrals within, plus the Helmholtz remainder (traced lam)."""
    dim = layout.dim
    counts = [n + 1 for n in layout.mesh]
    sp = layout.spacing
    vol = float(np.prod(sp))
    axes = [jnp.arange(k, dtype=dtype) * s for k, s in zip(counts, sp)]
    r2 = jnp.zeros((), dtype)
    for c, a in enumerate(axes):
        shp = [1] * dim
        shp[c] = a.size
        r2 = r2 + (a * a).reshape(shp)
    r2 = jnp.broadcast_to(r2, tuple(counts))
    pos = r2 > 0
    r = jnp.sqrt(jnp.where(pos, r2, 1.0))
    if dim == 3:
        g = jnp.where(pos, vol / (4.0 * math.pi * r), 0.0)
    elif dim == 2:
        g = jnp.where(pos, -vol * jnp.log(r) / (2.0 * math.pi), 0.0)
    else:
        g = -0.5 * vol * r * pos
    near = [min(NEAR_CELLS, k) for k in counts]
    exact = _cell_integral_near(dim, sp, near)
    g = g.at[tuple(slice(0, k) for k in near)].set(jnp.asarray(exact, dtype))
    if lam is not None:
        if dim == 3:
            rem = jnp.where(pos, jnp.expm1(-lam * r) / (4.0 * math.pi * r), -lam / (4.0 * math.pi))
        else:  # 1d: exp(-lam |x|)/(2 lam) + |x|/2, smooth through 0
            rs = jnp.where(pos, r, 0.0)
            rem = (jnp.exp(-lam * rs) - 1.0 + lam * rs) / (2.0 * lam) + 1.0 / (2.0 * lam)
        g = g + vol * rem
    return g


def _free_space_solve(f, lam, layout: BoxLayout):
    dtype = f.dtype
    dim = layout.dim
    g = _green_octant(layout, lam, dtype)
    for c, n in enumerate(layout.mesh):
        j = np.arange(2 * n)
        g = jnp.take(g, jnp.asarray(np.minimum(j, 2 * n - j)), axis=c)
    s = [2 * n for n in layout.mesh]
    axes = list(range(dim))
    fp = jnp.pad(f, [(0, n) for n in layout.mesh])
    phi = jnp.fft.irfftn(jnp.fft.rfftn(fp, axes=axes) * jnp.fft.rfftn(g, axes=axes), s=s, axes=axes)
    return phi[tuple(slice(0, n) for n in layout.mesh)].astype(dtype)


def solve_box(f, lam2, layout: BoxLayout, lam=None):
    """phi (mesh shape) with (L - lam2) phi = -f and the side conditions (see the module
    docstring). Open boxes use ``lam`` (>= 0, the screening constant itself; None for Poisson)."""
    if layout.open:
        return _free_space_solve(f, lam, layout)
    return _spectral_solve(f, lam2, layout)


def gradient(phi, layout: BoxLayout):
    """E_c = -d phi / dx_c (mesh shape each), second-order differences: central inside, ghost
    cells at Neumann / Dirichlet faces (a quadratic through the face value V), wrapped when
    periodic; all sides open: fourth-order central inside (phi is the cell-integrated Green's
    function's convolution, accurate beyond second order), one-sided second order at the sides."""
    out = []
    for c in range(layout.dim):
        d = layout.spacing[c]
        (klo, vlo), (khi, vhi) = layout.kinds(c)
        x = jnp.moveaxis(phi, c, 0)
        if klo == "periodic":
            diff = jnp.roll(x, -1, axis=0) - jnp.roll(x, 1, axis=0)
        else:
            inner = x[2:] - x[:-2]

            def edge(kind, v, a0, a1, a2, s):
                if kind == "dirichlet":
                    return s * (-4.0 / 3.0 * v + a0 + a1 / 3.0) * 2.0
                if kind == "neumann":
                    return s * (a1 - a0)
                return s * (-3.0 * a0 + 4.0 * a1 - a2)

            first = edge(klo, vlo, x[0], x[1], x[2], 1.0)
            last = edge(khi, vhi, x[-1], x[-2], x[-3], -1.0)
            if klo == "open" and x.shape[0] >= 5:
                # free space: phi is accurate to the cell integral's order, so the difference
                # is fourth order inside (8 (phi_{i+1} - phi_{i-1}) - (phi_{i+2} - phi_{i-2})) / 12
                inner = jnp.concatenate([inner[:1], (8.0 * inner[1:-1] - (x[4:] - x[:-4])) / 6.0, inner[-1:]],
                                        axis=0)
            diff = jnp.concatenate([first[None], inner, last[None]], axis=0)
        out.append(jnp.moveaxis(-diff / (2.0 * d), 0, c))
    return tuple(out)


# ------------------------------------------------------------------------------------------------
# stencils
# ------------------------------------------------------------------------------------------------
def _map_axis(idx, n, kinds):
    """Mapped index and per-point signs (charge, E normal, E tangential, phi sign, phi offset)."""
    (klo, vlo), (khi, vhi) = kinds
    if klo == "periodic":  # signs None: all +1, no offset
        return jnp.mod(idx, n), None, None, None, None, None
    below, above = idx < 0, idx > n - 1
    if klo == "open":
        return jnp.clip(idx, 0, n - 1), None, None, None, None, None
    mapped = jnp.clip(jnp.where(below, -idx - 1, jnp.where(above, 2 * n - 1 - idx, idx)), 0, n - 1)

    def signs(kind, v):
        return (-1.0, 1.0, -1.0, -1.0, 2.0 * v) if kind == "dirichlet" else (1.0, -1.0, 1.0, 1.0, 0.0)

    sl, sh = signs(klo, vlo), signs(khi, vhi)
    vals = tuple(jnp.where(below, a, jnp.where(above, b, c)) for a, b, c in zip(sl, sh, (1.0, 1.0, 1.0, 1.0, 0.0)))
    return (mapped,) + vals


def stencil_widths(layout: BoxLayout, support_radius: float) -> tuple:
    return tuple(2 * int(math.ceil(support_radius / d - 1e-12)) for d in layout.spacing)


def _sum_rows(x):
    """Sum over the stencil axis: unrolled row adds for small stencils (faster reverse mode on
    CPU), a reduction for large ones (compile time)."""
    if x.shape[0] > 32:
        return jnp.sum(x, axis=0)
    acc = x[0]
    for i in range(1, x.shape[0]):
        acc = acc + x[i]
    return acc


def stencil(points, layout: BoxLayout, widths, h, kernel, bilinear: bool):
    """Stencil-major arrays (S = prod widths, M points): flat indices, weights (sum 1 over S),
    charge signs, E signs per coordinate (tuple), phi signs, phi offsets (each sign / offset
    array None where every stencil point keeps +1 / 0: open and periodic sides)."""
    dim = layout.dim
    m = points.shape[0]
    dtype = points.dtype
    idx, off, maps = [], [], []
    for c in range(dim):
        lo = layout.boundary.box[c][0]
        d = layout.spacing[c]
        u = (points[:, c] - lo) / d - 0.5
        b = jnp.floor(jax.lax.stop_gradient(u)).astype(jnp.int32) - widths[c] // 2 + 1
        i = jnp.arange(widths[c], dtype=jnp.int32)[:, None] + b[None, :]
        idx.append(i)
        off.append((i.astype(dtype) - u[None, :]) * d)
        maps.append(_map_axis(i, layout.mesh[c], layout.kinds(c)))
    full = tuple(widths) + (m,)
    s_total = int(np.prod(widths))

    def expand(a, c):
        shp = [1] * dim + [m]
        shp[c] = widths[c]
        return jnp.broadcast_to(a.reshape(shp), full).reshape(s_total, m)

    if bilinear:
        w = None
        for c in range(dim):
            a = jnp.maximum(1.0 - jnp.abs(off[c] / layout.spacing[c]), 0.0)
            w = expand(a, c) if w is None else w * expand(a, c)
    else:
        k = get_kernel(kernel)
        hh = h[None, :] if jnp.ndim(h) else h
        r2 = None
        for c in range(dim):
            t = expand(off[c] * off[c], c)
            r2 = t if r2 is None else r2 + t
        q2 = r2 / (hh * hh)
        qd = jnp.where(q2 > 0, jnp.sqrt(jnp.where(q2 > 0, q2, 1.0)), 0.0)
        fk = k.f(qd, dim)
        w = fk / _sum_rows(fk)[None, :]
    strides = np.cumprod((1,) + tuple(layout.mesh[::-1]))[:-1][::-1]

    def prod(terms):  # product of the non-trivial (not None) sign factors, None if all trivial
        out = None
        for t in terms:
            if t is not None:
                out = t if out is None else out * t
        return out

    flat = None
    for c in range(dim):
        t = expand(maps[c][0] * int(strides[c]), c)
        flat = t if flat is None else flat + t
    qs = prod(expand(maps[c][1], c) if maps[c][1] is not None else None for c in range(dim))
    ps, po = None, None
    for c in range(dim):  # phi_image = s_c (previous) + o_c
        if maps[c][4] is None:
            continue
        sc, oc = expand(maps[c][4], c), expand(maps[c][5], c)
        ps, po = (sc, oc) if ps is None else (sc * ps, sc * po + oc)
    es = []
    for c in range(dim):
        es.append(prod(expand(maps[cc][2 if cc == c else 3], cc) if maps[cc][2] is not None else None
                       for cc in range(dim)))
    cast = lambda a: None if a is None else a.astype(dtype)
    return flat, w, cast(qs), tuple(cast(e) for e in es), cast(ps), cast(po)


def deposit_values(points, values, h, layout: BoxLayout, widths, kernel, st=None):
    """Mesh density (mesh shape): values (M,) spread with the kernel weights, per cell volume."""
    st = stencil(points, layout, widths, h, kernel, False) if st is None else st
    flat, w, qs = st[:3]
    n = int(np.prod(layout.mesh))
    amt = values[None, :] * w
    amt = (amt if qs is None else amt * qs).reshape(-1)
    cells = jnp.zeros((n,), amt.dtype).at[flat.reshape(-1)].add(amt, mode="promise_in_bounds")
    return cells.reshape(layout.shape) / float(np.prod(layout.spacing))


def gather(values, flat, w, sign=None, offset=None):
    """Stencil sums (M,): sum_s w (sign values[flat] + offset) (sign / offset None: 1 / 0)."""
    v = values.reshape(-1).at[flat].get(mode="promise_in_bounds")
    if sign is not None:
        v = v * sign
    if offset is not None:
        v = v + offset
    return _sum_rows(v * w)


def _pipeline(positions, charges, h, targets, target_h, *, layout, kernel, widths, twidths, bilinear, same=False):
    sp = stencil(positions, layout, widths, h, kernel, False)
    rho = deposit_values(positions, charges, h, layout, widths, kernel, st=sp)
    phi = solve_box(rho / EPS0, 0.0, layout)
    st = sp if same else stencil(targets, layout, twidths, target_h, kernel, bilinear)
    flat, w, _, es, ps, po = st
    grads = gradient(phi, layout)
    pot = gather(phi, flat, w, ps, po)
    e = jnp.stack([gather(g, flat, w, s) for g, s in zip(grads, es)], axis=1)
    return pot, e


_pipeline_jit = jax.jit(_pipeline, static_argnames=("layout", "kernel", "widths", "twidths", "bilinear", "same"))


# ------------------------------------------------------------------------------------------------
# validation and public API (called by jaxspark.field.mesh for boundaries this module handles)
# ------------------------------------------------------------------------------------------------
def _check_open_support(layout, points, hv, support, name):
    """Open boxes: every kernel support must lie inside the box (no mesh beyond it)."""
    p = concrete(points)
    if not layout.open or p is None or hv is None:
        return
    rad = support * np.broadcast_to(hv, (p.shape[0],))
    for c, (lo, hi) in enumerate(layout.boundary.box):
        bad = np.flatnonzero((p[:, c] - rad < lo) | (p[:, c] + rad > hi))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"{name}: open sides: the kernel support ({support:g} h) must lie inside the box (there is no mesh "
                f"beyond it); row {i} at {layout.boundary.coords[c]} = {float(p[i, c])!r} m with h = "
                f"{float(rad[i] / support)!r} m reaches outside [{lo!r}, {hi!r}]: enlarge the box by {support:g} h"
            )


def check_box_args(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels, name="positions"):
    """Validate and return (layout, kernel name, stencil widths)."""
    check_box_support(boundary)
    check_particles(positions, charges, kernel, h, mask, dim=_DIM[boundary.geometry],
                    geometry=boundary.geometry, kernels=kernels, name=name)
    boundary.check_mesh(mesh)
    layout = BoxLayout(boundary, tuple(int(m) for m in mesh))
    k = get_kernel(kernel)
    hv, hmax = smoothing_bound(boundary, mesh, h, h_max)
    widths = stencil_widths(layout, k.support * hmax)
    check_stencil(widths, layout.mesh, boundary.coords)
    boundary.check_contains(positions, name)
    _check_open_support(layout, positions, hv, k.support, name)
    return layout, k.name, widths


def _targets(targets, positions, layout, kname, target_h, h_max):
    t, tv, hm = check_targets(targets, jnp.result_type(positions, float), layout.dim, layout.boundary,
                              layout.mesh, target_h, h_max)
    if hm is None:
        return t, jnp.asarray(1.0, t.dtype), (2,) * layout.dim, True
    k = get_kernel(kname)
    _check_open_support(layout, targets, tv, k.support, "targets")
    return t, jnp.asarray(target_h, t.dtype), stencil_widths(layout, k.support * hm), False


def _run(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels, targets=None, target_h=None):
    layout, kname, widths = check_box_args(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels)
    dt = jnp.result_type(positions, float)
    pos = jnp.asarray(positions, dt)
    hh = jnp.asarray(h, dt)
    q = jnp.asarray(masked(charges, mask), dt)
    if targets is None:
        return _pipeline_jit(pos, q, hh, pos, hh, layout=layout, kernel=kname, widths=widths, twidths=widths,
                             bilinear=False, same=True)
    t, th, tw, bil = _targets(targets, positions, layout, kname, target_h, h_max)
    return _pipeline_jit(pos, q, hh, t, th, layout=layout, kernel=kname, widths=widths, twidths=tw, bilinear=bil)


def electric_field(positions, charges, *, boundary, mesh, kernel, h, h_max=None, mask=None, kernels=()):
    """E (N, D) [V/m] at the particles (see ``jaxspark.field.mesh.electric_field``)."""
    return _run(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels)[1]


def electric_potential(positions, charges, *, boundary, mesh, kernel, h, h_max=None, mask=None, kernels=()):
    return _run(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels)[0]


def field_at(targets, positions, charges, *, boundary, mesh, kernel, h, target_h=None, h_max=None, mask=None,
             kernels=()):
    return _run(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels, targets, target_h)[1]


def potential_at(targets, positions, charges, *, boundary, mesh, kernel, h, target_h=None, h_max=None, mask=None,
                 kernels=()):
    return _run(positions, charges, boundary, mesh, kernel, h, h_max, mask, kernels, targets, target_h)[0]


def _solve_entry(src, lam, layout):
    return solve_box(src, lam * lam, layout, lam=lam if layout.open else None)


def _solve_entry_poisson(src, layout):
    return solve_box(src, 0.0, layout)


_solve_jit = jax.jit(_solve_entry, static_argnums=(2,))
_solve_poisson_jit = jax.jit(_solve_entry_poisson, static_argnums=(1,))


def helmholtz_solve(source, lam, *, boundary: Boundary, mesh):
    """phi (mesh shape) with (lap - lam^2) phi = -source and the Boundary's side conditions."""
    check_box_support(boundary)
    boundary.check_mesh(mesh)
    layout = BoxLayout(boundary, tuple(int(m) for m in mesh))
    src = check_source(source, layout.shape, "cells per coordinate")
    lv = check_screening(lam)
    if layout.open and layout.dim == 2 and not (lv is not None and float(lv) == 0.0):
        raise ValueError("lam: the free-space Helmholtz solve is implemented in 1d and 3d only (2d needs K0); in 2d "
                         "use lam = 0 or Dirichlet / Neumann far sides")
    if lv is not None and float(lv) == 0.0:
        return _solve_poisson_jit(src, layout)
    return _solve_jit(src, jnp.asarray(lam, src.dtype), layout)


_deposit_jit = jax.jit(deposit_values, static_argnums=(3, 4, 5))


def deposit(positions, values, *, boundary, mesh, kernel, h, h_max=None, kernels=()):
    """Density on the mesh (mesh shape) [values / m^D]: each value spread with its kernel weights."""
    layout, kname, widths = check_box_args(positions, values, boundary, mesh, kernel, h, h_max, None, kernels)
    dt = jnp.result_type(positions, float)
    return _deposit_jit(jnp.asarray(positions, dt), jnp.asarray(values, dt), jnp.asarray(h, dt), layout, widths, kname)


def interpolate(values, points, *, boundary, mesh, kind="scalar", kernel=None, h=None, h_max=None):
    """Mesh values (mesh shape) at points (M, D): multilinear (kernel None) or kernel-weighted
    with h; kind "scalar" (even images) or "potential" (Dirichlet images 2V - phi)."""
    layout = BoxLayout(boundary, tuple(int(m) for m in mesh))
    pts = jnp.asarray(points)
    pts = pts.astype(jnp.result_type(pts, float))
    if kernel is None:
        widths, bil, hh = (2,) * layout.dim, True, jnp.asarray(1.0, pts.dtype)
    else:
        hv = concrete(h)
        hm = float(np.max(hv)) if hv is not None else float(h_max)
        widths, bil, hh = stencil_widths(layout, get_kernel(kernel).support * hm), False, jnp.asarray(h, pts.dtype)
    return _interp_jit(jnp.asarray(values), pts, hh, layout, widths, kernel, bil, kind == "potential")


def _interp(values, pts, hh, layout, widths, kernel, bil, potential):
    flat, w, _, _, ps, po = stencil(pts, layout, widths, hh, kernel, bil)
    return gather(values, flat, w, ps, po) if potential else gather(values, flat, w)


_interp_jit = jax.jit(_interp, static_argnums=(3, 4, 5, 6, 7))
