"""Differentiable calibration of scene parameters (rate multipliers, mobilities, ...) against
observed time series, with an uncertainty and identifiability report.

::

    names = param_names(scene)                       # "chemistry.ionization", "log_mobility.e", ...
    fit   = [FitParam("ionization", "chemistry.ionization", bounds=(0.1, 10)),
             FitParam("attachment", ("chemistry.attachment2", "chemistry.attachment3"))]
    data  = [Series("counts", time, value, sigma, species="e", transform="log"), ...]
    res   = calibrate(scene, data, fit, t_end=1e-9, dt=1e-10, optimizer="lbfgs",
                      history="fit.h5")
    res.multipliers, res.report["params"]["ionization"]["std_log"], res.report["unidentified"]

Each fitted theta_i is a log-multiplier added to the params leaves it targets (params:
:mod:`.params`); the model is a rollout on a step schedule (:mod:`.schedule`); residuals
r = (f(model) - f(data)) / sigma_f plus priors, loss = mean(r^2) (:mod:`.problem`); jitted
Adam / L-BFGS (:mod:`.optimise`); Fisher uncertainty F = J^T J (:mod:`.identifiability`);
HDF5 history (:mod:`.history`); the whole fit (:mod:`.fit`); synthetic data
(:mod:`.synthetic`); the TOML configuration of ``jaxspark calibrate`` (:mod:`.config`).
"""

from ..scan import CHECKPOINTS
from .config import calibrate_from_config, calibrate_from_toml, load_config
from .data import SPECIES_OBSERVABLES, TRANSFORMS, Series
from .fit import CalibrationResult, calibrate
from .history import HistoryWriter
from .identifiability import uncertainty
from .optimise import OPTIMIZERS, FitTrace, minimize
from .params import FitParam, get_param, param_names, resolve_param, set_param
from .problem import FORWARD_MAX_PARAMS, CalibrationProblem, build_problem
from .schedule import DT_MODES, OBSERVABLES, Schedule, make_schedule, schedule_rollout, schedule_scene
from .synthetic import synthetic_data

__all__ = [
    "FitParam", "Series", "Schedule", "CalibrationProblem", "FitTrace", "CalibrationResult",
    "param_names", "resolve_param", "get_param", "set_param", "make_schedule", "schedule_scene",
    "schedule_rollout", "build_problem", "minimize", "uncertainty", "calibrate",
    "synthetic_data", "load_config", "calibrate_from_config", "calibrate_from_toml",
    "HistoryWriter", "OBSERVABLES", "SPECIES_OBSERVABLES", "FORWARD_MAX_PARAMS", "DT_MODES",
    "OPTIMIZERS", "CHECKPOINTS", "TRANSFORMS",
]
