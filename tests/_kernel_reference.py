"""Softened-charge functions written from the kernel formulas in numpy, independent of
jaxspark.kernels (shared by the field tests)."""

import math

import numpy as np

# kernel shapes f(q), support 2 (the table of jaxspark/kernels.py's docstring: Monaghan's M4
# cubic spline, Wendland C2), as numpy polynomials on their pieces; the normalisation is
# computed here, not taken from the package
_P = np.polynomial.Polynomial
_SHAPES = {
    "cubic": [(0.0, 1.0, _P([1.0, 0.0, -1.5, 0.75])), (1.0, 2.0, 0.25 * _P([2.0, -1.0]) ** 3)],
    "wendland_c2": [(0.0, 2.0, _P([1.0, -0.5]) ** 4 * _P([1.0, 2.0]))],
}


def softened(kern, d, q):
    """(M(q)/q^d, phi(q)) of a unit charge smeared with the kernel, from the formulas:
    M(q) = int_0^q S_d s^(d-1) f(s) ds / norm (S_3 = 4 pi, S_2 = 2 pi);
    3-D: phi = M(q)/q + int_q^2 4 pi s f(s) ds / norm (by parts from int_q^inf M/s^2);
    2-D: phi = -M(q) ln q - int_q^2 2 pi s f(s) ln s ds / norm (by parts from -ln r outside),
    with int s^k ln s = s^(k+1) (ln s/(k+1) - 1/(k+1)^2)."""
    S = 4 * math.pi if d == 3 else 2 * math.pi
    sd = _P([0.0] * (d - 1) + [S])  # S_d s^(d-1)
    norm = sum((sd * f).integ()(hi) - (sd * f).integ()(lo) for lo, hi, f in _SHAPES[kern])
    M = np.zeros_like(q)
    rest = np.zeros_like(q)
    for lo, hi, f in _SHAPES[kern]:
        a = np.clip(q, lo, hi)
        dens = (sd * f).integ()
        M += dens(a) - dens(lo)
        g = _P([0.0, S]) * f  # S_d s f(s)
        if d == 3:
            gi = g.integ()
            rest += gi(hi) - gi(a)
        else:
            def logint(s, c=g.coef):
                s = np.asarray(s, float)
                ls = np.log(np.where(s > 0, s, 1.0))
                return sum(ck * s ** (k + 1) * (ls / (k + 1) - 1.0 / (k + 1) ** 2)
                           for k, ck in enumerate(c))
            rest += logint(hi) - logint(a)
    M, rest = M / norm, rest / norm
    qs = np.where(q > 0, q, 1.0)
    if d == 3:
        return M / qs**3, M / qs + rest
    return M / qs**2, -M * np.log(qs) - rest
