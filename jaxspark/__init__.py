"""jaxspark: differentiable SPH model-particle simulation of reactive charged-particle systems.

Everything is SI. See README.md for the model, the architecture map and the CLI.
"""

from __future__ import annotations

from ._version import __version__

__all__ = [
    "__version__",
    # subpackages and modules (imported on first use)
    "scenes", "field", "chemistry", "units", "stop", "ensemble", "calibrate", "refine",
    # what a run compiles
    "Scene", "ParticleSpecies", "Transport", "Gas", "ExternalField", "Solver", "Safety",
    # how a run starts and ends (initial condition, seed, t_end, reference, stop criteria)
    "Setup",
    # the particle state and the step
    "State", "make_state", "make_step",
    # drivers
    "simulate", "rollout", "Result",
]

_SCENE_PARTS = ("Scene", "ParticleSpecies", "Transport", "Gas", "ExternalField", "Solver", "Safety")


def __getattr__(name: str):
    """Every public name is imported on first access (PEP 562), so ``import jaxspark`` (and the
    CLI's ``summary``, which reads files with h5py and numpy only) does not import JAX."""
    if name in __all__ and name not in ("__version__", "units"):  # not for submodule imports
        from ._dispatch import synchronous_cpu_dispatch

        synchronous_cpu_dispatch()  # before anything makes JAX arrays (jaxspark._dispatch)
    if name == "scenes":
        import jaxspark.scenes

        value = jaxspark.scenes
    elif name == "field":
        import jaxspark.field

        value = jaxspark.field
    elif name == "chemistry":
        import jaxspark.chemistry

        value = jaxspark.chemistry
    elif name == "units":
        import jaxspark.units

        value = jaxspark.units
    elif name == "stop":
        import jaxspark.stop

        value = jaxspark.stop
    elif name == "ensemble":
        import jaxspark.ensemble

        value = jaxspark.ensemble
    elif name == "calibrate":
        import jaxspark.calibrate

        value = jaxspark.calibrate
    elif name == "refine":
        import jaxspark.refine

        value = jaxspark.refine
    elif name in _SCENE_PARTS:
        import jaxspark.scene

        value = getattr(jaxspark.scene, name)
    elif name == "Setup":
        from .setup import Setup as value
    elif name in ("State", "make_state"):
        import jaxspark.state

        value = getattr(jaxspark.state, name)
    elif name == "make_step":
        from .step import make_step as value
    elif name in ("simulate", "rollout", "Result"):
        import jaxspark.run

        value = getattr(jaxspark.run, name)
    else:
        raise AttributeError(f"module 'jaxspark' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
