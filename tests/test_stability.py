"""Stability where methods fail (issue 8): for each method the parameter at which theory says
it fails, asserted on both sides -- it fails beyond the limit and holds inside it.

The probes live in scripts/speed_accuracy.py (the same functions draw
docs/figures/stability_map.png); docs/stability.md has theory against observation.
Related tests elsewhere, not repeated here: recombination / attachment with Kvaerno5 and
KenCarp at rate * dt = 1e3 (tests/test_chemistry_integrate.py), the ROS2 growth pole at
nu h = 1/gamma (same file), float32 on the fast chemistry paths (same file), dielectric
relaxation at dt = 3 tau over 10 steps and the dielectric limiter in a full run
(tests/test_step_validation.py), the tree's accuracy at theta = 0.5 (tests/test_tree.py).
"""

from __future__ import annotations

import importlib.util
import math
import os

import jax.numpy as jnp
import numpy as np
import pytest

_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "scripts",
                     "speed_accuracy.py")
_spec = importlib.util.spec_from_file_location("speed_accuracy", _PATH)
sa = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sa)


def test_explicit_chemistry_beyond_rate_dt_2_against_implicit_paths():
    """Attachment (linear decay, nu_a h = z per substep). Explicit Euler multiplies n_e by
    1 - z: |1 - z| <= 1 up to z = 2 and > 1 beyond (observed to 1e-9 at z = 1.9, 2.1, 10);
    the L-stable Rosenbrock-W and exponential paths stay in [0, 1) at z = 1.9, 2.1 and 1e3."""
    for z in (1.9, 2.1, 10.0):
        a = sa.chemistry_amplification("euler", z, substeps=20)
        assert a == pytest.approx(abs(1.0 - z), rel=1e-9)
        assert (a <= 1.0) == (z <= 2.0)
    for method in ("rosenbrock", "exponential"):
        for z in (1.9, 2.1, 1e3):
            a = sa.chemistry_amplification(method, z, substeps=1)
            assert 0.0 <= a < 1.0, (method, z, a)
        # at z = 1e3 the exact factor is e^-1000 = 0: ROS2 damps to 0.83/z, exponential is exact
        assert sa.chemistry_amplification(method, 1e3, substeps=1) <= (1e-3 if method == "rosenbrock" else 1e-12)


def test_explicit_drift_beyond_dielectric_relaxation_time():
    """One explicit transport stage of the dielectric-relaxation ball multiplies the net charge
    by 1 - dt/tau (linear theory): |.| < 1 at dt = 1.6 tau, > 1 at dt = 2.5 tau (limit 2 tau);
    the semi-implicit drift 1/(1 + dt/tau) is in (0, 1) at both. Explicit observed within 0.1 of the
    theory (observed -0.58 and -1.47: the ball is small, 4 cells) and the semi-implicit within
    0.05 (observed 0.377, 0.273)."""
    for x in (1.6, 2.5):
        exp_ratio = sa.dielectric_amplification("explicit", x, radius_cells=4.0)
        semi = sa.dielectric_amplification("semi_implicit", x, radius_cells=4.0)
        assert exp_ratio == pytest.approx(1.0 - x, abs=0.1)
        assert (abs(exp_ratio) < 1.0) == (x < 2.0)
        assert 0.0 < semi < 1.0
        assert semi == pytest.approx(1.0 / (1.0 + x), abs=0.05)


def test_explicit_drift_beyond_cfl():
    """Converging linear drift v = -k x (k = mu g) through the step's transport stage, h = the
    cloud half-size, so the CFL number |v| dt / h of the outermost particle equals k dt.
    Fixed dt: Euler's factor 1 - k dt, exact to 1e-9 per step: 0.8 at CFL 1.8 (decays),
    1.2 at CFL 2.2 (grows 38x in 20 steps). With the scene's CFL limiter (safety 0.25) the
    cloud contracts without ever growing and ends bounded by cfl h."""
    for kdt, factor in ((1.8, 0.8), (2.2, 1.2)):
        r = sa.linear_drift_growth(kdt, n_steps=20)
        assert r["ratio"] ** (1 / 20) == pytest.approx(factor, rel=1e-9)
    r = sa.linear_drift_growth(None, n_steps=40)
    assert r["k_dt"][0] == pytest.approx(0.25, rel=1e-9)  # CFL 0.25 at the outermost particle
    assert np.all(np.isfinite(r["k_dt"])) and r["ratio"] < 1.0
    assert r["max_abs_x"] <= r["cfl"] * r["h"] * (1 + 1e-9)


def test_softening_to_zero_close_encounter():
    """Paper's softening alpha: |E| = q / (4 pi eps0 (d^2 + alpha^2)) and the pair energy
    q^2 arctan(alpha/d) / (4 pi eps0 alpha) are bounded by q/(4 pi eps0 alpha^2) and
    q^2 pi / (8 pi eps0 alpha) at any distance (observed to 1e-9 at d = 1 nm); as alpha -> 0
    the close encounter blows up as 1/alpha^2 (100x per decade) and at alpha = 0 as 1/d^2:
    at d = 1 nm 1e10 times the alpha = 1e-4 m bound."""
    bound = None
    for d in (1e-9, 1e-6, 1e-4, 1e-2):
        r = sa.softened_pair(1e-4, d)
        bound = r["E_bound"]
        assert r["E"] <= r["E_bound"] * (1 + 1e-12) and r["U"] <= r["U_bound"] * (1 + 1e-12)
    near = sa.softened_pair(1e-4, 1e-9)
    assert near["E"] == pytest.approx(near["E_bound"], rel=1e-9)
    assert near["U"] == pytest.approx(near["U_bound"], rel=1e-4)
    e6, e7 = sa.softened_pair(1e-6, 1e-9)["E"], sa.softened_pair(1e-7, 1e-9)["E"]
    assert e7 / e6 == pytest.approx(100.0, rel=1e-3)
    bare = sa.softened_pair(0.0, 1e-9)
    assert math.isfinite(bare["E"]) and bare["E"] > 1e9 * bound


@pytest.mark.slow
def test_tree_theta_too_large():
    """Tree against the direct sum (N = 2000, mixed charges): 99th percentile relative error
    within 1e-2 at the default theta = 0.5 and above it at theta = 1 (the largest allowed:
    beyond 1 the expansions diverge and theta is refused)."""
    inside, beyond = sa.tree_error(0.5), sa.tree_error(1.0)
    assert inside["p99"] <= 1e-2 < beyond["p99"], (inside, beyond)


def test_sph_too_few_neighbours():
    """SPH density on a jittered 2d lattice (jitter 0.3 spacing): relative RMS error <= 5 % at
    h = 1.3 spacing (about 21 neighbours in the support 2h) and > 50 % at h = 0.5 spacing (the
    support holds about 3: the sum is dominated by the self term w(0))."""
    assert sa.sph_density_noise(1.3) <= 0.05
    assert sa.sph_density_noise(0.5) > 0.5


def test_float32_stiff_chemistry_at_tight_tolerance():
    """Kvaerno5 on 8 random air conditions (dt 1e-11 s) at rtol 1e-10 (atol 1e-14 in units of
    1e18 m^-3). float64 meets it: max error against scipy Radau <= 10 rtol (observed 2.5 rtol,
    <= 25 steps). float32 cannot (eps 1.2e-7 is far above the tolerance): the error stalls
    above 100 rtol (observed 2.8e-6 = 28000 rtol) while the controller takes > 10x the steps
    (observed up to 876) -- the float32 diffrax failure; with max_steps small it hits the cap."""
    ok = sa.float32_stiff_chemistry(jnp.float64, 1e-10)
    assert ok["fail_fraction"] == 0.0 and ok["error_over_rtol"] <= 10.0, ok
    bad = sa.float32_stiff_chemistry(jnp.float32, 1e-10)
    assert bad["error_over_rtol"] > 100.0, bad
    assert max(bad["num_steps"]) > 10 * max(ok["num_steps"]), (bad, ok)


@pytest.mark.slow
def test_float32_stiff_chemistry_at_default_float32_tolerance():
    """The default float32 tolerance (rtol 1e-4) holds: error <= 10 rtol (observed 1.2 rtol)."""
    loose = sa.float32_stiff_chemistry(jnp.float32, 1e-4)
    assert loose["fail_fraction"] == 0.0 and loose["error_over_rtol"] <= 10.0, loose
