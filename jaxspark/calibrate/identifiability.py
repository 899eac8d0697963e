"""Uncertainty and identifiability (Gauss-Newton / Fisher) at the optimum.

F = J^T J of the normalised residual Jacobian J (R, P); covariance = pseudo-inverse of F on
the identified subspace; an eigen-direction of F with lambda < rcond lambda_max or 1-sigma
width 1/sqrt(lambda) > ``threshold`` (log units) is reported as not identified, with the
parameter combination it mixes, instead of a number.
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

__all__ = ["uncertainty"]


def uncertainty(J, theta, names: Sequence[str], *, r=None, n_data: Optional[int] = None,
                threshold: float = 1.0, rcond: float = 1e-12) -> dict:
    """Gauss-Newton / Fisher analysis of the normalised residual Jacobian J (R, P) at theta.

    F = J^T J (Fisher information of theta, in log-multiplier units when the residuals are
    data / sigma). Eigen-directions with lambda < rcond lambda_max or 1/sqrt(lambda) >
    ``threshold`` (log units; 1.0 = a factor e) are *not identified*: they are listed with the
    parameter combination they mix, and every parameter with weight > 0.1 in one of them gets
    no standard deviation (None). The covariance is the pseudo-inverse of F on the identified
    subspace. Returns a dict (JSON-ready).
    """
    J = np.asarray(J, float)
    theta = np.asarray(theta, float)
    F = J.T @ J
    lam, V = np.linalg.eigh(F)
    lam_max = float(max(lam.max(), 0.0)) if lam.size else 0.0
    width = np.where(lam > 0, 1.0 / np.sqrt(np.maximum(lam, 1e-300)), np.inf)
    ident = (lam > rcond * lam_max) & (width <= threshold) if lam_max > 0 else np.zeros_like(lam, bool)
    Vi = V[:, ident]
    cov = (Vi / lam[ident]) @ Vi.T if np.any(ident) else np.zeros_like(F)
    bad_dirs = []
    weak = np.zeros(len(names), bool)
    for k in np.nonzero(~ident)[0]:
        v = V[:, k]
        comp = {n: round(float(x), 4) for n, x in zip(names, v) if abs(x) > 0.1}
        weak |= np.abs(v) > 0.1
        bad_dirs.append({"eigenvalue": float(lam[k]),
                         "std_log": float(width[k]) if np.isfinite(width[k]) else None,
                         "combination": comp})
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    out = {"params": {}, "fisher": F.tolist(), "eigenvalues": lam.tolist(),
           "eigenvectors": V.tolist(), "covariance": cov.tolist(),
           "eigenvalue_span_decades": (float(np.log10(lam_max / max(lam.min(), 1e-300)))
                                       if lam_max > 0 else None),
           "unidentified": bad_dirs, "threshold": threshold}
    for i, n in enumerate(names):
        m = math.exp(theta[i])
        if weak[i]:
            entry = {"multiplier": m, "log_multiplier": float(theta[i]), "std_log": None,
                     "interval_68": None, "identifiable": False}
        else:
            s = float(std[i])
            entry = {"multiplier": m, "log_multiplier": float(theta[i]), "std_log": s,
                     "interval_68": [m * math.exp(-s), m * math.exp(s)], "identifiable": True}
        out["params"][n] = entry
    if r is not None:
        r = np.asarray(r, float)
        chi2 = float(np.sum(r * r))
        dof = max((n_data if n_data is not None else r.size) - len(names), 1)
        out.update(chi2=chi2, reduced_chi2=chi2 / dof, dof=dof)
    return out
