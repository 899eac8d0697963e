"""jaxspark: differentiable SPH model-particle simulation of reactive charged-particle systems.

Everything is SI. See README.md for the model, the architecture map and the CLI.
"""

from __future__ import annotations

from ._version import __version__
from . import stop, units
from .scene import ExternalField, Gas, ParticleSpecies, Safety, Scene, Solver, Transport
from .setup import Setup
from .state import State, make_state
from .step import make_step
from .run import Result, rollout, simulate

__all__ = [
    "__version__",
    # subpackages and modules (scenes, field, chemistry, ensemble, calibrate: imported on first use)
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


def __getattr__(name: str):
    """``jaxspark.scenes``, ``.field``, ``.chemistry``, ``.ensemble``, ``.calibrate``: imported
    on first access, so ``import jaxspark`` stays light."""
    if name == "scenes":
        import jaxspark.scenes
    elif name == "field":
        import jaxspark.field
    elif name == "chemistry":
        import jaxspark.chemistry
    elif name == "ensemble":
        import jaxspark.ensemble
    elif name == "calibrate":
        import jaxspark.calibrate
    elif name == "refine":
        import jaxspark.refine
    else:
        raise AttributeError(f"module 'jaxspark' has no attribute {name!r}")
    return globals()[name]


def __dir__():
    return sorted(set(globals()) | set(__all__))
