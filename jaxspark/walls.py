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
- ``"open"``: the particle leaves, booked as outflow only.

No particles are injected: where drift carries electrons away from an electrode (the cathode
for electrons), the layer next to it empties instead of keeping the zero-gradient density a
fluid model's homogeneous Neumann condition would feed in. A particle beyond two sides is
treated side by side (reflections first; it is absorbed by the first electrode it is beyond).
"""

from __future__ import annotations

import jax.numpy as jnp

from .scene import Scene

__all__ = ["wall_update"]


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
