"""Chemistry over one transport step, per particle: dn/dt = S(n; E, N, T) held at fixed E, N, T.

``integrate(mechanism, densities (P, S) m^-3, E_abs (P,) V/m, N_gas (P,) m^-3, T_gas (P,) K, dt s,
params)`` solves P small independent systems and returns the densities after dt (internal units
1e18 m^-3 and 1 ns). Methods:

- ``"rosenbrock"`` (default): fixed-substep ROS2 (Verwer et al. 1999) as a W-method with the
  Jacobian of the stiff (consuming) reactions only; second order, L-stable on the stiff part.
- ``"exponential"``: exponential Rosenbrock–Euler, y <- y + h phi1(h J) f(y); exact for linear
  mechanisms, second order otherwise.
- ``"kvaerno5"`` / ``"kencarp"``: diffrax ESDIRK 5(4) / KenCarp5 IMEX with a PID controller.
- ``"euler"``: explicit, fixed substeps (kept for the stability study).

Contract: charge is conserved to round-off on the fixed-substep paths (z^T A = 0), to the solver
tolerance on the diffrax ones; ``clip=True`` clips unsigned species at 0 after a substep (it does
not fire in the documented substep range); ``return_amounts=True`` also returns the per-reaction
amounts xi (P, R) m^-3 with n(dt) - n(0) = xi @ stoichiometry.T. Diffrax tolerances are in
internal units (atol 1e-12 = 1e6 m^-3; keep atol >~ 1e-16 x the largest internal density).

Substep rules, stability limits and the derivations: docs/internals/chemistry.integrate.md.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .mechanism import DENSITY_UNIT, TIME_UNIT, Mechanism, make_conditions

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import ArrayLike, Float

METHODS = ("rosenbrock", "exponential", "kvaerno5", "kencarp", "euler")
ROS2_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)

_DEFAULT_SUBSTEPS = {"rosenbrock": 8, "exponential": 4, "euler": 100}


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _default_tols(dtype):
    if dtype == jnp.float64:
        return 1e-8, 1e-12
    return 1e-4, 1e-8


def integrate(
    mechanism: Mechanism,
    densities: Float[ArrayLike, "p species"],
    E_abs: Float[ArrayLike, ""] | Float[ArrayLike, " p"],
    N_gas: Float[ArrayLike, ""] | Float[ArrayLike, " p"],
    T_gas: Float[ArrayLike, ""] | Float[ArrayLike, " p"],
    dt: Float[ArrayLike, ""] | Float[ArrayLike, " p"],
    params=None,
    *,
    method: str = "rosenbrock",
    T_e: Optional[Float[ArrayLike, ""] | Float[ArrayLike, " p"]] = None,
    substeps: Optional[int] = None,
    rtol: Optional[float] = None,
    atol: Optional[float] = None,
    max_steps: int = 4096,
    return_amounts: bool = False,
    jacobian: str = "split",
    clip: bool = True,
    adjoint=None,
    throw: bool = True,
    return_stats: bool = False,
):
    """Advance per-particle chemistry by ``dt`` (s) at fixed |E| (V/m), N (m^-3), T (K).

    densities (P, S) m^-3 in ``mechanism.species_names`` order; E_abs, N_gas, T_gas, T_e and
    dt: scalars or (P,); params: log-multiplier dict (leaves () or (P,)) or None.
    method: "rosenbrock" (``substeps``, ``jacobian`` "split" | "full", ``clip``),
    "kvaerno5" / "kencarp" (``rtol``, ``atol`` in internal units of 1e18 m^-3 -- default
    1e-8 / 1e-12 in float64, 1e-4 / 1e-8 in float32 -- ``max_steps``, ``adjoint``, ``throw``),
    "euler" (``substeps``). Returns densities (P, S) m^-3, plus amounts (P, R) m^-3 if
    ``return_amounts``, plus {"num_steps": (P,)} if ``return_stats`` (diffrax paths).
    """
    if not isinstance(mechanism, Mechanism):
        raise ValueError(f"mechanism: expected a jaxspark.chemistry.Mechanism, got {type(mechanism).__name__}")
    if method not in METHODS:
        raise ValueError(f"method: unknown {method!r}; expected one of {METHODS}")
    if jacobian not in ("split", "full"):
        raise ValueError(f"jacobian: expected 'split' or 'full', got {jacobian!r}")
    n = jnp.asarray(densities)
    if not jnp.issubdtype(n.dtype, jnp.floating):
        n = n.astype(jnp.result_type(float))
    dtype = n.dtype
    S, R = mechanism.n_species, mechanism.n_reactions
    if n.ndim != 2 or n.shape[1] != S:
        raise ValueError(f"densities: expected shape (P, {S}) for species "
                         f"{mechanism.species_names}, got {n.shape}")
    P = n.shape[0]
    if substeps is None:
        substeps = _DEFAULT_SUBSTEPS.get(method, 1)
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps: expected an integer >= 1, got {substeps!r}")

    def per_particle(name, x):
        x = jnp.asarray(x, dtype)
        if x.ndim == 0:
            return jnp.broadcast_to(x, (P,))
        if x.shape != (P,):
            raise ValueError(f"{name}: expected a scalar or shape ({P},), got {x.shape}")
        return x

    E = per_particle("E_abs", E_abs)
    N = per_particle("N_gas", N_gas)
    T = per_particle("T_gas", T_gas)
    Te = None if T_e is None else per_particle("T_e", T_e)
    dt_p = per_particle("dt", dt)

    if _is_concrete(n) and _is_concrete(dt_p) and _is_concrete(N) and _is_concrete(T):
        nn = np.asarray(n)
        unsigned = ~mechanism.signed
        if not np.all(np.isfinite(nn)):
            p = int(np.argwhere(~np.isfinite(nn))[0][0])
            raise ValueError(f"densities: non-finite value at particle {p}: {nn[p]}")
        if unsigned.any() and np.any(nn[:, unsigned] < 0):
            p, s = np.argwhere(nn[:, unsigned] < 0)[0]
            sname = [nm for nm, u in zip(mechanism.species_names, unsigned) if u][int(s)]
            raise ValueError(f"densities: species {sname!r} at particle {int(p)} is "
                             f"{float(nn[p, unsigned][s])!r} m^-3; densities must be >= 0")
        hh = np.asarray(dt_p)
        if not np.all(np.isfinite(hh)) or np.any(hh < 0):
            raise ValueError(f"dt: must be finite and >= 0 s, got {np.asarray(dt)!r}")
        if np.any(np.asarray(N) <= 0) or np.any(np.asarray(T) <= 0):
            raise ValueError("N_gas and T_gas must be > 0 (m^-3, K)")

    if S == 0 or R == 0:  # nothing to integrate: no chemistry is traced at all
        out = (n,)
        if return_amounts:
            out += (jnp.zeros((P, R), dtype),)
        if return_stats:
            out += ({"num_steps": jnp.zeros((P,), jnp.int32)},)
        return out[0] if len(out) == 1 else out

    y0 = n / DENSITY_UNIT
    h = dt_p / TIME_UNIT

    cond = make_conditions(E, N, T, Te)
    logm = mechanism.log_multipliers(params, dtype)
    logm = jnp.broadcast_to(logm, (P, R)) if logm.ndim <= 2 else logm
    k = mechanism.scaled_coefficients(cond, logm)  # (P, R)

    if method in ("rosenbrock", "exponential", "euler"):
        fn = _fixed_step_solver(mechanism, method, int(substeps), jacobian, clip, return_amounts)
        y, xi = fn(y0, k, h)
        stats = {"num_steps": jnp.full((P,), int(substeps), jnp.int32)}
    else:
        rt, at = _default_tols(dtype)
        rt = rt if rtol is None else float(rtol)
        at = at if atol is None else float(atol)
        fn = _diffrax_solver(mechanism, method, rt, at, int(max_steps), return_amounts,
                             adjoint, throw)
        y, xi, nsteps = jax.vmap(fn)(y0, k, h)
        stats = {"num_steps": nsteps}
    out = (y * DENSITY_UNIT,)
    if return_amounts:
        out += (xi * DENSITY_UNIT,)
    if return_stats:
        out += (stats,)
    return out[0] if len(out) == 1 else out


def recommended_substeps(mechanism: Mechanism, E_max: Float[ArrayLike, "*s"], N_gas: float, dt: float, *,
                         method: str = "rosenbrock", T_gas: float = 300.0, target: Optional[float] = None, max_substeps: int = 4096) -> int:
    """Host helper: a static substep count for the fixed-substep paths, from the fastest
    growth (non-stiff) first-order frequency nu at |E| = E_max: ceil(nu dt / target), with
    target 0.1 for "rosenbrock" / "euler" (ROS2's growth error per substep is ~ z^3/6) and 3.0
    for "exponential" (exact for the linear terms; the bound only guards against over-shooting
    a recombination-limited growth inside one substep). Returns an int in [1, max_substeps]."""
    if target is None:
        target = 3.0 if method == "exponential" else 0.1
    if not target > 0:
        raise ValueError(f"target: expected > 0, got {target!r}")
    E_max = np.atleast_1d(np.asarray(E_max, float))
    cond = make_conditions(jnp.asarray(E_max), jnp.asarray(N_gas, float), jnp.asarray(T_gas, float))
    k = np.asarray(mechanism.scaled_coefficients(cond, jnp.zeros((mechanism.n_reactions,))))
    growth = [j for j, (q, imp) in enumerate(zip(mechanism.orders, mechanism.implicit_mask))
              if q == 1 and not imp]
    if not growth:
        return 1
    nu = float(np.max(k[..., growth])) / TIME_UNIT
    n = int(np.ceil(nu * float(np.max(dt)) / target))
    return int(min(max(n, 1), max_substeps))


# --- fixed-substep paths (batched: y (P, S), k (P, R), h (P,)) ------------------------------
def _fixed_step_solver(mech: Mechanism, method, nsub, jacobian, clip, amounts):
    S, R = mech.n_species, mech.n_reactions
    nu = mech.stoichiometry  # (S, R)
    mask_imp = mech.implicit_mask if jacobian == "split" else np.ones(R, bool)
    signed = mech.signed

    def solve(y0, k, htot):
        dtype = y0.dtype
        P = y0.shape[0]
        nuT = jnp.asarray(nu.T, dtype)  # (R, S)
        mimp = jnp.asarray(mask_imp, dtype)
        hsub = (htot / nsub)[:, None]  # (P, 1)

        def rates(y):  # (P, S) -> (P, R)
            return mech.scaled_rates(y, k)

        # per-particle Jacobian d r / d y: (P, R, S), mass action written out
        jac = mech.scaled_rate_jacobian

        def do_clip(y):
            if not clip or signed.all():
                return y
            return jnp.where(jnp.asarray(signed), y, jnp.maximum(y, 0.0))

        def euler_step(carry, _):
            y, xi = carry
            r = rates(y)
            return (y + hsub * (r @ nuT), xi + hsub * r), None

        def ros2_step(carry, _):
            y, xi = carry
            g = ROS2_GAMMA * hsub
            r0 = rates(y)
            f0 = r0 @ nuT
            Rimp = jac(y, k) * mimp[None, :, None]  # (P, R, S)
            A = jnp.einsum("sr,prt->pst", nuT.T, Rimp)  # (P, S, S)
            W = jnp.eye(S, dtype=dtype)[None] - g[:, :, None] * A
            k1 = _solve_small(W, f0)
            r1 = rates(y + hsub * k1)
            k2 = _solve_small(W, r1 @ nuT - 2.0 * k1)
            y_new = y + hsub * (1.5 * k1 + 0.5 * k2)
            if amounts:
                K1 = r0 + g * jnp.einsum("prs,ps->pr", Rimp, k1)
                K2 = r1 - 2.0 * K1 + g * jnp.einsum("prs,ps->pr", Rimp, k2)
                xi = xi + hsub * (1.5 * K1 + 0.5 * K2)
            return (do_clip(y_new), xi), None

        def exp_step(carry, _):
            y, xi = carry
            r0 = rates(y)
            f0 = r0 @ nuT
            Ry = jac(y, k)  # (P, R, S)
            J = jnp.einsum("sr,prt->pst", nuT.T, Ry)
            # b = h f / c with c ~ |y|, so that ||b|| ~ ||h J|| and b does not set the scaling
            c = jnp.maximum(jnp.max(jnp.abs(y), axis=1, keepdims=True), 1e-30)  # (P, 1)
            top = jnp.concatenate([hsub[:, :, None] * J, (hsub / c * f0)[:, :, None],
                                   jnp.zeros((P, S, 1), dtype)], 2)
            bot = jnp.zeros((P, 2, S + 2), dtype).at[:, 0, S + 1].set(1.0)
            E = _expm_batched(jnp.concatenate([top, bot], 1))  # (P, S+2, S+2)
            y_new = y + c * E[:, :S, S]
            if amounts:
                xi = xi + hsub * r0 + (hsub * c) * jnp.einsum("prs,ps->pr", Ry, E[:, :S, S + 1])
            return (do_clip(y_new), xi), None

        step = {"euler": euler_step, "rosenbrock": ros2_step, "exponential": exp_step}[method]
        xi0 = jnp.zeros((P, R), dtype)
        (y, xi), _ = jax.lax.scan(step, (y0, xi0), None, length=nsub)
        return y, xi

    return solve


def _solve_small(A, b):
    """Solve A x = b for small dense systems, batched: A (..., n, n), b (..., n). Gaussian
    elimination with partial pivoting, unrolled over the n <= 8 rows (the batch axis stays
    vectorised: cheaper than a batched LAPACK call on 3x3 systems)."""
    n = A.shape[-1]
    if n > 8:
        return jnp.linalg.solve(A, b[..., None])[..., 0]
    M = jnp.concatenate([A, b[..., None]], axis=-1)
    rows = [M[..., i, :] for i in range(n)]
    for kk in range(n):
        for i in range(kk + 1, n):  # bring the largest |entry| of column kk to row kk
            swap = (jnp.abs(rows[i][..., kk]) > jnp.abs(rows[kk][..., kk]))[..., None]
            rows[kk], rows[i] = jnp.where(swap, rows[i], rows[kk]), jnp.where(swap, rows[kk], rows[i])
        for i in range(kk + 1, n):
            rows[i] = rows[i] - (rows[i][..., kk] / rows[kk][..., kk])[..., None] * rows[kk]
    x = [None] * n
    for i in range(n - 1, -1, -1):
        acc = rows[i][..., n]
        for j in range(i + 1, n):
            acc = acc - rows[i][..., j] * x[j]
        x[i] = acc / rows[i][..., i]
    return jnp.stack(x, axis=-1)


def _mm_t(A, B):
    """Batched small matmul in (n, n, P) layout, the k-sum unrolled: elementwise over P."""
    acc = A[:, 0, None, :] * B[None, 0, :, :]
    for kk in range(1, A.shape[1]):
        acc = acc + A[:, kk, None, :] * B[None, kk, :, :]
    return acc


def _expm_batched(M, max_squarings: int = 16):
    """exp(M) for a batch of small matrices M (P, n, n): Taylor of degree 12 on M / 2^s with
    ||M||_1 / 2^s <= 1/2 (truncation < 2e-14 relative), evaluated Paterson–Stockmeyer style
    (6 matrix products), then s squarings, s per matrix. The squarings run as a fixed
    ``max_squarings``-long masked loop (so reverse mode works), which caps ||M||_1 at
    2^(max_squarings - 1); a matrix beyond the cap returns NaN rather than a wrong number.
    Computed in (n, n, P) layout, where the tiny matmuls vectorise over P (6x faster than a
    batched dot on XLA:CPU, measured)."""
    norm = jnp.max(jnp.sum(jnp.abs(M), axis=-2), axis=-1)  # (P,)
    s_raw = jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.5))
    s = jnp.clip(s_raw, 0, max_squarings).astype(jnp.int32)
    A = jnp.transpose(M / (2.0 ** s.astype(M.dtype))[:, None, None], (1, 2, 0))  # (n, n, P)
    n = A.shape[0]
    eye = jnp.broadcast_to(jnp.eye(n, dtype=M.dtype)[:, :, None], A.shape)
    A2 = _mm_t(A, A)
    A3 = _mm_t(A2, A)
    A4 = _mm_t(A2, A2)
    c = [1.0 / math.factorial(j) for j in range(13)]
    pw = (eye, A, A2, A3)
    B = [sum(c[4 * i + j] * pw[j] for j in range(4)) for i in range(3)]
    E = B[2] + c[12] * A4
    E = B[1] + _mm_t(A4, E)
    E = B[0] + _mm_t(A4, E)

    def body(i, X):
        return jnp.where((i < s)[None, None, :], _mm_t(X, X), X)

    E = jax.lax.fori_loop(0, max_squarings, body, E)
    E = jnp.where((s_raw > max_squarings)[None, None, :], jnp.nan, E)
    return jnp.transpose(E, (2, 0, 1))


def _expm_small(M, max_squarings: int = 16):
    """exp(M) of one small matrix (see _expm_batched)."""
    return _expm_batched(M[None], max_squarings)[0]


# --- diffrax paths ---------------------------------------------------------------------------
def _diffrax_solver(mech: Mechanism, method, rtol, atol, max_steps, amounts, adjoint, throw):
    import diffrax
    import optimistix as optx

    S, R = mech.n_species, mech.n_reactions
    nu = mech.stoichiometry
    imp = mech.implicit_mask

    def make_rhs(mask):
        def rhs(t, u, k):
            y = u[:S]
            r = mech.scaled_rates(y, k)
            if mask is not None:
                r = r * jnp.asarray(mask, r.dtype)
            dy = jnp.asarray(nu, u.dtype) @ r
            return jnp.concatenate([dy, r]) if amounts else dy
        return rhs

    root = optx.Newton(rtol=rtol, atol=atol)
    if method == "kvaerno5":
        terms = diffrax.ODETerm(make_rhs(None))
        solver = diffrax.Kvaerno5(root_finder=root)
    elif method == "kencarp":
        terms = diffrax.MultiTerm(diffrax.ODETerm(make_rhs(~imp)), diffrax.ODETerm(make_rhs(imp)))
        solver = diffrax.KenCarp5(root_finder=root)
    else:  # pragma: no cover - guarded by integrate()
        raise ValueError(f"method: {method!r} is not a diffrax path")
    controller = diffrax.PIDController(rtol=rtol, atol=atol, pcoeff=0.3, icoeff=0.4)
    adj = adjoint if adjoint is not None else diffrax.RecursiveCheckpointAdjoint()

    def solve(y0, k, htot):
        u0 = jnp.concatenate([y0, jnp.zeros((R,), y0.dtype)]) if amounts else y0
        sol = diffrax.diffeqsolve(
            terms, solver, t0=jnp.zeros_like(htot), t1=htot, dt0=None, y0=u0, args=k,
            stepsize_controller=controller, saveat=diffrax.SaveAt(t1=True),
            max_steps=max_steps, adjoint=adj, throw=throw,
        )
        u = sol.ys[-1]
        xi = u[S:] if amounts else jnp.zeros((R,), y0.dtype)
        return u[:S], xi, sol.stats["num_steps"]

    return solve
