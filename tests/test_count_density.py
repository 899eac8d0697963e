"""Count-weighted SPH density (Solver.density = "count_weighted"; opt-in):
n_s(x_k) = sum_{j in s} c_j W(x_k - x_j, (h_k + h_j) / 2) (self included) and V_k = |c_k| / A_k,
A_k = sum_{j in s_k} |c_j| W_kj, against numpy sums written from the formulas; a two-resolution
cloud whose counts jump 7x across a boundary against its smooth analytic density (both forms
shown); the step's ledgers with it; gradients against finite differences, also with counts
at the 1e-250 floor and dead particles."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import sph_engine as eng
from jaxspark.scene import Solver
from jaxspark.state import make_state


def _cubic(r, h, d):
    """Monaghan's M4 cubic spline in d = 2, 3 (support 2 h), from its formula."""
    q = r / h
    f = np.where(q < 1, 1 - 1.5 * q**2 + 0.75 * q**3, 0.25 * np.clip(2 - q, 0, None) ** 3)
    sigma = 10 / (7 * math.pi) if d == 2 else 1 / math.pi
    return sigma / h**d * f


def _all_pairs(n):
    k, j = np.nonzero(~np.eye(n, dtype=bool))
    return jnp.asarray(np.stack([k, j]).astype(np.int32))


def _random_cloud(d=2, n=40, seed=0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 1, (n, d))
    h = rng.uniform(0.15, 0.3, n)
    species = rng.integers(0, 2, n)
    counts = rng.uniform(0.5, 2.0, n) * 10.0 ** rng.integers(0, 3, n)
    alive = rng.uniform(size=n) > 0.15
    return pos, h, species, counts, alive


@pytest.mark.parametrize("d", [2, 3])
def test_count_volume_matches_numpy_sums(d):
    pos, h, sp, c, alive = _random_cloud(d, seed=d)
    c[3] = -c[3]                                          # a negative count (signed_counts)
    n = len(c)
    pg = eng.pair_geometry(jnp.asarray(pos), jnp.asarray(h), _all_pairs(n), jnp.asarray(alive),
                           geometry=f"{d}d")
    V, dens = eng.count_volume_from(pg, jnp.asarray(c), jnp.asarray(sp), 2)
    r = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    W = _cubic(r, 0.5 * (h[:, None] + h[None]), d)        # includes the self term (r = 0)
    ref = np.zeros((n, 2))
    A = np.zeros(n)
    for s in range(2):
        m = alive & (sp == s)
        ref[:, s] = W[:, m] @ c[m]
        A += np.where(sp == s, W[:, m] @ np.abs(c[m]), 0.0)
    own = np.sign(c) * A
    ref[np.arange(n), sp] = own
    Vref = np.abs(c) / A
    a = alive
    np.testing.assert_allclose(np.asarray(V)[a], Vref[a], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(dens)[a], ref[a], rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert np.all(np.asarray(V)[~a] == 1.0)
    # the signed sums of every species (count_density_from) likewise
    nd = eng.count_density_from(pg, jnp.asarray(c), jnp.asarray(sp), 2)
    sig = np.stack([W[:, alive & (sp == s)] @ c[alive & (sp == s)] for s in range(2)], 1)
    np.testing.assert_allclose(np.asarray(nd)[a], sig[a], rtol=1e-12, atol=1e-12 * np.abs(sig).max())


# --- a two-resolution cloud: fine lattice (spacing a / sqrt 7) for x < 0, coarse (a) for x >= 0
A_COARSE = 1.0
HALF = 8.0


def _n_exact(p):
    return 1e12 * (1.0 + 0.5 * np.sin(0.15 * p[:, 0]) * np.cos(0.1 * p[:, 1]))


def _two_lattices(eta=1.3):
    pts, hs = [], []
    for lo, hi, a in ((-HALF, 0.0, A_COARSE / math.sqrt(7)), (0.0, HALF, A_COARSE)):
        xs = np.arange(lo + 0.5 * a, hi, a)
        ys = np.arange(-HALF + 0.5 * a, HALF, a)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        p = np.c_[X.ravel(), Y.ravel()]
        pts.append(p)
        hs.append(np.full(len(p), eta * a))
        pts[-1] = p
    pos = np.concatenate(pts)
    h = np.concatenate(hs)
    spacing2 = np.where(pos[:, 0] < 0, A_COARSE**2 / 7, A_COARSE**2)
    counts = _n_exact(pos) * spacing2                     # counts jump 7x at x = 0
    return pos, h, counts


@dataclasses.dataclass(frozen=True)
class _Given:
    pos: tuple
    h: tuple
    counts: tuple

    def __call__(self, scene, key):
        return make_state(np.asarray(self.pos), np.asarray(self.counts), geometry="2d",
                          h=np.asarray(self.h), key=key)


def _scene(density, initial, **solver):
    import jaxspark

    sc = jaxspark.scenes.get("gaussian-drift", n_per_axis=5)
    dom = ((-2 * HALF, 2 * HALF), (-2 * HALF, 2 * HALF))
    return dataclasses.replace(sc, domain=dom, initial=initial,
                               solver=dataclasses.replace(sc.solver, density=density, **solver))


def _boundary_errors(density):
    from jaxspark.step import make_step

    pos, h, c = _two_lattices()
    sc = _scene(density, _Given(tuple(map(tuple, pos)), tuple(h), tuple(c)))
    st = sc.initial_state()
    stp = make_step(sc)
    env = stp.environment(st, sc.default_params(), stp.neighbors(st))
    n = np.asarray(env.densities[:, 0])
    err = np.abs(n / _n_exact(pos) - 1)
    band = (np.abs(pos[:, 0]) < 2.5) & (np.abs(pos[:, 1]) < HALF - 3)
    inner = (np.abs(pos[:, 0]) < HALF - 3) & (np.abs(pos[:, 1]) < HALF - 3)
    far = (np.abs(np.abs(pos[:, 0]) - 0.5 * HALF) < 1.0) & (np.abs(pos[:, 1]) < HALF - 3)
    V = np.asarray(env.volume)
    return (err[band].max(), np.sqrt(np.mean(err[inner] ** 2)), V, pos,
            np.asarray(env.densities[:, 0]), err[far].max())


def test_two_resolution_cloud_density():
    """Fine lattice (spacing a / sqrt 7) beside a coarse one (a), h = 1.3 spacing, counts
    n(x) x spacing^2 (a 7x jump at x = 0): within 2.5 a of the boundary the count-weighted
    density is within 12 % of the analytic one (measured 9.6 %; rms 2.6 % over |x| < 5 a);
    the particle form c_k N_k is > 50 % off there (measured 134 %, rms 22 %: N_k counts fine
    and coarse particles alike). Far from the boundary both are within 1 %."""
    e_cw, rms_cw, V, pos, n, far_cw = _boundary_errors("count_weighted")
    e_pa, rms_pa, _, _, _, far_pa = _boundary_errors("particle")
    assert e_cw < 0.12 and rms_cw < 0.035, (e_cw, rms_cw)
    assert e_pa > 0.5 and rms_pa > 0.1, (e_pa, rms_pa)
    assert far_cw < 0.01 and far_pa < 0.01, (far_cw, far_pa)
    # V_k n_k = c_k (the volume consistent with the density)
    c = _n_exact(pos) * np.where(pos[:, 0] < 0, 1 / 7, 1.0)
    np.testing.assert_allclose(V * n, c, rtol=1e-12)


def test_density_setting():
    from jaxspark import refine

    ref = refine.Refinement(criteria=(refine.Region((0, 0), (1, 1), 0.1),), h_min=0.01, h_max=1.0)
    assert Solver().density_form == "particle"
    assert Solver(adapt_h=True, refinement=ref).density_form == "particle"
    assert Solver(adapt_h=True, refinement=ref, density="count_weighted").density_form == "count_weighted"
    with pytest.raises(ValueError, match="Solver.density"):
        Solver(density="mass")


@pytest.mark.slow
def test_step_ledgers_with_count_weighted_density():
    """A drift-diffusion step with the count-weighted volumes: counts are conserved to
    round-off (diffusion fluxes are antisymmetric whatever V is) and the ledger's fields are
    the particle form's."""
    import jaxspark

    sc0 = jaxspark.scenes.get("gaussian-drift", n_per_axis=9)
    out = {}
    for form in ("particle", "count_weighted"):
        sc = dataclasses.replace(sc0, solver=dataclasses.replace(sc0.solver, density=form))
        res = jaxspark.simulate(sc, n_steps=4, chunk_steps=4)
        s0, s1 = sc.initial_state(), res.state
        c0 = float(jnp.sum(jnp.where(s0.alive, s0.counts, 0.0)))
        c1 = float(jnp.sum(jnp.where(s1.alive, s1.counts, 0.0)))
        out_counts = float(np.sum(np.asarray(res.observables["outflow_counts"])[-1])) \
            if "outflow_counts" in res.observables else 0.0
        assert abs(c1 + out_counts - c0) <= 1e-12 * c0, form
        out[form] = (sorted(res.observables), np.asarray(s1.counts))
    assert out["particle"][0] == out["count_weighted"][0]
    assert not np.allclose(out["particle"][1], out["count_weighted"][1], rtol=1e-9)


def test_gradient_matches_finite_differences_and_is_safe_at_the_floor():
    pos, h, sp, c, alive = _random_cloud(2, n=30, seed=5)
    n = len(c)
    idx = _all_pairs(n)
    u = np.random.default_rng(1).normal(size=(n, 2))

    @jax.jit
    def loss(x, counts):
        p = jnp.asarray(pos) + x * jnp.asarray(u) * 0.01
        pg = eng.pair_geometry(p, jnp.asarray(h), idx, jnp.asarray(alive), geometry="2d")
        V, dens = eng.count_volume_from(pg, counts * (1 + x), jnp.asarray(sp), 2)
        return jnp.sum(jnp.where(jnp.asarray(alive), V * jnp.sum(dens, 1) ** 2 + 1e3 * V, 0.0))

    cc = jnp.asarray(c)
    g = float(jax.grad(loss)(0.0, cc))
    fd = (float(loss(1e-6, cc)) - float(loss(-1e-6, cc))) / 2e-6
    assert abs(g - fd) <= 1e-6 * abs(fd)
    # species 1 at the floor (all its counts ~1e-250): value and gradients finite
    floor = jnp.where(jnp.asarray(sp) == 1, 1e-250 * jnp.asarray(c), cc)
    gx, gc = jax.grad(loss, argnums=(0, 1))(0.0, floor)
    assert np.isfinite(float(gx)) and np.all(np.isfinite(np.asarray(gc)))
    V, _ = eng.count_volume_from(
        eng.pair_geometry(jnp.asarray(pos), jnp.asarray(h), idx, jnp.asarray(alive), geometry="2d"),
        floor, jnp.asarray(sp), 2)
    assert np.all(np.isfinite(np.asarray(V))) and np.all(np.asarray(V)[alive] > 0)
    # a zero count among zero counts: the particle form's volume, finite gradient
    zero = cc.at[:].set(jnp.where(jnp.asarray(sp) == 1, 0.0, cc))
    gz = jax.grad(loss, argnums=1)(0.0, zero)
    assert np.all(np.isfinite(np.asarray(gz)))
    # vmap over count scales
    vs = jax.vmap(lambda s: loss(0.0, cc * s))(jnp.asarray([1.0, 2.0]))
    assert np.all(np.isfinite(np.asarray(vs)))
