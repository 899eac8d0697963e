"""The optimizer loop: minimise loss = mean(r(theta)^2) within box bounds.

Derivatives (:func:`value_and_grad`): ``"forward"`` (``jax.jacfwd``: one JVP per parameter,
gives the residual Jacobian J, grad = 2 J^T r / R) or ``"reverse"`` (``jax.grad``).
Optimizers, each update inside ``jax.jit`` (line search included): ``"adam"`` projected onto
the bounds, ``"lbfgs"`` (optax L-BFGS, zoom line search; bounds by the smooth map
theta = c + w tanh(u / w)); optional gradient clipping. A non-finite loss or gradient stops
with the last finite iterate (status "nan"); a neighbour-list overflow with status "overflow".
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._common import err

__all__ = ["OPTIMIZERS", "FitTrace", "value_and_grad", "minimize"]

OPTIMIZERS = ("adam", "lbfgs")


class FitTrace(NamedTuple):
    """What :func:`minimize` did: theta (best finite iterate), loss there, status
    ("converged", "max_iter", "nan", "overflow"), message, iterations, the history arrays
    (iteration, loss, grad_norm, theta (n, P)), and r, J at the best iterate when the
    optimizer computed them (forward mode; else None)."""

    theta: np.ndarray
    loss: float
    status: str
    message: str
    iterations: int
    history: dict
    r: Optional[np.ndarray] = None
    J: Optional[np.ndarray] = None


def value_and_grad(residual_fn, mode: str):
    """(theta) -> (loss, grad, r, J or None, aux); loss = mean(r^2)."""

    def vg_forward(theta):
        def f(th):
            r, aux = residual_fn(th)
            return r, (r, aux)

        J, (r, aux) = jax.jacfwd(f, has_aux=True)(theta)  # one pass: primal + P tangents
        loss = jnp.mean(r * r)
        grad = 2.0 * (J.T @ r) / r.shape[0]
        return loss, grad, r, J, aux

    def vg_reverse(theta):
        def f(th):
            r, aux = residual_fn(th)
            return jnp.mean(r * r), (r, aux)

        (loss, (r, aux)), grad = jax.value_and_grad(f, has_aux=True)(theta)
        return loss, grad, r, None, aux

    return vg_forward if mode == "forward" else vg_reverse


def _loss_for_linesearch(vg, mode):
    """A scalar loss reverse-differentiable by optax's line search; in forward mode its VJP is
    built from jacfwd (custom_vjp), so the line search never runs reverse mode."""
    if mode == "reverse":
        return lambda th: vg(th)[0]

    @jax.custom_vjp
    def loss(th):
        return vg(th)[0]

    def fwd(th):
        out = vg(th)
        return out[0], out[1]

    def bwd(g, ct):
        return (ct * g,)

    loss.defvjp(fwd, bwd)
    return loss


def minimize(residual_fn: Callable, theta0, *, lower=None, upper=None, mode: str = "forward",
             optimizer: str = "adam", learning_rate: Optional[float] = None,
             max_iter: int = 200, tol: float = 1e-7, gtol: float = 1e-8,
             clip_norm: Optional[float] = None, names: Optional[Sequence[str]] = None,
             callback: Optional[Callable] = None, progress: bool = False,
             max_linesearch_steps: int = 20, vg: Optional[Callable] = None,
             lr_schedule: str = "constant") -> FitTrace:
    """Minimise mean(r(theta)^2) for ``residual_fn(theta) -> (r, aux)`` within box bounds.

    optimizer "adam" (projected onto [lower, upper]; learning_rate default 0.05 per iteration
    in theta units, or an optax schedule; lr_schedule "cosine" decays it to 1 % over
    max_iter) or "lbfgs" (optax L-BFGS, zoom line search, bounds via the smooth map
    theta = c + w tanh(u / w)). Stops when the projected gradient norm <= gtol, or the relative
    loss decrease stays <= tol (3 iterations in a row for adam, 1 for lbfgs), or after
    max_iter, or at a non-finite loss / gradient (status "nan"; theta = the last finite
    iterate) or a neighbour-list overflow reported in aux["overflow"] (status "overflow").
    ``callback(k, theta, loss, grad)`` runs every iteration (the history writer). Each update
    is jit-compiled: adam = the compiled value-and-gradient, then the compiled optax update;
    lbfgs = one compiled function holding the L-BFGS update with its line search (each trial
    point runs the model inside it). ``vg`` (a jitted ``value_and_grad(residual_fn, mode)``)
    may be passed to share its compilation.
    """
    import optax

    if optimizer not in OPTIMIZERS:
        raise err("optimizer", optimizer, f"one of {OPTIMIZERS}")
    if mode not in ("forward", "reverse"):
        raise err("mode", mode, "'forward' or 'reverse'")
    if int(max_iter) < 1:
        raise err("max_iter", max_iter, "an integer >= 1")
    if clip_norm is not None and not float(clip_norm) > 0:
        raise err("clip_norm", clip_norm, "a gradient norm > 0")
    if learning_rate is not None and not callable(learning_rate) and not float(learning_rate) > 0:
        raise err("learning_rate", learning_rate, "a step size > 0 (or an optax schedule)")
    if lr_schedule not in ("constant", "cosine"):
        raise err("lr_schedule", lr_schedule, "'constant' or 'cosine'")
    theta0 = jnp.asarray(theta0, jnp.result_type(float))
    P = theta0.shape[0]
    lo = jnp.full((P,), -jnp.inf) if lower is None else jnp.asarray(lower, theta0.dtype)
    hi = jnp.full((P,), jnp.inf) if upper is None else jnp.asarray(upper, theta0.dtype)
    names = list(names) if names is not None else [f"theta[{i}]" for i in range(P)]
    vg_raw = value_and_grad(residual_fn, mode)
    vg_jit = vg if vg is not None else jax.jit(vg_raw)
    clip = [optax.clip_by_global_norm(float(clip_norm))] if clip_norm is not None else []
    hist = {"iteration": [], "loss": [], "grad_norm": [], "theta": []}
    state = {"status": "max_iter", "message": f"stopped after max_iter = {max_iter} iterations",
             "best": (np.asarray(theta0), math.inf, -1, None, None)}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        # no percentage or ETA from max_iter (a fit usually converges long before it); the
        # postfix shows the loss and both convergence measures against their tolerances
        bar = tqdm(total=int(max_iter), desc=f"calibrate ({optimizer}, {mode})", leave=True,
                   bar_format="{desc}: iteration {n_fmt} (max {total_fmt}) [{elapsed}]{postfix}")

    def record(k, th, loss, grad, aux, r=None, J=None) -> bool:
        th = np.asarray(th)
        loss = float(loss)
        g = np.asarray(grad)
        hist["iteration"].append(k)
        hist["loss"].append(loss)
        hist["grad_norm"].append(float(np.linalg.norm(g)) if np.all(np.isfinite(g)) else math.nan)
        hist["theta"].append(th)
        if callback is not None:
            callback(k, th, loss, g)
        if bar is not None:
            bar.update(1)
            post = {"loss": f"{loss:.4g}"}
            if np.all(np.isfinite(g)):
                post["|g|"] = f"{projected_grad_norm(th, g):.2e} (tol {gtol:g})"
            if len(hist["loss"]) > 1:
                rel = abs(hist["loss"][-2] - loss) / max(abs(loss), 1e-300)
                post["rel.decrease"] = f"{rel:.2e} (tol {tol:g})"
            bar.set_postfix(post, refresh=False)
        if aux is not None and bool(aux["overflow"]):
            state["status"] = "overflow"
            state["message"] = (f"neighbour list overflowed at iteration {k} (theta = "
                                f"{th.tolist()}); reallocate with a larger capacity")
            return False
        if not math.isfinite(loss) or not np.all(np.isfinite(g)):
            what = "loss" if not math.isfinite(loss) else (
                "gradient of " + ", ".join(n for n, x in zip(names, g) if not np.isfinite(x)))
            state["status"] = "nan"
            state["message"] = (
                f"{what} became non-finite at iteration {k} ("
                + ", ".join(f"{n} = {math.exp(t):.6g}" for n, t in zip(names, th))
                + f"); kept the last good parameters (iteration {state['best'][2]})")
            return False
        if loss <= state["best"][1]:
            state["best"] = (th, loss, k, None if r is None else np.asarray(r),
                             None if J is None else np.asarray(J))
        return True

    def projected_grad_norm(th, g):
        th, g = np.asarray(th), np.asarray(g)
        free = ~(((th <= np.asarray(lo)) & (g > 0)) | ((th >= np.asarray(hi)) & (g < 0)))
        return float(np.linalg.norm(np.where(free, g, 0.0)))

    def converged(k, th, g, loss, prev, stall, patience):
        if projected_grad_norm(th, g) <= gtol:
            state["status"], state["message"] = "converged", f"gradient norm <= {gtol:g} (iteration {k})"
            return True, stall
        stall = stall + 1 if abs(prev - loss) <= tol * max(abs(loss), 1e-300) else 0
        if stall >= patience:
            state["status"], state["message"] = "converged", (
                f"relative loss decrease <= {tol:g} for {patience} iteration(s) (iteration {k})")
            return True, stall
        return False, stall

    try:
        if optimizer == "adam":
            lr = 0.05 if learning_rate is None else learning_rate
            if lr_schedule == "cosine" and not callable(lr):
                lr = optax.cosine_decay_schedule(float(lr), int(max_iter), alpha=0.01)
            opt = optax.chain(*clip, optax.adam(lr))

            @jax.jit
            def update(th, s, grad):  # the whole optax update, compiled
                upd, s = opt.update(grad, s, th)
                return jnp.clip(optax.apply_updates(th, upd), lo, hi), s

            th, s = theta0, opt.init(theta0)
            prev, stall = math.inf, 0
            for k in range(int(max_iter)):
                loss, grad, r, J, aux = vg_jit(th)  # compiled once, shared with the Fisher step
                new, s = update(th, s, grad)
                if not record(k, th, loss, grad, aux, r, J):
                    break
                done, stall = converged(k, th, grad, float(loss), prev, stall, 3)
                if done:
                    break
                prev, th = float(loss), new
        else:
            c = (hi + lo) / 2.0
            w = (hi - lo) / 2.0
            finite_box = bool(np.all(np.isfinite(np.asarray(w))))

            def to_theta(u):
                return c + w * jnp.tanh(u / w) if finite_box else u

            def dtheta_du(u):
                return 1.0 / jnp.cosh(u / w) ** 2 if finite_box else jnp.ones_like(u)

            def to_u(th):
                if not finite_box:
                    return th
                return w * jnp.arctanh(jnp.clip((th - c) / w, -1 + 1e-12, 1 - 1e-12))

            def vg_u(u):
                loss, grad, r, J, aux = vg_raw(to_theta(u))
                return loss, dtheta_du(u) * grad, r, J, aux

            loss_u = _loss_for_linesearch(vg_u, mode)
            # initial step 1 at every iteration (the quasi-Newton step; optax's own lbfgs
            # default -- the function's default "keep" degrades L-BFGS to linear convergence)
            ls = optax.scale_by_zoom_linesearch(max_linesearch_steps=int(max_linesearch_steps),
                                                initial_guess_strategy="one")
            opt = optax.chain(*clip, optax.lbfgs(learning_rate=learning_rate, linesearch=ls))

            @jax.jit
            def step(u, s):
                value = optax.tree.get(s, "value")
                grad = optax.tree.get(s, "grad")
                upd, s = opt.update(grad, s, u, value=value, grad=grad, value_fn=loss_u)
                u = optax.apply_updates(u, upd)
                gu = optax.tree.get(s, "grad")
                d = dtheta_du(u)
                return u, s, optax.tree.get(s, "value"), gu, to_theta(u), gu / jnp.where(d > 0, d, 1.0)

            u = to_u(theta0)
            th = to_theta(u)
            loss, g, r, J, aux = vg_jit(th)  # the shared compiled value-and-gradient
            ok = record(0, th, loss, g, aux, r, J)
            s = opt.init(u)
            s = optax.tree.set(s, value=loss, grad=dtheta_du(u) * g)
            # give the initial state the dtypes (and strong types) the step returns, so the
            # compiled step is not traced and compiled a second time at iteration 2
            s_out = jax.eval_shape(step, u, s)[1]
            s = jax.tree_util.tree_map(
                lambda a, o: a if o.weak_type else jnp.asarray(a, dtype=o.dtype), s, s_out)
            prev, stall, k = float(loss), 0, 0
            while ok and k + 1 < int(max_iter):
                k += 1
                u, s, loss, gu, th, g = step(u, s)
                if not record(k, th, loss, g, None):
                    break
                done, stall = converged(k, th, g, float(loss), prev, stall, 1)
                if done:
                    break
                prev = float(loss)
    finally:
        if bar is not None:
            bar.set_description_str(f"calibrate ({optimizer}, {mode}) {state['status']}",
                                    refresh=False)
            bar.close()
    h = {"iteration": np.asarray(hist["iteration"], np.int64),
         "loss": np.asarray(hist["loss"], float),
         "grad_norm": np.asarray(hist["grad_norm"], float),
         "theta": np.asarray(hist["theta"], float).reshape(len(hist["theta"]), P)}
    th_b, loss_b, k_b, r_b, J_b = state["best"]
    if k_b < 0:  # not one finite evaluation
        return FitTrace(np.asarray(theta0), math.nan, state["status"], state["message"],
                        len(h["loss"]), h)
    return FitTrace(np.asarray(th_b), float(loss_b), state["status"], state["message"],
                    len(h["loss"]), h, r_b, J_b)
