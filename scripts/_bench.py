"""Shared benchmark plumbing for every script under scripts/: the machine record, the timing
statistic, the common command-line flags and the JSON writer.

Timing contract (``timed``): the first call (trace + compile + one run) is timed on its own and
reported as ``first_call_s``; ``compile_s`` = first call - median run (floored at 0), the cost the
first call pays on top of a steady run. Then ``repeat`` (>= 3) further calls are timed and the
**median** is the statistic (``median_s``); ``repeats`` is that count. Every benchmark JSON
records ``timing_statistic: "median"`` next to its machine record.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import statistics
import time
from typing import Any, Callable

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH_DIR = os.path.join(ROOT, "docs", "benchmarks")
FIG_DIR = os.path.join(ROOT, "docs", "figures")
STATISTIC = "median"
MIN_REPEAT = 3


def cpu_model() -> str:
    """The first ``model name`` of /proc/cpuinfo ("unknown" where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def machine() -> dict:
    """The one machine description every benchmark JSON carries (keys read by
    scripts/make_readme_tables.py: cpu_count, backend, jax, date, load_average)."""
    import jax

    return {"cpu_count": os.cpu_count(), "cpu": cpu_model(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "load_average": list(os.getloadavg()),
            "date": datetime.datetime.now().isoformat(timespec="seconds")}


def _block(x):
    import jax

    return jax.block_until_ready(x)


@dataclasses.dataclass
class Timing:
    """One ``timed`` measurement (seconds). ``median_s`` is the statistic."""

    median_s: float
    repeats: int
    first_call_s: float
    compile_s: float
    min_s: float
    cpu_median_s: float
    times_s: list
    result: Any = None

    def unpack(self) -> tuple:
        """(result, median_s, compile_s)."""
        return self.result, self.median_s, self.compile_s

    def record(self, prefix: str = "") -> dict:
        """JSON-ready fields (result left out), keys prefixed by ``prefix``."""
        d = {"median_s": self.median_s, "statistic": STATISTIC, "repeats": self.repeats,
             "compile_s": self.compile_s, "first_call_s": self.first_call_s, "min_s": self.min_s}
        return {prefix + k: v for k, v in d.items()}


def timed(fn: Callable, *args, repeat: int = MIN_REPEAT, budget_s: float | None = None,
          warm: bool = True) -> Timing:
    """Median of ``repeat`` (at least 3) calls of ``fn(*args)`` after a first (compiling) call.

    ``budget_s``: stop adding calls beyond 3 once their total exceeds it. ``warm=False``: no
    separate first call (for functions that compile nothing; compile_s = 0)."""
    repeat = max(int(repeat), MIN_REPEAT)
    first, out = 0.0, None
    if warm:
        t0 = time.perf_counter()
        out = _block(fn(*args))
        first = time.perf_counter() - t0
    ts, cpu = [], []
    while len(ts) < repeat:
        t0, c0 = time.perf_counter(), time.process_time()
        r = _block(fn(*args))
        ts.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if out is None:
            out = r
        if budget_s is not None and len(ts) >= MIN_REPEAT and sum(ts) > budget_s:
            break
    med = statistics.median(ts)
    return Timing(median_s=med, repeats=len(ts), first_call_s=first,
                  compile_s=max(first - med, 0.0) if warm else 0.0, min_s=min(ts),
                  cpu_median_s=statistics.median(cpu), times_s=ts, result=out)


def compile_time(jitted: Callable, *args, **kwargs) -> dict:
    """Seconds to ``jitted.lower(*args, **kwargs)`` (trace + lowering) and ``.compile()`` it:
    wall clock (``*_s``) and this process's CPU time (``*_cpu_s``, robust to other jobs on a
    shared machine; XLA:CPU compiles one module on one thread)."""
    t0, c0 = time.perf_counter(), time.process_time()
    lowered = jitted.lower(*args, **kwargs)
    t1, c1 = time.perf_counter(), time.process_time()
    compiled = lowered.compile()
    t2, c2 = time.perf_counter(), time.process_time()
    return {"lower_s": t1 - t0, "compile_s": t2 - t1, "total_s": t2 - t0,
            "lower_cpu_s": c1 - c0, "compile_cpu_s": c2 - c1, "total_cpu_s": c2 - c0,
            "compiled": compiled}


def parser(doc: str | None, out: str, repeat: int = MIN_REPEAT, sections: str | None = None,
           ) -> argparse.ArgumentParser:
    """The common flags: --quick, --out (default ``out``), --repeat, and --sections where the
    script has sections (comma list, default ``sections``)."""
    ap = argparse.ArgumentParser(description=(doc or "").strip().splitlines()[0] if doc else None)
    ap.add_argument("--quick", action="store_true", help="small sizes only (smoke run)")
    ap.add_argument("--out", default=out, help=f"output JSON (default {os.path.relpath(out, ROOT)})")
    ap.add_argument("--repeat", type=int, default=repeat,
                    help=f"timed calls after compilation, median reported (>= {MIN_REPEAT})")
    if sections is not None:
        ap.add_argument("--sections", default=sections,
                        help="comma list; sections not run are kept from an existing --out file")
    return ap


def bench_path(name: str) -> str:
    """docs/benchmarks/<name>."""
    return os.path.join(BENCH_DIR, name)


def _default(x):
    """json.dump fallback: numpy scalars/arrays and other number-likes to Python."""
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    return float(x)


def load_json(path: str) -> dict:
    """An existing benchmark JSON, or {} where there is none."""
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def write_json(path: str, record: dict, with_machine: bool = True, indent: int = 2) -> str:
    """Write ``record`` (plus ``machine`` and ``timing_statistic`` where not already set) as
    indented JSON to ``path`` (numpy values converted; NaN written as NaN). Written to a
    temporary file and renamed, so a killed run never leaves a half-written file."""
    rec = dict(record)
    if with_machine:
        rec.setdefault("machine", machine())
        rec.setdefault("timing_statistic", STATISTIC)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=indent, default=_default)
        f.write("\n")
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------
# Problems shared by several benchmarks (so that no script imports another one)
# ---------------------------------------------------------------------------------------------
CHEM_MECHANISM = "air_morrow_lowke"
CHEM_N_GAS = 2.5e25  # m^-3
CHEM_T_GAS = 300.0  # K


def chem_conditions(P: int, seed: int = 0):
    """P random particles: densities 1e12-1e21 m^-3 per species (log-uniform), |E| 1-15 MV/m."""
    import numpy as np

    rng = np.random.default_rng(seed)
    n0 = 10 ** rng.uniform(12, 21, (P, 3))
    E = rng.uniform(1e6, 1.5e7, P)
    return n0, E


def chem_coefficients(E):
    """Per-particle SI coefficients of the 6 air_morrow_lowke reactions (numpy): ionisation
    and attachment frequencies (1/s), electron-ion and ion-ion recombination (m^3/s),
    detachment frequency (1/s)."""
    import numpy as np

    from jaxspark.chemistry import air

    c = air.morrow_lowke(E, CHEM_N_GAS)
    W = np.asarray(c.drift_velocity)
    nu_i = np.asarray(c.alpha) * W
    nu_a = np.asarray(c.eta) * W
    kd = 1.24e-17 * np.exp(-((179.0 / (8.8 + np.asarray(c.reduced_field))) ** 2)) * CHEM_N_GAS
    return nu_i, nu_a, np.full_like(nu_i, air.BETA_ELECTRON_ION), np.full_like(nu_i, air.BETA_ION_ION), kd


def chem_radau_one(n0, nu_i, nu_a, bei, bii, kd, dt, rtol, atol=1e-6):
    """What a user would write: one scipy solve_ivp(Radau) per particle; densities at dt."""
    from scipy.integrate import solve_ivp

    def f(t, y):
        e, p, q = y
        return [nu_i * e - nu_a * e - bei * e * p + kd * q,
                nu_i * e - bei * e * p - bii * p * q,
                nu_a * e - bii * p * q - kd * q]

    def jac(t, y):
        e, p, q = y
        return [[nu_i - nu_a - bei * p, -bei * e, kd],
                [nu_i - bei * p, -bei * e - bii * q, -bii * p],
                [nu_a, -bii * q, -bii * p - kd]]

    s = solve_ivp(f, (0.0, dt), n0, method="Radau", rtol=rtol, atol=atol, jac=jac)
    return s.y[:, -1]


def chem_radau_block(n0, E, dt, rtol=1e-10):
    """Reference densities at dt: all particles as one block-diagonal scipy Radau system (time
    rescaled to [0, 1], atol 1e-6 m^-3)."""
    import numpy as np
    from scipy.integrate import solve_ivp
    from scipy.sparse import block_diag

    P = n0.shape[0]
    nu_i, nu_a, bei, bii, kd = chem_coefficients(E)

    def f(t, y):
        e, p, q = y.reshape(P, 3).T
        return (dt * np.stack([nu_i * e - nu_a * e - bei * e * p + kd * q,
                               nu_i * e - bei * e * p - bii * p * q,
                               nu_a * e - bii * p * q - kd * q], 1)).ravel()

    def jac(t, y):
        e, p, q = y.reshape(P, 3).T
        z = np.zeros_like(e)
        J = np.array([[nu_i - nu_a - bei * p, -bei * e, kd + z],
                      [nu_i - bei * p, -bei * e - bii * q, -bii * p],
                      [nu_a + z, -bii * q, -bii * p - kd]]).transpose(2, 0, 1) * dt
        return block_diag(list(J), format="csc")

    s = solve_ivp(f, (0.0, 1.0), n0.ravel(), method="Radau", rtol=rtol, atol=1e-6, jac=jac)
    return s.y[:, -1].reshape(P, 3)


def chem_err_stats(y, ref):
    """(max, median) over particles of the max over species of |y - ref| / |ref|."""
    import numpy as np

    e = np.max(np.abs(np.asarray(y) - ref) / np.abs(ref), axis=1)
    return float(np.max(e)), float(np.median(e))


def leader_tip_quantities(scene, res, centre_radius: float, params) -> dict:
    """The summary quantities of ``jaxspark summary`` for a simulate() Result: the field at the
    particles exactly as the step evaluates it (jaxspark.step.environment, with params'
    refitted tip charge), per-particle power, the centre power density and the charge-density
    extremes of jaxspark.diagnostics, the window-mean total power of the observables."""
    import jax.numpy as jnp
    import numpy as np

    from jaxspark import diagnostics as dg
    from jaxspark import units
    from jaxspark.step import environment, make_step, particle_charges

    from jaxspark.scenes.leader_tip import steady_state_settings

    st = res.state
    obs = {k: np.asarray(v) for k, v in res.observables.items()}
    settings = steady_state_settings(scene)
    t = obs["time"]
    win = t >= t[-1] - settings.window
    p_total = float(np.mean(obs["power"][win]))
    env = environment(scene, st, params, make_step(scene).neighbors(st))
    q = particle_charges(scene, st)
    pk = dg.particle_power(q, st.velocities, env.E)
    alive = np.asarray(st.alive)
    center = scene.external.position
    dens = float(dg.centre_power_density(st.positions, jnp.where(st.alive, pk, 0.0), st.h,
                                         center=center, radius=centre_radius, mask=st.alive))
    q_max, q_min = (float(v) for v in dg.charge_density_extremes(
        st.positions, q, st.h, np.asarray(st.species), center=center, mask=st.alive))
    speed = np.sqrt(np.sum(np.asarray(st.velocities) ** 2, axis=1))
    return {
        "total_power_W": p_total, "total_power_erg_s": p_total / units.ERG,
        "particle_power_W": float(np.sum(np.where(alive, np.asarray(pk), 0.0))),
        "collisional_loss_W": float(np.mean(obs["collisional_loss"][win])),
        "centre_power_density_W_cm3": dens * units.CM**3,
        "centre_power_density_erg_s_cm3": dens * units.CM**3 / units.ERG,
        "max_speed_cm_s": float(speed[alive].max() / units.CM) if alive.any() else 0.0,
        "max_charge_density_C_m3": q_max, "min_charge_density_C_m3": q_min,
        "steps_per_particle": int(res.n_steps), "final_time_s": float(st.time),
        "stop_reason": str(res.stop_reason),
        "steady_state": bool(str(res.stop_reason).startswith("steady_state")),
        "ion_temperature_max_K": float(np.max(np.where(alive, np.asarray(st.temperature), 0.0))),
    }
