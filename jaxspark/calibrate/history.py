"""Calibration history in HDF5 (group ``/calibration``): loss, gradient norm and
parameters of every iteration, the data and the result (:class:`HistoryWriter`).
"""

from __future__ import annotations

import datetime
import json
import os
from typing import Optional, Sequence

import numpy as np

from ..validate import ConfigError
from .data import Series

__all__ = ["HistoryWriter"]


class HistoryWriter:
    """Calibration history in HDF5, written as the fit goes (flushed every iteration).

    Layout: /calibration (attrs: jaxspark version, created, scene, param_names JSON, targets
    JSON, optimizer, mode, dt_mode, status, message, config);
    /calibration/history/{iteration, loss, grad_norm, log_multipliers (n, P), multipliers};
    /calibration/data/<k>/{time, value, sigma} (attrs observable, species, transform);
    /calibration/result/{log_multipliers, multipliers, std_log, covariance, fisher,
    eigenvalues, eigenvectors} + attrs (report JSON). A NaN stop leaves the last good
    parameters in result/ with status "nan".
    """

    def __init__(self, path: str | os.PathLike, names: Sequence[str], *, attrs: Optional[dict] = None,
                 data: Sequence[Series] = ()):
        import h5py

        from .._version import __version__

        self.path = os.fspath(path)
        d = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(d):
            raise ConfigError(f"history: directory {d!r} does not exist")
        self.f = h5py.File(self.path, "w")
        g = self.f.create_group("calibration")
        g.attrs["jaxspark_version"] = __version__
        g.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        g.attrs["param_names"] = json.dumps(list(names))
        g.attrs["status"] = "running"
        for k, v in (attrs or {}).items():
            g.attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v)
        P = len(names)
        h = g.create_group("history")
        self.ds = {
            "iteration": h.create_dataset("iteration", (0,), maxshape=(None,), dtype="i8"),
            "loss": h.create_dataset("loss", (0,), maxshape=(None,), dtype="f8"),
            "grad_norm": h.create_dataset("grad_norm", (0,), maxshape=(None,), dtype="f8"),
            "log_multipliers": h.create_dataset("log_multipliers", (0, P), maxshape=(None, P),
                                                dtype="f8"),
            "multipliers": h.create_dataset("multipliers", (0, P), maxshape=(None, P), dtype="f8"),
        }
        dg = g.create_group("data")
        for k, s in enumerate(data):
            sg = dg.create_group(str(k))
            sg.create_dataset("time", data=np.asarray(s.time, float))
            sg.create_dataset("value", data=np.asarray(s.value, float))
            sg.create_dataset("sigma", data=np.asarray(s.sigma, float))
            sg.attrs["observable"] = s.observable
            sg.attrs["species"] = s.species or ""
            sg.attrs["transform"] = s.transform
            if s.window is not None:
                sg.attrs["window"] = np.asarray(s.window, float)
        self.f.flush()

    def append(self, k: int, theta, loss: float, grad) -> None:
        n = self.ds["iteration"].shape[0]
        for ds in self.ds.values():
            ds.resize(n + 1, axis=0)
        th = np.asarray(theta, float)
        self.ds["iteration"][n] = k
        self.ds["loss"][n] = loss
        g = np.asarray(grad, float)
        self.ds["grad_norm"][n] = float(np.linalg.norm(g)) if np.all(np.isfinite(g)) else np.nan
        self.ds["log_multipliers"][n] = th
        self.ds["multipliers"][n] = np.exp(th)
        self.f.flush()

    def finish(self, theta, status: str, message: str, report: Optional[dict] = None) -> None:
        g = self.f["calibration"]
        g.attrs["status"] = status
        g.attrs["message"] = message
        r = g.require_group("result")
        th = np.asarray(theta, float)
        for name, val in (("log_multipliers", th), ("multipliers", np.exp(th))):
            if name in r:
                del r[name]
            r.create_dataset(name, data=val)
        if report is not None:
            for key in ("covariance", "fisher", "eigenvalues", "eigenvectors"):
                if key in report:
                    if key in r:
                        del r[key]
                    r.create_dataset(key, data=np.asarray(report[key], float))
            std = [report["params"][n]["std_log"] for n in json.loads(g.attrs["param_names"])]
            if "std_log" in r:
                del r["std_log"]
            r.create_dataset("std_log", data=np.asarray([np.nan if s is None else s for s in std]))
            r.attrs["report"] = json.dumps({k: v for k, v in report.items()
                                            if k not in ("fisher", "eigenvectors", "covariance")})
        self.f.flush()

    def close(self) -> None:
        if self.f:
            self.f.close()
            self.f = None
