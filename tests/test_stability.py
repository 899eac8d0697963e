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


# ---------------------------------------------------------------------------------------------
# chemistry coupled with space charge (issue 19)
# ---------------------------------------------------------------------------------------------
_R0 = 1e9      # 1/s: initial dielectric relaxation rate e n0 mu / eps0
_NU = 5e9      # 1/s: ionisation rate (constant, e -> 2e + M+)
_MU = 0.04     # m^2/(V s)


def _growing_plasma(drift_scheme="explicit", dt_fixed=None, n_sheets=40):
    """1-D slab of electron sheets (drift, mu = 0.04) between immobile M+ sheets, neutral but for a
    1 % sinusoidal electron perturbation, no applied field; ionisation at a constant rate
    nu = 5 R0 multiplies both (exponential chemistry, no chemistry limiter)."""
    from jaxspark import units
    from jaxspark.chemistry.mechanism import Constant, Mechanism, Reaction, Species
    from jaxspark.scene import ExternalField, Gas, ParticleSpecies, Scene, Solver, Transport
    from jaxspark.state import make_state

    mech = Mechanism((Species("e", -1, units.ELECTRON_MASS), Species("M+", 1, 28.85 * units.AMU)),
                     (Reaction(("e",), ("e", "e", "M+"), Constant(_NU), "ionization"),),
                     name="constant_ionisation")
    n0 = _R0 * units.EPS0 / (units.ELEMENTARY_CHARGE * _MU)
    a = 1e-4
    x = (np.arange(n_sheets) + 0.5) * a
    L = n_sheets * a
    ne = n0 * (1.0 + 0.01 * np.sin(2 * np.pi * x / L))
    counts = np.concatenate([ne * a, np.full(n_sheets, n0 * a)])
    pos = np.concatenate([x, x + 0.5 * a])[:, None]  # ion sheets between the electrons
    sp = np.concatenate([np.zeros(n_sheets), np.ones(n_sheets)]).astype(np.int32)

    def init(scene, key):
        return make_state(pos, counts, geometry="1d", species=sp, h=1.3 * a, key=key)

    scene = Scene(name="growing-plasma", geometry="1d", domain=((-L, 2 * L),),
                  species=(ParticleSpecies("e", -1, units.ELECTRON_MASS,
                                           Transport(motion="drift", mobility=_MU)),
                           ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="immobile"))),
                  initial=init, external=ExternalField(), space_charge=True, chemistry=mech,
                  gas=Gas(number_density=2.5e25),
                  solver=Solver(field_kernel=None, chemistry_method="exponential",
                                chemistry_substeps=1, chemistry_coupling="kernel_local",
                                limit_chemistry=False, drift_scheme=drift_scheme,
                                dt_fixed=dt_fixed, product_companion=0.0),
                  t_end=1e-8)
    return scene


def _perturbation_history(scene, n_steps):
    """(max |E| at the particles after each step [V/m] over its initial value, dt of each
    step [s])."""
    from jaxspark.step import make_step

    st = scene.initial_state()
    stepper = make_step(scene)
    params = scene.default_params()
    nbrs = stepper.neighbors(st)
    E0 = float(np.max(np.asarray(stepper.environment(st, params, nbrs).E_abs)))
    E, dts = [], []
    for _ in range(n_steps):
        st, nbrs, info = stepper.step(st, params, nbrs)
        env = stepper.environment(st, params, nbrs)
        E.append(float(np.max(np.asarray(env.E_abs)[np.asarray(st.alive)])))
        dts.append(float(info.dt))
    return np.array(E) / E0, np.array(dts)


def test_chemistry_growing_conductivity_explicit_fails_reactive_limit_and_semi_implicit_hold():
    """Ionisation at nu = 5 R0 multiplies the conductivity by e^(nu dt) within a step. Today's
    dielectric limit dt R0 = 0.5 (the conductivity at the step's start) gives the second
    explicit drift half-step tau R = 0.25 e^2.5 = 3.0 > 2: within 3 steps the perturbation's
    field exceeds 10x what the ionisation alone makes of it, E0 e^(nu t) (observed 48x at the
    second step). The reactive limit dt R0 e^(nu dt) = 0.5 (its first step checked
    against scipy's root of that equation) keeps it within 1.5 E0 e^(nu t) over 5 steps
    (observed 0.80-1.21, not growing over 12 steps). The semi-implicit drift
    (mu / (1 + tau R), R after the chemistry stage) at the failing step stays within 2x
    (observed <= 1.3x over 4 steps)."""
    from scipy.optimize import brentq

    bad, dts_bad = _perturbation_history(_growing_plasma(dt_fixed=0.5 / _R0), 3)
    assert np.max(bad / np.exp(_NU * np.cumsum(dts_bad))) > 10.0, bad
    ok, dts = _perturbation_history(_growing_plasma(), 5)
    dt_ref = brentq(lambda t: t * _R0 * math.exp(_NU * t) - 0.5, 1e-15, 0.5 / _R0, xtol=1e-22)
    assert dts[0] == pytest.approx(dt_ref, rel=0.05)  # edge sheets: SPH density a little off
    ratio = ok / np.exp(_NU * np.cumsum(dts))
    assert np.all(ratio <= 1.5), ratio
    semi, dts = _perturbation_history(_growing_plasma("semi_implicit", dt_fixed=0.5 / _R0), 4)
    ratio = semi / np.exp(_NU * np.cumsum(dts))
    assert np.all(ratio <= 2.0), ratio


# ---------------------------------------------------------------------------------------------
# an avalanche's charge where it forms (issue 19: the leader tip with seed electrons)
# ---------------------------------------------------------------------------------------------
_A_ION = 1e10   # 1/s: k(E) = A exp(-(B / (E/N in Td))^2), B = 400 Td
_B_ION = 400.0
_E0 = 5e6       # V/m applied (-x): 200 Td at N = 2.5e25, k = A e^-4
_H = 1e-4       # m


def _avalanche_sheet(companion):
    """One immobile electron sheet at x = 0 (5e13 m^-2) ionising at the field-dependent rate
    k(E) = A exp(-(B/(E/N))^2) (e -> 2e + M+), an M+ sheet with 1e-6 of its count at 0.8 h
    (within its support, outside the companion radius 0.25 h), applied field E0 along -x, space
    charge on, 4 free slots. ``companion``: Solver.product_companion."""
    from jaxspark import units
    from jaxspark.chemistry.mechanism import FieldExponential, Mechanism, Reaction, Species
    from jaxspark.scene import ExternalField, Gas, ParticleSpecies, Scene, Solver, Transport
    from jaxspark.state import make_state

    mech = Mechanism((Species("e", -1, units.ELECTRON_MASS), Species("M+", 1, 28.85 * units.AMU)),
                     (Reaction(("e",), ("e", "e", "M+"),
                               FieldExponential(_A_ION, _B_ION, 0.0, gas_order=0), "ionization"),),
                     name="field_ionisation")
    c0 = 5e13
    pos = np.array([[0.0], [0.8 * _H], [0.0], [0.0], [0.0], [0.0]])
    counts = np.array([c0, 1e-6 * c0, 0.0, 0.0, 0.0, 0.0])
    sp = np.array([0, 1, 1, 1, 1, 1], np.int32)
    alive = np.array([True, True, False, False, False, False])

    def init(scene, key):
        return make_state(pos, counts, geometry="1d", species=sp, h=_H, alive=alive, key=key)

    imm = Transport(motion="immobile")
    return Scene(name="avalanche-sheet", geometry="1d", domain=((-1e-2, 1e-2),),
                 species=(ParticleSpecies("e", -1, units.ELECTRON_MASS, imm),
                          ParticleSpecies("M+", 1, 28.85 * units.AMU, imm)),
                 initial=init, external=ExternalField.uniform((-_E0,)), space_charge=True,
                 chemistry=mech, gas=Gas(number_density=2.5e25),
                 solver=Solver(field_kernel=None, chemistry_method="exponential",
                               chemistry_substeps=1, chemistry_coupling="kernel_local",
                               product_companion=companion, dt_fixed=2e-9),
                 t_end=1e-7)


def _avalanche_history(scene, n_steps):
    """(|E| at the electron sheet over E0 after each step, electron count after each step)."""
    from jaxspark.step import make_step

    st = scene.initial_state()
    stepper = make_step(scene)
    params = scene.default_params()
    nbrs = stepper.neighbors(st)
    E, ce = [], []
    for _ in range(n_steps):
        st, nbrs, info = stepper.step(st, params, nbrs)
        assert not bool(info.spawn_overflow)
        env = stepper.environment(st, params, nbrs)
        E.append(float(np.asarray(env.E_abs)[0]) / _E0)
        ce.append(float(st.counts[0]))
    return np.array(E), np.array(ce), st


def test_avalanche_products_neutral_where_they_form():
    """The leader tip's runaway in small: a growing electron sheet whose ions are booked on the
    M+ sheet 0.8 h away (Solver.product_companion = 0, the kernel placement) separates the
    charge it makes; the M+ sheet's field adds to the applied one at the electrons, which ionise
    faster: after 10 steps of 2 ns (e-fold ~ 5 ns at E0) |E| there exceeds 3 E0 (Gauss:
    E0 + e (c_e - c0) / (2 eps0)) and keeps growing. With the companion (0.25 h) the first
    step spawns an M+ sheet at x = 0 with the same h that takes every later product: the field
    at the electrons stays E0 (a sheet at the same x adds nothing, exact Gauss) and their count
    grows as exp(k t) (the rate law in numpy at that field)."""
    from jaxspark import units

    E_bad, ce_bad, _ = _avalanche_history(_avalanche_sheet(0.0), 10)
    c0 = 5e13
    gauss = 1.0 + units.ELEMENTARY_CHARGE * (ce_bad - c0 * (1 - 1e-6)) / (2 * units.EPS0 * _E0)
    assert np.allclose(E_bad, gauss, rtol=1e-6), (E_bad, gauss)
    assert E_bad[-1] > 3.0 and np.all(np.diff(E_bad) > 0), E_bad
    E_ok, ce_ok, st = _avalanche_history(_avalanche_sheet(0.25), 10)
    assert np.allclose(E_ok, 1.0 + units.ELEMENTARY_CHARGE * 1e-6 * c0 / (2 * units.EPS0 * _E0),
                       rtol=1e-9), E_ok
    k0 = _A_ION * math.exp(-(_B_ION / (E_ok[0] * _E0 / 2.5e25 * 1e21)) ** 2)
    t = 2e-9 * np.arange(1, 11)
    assert np.allclose(ce_ok, c0 * np.exp(k0 * t), rtol=1e-9), (ce_ok / (c0 * np.exp(k0 * t)))
    alive, sp = np.asarray(st.alive), np.asarray(st.species)
    new = alive & (np.arange(6) >= 2)
    assert new.sum() == 1 and sp[new][0] == 1
    assert float(st.positions[new][0, 0]) == 0.0 and float(st.h[new][0]) == _H
    q = -float(st.counts[0]) + float(np.sum(np.asarray(st.counts)[alive & (sp == 1)]))
    assert abs(q - (-c0 + 1e-6 * c0)) <= 1e-12 * float(st.counts[0])
