"""The streamer-benchmark scene (Bagheri et al. 2018): build, initial state, initial field
against an independent reference, a short run's charge ledger with the electrode currents."""

import dataclasses
import math

import jax
import numpy as np
import pytest
from scipy.special import erf

import jaxspark
from jaxspark import units
from jaxspark.validate import ConfigError

E_CHARGE = units.ELEMENTARY_CHARGE
L = 1.25e-2
SMALL = dict(spacing=5e-4, levels=2, mesh=32)  # ~550 particles: the cheapest sensible scene


def _reference_axis_field(V=18.75e3, z0=1e-2, w=0.4e-3, n0=5e18, n_img=20):
    """(max |E_z|, z) on the axis: the Gaussian ion seed's field (erf form of the enclosed
    charge) with its images in the two planes (grounded and at V: the images of the charge
    are those of two grounded planes) plus the electrodes' -V/L; the Neumann wall at r = L is
    31 w away (its images change the axis field by < 1e-3)."""
    z = np.linspace(5e-3, L, 300001)
    q = E_CHARGE * n0 * math.pi**1.5 * w**3

    def ez(zc, sign):
        d = z - zc
        a = np.abs(d) / w
        enc = q * (erf(a) - 2.0 / math.sqrt(math.pi) * a * np.exp(-a * a))
        return sign * enc / (4 * math.pi * units.EPS0 * np.maximum(d * d, 1e-30)) * np.sign(d)

    Ez = -V / L + sum(ez(2 * m * L + z0, 1.0) + ez(2 * m * L - z0, -1.0)
                      for m in range(-n_img, n_img + 1))
    k = int(np.argmax(np.abs(Ez)))
    return float(abs(Ez[k])), float(z[k])


def test_scene_builds_with_the_benchmark_setup():
    sc = jaxspark.scenes.get("streamer-benchmark", case=1)
    assert "streamer-benchmark" in jaxspark.scenes.names()
    assert sc.geometry == "axisym" and sc.domain == ((0.0, L), (0.0, L))
    assert sc.electrodes == ("z_min", "z_max")
    assert sc.boundary.side("z_max") == ("dirichlet", 18.75e3)
    assert sc.boundary.side("r_max") == ("neumann", 0.0)
    assert sc.t_end == pytest.approx(16e-9)
    assert jaxspark.scenes.get("streamer-benchmark", case=2).t_end == pytest.approx(24e-9)
    st = sc.initial_state()
    n = st.positions.shape[0]
    assert 1e3 <= n <= 1e4
    sp = np.asarray(st.species)
    c = np.asarray(st.counts)
    vol = math.pi * L**2 * L
    # background electrons: n_bg times the box volume (the cell quadrature is exact for it)
    np.testing.assert_allclose(c[sp == 0].sum(), 1e13 * vol, rtol=1e-10)
    # ions: background + the Gaussian seed's n0 pi^1.5 w^3 (all of it lies inside the box)
    seed = 5e18 * math.pi**1.5 * (0.4e-3) ** 3
    np.testing.assert_allclose(c[sp == 1].sum() - 1e13 * vol, seed, rtol=2e-3)
    # nonuniform: finer near the axis
    h = np.asarray(st.h)
    r = np.asarray(st.positions[:, 0])
    assert h[r < 1e-3].max() < h[r > 8e-3].min()


def test_case_two_background():
    st = jaxspark.scenes.get("streamer-benchmark", case=2, **SMALL).initial_state()
    c, sp = np.asarray(st.counts), np.asarray(st.species)
    np.testing.assert_allclose(c[sp == 0].sum(), 1e9 * math.pi * L**3, rtol=1e-10)


def test_bad_input():
    for case in (0, 4, True):
        with pytest.raises(ConfigError, match="case"):
            jaxspark.scenes.get("streamer-benchmark", case=case)
    with pytest.raises(ConfigError, match="negative .*streamer"):
        jaxspark.scenes.get("streamer-benchmark", voltage=-18.75e3)
    with pytest.raises(ConfigError, match="mesh >= "):
        jaxspark.scenes.get("streamer-benchmark", spacing=1e-4, mesh=32)
    with pytest.raises(ConfigError, match="spacing"):
        jaxspark.scenes.get("streamer-benchmark", spacing=-1.0)


def test_mobile_pair_list_leaves_out_ion_pairs_and_changes_no_result():
    """pair_list "mobile" (cases 1, 2) drops exactly the pairs of two ions from the list; the
    electrons and the ions they ionise evolve as with every pair (3 steps with an electron
    cloud of 1e-3 x the ion density at the seed, in its enhanced field), since no operator of
    this scene sums ions over ions."""
    import jax.numpy as jnp

    from jaxspark.step import make_step

    runs = {}
    for pl in ("all", "mobile"):
        sc = jaxspark.scenes.get("streamer-benchmark", pair_list=pl, **SMALL)
        assert sc.solver.pair_list == pl
        st = sc.initial_state()
        sp = np.asarray(st.species)
        c = np.array(st.counts)
        n = len(sp) // 3  # e, M+, M- on the same lattice, in this order
        c[:n] = np.maximum(c[:n], 1e-3 * c[n:2 * n])
        st = st._replace(counts=jnp.asarray(c))
        stepper = make_step(sc)
        p = sc.default_params()
        nbrs = stepper.neighbors(st)
        idx = np.asarray(nbrs.idx)
        runs[pl] = dict(idx=idx[:, idx[0] < len(sp)], made=np.zeros(3))
        for _ in range(3):
            st, nbrs, info = stepper.step(st, p, nbrs)
            assert not bool(info.overflow)
            runs[pl]["made"] += np.asarray(info.chemistry_counts)
        runs[pl]["state"] = st
    k, j = runs["all"]["idx"]
    ion_pairs = (sp[k] > 0) & (sp[j] > 0)
    assert 0.3 < ion_pairs.mean() < 0.6  # ~4/9 of the pairs join two of the two ion species
    km, jm = runs["mobile"]["idx"]
    assert set(zip(km.tolist(), jm.tolist())) == set(zip(k[~ion_pairs].tolist(), j[~ion_pairs].tolist()))
    a, b = runs["all"]["state"], runs["mobile"]["state"]
    made = runs["all"]["made"]  # positive and negative ions were made (ionisation, attachment)
    assert made[1] > 100.0 and made[2] > 100.0
    np.testing.assert_allclose(np.asarray(b.counts), np.asarray(a.counts), rtol=1e-12, atol=0)
    np.testing.assert_allclose(np.asarray(b.positions), np.asarray(a.positions), rtol=0, atol=1e-15)
    with pytest.raises(ConfigError, match="pair_list"):
        jaxspark.scenes.get("streamer-benchmark", case=3, pair_list="mobile", **SMALL)
    with pytest.raises(ConfigError, match="pair_list"):
        jaxspark.scenes.get("streamer-benchmark", pair_list="ions", **SMALL)
    assert jaxspark.scenes.get("streamer-benchmark", case=3, **SMALL).solver.pair_list == "all"
    sc = jaxspark.scenes.get("streamer-benchmark", **SMALL)
    with pytest.raises(ValueError, match="pair_list.*adapt_h"):
        dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, adapt_h=True))


def test_initial_field_maximum_against_the_seed_field_plus_background():
    """max |E| and its z at t = 0 against the erf-form axis field of the Gaussian seed with its
    images plus 1.5 MV/m (8.28 MV/m at z = 9.61 mm); the particle and mesh representation
    (spacing 0.1 mm, mesh 0.1 mm, w = 0.4 mm) smooths the seed: within 8 %, z within 0.1 mm,
    and closer on a finer resolution."""
    Eref, zref = _reference_axis_field()
    got = []
    for kw in (dict(spacing=2e-4, mesh=64), dict(spacing=1e-4, mesh=128, fine_radius=1e-3)):
        sc = jaxspark.scenes.get("streamer-benchmark", **kw)
        st = sc.initial_state()
        from jaxspark.scenes.streamer_benchmark import max_field_on_mesh

        val, zmax = jax.jit(lambda s, sc=sc: max_field_on_mesh(sc, s))(st)
        got.append({"max_field": float(val), "max_field_z": float(zmax)})
    fine = got[-1]
    assert abs(fine["max_field"] - Eref) < 0.08 * Eref
    assert abs(fine["max_field_z"] - zref) < 1e-4
    assert abs(fine["max_field"] - Eref) < abs(got[0]["max_field"] - Eref)
    assert fine["max_field_z"] < 1e-2  # below the seed, toward the grounded plane


def test_short_run_conserves_charge_with_the_electrode_charge():
    """Five steps of the compiled step: what the electrodes absorbed, the outflow and the
    chemistry close the charge ledger (the run driver's electrode_current observable is the
    same per-step electrode_charge summed per block: tests/test_electrodes.py)."""
    from jaxspark.step import make_step

    sc = jaxspark.scenes.get("streamer-benchmark", **SMALL)
    st = sc.initial_state()
    # electrons start 0.248 mm higher (the top row of the 0.5 mm band 2 um below the anode):
    # drifting up at ~1e5 m/s, that row reaches the anode within the first steps
    up = np.where(np.asarray(st.species) == 0, 2.48e-4, 0.0)
    st0 = st = st._replace(positions=st.positions.at[:, 1].add(up))
    stepper = make_step(sc)
    params = sc.default_params()
    nbrs = stepper.neighbors(st)
    q_el = np.zeros(2)
    out = made = 0.0
    z = np.asarray(sc.charge_numbers, float)
    for _ in range(5):
        st, nbrs, info = stepper.step(st, params, nbrs)
        assert not bool(info.overflow)
        q_el += np.asarray(info.electrode_charge)
        out += float(np.sum(info.outflow_charge))
        made += E_CHARGE * float(np.sum(z * np.asarray(info.chemistry_counts)))
    assert q_el[1] < 0.0 and q_el[0] == 0.0  # electrons absorbed by the anode only
    np.testing.assert_allclose(out, q_el.sum(), rtol=1e-12)  # the r = R wall reflects
    charge = lambda s: E_CHARGE * float(np.sum(np.where(np.asarray(s.alive), z[np.asarray(s.species)]  # noqa: E731
                                                            * np.asarray(s.counts), 0.0)))
    scale = E_CHARGE * float(np.sum(np.asarray(st0.counts)))
    assert abs(charge(st) - charge(st0) - made + q_el.sum()) <= 1e-9 * scale
    obs = jax.jit(lambda s: {ob.name: ob(sc, s) for ob in sc.observers})(st)
    for name, v in obs.items():
        assert np.isfinite(float(v)), name
    assert 8e-3 < float(obs["max_field_z"]) < 1e-2  # still below the seed after 5 steps


@pytest.mark.slow
def test_longer_run_stays_finite():
    """0.5 ns of case 1 at the small resolution: finite diagnostics, a closed ledger, a
    maximum field above the background."""
    sc = jaxspark.scenes.get("streamer-benchmark", **SMALL)
    res = jaxspark.simulate(sc, t_end=0.5e-9)
    obs = res.observables
    assert res.stop_reason == "t_end"
    for name in ("max_field", "max_field_z", "max_electron_density", "electrode_current"):
        assert np.all(np.isfinite(np.asarray(obs[name]))), name
    assert np.all(np.asarray(obs["max_field"]) > 1.5e6)
    assert np.max(np.diff(np.concatenate([[0.0], np.asarray(obs["time"])]))) <= 1e-10 * (1 + 1e-9)


@pytest.mark.slow  # ~40-60 s on the shared 2 cores (compiling the case-3 environment)
def test_case_three_photoionisation_pairs():
    """One photoionisation stage at the seed (ionisation in its field): electrons and ions get
    the same number of new entities, and that number matches the plane-integrated Helmholtz
    solution between the two absorbing planes (the Neumann wall loses nothing):
    int S dV = scale sum_j A_j sum_k I_k g_j(z_k), g(z) = (1 - (sinh(l (L - z)) + sinh(l z))
    / sinh(l L)) / l^2 (1-D Dirichlet Green's function integrated over z)."""
    from jaxspark.field.photoionisation import coefficients_si
    from jaxspark.photo import photoionisation_changes
    from jaxspark.step import make_step
    from jaxspark.transport import scene_mechanism

    sc = jaxspark.scenes.get("streamer-benchmark", case=3, **SMALL)
    assert sc.photoionisation is not None and sc.t_end == pytest.approx(15e-9)
    st = sc.initial_state()
    # electrons as dense as the seed ions: a strong ionisation source around the seed
    sp = np.asarray(st.species)
    ions = np.asarray(st.counts)[sp == 1]
    st = st._replace(counts=st.counts.at[np.flatnonzero(sp == 0)].set(ions))
    p = sc.default_params()
    stepper = make_step(sc)
    env = stepper.environment(st, p, stepper.neighbors(st))
    dt = 1e-11
    dc = np.asarray(jax.jit(lambda s, e: photoionisation_changes(sc, s, e, p, dt))(st, env))
    made_e, made_i = dc[sp == 0].sum(), dc[sp == 1].sum()
    assert made_e > 0 and np.all(dc >= 0) and np.all(dc[sp == 2] == 0)
    np.testing.assert_allclose(made_i, made_e, rtol=1e-12)
    # reference: ionisations per second at the electron particles, the 1-D plane integral
    mech = scene_mechanism(sc)
    n = st.positions.shape[0]
    R_ion = np.asarray(mech.reaction_rates(env.densities, env.E_abs, np.full(n, sc.gas.number_density),
                                           st.gas_temperature, None, None))[:, 0]
    I = np.where(sp == 0, R_ion * np.asarray(env.volume), 0.0)
    z = np.asarray(st.positions[:, 1])
    ph = sc.photoionisation
    A, lam = coefficients_si(ph.pressure, ph.o2_fraction)
    scale = ph.efficiency * ph.quench_pressure / (ph.pressure + ph.quench_pressure)
    ref = 0.0
    for a, l in zip(A, lam):
        g = (1.0 - (np.sinh(l * (L - z)) + np.sinh(l * z)) / np.sinh(l * L)) / l**2
        ref += a * np.sum(I * g)
    ref *= scale * dt
    assert abs(made_e - ref) < 0.1 * ref


def test_toml_scene_file_builds_the_registered_scene():
    """examples/streamer_case1.toml (through the CLI's reader) is the registered scene with its
    defaults; the reader refuses an unknown override key."""
    import os

    from jaxspark.cli import build_scene
    from jaxspark.toml_scene import loads_scene_toml, read_scene_toml

    path = os.path.join(os.path.dirname(__file__), "..", "examples", "streamer_case1.toml")
    defaults = dict(jaxspark.scenes.defaults("streamer-benchmark"))
    spec = read_scene_toml(path, known_scenes=jaxspark.scenes.names(), defaults=defaults)
    assert spec["run"]["t_end"] == pytest.approx(16e-9)
    assert set(spec["overrides"]) == set(defaults)  # every knob written out
    got = build_scene(spec)
    want = jaxspark.scenes.get("streamer-benchmark")
    assert got == want and got.to_dict() == want.to_dict()
    with pytest.raises(ConfigError, match="spacng"):
        loads_scene_toml('scene = "streamer-benchmark"\n[overrides]\nspacng = 1e-4\n',
                         defaults=defaults)


def test_log_external_scales_the_electrode_voltage():
    """params["log_external"] = ln s in the bounded scene is the scene at s x the voltage: the
    step's field at the particles and the max_field observer agree with those of a scene built
    at 1.2 x 18.75 kV (the wall potentials enter the mesh solve linearly); without params the
    observer uses the scene's own voltage."""
    from jaxspark.bounded import self_field
    from jaxspark.scenes.streamer_benchmark import MaxField
    from jaxspark.step import _self_field

    kw = dict(spacing=1e-3, levels=1, fine_radius=1.25e-2, mesh=16)
    sc = jaxspark.scenes.get("streamer-benchmark", **kw)
    hi = jaxspark.scenes.get("streamer-benchmark", voltage=1.2 * 18.75e3, **kw)
    st = sc.initial_state()
    p = dict(sc.default_params(), log_external=jax.numpy.asarray(math.log(1.2)))
    ob = MaxField("value")
    got_E, got_max, nominal = jax.jit(lambda s: (_self_field(sc, s, p)[0], ob(sc, s, p), ob(sc, s)))(st)
    want_E, want_max = jax.jit(lambda s: (self_field(hi, s), ob(hi, s)))(st)
    np.testing.assert_allclose(np.asarray(got_E), np.asarray(want_E), rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(float(got_max), float(want_max), rtol=1e-12)
    assert float(nominal) < float(want_max) - 2e5  # 0.3 MV/m more background at 1.2 x V


def test_semi_implicit_drift_lifts_the_dielectric_limit():
    """The scene's default drift is semi-implicit (mu / (1 + dt sigma / eps0)): no dielectric
    limit on dt; the explicit scheme keeps it: at most 0.5 eps0 / sigma (the chemistry's
    conductivity growth only shortens it), sigma = e n_e mu(E) at the densest electron
    particle with the benchmark's mobility mu = 2.3987 E^-0.26 m^2/(V s) written out here."""
    import jax.numpy as jnp

    from jaxspark.step import LIMITER_INDEX, dt_limits, make_step

    si = jaxspark.scenes.get("streamer-benchmark", **SMALL)
    assert si.solver.drift_scheme == "semi_implicit" and si.solver.ring_nodes == 3
    ex = jaxspark.scenes.get("streamer-benchmark", drift_scheme="explicit", **SMALL)
    with pytest.raises(ConfigError, match="drift_scheme"):
        jaxspark.scenes.get("streamer-benchmark", drift_scheme="implicit", **SMALL)
    st = si.initial_state()
    sp = np.asarray(st.species)
    # a dense electron cloud at the seed (1e6 x the background: n_e ~ 1e19 m^-3)
    r2 = np.sum((np.asarray(st.positions) - np.array([0.0, 1e-2])) ** 2, axis=1)
    st = st._replace(counts=st.counts * jnp.asarray(np.where((sp == 0) & (r2 < 1e-6), 1e6, 1.0)))
    d = LIMITER_INDEX["dielectric"]
    stepper = make_step(ex)
    p = ex.default_params()
    env = stepper.environment(st, p, stepper.neighbors(st))  # the drift scheme does not enter
    got = jax.jit(lambda s, e: {n: dt_limits(sc, s, e, p, jnp.inf)[d]
                                for n, sc in (("si", si), ("ex", ex))})(st, env)
    got = {n: float(v) for n, v in got.items()}
    ne = np.where(sp == 0, np.asarray(env.densities)[:, 0], 0.0)
    k = int(np.argmax(ne))
    sigma = E_CHARGE * ne[k] * 2.3987 * float(np.asarray(env.E_abs)[k]) ** -0.26
    assert sigma / units.EPS0 > 1e9
    assert math.isinf(got["si"])
    assert 0.0 < got["ex"] <= 0.5 * units.EPS0 / sigma * (1 + 1e-6)
