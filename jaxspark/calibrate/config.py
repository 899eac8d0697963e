"""The TOML configuration of ``jaxspark calibrate CONFIG.toml`` (layout and every key:
examples/calibrate_avalanche.toml): :func:`load_config` validates it into the arguments of
``calibrate``; :func:`calibrate_from_config` runs it and writes the JSON report.
"""

from __future__ import annotations

import json
import os
from typing import Mapping

import jax
import numpy as np

from ..validate import ConfigError
from .data import Series
from .fit import calibrate
from .params import FitParam
from .synthetic import synthetic_data

__all__ = ["CONFIG_KEYS", "load_config", "calibrate_from_config", "calibrate_from_toml"]


CONFIG_KEYS = ("scene", "overrides", "run", "fit", "optimizer", "data", "output", "synthetic")
RUN_KEYS = ("t_end", "dt", "dt_mode", "checkpoint", "gradient_window", "precision")
OPT_KEYS = ("name", "learning_rate", "lr_schedule", "max_iter", "tol", "gtol", "clip_norm", "mode",
            "identifiability_threshold", "progress")
FIT_KEYS = ("targets", "initial", "bounds", "prior", "prior_center")
SERIES_KEYS = ("observable", "time", "value", "sigma", "species", "component", "transform",
               "window", "label", "file")
SYNTH_KEYS = ("truth", "noise", "seed")
OUTPUT_KEYS = ("history", "report")


def _read_series_file(path: str, where: str) -> dict:
    """time, value[, sigma] columns from a CSV (header optional) or .npz file."""
    if not os.path.isfile(path):
        raise ConfigError(f"{where}: data file {path!r} not found")
    if path.endswith(".npz"):
        z = np.load(path)
        return {k: z[k] for k in ("time", "value", "sigma") if k in z}
    try:
        arr = np.genfromtxt(path, delimiter=",", names=True)
        cols = arr.dtype.names
        if cols is None or "time" not in cols or "value" not in cols:
            raise ValueError
        out = {"time": np.asarray(arr["time"], float), "value": np.asarray(arr["value"], float)}
        if "sigma" in cols:
            out["sigma"] = np.asarray(arr["sigma"], float)
        return out
    except ValueError:
        raise ConfigError(f"{where}: {path!r} is not a CSV with a header row naming the columns "
                          "time, value (and optionally sigma)") from None


def load_config(path: str | os.PathLike, *, synthesize: bool = True,
                out_dir: str | os.PathLike | None = None) -> dict:
    """Parse and validate a calibration TOML file (layout: examples/calibrate_avalanche.toml).

    Returns the keyword arguments of :func:`calibrate` plus ``scene`` (built), ``data`` and,
    if the file has a [synthetic] table, ``truth``. synthesize=False skips running the model
    for synthetic data (``data`` is then None; a quick validity check of a file). Relative
    [output] paths (default history: CONFIG_history.h5) resolve against ``out_dir`` (None: the
    config's directory); data files always resolve against the config's directory."""
    import tomllib

    from .. import scenes
    from ..validate import check_keys, check_readable_file

    path = check_readable_file("calibrate", path)
    where = os.path.basename(path)
    try:
        with open(path, "rb") as fh:
            cfg = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None
    check_keys(cfg, CONFIG_KEYS, where=where)
    if "scene" not in cfg:
        raise ConfigError(f"{where}: missing key 'scene' (a registered scene name)")
    base = os.path.dirname(os.path.abspath(path))
    run = dict(cfg.get("run", {}))
    check_keys(run, RUN_KEYS, where=f"{where}[run]")
    if run.get("precision", "float64") == "float64":
        jax.config.update("jax_enable_x64", True)
    scene = scenes.get(cfg["scene"], **dict(cfg.get("overrides", {})))
    fit_tab = cfg.get("fit")
    if not isinstance(fit_tab, Mapping) or not fit_tab:
        raise ConfigError(f"{where}: [fit] must list the parameters to fit, e.g. "
                          "ionization = { targets = 'chemistry.ionization', bounds = [0.1, 10] }")
    fit = {}
    for name, spec in fit_tab.items():
        if isinstance(spec, Mapping):
            check_keys(spec, FIT_KEYS, where=f"{where}[fit.{name}]")
            fit[name] = FitParam(name, **dict(spec))
        else:
            fit[name] = spec
    opt = dict(cfg.get("optimizer", {}))
    check_keys(opt, OPT_KEYS, where=f"{where}[optimizer]")
    out = dict(t_end=run.get("t_end"), dt=run.get("dt"), dt_mode=run.get("dt_mode", "auto"),
               checkpoint=run.get("checkpoint", "step"), gradient_window=run.get("gradient_window"),
               optimizer=opt.get("name", "adam"), learning_rate=opt.get("learning_rate"),
               lr_schedule=opt.get("lr_schedule", "constant"),
               max_iter=int(opt.get("max_iter", 200)), tol=float(opt.get("tol", 1e-7)),
               gtol=float(opt.get("gtol", 1e-8)), clip_norm=opt.get("clip_norm"),
               mode=opt.get("mode", "auto"), progress=bool(opt.get("progress", True)),
               identifiability_threshold=float(opt.get("identifiability_threshold", 1.0)))
    data_tab = cfg.get("data", {})
    if not isinstance(data_tab, Mapping) or "series" not in data_tab:
        raise ConfigError(f"{where}: [[data.series]] tables are required (observable, time, "
                          "value, sigma or file)")
    check_keys(data_tab, ("series",), where=f"{where}[data]")
    specs = []
    for i, sp in enumerate(data_tab["series"]):
        check_keys(sp, SERIES_KEYS, where=f"{where}[data.series][{i}]")
        sp = dict(sp)
        if "file" in sp:
            f = sp.pop("file")
            f = f if os.path.isabs(f) else os.path.join(base, f)
            sp.update(_read_series_file(f, f"{where}[data.series][{i}]"))
        if "window" in sp:
            sp["window"] = tuple(sp["window"])
        specs.append(sp)
    synth = cfg.get("synthetic")
    if synth is not None:
        check_keys(synth, SYNTH_KEYS, where=f"{where}[synthetic]")
        if not isinstance(synth.get("truth"), Mapping) or not synth["truth"]:
            raise ConfigError(f"{where}[synthetic]: 'truth' = {{param = multiplier}} is required")
        check_keys(synth["truth"], list(fit), where=f"{where}[synthetic.truth]")
    if synth is not None and not synthesize:
        data = None
        out["truth"] = dict(synth.get("truth", {}))
    elif synth is not None:
        truth = {}
        for name, v in synth["truth"].items():
            spec = fit.get(name)
            tgt = spec.targets if isinstance(spec, FitParam) else (spec if spec is not None else name)
            truth[tuple(tgt) if isinstance(tgt, (list, tuple)) else tgt] = float(v)
        data = synthetic_data(scene, [{k: v for k, v in sp.items() if k not in ("value", "sigma")}
                                      for sp in specs], truth, t_end=out["t_end"], dt=out["dt"],
                              dt_mode=out["dt_mode"], noise=float(synth.get("noise", 0.01)),
                              seed=int(synth.get("seed", 0)))
        out["truth"] = dict(synth["truth"])
    else:
        data = []
        for i, sp in enumerate(specs):
            for k in ("value", "sigma"):
                if k not in sp:
                    raise ConfigError(f"{where}[data.series][{i}]: missing {k!r} (or give file = "
                                      "'x.csv' / a [synthetic] table)")
            data.append(Series(**sp))
    output = dict(cfg.get("output", {}))
    check_keys(output, OUTPUT_KEYS, where=f"{where}[output]")
    dest = base if out_dir is None else os.path.abspath(os.fspath(out_dir))
    hist = output.get("history", os.path.splitext(os.path.basename(path))[0] + "_history.h5")
    out["history"] = hist if os.path.isabs(hist) else os.path.join(dest, hist)
    rep = output.get("report")
    out["report_path"] = None if rep is None else (rep if os.path.isabs(rep) else os.path.join(dest, rep))
    with open(path, encoding="utf-8") as fh:
        out["config_text"] = fh.read()
    out.update(scene=scene, data=data, fit=fit)
    return out


def calibrate_from_config(path: str | os.PathLike, out_dir: str | os.PathLike | None = None,
                          announce=None) -> dict:
    """Run the calibration a TOML file describes; returns the report dict (JSON-ready).

    The report (fitted multipliers with 68 % intervals or "not identifiable", chi2,
    eigenvalues of J^T J, status, history path, and the planted truth if the data were
    synthetic) is also written as JSON to [output] report if given. ``out_dir``: where relative
    output paths go (None: next to the config); ``announce(history, report)`` is called once
    before the fit starts (the CLI prints where it writes)."""
    cfg = load_config(path, out_dir=out_dir)
    truth = cfg.pop("truth", None)
    report_path = cfg.pop("report_path", None)
    scene, data, fit = cfg.pop("scene"), cfg.pop("data"), cfg.pop("fit")
    if announce is not None:
        announce(cfg.get("history"), report_path)
    res = calibrate(scene, data, fit, **cfg)
    rep = {k: v for k, v in res.report.items() if k not in ("fisher", "eigenvectors", "covariance")}
    rep["scene"] = scene.name
    if truth is not None:
        rep["truth"] = truth
    if report_path is not None:
        with open(report_path, "w", encoding="utf-8") as fh:
            json.dump(rep, fh, indent=2, default=float)
    return rep


#: the name the CLI (jaxspark calibrate CONFIG.toml) looks up
calibrate_from_toml = calibrate_from_config
