"""Bounded scenes in the step: the mesh field with electrodes, absorption at the electrodes and
the charge ledger per electrode (jaxspark.bounded, jaxspark.walls, Scene.boundary)."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import simulate, units
from jaxspark.field import Boundary
from jaxspark.scene import ExternalField, ParticleSpecies, Scene, Solver, Transport
from jaxspark.state import make_state
from jaxspark.step import make_step
from jaxspark.walls import wall_update

E_CHARGE = units.ELEMENTARY_CHARGE
R, L = 1e-2, 1e-2
MU_E, MU_I = 0.05, 0.02  # m^2/(V s)


@dataclass(frozen=True)
class Lattice:
    """n x n rings on cell centres of the box, electrons (species 0) and, if ions, the same
    again as species 1; counts c, h = 1.3 spacing."""

    n: int = 8
    counts: float = 1e3
    ions: bool = True

    def __call__(self, scene, key):
        s = R / self.n
        r = (np.arange(self.n) + 0.5) * s
        z = (np.arange(self.n) + 0.5) * (L / self.n)
        rr, zz = np.meshgrid(r, z, indexing="ij")
        pos = np.stack([rr.ravel(), zz.ravel()], 1)
        k = 2 if self.ions else 1
        sp = np.repeat(np.arange(k, dtype=np.int32), len(pos))
        return make_state(np.concatenate([pos] * k), np.full(k * len(pos), self.counts),
                          geometry="axisym", species=sp, h=1.3 * s, key=key)


def _boundary(v_lo=0.0, v_hi=1000.0, r_side="neumann"):
    return Boundary("axisym", ((0.0, R), (0.0, L)), {"r_max": r_side, "z_min": v_lo, "z_max": v_hi})


def _scene(boundary=None, space_charge=False, ions=True, n=8, counts=1e3, dt=5e-8, mesh=(32, 32),
           **solver):
    e = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=MU_E))
    ion = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="drift", mobility=MU_I))
    sv = dict(field_method="auto", mesh=mesh, dt_fixed=dt)
    sv.update(solver)
    return Scene("bounded-test", "axisym", ((0.0, R), (0.0, L)), (e, ion) if ions else (e,),
                 initial=Lattice(n, counts, ions), boundary=_boundary() if boundary is None else boundary,
                 solver=Solver(**sv), space_charge=space_charge, t_end=1e-6, observe_every=1,
                 chunk_steps=25)


def test_uniform_field_between_electrodes():
    """No charge: E = -(V_hi - V_lo) / L along z, 0 along r, at every particle."""
    sc = _scene(_boundary(-200.0, 800.0))
    st = sc.initial_state()
    env = make_step(sc).environment(st, sc.default_params(), None)
    E = np.asarray(env.E)
    np.testing.assert_allclose(E[:, 1], -1000.0 / L, rtol=1e-10)
    assert np.max(np.abs(E[:, 0])) < 1e-8 * 1000.0 / L
    assert sc.electrodes == ("z_min", "z_max")


def test_electrodes_absorb_and_book_their_charge():
    """Electrons drift up at mu_e E, ions down at mu_i E (no space charge): exactly those with
    z0 + v T > L (electrons) / z0 - v T < 0 (ions) are absorbed, each electrode books their
    charge, the ledger closes, and the current integrates to the absorbed charge."""
    sc = _scene()
    st0 = sc.initial_state()
    T = 1.05e-6  # 21 steps of 50 ns; no particle lands on a wall
    res = simulate(sc, t_end=T)
    E = 1000.0 / L
    z0 = np.asarray(st0.positions[:, 1])
    sp = np.asarray(st0.species)
    c = np.asarray(st0.counts)
    out_e = (sp == 0) & (z0 + MU_E * E * T > L)
    out_i = (sp == 1) & (z0 - MU_I * E * T < 0)
    assert out_e.sum() > 0 and out_i.sum() > 0 and (~(out_e | out_i)).sum() > 0
    alive = np.asarray(res.state.alive)
    np.testing.assert_array_equal(alive, ~(out_e | out_i))
    q = res.observables["electrode_charge"][-1]
    np.testing.assert_allclose(q[1], -E_CHARGE * c[out_e].sum(), rtol=1e-12)  # anode: electrons
    np.testing.assert_allclose(q[0], E_CHARGE * c[out_i].sum(), rtol=1e-12)   # cathode: ions
    np.testing.assert_allclose(np.sum(res.observables["outflow_charge"][-1]), np.sum(q), rtol=1e-12)
    # charge ledger: Q(T) - Q(0) + outflow = 0
    q0 = E_CHARGE * np.sum(np.where(sp == 0, -c, c))
    qT = float(np.sum(res.observables["charge"][-1]))
    assert abs(qT - q0 + float(np.sum(q))) <= 1e-12 * E_CHARGE * c.sum()
    # the current (A, per observation row) integrates to the absorbed charge
    t = np.concatenate([[0.0], np.asarray(res.observables["time"])])
    I = np.asarray(res.observables["electrode_current"])
    np.testing.assert_allclose((I * np.diff(t)[:, None]).sum(0), q, rtol=1e-10)


def test_walls_reflect_at_neumann_and_axis_absorb_at_electrodes():
    sc = _scene(ions=False)
    pos = jnp.asarray([[R + 1e-4, 5e-3], [-2e-4, 5e-3], [5e-3, L + 1e-4], [5e-3, -1e-4],
                       [R + 1e-4, L + 2e-4], [5e-3, 5e-3]])
    vel = jnp.asarray([[1.0, 2.0], [-3.0, 4.0], [5.0, 6.0], [7.0, -8.0], [1.0, 1.0], [0.5, 0.5]])
    p, v, inside, absorbed = wall_update(sc, pos, vel)
    np.testing.assert_allclose(p[0], [R - 1e-4, 5e-3], rtol=1e-12)
    np.testing.assert_allclose(v[0], [-1.0, 2.0])
    np.testing.assert_allclose(p[1], [2e-4, 5e-3], rtol=1e-12)
    np.testing.assert_allclose(v[1], [3.0, 4.0])
    np.testing.assert_array_equal(np.asarray(inside), [True, True, False, False, False, True])
    np.testing.assert_array_equal(np.asarray(absorbed),
                                  [[0, 0], [0, 0], [0, 1], [1, 0], [0, 1], [0, 0]])


def test_open_side_is_refused_by_the_mesh_field():
    b = Boundary("axisym", ((0.0, R), (0.0, L)), {"r_max": "open", "z_min": 0.0, "z_max": 0.0})
    with pytest.raises(ValueError, match="r_max"):  # the mesh solver needs Neumann/Dirichlet at r_max
        _scene(b)


def _image_field(zq, q, z, L_, n_img=30):
    """E_z on the axis of a point charge q at (0, zq) between grounded planes z = 0, L
    (image series)."""
    k = 1.0 / (4 * np.pi * units.EPS0)
    ez = np.zeros_like(z)
    for m in range(-n_img, n_img + 1):
        for zi, s in ((2 * m * L_ + zq, 1.0), (2 * m * L_ - zq, -1.0)):
            d = z - zi
            ez += s * k * q * np.sign(d) / d**2
    return ez


@dataclass(frozen=True)
class OneCharge:
    def __call__(self, scene, key):
        pos = np.array([[0.0, 0.4 * L], [0.0, 0.8 * L], [0.3 * R, 0.8 * L]])
        return make_state(pos, np.array([1e8, 1.0, 1.0]), geometry="axisym",
                          species=np.array([1, 0, 0], np.int32), h=2.5e-4, key=key)


def test_step_field_of_a_charge_between_grounded_planes():
    """The step's field at a probe particle far from a compact charge on the axis matches the
    image series (the r = R wall is 2.5 L away from the axis: its effect is below 1e-3)."""
    Rw = 2.5 * L
    b = Boundary("axisym", ((0.0, Rw), (0.0, L)), {"r_max": "neumann", "z_min": 0.0, "z_max": 0.0})
    e = ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="immobile"))
    ion = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="immobile"))
    sc = Scene("bounded-test", "axisym", ((0.0, Rw), (0.0, L)), (e, ion), initial=OneCharge(),
               boundary=b, solver=Solver(field_method="mesh", mesh=(320, 128), dt_fixed=1e-9),
               t_end=1e-8)
    st = sc.initial_state()
    E = np.asarray(make_step(sc).environment(st, sc.default_params(), None).E)
    q = 1e8 * E_CHARGE
    ref = _image_field(0.4 * L, q, np.array([0.8 * L]), L)[0]
    assert abs(E[1, 1] - ref) < 5e-3 * abs(ref)
    assert abs(E[1, 0]) < 1e-6 * abs(ref)  # on the axis: no radial field


@pytest.mark.slow  # ~40 s on the shared 2 cores, mostly compiling the mesh's backward pass
def test_gradient_through_the_mesh_step():
    """d(mean final electron z)/d(log mu_e) through a run with space charge on the mesh,
    against central finite differences."""
    sc = _scene(space_charge=True, n=4, counts=1e9, dt=2e-8, mesh=(16, 16))
    st = sc.initial_state()
    step = make_step(sc).step_fn

    @jax.jit
    def loss(a):
        p = sc.default_params()
        p = dict(p, log_mobility=p["log_mobility"].at[0].set(a))
        s, _ = jax.lax.scan(lambda c, _: (step(c, p, None)[0], None), st, None, length=3)
        m = (s.species == 0) & s.alive
        return jnp.sum(jnp.where(m, s.positions[:, 1], 0.0)) / jnp.sum(m)

    g = float(jax.jit(jax.grad(loss))(0.0))
    eps = 1e-4
    fd = (float(loss(eps)) - float(loss(-eps))) / (2 * eps)
    assert np.isfinite(g) and g != 0.0
    assert abs(g - fd) <= 1e-5 * abs(fd)


def test_scene_boundary_validation():
    with pytest.raises(ValueError, match="free space"):
        _scene(field_method="direct")
    with pytest.raises(ValueError, match="Solver.mesh"):
        _scene(mesh=None)
    with pytest.raises(ValueError, match="box equal"):
        _scene(Boundary("axisym", ((0.0, 2 * R), (0.0, L)), {"r_max": "neumann", "z_min": 0.0,
                                                             "z_max": 1.0}))
    with pytest.raises(ValueError, match="boundary"):
        Scene("x", "axisym", ((0.0, R), (0.0, L)), _scene().species, initial=Lattice(),
              solver=Solver(field_method="mesh", mesh=(8, 8)))
    with pytest.raises(ValueError, match="ExternalField"):
        Scene("x", "axisym", ((0.0, R), (0.0, L)), _scene().species, initial=Lattice(),
              boundary=_boundary(), external=ExternalField.uniform((0.0, 1.0)),
              solver=Solver(field_method="auto", mesh=(8, 8)))
    with pytest.raises(ValueError, match="too coarse|integers"):
        _scene(mesh=(2, 2))


def test_induced_current_of_charges_drifting_between_the_planes():
    """Shockley-Ramo in the planar gap: electrons drifting up at v = mu_e V / L induce
    I_zmax = sum q v / L = -I_zmin (analytic, the electrons alive at each row), the induced charge
    Q_zmax = -sum q z / L, and between rows -dQ/dt equals the current (its time integral)."""
    sc = _scene(ions=False, n=4, dt=4.5e-8)  # no electron reaches z = L exactly at a step
    st0 = sc.initial_state()
    res = simulate(sc, t_end=23 * 4.5e-8)
    obs = res.observables
    t = np.asarray(obs["time"])
    v = MU_E * 1000.0 / L
    z0 = np.asarray(st0.positions[:, 1])
    q = -E_CHARGE * np.asarray(st0.counts)
    z = z0[None, :] + v * t[:, None]
    alive = z <= L
    assert alive[-1].sum() < alive[0].sum() and alive[-1].sum() > 0  # some absorbed on the way
    I = np.asarray(obs["induced_current"])
    I_ref = np.sum(np.where(alive, q * v / L, 0.0), axis=1)
    np.testing.assert_allclose(I[:, 1], I_ref, rtol=1e-8)
    np.testing.assert_allclose(I[:, 0], -I_ref, rtol=1e-8)
    Q = np.asarray(obs["induced_charge"])
    np.testing.assert_allclose(Q[:, 1], -np.sum(np.where(alive, q * z / L, 0.0), axis=1), rtol=1e-8)
    np.testing.assert_allclose(Q[:, 0], -np.sum(np.where(alive, q * (L - z) / L, 0.0), axis=1), rtol=1e-8)
    same = np.all(alive[1:] == alive[:-1], axis=1)  # rows with no absorption in between
    assert same.sum() >= 5
    dQ = np.diff(Q, axis=0)[same]
    np.testing.assert_allclose(-dQ, (I[1:] * np.diff(t)[:, None])[same], rtol=1e-8)


def test_induced_current_needs_a_planar_gap():
    from jaxspark.walls import induced_current, planar_gap

    b = _boundary(r_side=0.0)  # the outer wall is an electrode too: not a planar gap
    sc = _scene(b, ions=False, n=4)
    assert planar_gap(b) is None and planar_gap(_boundary()) == 1
    with pytest.raises(ValueError, match="planar gap"):
        induced_current(sc, sc.initial_state())
    res = simulate(sc, t_end=1e-7)
    assert "induced_current" not in res.observables and "electrode_current" in res.observables
