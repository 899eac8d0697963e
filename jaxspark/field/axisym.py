"""Ring charges for the axisymmetric geometry: complete elliptic integrals and ring kernels.

A particle at (a, z0) is a ring of charge Q [C] and radius a [m]. At (r, z), dz = z - z0,
d^2 = (r - a)^2 + dz^2, s^2 = (r + a)^2 + dz^2, m = 4 a r / s^2:

    phi = Q / (4 pi eps0) (2 / pi) K(m) / s                                            [V]
    E_z = Q / (4 pi eps0) (2 / pi) dz E(m) / (d^2 s)                                   [V/m]
    E_r = Q / (4 pi eps0) (1 / (pi r s)) [K(m) - (a^2 - r^2 + dz^2) E(m) / d^2]       [V/m]

K, E (scipy's parameter convention) come from a fixed-length arithmetic-geometric-mean loop fed
k' = d/s (pure jnp, differentiable, float32-accurate next to the ring). ``"plummer"`` lifts the
geometry, d^2 -> d^2 + L^2, s^2 -> s^2 + L^2: exactly the ring of Plummer points (custom JVP from
the closed-form second derivatives of phi). SPH kernels (form "kernel"): the ring of 3-D
kernel-softened points, jaxspark.field.ring_points (the bare ring beyond the support). The
paper's alpha form has no ring form here: refused.

Derivations and the limits of the lifted-ring softening: docs/internals/field.axisym.md.
"""

from __future__ import annotations

import math
from functools import partial
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp

from ..kernels import softened_charge
from . import ring_points

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "ellipke",
    "ellipk",
    "ellipe",
    "ring_potential",
    "ring_field",
    "agm_iterations",
    "agm_kg",
    "DG_SERIES",
]


def agm_iterations(dtype) -> int:
    """AGM steps for full accuracy: 8 reach 2e-15 (K) and 2e-14 (E, limited by K - m G near
    m = 1) for every k' >= 1e-15 in float64 (7 leave 1e-7); float32: 6 (2e-7 down to k' = 1e-7)."""
    return 6 if jnp.dtype(dtype).itemsize <= 4 else 8


@partial(jax.custom_jvp, nondiff_argnums=(2,))
def agm_kg(m, kc, n_iter: int):
    """K(m) and G(m) = (K(m) - E(m))/m by the AGM, given m and k' = sqrt(1 - m) separately.

    a_0 = 1, b_0 = k', a_{n+1} = (a_n + b_n)/2, b_{n+1} = sqrt(a_n b_n),
    c_{n+1} = c_n^2 / (4 a_{n+1}) (c_0^2 = m); K = pi / (2 a_inf),
    K - E = K sum_{n>=0} 2^(n-1) c_n^2.  With t_n = c_n^2 / m (t_1 = m / (16 a_1^2),
    t_{n+1} = t_n (t_n m) / (16 a_{n+1}^2)) no division by m appears, so G is regular at m = 0.
    """
    a = jnp.ones_like(kc)
    b = kc
    s = 0.5 * jnp.ones_like(kc)
    t = None
    for i in range(1, n_iter + 1):
        an = 0.5 * (a + b)
        b = jnp.sqrt(a * b)
        t = m / (16.0 * an * an) if i == 1 else t * (t * m) / (16.0 * an * an)
        s = s + (2.0 ** (i - 1)) * t
        a = an
    k = (0.5 * math.pi) / a
    return k, k * s


# Taylor coefficients of dG/dm about m = 0: G = pi/2 sum_{n>=1} c_n^2 (2n/(2n-1)) m^(n-1),
# c_n = binom(2n, n)/4^n (from the series of K and E); used below m = 0.25 where the closed form
# of dG/dm cancels.
_C2 = [(math.comb(2 * n, n) / 4.0**n) ** 2 for n in range(0, 40)]
DG_SERIES = [0.5 * math.pi * _C2[n] * (2 * n / (2 * n - 1)) * (n - 1) for n in range(2, 40)]  # m^(n-2)
_M_SERIES = 0.25


@agm_kg.defjvp
def _agm_kg_jvp(n_iter, primals, tangents):
    """Analytic derivatives instead of differentiating the AGM loop (cheaper to compile and run):
    dK/dm = (K - G)/(2 k'^2), dG/dm = (K - G (1 + k'^2))/(2 m k'^2) (series below m = 0.25).
    The tangent is taken from m (k' = sqrt(1 - m) must be consistent with m, as it is here)."""
    m, kc = primals
    dm, _ = tangents
    k, g = agm_kg(m, kc, n_iter)
    kc2 = kc * kc
    dk = (k - g) / (2.0 * kc2)
    dg = _dg_dm(m, kc2, k, g)
    return (k, g), (dk * dm, dg * dm)


def _dg_dm(m, kc2, k, g):
    """dG/dm = (K - G (1 + k'^2))/(2 m k'^2) from K, G and k'^2 = 1 - m; the Taylor series
    (DG_SERIES) below m = 0.25, where the closed form cancels."""
    big = m > _M_SERIES
    ms = jnp.where(big, m, 1.0)
    dg_closed = (k - g * (1.0 + kc2)) / (2.0 * ms * kc2)
    n_terms = 14 if jnp.dtype(jnp.result_type(m)).itemsize <= 4 else 28
    mm = jnp.where(big, 0.0, m)
    dg_series = jnp.zeros_like(mm)
    for c in reversed(DG_SERIES[:n_terms]):
        dg_series = dg_series * mm + c
    return jnp.where(big, dg_closed, dg_series)


def ellipke(m: Float[ArrayLike, "*s"], kc: Optional[Float[ArrayLike, "*s"]] = None,
            n_iter: int | None = None) -> tuple[Float[Array, "*s"], Float[Array, "*s"]]:
    """Complete elliptic integrals (K(m), E(m)), parameter m in [0, 1) (scipy convention).

    kc: optional complementary modulus sqrt(1 - m), better computed from geometry (k' = d/s)
    when m is close to 1. Pure jnp, differentiable (jax.grad follows the AGM loop).
    """
    m = jnp.asarray(m)
    if not jnp.issubdtype(m.dtype, jnp.floating):
        m = m.astype(jnp.result_type(float))
    kc = jnp.sqrt(jnp.maximum(1.0 - m, 0.0)) if kc is None else jnp.asarray(kc, m.dtype)
    n = agm_iterations(m.dtype) if n_iter is None else n_iter
    k, g = agm_kg(m, kc, n)
    return k, k - m * g


def ellipk(m: Float[ArrayLike, "*s"], kc: Optional[Float[ArrayLike, "*s"]] = None) -> Float[Array, "*s"]:
    """K(m) (see ellipke)."""
    return ellipke(m, kc)[0]


def ellipe(m: Float[ArrayLike, "*s"], kc: Optional[Float[ArrayLike, "*s"]] = None) -> Float[Array, "*s"]:
    """E(m) (see ellipke)."""
    return ellipke(m, kc)[1]


# --- lifts: eps2(u, v) and its partial derivatives ---------------------------------------------
def _kernel_lift(x2, h, kernel: str):
    """e(x^2) = h^2 exp(-2 P2(x/h)) - x^2 and de/d(x^2) (both 0 beyond the support)."""
    sc = softened_charge(kernel, 2)
    q2 = x2 / (h * h)
    inside = q2 < sc.support**2
    q2i = jnp.where(inside, q2, 0.0)
    w = jnp.exp(-2.0 * sc.potential(q2i, inside=True))  # (D_line / h)^2
    e = jnp.where(inside, h * h * (w - q2i), 0.0)
    de = jnp.where(inside, w * sc.field_factor(q2i, inside=True) - 1.0, 0.0)
    return e, de


def _lift(u, v, form: str, kernel, length):
    """eps2 and d eps2/du, d eps2/dv for a softening form (see module docstring)."""
    if form == "coulomb":
        z = jnp.zeros_like(u)
        return z, None, None
    if form == "alpha":
        raise ValueError("form: the alpha form has no ring form in axisym; use 'plummer' or 'kernel'")
    if form == "plummer":
        return jnp.broadcast_to(length * length, jnp.broadcast_shapes(jnp.shape(u), jnp.shape(length))), None, None
    if form == "kernel":
        eu, deu = _kernel_lift(u, length, kernel)
        ev, dev = _kernel_lift(v, length, kernel)
        return eu + ev, deu, dev
    if form == "capped":  # D2 = max(d^2, L^2), S2 = s^2 + (D2 - d^2): finite at d = 0
        cap2 = length * length
        inside = u < cap2
        return jnp.where(inside, cap2 - u, 0.0), jnp.where(inside, -1.0, 0.0), jnp.zeros_like(v)
    raise ValueError(f"form: unknown softening form {form!r}")


def _geometry(r, z, a, z0):
    dz = z - z0
    rm, rp = r - a, r + a
    return dz, rm, rp, rm * rm + dz * dz, rp * rp + dz * dz


def _lifted(r, a, u, v, form, kernel, length):
    eps2, eu, ev = _lift(u, v, form, kernel, length)
    d2 = u + eps2
    s2 = v + eps2
    valid = d2 > 0  # only the bare ring on its own wire fails this
    d2 = jnp.where(valid, d2, 1.0)
    s2 = jnp.where(valid, s2, 1.0)
    m = jnp.where(valid, 4.0 * a * r / s2, 0.0)
    kc = jnp.sqrt(d2 / s2)
    return valid, d2, s2, m, kc, eu, ev


def ring_potential(r: Float[ArrayLike, "*s"], z: Float[ArrayLike, "*s"], a: Float[ArrayLike, "*s"],
                   z0: Float[ArrayLike, "*s"], *, form: str = "coulomb", kernel: Optional[str] = None,
                   length: Float[ArrayLike, "*s"] = 0.0, n_iter: Optional[int] = None) -> Float[Array, "*s"]:
    """phi at (r, z) of a unit ring at (a, z0), in units of 1/(4 pi eps0): (2/pi) K(m)/S  [1/m].

    Broadcasts. With ``form="coulomb"`` a point on the ring's own wire gives 0 (skipped pair).
    """
    if form == "kernel":
        return ring_points.kernel_ring_potential(r, z, a, z0, kernel, length)
    dz, rm, rp, u, v = _geometry(r, z, a, z0)
    valid, d2, s2, m, kc, _, _ = _lifted(r, a, u, v, form, kernel, length)
    n = agm_iterations(jnp.result_type(d2)) if n_iter is None else n_iter
    k, _ = agm_kg(m, kc, n)
    return jnp.where(valid, (2.0 / math.pi) * k / jnp.sqrt(s2), 0.0)


def ring_field(r: Float[ArrayLike, "*s"], z: Float[ArrayLike, "*s"], a: Float[ArrayLike, "*s"],
               z0: Float[ArrayLike, "*s"], *, form: str = "coulomb", kernel: Optional[str] = None,
               length: Float[ArrayLike, "*s"] = 0.0, n_iter: Optional[int] = None
               ) -> tuple[Float[Array, "*s"], Float[Array, "*s"]]:
    """(E_r, E_z) at (r, z) of a unit ring at (a, z0), in units of 1/(4 pi eps0)  [1/m^2].

    Exactly -grad of ``ring_potential`` (lift derivatives included); E_r = 0 on the axis.
    Broadcasts; with ``form="coulomb"`` a point on the ring's own wire gives 0.
    Differentiable (jvp / grad / vmap): its derivatives are the closed-form second derivatives
    of the potential (:func:`_ring_field_jacobian`), so reverse mode keeps 5 Jacobian planes
    per pair block (7 when the length is differentiated) and its backward pass is a few
    multiply-adds per pair instead of the transpose of the AGM, the lifts and the chain rule
    (leader tip, n = 46: rollout gradient 5.1x -> 3.4x the forward time, docs/gradients.md). :func:`_ring_field_plain` is the same value,
    differentiated by JAX through its operations (the reference of the tests).
    """
    if form == "kernel":
        return ring_points.kernel_ring_field(r, z, a, z0, kernel, length)
    return _ring_field_cj(r, z, a, z0, length, form, kernel, n_iter)


def _ring_field_plain(r, z, a, z0, *, form: str = "coulomb", kernel=None, length=0.0, n_iter=None):
    """``ring_field`` without the custom derivative rule (JAX differentiates its operations)."""
    if form == "kernel":
        return ring_points.kernel_ring_field(r, z, a, z0, kernel, length)
    return _ring_field_value(r, z, a, z0, form, kernel, length, n_iter)[:2]


def _ring_field_value(r, z, a, z0, form, kernel, length, n_iter):
    """(E_r, E_z) and the intermediates the derivative rule reuses."""
    dz, rm, rp, u, v = _geometry(r, z, a, z0)
    valid, d2, s2, m, kc, eu, ev = _lifted(r, a, u, v, form, kernel, length)
    n = agm_iterations(jnp.result_type(d2)) if n_iter is None else n_iter
    k, g = agm_kg(m, kc, n)
    s = jnp.sqrt(s2)
    c = 2.0 / math.pi
    f_d = -(k - g) / (2.0 * d2 * s)  # dF/dD2
    f_s = -g / (2.0 * s2 * s)  # dF/dS2
    if eu is None:
        phi_u, phi_v = f_d, f_s
    else:
        phi_u = f_d * (1.0 + eu) + f_s * eu
        phi_v = f_d * ev + f_s * (1.0 + ev)
    er = -2.0 * c * (rm * phi_u + rp * phi_v)
    ez = -2.0 * c * dz * (phi_u + phi_v)
    out_r, out_z = jnp.where(valid, er, 0.0), jnp.where(valid, ez, 0.0)
    return out_r, out_z, dict(dz=dz, rm=rm, rp=rp, u=u, v=v, valid=valid, d2=d2, s2=s2, m=m,
                              kc=kc, eu=eu, ev=ev, k=k, g=g, s=s, f_d=f_d, f_s=f_s,
                              phi_u=phi_u, phi_v=phi_v)


def _kernel_lift_derivatives(x2, h, kernel: str):
    """Derivatives of the kernel lift e(x^2; h) = h^2 ê(q2), q2 = x^2/h^2, ê = w - q2
    (w = exp(-2 P2)): (e'' = d^2e/d(x^2)^2, de/dh, d e'/dh) with e' = ê' = w ff - 1,
    ê'' = w (ff^2 + dff/dq2) (dw/dq2 = ff w, ff the 2-D field factor); 0 beyond the support."""
    sc = softened_charge(kernel, 2)
    q2 = x2 / (h * h)
    inside = q2 < sc.support**2
    q2i = jnp.where(inside, q2, 0.0)
    w = jnp.exp(-2.0 * sc.potential(q2i, inside=True))
    ff, dff = jax.jvp(lambda t: sc.field_factor(t, inside=True), (q2i,), (jnp.ones_like(q2i),))
    e1 = w * ff - 1.0
    e2h = w * (ff * ff + dff)  # d ê' / d q2
    e_h = 2.0 * h * ((w - q2i) - q2i * e1)
    e1_h = -2.0 * q2i * e2h / h
    z = jnp.zeros_like(q2i)
    return (jnp.where(inside, e2h / (h * h), z), jnp.where(inside, e_h, z),
            jnp.where(inside, e1_h, z))


@partial(jax.custom_jvp, nondiff_argnums=(5, 6, 7))
def _ring_field_cj(r, z, a, z0, length, form, kernel, n_iter):
    return _ring_field_value(r, z, a, z0, form, kernel, length, n_iter)[:2]


def _ring_field_jacobian(r, z, a, z0, length, form, kernel, n_iter, need_length: bool):
    """(E_r, E_z) and their partial derivatives by r, a, z (= -d/dz0) and the length.

    phi(u, v) = c F(D2, S2), D2 = u + eps2, S2 = v + eps2 (u = d^2, v = s^2): with
    H = K - G, k'^2 = D2/S2 and dG/dm (``_dg_dm``),
      F_DD = (1.5 H / D2^2 - G_m / (S2 D2)) / (2 S),  F_DS = G_m / (2 S2^2 S),
      F_SS = (1.5 G - k'^2 G_m) / (2 S2^2 S)
    (from dK/dm = H/(2 k'^2), dm/dD2 = -1/S2, dm/dS2 = k'^2/S2); the lift enters through
    dD2/du = 1 + e'(u), dS2/du = e'(u) (and u <-> v) plus e'' and de/dL. Then E_r =
    -2c (rm phi_u + rp phi_v), E_z = -2c dz (phi_u + phi_v) differentiated with du/dr = 2 rm,
    dv/dr = 2 rp, du/da = -2 rm, dv/da = 2 rp, du/dz = dv/dz = 2 dz. d/dz E_r = d/dr E_z
    (E = -grad phi). Returns (er, ez, J), J = dict(rr, ra, rz, za, zz[, rl, zl]): J["ra"] =
    dE_r/da etc. ("rz" is both dE_r/dz and dE_z/dr; "rl", "zl": by the length)."""
    er, ez, t = _ring_field_value(r, z, a, z0, form, kernel, length, n_iter)
    c = 2.0 / math.pi
    k, g, s, s2, d2, kc = t["k"], t["g"], t["s"], t["s2"], t["d2"], t["kc"]
    kc2 = kc * kc
    # (see _materialize: each is computed once instead of inside every consumer)
    one = 1.0 + 0.0 * t["u"]
    gm = _materialize(_dg_dm(t["m"], kc2, k, g), one)
    inv_s2, inv_d2 = 1.0 / s2, 1.0 / d2
    half_s = 0.5 / s
    f_dd = half_s * (1.5 * (k - g) * inv_d2 * inv_d2 - gm * inv_s2 * inv_d2)
    f_ds = half_s * gm * inv_s2 * inv_s2
    f_ss = half_s * inv_s2 * inv_s2 * (1.5 * g - kc2 * gm)
    f_dd, f_ds, f_ss = (_materialize(x, one) for x in (f_dd, f_ds, f_ss))
    f_d, f_s, phi_u, phi_v = t["f_d"], t["f_s"], t["phi_u"], t["phi_v"]
    phi_ul = phi_vl = None
    if form in ("kernel", "capped"):
        if form == "kernel":
            lifts = (t["eu"], t["ev"]) + _kernel_lift_derivatives(t["u"], length, kernel) + \
                _kernel_lift_derivatives(t["v"], length, kernel)
        else:  # eps2 = max(L^2 - u, 0): e' = -[u < L^2], e'' = 0, de/dL = 2 L [u < L^2]
            z = jnp.zeros_like(t["u"])
            lifts = (t["eu"], z, z, -2.0 * length * t["eu"], z, z, z, z)
        eu1, ev1, eu2, eu_l, eu1_l, ev2, ev_l, ev1_l = (_materialize(x, one) for x in lifts)
        pu, pv = 1.0 + eu1, 1.0 + ev1
        fds = f_d + f_s
        phi_uu = f_dd * pu * pu + 2.0 * f_ds * pu * eu1 + f_ss * eu1 * eu1 + fds * eu2
        phi_vv = f_dd * ev1 * ev1 + 2.0 * f_ds * ev1 * pv + f_ss * pv * pv + fds * ev2
        phi_uv = f_dd * pu * ev1 + f_ds * (pu * pv + eu1 * ev1) + f_ss * eu1 * pv
        if need_length:
            e_l = eu_l + ev_l
            f_all = f_dd + 2.0 * f_ds + f_ss
            phi_ul = (f_all * eu1 + f_dd + f_ds) * e_l + fds * eu1_l
            phi_vl = (f_all * ev1 + f_ds + f_ss) * e_l + fds * ev1_l
    else:
        phi_uu, phi_uv, phi_vv = f_dd, f_ds, f_ss
        if need_length and form in ("alpha", "plummer"):  # eps2 = L^2
            e_l = 2.0 * length
            phi_ul = (f_dd + f_ds) * e_l
            phi_vl = (f_ds + f_ss) * e_l
    # materialise the second derivatives once: XLA:CPU otherwise re-fuses their ~300-op
    # expression into each of the Jacobian planes below (measured: 6x duplication)
    phi_u, phi_v, phi_uu, phi_uv, phi_vv = (_materialize(x, one) for x in
                                            (phi_u, phi_v, phi_uu, phi_uv, phi_vv))
    if phi_ul is not None:
        phi_ul, phi_vl = _materialize(phi_ul, one), _materialize(phi_vl, one)
    rm, rp, dz = t["rm"], t["rp"], t["dz"]
    pur = 2.0 * (phi_uu * rm + phi_uv * rp)  # d phi_u / dr
    pvr = 2.0 * (phi_uv * rm + phi_vv * rp)
    pua = 2.0 * (phi_uv * rp - phi_uu * rm)  # d phi_u / da
    pva = 2.0 * (phi_vv * rp - phi_uv * rm)
    puz = 2.0 * dz * (phi_uu + phi_uv)  # d phi_u / dz
    pvz = 2.0 * dz * (phi_uv + phi_vv)
    m2c = -2.0 * c
    valid = t["valid"]
    w = lambda x: jnp.where(valid, x, 0.0)  # noqa: E731
    J = dict(rr=w(m2c * (phi_u + phi_v + rm * pur + rp * pvr)),
             ra=w(m2c * (phi_v - phi_u + rm * pua + rp * pva)),
             rz=w(m2c * (rm * puz + rp * pvz)),
             za=w(m2c * dz * (pua + pva)),
             zz=w(m2c * (phi_u + phi_v + dz * (puz + pvz))))
    if phi_ul is not None:
        J["rl"] = w(m2c * (rm * phi_ul + rp * phi_vl))
        J["zl"] = w(m2c * dz * (phi_ul + phi_vl))
    return er, ez, J


def _materialize(x, one):
    """x itself, computed once: ``x / one`` with ``one`` = 1 + 0 u (never folded for floats).
    XLA:CPU has no multi-output loop fusion and duplicates cheap producers into every consumer
    fusion, but not through a floating division (an "expensive" op); jax.lax.optimization_barrier
    is removed before fusion there. Exact: x / 1 = x."""
    return x / one


def _is_zero(t) -> bool:
    return type(t) is jax.custom_derivatives.SymbolicZero


def _ring_field_jvp(form, kernel, n_iter, primals, tangents):
    """Tangent of (E_r, E_z): the Jacobian above applied to (dr, dz, da, dz0, dlength)."""
    r, z, a, z0, length = primals
    dr, dzt, da, dz0, dl = tangents
    need_l = not _is_zero(dl) and form != "coulomb"
    er, ez, J = _ring_field_jacobian(r, z, a, z0, length, form, kernel, n_iter, need_l)
    zero = jnp.zeros_like(er)
    t_r, t_z = zero, zero
    if not _is_zero(dr):
        t_r, t_z = t_r + J["rr"] * dr, t_z + J["rz"] * dr
    if not _is_zero(da):
        t_r, t_z = t_r + J["ra"] * da, t_z + J["za"] * da
    if not (_is_zero(dzt) and _is_zero(dz0)):
        dd = (0.0 if _is_zero(dzt) else dzt) - (0.0 if _is_zero(dz0) else dz0)
        t_r, t_z = t_r + J["rz"] * dd, t_z + J["zz"] * dd
    if need_l:
        t_r, t_z = t_r + J["rl"] * dl, t_z + J["zl"] * dl
    return (er, ez), (jnp.broadcast_to(t_r, er.shape), jnp.broadcast_to(t_z, ez.shape))


_ring_field_cj.defjvp(_ring_field_jvp, symbolic_zeros=True)
