"""Axisymmetry: a ring that drifts through the axis comes out on the other side (r -> |r|).

A ring of radius r0 moving radially inwards at speed v passes through r = 0 and, by symmetry,
reappears at r = |r0 - v t| moving outwards; it stays alive and keeps its counts. Reference:
that formula (one step of an exact constant-velocity drift), for both transport integrators.
"""

from __future__ import annotations

import numpy as np
import pytest

import jaxspark
from jaxspark import units
from jaxspark.scene import ExternalField, ParticleSpecies, Scene, Solver, Transport
from jaxspark.state import make_state

MU = 0.04  # m^2/(V s), constant electron mobility
E_R = 1.0e6  # V/m, uniform radial field: electrons (q < 0) move towards the axis
DT = 1.0e-11  # s


class _NoInitial:
    def __call__(self, scene, key):  # pragma: no cover - the test passes its own state
        raise RuntimeError("the test supplies the state")

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _NoInitial)


def _scene(integrator: str) -> Scene:
    electron = ParticleSpecies("e", -1, units.ELECTRON_MASS,
                               Transport(motion="drift", mobility=MU, diffusion=0.0))
    return Scene(
        name="axis-crossing", geometry="axisym", domain=((0.0, 1e-3), (-1e-3, 1e-3)),
        species=(electron,), initial=_NoInitial(), external=ExternalField.uniform((E_R, 0.0)),
        space_charge=False,
        solver=Solver(field_kernel=None, dt_fixed=DT, transport_integrator=integrator),
        t_end=DT, observe_every=1, chunk_steps=1)


@pytest.mark.parametrize("integrator", ["euler", "midpoint"])
def test_ring_crossing_the_axis_is_reflected(integrator):
    v = MU * E_R  # 4e4 m/s: 0.4 um per step
    r0 = np.array([0.1, 0.3, 0.7, 2.0]) * v * DT  # the first three cross the axis in one step
    z0 = np.array([0.0, 1e-4, -2e-4, 3e-4])
    state = make_state(np.stack([r0, z0], axis=1), 1e3, geometry="axisym", h=1e-5)
    scene = _scene(integrator)
    res = jaxspark.simulate(scene, state=state, n_steps=1)
    out = res.state
    np.testing.assert_array_equal(np.asarray(out.alive), True)
    np.testing.assert_allclose(np.asarray(out.positions)[:, 0], np.abs(r0 - v * DT),
                               rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(np.asarray(out.positions)[:, 1], z0, rtol=0, atol=1e-20)
    np.testing.assert_allclose(np.asarray(out.counts), 1e3, rtol=1e-14)
