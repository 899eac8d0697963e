"""The package's public names: ``import jaxspark`` gives the subpackages, the Scene and its parts,
the state, the step and the drivers, and ``__all__`` lists exactly those."""

import subprocess
import sys
import types

import jaxspark

MODULES = {"scenes", "field", "chemistry", "units", "stop", "ensemble", "calibrate", "refine"}
CLASSES = {"Scene", "ParticleSpecies", "Transport", "Gas", "ExternalField", "Solver", "Safety",
           "State", "Result", "Setup"}
FUNCTIONS = {"make_state", "make_step", "simulate", "rollout"}


def test_all_lists_the_public_names():
    assert set(jaxspark.__all__) == MODULES | CLASSES | FUNCTIONS | {"__version__"}
    assert len(jaxspark.__all__) == len(set(jaxspark.__all__))


def test_names_resolve_to_the_defining_objects():
    for name in MODULES:
        mod = getattr(jaxspark, name)
        assert isinstance(mod, types.ModuleType) and mod.__name__ == f"jaxspark.{name}"
    from jaxspark import run, scene, state, step

    assert jaxspark.Scene is scene.Scene and jaxspark.Safety is scene.Safety
    assert jaxspark.ParticleSpecies is scene.ParticleSpecies and jaxspark.Solver is scene.Solver
    assert jaxspark.Transport is scene.Transport and jaxspark.Gas is scene.Gas
    assert jaxspark.ExternalField is scene.ExternalField
    assert jaxspark.State is state.State and jaxspark.make_state is state.make_state
    assert jaxspark.make_step is step.make_step
    assert jaxspark.simulate is run.simulate and jaxspark.rollout is run.rollout
    assert jaxspark.Result is run.Result
    # the modules keep their own entry points under the names README and notebooks use
    assert callable(jaxspark.ensemble.ensemble) and callable(jaxspark.calibrate.calibrate)
    assert callable(jaxspark.scenes.get) and callable(jaxspark.field.electric_field)
    assert callable(jaxspark.chemistry.air.morrow_lowke)
    assert isinstance(jaxspark.__version__, str) and jaxspark.__version__.count(".") == 2


def test_star_import_and_unknown_name():
    ns = {}
    exec("from jaxspark import *", ns)
    assert set(jaxspark.__all__) <= set(ns)
    try:
        jaxspark.not_a_name
    except AttributeError as exc:
        assert "not_a_name" in str(exc)
    else:
        raise AssertionError("jaxspark.not_a_name should raise AttributeError")
    assert MODULES <= set(dir(jaxspark))


def test_subpackages_load_on_first_use():
    """``import jaxspark`` leaves calibrate, ensemble, chemistry and scenes unimported."""
    code = ("import sys, jaxspark; lazy = ['calibrate', 'ensemble', 'chemistry', 'scenes']; "
            "print([m for m in lazy if 'jaxspark.' + m in sys.modules]); jaxspark.calibrate; "
            "print('jaxspark.calibrate' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "True"], out.stdout + out.stderr


ANNOTATED = ["jaxspark.state", "jaxspark.step", "jaxspark.transport", "jaxspark.field.direct",
             "jaxspark.field.axisym", "jaxspark.field.pair", "jaxspark.field.external",
             "jaxspark.chemistry.air", "jaxspark.chemistry.mechanism",
             "jaxspark.chemistry.integrate"]


def test_shape_annotations_evaluate():
    """The jaxtyping annotations (imported for type checkers only) are well formed: every
    annotation of the public functions, methods and NamedTuple fields evaluates."""
    import importlib
    import inspect
    import typing

    import jaxtyping

    extra = {k: getattr(jaxtyping, k) for k in ("Array", "ArrayLike", "Bool", "Float", "Int",
                                                 "Key", "UInt32")}
    seen = 0
    for name in ANNOTATED:
        mod = importlib.import_module(name)
        ns = {**vars(mod), **extra}
        for attr, obj in list(vars(mod).items()):
            if attr.startswith("_"):
                continue
            if getattr(obj, "__module__", None) != name:
                continue
            targets = [obj]
            if inspect.isclass(obj):
                targets += [m for _, m in inspect.getmembers(obj, inspect.isfunction)
                            if m.__qualname__.startswith(obj.__name__ + ".")]
            for t in targets:
                if callable(t) or inspect.isclass(t):
                    typing.get_type_hints(t, globalns=ns)
                    seen += 1
    assert seen > 80
    hints = typing.get_type_hints(importlib.import_module("jaxspark.field.direct").electric_field,
                                  globalns={**vars(importlib.import_module("jaxspark.field.direct")), **extra})
    assert "n d" in str(hints["positions"]) and "n d" in str(hints["return"])
