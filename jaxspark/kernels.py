"""SPH kernels W(r, h) = sigma_d / h^d f(q), q = r / h, in 1, 2 and 3 dimensions.

| kernel        | f(q)                                                   | support | sigma_1 | sigma_2   | sigma_3     |
|---------------|--------------------------------------------------------|---------|---------|-----------|-------------|
| cubic (M4)    | 1 - 1.5 q^2 + 0.75 q^3 (q<1); 0.25 (2-q)^3 (1<=q<2)    | 2h      | 2/3     | 10/(7 pi) | 1/pi        |
| quintic (M6)  | (3-q)^5 - 6 (2-q)^5 + 15 (1-q)^5, terms where positive | 3h      | 1/120   | 7/(478pi) | 1/(120 pi)  |
| wendland_c2   | (1-q/2)^4 (2q+1)  [1-D: (1-q/2)^3 (1.5q+1)]            | 2h      | 5/8     | 7/(4 pi)  | 21/(16 pi)  |
| wendland_c4   | (1-q/2)^6 (35/12 q^2 + 3q + 1)  (2-D/3-D only)         | 2h      | --      | 9/(4 pi)  | 495/(256pi) |

Sources: Monaghan (1992, 2005) for the splines; Wendland (1995) / Dehnen & Aly (2012) for the
Wendland functions, written with support 2h. W has units m^-d; dW/dr m^-(d+1).
All functions are pure jnp, safe under jit / vmap / grad (no 0/0 at r = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp


def _pos(x):
    return jnp.maximum(x, 0.0)


# --- dimensionless shapes f(q) and their derivatives df/dq --------------------------------------
def _cubic_f(q, dim):
    return jnp.where(q < 1.0, 1.0 - 1.5 * q**2 + 0.75 * q**3, 0.25 * _pos(2.0 - q) ** 3)


def _cubic_df(q, dim):
    return jnp.where(q < 1.0, -3.0 * q + 2.25 * q**2, -0.75 * _pos(2.0 - q) ** 2)


def _quintic_f(q, dim):
    return _pos(3.0 - q) ** 5 - 6.0 * _pos(2.0 - q) ** 5 + 15.0 * _pos(1.0 - q) ** 5


def _quintic_df(q, dim):
    return -5.0 * (_pos(3.0 - q) ** 4 - 6.0 * _pos(2.0 - q) ** 4 + 15.0 * _pos(1.0 - q) ** 4)


def _wc2_f(q, dim):
    u = _pos(1.0 - 0.5 * q)
    if dim == 1:
        return u**3 * (1.5 * q + 1.0)
    return u**4 * (2.0 * q + 1.0)


def _wc2_df(q, dim):
    u = _pos(1.0 - 0.5 * q)
    if dim == 1:
        # d/dq [u^3 (1.5 q + 1)] = -1.5 u^2 (1.5 q + 1) + 1.5 u^3 = -3 q u^2
        return -3.0 * q * u**2
    # d/dq [u^4 (2q + 1)] = -2 u^3 (2q + 1) + 2 u^4 = -5 q u^3
    return -5.0 * q * u**3


def _wc4_f(q, dim):
    u = _pos(1.0 - 0.5 * q)
    return u**6 * (35.0 / 12.0 * q**2 + 3.0 * q + 1.0)


def _wc4_df(q, dim):
    u = _pos(1.0 - 0.5 * q)
    # -3 u^5 (35/12 q^2 + 3 q + 1) + u^6 (35/6 q + 3) = -(35/6) q u^5 (1 + q)... expanded:
    return -3.0 * u**5 * (35.0 / 12.0 * q**2 + 3.0 * q + 1.0) + u**6 * (35.0 / 6.0 * q + 3.0)


@dataclass(frozen=True)
class Kernel:
    """An SPH kernel: hashable static data, closed over by jit.

    ``support`` is the support radius in units of h (W = 0 for r >= support * h).
    """

    name: str
    support: float
    sigma: tuple  # normalisation for dim 1, 2, 3 (None where not defined)
    _f: object
    _df: object

    def _sigma(self, dim: int) -> float:
        if dim not in (1, 2, 3) or self.sigma[dim - 1] is None:
            raise ValueError(f"kernel {self.name!r}: dimension {dim!r} not supported")
        return self.sigma[dim - 1]

    def f(self, q, dim: int = 3):
        """Dimensionless shape f(q)."""
        return self._f(q, dim)

    def df(self, q, dim: int = 3):
        """df/dq."""
        return self._df(q, dim)

    def w(self, r, h, dim: int = 3):
        """W(r, h) = sigma_d / h^d f(r/h)  [m^-d]."""
        s = self._sigma(dim)
        return s / h**dim * self._f(r / h, dim)

    def dw_dr(self, r, h, dim: int = 3):
        """dW/dr = sigma_d / h^(d+1) f'(r/h)  [m^-(d+1)]."""
        s = self._sigma(dim)
        return s / h ** (dim + 1) * self._df(r / h, dim)

    def dw_dh(self, r, h, dim: int = 3):
        """dW/dh = -sigma_d / h^(d+1) (d f(q) + q f'(q))  [m^-(d+1)] (for grad-h terms)."""
        s = self._sigma(dim)
        q = r / h
        return -s / h ** (dim + 1) * (dim * self._f(q, dim) + q * self._df(q, dim))

    def grad_w(self, dx, h, dim: int | None = None):
        """grad_x W(|dx|, h) = dW/dr dx/|dx|, dx (..., d)  [m^-(d+1)]; 0 at dx = 0.

        f'(q)/q is finite at q -> 0 for every kernel here (f'(0) = 0), computed with a
        double-where so reverse mode stays finite too.
        """
        d = dx.shape[-1] if dim is None else dim
        r2 = jnp.sum(dx * dx, axis=-1)
        safe = r2 > 0
        r = jnp.sqrt(jnp.where(safe, r2, 1.0))
        g = jnp.where(safe, self.dw_dr(r, h, d) / r, 0.0)
        return g[..., None] * dx

    def radius(self, h):
        """Support radius support * h  [m]."""
        return self.support * h


CUBIC = Kernel("cubic", 2.0, (2.0 / 3.0, 10.0 / (7.0 * math.pi), 1.0 / math.pi), _cubic_f, _cubic_df)
QUINTIC = Kernel(
    "quintic", 3.0, (1.0 / 120.0, 7.0 / (478.0 * math.pi), 1.0 / (120.0 * math.pi)), _quintic_f, _quintic_df
)
WENDLAND_C2 = Kernel(
    "wendland_c2", 2.0, (5.0 / 8.0, 7.0 / (4.0 * math.pi), 21.0 / (16.0 * math.pi)), _wc2_f, _wc2_df
)
WENDLAND_C4 = Kernel(
    "wendland_c4", 2.0, (None, 9.0 / (4.0 * math.pi), 495.0 / (256.0 * math.pi)), _wc4_f, _wc4_df
)

KERNELS: dict[str, Kernel] = {k.name: k for k in (CUBIC, QUINTIC, WENDLAND_C2, WENDLAND_C4)}


def get_kernel(kernel) -> Kernel:
    """A Kernel from its name (or itself); ValueError listing the known names otherwise."""
    if isinstance(kernel, Kernel):
        return kernel
    if isinstance(kernel, str) and kernel in KERNELS:
        return KERNELS[kernel]
    raise ValueError(f"kernel: unknown value {kernel!r}; expected one of {sorted(KERNELS)}")


# =================================================================================================
# Softened charges: a point charge (3-D) or a line charge (2-D) smeared over the kernel.
#
# A charge Q spread with density Q W(r, h) (W the d-dimensional kernel) has, by Gauss's law,
# the radial field of the enclosed charge Q M(q), q = r/h, M(q) = S_d sigma_d int_0^q f(u) u^(d-1) du
# (S_3 = 4 pi, S_2 = 2 pi; M = 1 beyond the support):
#     3-D:  E = Q M(q) / (4 pi eps0 r^2) r_hat = Q / (4 pi eps0 h^3) [M(q)/q^3] r_vec
#           phi = Q / (4 pi eps0 h) P(q),      P(q) = int_q^inf M(u)/u^2 du   (= 1/q beyond)
#     2-D:  E = lam M(q) / (2 pi eps0 r) r_hat = lam / (2 pi eps0 h^2) [M(q)/q^2] r_vec
#           phi = lam / (2 pi eps0) [P(q) - ln(h / 1 m)],  P(q) = -ln q + int_q^qs (...)  (= -ln q beyond)
# Exactly Coulomb beyond the support (q >= support). The kernel shapes f are piecewise polynomials,
# so M, M/q^d and P are piecewise Laurent polynomials (plus a log term in 2-D), derived here once at
# import, exactly, by numpy polynomial integration (no tabulation). For the cubic spline in 3-D this
# reproduces Monaghan & Lattanzio (1985) / Price & Monaghan (2007): M/q^3 = 4/3 - 6/5 q^2 + 1/2 q^3
# (q < 1), P(q) = 7/5 - 2/3 q^2 + 3/10 q^4 - 1/10 q^5 (q < 1) (electrostatic sign: P > 0).
# Inside the first piece every function is an ordinary polynomial evaluated in q^2 = r^2/h^2 plus
# q * (odd part) with a double-where sqrt, so it is finite with finite gradients at q = 0.
# =================================================================================================
import numpy as _np
from numpy.polynomial import Polynomial as _Poly


def kernel_pieces(name: str, dim: int):
    """Breakpoints (0, b1, ..., support) and the polynomial f(q) on each piece."""
    q = _Poly([0.0, 1.0])
    one = _Poly([1.0])
    if name == "cubic":
        return (0.0, 1.0, 2.0), (_Poly([1.0, 0.0, -1.5, 0.75]), 0.25 * (2.0 * one - q) ** 3)
    if name == "quintic":
        a, b, c = (3.0 * one - q) ** 5, (2.0 * one - q) ** 5, (one - q) ** 5
        return (0.0, 1.0, 2.0, 3.0), (a - 6.0 * b + 15.0 * c, a - 6.0 * b, a)
    if name == "wendland_c2":
        u = one - 0.5 * q
        return (0.0, 2.0), ((u**3 * (1.5 * q + one)) if dim == 1 else (u**4 * (2.0 * q + one)),)
    if name == "wendland_c4":
        u = one - 0.5 * q
        return (0.0, 2.0), (u**6 * (35.0 / 12.0 * q**2 + 3.0 * q + one),)
    raise ValueError(f"kernel: unknown value {name!r}; expected one of {sorted(KERNELS)}")


@dataclass(frozen=True)
class _Laurent:
    """sum_i coefs[i] q^(pmin + i) + log_coef ln q  (static, hashable)."""

    pmin: int
    coefs: tuple
    log_coef: float = 0.0

    def __call__(self, q: float) -> float:  # numpy evaluation, used at build time
        v = sum(c * q ** (self.pmin + i) for i, c in enumerate(self.coefs))
        return v + (self.log_coef * math.log(q) if self.log_coef else 0.0)


def _laurent_from_poly(p: _Poly, shift: int) -> _Laurent:
    """p(q) * q^shift as a Laurent polynomial, dropping exact leading zeros."""
    c = list(p.coef)
    k = 0
    while k < len(c) - 1 and c[k] == 0.0:
        k += 1
    return _Laurent(shift + k, tuple(float(x) for x in c[k:]))


def _laurent_antiderivative(f: _Laurent) -> _Laurent:
    """Termwise antiderivative; q^-1 goes to the log term (requires f.log_coef == 0)."""
    assert f.log_coef == 0.0
    powers = [f.pmin + i for i in range(len(f.coefs))]
    out = {}
    log_coef = 0.0
    for p, c in zip(powers, f.coefs):
        if p == -1:
            log_coef += c
        else:
            out[p + 1] = out.get(p + 1, 0.0) + c / (p + 1)
    lo, hi = min(out), max(out)
    return _Laurent(lo, tuple(out.get(p, 0.0) for p in range(lo, hi + 1)), log_coef)


def _laurent_add_const(f: _Laurent, c: float) -> _Laurent:
    pw = {f.pmin + i: v for i, v in enumerate(f.coefs)}
    pw[0] = pw.get(0, 0.0) + c
    lo, hi = min(pw), max(pw)
    return _Laurent(lo, tuple(pw.get(p, 0.0) for p in range(lo, hi + 1)), f.log_coef)


def _laurent_scale(f: _Laurent, s: float) -> _Laurent:
    return _Laurent(f.pmin, tuple(s * c for c in f.coefs), s * f.log_coef)


@dataclass(frozen=True)
class SoftenedCharge:
    """A unit point (dim 3) or line (dim 2) charge smeared over an SPH kernel; dimensionless.

    All methods take ``q2 = r^2 / h^2`` (so no sqrt is needed at r = 0) and broadcast:
      ``enclosed(q2)``      M(q), the charge fraction inside radius r (1 beyond the support)
      ``field_factor(q2)``  M(q) / q^dim  -> field E = C Q h^-dim * field_factor * r_vec
                            (C = 1/(4 pi eps0) in 3-D, 1/(2 pi eps0) in 2-D); = q^-dim beyond
      ``potential(q2)``     P(q): phi = C Q P / h in 3-D (P = 1/q beyond);
                            phi = C lam (P - ln h) in 2-D with a 1 m reference (P = -ln q beyond)
    """

    kernel: str
    dim: int
    breaks: tuple  # (0, b1, ..., support)
    mass: tuple  # _Laurent per piece
    force: tuple
    pot: tuple

    @property
    def support(self) -> float:
        return self.breaks[-1]

    def _eval(self, pieces, q2, beyond, inside: bool = False):
        q2 = jnp.asarray(q2)
        pos = q2 > 0
        y = jax.lax.rsqrt(jnp.where(pos, q2, 1.0))  # 1/q: one rsqrt, no divisions below
        q = jnp.where(pos, q2 * y, 0.0)
        # first piece: polynomial in q2 plus q * polynomial in q2 (finite gradients at 0)
        first = pieces[0]
        assert first.pmin >= 0 and first.log_coef == 0.0
        c = (0.0,) * first.pmin + first.coefs
        assert len(c) < 2 or c[1] == 0.0, "a linear term would have an infinite gradient at q = 0"
        out_inner = horner(c[0::2], q2)
        if len(c) > 1:
            out_inner = out_inner + q * horner(c[1::2], q2)
        # outer pieces and the Coulomb tail, each with q clamped into its own range
        # (where, not maximum: the tie-gradient of maximum is 1/2)
        vals = []
        for k, piece in enumerate(pieces[1:], start=1):
            b = self.breaks[k]
            on = q >= b
            vals.append(laurent_value(piece, jnp.where(on, q, b), jnp.where(on, y, 1.0 / b)))
        if inside:  # caller guarantees q < support: the last piece is not cut off (no tail)
            out = vals[-1] if vals else out_inner
            for k in range(len(pieces) - 2, 0, -1):
                out = jnp.where(q < self.breaks[k + 1], vals[k - 1], out)
        else:
            on = q >= self.support
            out = beyond(jnp.where(on, q, self.support), jnp.where(on, y, 1.0 / self.support))
            for k in range(len(pieces) - 1, 0, -1):
                out = jnp.where(q < self.breaks[k + 1], vals[k - 1], out)
        return jnp.where(q < self.breaks[1], out_inner, out)

    # ``inside=True``: the caller guarantees q < support (values beyond are then meaningless);
    # skips the Coulomb tail, e.g. a log, when the result is masked outside anyway.
    def enclosed(self, q2, inside: bool = False):
        return self._eval(self.mass, q2, lambda q, y: jnp.ones_like(q), inside)

    def field_factor(self, q2, inside: bool = False):
        return self._eval(self.force, q2, lambda q, y: y**self.dim, inside)

    def potential(self, q2, inside: bool = False):
        if self.dim == 3:
            return self._eval(self.pot, q2, lambda q, y: y, inside)
        return self._eval(self.pot, q2, lambda q, y: -jnp.log(q), inside)


def horner(coefs, x):
    """sum_i coefs[i] x^i by Horner's rule (coefs static floats)."""
    v = jnp.full_like(x, coefs[-1])
    for a in reversed(coefs[:-1]):
        v = v * x + a
    return v


def laurent_value(f: _Laurent, q, y):
    """f at q (> 0) with y = 1/q supplied for the negative powers."""
    v = horner(f.coefs, q)
    if f.pmin > 0:
        v = v * q**f.pmin
    elif f.pmin < 0:
        v = v * y ** (-f.pmin)
    if f.log_coef:
        v = v + f.log_coef * jnp.log(q)
    return v


SOFTENED_KERNELS = ("cubic", "quintic", "wendland_c2", "wendland_c4")
_SOFTENED_CACHE: dict = {}


def softened_charge(kernel, dim: int = 3) -> SoftenedCharge:
    """The softened-charge functions of ``kernel`` in ``dim`` = 3 (point) or 2 (line); cached.

    Derived exactly from the kernel's piecewise polynomial (see the section comment above).
    """
    name = get_kernel(kernel).name
    if dim not in (2, 3):
        raise ValueError(f"dim: softened charges exist for dim 2 (lines) or 3 (points), got {dim!r}")
    key = (name, dim)
    if key in _SOFTENED_CACHE:
        return _SOFTENED_CACHE[key]
    k = KERNELS[name]
    breaks, fs = kernel_pieces(name, dim)
    sd = k._sigma(dim) * (4.0 * math.pi if dim == 3 else 2.0 * math.pi)
    qv = _Poly([0.0, 1.0])
    mass_polys, m_lo = [], 0.0
    for lo, f in zip(breaks[:-1], fs):
        dens = sd * f * qv ** (dim - 1)
        mp = dens.integ(lbnd=lo) + m_lo
        mass_polys.append(mp)
        m_lo = float(mp(breaks[breaks.index(lo) + 1]))
    if abs(m_lo - 1.0) > 1e-12:
        raise AssertionError(f"kernel {name!r} in {dim}-D encloses {m_lo!r}, not 1")
    mass = tuple(_laurent_from_poly(mp, 0) for mp in mass_polys)
    force = tuple(_laurent_from_poly(mp, -dim) for mp in mass_polys)
    # potential: P(q) = P(hi) + A(hi) - A(q), A the antiderivative of M(u)/u^(dim-1); P(qs) = tail
    qs = breaks[-1]
    p_hi = 1.0 / qs if dim == 3 else -math.log(qs)
    pots = [None] * len(mass_polys)
    for i in range(len(mass_polys) - 1, -1, -1):
        hi = breaks[i + 1]
        anti = _laurent_antiderivative(_laurent_from_poly(mass_polys[i], -(dim - 1)))
        pots[i] = _laurent_add_const(_laurent_scale(anti, -1.0), p_hi + anti(hi))
        p_hi = pots[i](breaks[i]) if breaks[i] > 0 else None
    out = SoftenedCharge(name, dim, tuple(float(b) for b in breaks), mass, force, tuple(pots))
    _SOFTENED_CACHE[key] = out
    return out
