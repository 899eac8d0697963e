"""The arrays of one frame of a run read back from its H5MD file (numpy, SI), for the figures
(``jaxspark.plot``) and the run summary (``jaxspark.diagnostics.summary``)."""

from __future__ import annotations

import json
import tomllib
from typing import Any, Optional

import numpy as np

from . import units

__all__ = ["resolved_scene", "run_data", "stored_summary", "SUMMARY_KEY", "SUMMARY_STEP_KEY"]

#: /parameters/run attributes where ``jaxspark run`` stores ``jaxspark.diagnostics.summary`` of
#: its last frame (a JSON object) and that frame's step
SUMMARY_KEY = "frame_summary"
SUMMARY_STEP_KEY = "frame_summary_step"


def resolved_scene(scene_toml: str) -> dict:
    """The ``[resolved]`` table of a run file's scene TOML ({} if absent or unreadable)."""
    if not scene_toml:
        return {}
    try:
        return tomllib.loads(scene_toml).get("resolved", {}) or {}
    except tomllib.TOMLDecodeError:
        return {}


def run_data(traj, frame: int = -1) -> dict[str, Any]:
    """The arrays Fig. 3 / Fig. 4 need from a Trajectory frame (numpy, SI): positions,
    velocities, charges, counts, species, temperature, h, alive, time, geometry, charge
    numbers, and from the resolved scene the tip (charge, z, softening), the uniform external
    field (uniform_field: (d,) V/m or None), whether the particles' own field acts
    (space_charge) and field settings."""
    p = traj.particles
    n = traj.n_particles
    get = lambda el, default: (np.asarray(p[el][frame]) if el in p  # noqa: E731
                               else np.full((n,), default))
    species = get("species", 0).astype(int)
    counts = get("counts", 0.0).astype(float)
    resolved = resolved_scene(traj.scene_toml)
    z_num = (np.asarray(traj.charge_numbers, dtype=float) if traj.charge_numbers is not None
             else np.array([float(s.get("charge_number", 1))
                            for s in resolved.get("species", [])] or [1.0]))
    if "charge" in p:
        charges = np.asarray(p["charge"][frame], dtype=float)
    else:
        charges = units.ELEMENTARY_CHARGE * z_num[species] * counts
    ext = resolved.get("external", {}) if isinstance(resolved.get("external"), dict) else {}
    solver = resolved.get("solver", {}) if isinstance(resolved.get("solver"), dict) else {}
    tip = None
    if ext.get("kind") == "point_charge":
        pos = ext.get("position", [0.0, 0.0])
        tip = {"charge": float(ext.get("charge", 0.0)), "z": float(pos[-1]),
               "softening": float(ext.get("softening", 0.0))}
    uniform = None
    if ext.get("kind") == "uniform" and ext.get("vector"):
        uniform = np.asarray(ext["vector"], dtype=float)
    kernel = solver.get("field_kernel", "cubic")
    kernel = None if kernel in ("none", None, "") else kernel
    species_meta = resolved.get("species", [])
    signed = [bool(s.get("signed_counts", False)) for s in species_meta] if species_meta else []
    alive = get("alive", True).astype(bool)
    return {
        "positions": np.asarray(p["position"][frame], dtype=float),
        "velocities": (np.asarray(p["velocity"][frame], dtype=float) if "velocity" in p
                       else np.zeros_like(np.asarray(p["position"][frame], dtype=float))),
        "charges": np.where(alive, charges, 0.0), "counts": counts, "species": species,
        "temperature": get("temperature", 300.0).astype(float),
        "h": get("h", 1e-3).astype(float), "alive": alive,
        "time": float(traj.time[frame]) if traj.n_frames else 0.0,
        "geometry": traj.geometry, "charge_numbers": z_num, "signed": signed, "tip": tip,
        "uniform_field": uniform, "space_charge": bool(resolved.get("space_charge", True)),
        "softening": float(solver.get("softening", 0.0)), "kernel": kernel,
        "field": np.asarray(p["field"][frame], dtype=float) if "field" in p else None,
    }


def stored_summary(traj) -> Optional[dict]:
    """The ``jaxspark.diagnostics.summary`` values a run stored for its last frame (run_info
    ``SUMMARY_KEY``), or None when the file holds none or they describe another frame than the
    file's last (an older file, an interrupted or resumed run, a file written by hand)."""
    info = traj.run_info
    text, step = info.get(SUMMARY_KEY), info.get(SUMMARY_STEP_KEY)
    if not isinstance(text, str) or step is None or not traj.n_frames:
        return None
    if int(step) != int(traj.step[-1]):
        return None
    try:
        values = json.loads(text)
    except ValueError:
        return None
    return values if isinstance(values, dict) else None
