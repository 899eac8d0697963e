"""Scene construction, validation of bad input, and the scene registry."""

import math

import pytest

import jaxspark.scenes as scenes
from jaxspark import units
from jaxspark.scene import (ExternalField, Gas, LIMITERS, ParticleSpecies, Safety, Scene, Solver,
                            Transport)
from jaxspark.scenes.validation import GaussianLattice
from jaxspark.validate import ConfigError

E_SPECIES = ParticleSpecies("e", -1, units.m_e, Transport(mobility=0.04))


def _scene(**kw):
    base = dict(name="t", geometry="2d", domain=((-1.0, 1.0), (-1.0, 1.0)), species=(E_SPECIES,),
                initial=GaussianLattice((0.0, 0.0), 0.1, 1.0, 0.5, 5))
    base.update(kw)
    return Scene(**base)


def test_scene_is_hashable_and_equal_by_value():
    a, b = _scene(), _scene()
    assert a == b and hash(a) == hash(b)
    c = a.replace(t_end=2e-9)
    assert c != a and c.t_end == 2e-9
    d = a.to_dict()
    assert d["geometry"] == "2d" and d["species"][0]["name"] == "e"
    assert d["initial"]["type"] == "GaussianLattice"


def test_registry_names_get_defaults_describe():
    names = scenes.names()
    for n in ("gaussian-drift", "dielectric-relaxation", "avalanche"):
        assert n in names
        sc = scenes.get(n)
        assert isinstance(sc, Scene) and sc.name == n
        assert isinstance(scenes.defaults(n), dict)
        assert scenes.describe(n)
        # every validation scene has an analytic answer at t = 0
        assert isinstance(sc.analytic(0.0), dict)
    sc = scenes.get("gaussian-drift", n_per_axis=11, sigma0=1e-5)
    assert sc.initial.n_per_axis == 11


def test_registry_bad_names_and_overrides():
    with pytest.raises(ConfigError, match="gaussian-drift"):
        scenes.get("gaussian-drfit")
    with pytest.raises(ConfigError, match="n_per_axis"):
        scenes.get("gaussian-drift", n_per_axsi=3)
    with pytest.raises(ConfigError, match="n_per_axis"):
        scenes.get("gaussian-drift", n_per_axis="many")
    with pytest.raises(ValueError, match="default"):
        scenes.register("bad", lambda n: None)


def test_species_without_transport_data_is_an_error():
    with pytest.raises(ValueError, match="'ion'.*no transport data"):
        _scene(species=(E_SPECIES, ParticleSpecies("ion", 1, 5e-26)))


@pytest.mark.parametrize("field,value", [("cfl", 0.0), ("cfl", 1.5), ("dielectric", -0.1),
                                         ("diffusion", math.nan), ("chemistry", 2.0)])
def test_safety_factors_outside_unit_interval(field, value):
    with pytest.raises(ValueError, match=f"Safety.{field}.*\\(0, 1\\]"):
        Safety(**{field: value})


@pytest.mark.parametrize("mass", [0.0, -1e-30, math.inf])
def test_non_positive_mass(mass):
    with pytest.raises(ValueError, match="mass"):
        ParticleSpecies("e", -1, mass, Transport(mobility=0.04))


def test_transport_validation():
    with pytest.raises(ValueError, match="mobility"):
        Transport(motion="drift")
    with pytest.raises(ValueError, match="collision_frequency"):
        Transport(motion="momentum")
    with pytest.raises(ValueError, match="motion"):
        Transport(motion="fly", mobility=1.0)
    with pytest.raises(ValueError, match="mobility"):
        Transport(mobility=-1.0)
    with pytest.raises(ValueError, match="mobility"):
        Transport(mobility="bolsig")
    with pytest.raises(ValueError, match="pressure"):
        Transport(mobility=1.0, pressure=True)
    Transport(motion="momentum", collision_frequency=1e12, pressure=True)


def test_scene_domain_and_geometry_validation():
    with pytest.raises(ValueError, match="geometry"):
        _scene(geometry="4d")
    with pytest.raises(ValueError, match="domain"):
        _scene(domain=((0.0, 1.0),))
    with pytest.raises(ValueError, match="lo < hi"):
        _scene(domain=((1.0, 0.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match="axis"):
        _scene(geometry="axisym", domain=((-1.0, 1.0), (0.0, 1.0)))
    with pytest.raises(ValueError, match="vector"):
        _scene(external=ExternalField.uniform((1.0, 2.0, 3.0)))
    with pytest.raises(ValueError, match="z axis"):
        _scene(external=ExternalField.point_charge(1e-6, (0.5, 0.0)))
    with pytest.raises(ValueError, match="chunk_steps"):
        _scene(observe_every=7, chunk_steps=100)
    with pytest.raises(ValueError, match="unique"):
        _scene(species=(E_SPECIES, E_SPECIES))
    with pytest.raises(ValueError, match="Gas.vibrational_fraction"):
        Gas(vibrational_fraction=1.0)
    with pytest.raises(ValueError, match="dt_fixed"):
        Solver(dt_fixed=-1.0)


def test_initial_state_outside_domain_and_bad_counts():
    sc = _scene()
    st = sc.initial_state()
    bad = st._replace(positions=st.positions.at[3, 0].set(5.0))
    with pytest.raises(ValueError, match="particle 3.*outside the domain"):
        sc.check_state(bad)
    with pytest.raises(ValueError, match="counts.*particle 2.*> 0"):
        sc.check_state(st._replace(counts=st.counts.at[2].set(0.0)))
    with pytest.raises(ValueError, match="counts"):
        sc.check_state(st._replace(counts=st.counts.at[1].set(-3.0)))
    with pytest.raises(ValueError, match="species"):
        sc.check_state(st._replace(species=st.species.at[0].set(4)))
    # a signed (net-charge) species may carry any sign
    net = ParticleSpecies("net", 1, 5e-26, Transport(mobility=2e-4), signed_counts=True)
    sc2 = _scene(species=(net,))
    sc2.check_state(st._replace(counts=st.counts.at[1].set(-3.0)))
    # dead particles outside the domain are fine
    sc.check_state(bad._replace(alive=bad.alive.at[3].set(False)))


def test_limiters_names_are_stable():
    assert LIMITERS[:5] == ("cfl", "acceleration", "dielectric", "diffusion", "chemistry")


def test_default_params_pytree():
    sc = scenes.get("avalanche")
    p = sc.default_params()
    assert set(p) >= {"log_mobility", "log_diffusion", "log_energy_exchange", "log_external", "chemistry"}
    assert p["log_mobility"].shape == (3,)
    assert set(p["chemistry"]) == {"ionization", "attachment2", "attachment3"}
    # a scene without chemistry carries no chemistry params
    assert "chemistry" not in scenes.get("gaussian-drift").default_params()
    # the net_charge mechanism has no reactions: no chemistry compiled, none in params
    net = ParticleSpecies("net", 1, 28.85 * units.AMU, Transport(mobility=2e-4), signed_counts=True)
    sc = _scene(species=(net,), chemistry="net_charge")
    assert not sc.has_chemistry and "chemistry" not in sc.default_params()
    with pytest.raises(ValueError, match="does not fit"):
        _scene(species=(net,), chemistry="air_morrow_lowke")
    with pytest.raises(ValueError, match="mechanism"):
        _scene(chemistry="air_morow_lowke")


def test_setup_is_split_from_the_compiled_part():
    """A Scene is its compiled part plus a Setup: a new seed, initial builder, reference or stop
    criterion changes the scene but not the compiled part the caches key on."""
    from jaxspark.setup import Setup
    from jaxspark.stop import SteadyState

    a = _scene()
    assert a.setup == Setup(initial=a.initial) and a.seed == 0 and a.stop == ()
    same = Scene(name="t", geometry="2d", domain=((-1.0, 1.0), (-1.0, 1.0)),
                 species=(E_SPECIES,), setup=Setup(initial=a.initial))
    assert same == a and hash(same) == hash(a)
    b = a.replace(seed=3, stop=(SteadyState(),), description="another")
    assert b != a and b.seed == 3 and b.setup.seed == 3 and b.stop == (SteadyState(),)
    assert b.initial is a.initial and b.t_end == a.t_end
    c = a.replace(initial=GaussianLattice((0.0, 0.0), 0.2, 1.0, 0.5, 5))
    assert a.without_setup() == b.without_setup() == c.without_setup()
    assert a.without_setup() != a.replace(space_charge=False).without_setup()
    # t_end stays in the compiled part: the step's fallback time step is t_end / 100
    assert a.without_setup() != a.replace(t_end=2e-9).without_setup()
    with pytest.raises(RuntimeError, match="no initial condition"):
        a.without_setup().initial_state()
    d = b.to_dict()
    assert d["seed"] == 3 and d["initial"]["type"] == "GaussianLattice"
    assert d["stop"] == [dict(type="SteadyState", power_rtol=0.05, velocity_rtol=0.02,
                              window=1e-8, power_key="power", loss_key="collisional_loss",
                              velocity_key="mean_velocity", time_key="time")]
    assert a.make_stop() is None and callable(b.make_stop())


def test_setup_rejects_bad_values():
    from jaxspark.setup import Setup

    with pytest.raises(ValueError, match="Scene.t_end: got -1.0"):
        _scene(t_end=-1.0)
    with pytest.raises(ValueError, match="Scene.initial"):
        Scene(name="t", geometry="2d", domain=((-1.0, 1.0), (-1.0, 1.0)), species=(E_SPECIES,))
    with pytest.raises(ValueError, match="Scene.stop"):
        _scene(stop=("steady",))
    with pytest.raises(ValueError, match="Scene.setup"):
        _scene(setup={"seed": 1})
    class Unhashable:
        __hash__ = None

        def __call__(self, scene, t):
            return {}

    with pytest.raises(ValueError, match="Scene.initial/reference"):
        Setup(initial=lambda scene, key: None, reference=Unhashable())
    with pytest.raises(ValueError, match="Scene.reference"):
        Setup(initial=lambda scene, key: None, reference=[])


def test_any_of_stop_criteria_first_reason_wins():
    from dataclasses import dataclass

    from jaxspark.stop import any_of

    @dataclass(frozen=True)
    class After:
        n: int

        def make(self):
            calls = []

            def stop(state, observables):
                calls.append(1)
                return f"after {self.n}" if len(calls) >= self.n else None

            return stop

    assert any_of(()) is None
    stop = any_of((After(3), After(2)))
    assert [stop(None, {}) for _ in range(3)] == [None, "after 2", "after 3"]
    fresh = any_of((After(3), After(2)))  # each run gets fresh callables
    assert fresh(None, {}) is None
