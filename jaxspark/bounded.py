"""The step's field in a bounded scene: the particle-mesh field of ``Scene.boundary``.

E at the particles = -grad phi with lap phi = -rho / eps0 in the Boundary's box, the electrodes
(Dirichlet sides) at their potentials, zero normal field at Neumann sides and the axis
(jaxspark.field.mesh: kernel deposit, DST + tridiagonal solve, the same kernel back). The
applied field is part of the solution: no ExternalField is added.

Mesh smoothing length: each particle is deposited and interpolated with
h_mesh = clip(h, d_max, h_cap)  [m], d_max the largest mesh spacing (a kernel narrower than a
cell aliases), h_cap = ``Solver.mesh_h_max`` (default MESH_H_CELLS = 2 x d_max). h_cap fixes the
static stencil; deposit and interpolation use the same h_mesh, so a particle still exerts no
force on itself in free space. Particles with h > h_cap (coarse background) are smeared over a
narrower kernel than their SPH kernel; their field is unchanged beyond both supports.

Also here: the mesh fields an observer reads (|E| and the kernel-deposited density of one
species on the mesh nodes).
"""

from __future__ import annotations

import jax.numpy as jnp

from .kernels import get_kernel
from .units import ELEMENTARY_CHARGE, EPS0

# Scene / State in the annotations are names only: this module reads a scene's fields (it sits
# below jaxspark.scene in the layers and does not import it)

__all__ = ["MESH_H_CELLS", "mesh_layout", "mesh_h_cap", "mesh_smoothing_length", "self_field",
           "mesh_field", "mesh_density"]

#: default cap on the mesh smoothing length, in units of the largest mesh spacing
MESH_H_CELLS = 2.0


def mesh_layout(scene: Scene):
    """The scene's jaxspark.field.mesh.MeshLayout (boundary and Solver.mesh)."""
    from .field.mesh import MeshLayout

    return MeshLayout(scene.boundary, tuple(scene.solver.mesh))


def mesh_h_cap(scene: Scene) -> float:
    """h_cap [m]: Solver.mesh_h_max or MESH_H_CELLS x the largest mesh spacing."""
    d = max(scene.boundary.spacing(scene.solver.mesh))
    cap = scene.solver.mesh_h_max
    return float(max(cap, d) if cap is not None else MESH_H_CELLS * d)


def mesh_smoothing_length(scene: Scene, h):
    """h_mesh = clip(h, largest mesh spacing, h_cap)  [m]."""
    d = max(scene.boundary.spacing(scene.solver.mesh))
    return jnp.clip(h, d, mesh_h_cap(scene))


def _inside(scene: Scene, positions):
    """Positions clipped into the box (dead particles may sit outside; they carry no charge)."""
    lo = jnp.asarray([p[0] for p in scene.boundary.box], positions.dtype)
    hi = jnp.asarray([p[1] for p in scene.boundary.box], positions.dtype)
    return jnp.clip(positions, lo, hi)


def _charges(scene: Scene, state: State):
    z = jnp.asarray(scene.charge_numbers, state.counts.dtype)[state.species]
    q = ELEMENTARY_CHARGE * z * state.counts
    return jnp.where(state.alive, q, 0.0) * (1.0 if scene.space_charge else 0.0)


def _stencil(scene: Scene, positions, h):
    from .field import mesh

    layout = mesh_layout(scene)
    kname = get_kernel(scene.solver.field_kernel).name
    widths = mesh.stencil_width(layout, get_kernel(kname).support * mesh_h_cap(scene))
    st = mesh.stencil_weights(positions, layout, widths, mesh_smoothing_length(scene, h), kname,
                              bilinear=False)
    return layout, widths, kname, st


def _potential(scene: Scene, state: State, voltage_scale=None):
    """(layout, stencil, phi (n0, n1 + 1) V) of the state's charge and the electrodes (their
    potentials times ``voltage_scale``, None: as the Boundary says)."""
    from .field import mesh

    pos = _inside(scene, state.positions)
    layout, widths, kname, st = _stencil(scene, pos, state.h)
    rho = mesh.deposit_values(pos, _charges(scene, state), None, layout, widths, kname, stencil=st)
    phi = mesh.solve_modes(rho / EPS0, 0.0, layout)
    if voltage_scale is not None:
        # linear in the wall potentials: add (s - 1) x the electrodes' own (charge-free) potential
        phi_el = mesh.solve_modes(jnp.zeros_like(rho), 0.0, layout)
        phi = phi + (jnp.asarray(voltage_scale, phi.dtype) - 1.0) * phi_el
    return layout, st, phi


def self_field(scene: Scene, state: State, voltage_scale=None):
    """E (N, d) [V/m] at the particles: their own charge (if ``scene.space_charge``) and the
    electrodes (potentials x ``voltage_scale``, the step's exp(params["log_external"])),
    through the mesh (see the module docstring). jit / grad go through."""
    from .field import mesh

    layout, st, phi = _potential(scene, state, voltage_scale)
    e0, e1 = mesh.mesh_field(phi, boundary=layout.boundary, mesh=layout.mesh)
    flat, w, wr, _, e0s, e1s, _, _ = st
    E0 = mesh.gather_weighted(e0.reshape(-1), flat, wr, e0s)
    E1 = mesh.gather_weighted(e1.reshape(-1), flat, w, e1s)
    return jnp.stack([E0, E1], axis=1)


def mesh_field(scene: Scene, state: State, voltage_scale=None):
    """(E0, E1) on the mesh points (n0 cells, n1 + 1 nodes) [V/m] and the point coordinates
    (x0 (n0,), x1 (n1 + 1,)) m: what the particles' charge and the electrodes (potentials x
    ``voltage_scale``) give there."""
    from .field import mesh

    layout, _, phi = _potential(scene, state, voltage_scale)
    e0, e1 = mesh.mesh_field(phi, boundary=layout.boundary, mesh=layout.mesh)
    x0, x1 = mesh.mesh_coordinates(layout.boundary, layout.mesh)
    return (e0, e1), (jnp.asarray(x0), jnp.asarray(x1))


def mesh_density(scene: Scene, state: State, species: int):
    """Entity density of one species on the mesh points (n0, n1 + 1) [m^-3 in axisym]: its
    counts deposited with the mesh kernel (h_mesh) and divided by the cell volumes."""
    from .field import mesh

    pos = _inside(scene, state.positions)
    layout, widths, kname, st = _stencil(scene, pos, state.h)
    c = jnp.where(state.alive & (state.species == species), state.counts, 0.0)
    # density-like: even mirrors (|sign|) instead of the charge's odd Dirichlet images
    st = st[:3] + (jnp.abs(st[3]),) + st[4:]
    return mesh.deposit_values(pos, c, None, layout, widths, kname, stencil=st)
