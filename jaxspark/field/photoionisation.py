"""Photoionisation in air: the Zheleznyak model through the three-term Helmholtz fit.

    S_ph = sum_j S_j,   (lap - (lambda_j p_O2)^2) S_j = -A_j p_O2^2 I,
    I = xi (nu_u / nu_i) p_q / (p + p_q) S_i                                [m^-3 s^-1]

S_i the impact-ionisation rate density, p the gas pressure, p_O2 = x_O2 p its oxygen partial
pressure, p_q the quenching pressure. Coefficients (Bourdon, Pasko, Liu, Celestin, Segur and
Marode, Plasma Sources Sci. Technol. 16, 656 (2007), three-exponential fit, their table 1;
the values used in the 2018 six-code streamer comparison, Bagheri et al., PSST 27, 095002):
A_j [cm^-2 Torr^-2], lambda_j [cm^-1 Torr^-1], p_q = 30 Torr (40 mbar),
xi nu_u / nu_i = 0.075. Converted to SI inside (1 Torr = 101325 / 760 Pa).

Each S_j is one mesh Helmholtz solve (jaxspark.field.mesh.helmholtz_solve) in the Boundary's box
with homogeneous conditions (S_j = 0 on Dirichlet sides, zero flux at Neumann sides and the axis).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import mesh as _mesh
from .boundary import Boundary

__all__ = ["BOURDON_A", "BOURDON_LAMBDA", "QUENCH_PRESSURE", "EFFICIENCY", "TORR", "photoionisation_source"]

TORR = 101325.0 / 760.0  # Pa
BOURDON_A = (1.986e-4, 0.0051, 0.4886)  # cm^-2 Torr^-2
BOURDON_LAMBDA = (0.0553, 0.1460, 0.8900)  # cm^-1 Torr^-1
QUENCH_PRESSURE = 30.0 * TORR  # Pa (40 mbar)
EFFICIENCY = 0.075  # xi nu_u / nu_i


def coefficients_si(pressure, o2_fraction: float = 0.2):
    """(A_j p_O2^2 [m^-2], lambda_j p_O2 [m^-1]) for gas pressure [Pa], numpy (3,) each."""
    p_o2 = o2_fraction * float(pressure) / TORR  # Torr
    a = np.asarray(BOURDON_A) * p_o2**2 * 1.0e4
    lam = np.asarray(BOURDON_LAMBDA) * p_o2 * 1.0e2
    return a, lam


def photoionisation_source(positions, ionisations, *, boundary: Boundary, mesh, kernel: str = "cubic", h=None,
                           pressure: float = 1.0e5, o2_fraction: float = 0.2,
                           quench_pressure: float = QUENCH_PRESSURE, efficiency: float = EFFICIENCY,
                           h_max: Optional[float] = None, return_mesh: bool = False):
    """Photoionisation rate density S_ph at the particles (N,) [m^-3 s^-1].

    ionisations (N,) [1/s]: impact ionisations per second carried by each particle (rate
    density times the particle's volume); deposited with the particles' kernel, three Helmholtz
    solves (homogeneous side conditions of ``boundary``), interpolated back with the same
    kernel. pressure [Pa], quench_pressure [Pa] (default 30 Torr), efficiency xi nu_u / nu_i.
    return_mesh: also return S_ph on the mesh (n0, n1 + 1). Linear in ``ionisations``;
    jit / grad go through (pressure is static).
    """
    hb = boundary.homogeneous()
    layout, kname, widths = _mesh.check_mesh_args(positions, ionisations, hb, mesh, kernel, h, h_max, None)
    a, lam = coefficients_si(pressure, o2_fraction)
    scale = efficiency * quench_pressure / (float(pressure) + quench_pressure)
    dt = jnp.result_type(positions, float)
    pos = jnp.asarray(positions, dt)
    hh = jnp.asarray(h, dt)
    s_mesh = _photo_core(pos, jnp.asarray(ionisations, dt), hh, layout, widths, kname,
                         tuple(float(x) for x in a * scale), tuple(float(x) for x in lam))
    flat, w, _, _, _, _, ps, po = _mesh.stencil_weights(pos, layout, widths, hh, kname, False)
    at = _mesh.gather_weighted(s_mesh.reshape(-1), flat, w, ps, po)
    return (at, s_mesh) if return_mesh else at


def _photo_core_impl(pos, ion, h, layout, widths, kname, coefs, lams):
    si = _mesh.deposit_values(pos, ion, h, layout, widths, kname)
    out = jnp.zeros_like(si)
    for c, lam in zip(coefs, lams):
        out = out + _mesh.solve_modes(c * si, lam * lam, layout)
    return out


_photo_core = jax.jit(_photo_core_impl, static_argnums=(3, 4, 5, 6, 7))
