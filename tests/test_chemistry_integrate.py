"""Per-particle chemistry integration: analytic solutions, scipy Radau, fast vs accurate paths
(values and gradients), conservation, positivity and stability on both sides of the limits.

Compile cost is kept down by running each diffrax path once, on one batch that holds every
condition the tests need (analytic cases, random conditions, finite-difference perturbations
of the rate multipliers): per-particle params make that possible.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.sparse import block_diag

from jaxspark.chemistry import air, get_mechanism, integrate

M = get_mechanism("air_morrow_lowke")
NAMES = M.reaction_names  # ionization, attachment2, attachment3, recombination_ei, recombination_ii, detachment
R = len(NAMES)
N = 2.5e25
T = 300.0
OFF = -1000.0  # log-multiplier that switches a reaction off (exp(-1000) = 0 in float64)
FD_EPS = 1e-4


def _build_batch():
    """Conditions: (n0 (P, 3), E (P,), dt (P,), logm (P, R)) and index groups."""
    rows = []
    groups = {}

    def add(group, n0, E, dt, logm):
        groups.setdefault(group, []).append(len(rows))
        rows.append((np.asarray(n0, float), float(E), float(dt), np.asarray(logm, float)))

    only = lambda *keep: np.array([0.0 if nm in keep else OFF for nm in NAMES])  # noqa: E731
    # pure attachment (docs/physics/air.md 4.3): 5 and 20 kV/cm, n_e small so nothing else matters
    for ekv in (5.0, 20.0):
        for dt in (1e-9, 1e-8, 5e-8):
            add("attach", [1e14, 1e14, 0.0], ekv * 1e5, dt, only("attachment2", "attachment3"))
    # pure recombination n_e = n_+ (docs/physics/air.md 4.4): n0 = 1e14 cm^-3 = 1e20 m^-3, halves in 50 ns
    for dt in (1e-9, 1e-8, 5e-8):
        add("recomb", [1e20, 1e20, 0.0], 0.0, dt, only("recombination_ei"))
    # avalanche at fixed field (docs/physics/air.md 4.2): 50 kV/cm, x14.58 in 1 ns
    for dt in (1e-10, 5e-10, 1e-9):
        add("aval", [1e14, 1e14, 0.0], 50e5, dt, only("ionization", "attachment2", "attachment3"))
    # stiff limits for the stability tests: rate * dt = 1e3
    nu_a20 = float(air.morrow_lowke(20e5, N).attachment_frequency)
    add("stiff_attach", [1e15, 1e15, 0.0], 20e5, 1e3 / nu_a20, only("attachment2", "attachment3"))
    add("stiff_recomb", [1e20, 1e20, 0.0], 0.0, 1e3 / (2e-13 * 1e20), only("recombination_ei"))
    # random conditions: fields 1-15 MV/m, densities 1e12-1e21 m^-3, dt 1e-12 / 1e-11 / 1e-10 s,
    # random multipliers (every reaction on)
    rng = np.random.default_rng(2024)
    for _ in range(100):
        add("random", 10 ** rng.uniform(12, 21, 3), rng.uniform(1e6, 1.5e7),
            [1e-12, 1e-11, 1e-10][rng.integers(3)], rng.normal(0.0, 0.5, R))
    # finite-difference gradient set: 3 base conditions, central differences in each m_j
    bases = [([3e18, 1e19, 5e18], 8e6, 2e-11), ([1e17, 1e17, 1e20], 4e6, 1e-10),
             ([5e19, 6e19, 1e19], 1.2e7, 3e-11)]
    for b, (n0, E, dt) in enumerate(bases):
        add(f"fd{b}", n0, E, dt, np.zeros(R))
        for j in range(R):
            for s in (+1, -1):
                lm = np.zeros(R)
                lm[j] = s * FD_EPS
                add(f"fd{b}", n0, E, dt, lm)
    n0, E, dt, logm = (np.stack([r[k] for r in rows]) for k in range(4))
    return n0, E, dt, logm, {k: np.array(v) for k, v in groups.items()}, bases


N0, E0, DT, LOGM, GROUPS, FD_BASES = _build_batch()


def _params(logm):
    return {nm: jnp.asarray(logm[:, j]) for j, nm in enumerate(NAMES)}


def _radau_reference(n0, E, dt, logm, rtol=1e-10):
    """scipy solve_ivp(Radau, rtol=1e-10, atol=1e-6 m^-3) on the same equations written out
    independently (numpy, SI, analytic Jacobian). All particles are solved as one
    block-diagonal system with time rescaled to [0, 1] (dy/dtau = dt_p f_p): the error norm
    then mixes particles, so it is checked against rtol = 1e-12 in the self-test below."""
    P = n0.shape[0]
    c = air.morrow_lowke(E, N)
    mult = np.exp(logm)
    W = np.asarray(c.drift_velocity)
    nu_i = np.asarray(c.alpha) * W * mult[:, 0]
    nu_a = (np.asarray(c.eta2) * mult[:, 1] + np.asarray(c.eta3) * mult[:, 2]) * W
    bei = air.BETA_ELECTRON_ION * mult[:, 3]
    bii = air.BETA_ION_ION * mult[:, 4]
    kd = 1.24e-17 * np.exp(-((179.0 / (8.8 + np.asarray(c.reduced_field))) ** 2)) * N * mult[:, 5]

    def f(t, y):
        e, p, q = y.reshape(P, 3).T
        d = np.stack([nu_i * e - nu_a * e - bei * e * p + kd * q,
                      nu_i * e - bei * e * p - bii * p * q,
                      nu_a * e - bii * p * q - kd * q], 1)
        return (d * dt[:, None]).ravel()

    def jac(t, y):
        e, p, q = y.reshape(P, 3).T
        z = np.zeros_like(e)
        J = np.array([[nu_i - nu_a - bei * p, -bei * e, kd + z],
                      [nu_i - bei * p, -bei * e - bii * q, -bii * p],
                      [nu_a + z, -bii * q, -bii * p - kd]]).transpose(2, 0, 1) * dt[:, None, None]
        return block_diag(list(J), format="csc")

    sol = solve_ivp(f, (0.0, 1.0), n0.ravel(), method="Radau", rtol=rtol, atol=1e-6, jac=jac)
    assert sol.success
    return sol.y[:, -1].reshape(P, 3)


def _rel_err(a, b):
    a = np.asarray(a)
    b = np.asarray(b)
    return np.abs(a - b) / np.abs(b)


@pytest.fixture(scope="module")
def radau():
    g = GROUPS["random"]
    return _radau_reference(N0[g], E0[g], DT[g], LOGM[g])


@pytest.mark.slow
def test_radau_reference_is_converged(radau):
    """The block Radau reference at rtol 1e-10 against itself at rtol 1e-12: < 1e-9."""
    g = GROUPS["random"]
    assert _rel_err(radau, _radau_reference(N0[g], E0[g], DT[g], LOGM[g], rtol=1e-12)).max() < 1e-9


def _run(method, **kw):
    f = jax.jit(lambda n0, E, dt, lm: integrate(M, n0, E, N, T, dt, _params(lm), method=method,
                                                return_amounts=True, return_stats=True, **kw))
    n, xi, st = f(N0, E0, DT, LOGM)
    return np.asarray(n), np.asarray(xi), np.asarray(st["num_steps"])


# Tolerances in internal units (1e18 m^-3). atol must stay above the round-off of the largest
# density of a particle (~1e-16 x 1e3 here): at atol = 1e-14 KenCarp's Newton iteration stops
# converging on the densest conditions and the step size collapses (measured: > 4096 steps).
@pytest.fixture(scope="module")
def kvaerno5():
    return _run("kvaerno5", rtol=1e-10, atol=1e-13, max_steps=4096)


@pytest.fixture(scope="module")
def kencarp():
    return _run("kencarp", rtol=1e-10, atol=1e-12, max_steps=4096)


# KenCarp costs a second diffrax compile (~15 s CPU): its copies of the tests are marked slow.
ACCURATE = ["kvaerno5", pytest.param("kencarp", marks=pytest.mark.slow)]


@pytest.mark.parametrize("path", ACCURATE)
def test_pure_attachment_analytic(path, request):
    """n_e = n0 exp(-nu_a t); tau_a = 96.4 ns at 5 kV/cm, 19.2 ns at 20 kV/cm: rel err <= 1e-6."""
    n, _, _ = request.getfixturevalue(path)
    g = GROUPS["attach"]
    nu_a = np.asarray(air.morrow_lowke(E0[g], N).attachment_frequency)
    ref_e = N0[g, 0] * np.exp(-nu_a * DT[g])
    assert _rel_err(n[g, 0], ref_e).max() <= 1e-6
    assert _rel_err(n[g, 2], N0[g, 0] - ref_e).max() <= 1e-6  # what leaves e becomes M-


@pytest.mark.parametrize("path", ACCURATE)
def test_pure_recombination_analytic(path, request):
    """1/n = 1/n0 + beta t, beta = 2e-7 cm^3/s; n0 = 1e14 cm^-3 halves in 50 ns: rel err <= 1e-6."""
    n, _, _ = request.getfixturevalue(path)
    g = GROUPS["recomb"]
    ref = 1.0 / (1.0 / N0[g, 0] + 2e-13 * DT[g])
    assert _rel_err(n[g, 0], ref).max() <= 1e-6
    assert _rel_err(n[g, 1], ref).max() <= 1e-6
    assert n[g[-1], 0] == pytest.approx(0.5e20, rel=1e-6)  # dt = 50 ns: halved


@pytest.mark.parametrize("path", ACCURATE)
def test_avalanche_analytic(path, request):
    """N(t) = N0 exp((alpha - eta)|W| t); at 50 kV/cm nu_eff = 2.680e9 1/s, x14.58 in 1 ns:
    rel err <= 1e-6; net charge conserved to round-off."""
    n, _, _ = request.getfixturevalue(path)
    g = GROUPS["aval"]
    nu = np.asarray(air.morrow_lowke(E0[g], N).effective_ionization_frequency)
    assert _rel_err(n[g, 0], N0[g, 0] * np.exp(nu * DT[g])).max() <= 1e-6
    assert n[g[-1], 0] / N0[g[-1], 0] == pytest.approx(14.58, rel=1e-3)
    q0 = N0[g] @ M.charge_numbers
    q = n[g] @ M.charge_numbers
    assert np.all(np.abs(q - q0) <= 1e-12 * np.abs(n[g]).sum(1))


@pytest.mark.parametrize("path", ACCURATE)
def test_against_scipy_radau(path, request, radau):
    """100 random conditions (1-15 MV/m, 1e12-1e21 m^-3, dt 1e-12..1e-10 s, random
    multipliers): relative error <= 1e-6 on every species of every condition."""
    n, _, steps = request.getfixturevalue(path)
    g = GROUPS["random"]
    err = _rel_err(n[g], radau)
    print(f"\n{path}: max rel err vs Radau {err.max():.2e}, median {np.median(err):.2e}, "
          f"max steps {steps[g].max()}")
    assert err.max() <= 1e-6


@pytest.mark.parametrize("path", ACCURATE)
def test_amounts_close_the_ledger(path, request):
    """n(dt) - n(0) = xi @ stoichiometry^T (the per-reaction amounts) to round-off, and
    charge is conserved on every condition."""
    n, xi, _ = request.getfixturevalue(path)
    scale = np.abs(N0).max(1, keepdims=True) + np.abs(n).max(1, keepdims=True)
    assert np.all(np.abs(n - N0 - xi @ M.stoichiometry.T) <= 1e-9 * scale)
    dq = (n - N0) @ M.charge_numbers
    assert np.all(np.abs(dq) <= 1e-12 * scale[:, 0])
    assert np.all(n >= 0)


def _fast(method, substeps, idx, logm=None, **kw):
    lm = LOGM[idx] if logm is None else logm
    f = jax.jit(lambda n0, E, dt, lm: integrate(M, n0, E, N, T, dt, _params(lm), method=method,
                                                substeps=substeps, **kw))
    return np.asarray(f(N0[idx], E0[idx], DT[idx], lm))


@pytest.mark.parametrize("method", ["rosenbrock", "exponential"])
def test_fast_path_converges_to_accurate(method, radau):
    """Fast-path error against Radau falls with substeps at second order (error ratio >= 8
    between 8 and 32 substeps, i.e. observed order >= 1.5) on the random conditions with
    dt <= 1e-11 s; the error against dt is printed for the record. Bounds at 32 substeps
    (measured 1.6e-3 and 6e-6): ROS2 integrates growth with 1 + z + z^2/2, so its error is
    ~ (nu_i dt)^3 / (6 n^2) (nu_i dt reaches 2 here); the exponential path is exact for the
    linear terms and only the recombination nonlinearity is left."""
    g = GROUPS["random"]
    errs = {}
    for ns in (8, 32):
        y = _fast(method, ns, g)
        e = _rel_err(y, radau).max(1)
        errs[ns] = e
        line = ", ".join(f"dt={d:.0e}: max {e[DT[g] == d].max():.1e}" for d in (1e-12, 1e-11, 1e-10))
        print(f"\n{method} substeps={ns}: {line}")
    small = DT[g] <= 1e-11
    ratio = errs[8][small].max() / errs[32][small].max()
    assert ratio >= 8.0
    assert errs[32][small].max() < {"rosenbrock": 3e-3, "exponential": 3e-5}[method]
    assert np.all(errs[32] <= errs[8] * 1.0001 + 1e-12)  # (floor: round-off-level errors)


def _fd_gradient(n, base):
    """d log n_s / d m_j from the central differences in the accurate batch: (S, R)."""
    g = GROUPS[f"fd{base}"]
    y = np.log(n[g])
    G = np.empty((3, R))
    for j in range(R):
        G[:, j] = (y[1 + 2 * j] - y[2 + 2 * j]) / (2 * FD_EPS)
    return G


@pytest.mark.parametrize("method", ["rosenbrock", pytest.param("exponential", marks=pytest.mark.slow)])
def test_fast_path_gradients_converge(method, kvaerno5):
    """Jacobian d log n_s(dt) / d m_j of the fast path (jax.jacfwd through the substeps)
    against central differences of the accurate path (rtol 1e-10, step 1e-4) on 3 conditions:
    relative error (Frobenius, per condition) falls from 4 to 16 substeps and is then <= 1e-2
    for ROS2 (the condition with nu_i dt = 2.5 dominates; 1.0e-3 at 32) and <= 3e-4 for the
    exponential path."""
    n_acc = kvaerno5[0]
    refs = np.stack([_fd_gradient(n_acc, b) for b in range(len(FD_BASES))])  # (B, S, R)
    n0 = jnp.asarray([b[0] for b in FD_BASES], float)
    E = jnp.asarray([b[1] for b in FD_BASES])
    dt = jnp.asarray([b[2] for b in FD_BASES])
    B = len(FD_BASES)

    def logn(lm, ns):  # shared lm (R,) -> (B, S); each condition depends on lm alone, so
        # d log n_b / d lm equals the per-condition derivative the differences estimate
        p = {nm: lm[j] for j, nm in enumerate(NAMES)}
        return jnp.log(integrate(M, n0, E, N, T, dt, p, method=method, substeps=ns))

    errs = []
    for ns in (4, 16):
        G = np.asarray(jax.jit(jax.jacfwd(lambda lm: logn(lm, ns)))(jnp.zeros(R)))  # (B, S, R)
        errs.append(np.linalg.norm(G - refs, axis=(1, 2)) / np.linalg.norm(refs, axis=(1, 2)))
    errs = np.array(errs)
    print(f"\n{method}: gradient rel err (rows: 4/16 substeps, cols: conditions)\n{errs}")
    assert np.all(errs[1] <= {"rosenbrock": 1e-2, "exponential": 3e-4}[method])
    assert np.all(errs[1] < errs[0])



@pytest.mark.parametrize("method", ["rosenbrock", pytest.param("exponential", marks=pytest.mark.slow)])
def test_fast_path_reverse_mode_matches_forward(method):
    """jax.grad (reverse mode) through the substeps equals jax.jacfwd (the exponential path's
    masked squaring loop must stay reverse-differentiable; its compile costs ~15 s: slow)."""
    n0 = jnp.asarray([b[0] for b in FD_BASES], float)
    E = jnp.asarray([b[1] for b in FD_BASES])
    dt = jnp.asarray([b[2] for b in FD_BASES])

    def logn(lm):
        p = {nm: lm[j] for j, nm in enumerate(NAMES)}
        return jnp.log(integrate(M, n0, E, N, T, dt, p, method=method, substeps=4))

    loss = lambda lm: jnp.sum(logn(lm) * jnp.arange(1.0, 4.0))  # noqa: E731
    gf = np.asarray(jax.jit(jax.jacfwd(loss))(jnp.zeros(R)))
    gr = np.asarray(jax.jit(jax.grad(loss))(jnp.zeros(R)))
    np.testing.assert_allclose(gr, gf, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("method", ["rosenbrock", "exponential"])
def test_fast_path_conservation_positivity_random_rates(method):
    """Random rates (multipliers exp(N(0, 2))), random conditions, dt up to 1e-10 s but with
    the growth kept in the documented range (nu_i h <= 0.3 per substep): densities >= 0 and
    charge conserved to 1e-12 of the densities (a clip at 0 that fired would break that)."""
    rng = np.random.default_rng(7)
    P = 100
    n0 = 10 ** rng.uniform(12, 21, (P, 3))
    E = rng.uniform(1e6, 1.5e7, P)
    lm = rng.normal(0.0, 2.0, (P, R))
    nu_i = np.asarray(air.morrow_lowke(E, N).ionization_frequency) * np.exp(lm[:, 0])
    dt = np.minimum(10 ** rng.uniform(-12, -10, P), 16 * 0.3 / nu_i)
    f = jax.jit(lambda n0, E, dt, lm: integrate(M, n0, E, N, T, dt, _params(lm), method=method,
                                                substeps=16))
    y = np.asarray(f(n0, E, dt, lm))
    assert np.all(y >= 0)
    dq = (y - n0) @ M.charge_numbers
    assert np.all(np.abs(dq) <= 1e-12 * (np.abs(y).sum(1) + n0.sum(1)))


# --- stability ---------------------------------------------------------------------------------
def _single(method, n0, E, dt, keep, substeps=1, **kw):
    lm = np.array([[0.0 if nm in keep else OFF for nm in NAMES]])
    return np.asarray(integrate(M, np.array([n0], float), E, N, T, dt, _params(lm), method=method,
                                substeps=substeps, **kw))[0]


def test_stability_attachment_both_sides(kvaerno5):
    """Attachment at 20 kV/cm (nu_a = 5.22e7 1/s). Explicit Euler: bounded for nu h = 1.9,
    growing without bound for nu h = 2.1 (20 substeps), negative for nu h > 1. The implicit
    paths at nu dt = 1e3 (one substep for the fast ones) stay in [0, n0] and near the exact
    exp(-1000) = 0 (ROS2: <= 1e-3 n0, its damping after one substep), electrons moving to M-."""
    nu = float(air.morrow_lowke(20e5, N).attachment_frequency)
    keep = ("attachment2", "attachment3")
    n0 = [1e15, 1e15, 0.0]
    for z, bounded in ((1.9, True), (2.1, False)):
        y = _single("euler", n0, 20e5, 20 * z / nu, keep, substeps=20)
        assert (abs(y[0]) <= n0[0]) == bounded
    y = _single("euler", n0, 20e5, 1.5 / nu, keep, substeps=1)
    assert y[0] < 0  # nu h > 1: negative density
    i = GROUPS["stiff_attach"][0]
    results = {m: _single(m, n0, 20e5, DT[i], keep) for m in ("rosenbrock", "exponential")}
    results.update(kvaerno5=kvaerno5[0][i])
    for method, y in results.items():
        assert np.all(np.isfinite(y)) and np.all(y >= 0), method
        # ROS2 damps a stiff mode by R(-z) = (1 + 2.414 z) / (1 + 1.707 z)^2 ~ 0.83 / z per
        # substep (L-stable: -> 0, not = 0); the others resolve exp(-1000) = 0
        assert y[0] <= (1e-3 if method == "rosenbrock" else 1e-6) * n0[0], method
        assert y[0] + y[2] == pytest.approx(n0[0], rel=1e-12), method  # charge conserved


def test_stability_recombination_both_sides(kvaerno5):
    """Recombination n_e = n_+ = 1e20 m^-3 (beta n0 = 2e7 1/s). Euler goes negative at
    beta n0 h = 2.5 and is positive at 0.5; the implicit paths at beta n0 dt = 1e3 stay
    positive and bounded by n0; the accurate ones match 1/n = 1/n0 + beta t to 1e-6."""
    n0 = [1e20, 1e20, 0.0]
    b = 2e-13
    assert _single("euler", n0, 0.0, 2.5 / (b * 1e20), ("recombination_ei",))[0] < 0
    assert _single("euler", n0, 0.0, 0.5 / (b * 1e20), ("recombination_ei",))[0] > 0
    i = GROUPS["stiff_recomb"][0]
    exact = 1.0 / (1.0 / 1e20 + b * DT[i])
    results = {m: _single(m, n0, 0.0, DT[i], ("recombination_ei",)) for m in ("rosenbrock", "exponential")}
    results.update(kvaerno5=kvaerno5[0][i])
    for method, y in results.items():
        assert np.all(np.isfinite(y)) and 0 <= y[0] <= n0[0], method
        if method in ("kvaerno5", "kencarp"):
            assert y[0] == pytest.approx(exact, rel=1e-6), method


@pytest.mark.slow
def test_stability_kencarp(kencarp):
    """KenCarp at rate * dt = 1e3 (attachment, recombination): bounded, non-negative, exact."""
    n, _, _ = kencarp
    ia, ir = GROUPS["stiff_attach"][0], GROUPS["stiff_recomb"][0]
    assert np.all(n[[ia, ir]] >= 0) and np.all(np.isfinite(n[[ia, ir]]))
    assert n[ia, 0] <= 1e-6 * 1e15 and n[ia, 2] == pytest.approx(1e15, rel=1e-6)
    assert n[ir, 0] == pytest.approx(1.0 / (1.0 / 1e20 + 2e-13 * DT[ir]), rel=1e-6)


def test_rosenbrock_growth_pole_full_vs_split_jacobian():
    """Pure ionisation (nu_i h = 1/gamma = 0.586 per substep): ROS2 with the full Jacobian
    divides by (1 - gamma h nu_i)^2 ~ 0 and explodes (or goes negative, then is clipped to 0);
    the split (W-method) Jacobian stays
    finite and within its explicit-growth error ((1 + z + z^2/2)^4 / e^(4z) = 0.916 at
    z = 0.586: 10 %) of exp(nu_i dt)."""
    E = 10e6
    nu_i = float(air.morrow_lowke(E, N).ionization_frequency)
    gamma = 1 + 1 / math.sqrt(2)
    h = (1 / gamma) * (1 - 1e-7) / nu_i
    n0 = [1e12, 1e12, 0.0]
    split = _single("rosenbrock", n0, E, 4 * h, ("ionization",), substeps=4, jacobian="split")
    exact = n0[0] * math.exp(nu_i * 4 * h)
    raw = _single("rosenbrock", n0, E, 4 * h, ("ionization",), substeps=4, jacobian="full", clip=False)
    assert not (np.isfinite(raw[0]) and 0 <= raw[0] < 1e3 * exact)  # exploded (or went negative)
    assert split[0] == pytest.approx(exact * (1 + 0.586 + 0.586**2 / 2) ** 4 / math.exp(4 * 0.586), rel=1e-3)
    expo = _single("exponential", n0, E, 4 * h, ("ionization",), substeps=1)
    assert expo[0] == pytest.approx(exact, rel=1e-12)  # exact for linear chemistry


@pytest.mark.parametrize("method", ["rosenbrock", pytest.param("exponential", marks=pytest.mark.slow)])
def test_float32_fast_path(method):
    """float32 at SI densities up to 1e21 m^-3: the fast paths stay finite and agree with
    float64 to 1e-4 (internal units keep n_e n_+ in range)."""
    g = GROUPS["random"][:20]
    y64 = _fast(method, 8, g)
    f = jax.jit(lambda n0, E, dt, lm: integrate(M, n0, E, N, T, dt, _params(lm), method=method,
                                                substeps=8))
    y32 = np.asarray(f(*(jnp.asarray(a, jnp.float32) for a in (N0[g], E0[g], DT[g], LOGM[g]))))
    assert y32.dtype == np.float32 and np.all(np.isfinite(y32))
    assert _rel_err(y32, y64).max() < 1e-4


def test_recommended_substeps():
    """ceil(nu_i dt / target) from the fastest growth frequency at E_max."""
    nu = float(air.morrow_lowke(1.5e7, N).ionization_frequency)
    assert integrate.__module__.endswith("integrate")
    from jaxspark.chemistry import recommended_substeps

    assert recommended_substeps(M, 1.5e7, N, 1e-11) == math.ceil(nu * 1e-11 / 0.1)
    assert recommended_substeps(M, 1.5e7, N, 1e-11, method="exponential") == math.ceil(nu * 1e-11 / 3.0)
    assert recommended_substeps(get_mechanism("net_charge"), 1e7, N, 1e-9) == 1
    with pytest.raises(ValueError, match="target"):
        recommended_substeps(M, 1e7, N, 1e-9, target=0.0)
