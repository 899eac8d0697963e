"""Whole-system diagnostics: charges, power, losses, mean velocity, energy stores and ledger.

All pure jnp functions of (scene, state, ...), SI units, masked by ``state.alive``.

Energy ledger (what jaxspark.run records, J, cumulative from the start of a run)::

    Delta(K + U + V) = W_field + W_pressure + E_count + E_smoothing - E_outflow - E_gas

K = sum 1/2 m |c| |v|^2 (momentum species; drift species carry no inertia), U = sum (3/2) k_B
|c| T (species thermal energy), V = sum vib_energy (vibrational reservoir); W_field = sum Q E.dx
(the field's work, = the Joule heating for drift species), E_gas = collisional exchange +
vibrational relaxation (the "collisional loss"), E_count = energy carried by counts created /
destroyed (chemistry) or exchanged (diffusion), E_outflow = energy of particles that left.
:func:`ledger_residual` returns left minus right side; the step's exact updates make it vanish
to round-off (tests/test_step*.py checks 1e-6 relative).

Run summary (what ``jaxspark summary run.h5`` adds, :func:`summary`): per-particle power
p_k = Q_k v_k . E_k [W] (:func:`particle_power`); the mean power density at the centre
(:func:`centre_power_density`): the power released inside the *centre*, the ball of radius R_c
(default 1 cm: the inner part of the leader tip's avalanche zone, r_edge = 1.08 cm) about the
centre point (the external point charge, i.e. the tip, for the leader-tip scene; else the
origin), each particle's power spread over its shell-smoothed SPH kernel
(``jaxspark.profiles``), divided by the ball's volume 4/3 pi R_c^3 [W/m^3]; the maximum charge
density (:func:`charge_density_extremes`): the particle values Q_k N_k [C/m^3], N_k the
shell-smoothed model-particle density of the particle's own species at its radius (the paper's
V_k = 1/N_k).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .units import ELEMENTARY_CHARGE, K_BOLTZMANN

__all__ = [
    "species_onehot",
    "total_counts",
    "total_charge",
    "net_charge",
    "mean_velocity",
    "power_extracted",
    "collisional_loss_rate",
    "stored_energy",
    "ledger_residual",
    "LEDGER_TERMS",
    "particle_power",
    "centre_power_density",
    "charge_density_extremes",
    "summary",
    "field_vectors",
    "CENTRE_RADIUS",
]

#: default radius of the "centre" ball of :func:`centre_power_density` [m]
CENTRE_RADIUS = 0.01

#: cumulative ledger terms (keys of the run driver's carry / observables "ledger_<term>")
LEDGER_TERMS = ("work", "joule", "loss", "pressure_work", "count_energy", "smoothing_energy",
                "outflow_energy")


def species_onehot(scene, state) -> jax.Array:
    """(N, S) bool: particle k is an alive member of species s."""
    s = jnp.arange(scene.n_species)
    return (state.species[:, None] == s[None, :]) & state.alive[:, None]


def total_counts(scene, state) -> jax.Array:
    """(S,) total entities per species (alive particles; signed for net-charge species)."""
    return jnp.sum(jnp.where(species_onehot(scene, state), state.counts[:, None], 0.0), axis=0)


def total_charge(scene, state) -> jax.Array:
    """(S,) total charge per species e z_s sum counts  [C] (C/m in 2d)."""
    z = jnp.asarray(scene.charge_numbers, state.counts.dtype)
    return ELEMENTARY_CHARGE * z * total_counts(scene, state)


def net_charge(scene, state) -> jax.Array:
    """Total charge of all alive particles  [C]."""
    return jnp.sum(total_charge(scene, state))


def mean_velocity(state) -> jax.Array:
    """(d,) mean model-particle velocity over alive particles  [m/s] (the paper's criterion b)."""
    w = state.alive.astype(state.velocities.dtype)
    return jnp.sum(state.velocities * w[:, None], axis=0) / jnp.maximum(jnp.sum(w), 1.0)


def power_extracted(scene, state, E) -> jax.Array:
    """sum_k Q_k v_k . E_k = sum j.E V  [W]: the power the particles take from the field
    (velocities as stored in the state; E (N, d) V/m at the particles)."""
    z = jnp.asarray(scene.charge_numbers, state.counts.dtype)[state.species]
    Q = jnp.where(state.alive, ELEMENTARY_CHARGE * z * state.counts, 0.0)
    return jnp.sum(Q * jnp.sum(state.velocities * E, axis=-1))


def collisional_loss_rate(scene, state, params=None) -> jax.Array:
    """Instantaneous energy given to the gas, sum |c| nu' k (T - T_gas) + vib / tau_VT  [W]."""
    nu = jnp.asarray([s.transport.energy_exchange_frequency for s in scene.species],
                     state.counts.dtype)
    if params is not None:
        nu = nu * jnp.exp(params["log_energy_exchange"])
    nu = nu[state.species]
    loss = jnp.abs(state.counts) * nu * K_BOLTZMANN * (state.temperature - state.gas_temperature)
    loss = loss + state.vib_energy / scene.gas.vibrational_relaxation_time
    return jnp.sum(jnp.where(state.alive, loss, 0.0))


def stored_energy(scene, state) -> dict:
    """{"kinetic", "thermal", "vibrational"} energy held by alive particles  [J]."""
    mom = jnp.asarray([s.transport.motion == "momentum" for s in scene.species])[state.species]
    m = jnp.asarray(scene.masses, state.counts.dtype)[state.species]
    cabs = jnp.abs(state.counts)
    v2 = jnp.sum(state.velocities**2, axis=-1)
    alive = state.alive
    return {
        "kinetic": jnp.sum(jnp.where(alive & mom, 0.5 * m * cabs * v2, 0.0)),
        "thermal": jnp.sum(jnp.where(alive, 1.5 * K_BOLTZMANN * cabs * state.temperature, 0.0)),
        "vibrational": jnp.sum(jnp.where(alive, state.vib_energy, 0.0)),
    }


def ledger_residual(stored0: dict, stored1: dict, totals: dict) -> jax.Array:
    """Delta(K + U + V) - (W_field + W_p + E_count + E_smooth - E_outflow - E_gas)  [J]."""
    d_store = sum(stored1[k] - stored0[k] for k in ("kinetic", "thermal", "vibrational"))
    sources = (totals["work"] + totals["pressure_work"] + totals["count_energy"]
               + totals["smoothing_energy"] - totals["outflow_energy"] - totals["loss"])
    return d_store - sources


# =============================================================================================
# run summary (jaxspark summary)
# =============================================================================================
def particle_power(charges, velocities, E) -> jax.Array:
    """p_k = Q_k v_k . E_k  [W] (N,): charges (N,) C, velocities and E (N, d) m/s and V/m."""
    return jnp.asarray(charges) * jnp.sum(jnp.asarray(velocities) * jnp.asarray(E), axis=-1)


def centre_power_density(positions, power, h, *, center=(0.0, 0.0), radius: float = CENTRE_RADIUS,
                         geometry: str = "axisym", mask=None, kernel: str = "cubic",
                         n_grid: int = 257) -> jax.Array:
    """Mean power density in the ball |x - c| <= R  [W/m^3].

    = integral_0^R p(s) 4 pi s^2 ds / (4/3 pi R^3), p(s) = sum_k p_k <W>(s; s_k, h_k) the
    shell-smoothed power density (``jaxspark.profiles.density_profile``), trapezoid on
    ``n_grid`` radii. Each particle's kernel integrates to 1 over space, so a particle whose
    kernel lies inside the ball counts fully, one straddling the surface by the fraction inside.
    """
    if not (float(radius) > 0):
        raise ValueError(f"radius: got {radius!r}; expected a centre radius > 0 in m")
    if int(n_grid) < 3:
        raise ValueError(f"n_grid: got {n_grid!r}; expected an integer >= 3")
    return _centre_power_density(jnp.asarray(positions), jnp.asarray(power), jnp.asarray(h),
                                 None if mask is None else jnp.asarray(mask, bool),
                                 tuple(float(c) for c in center), float(radius), geometry,
                                 kernel, int(n_grid))


@functools.partial(jax.jit, static_argnums=(4, 5, 6, 7, 8))
def _centre_power_density(positions, power, h, mask, center, radius, geometry, kernel, n_grid):
    from .profiles import density_profile, radial_distance

    s_k = radial_distance(positions, center, geometry)
    grid = jnp.linspace(0.0, radius, n_grid, dtype=s_k.dtype)
    dens = density_profile(grid, s_k, power.astype(s_k.dtype), h, kernel=kernel, mask=mask)
    inside = jnp.trapezoid(dens * 4.0 * jnp.pi * grid**2, grid)
    return inside / (4.0 / 3.0 * jnp.pi * radius**3)


def charge_density_extremes(positions, charges, h, species, *, center=(0.0, 0.0),
                            geometry: str = "axisym", mask=None, kernel: str = "cubic"):
    """(max, min) over the particles of the particle values rho_k = Q_k N_k  [C/m^3]; N_k the
    shell-smoothed model-particle density of particle k's own species at its radius (host
    loop over the few species). ``species`` (N,) host ints."""
    import numpy as np

    positions = jnp.asarray(positions)
    alive = (jnp.ones(positions.shape[:1], bool) if mask is None else jnp.asarray(mask, bool))
    sp = np.asarray(species)
    kinds = jnp.asarray(sp[None, :] == np.unique(sp)[:, None])  # (K, N) one row per species
    return _charge_density_extremes(positions, jnp.asarray(charges), jnp.asarray(h), alive,
                                    kinds, tuple(float(c) for c in center), geometry, kernel)


@functools.partial(jax.jit, static_argnums=(5, 6, 7))
def _charge_density_extremes(positions, charges, h, alive, kinds, center, geometry, kernel):
    from .profiles import particle_density, radial_distance

    s_k = radial_distance(positions, center, geometry)
    q = charges.astype(s_k.dtype)
    per = jax.vmap(lambda sel: particle_density(s_k, q, h, kernel=kernel, mask=sel & alive))(kinds)
    rho = jnp.sum(per, axis=0)
    return (jnp.max(jnp.where(alive, rho, -jnp.inf)), jnp.min(jnp.where(alive, rho, jnp.inf)))


def field_vectors(d: dict):
    """E (N, d) V/m at the particles of a ``jaxspark.readback.run_data`` frame: the stored field if
    the file has one, else the particles' own field (jaxspark.field.electric_field with the
    run's softening and kernel; zero in a scene without space charge) plus the external point
    charge or uniform field (the step's field)."""
    import numpy as np

    if d["field"] is not None:
        return np.asarray(d["field"], dtype=float)
    uniform = d.get("uniform_field")
    return np.asarray(_frame_field(d, jnp.asarray(d["positions"]), jnp.asarray(d["charges"]),
                                   jnp.asarray(d["h"]), jnp.asarray(d["alive"]),
                                   None if uniform is None else jnp.asarray(uniform, float)),
                      dtype=float)


def _frame_field(d: dict, x, q, h, alive, uniform):
    """The step's field at x (traceable): own field (zero without space charge) + external."""
    from .field import electric_field

    if d.get("space_charge", True):
        e = electric_field(x, q, geometry=d["geometry"], softening=d["softening"],
                           kernel=d["kernel"], h=None if d["kernel"] is None else h, mask=alive)
    else:
        e = jnp.zeros_like(x)
    if d["tip"] is not None and d["geometry"] == "axisym":
        # the external point charge as the step applies it (jaxspark.field.external)
        from .field.external import point_charge

        unit = point_charge(1.0, d["tip"]["z"], d["tip"]["softening"])
        e = e + d["tip"]["charge"] * unit.field(x, "axisym")
    if uniform is not None:  # the applied uniform field (e.g. the avalanche's)
        e = e + uniform[None, :]
    return e


def _steady_state_settings(resolved: dict) -> dict:
    """The SteadyState entry of the resolved scene's stop criteria (older files: the leader-tip
    initial builder's ``steady_state``); {} if neither."""
    for c in resolved.get("stop", []) or []:
        if isinstance(c, dict) and c.get("type") == "SteadyState":
            return c
    init = resolved.get("initial", {})
    return (init.get("steady_state", {}) if isinstance(init, dict) else {}) or {}


def _steady_state_block(traj, resolved: dict) -> dict:
    """The paper's steady-state criteria evaluated on the file's observables (the scene's
    SteadyState settings from the resolved TOML if present, else the defaults)."""
    import numpy as np

    from .stop import SteadyState, steady_state_reached

    cfg = _steady_state_settings(resolved)
    kw = {k: cfg[k] for k in ("power_rtol", "velocity_rtol", "window") if k in cfg}
    settings = SteadyState(**kw)
    obs = traj.observables
    keys = (settings.time_key, settings.power_key, settings.loss_key, settings.velocity_key)
    if any(k not in obs and k != "time" for k in keys):
        return {"evaluated": False}
    t = (np.asarray(obs["time"].value) if "time" in obs
         else np.asarray(obs[settings.power_key].time))
    series = {settings.time_key: t, **{k: np.asarray(obs[k].value) for k in keys[1:]}}
    if t.shape[0] < 2:
        return {"evaluated": False}
    chk = steady_state_reached(series, settings, xp=np)
    in_win = t >= t[-1] - settings.window
    return {"evaluated": True, "window_s": settings.window,
            "a_power_imbalance": float(chk.power_imbalance), "a_power_rtol": settings.power_rtol,
            "a_held": bool(chk.power_balanced),
            "b_velocity_change": float(chk.velocity_change),
            "b_velocity_rtol": settings.velocity_rtol, "b_held": bool(chk.velocity_steady),
            "window_mean_power_W": float(np.mean(series[settings.power_key][in_win]))}


def summary(traj, *, frame: int = -1, centre_radius: float = CENTRE_RADIUS) -> dict:
    """Summary quantities of a run read back with ``jaxspark.io.read_h5md`` (the ones
    ``jaxspark summary`` adds to the file's own; SI with the paper's CGS twins):

    centre_power_W (power released in the centre ball), centre_power_density_W_cm3 /
    _erg_s_cm3 (:func:`centre_power_density`; centre = the ball of radius ``centre_radius``
    [m] about the external point charge, the tip), particle_power_W (sum_k p_k at the frame:
    compare the observable total_power_W), max_charge_density_C_m3 / _C_cm3 / _statC_cm3 and
    min_charge_density_C_m3 (:func:`charge_density_extremes`), steady_state (the paper's
    criteria (a) and (b) over the last window of the observables).
    """
    if traj.n_frames == 0:
        return {"summary_frame": None}
    with jax.enable_x64(True):  # the file holds float64 data; do the sums in float64
        return _summary(traj, frame, centre_radius)


def _summary(traj, frame: int, centre_radius: float) -> dict:
    import numpy as np

    from .readback import resolved_scene, run_data
    from .units import ERG, STATCOULOMB, CM

    d = run_data(traj, frame)
    resolved = resolved_scene(traj.scene_toml)
    geometry = d["geometry"]
    if geometry == "1d":  # sheets: no centre ball and no radial density; power per area
        e = field_vectors(d)
        p_k = np.where(d["alive"], np.asarray(particle_power(jnp.asarray(d["charges"]),
                                                             jnp.asarray(d["velocities"]),
                                                             jnp.asarray(e))), 0.0)
        out = {"summary_frame": int(traj.step[frame]),
               "centre": {"definition": "not defined for 1d slabs (sheets of charge per area)"},
               "particle_power_W_m2": float(np.sum(p_k))}
        try:
            out["steady_state"] = _steady_state_block(traj, resolved)
        except (KeyError, ValueError) as exc:
            out["steady_state"] = {"evaluated": False, "error": str(exc)}
        return out
    if isinstance(resolved.get("boundary"), dict) and d["field"] is None:  # None is "none"
        # a bounded scene's field is the particle-mesh solve with its electrodes: the free-space
        # field of this summary would be wrong there (and an O(N^2) ring sum at N ~ 1e4-1e5)
        out = {"summary_frame": int(traj.step[frame]),
               "centre": {"definition": "not evaluated for a bounded scene (Scene.boundary): its "
                                        "field is the mesh field; see the run's observables"}}
        try:
            out["steady_state"] = _steady_state_block(traj, resolved)
        except (KeyError, ValueError) as exc:
            out["steady_state"] = {"evaluated": False, "error": str(exc)}
        return out
    center = ((0.0, d["tip"]["z"]) if (d["tip"] is not None and geometry == "axisym")
              else tuple(np.zeros(d["positions"].shape[1])))
    p_k, dens, q_max, q_min = _frame_quantities(d, tuple(float(c) for c in center), float(centre_radius))
    vol = 4.0 / 3.0 * np.pi * centre_radius**3
    out = {
        "summary_frame": int(traj.step[frame]),
        "centre": {"center_m": [float(c) for c in center], "radius_m": float(centre_radius),
                   "definition": "ball of this radius about the tip (external point charge)"},
        "particle_power_W": float(np.sum(p_k)),
        "centre_power_W": dens * vol,
        "centre_power_density_W_cm3": dens * CM**3,
        "centre_power_density_erg_s_cm3": dens * CM**3 / ERG,
        "max_charge_density_C_m3": q_max,
        "max_charge_density_C_cm3": q_max * CM**3,
        "max_charge_density_statC_cm3": q_max * CM**3 / STATCOULOMB,
        "min_charge_density_C_m3": q_min,
    }
    try:
        out["steady_state"] = _steady_state_block(traj, resolved)
    except (KeyError, ValueError) as exc:
        out["steady_state"] = {"evaluated": False, "error": str(exc)}
    return out


def _frame_quantities(d: dict, center: tuple, radius: float):
    """(p_k (N,), centre power density, max and min charge density) of a ``run_data`` frame:
    field_vectors, particle_power, centre_power_density and charge_density_extremes with their
    defaults, as ONE compiled program (a summary is a one-shot evaluation: XLA's backend
    optimisation is switched off, which changes the code, not the arithmetic)."""
    import numpy as np

    from .profiles import particle_density, radial_distance

    stored = d["field"] is not None
    uniform = d.get("uniform_field")
    sp = np.asarray(d["species"])
    kinds = sp[None, :] == np.unique(sp)[:, None]
    geometry, kernel = d["geometry"], "cubic"

    def program(x, v, q, h, alive, kinds, field, uni):
        E = field if stored else _frame_field(d, x, q, h, alive, uni)
        p_k = jnp.where(alive, particle_power(q, v, E), 0.0)
        dens = _centre_power_density(x, p_k, h, alive, center, radius, geometry, kernel, 257)
        s_k = radial_distance(x, center, geometry)
        per = jax.vmap(lambda sel: particle_density(s_k, q, h, kernel=kernel, mask=sel & alive))(kinds)
        rho = jnp.sum(per, axis=0)
        return p_k, dens, jnp.max(jnp.where(alive, rho, -jnp.inf)), jnp.min(jnp.where(alive, rho, jnp.inf))

    args = (d["positions"], d["velocities"], d["charges"], d["h"], np.asarray(d["alive"], bool), kinds,
            np.asarray(d["field"], float) if stored else None,
            None if (stored or uniform is None) else np.asarray(uniform, float))
    args = jax.tree_util.tree_map(jnp.asarray, args)
    compiled = jax.jit(program).lower(*args).compile({"xla_backend_optimization_level": 0})
    p_k, dens, q_max, q_min = compiled(*args)
    return np.asarray(p_k), float(dens), float(q_max), float(q_min)
