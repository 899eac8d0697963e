"""jaxspark.refine: split / merge conservation, split density error, criteria, bad input,
refinement inside a run, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import capacity, refine
from jaxspark.state import make_state

K_B = 1.380649e-23
MASSES = (9.109e-31, 5.3e-26)
KINETIC = (True, False)       # species 0 a "momentum" species (kinetic energy is stored)
Z = (-1, 1)


def _random_state(geometry, n=60, n_alive=30, seed=0):
    d = {"1d": 1, "2d": 2, "axisym": 2, "3d": 3}[geometry]
    rng = np.random.default_rng(seed)
    return make_state(rng.uniform(0.3, 0.7, (n, d)), rng.uniform(1.0, 5.0, n), geometry=geometry,
                      h=rng.uniform(0.005, 0.02, n), species=rng.integers(0, 2, n),
                      velocities=rng.normal(size=(n, d)) * 1e5,
                      temperature=rng.uniform(300, 3e4, n), gas_temperature=rng.uniform(300, 400, n),
                      vib_energy=rng.uniform(0, 1e-19, n), alive=np.arange(n) < n_alive)


def _totals(st):
    """Per-species totals from numpy formulas: counts, charge, momentum (d,), energy, c x (d,)."""
    a = np.asarray(st.alive)
    s = np.asarray(st.species)[a]
    c = np.asarray(st.counts)[a]
    v = np.asarray(st.velocities)[a]
    x = np.asarray(st.positions)[a]
    T = np.asarray(st.temperature)[a]
    vib = np.asarray(st.vib_energy)[a]
    out = {}
    for i in range(2):
        m = s == i
        e = 1.5 * K_B * np.abs(c[m]) * T[m] + vib[m]
        if KINETIC[i]:
            e = e + 0.5 * MASSES[i] * np.abs(c[m]) * np.sum(v[m] ** 2, axis=1)
        out[i] = {"counts": c[m].sum(), "charge": Z[i] * 1.602176634e-19 * c[m].sum(),
                  "momentum": MASSES[i] * (c[m][:, None] * v[m]).sum(0), "energy": e.sum(),
                  "centroid": (c[m][:, None] * x[m]).sum(0)}
    return out


def _assert_same(t0, t1, rtol=1e-12):
    for i in t0:
        for k in t0[i]:
            a, b = np.atleast_1d(t0[i][k]), np.atleast_1d(t1[i][k])
            scale = np.max(np.abs(a)) + 1e-300
            assert np.max(np.abs(a - b)) <= rtol * scale, (i, k, a, b)


@pytest.mark.parametrize("geometry", ["1d", "2d", "axisym", "3d"])
def test_split_conserves_per_species(geometry):
    st = _random_state(geometry)
    k = refine.stencil_for(geometry).k
    mask = np.zeros(st.n_particles, bool)
    mask[: 30 // k] = True          # fits in the 30 free slots
    new, over = jax.jit(lambda s, m: refine.split(s, m, geometry=geometry))(st, mask)
    assert not bool(over)
    assert int(new.alive.sum()) == 30 + (k - 1) * int(mask.sum())
    _assert_same(_totals(st), _totals(new))
    # daughters: parent's species, velocity, temperature; h scaled by alpha
    st_ = refine.stencil_for(geometry)
    born = np.asarray(new.alive) & ~np.asarray(st.alive)
    assert np.allclose(np.sort(np.asarray(new.h)[born]),
                       np.sort(np.repeat(st_.alpha * np.asarray(st.h)[mask], k - 1)))
    assert set(np.asarray(new.temperature)[born]) <= set(np.asarray(st.temperature)[mask])


def test_split_overflow_flag_keeps_what_did_not_fit_whole():
    st = _random_state("2d", n=40, n_alive=30)        # 10 free slots: one hex7 split (6) fits
    mask = np.zeros(40, bool)
    mask[:3] = True
    new, over = refine.split(st, mask, geometry="2d")
    assert bool(over)
    assert int(new.alive.sum()) == 36
    assert np.array_equal(np.asarray(new.positions)[1:3], np.asarray(st.positions)[1:3])
    _assert_same(_totals(st), _totals(new))


@pytest.mark.parametrize("geometry", ["2d", "axisym", "3d"])
def test_merge_conserves_per_species(geometry):
    st = _random_state(geometry, n=80, n_alive=80, seed=3)
    from jaxspark.neighbors import neighbor_pairs

    nb = neighbor_pairs(st.positions, 0.08, geometry=geometry, mask=st.alive,
                        capacity_multiplier=1.5)
    keep, drop = refine.merge_partners(st, nb.idx, st.alive, jnp.full((80,), 0.08))
    n_pairs = int(np.sum(np.asarray(keep) < 80))
    assert n_pairs >= 5
    # mutual nearest pairs from numpy: same species and sign, within the radius
    x0, sp0 = np.asarray(st.positions), np.asarray(st.species)
    dd = np.linalg.norm(x0[:, None] - x0[None], axis=-1)
    dd[(sp0[:, None] != sp0[None]) | (dd >= 0.08) | np.eye(80, dtype=bool)] = np.inf
    nearest = np.where(np.isfinite(dd.min(1)), dd.argmin(1), -1)
    ref_keep = [a for a in range(80) if nearest[a] > a and nearest[nearest[a]] == a]
    assert np.nonzero(np.asarray(keep) < 80)[0].tolist() == ref_keep
    # given the pair distances (the step passes PairGeometry.r): the same pairs
    ii, jj = np.asarray(nb.idx)
    ok = (ii < 80) & (jj < 80)
    r = np.where(ok, np.linalg.norm(x0[np.minimum(ii, 79)] - x0[np.minimum(jj, 79)], axis=-1), 0.0)
    k2, d2 = refine.merge_partners(st, nb.idx, st.alive, jnp.full((80,), 0.08), jnp.asarray(r))
    assert np.array_equal(np.asarray(k2), np.asarray(keep))
    assert np.array_equal(np.asarray(d2), np.asarray(drop))
    # mutual pairs of one species: each index at most once
    k, d_ = np.asarray(keep), np.asarray(drop)
    used = np.concatenate([k[k < 80], d_[d_ < 80]])
    assert len(used) == len(set(used))
    assert np.all(np.asarray(st.species)[k[k < 80]] == np.asarray(st.species)[d_[d_ < 80]])
    new = jax.jit(lambda s, a, b: refine.merge(s, a, b, masses=MASSES, kinetic=KINETIC,
                                               geometry=geometry))(st, keep, drop)
    assert int(new.alive.sum()) == 80 - n_pairs
    _assert_same(_totals(st), _totals(new))
    # the merged particle sits at the count-weighted centre
    i, j = k[k < 80][0], d_[d_ < 80][0]
    c = np.asarray(st.counts)
    x = np.asarray(st.positions)
    assert np.allclose(np.asarray(new.positions)[i], (c[i] * x[i] + c[j] * x[j]) / (c[i] + c[j]))


def test_split_then_merge_returns_the_totals():
    st = _random_state("2d", n=200, n_alive=20, seed=5)
    new, over = refine.split(st, np.asarray(st.alive), geometry="2d")
    assert not bool(over)
    from jaxspark.neighbors import neighbor_pairs

    nb = neighbor_pairs(new.positions, 0.05, geometry="2d", mask=new.alive, capacity_multiplier=2)
    keep, drop = refine.merge_partners(new, nb.idx, new.alive, 4 * new.h)
    back = refine.merge(new, keep, drop, masses=MASSES, kinetic=KINETIC, geometry="2d")
    assert int(back.alive.sum()) < int(new.alive.sum())
    _assert_same(_totals(st), _totals(back))


def _w2(r, h):
    q = r / h
    f = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.clip(2 - q, 0, None) ** 3)
    return 10 / (7 * np.pi) / h**2 * f


def _density(probes, st):
    a = np.asarray(st.alive)
    x, c, h = (np.asarray(st.positions)[a], np.asarray(st.counts)[a], np.asarray(st.h)[a])
    r = np.linalg.norm(probes[:, None] - x[None], axis=-1)
    return np.sum(c[None] * _w2(r, h[None]), axis=1)


@pytest.mark.parametrize("kind,jitter", [("lattice", 0.0), ("cloud", 0.3)])
def test_split_changes_density_by_at_most_the_documented_error(kind, jitter):
    rng = np.random.default_rng(7)
    ax = np.arange(20.0)
    pos = np.stack(np.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    pos = pos + rng.uniform(-jitter, jitter, pos.shape)
    st = capacity.grow(make_state(pos, np.ones(len(pos)), geometry="2d", h=1.3), 7.01)
    new, over = refine.split(st, st.alive, geometry="2d")
    assert not bool(over)
    inner = np.all((pos > 5.2) & (pos < 19 - 5.2), axis=1)
    n0, n1 = _density(pos[inner], st), _density(pos[inner], new)
    err = np.max(np.abs(n1 - n0) / n0)
    assert err <= refine.SPLIT_DENSITY_ERROR[kind]
    assert err > 0        # the split does change the density (the bound is not vacuous)


def test_axisym_split_keeps_ring_centroid_and_density():
    """Rings: planar weights keep sum c r and sum c z; the package's ring-averaged SPH density at
    the original rings changes by at most the documented lattice error."""
    from jaxspark import sph
    from jaxspark.neighbors import neighbor_pairs

    dr = 1.0
    r = (np.arange(6, 22) + 0.5) * dr
    z = np.arange(16.0)
    R, Zz = np.meshgrid(r, z, indexing="ij")
    pos = np.stack([R.ravel(), Zz.ravel()], 1)
    st = capacity.grow(make_state(pos, 2 * np.pi * pos[:, 0], geometry="axisym", h=1.3), 7.01)
    new, over = refine.split(st, st.alive, geometry="axisym")
    assert not bool(over)
    a0, a1 = np.asarray(st.alive), np.asarray(new.alive)
    c0, c1 = np.asarray(st.counts), np.asarray(new.counts)
    x0, x1 = np.asarray(st.positions), np.asarray(new.positions)
    assert np.allclose((c0[a0, None] * x0[a0]).sum(0), (c1[a1, None] * x1[a1]).sum(0), rtol=1e-13)

    def dens(s):   # the package's sum_j c_j W_ring(kj) at the particles (symmetric h_kj)
        nb = neighbor_pairs(s.positions, 2 * 1.3 * 1.01, geometry="axisym", mask=s.alive,
                            capacity_multiplier=1.5)
        return np.asarray(sph.interpolate(s.counts, s.positions, s.h, jnp.ones(s.n_particles),
                                          nb.idx, geometry="axisym", mask=s.alive))

    inner = np.all((pos > [6 + 5.2, 5.2]) & (pos < [22 - 5.2, 15 - 5.2]), axis=1)
    idx = np.nonzero(inner)[0]          # the parents' slots hold the centre daughters
    n0, n1 = dens(st)[idx], dens(new)[idx]
    err = np.max(np.abs(n1 - n0) / n0)
    assert 0 < err <= refine.SPLIT_DENSITY_ERROR["axisym_lattice"]


def test_bad_input_names_the_setting():
    st = make_state(np.array([[0.001, 0.5], [0.5, 0.5], [0.5, 0.999]]), np.ones(3),
                    geometry="axisym", h=0.01)
    st = capacity.grow(st, 8.0)
    with pytest.raises(ValueError, match="split stencil.*across the axis"):
        refine.split(st, np.arange(st.n_particles) == 0, geometry="axisym", domain=((0, 1), (0, 1)))
    with pytest.raises(ValueError, match="split stencil.*outside the domain"):
        refine.split(st, np.arange(st.n_particles) == 2, geometry="axisym", domain=((0, 1), (0, 1)))
    # traced (inside the step), such parents are skipped, the others split
    new, over = jax.jit(lambda s, m: refine.split(s, m, geometry="axisym",
                                                  domain=((0, 1), (0, 1))))(st, st.alive)
    assert int(new.alive.sum()) == 3 + 6 and not bool(over)
    with pytest.raises(ValueError, match="Refinement.h_min"):
        refine.Refinement(h_min=0.0)
    with pytest.raises(ValueError, match="Refinement.merge_below"):
        refine.Refinement(h_min=1e-6, split_above=1.2, merge_below=0.6).check("2d", True)
    with pytest.raises(ValueError, match="Solver.adapt_h"):
        refine.Refinement(h_min=1e-6).check("2d", False)
    import jaxspark

    sc = jaxspark.scenes.get("gaussian-drift", n_per_axis=5)
    with pytest.raises(ValueError, match="Solver.adapt_h"):        # at scene construction
        dataclasses.replace(sc, solver=dataclasses.replace(
            sc.solver, refinement=refine.Refinement(h_min=1e-7)))
    with pytest.raises(ValueError, match="Solver.refinement"):
        dataclasses.replace(sc.solver, refinement="fine")
    with pytest.raises(ValueError, match="Refinement.stencil"):
        refine.Refinement(h_min=1e-6, stencil="cube9").check("2d", True)
    ref = refine.Refinement(criteria=(refine.Region((0, 0), (1, 1), 1e-4),), h_min=1e-5,
                            max_particles=1000)
    with pytest.raises(ValueError, match="Refinement.max_particles"):
        refine.check_start(ref, st, "axisym")
    with pytest.raises(RuntimeError, match="Refinement.max_particles"):
        refine.grown_state(dataclasses.replace(ref, max_particles=st.n_particles), st)


def test_target_h_and_criteria():
    pos = jnp.array([[0.5, 0.5], [2.0, 2.0], [0.5, 0.5]])
    loc = refine.Local(pos, jnp.array([1e6, 1e6, 4e6]), jnp.ones(3), jnp.array([0.0, 10.0, 0.0]),
                       jnp.full(3, 2.5e25))
    ref = refine.Refinement(criteria=(refine.Region((0, 0), (1, 1), 0.1),
                                      refine.FieldStrength(E_ref=1e6, h_ref=0.2),
                                      refine.DensityGradient(factor=0.5)), h_min=0.01, h_max=1.0)
    h = np.asarray(refine.target_h(ref, loc))
    assert np.allclose(h, [0.1, 0.05, 0.05])
    # ionisation length: factor / (alpha - eta) of Morrow-Lowke (scipy-free reference: the
    # package's coefficients are tested in test_chemistry_air)
    from jaxspark.chemistry.air import morrow_lowke

    co = morrow_lowke(jnp.array(1e7), jnp.array(2.5e25))
    hi = refine.IonisationLength(0.5)(loc._replace(E_abs=jnp.full(3, 1e7)))
    assert np.allclose(hi, 0.5 / float(co.alpha - co.eta2 - co.eta3))


def _refined_scene(n_per_axis=9, every=5, criterion="field", h_max=3.0, **kw):
    import jaxspark

    sc = jaxspark.scenes.get("gaussian-drift", n_per_axis=n_per_axis, **kw)
    h0 = float(sc.initial_state().h[0])
    # the uniform 5 MV/m field asks for h = 0.5 h0 everywhere: unknown before the run, so the
    # first pass runs out of free slots; a Region is known and sized before the run
    crit = (refine.FieldStrength(E_ref=5e6, h_ref=0.5 * h0) if criterion == "field" else
            refine.Region((-1.5e-5, -1.5e-5), (1.5e-5, 1.5e-5), 0.5 * h0))
    ref = refine.Refinement(criteria=(crit,), h_min=0.1 * h0, h_max=h_max * h0, every=every)
    return dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, adapt_h=True,
                                                              refinement=ref)), h0


@pytest.mark.slow
def test_run_with_refinement_grows_capacity_and_conserves(caplog):
    import logging

    import jaxspark

    sc, h0 = _refined_scene()
    s0 = sc.initial_state()
    with caplog.at_level(logging.INFO, logger="jaxspark"):
        res = jaxspark.simulate(sc, n_steps=10, chunk_steps=10)
    assert "out of free slots" in caplog.text          # grown and recomputed, not silent
    st = res.state
    assert st.n_particles > s0.n_particles
    assert int(res.observables["n_alive"][-1]) > int(s0.alive.sum())
    tot0 = float(jnp.sum(jnp.where(s0.alive, s0.counts, 0)))
    tot1 = float(jnp.sum(jnp.where(st.alive, st.counts, 0)))
    assert abs(tot1 - tot0) <= 1e-12 * tot0


@pytest.mark.slow
def test_gradient_through_refinement_matches_finite_differences():
    """jax.grad of a short run with refinement passes (a Region split at step 0, merges outside)
    against central differences; the refinement pattern (alive mask) is the same at +-delta
    (h_max = 1.5 h0: no merge candidates, whose lattice ties could flip)."""
    import jaxspark

    sc, h0 = _refined_scene(n_per_axis=7, every=3, criterion="region", h_max=1.5)
    sc = dataclasses.replace(sc, solver=dataclasses.replace(sc.solver, dt_fixed=2e-12))
    p0 = sc.default_params()

    def run(x):
        p = dict(p0, log_mobility=p0["log_mobility"] + x, log_diffusion=p0["log_diffusion"] + x)
        return jaxspark.simulate(sc, p, n_steps=6, chunk_steps=6).state

    def loss(x):
        st = run(x)
        c = jnp.where(st.alive, st.counts, 0.0)
        return jnp.sum(c * st.positions[:, 1] ** 2) / jnp.sum(c) * 1e10

    s0 = sc.initial_state()
    sp, sm = run(1e-4), run(-1e-4)
    assert np.array_equal(np.asarray(sp.alive), np.asarray(sm.alive))     # frozen pattern
    assert int(sp.alive.sum()) != int(s0.alive.sum())                       # refinement acted
    g = float(jax.grad(loss)(0.0))
    fd = (float(loss(1e-4)) - float(loss(-1e-4))) / 2e-4
    assert np.isfinite(g) and abs(g - fd) <= 1e-4 * abs(fd) + 1e-12


def test_gradient_of_split_and_merge_operations():
    """d/dx of a loss after split then merge (pattern frozen: masks and pairs fixed) against
    central differences, x shifting positions, counts and velocities."""
    st = _random_state("2d", n=60, n_alive=8, seed=11)
    mask = jnp.arange(60) < 4
    keep = jnp.array([0, 1, 60])
    drop = jnp.array([8, 14, 60])     # daughters of parents 0 and 1 (first free slots)

    def f(x):
        s = st._replace(positions=st.positions + x * jnp.linspace(0, 1, 120).reshape(60, 2),
                        counts=st.counts * (1 + x), velocities=st.velocities * (1 + 2 * x))
        s, _ = refine.split(s, mask, geometry="2d")
        s = refine.merge(s, keep, drop, masses=MASSES, kinetic=KINETIC, geometry="2d")
        a = s.alive
        return (jnp.sum(jnp.where(a, s.counts * s.positions[:, 0] ** 2, 0.0))
                + 1e-10 * jnp.sum(jnp.where(a, s.temperature * s.counts, 0.0)))

    g = float(jax.grad(f)(0.0))
    fd = (float(f(1e-6)) - float(f(-1e-6))) / 2e-6
    assert abs(g - fd) <= 1e-6 * abs(fd)


@pytest.mark.slow
def test_ensemble_refinement_without_free_slots_is_an_error():
    """jaxspark.ensemble does not grow the State: a refinement pass that runs out of free slots
    is a RuntimeError naming the members, not a run that silently stops refining."""
    import jaxspark

    sc, h0 = _refined_scene(n_per_axis=5, every=1, criterion="region", h_max=1.5)
    s0 = sc.initial_state()                      # no spare slots: the first split overflows
    with pytest.raises(RuntimeError, match="free slots in members \\[0, 1\\]"):
        jaxspark.ensemble.ensemble(sc, states=[s0, s0], n_steps=2, dt=1e-12)


def test_lineage_through_split_merge_and_h5md(tmp_path):
    """State.lineage (id, parent id): a split gives each daughter a new unique id whose parent
    is the split particle's id, a merge keeps the lower slot's id, capacity.grow pads with -1;
    the H5MD writer records it per frame and read_h5md returns it."""
    from jaxspark import io

    st = refine.track_lineage(_random_state("2d", n=40, n_alive=10, seed=3))
    lin0 = np.asarray(st.lineage)
    assert lin0[:10, 0].tolist() == list(range(10)) and np.all(lin0[:, 1] == -1)
    assert np.all(lin0[10:] == -1)
    mask = jnp.arange(40) < 2                                  # split particles 0 and 1
    s1, over = refine.split(st, mask, geometry="2d")
    assert not bool(over)
    lin = np.asarray(s1.lineage)
    a = np.asarray(s1.alive)
    ids = lin[a, 0]
    assert len(set(ids.tolist())) == ids.size                  # unique among the living
    for p in (0, 1):
        kids = lin[a & (lin[:, 1] == p)]
        assert kids.shape[0] == 7 and np.all(kids[:, 0] >= 10)
    untouched = np.arange(2, 10)
    assert np.array_equal(lin[untouched], lin0[untouched])
    # merge two daughters of particle 0: the lower slot keeps its id, the other ends
    d = np.nonzero(a & (lin[:, 1] == 0))[0]
    keep, drop = int(d[0]), int(d[1])
    s2 = refine.merge(s1, jnp.array([keep]), jnp.array([drop]), masses=MASSES, kinetic=KINETIC,
                      geometry="2d")
    assert int(s2.lineage[keep, 0]) == lin[keep, 0] and not bool(s2.alive[drop])
    g = capacity.grow(s2, 1.5)
    assert g.lineage.shape == (60, 2) and np.all(np.asarray(g.lineage)[40:] == -1)
    path = str(tmp_path / "lin.h5")
    with io.H5MDWriter(path, n_particles=40, geometry="2d", scene_toml='scene = "x"\n') as w:
        w.append(st)
        w.append(s2._replace(step=jnp.asarray(5, jnp.int32)))
    tr = io.read_h5md(path)
    assert tr.particles["lineage"].shape == (2, 40, 2)
    assert np.array_equal(tr.particles["lineage"][1], np.asarray(s2.lineage))
    assert np.array_equal(np.asarray(tr.state(1).lineage), np.asarray(s2.lineage))


@pytest.mark.parametrize("name,geometry", [("line2", "1d"), ("square4", "2d"), ("cube8", "3d")])
def test_even_stencil_splits_a_lattice_into_the_half_spacing_lattice(name, geometry):
    """An even stencil on a lattice of spacing a with h = h_eta a: the daughters form the
    lattice of spacing a / 2 (offset a / 4), each with 2^-D of the counts and h = h_eta a / 2."""
    d = {"1d": 1, "2d": 2, "3d": 3}[geometry]
    a, h_eta = 2e-6, 1.3
    ax = np.arange(4.0) * a
    pos = np.stack(np.meshgrid(*[ax] * d, indexing="ij"), -1).reshape(-1, d)
    st = capacity.grow(make_state(pos, np.full(len(pos), 8.0), geometry=geometry, h=h_eta * a),
                       2.0**d + 0.01)
    stencil = refine.stencil_for(geometry, name, h_eta)
    new, over = refine.split(st, st.alive, geometry=geometry, stencil=stencil)
    assert not bool(over)
    al = np.asarray(new.alive)
    x = np.asarray(new.positions)[al]
    fine = np.arange(-1, 2 * len(ax) - 1) * (a / 2) + a / 4     # a / 4 + k a / 2
    want = np.stack(np.meshgrid(*[fine] * d, indexing="ij"), -1).reshape(-1, d)
    key = lambda y: np.round(y / (a / 4)).astype(int)           # noqa: E731 (quarter spacing)
    assert sorted(map(tuple, key(x))) == sorted(map(tuple, key(want)))
    assert np.allclose(x, key(x) * (a / 4), rtol=0, atol=1e-12 * a)
    assert np.allclose(np.asarray(new.counts)[al], 8.0 / 2**d, rtol=1e-14)
    assert np.allclose(np.asarray(new.h)[al], h_eta * a / 2, rtol=1e-14)
    with pytest.raises(ValueError, match="Refinement.stencil"):
        refine.stencil_for("2d" if d != 2 else "3d", name)
