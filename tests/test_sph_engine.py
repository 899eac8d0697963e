"""The SPH pair engine in the step: one pair geometry per configuration, per-species sums in one
pass. Each SPH part of the step (environment, adapt_h, diffusion, pressure, velocity smoothing,
conservative chemistry coupling) is compared with the per-species composition of the public
operators (jaxspark.sph.density / interpolate / ... with one mask per species, the step as it
was written before the engine) on random 3d and axisym states with dead particles, unequal h
and every option on: equal to 1e-12 relative. The operators themselves are checked against
numpy sums written from the formulas (3d) and the number of ring-kernel quadratures traced in
one axisym step is counted (two geometries: 3 each).
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import sph, units
from jaxspark import step as stepmod
from jaxspark import transport as tr
from jaxspark.kernels import get_kernel
from jaxspark.scene import ExternalField, ParticleSpecies, Scene, Solver, Transport
from jaxspark.state import make_state

L = 0.01


@dataclasses.dataclass(frozen=True)
class RandomState:
    geometry: str
    n: int
    seed: int

    def __call__(self, scene, key):
        rng = np.random.default_rng(self.seed)
        d = 3 if self.geometry == "3d" else 2
        pos = rng.uniform(-0.9 * L, 0.9 * L, (self.n, d))
        if self.geometry == "axisym":
            pos[:, 0] = np.abs(pos[:, 0])
            pos[:3, 0] = 0.0  # rings on the axis
        species = rng.integers(0, 3, self.n)
        counts = rng.uniform(0.5, 2.0, self.n) * np.array([1e9, 1e9, 1e7])[species]
        h = rng.uniform(0.8, 1.6, self.n) * 2.5 * L * self.n ** (-1.0 / d)
        st = make_state(pos, counts, geometry=self.geometry, species=species, h=h, key=key)
        return st._replace(alive=jnp.asarray(rng.uniform(size=self.n) > 0.05),
                           velocities=jnp.asarray(rng.normal(size=(self.n, d)) * 1e4),
                           temperature=jnp.asarray(rng.uniform(300, 3000, self.n)))


def random_scene(geometry, n=150, seed=1):
    e = ParticleSpecies("e", -1, units.m_e, Transport(motion="momentum", collision_frequency=1e12,
                                                      diffusion="morrow_lowke", pressure=True))
    p = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(motion="momentum", mobility="morrow_lowke",
                                                              pressure=True))
    m = ParticleSpecies("M-", -1, 32.0 * units.AMU, Transport(mobility="morrow_lowke", diffusion=1e-4))
    d = 3 if geometry == "3d" else 2
    dom = ((0.0, L), (-L, L)) if geometry == "axisym" else ((-L, L),) * d
    return Scene(name=f"engine-{geometry}", geometry=geometry, domain=dom, species=(e, p, m),
                 initial=RandomState(geometry, n, seed),
                 external=ExternalField.point_charge(-1e-9, (0.0,) * d, softening=1e-3),
                 chemistry="air_morrow_lowke",
                 solver=Solver(field_method="direct", field_kernel="cubic", smoothing=True, adapt_h=True,
                               chemistry_method="exponential", chemistry_substeps=1, dt_max=1e-11),
                 t_end=1e-9)


def close(a, b, rtol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    scale = np.maximum(np.abs(b).max(), 1e-300)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


# --- the per-species composition of the public operators (the step before the engine) ------
def ref_environment_sph(scene, st, nbrs):
    kw = dict(geometry=scene.geometry, kernel=scene.solver.sph_kernel)
    S = scene.n_species
    masks = [(st.species == i) & st.alive for i in range(S)]
    own_N = jnp.zeros(st.counts.shape)
    for i in range(S):
        Ni = sph.density(st.positions, st.h, nbrs.idx, mask=masks[i], **kw)
        own_N = jnp.where(st.species == i, Ni, own_N)
    own_N = jnp.where(st.alive, own_N, 1.0)
    vol = 1.0 / own_N
    cols = []
    for i in range(S):
        val = jnp.where(masks[i], st.counts * own_N, 0.0)
        ni = sph.interpolate(val, st.positions, st.h, vol, nbrs.idx, mask=masks[i], **kw)
        cols.append(jnp.where(st.species == i, st.counts * own_N, ni))
    n_all = sph.density(st.positions, st.h, nbrs.idx, mask=st.alive, **kw)
    v_all = jnp.where(st.alive, 1.0 / jnp.where(st.alive, n_all, 1.0), 0.0)
    return own_N, vol, jnp.stack(cols, -1), v_all


@pytest.fixture(scope="module", params=["3d", "axisym"])
def case(request):
    sc = random_scene(request.param)
    st = sc.initial_state()
    params = sc.default_params()
    nbrs = stepmod.make_step(sc).neighbors(st)
    env = stepmod.environment(sc, st, params, nbrs)
    return sc, st, params, nbrs, env


def test_environment_matches_per_species_operators(case):
    sc, st, params, nbrs, env = case
    own_N, vol, dens, v_all = ref_environment_sph(sc, st, nbrs)
    close(env.number_density, own_N)
    close(env.volume, vol)
    close(env.densities, dens)
    # the smoothed field: Shepard interpolation of the unsmoothed one over all alive particles
    raw = stepmod.environment(sc.replace(solver=dataclasses.replace(sc.solver, smoothing=False)),
                              st, params, nbrs)
    E = sph.interpolate(raw.E, st.positions, st.h, v_all, nbrs.idx, geometry=sc.geometry,
                        kernel=sc.solver.sph_kernel, mask=st.alive, normalize=True)
    close(env.E, E)


def test_adapt_h_matches_per_species_operators(case):
    sc, st, params, nbrs, env = case
    h = st.h
    for i in range(sc.n_species):
        mask = (st.species == i) & st.alive
        hi = sph.adapt_smoothing_length(st.positions, st.h, nbrs, sc.solver.h_eta, sc.solver.h_iterations,
                                        geometry=sc.geometry, kernel=sc.solver.sph_kernel, mask=mask)
        h = jnp.where(mask, hi, h)
    close(stepmod._adapt_h(sc, st, nbrs).h, h)
    assert not np.allclose(np.asarray(h), np.asarray(st.h))  # it did something


def test_transport_terms_match_per_species_operators(case):
    sc, st, params, nbrs, env = case
    kw = dict(geometry=sc.geometry, kernel=sc.solver.sph_kernel)
    n = st.counts.shape[0]
    tau = 1e-12
    # diffusion (species 0 and 2 diffuse)
    N_gas = jnp.full((n,), sc.gas.number_density)
    D = tr.species_diffusion(sc, params, st.species, env.E_abs, N_gas)
    dc = jnp.zeros_like(st.counts)
    for i, sp in enumerate(sc.species):
        if not sp.transport.has_diffusion:
            continue
        mask = (st.species == i) & st.alive
        rate = sph.diffusion_rate(jnp.where(mask, st.counts, 0.0), jnp.where(mask, D, 0.0),
                                  st.positions, st.h, env.volume, nbrs.idx, mask=mask, **kw)
        dc = jnp.where(mask, rate * tau, dc)
    close(stepmod._diffuse(sc, st, env, params, tau), st.counts + dc)
    # pressure acceleration (species 0 and 1)
    tab = stepmod._tables(sc, st, params)
    acc = jnp.zeros_like(st.positions)
    for i, sp in enumerate(sc.species):
        if not sp.transport.pressure:
            continue
        mask = (st.species == i) & st.alive
        n_i = jnp.abs(env.densities[:, i])
        p = n_i * units.K_BOLTZMANN * st.temperature
        g = sph.gradient(jnp.where(mask, p, 0.0), st.positions, st.h, env.volume, nbrs.idx, mask=mask, **kw)
        ok = n_i > 0
        a = -g / (sp.mass * jnp.where(ok, n_i, 1.0))[:, None]
        acc = jnp.where((mask & ok)[:, None], a, acc)
    close(stepmod._pressure_acceleration(sc, st, env, tab), acc)
    # velocity smoothing at moved positions (a new geometry)
    moved = st._replace(positions=st.positions + 1e-4 * L * jnp.sin(jnp.arange(st.positions.size)
                                                                   ).reshape(st.positions.shape))
    if sc.geometry == "axisym":
        moved = moved._replace(positions=moved.positions.at[:, 0].set(jnp.abs(moved.positions[:, 0])))
    v = moved.velocities
    for i, sp in enumerate(sc.species):
        if sp.transport.motion != "momentum":
            continue
        mask = (moved.species == i) & moved.alive
        vs = sph.interpolate(jnp.where(mask[:, None], v, 0.0), moved.positions, moved.h, env.volume,
                             nbrs.idx, mask=mask, normalize=True, **kw)
        v = jnp.where(mask[:, None], vs, v)
    got, _ = stepmod._smooth_velocities(sc, moved, env, tab)
    close(got.velocities, v)


def test_conservative_chemistry_matches_per_species_operators(case):
    sc, st, params, nbrs, env = case
    mech = tr.scene_mechanism(sc)
    n, R = st.counts.shape[0], mech.n_reactions
    amounts = jnp.asarray(np.random.default_rng(7).uniform(0, 1e15, (n, R)))
    got = stepmod._conservative_changes(sc, mech, st, env, amounts)
    # reference: the same scatter with one interpolation per species (norms) and per host
    kw = dict(geometry=sc.geometry, kernel=sc.solver.sph_kernel)
    nu = np.asarray(mech.stoichiometry)
    hosts = stepmod._reaction_hosts(mech)
    S = nu.shape[0]
    masks = [(st.species == s) & st.alive for s in range(S)]
    c, ones = st.counts, jnp.ones_like(st.counts)
    interp = lambda vals, m: sph.interpolate(vals, st.positions, st.h, ones, nbrs.idx, mask=m, **kw)  # noqa: E731
    ev = jnp.where(st.alive[:, None], amounts * env.volume[:, None], 0.0)
    norms = {s: interp(jnp.where(masks[s][:, None], jnp.stack([ones, jnp.abs(c)], -1), 0.0), masks[s])
             for s in range(S) if any(nu[s, j] != 0 and hosts[j] != s for j in range(R))}
    feasible = jnp.ones_like(ev, dtype=bool)
    for j in range(R):
        ok = st.species == hosts[j]
        for s in range(S):
            if nu[s, j] != 0 and s != hosts[j]:
                ok = ok & (norms[s][:, 0 if nu[s, j] > 0 else 1] > 0)
        feasible = feasible.at[:, j].set(ok)
    ev = jnp.where(feasible, ev, 0.0)
    dc = sum(jnp.where(st.species == hosts[j], nu[hosts[j], j] * ev[:, j], 0.0) for j in range(R))
    for s in norms:
        for hs in sorted({hosts[j] for j in range(R) if nu[s, j] != 0 and hosts[j] != s}):
            js = [j for j in range(R) if hosts[j] == hs and nu[s, j] != 0]
            prod = sum(jnp.where(nu[s, j] > 0, nu[s, j] * ev[:, j], 0.0) for j in js)
            cons = sum(jnp.where(nu[s, j] < 0, nu[s, j] * ev[:, j], 0.0) for j in js)
            nk = norms[s]
            a_p = jnp.where(nk[:, 0] > 0, prod / jnp.where(nk[:, 0] > 0, nk[:, 0], 1.0), 0.0)
            a_c = jnp.where(nk[:, 1] > 0, cons / jnp.where(nk[:, 1] > 0, nk[:, 1], 1.0), 0.0)
            g = interp(jnp.where(masks[hs][:, None], jnp.stack([a_p, a_c], -1), 0.0), masks[hs])
            dc = dc + jnp.where(masks[s], g[:, 0] + jnp.abs(c) * g[:, 1], 0.0)
    close(got, jnp.where(st.alive, dc, 0.0))


def test_operators_match_numpy_formulas_3d():
    """density, interpolation, diffusion and the corrected gradient of the engine against
    numpy sums over all pairs (cubic kernel, unequal h, dead particles)."""
    rng = np.random.default_rng(2)
    n = 120
    x = rng.uniform(0, 1, (n, 3))
    h = rng.uniform(0.15, 0.25, n)
    alive = rng.uniform(size=n) > 0.1
    A = rng.normal(size=n)
    m, D = rng.uniform(1, 2, n), rng.uniform(0, 1, n)
    K = get_kernel("cubic")
    k, j = np.nonzero(~np.eye(n, dtype=bool))
    idx = jnp.asarray(np.stack([k, j]).astype(np.int32))
    dx = x[k] - x[j]
    r = np.linalg.norm(dx, axis=1)

    def w(r, h):
        q = r / h
        f = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.maximum(2 - q, 0) ** 3)
        return f / (np.pi * h**3)

    def dwdr(r, h):
        q = r / h
        df = np.where(q < 1, -3 * q + 2.25 * q**2, -0.75 * np.maximum(2 - q, 0) ** 2)
        return df / (np.pi * h**4)

    use = alive[j]
    dens = np.bincount(k, np.where(use, w(r, h[k]), 0), n) + np.where(alive, w(0, h), 0)
    V = np.where(alive, 1 / dens, 0)
    hp = 0.5 * (h[k] + h[j])
    interp = np.bincount(k, np.where(use, V[j] * A[j] * w(r, hp), 0), n) + np.where(alive, V * A * w(0, h), 0)
    F = dwdr(r, hp) / r
    flux = 2 * 0.5 * (D[k] + D[j]) * F * (m[k] * V[j] - m[j] * V[k])
    diff = np.bincount(k, np.where(alive[k] & alive[j], flux, 0), n)
    gw = F[:, None] * dx
    s = np.zeros((n, 3))
    M = np.zeros((n, 3, 3))
    np.add.at(s, k, np.where(use, V[j], 0)[:, None] * (A[j] - A[k])[:, None] * gw)
    np.add.at(M, k, np.where(use, V[j], 0)[:, None, None] * gw[:, :, None] * (-dx)[:, None, :])
    ok = np.linalg.det(M) > 1e-3  # the operator's rule: M = I where det M < 1e-3
    Minv = np.where(ok[:, None, None], np.linalg.inv(np.where(ok[:, None, None], M, np.eye(3))), np.eye(3))
    grad = np.einsum("nab,nb->na", Minv, s)
    kw = dict(geometry="3d", mask=jnp.asarray(alive))
    close(sph.density(x, h, idx, **kw)[alive], dens[alive])
    close(sph.interpolate(A, x, h, V, idx, **kw), interp)
    close(sph.diffusion_rate(m, D, x, h, V, idx, **kw), diff)
    close(sph.gradient(A, x, h, V, idx, **kw)[alive], grad[alive], rtol=1e-10)


def _count_calls(jaxpr, cnt):
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("pjit", "jit"):
            cnt[eqn.params["name"]] += 1
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _count_calls(inner, cnt)
    return cnt


def test_one_axisym_step_traces_two_pair_geometries():
    """Euler + chemistry: the geometry at the step start (environment 0, first transport stage)
    and after the first half stage (environment 1, chemistry coupling, environment 2, second
    stage); the velocity smoothing's own geometries at the moved positions are switched off.
    Each full geometry holds 3 ring quadratures (gather, symmetric + derivatives, self)."""
    sc = random_scene("axisym")
    sc = sc.replace(solver=dataclasses.replace(sc.solver, smoothing=False, adapt_h=False))
    st = sc.initial_state()
    stp = stepmod.make_step(sc)
    nbrs = stp.neighbors(st)
    jx = jax.make_jaxpr(lambda s, p, nb: stp.step_fn(s, p, nb))(st, sc.default_params(), nbrs)
    cnt = _count_calls(jx.jaxpr, collections.Counter())
    assert cnt["pair_geometry"] == 2, cnt
    assert cnt["ring_kernel"] == 6, cnt
