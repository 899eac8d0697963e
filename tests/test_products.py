"""Reaction products where the reaction happens (jaxspark.products, chemistry_coupling
"kernel_local"): placement within the host's support, spawning from free slots, growth of the
State when none is left, ledgers, bad input."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import numpy as np
import pytest

import jaxspark
from jaxspark import units
from jaxspark.chemistry.mechanism import Constant, Mechanism, Reaction, Species
from jaxspark.scene import ExternalField, Gas, ParticleSpecies, Scene, Solver, Transport
from jaxspark.state import make_state

NU = 2e9  # 1/s


def _mech():
    return Mechanism((Species("e", -1, units.ELECTRON_MASS), Species("M+", 1, 28.85 * units.AMU)),
                     (Reaction(("e",), ("e", "e", "M+"), Constant(NU), "ionization"),),
                     name="constant_ionisation")


@dataclass(frozen=True)
class _Init:
    """Electron sheets on [0, L]; M+ sheets only on [0, L/2] (the electrons beyond have no
    carrier within their support); ``free`` dead slots appended."""

    n: int = 20
    free: int = 0

    def __call__(self, scene, key):
        a = 1e-4
        xe = (np.arange(self.n) + 0.5) * a
        xi = xe[: self.n // 2] + 0.25 * a
        pos = np.concatenate([xe, xi, np.zeros(self.free)])[:, None]
        c = np.concatenate([np.full(self.n, 1e10), np.full(len(xi), 1e10), np.zeros(self.free)])
        sp = np.concatenate([np.zeros(self.n), np.ones(len(xi)), np.ones(self.free)]).astype(np.int32)
        alive = np.concatenate([np.ones(self.n + len(xi), bool), np.zeros(self.free, bool)])
        return make_state(pos, c, geometry="1d", species=sp, h=1.3 * a, alive=alive, key=key)


def _scene(free=0, spare=1.0, mech=None, species=("e", "M+")):
    sp = {"e": ParticleSpecies("e", -1, units.ELECTRON_MASS, Transport(motion="drift", mobility=0.04)),
          "M+": ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="immobile"))}
    return Scene(name="spawn-slab", geometry="1d", domain=((-1e-2, 1e-2),),
                 species=tuple(sp[s] for s in species), initial=_Init(20, free),
                 external=ExternalField.uniform((-1e6,)), space_charge=True,
                 chemistry=mech or _mech(), gas=Gas(number_density=2.5e25),
                 solver=Solver(field_kernel=None, chemistry_method="exponential",
                               chemistry_substeps=1, chemistry_coupling="kernel_local",
                               limit_chemistry=False, spare_capacity=spare,
                               product_companion=0.0),
                 t_end=2e-10, chunk_steps=5, observe_every=1)


#: free slots of the reference run: 30 + 30 = 60 slots, the size the driver grows a State
#: without free slots to (spare_capacity 1), so the overflow test's recomputed chunk reuses
#: the reference run's compiled chunk
FREE = 30


@functools.lru_cache(maxsize=None)
def _run_with_free_slots():
    scene = _scene(free=FREE)
    return scene, jaxspark.simulate(scene, n_steps=5)


def test_products_spawn_where_no_carrier_and_ledgers_close():
    """The 8 electrons farther than their support 2 h from the last M+ sheet spawn M+
    particles at their own positions (from 30 free slots, counted in the ``spawned``
    observable), once: the spawned ones carry their later products; the other electrons' M+
    goes onto M+ sheets within their support. Each species' count ledger (counts now - at start =
    chemistry_counts - outflow) and the charge close to 1e-12 relative."""
    scene, res = _run_with_free_slots()
    st = res.state
    obs = res.observables
    spawned = np.asarray(obs["spawned"])[-1]
    assert spawned[1] == 8 and spawned[0] == 0
    st0 = scene.initial_state()
    sp, alive = np.asarray(st.species), np.asarray(st.alive)
    new = alive & ~np.asarray(st0.alive)
    x0 = np.asarray(st0.positions[:, 0])
    xe0 = x0[np.asarray(st0.species) == 0]
    xi0 = x0[(np.asarray(st0.species) == 1) & np.asarray(st0.alive)]
    # spawned at the hosts' positions: the electrons beyond 2 h of the last M+ sheet
    xs = np.sort(np.asarray(st.positions[:, 0])[new])
    hosts = np.sort(xe0[xe0 - xi0.max() > 2.0 * float(st0.h[0])])
    assert np.all(sp[new] == 1) and len(xs) == len(hosts) == 8
    # at the host at mid-step of the first step (the Strang split: after half a drift step)
    v_d = 0.04 * 1e6
    assert np.allclose(xs, hosts, rtol=0, atol=v_d * float(np.asarray(obs["dt"])[0]))
    tot0 = np.array([np.asarray(st0.counts)[np.asarray(st0.species) == s].sum() for s in (0, 1)])
    tot1 = np.array([np.asarray(st.counts)[alive & (sp == s)].sum() for s in (0, 1)])
    made = np.asarray(res.totals["chemistry_counts"])
    out = np.asarray(res.totals["outflow_counts"])
    assert np.allclose(tot1 - tot0, made - out, rtol=1e-12, atol=1e-12 * tot1.max())
    assert made[1] == pytest.approx(made[0], rel=1e-12)  # e -> 2e + M+: one M+ per electron
    q = np.asarray(obs["net_charge"])
    q0 = units.ELEMENTARY_CHARGE * (tot0[1] - tot0[0])  # the initial excess of electrons
    assert np.abs(q - q0).max() < 1e-12 * units.ELEMENTARY_CHARGE * tot1.sum()


def test_spawn_overflow_grows_the_state_and_recomputes():
    """No free slot at the start: the driver grows the State (spare_capacity 1: x2 slots) and
    recomputes the chunk; the run matches one started with enough free slots."""
    grown = jaxspark.simulate(_scene(free=0), n_steps=5)
    ref = _run_with_free_slots()[1]
    assert grown.state.positions.shape[0] == 2 * 30
    for s in (0, 1):
        a = np.asarray(grown.state.counts)[np.asarray(grown.state.alive) & (np.asarray(grown.state.species) == s)].sum()
        b = np.asarray(ref.state.counts)[np.asarray(ref.state.alive) & (np.asarray(ref.state.species) == s)].sum()
        assert a == pytest.approx(b, rel=1e-10)
    assert np.asarray(grown.observables["spawned"])[-1][1] == 8


def test_zero_spare_capacity_is_an_error_naming_reaction_and_species():
    with pytest.raises(ValueError, match=r"'ionization'.*'M\+'.*spare_capacity"):
        jaxspark.simulate(_scene(free=0, spare=0.0), n_steps=5)


def test_mechanism_species_missing_from_the_scene():
    """air_analytic's attachment makes M-, which an (e, M+) scene lacks."""
    with pytest.raises(ValueError, match=r"'attachment'.*\['M-'\]"):
        jaxspark.simulate(_scene(free=FREE, mech="air_analytic"), n_steps=1)


def test_non_finite_rate_is_an_error_naming_the_reaction():
    scene = _scene(free=FREE)
    params = scene.default_params()
    params["chemistry"] = jax.tree_util.tree_map(lambda v: v + np.inf, params["chemistry"])
    with pytest.raises(ValueError, match=r"'ionization'.*finite number >= 0"):
        jaxspark.simulate(scene, params, n_steps=1)


def test_negative_rate_is_refused():
    with pytest.raises(ValueError, match="ionization.*>= 0"):
        Mechanism(_mech().species, (Reaction(("e",), ("e", "e", "M+"), Constant(-1.0), "ionization"),))


def test_axisym_products_within_host_support():
    """Leader-tip multi state (axisym rings, n = 200): one electron ring k at a time carries
    1e12 electrons (all others empty); the changes its reactions make (the difference to the
    same stage without it, dt = 1e-13 s) lie within its own support 2 h_k, their |count|-
    weighted centroid within h_k of it (the ledger over 6 hosts), and they conserve charge to
    1e-9 of the electron ring's change (plus the round-off of the totals). The stage is isolated with the applied field only
    (space_charge off): with space charge k's 1.6e-7 C changes the field, hence every rate
    coefficient, at every particle, which showed as changes up to 2.5 h_k away at 1e-3 of the
    largest (not a placement of k's products)."""
    import dataclasses

    from jaxspark.step import chemistry_stage, make_step

    scene = jaxspark.scenes.get("leader-tip", model="multi", n=200, zone_electrons=0)
    scene = dataclasses.replace(scene, space_charge=False)
    st = scene.initial_state()
    sp = np.asarray(st.species)
    e = np.flatnonzero((sp == 0) & np.asarray(st.alive))
    stepper = make_step(scene)
    params = scene.default_params()
    nbrs = stepper.neighbors(st)
    z = np.array([-1.0, 1.0, -1.0])

    @jax.jit  # one compile for the 7 stages
    def stage_fn(c):
        s = st._replace(counts=c)
        env = stepper.environment(s, params, nbrs)
        new, _ = chemistry_stage(scene, s, env, params, 1e-13)
        return new.counts, new.positions, new.species, new.alive

    def stage(c):
        counts, pos, spn, alive = (np.asarray(x) for x in stage_fn(jax.numpy.asarray(c)))
        return np.where(alive, counts, 0.0), pos, spn, alive

    alive0 = np.asarray(st.alive)
    c0 = np.asarray(st.counts).copy()
    c0[e] = 0.0
    base, pos_b, sp_b, alive_b = stage(c0)
    spawn_b = pos_b[alive_b & ~alive0]
    for k in np.random.default_rng(0).choice(e, size=6, replace=False):
        c = c0.copy()
        c[k] = 1e12
        got, pos, spn, alive = stage(c)
        d = got - base
        d[k] -= 1e12
        # charge: the two stages' totals differ by k's initial charge only (a spawned slot may
        # hold another species in the two stages: each total with its own species)
        q = z[spn] @ got - z[sp_b] @ base - z[0] * 1e12
        scale = np.abs(got).sum() + np.abs(base).sum()
        assert abs(q) <= 1e-9 * abs(d[k]) + 1e-14 * scale, (k, q, d[k], scale)
        h = float(st.h[k])
        x = np.asarray(st.positions)[k]
        r = np.linalg.norm(pos - x, axis=1)
        # particles spawned here and not in the stage without k: at x_k
        for p in pos[alive & ~alive0]:
            if not (len(spawn_b) and np.min(np.linalg.norm(spawn_b - p, axis=1)) < 1e-12):
                assert np.linalg.norm(p - x) <= 1e-12 * h
        # the carriers already there (below 1e-3 of the largest change: rounding of the
        # differences of the stages)
        off = alive0 & (np.abs(d) > 1e-3 * np.abs(d).max())
        off[k] = False
        assert off.any() and r[off].max() <= 2.0 * h * (1 + 1e-9), (k, r[off].max() / h)
        w = np.where(off, np.abs(d), 0.0)
        centroid = np.linalg.norm((w[:, None] * pos).sum(0) / w.sum() - x)
        assert centroid <= h, (k, centroid / h)


def _recombining_pairs(companion):
    """Two co-located groups of immobile sheets (h = 1e-4 m): at x = 0 electrons, M+ and M-
    (1e13, 1.2e13, 2e12 m^-2: neutral), at x = 0.8 h M+ and M- (3e12, 1e12); reactions
    e + M+ -> and M+ + M- -> (2e-11 m^3/s each, hosts e and M+). One step of 1e-9 s without
    space charge (the rates then do not depend on the charges). Returns (initial, final)
    State."""
    mech = Mechanism((Species("e", -1, units.ELECTRON_MASS), Species("M+", 1, 28.85 * units.AMU),
                      Species("M-", -1, 32.0 * units.AMU)),
                     (Reaction(("e", "M+"), (), Constant(2e-11), "recombination_ei"),
                      Reaction(("M+", "M-"), (), Constant(2e-11), "recombination_ii")),
                     name="recombination")
    h = 1e-4
    pos = np.array([[0.0], [0.0], [0.0], [0.8 * h], [0.8 * h]])
    counts = np.array([1e13, 1.2e13, 2e12, 3e12, 1e12])
    sp = np.array([0, 1, 2, 1, 2], np.int32)

    def init(scene, key):
        return make_state(pos, counts, geometry="1d", species=sp, h=h, key=key)

    imm = Transport(motion="immobile")
    scene = Scene(name="recombining-pairs", geometry="1d", domain=((-1e-2, 1e-2),),
                  species=(ParticleSpecies("e", -1, units.ELECTRON_MASS, imm),
                           ParticleSpecies("M+", 1, 28.85 * units.AMU, imm),
                           ParticleSpecies("M-", -1, 32.0 * units.AMU, imm)),
                  initial=init, external=ExternalField.uniform((-1e6,)), space_charge=False,
                  chemistry=mech, gas=Gas(number_density=2.5e25),
                  solver=Solver(field_kernel=None, chemistry_method="exponential",
                                chemistry_substeps=1, chemistry_coupling="kernel_local",
                                product_companion=companion, dt_fixed=1e-9),
                  t_end=1e-9)
    st0 = scene.initial_state()
    return st0, jaxspark.simulate(scene, n_steps=1).state


def test_consumed_reactants_come_from_the_hosts_companions():
    """A reaction at host k changes only k and its companions where they exist
    (product_companion 0.25): each co-located group's net charge is unchanged by
    recombination (e + M+ at the electrons takes the M+ of the group at x = 0, M+ + M- at each
    M+ sheet takes its own group's M-), to round-off, and charge in all is conserved. Taken
    from the carriers in the host's support instead (the routing before), the electrons' M+
    comes also from the sheet at 0.8 h and the M+ sheets' M- from both groups: the x = 0 group
    is left charged by ~8 % of its electrons' loss (kernel shares, W(0.8 h) / W(0) = 0.42:
    ~0.10 A - 0.18 B_1 + 0.46 B_3, A, B_1, B_3 the three hosts' events; 7.7 % measured)."""
    z = np.array([-1.0, 1.0, -1.0])
    st0, st = _recombining_pairs(0.25)
    c0, c = np.asarray(st0.counts), np.asarray(st.counts)
    assert np.all(np.asarray(st.alive)[:5]) and np.all(c[:5] > 0)
    q0 = z[np.asarray(st0.species)] * c0
    q = z[np.asarray(st.species)] * np.where(np.asarray(st.alive), c, 0.0)
    lost = c0[0] - c[0]
    assert lost > 1e-4 * c0[0]                      # the electrons recombined
    assert abs(q.sum() - q0.sum()) <= 1e-12 * np.abs(c0).sum()
    assert abs(q[:3].sum() - q0[:3].sum()) <= 1e-12 * c0[1], (q[:3].sum() - q0[:3].sum(), lost)
    assert abs(q[3:5].sum() - q0[3:5].sum()) <= 1e-12 * c0[1]
