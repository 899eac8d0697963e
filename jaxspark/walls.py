"""Particles at the sides of a bounded scene (``Scene.boundary``): reflect, absorb, let out.

Per side of the Boundary, for a particle found beyond it after a move:

- axis (r = 0 in axisym): mirrored, r -> -r, v_r -> -v_r (as without a boundary);
- ``"neumann"``: mirrored at the wall, x -> 2 x_wall - x, v_n -> -v_n. This is the particle
  form of zero flux through the wall: no particle crosses it, and a density with zero normal
  gradient stays so (the mirror images of the particles near the wall carry the same density);
- ``"dirichlet"`` (an electrode): absorbed, the particle is masked and its charge booked into
  the outflow of the charge ledger and to that electrode (StepInfo.electrode_charge, C per
  electrode in ``Scene.electrodes`` order); the current into an electrode is the absorbed
  charge per second (observable ``electrode_current``, A; positive for positive charge in);
  for a planar gap of width d the induced (Shockley-Ramo) current I_e = sum_k q_k v_k . grad phi_e
  = -dQ_e/dt, i.e. +-sum_k q_k v_z,k / d, and the induced charge Q_e = -sum_k q_k phi_e(x_k) are
  the observables ``induced_current`` [A] and ``induced_charge`` [C] (phi_e: electrode e at 1 V,
  the others at 0);
- ``"open"``: the particle leaves, booked as outflow only.

No particles are injected: where drift carries electrons away from an electrode (the cathode
for electrons), the layer next to it empties instead of keeping the zero-gradient density a
fluid model's homogeneous Neumann condition would feed in. A particle beyond two sides is
treated side by side (reflections first; it is absorbed by the first electrode it is beyond).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .scene import Scene
from .units import ELEMENTARY_CHARGE

__all__ = ["wall_update", "planar_gap", "weighting_gradients", "induced_charge", "induced_current"]


def wall_update(scene: Scene, positions, velocities):
    """(positions, velocities, inside (N,) bool, absorbed (N, n_electrodes) bool) after the
    side rules above; ``inside``: the particle stays in the box (not absorbed, not out)."""
    b = scene.boundary
    pos, vel = positions, velocities
    names = scene.electrodes
    out = jnp.zeros(pos.shape[:1], bool)
    absorbed = []
    per_side = {}
    for c in range(pos.shape[1]):
        (lo, hi) = b.box[c]
        for side, wall, sgn in (("min", lo, -1.0), ("max", hi, 1.0)):
            kind, _ = b.side(f"{b.coords[c]}_{side}")
            beyond = (pos[:, c] - wall) * sgn > 0
            if kind in ("axis", "neumann"):
                pos = pos.at[:, c].set(jnp.where(beyond, 2.0 * wall - pos[:, c], pos[:, c]))
                vel = vel.at[:, c].set(jnp.where(beyond, -vel[:, c], vel[:, c]))
            else:
                per_side[f"{b.coords[c]}_{side}"] = (c, wall, sgn)
    # after the reflections: absorption / outflow at the remaining sides, first side first
    taken = jnp.zeros(pos.shape[:1], bool)
    got = {}
    for name, (c, wall, sgn) in per_side.items():
        beyond = ((pos[:, c] - wall) * sgn > 0) & ~taken
        taken = taken | beyond
        got[name] = beyond
        out = out | beyond
    for name in names:
        absorbed.append(got[name])
    absorbed = (jnp.stack(absorbed, axis=1) if absorbed
                else jnp.zeros(pos.shape[:1] + (0,), bool))
    return pos, vel, ~out, absorbed


# ------------------------------------------------------------------------------------------------
# induced (Shockley-Ramo) current
# ------------------------------------------------------------------------------------------------
def planar_gap(boundary) -> int | None:
    """Index of the coordinate whose two sides are the only electrodes (Dirichlet) while no side
    is open (the planar gap), else None. There the weighting potential of each electrode is
    linear in that coordinate."""
    kinds = {n: k for n, k, _ in boundary.sides}
    if "open" in kinds.values():
        return None
    electrodes = [n for n, k in kinds.items() if k == "dirichlet"]
    for c, name in enumerate(boundary.coords):
        if sorted(electrodes) == sorted([f"{name}_min", f"{name}_max"]):
            return c
    return None


def weighting_gradients(scene: Scene):
    """grad phi_e (n_electrodes, d) [1/m], ``Scene.electrodes`` order, of each electrode's
    weighting potential phi_e (Laplace; 1 on electrode e, 0 on the other electrodes, the
    Boundary's Neumann / axis / periodic sides). Planar gap of length L along coordinate c:
    phi = (x_c - lo) / L for the c_max plane, (hi - x_c) / L for c_min, so grad phi_e = +-e_c / L.
    ValueError for other boundaries (their weighting fields need a mesh solve)."""
    b = scene.boundary
    c = None if b is None else planar_gap(b)
    if c is None:
        raise ValueError(
            "induced_current: the Boundary is not a planar gap (Dirichlet sides on both ends of one "
            "coordinate only, no open side); the weighting fields of other electrode shapes are not implemented"
        )
    return _weighting(scene, c)[0]


def _weighting(scene: Scene, c: int):
    """(grad phi_e (n_e, d) 1/m, x0_e (n_e, d) m): phi_e(x) = grad phi_e . (x - x0_e)."""
    lo, hi = scene.boundary.box[c]
    n = len(scene.electrodes)
    g, x0 = np.zeros((n, len(scene.boundary.coords))), np.zeros((n, len(scene.boundary.coords)))
    for i, name in enumerate(scene.electrodes):
        top = name.endswith("_max")
        g[i, c] = (1.0 if top else -1.0) / (hi - lo)
        x0[i, c] = lo if top else hi  # the other plane, where phi_e = 0
    return g, x0


def _charges(scene: Scene, state):
    z = jnp.asarray(scene.charge_numbers, state.counts.dtype)[state.species]
    return jnp.where(state.alive, ELEMENTARY_CHARGE * z * state.counts, 0.0)


def induced_charge(scene: Scene, state):
    """Charge induced on each electrode by the particles, Q_e = -sum_k q_k phi_e(x_k)  (C,
    (n_electrodes,)); planar gap only (``weighting_gradients``). The electrodes' own surface
    charge from the applied potentials is not included."""
    weighting_gradients(scene)  # validates the Boundary
    g, x0 = _weighting(scene, planar_gap(scene.boundary))
    dt = state.positions.dtype
    phi = state.positions @ jnp.asarray(g.T, dt) - jnp.asarray(np.sum(g * x0, axis=1), dt)[None, :]  # (N, n_e)
    return -jnp.sum(_charges(scene, state)[:, None] * phi, axis=0)


def induced_current(scene: Scene, state):
    """Shockley-Ramo current of each electrode, I_e = sum_k q_k v_k . grad phi_e = -dQ_e/dt (A,
    (n_electrodes,); ``induced_charge``): positive while positive charge moves toward electrode
    e (or negative charge away from it). Planar gap of length L: I_max = sum_k q_k v_c,k / L =
    -I_min. Over a transit from the other electrode to e it integrates to the charge e then
    absorbs (``electrode_current`` books that charge at the arrival instead)."""
    g = jnp.asarray(weighting_gradients(scene), state.positions.dtype)
    qv = _charges(scene, state)[:, None] * state.velocities  # (N, d)
    return jnp.sum(qv, axis=0) @ g.T
