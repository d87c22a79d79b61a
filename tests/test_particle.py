"""Particle filter and resampling: moments at fixed keys against the exact Kalman filter.

Tolerances are stated with each check.  Monte Carlo checks use fixed keys, so they are
deterministic; the thresholds are several standard errors wide so that a correct
implementation passes for any key, while a biased weight, a missing term in the EKF proposal's
weight or a wrong likelihood recursion moves the estimates by many standard errors.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.filters import ParticleFilterResult, ekf, particle_filter, pf_init, pf_step
from jaxfusion.filters._particle import _moments, _policy, _reductions, _step
from jaxfusion.filters._particle import _resampling as rs
from jaxfusion.filters._particle._noise import box_muller as _box_muller
from jaxfusion.filters._particle._noise import noise_factor as _noise_factor
from jaxfusion.filters._particle._noise import psd_factor as _psd_factor
from jaxfusion.filters._particle._state import LOG_LIKELIHOOD_FLOOR

F = np.array([[1.0, 0.1], [-0.2, 0.9]])
H = np.array([[1.0, 0.5]])
Q = 0.05 * np.eye(2)
R = np.array([[0.01]])
N_STEPS = 20
N_KEYS = 32


def _linear_model(Q=Q, G=None):
    Fj, Hj = jnp.asarray(F), jnp.asarray(H)
    return jf.NonlinearGaussianSSM(
        lambda x, u: Fj @ x, lambda x, u: Hj @ x, Q, R, np.zeros(2), np.eye(2), G=G
    )


def _simulate(GQG, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=2)
    ys = []
    for _ in range(N_STEPS):
        ys.append(H @ x + rng.normal(size=1) * np.sqrt(R[0, 0]))
        x = F @ x + rng.multivariate_normal(np.zeros(2), GQG)
    ys = np.array(ys)
    ys[7] = np.nan  # one missing measurement
    return ys


def _kalman(ys, GQG):
    """Independent NumPy Kalman filter: filtered means/covs and the exact log-likelihood."""
    m, P = np.zeros(2), np.eye(2)
    ll, ms, Ps = 0.0, [], []
    for y in ys:
        if not np.any(np.isnan(y)):
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            r = y - H @ m
            ll += -0.5 * (r @ np.linalg.solve(S, r) + np.log(np.linalg.det(2 * np.pi * S)))
            m = m + K @ r
            P = P - K @ S @ K.T
        ms.append(m)
        Ps.append(P)
        m, P = F @ m, F @ P @ F.T + GQG
    return np.array(ms), np.array(Ps), ll


YS = _simulate(Q)
KF_MEANS, KF_COVS, KF_LL = _kalman(YS, Q)
# One model object for the whole module: its callables are static in the jit cache key, so
# reusing it lets tests share compiled filters.
MODEL = _linear_model()
KEYS = jax.random.split(jax.random.key(42), N_KEYS)


def _run_keys(model, ys, n, proposal, n_keys=N_KEYS, **kw):
    run = jax.vmap(lambda k: particle_filter(model, ys, None, k, n, proposal=proposal, **kw))
    return run(KEYS[:n_keys])


@pytest.fixture(scope="module")
def runs():
    return {(p, n): _run_keys(MODEL, YS, n, p) for p in ("ekf", "bootstrap") for n in (100, 1000)}


def test_reference_kalman_matches_jaxfusion_ekf():
    fr = ekf(MODEL, YS)
    np.testing.assert_allclose(fr.filtered_means, KF_MEANS, atol=1e-10)
    np.testing.assert_allclose(fr.log_likelihood, KF_LL, atol=1e-10)


@pytest.mark.parametrize("proposal", ["ekf", "bootstrap"])
def test_log_likelihood_unbiased_against_kalman(runs, proposal):
    r = runs[(proposal, 1000)]
    ll = np.asarray(r.log_likelihood)
    assert np.all(np.isfinite(ll))
    # The likelihood estimate (not its log) is unbiased: E[exp(ll - ll_KF)] = 1 within 4 SE.
    ratio = np.exp(ll - KF_LL)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert abs(ratio.mean() - 1.0) < 4 * se + 1e-3, (ratio.mean(), se)
    # and its log is close: mean within 3 std/sqrt(keys) + the Jensen bias var/2
    assert abs(ll.mean() - KF_LL) < 3 * ll.std() / np.sqrt(len(ll)) + ll.var(), ll.mean() - KF_LL


def test_ekf_proposal_far_more_efficient(runs):
    # On a linear model the EKF proposal is the optimal proposal: with 100 particles its
    # log-likelihood spread and mean error are smaller than the bootstrap's with 1000.
    sd = {k: float(np.std(v.log_likelihood)) for k, v in runs.items()}
    assert sd[("ekf", 100)] < 0.35, sd
    assert sd[("ekf", 100)] < sd[("bootstrap", 1000)], sd
    assert sd[("ekf", 1000)] < 0.5 * sd[("bootstrap", 1000)], sd
    rmse = {
        k: float(np.sqrt(np.mean((np.asarray(v.means) - KF_MEANS) ** 2))) for k, v in runs.items()
    }
    assert rmse[("ekf", 100)] < rmse[("bootstrap", 1000)], rmse


@pytest.mark.parametrize("proposal", ["ekf", "bootstrap"])
def test_means_and_covs_approach_kalman(runs, proposal):
    err = {}
    for n in (100, 1000):
        m = np.asarray(runs[(proposal, n)].means)
        err[n] = np.sqrt(np.mean((m - KF_MEANS) ** 2))
    # Monte Carlo error ~ 1/sqrt(n): a factor sqrt(10) = 3.2 expected, ask for 2.
    assert err[1000] < 0.5 * err[100], err
    tol = {"ekf": 0.04, "bootstrap": 0.12}[proposal]
    assert err[1000] < tol, err
    covs = np.asarray(runs[(proposal, 1000)].covs).mean(axis=0)
    ctol = {"ekf": 0.1, "bootstrap": 0.3}[proposal]
    rel = np.abs(covs - KF_COVS).max(axis=(1, 2)) / np.abs(KF_COVS).max(axis=(1, 2))
    assert rel.max() < ctol, rel.max()
    ess = np.asarray(runs[(proposal, 1000)].ess)
    assert np.all((ess >= 1 - 1e-9) & (ess <= 1000 + 1e-6))


@pytest.mark.parametrize(
    "case", ["G_column", "Q_rank_one"], ids=["nv<nx (G 2x1)", "Q semidefinite"]
)
def test_degenerate_transition_noise(case):
    # G Q G^T singular: the proposal works in the noise coordinates v; the Kalman reference
    # uses the same singular state covariance.
    if case == "G_column":
        Gc = np.array([[0.0], [1.0]])
        Qv = np.array([[0.05]])
        # "+ 0 * x[0]" makes G(x) depend on x formally: the per-particle G(x^i) path
        model = _linear_model(Q=Qv, G=lambda x: jnp.asarray(Gc) + 0.0 * x[0])
        GQG = Gc @ Qv @ Gc.T
    else:
        th = 0.3
        v = np.array([np.cos(th), np.sin(th)])
        GQG = 0.05 * np.outer(v, v)  # Cholesky of this fails in float64 (NaN): eigh fallback
        model = _linear_model(Q=GQG)
    ys = _simulate(GQG, seed=3)
    _, _, ll_kf = _kalman(ys, GQG)
    r = _run_keys(model, ys, 500, "ekf", n_keys=16)
    ratio = np.exp(np.asarray(r.log_likelihood) - ll_kf)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert np.all(np.isfinite(r.means)) and np.all(np.isfinite(r.covs))
    assert abs(ratio.mean() - 1.0) < 4 * se + 1e-3, (ratio.mean(), se)


def test_box_muller_draws_are_standard_normal():
    """Odd and even row counts: each row passes a Kolmogorov-Smirnov test against N(0, 1)
    (p > 1e-3 at fixed keys), and the sample covariance of the rows is I within 5 standard
    errors."""
    from scipy import stats

    n = 20_000
    for rows in (1, 2, 3, 6):
        z = np.asarray(_box_muller(jax.random.PRNGKey(rows), rows, n, jnp.float64))
        assert z.shape == (rows, n)
        for row in z:
            assert stats.kstest(row, "norm").pvalue > 1e-3
        C = np.cov(z) if rows > 1 else np.array([[z.var()]])
        assert np.abs(C - np.eye(rows)).max() < 5 * np.sqrt(2.0 / n)
        assert np.abs(z.mean(axis=1)).max() < 5 / np.sqrt(n)
    z32 = _box_muller(jax.random.PRNGKey(0), 2, 1000, jnp.float32)
    assert z32.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(z32)))


def test_constant_noise_map_is_shared():
    x = jnp.ones((5, 2))
    Gc = jnp.array([[0.0], [1.0]])
    const = _linear_model(Q=np.array([[0.05]]), G=lambda x: Gc)
    varying = _linear_model(Q=np.array([[0.05]]), G=lambda x: Gc * x[0])
    assert _noise_factor(const, x).shape == (2, 1)
    assert _noise_factor(varying, x).shape == (5, 2, 1)


def test_psd_factor_of_singular_q():
    th = 0.3
    v = jnp.array([jnp.cos(th), jnp.sin(th)])
    for Qs in (jnp.outer(v, v), jnp.array([[1.0, 2.0], [2.0, 4.0]]), jnp.diag(jnp.array([2.0, 0]))):
        S = _psd_factor(Qs)
        assert bool(jnp.all(jnp.isfinite(S)))
        np.testing.assert_allclose(S @ S.T, Qs, atol=1e-12)
    Qpd = jnp.array([[2.0, 0.3], [0.3, 1.0]])
    np.testing.assert_allclose(_psd_factor(Qpd), jnp.linalg.cholesky(Qpd), atol=1e-14)


def test_nonlinear_model_proposals_agree():
    # Nonlinear f, h: the EKF proposal's linearisation is only approximate, the weights must
    # correct it.  Both filters estimate the same posterior and likelihood.
    def f(x, u):
        return jnp.array([x[0] + 0.1 * x[1], 0.9 * x[1] - 0.3 * jnp.sin(x[0])])

    def h(x, u):
        return jnp.array([jnp.sin(x[0]) + 0.2 * x[1] ** 2])

    model = jf.NonlinearGaussianSSM(f, h, 0.05 * np.eye(2), R, np.zeros(2), 0.25 * np.eye(2))
    rng = np.random.default_rng(5)
    x, ys = rng.normal(size=2) * 0.5, []
    for _ in range(15):
        ys.append(np.asarray(h(x, None)) + 0.1 * rng.normal(size=1))
        x = np.asarray(f(x, None)) + rng.normal(size=2) * np.sqrt(0.05)
    ys = np.array(ys)
    r_e = _run_keys(model, ys, 1000, "ekf", n_keys=8)
    r_b = _run_keys(model, ys, 6000, "bootstrap", n_keys=8)
    m_e, m_b = np.asarray(r_e.means).mean(0), np.asarray(r_b.means).mean(0)
    assert np.sqrt(np.mean((m_e - m_b) ** 2)) < 0.03
    ll_e, ll_b = np.asarray(r_e.log_likelihood), np.asarray(r_b.log_likelihood)
    assert abs(ll_e.mean() - ll_b.mean()) < 0.1, (ll_e.mean(), ll_b.mean())


# ---------------------------------------------------------------------------------------
# Resampling
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial"])
@pytest.mark.parametrize("n", [8, 5])
def test_resampling_unbiased(name, n):
    M = 20000
    w = np.array([0.3, 0.02, 0.0, 0.15, 0.25, 0.08, 0.2, 0.0])
    lw = jnp.log(jnp.asarray(w)) + 7.0  # unnormalised, with two -inf
    keys = jax.random.split(jax.random.key(0), M)
    idx = jax.vmap(lambda k: rs.SCHEMES[name](k, lw, n))(keys)
    assert idx.shape == (M, n) and idx.dtype == jnp.int32
    counts = np.asarray(jax.vmap(lambda i: jnp.bincount(i, length=len(w)))(idx))
    assert np.all(counts[:, w == 0] == 0)  # zero-weight particles are never chosen
    mean, sd = counts.mean(0), counts.std(0)
    # E[offspring_i] = n w_i, within 5 standard errors (+1e-9 for deterministic counts)
    np.testing.assert_array_less(np.abs(mean - n * w), 5 * sd / np.sqrt(M) + 1e-9)
    if name == "systematic":
        # each count is floor or ceil of n w_i
        assert np.all(np.abs(counts - n * w) < 1 + 1e-12)
    if name == "stratified":
        assert np.all(np.abs(counts - n * w) < 2 + 1e-12)
    if name == "multinomial":
        np.testing.assert_allclose(sd**2, n * w * (1 - w), rtol=0.1, atol=1e-9)


@pytest.mark.parametrize("name", ["systematic", "stratified"])
def test_resampling_by_counts_equals_the_search(name):
    # The offspring-count form (a scatter-add and a prefix sum) must draw exactly the indices
    # the binary search over the cumulative weights draws, for any weights and sizes,
    # including zero weights (at the ends too) and all the weight on one particle.
    rng = np.random.default_rng(5)
    cases = []
    for N, n in [(1, 1), (1, 7), (7, 1), (7, 7), (8, 5), (300, 300), (1000, 1000), (1000, 37)]:
        for _ in range(3):
            w = rng.dirichlet(np.full(N, 0.3))
            w[rng.random(N) < 0.3] = 0.0
            cases.append((w, n))
        cases.append((np.eye(N)[0], n))
        cases.append((np.eye(N)[-1], n))
        if N > 2:
            w = np.zeros(N)
            w[[0, -1]] = 0.5
            cases.append((w, n))
    keys = jax.random.split(jax.random.key(11), 4)
    for w, n in cases:
        if w.sum() == 0:
            continue
        W = jnp.asarray(w / w.sum())
        for k in keys:
            a = rs.ancestors_normalised(name, k, W, n, by_counts=True)
            b = rs.ancestors_normalised(name, k, W, n)
            assert a.dtype == jnp.int32 and a.shape == (n,)
            np.testing.assert_array_equal(a, b, err_msg=f"N={len(w)}, n={n}")
            assert np.all(w[np.asarray(a)] > 0)  # never a particle of zero weight


@pytest.mark.parametrize("name", ["systematic", "stratified"])
def test_resampling_by_counts_float32_unbiased(name):
    # In float32 a point within an ulp of a cumulative weight may round the other way than in
    # the search (measured: ~1 index in 10^4 differs); the draws must stay unbiased.
    M, n = 20000, 8
    w = np.array([0.3, 0.02, 0.0, 0.15, 0.25, 0.08, 0.2, 0.0])
    W = jnp.asarray(w, jnp.float32)
    keys = jax.random.split(jax.random.key(2), M)
    idx = jax.vmap(lambda k: rs.ancestors_normalised(name, k, W, n, by_counts=True))(keys)
    counts = np.asarray(jax.vmap(lambda i: jnp.bincount(i, length=len(w)))(idx))
    assert np.all(counts[:, w == 0] == 0)
    mean, sd = counts.mean(0), counts.std(0)
    np.testing.assert_array_less(np.abs(mean - n * w), 5 * sd / np.sqrt(M) + 1e-6)
    assert np.all(np.abs(counts - n * w) < (1 if name == "systematic" else 2) + 1e-5)
    search = jax.vmap(lambda k: rs.ancestors_normalised(name, k, W, n))(keys)
    assert np.mean(np.asarray(search) != np.asarray(idx)) < 1e-3


def test_ordinary_forms_are_chosen_where_the_scan_is_not_one_kernel(monkeypatch):
    # The scan compiles as one kernel up to ONE_KERNEL_MAX_PARTICLES, where a scatter or a
    # matrix product would prevent that: the count-form resampling and the covariance as a
    # product only above; pf_step follows the scan at each size.
    seen, moments = [], []
    ancestors, weighted_moments = rs.ancestors_normalised, _moments.weighted_moments

    def spy(name, key, W, n, *, by_counts=False):
        seen.append((n, by_counts))
        return ancestors(name, key, W, n, by_counts=by_counts)

    def spy_moments(x, W, by_product=False):
        moments.append((x.shape[0], by_product))
        return weighted_moments(x, W, by_product)

    monkeypatch.setattr(rs, "ancestors_normalised", spy)
    monkeypatch.setattr(_step, "weighted_moments", spy_moments)
    small = _policy.ONE_KERNEL_MAX_PARTICLES
    for n in (small, small + 1):
        particle_filter(MODEL, YS[:3], None, jax.random.key(0), n, proposal="bootstrap")
        pf_step(MODEL, pf_init(MODEL, jax.random.key(0), n), YS[0], proposal="bootstrap")
    expected = [(small, False), (small + 1, True)]
    assert sorted(set(seen)) == expected
    assert sorted(set(moments)) == expected


@pytest.mark.parametrize("n", [1, 7, 31, 32, 33, 1000, 1001, 1367])
def test_sum_over_particles_equals_numpy(n):
    # sum_rows folds blocks of rows, then sums the rest in blocks: every remainder case
    rng = np.random.default_rng(n)
    for m in (1, 6, 21):
        a = rng.standard_normal((n, m))
        got = np.asarray(_reductions.sum_rows(jnp.asarray(a)))
        np.testing.assert_allclose(got, a.sum(axis=0), rtol=1e-12, atol=1e-13 * np.sqrt(n))


@pytest.mark.parametrize("by_product", [False, True])
def test_weighted_moments_against_numpy(by_product):
    # A narrow cloud far from the origin (as a particle cloud of arm angles): the two-pass
    # form keeps the covariance accurate where sum W x x^T - mean mean^T would cancel.
    rng = np.random.default_rng(3)
    x = 0.5 + 1e-3 * rng.standard_normal((1000, 6)) @ rng.standard_normal((6, 6))
    W = rng.random(1000) ** 4
    W /= W.sum()
    mean, cov = _moments.weighted_moments(jnp.asarray(x), jnp.asarray(W), by_product=by_product)
    np.testing.assert_allclose(mean, W @ x, rtol=1e-14)
    ref = np.cov(x.T, aweights=W, bias=True)  # sum_i W_i (x_i - mean)(x_i - mean)^T
    np.testing.assert_allclose(cov, ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())
    assert np.array_equal(np.asarray(cov), np.asarray(cov).T)


def test_online_steps_equal_scan_above_the_one_kernel_size():
    n = _policy.ONE_KERNEL_MAX_PARTICLES + 1  # the ordinary program, count resampling
    r = particle_filter(MODEL, YS, None, jax.random.key(4), n, proposal="bootstrap")
    st = pf_init(MODEL, jax.random.key(4), n)
    means = []
    for y in YS:
        st, m, _ = pf_step(MODEL, st, y, proposal="bootstrap")
        means.append(m)
    assert np.asarray(r.resampled).any()
    np.testing.assert_allclose(np.array(means), r.means, atol=1e-12)
    np.testing.assert_allclose(st.log_likelihood, r.log_likelihood, atol=1e-10)


@pytest.mark.parametrize("name", ["systematic", "stratified", "multinomial"])
def test_resampling_degenerate_weights(name):
    key = jax.random.key(1)
    dead = jnp.full((6,), -jnp.inf).at[2].set(jnp.nan)
    idx = rs.SCHEMES[name](key, dead, 6000)
    counts = np.bincount(np.asarray(idx), minlength=6)
    assert np.all(np.abs(counts - 1000) < 200)  # uniform fallback
    one = jnp.full((6,), -jnp.inf).at[4].set(-1e300)
    assert np.all(np.asarray(rs.SCHEMES[name](key, one, 10)) == 4)
    with pytest.raises(ValueError, match="n must"):
        rs.SCHEMES[name](key, jnp.zeros(3), 0)


def test_normalise_log_weights_huge_offset():
    lw = jnp.full((50,), -5e63)
    log_W, log_sum = rs.normalise_log_weights(lw)
    np.testing.assert_allclose(log_W, -np.log(50), atol=1e-12)
    assert np.isfinite(float(log_sum))


# ---------------------------------------------------------------------------------------
# Underflow, transforms, online API, options
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("proposal", ["bootstrap", "ekf"])
def test_all_weights_underflow_gives_finite_output(proposal):
    model = MODEL
    # 1e200: squared residual overflows, log p(y|x) = -inf for every particle (bootstrap);
    # 1e150: every log-weight is finite but near -1e300.
    y = 1e200 if proposal == "bootstrap" else 1e150
    ys = np.full((5, 1), y)
    r = particle_filter(model, ys, None, jax.random.key(0), 64, proposal=proposal)
    for a in r[:4]:
        assert np.all(np.isfinite(np.asarray(a)))
    assert float(r.log_likelihood) == pytest.approx(5 * LOG_LIKELIHOOD_FLOOR)
    np.testing.assert_allclose(r.ess, 64.0)  # uniform fallback weights


def test_same_key_same_result_jit_and_vmap(runs):
    run = lambda k: particle_filter(MODEL, YS, None, k, 100, proposal="ekf")  # noqa: E731
    a, b = run(KEYS[0]), run(KEYS[0])
    c = run(KEYS[1])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a.means, c.means)
    assert isinstance(a, ParticleFilterResult)
    # vmap over keys (the fixture) equals the single-key runs: on CPU exactly, since there a
    # batch runs one key at a time through the same program (jaxfusion._batching.one_at_a_time)
    v = runs[("ekf", 100)]
    tol = 0.0 if jax.default_backend() == "cpu" else 1e-12
    np.testing.assert_allclose(v.means[0], a.means, rtol=0, atol=tol)
    np.testing.assert_allclose(v.means[1], c.means, rtol=0, atol=tol)
    np.testing.assert_allclose(v.log_likelihood[:2], [a.log_likelihood, c.log_likelihood])
    # and under an outer jit
    j = jax.jit(run)(KEYS[0])
    np.testing.assert_allclose(j.means, a.means, atol=1e-12)
    np.testing.assert_allclose(j.log_likelihood, a.log_likelihood, atol=1e-10)


def test_online_steps_equal_scan():
    r = particle_filter(MODEL, YS, None, jax.random.key(3), 100, proposal="ekf")
    st = pf_init(MODEL, jax.random.PRNGKey(3), 100)  # a legacy key: same bits as key(3)
    means, ess = [], []
    for y in YS:
        st, m, P = pf_step(MODEL, st, y, proposal="ekf")
        means.append(m)
        ess.append(st.ess)
    np.testing.assert_allclose(np.array(means), r.means, atol=1e-12)
    np.testing.assert_allclose(np.array(ess), r.ess, atol=1e-9)
    np.testing.assert_allclose(st.log_likelihood, r.log_likelihood, atol=1e-10)
    assert int(st.step) == N_STEPS


def test_online_steps_under_vmap_equal_the_vmapped_filter():
    keys, k = KEYS[:2], 4
    r = jax.vmap(lambda key: particle_filter(MODEL, YS[:k], None, key, 64, proposal="bootstrap"))(
        keys
    )
    st = jax.vmap(lambda key: pf_init(MODEL, key, 64))(keys)
    step = jax.jit(jax.vmap(lambda s, y: pf_step(MODEL, s, y, proposal="bootstrap"), (0, None)))
    means = []
    for y in YS[:k]:
        st, m, _ = step(st, y)
        means.append(m)
    np.testing.assert_allclose(np.stack(means, axis=1), r.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(st.log_likelihood, r.log_likelihood, rtol=1e-12)


@pytest.mark.parametrize("thr", [0.0, 1.0])
def test_log_likelihood_unbiased_never_and_always_resampling(thr):
    # The likelihood recursion must be right both with the weights carried over many steps
    # (never resample) and with uniform weights after every step (always resample).
    r = _run_keys(MODEL, YS, 200, "ekf", n_keys=16, resampling="stratified", ess_threshold=thr)
    assert bool(np.all(np.asarray(r.resampled) == (thr == 1.0)))
    ratio = np.exp(np.asarray(r.log_likelihood) - KF_LL)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert abs(ratio.mean() - 1.0) < 4 * se + 1e-3, (ratio.mean(), se)
    if thr == 0.0:
        # without resampling the weights degenerate: ESS falls over time
        ess = np.asarray(r.ess).mean(0)
        assert ess[-1] < ess[1]


def test_bad_inputs_raise_naming_argument():
    model = MODEL
    key = jax.random.key(0)
    for n in (0, -3, 2.5, True, None):
        with pytest.raises(ValueError, match="num_particles"):
            particle_filter(model, YS, None, key, n)
    with pytest.raises(ValueError, match="proposal"):
        particle_filter(model, YS, None, key, 10, proposal="optimal")
    with pytest.raises(ValueError, match="resampling"):
        particle_filter(model, YS, None, key, 10, resampling="residual")
    for thr in (-0.1, 1.5, float("nan"), "half"):
        with pytest.raises(ValueError, match="ess_threshold"):
            particle_filter(model, YS, None, key, 10, ess_threshold=thr)
    with pytest.raises(ValueError, match="key"):
        particle_filter(model, YS, None, jnp.zeros(3), 10)
    with pytest.raises(ValueError, match="ys"):
        particle_filter(model, YS[:, None], None, key, 10)
    with pytest.raises(ValueError, match="us"):
        particle_filter(model, YS, np.zeros((3, 1)), key, 10)
    with pytest.raises(ValueError, match="model"):
        particle_filter("model", YS, None, key, 10)
    with pytest.raises(ValueError, match="num_particles"):
        pf_init(model, key, 0)
    with pytest.raises(ValueError, match="proposal"):
        pf_step(model, pf_init(model, key, 4), YS[0], proposal="x")


# ---------------------------------------------------------------------------------------
# Choices as objects: proposals and resampling callables
# ---------------------------------------------------------------------------------------
def _wrapped_systematic(key, log_weights, n):
    """A user's own scheme: the public systematic called generically (not recognised)."""
    return jf.filters.systematic(key, log_weights, n)


def _fixed_run(proposal="bootstrap", **kw):
    return particle_filter(MODEL, YS, None, jax.random.key(5), 200, proposal=proposal, **kw)


@pytest.mark.parametrize("thr", [0.5, 1.0])
def test_user_resampling_callable_runs_generically_and_equals_the_builtin(thr):
    ref = _fixed_run(resampling="systematic", ess_threshold=thr)
    assert np.asarray(ref.resampled).any()
    got = _fixed_run(resampling=_wrapped_systematic, ess_threshold=thr)
    np.testing.assert_array_equal(got.means, ref.means)
    np.testing.assert_array_equal(got.log_likelihood, ref.log_likelihood)
    builtin = _fixed_run(resampling=jf.filters.systematic, ess_threshold=thr)
    np.testing.assert_array_equal(builtin.means, ref.means)
    # and the callable is really called: another scheme changes the result
    other = _fixed_run(resampling=jf.filters.multinomial, ess_threshold=thr)
    assert not np.array_equal(other.means, ref.means)


def test_user_resampling_callable_is_called_by_the_online_steppers():
    key = jax.random.key(9)
    r = particle_filter(MODEL, YS, None, key, 64, resampling=_wrapped_systematic)
    ref = particle_filter(MODEL, YS, None, key, 64, resampling="systematic")
    np.testing.assert_array_equal(r.means, ref.means)
    st = pf_init(MODEL, key, 64)
    for y in YS:
        st, _, _ = pf_step(MODEL, st, y, resampling=_wrapped_systematic)
    np.testing.assert_allclose(st.log_likelihood, r.log_likelihood, rtol=0, atol=1e-10)
    pf = jf.filters.pf_online(MODEL, key, 64, resampling=_wrapped_systematic)
    means = np.array([pf.update(y) for y in YS])
    np.testing.assert_allclose(means, r.means, rtol=0, atol=1e-10)


@pytest.mark.parametrize(
    "bad,what",
    [
        (lambda k, lw, n: jnp.zeros((n + 1,), jnp.int32), r"shape \(201,\)"),
        (lambda k, lw, n: jnp.zeros((n, 1), jnp.int32), r"shape \(200, 1\)"),
        (lambda k, lw, n: jnp.zeros((n,)), "dtype float"),
    ],
)
def test_resampling_callable_with_a_wrong_output_raises(bad, what):
    with pytest.raises(ValueError, match=r"resampling must return 200 integer.*" + what):
        _fixed_run(resampling=bad, ess_threshold=1.0)


@pytest.mark.parametrize(
    "obj,kw",
    [
        (jf.filters.Bootstrap(), {"proposal": "bootstrap"}),
        (jf.filters.EKFProposal(), {"proposal": "ekf"}),
        (jf.filters.EKFProposal("particles"), {"proposal": "ekf", "linearise_at": "particles"}),
        (jf.filters.EKFProposal(linearise_at="mean"), {"proposal": "ekf", "linearise_at": "mean"}),
    ],
)
def test_proposal_objects_equal_their_string_forms_bitwise(obj, kw):
    got, ref = _fixed_run(proposal=obj), _fixed_run(**kw)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_proposal_objects_are_hashable_static_configuration():
    assert jf.filters.EKFProposal("mean") == jf.filters.EKFProposal(linearise_at="mean")
    assert hash(jf.filters.EKFProposal("mean")) == hash(jf.filters.EKFProposal("mean"))
    assert jf.filters.EKFProposal() != jf.filters.EKFProposal("mean")
    assert jax.tree_util.tree_leaves(jf.filters.EKFProposal("mean")) == []
    # the two linearisations really differ (the test above could not pass by accident)
    a = _fixed_run(proposal=jf.filters.EKFProposal())
    b = _fixed_run(proposal=jf.filters.EKFProposal("mean"))
    assert not np.array_equal(a.means, b.means)


def test_bad_proposal_and_resampling_values_name_the_argument():
    key = jax.random.key(0)
    for bad in ("optimal", jf.filters.EKFProposal, None, 3):
        with pytest.raises(ValueError, match=r"proposal must be .*'ekf', 'bootstrap'"):
            particle_filter(MODEL, YS, None, key, 10, proposal=bad)
    with pytest.raises(ValueError, match=r"linearise_at must be one of \('particles', 'mean'\)"):
        jf.filters.EKFProposal("middle")
    with pytest.raises(ValueError, match="linearise_at configures proposal='ekf' only"):
        particle_filter(
            MODEL, YS, None, key, 10, proposal=jf.filters.EKFProposal(), linearise_at="mean"
        )
    accepted = r"\('systematic', 'stratified', 'multinomial'\)"
    for bad in ("residual", 3, None):
        with pytest.raises(ValueError, match=r"resampling must be a callable .*" + accepted):
            particle_filter(MODEL, YS, None, key, 10, resampling=bad)
        with pytest.raises(ValueError, match="resampling"):
            jf.filters.pf_online(MODEL, key, 10, resampling=bad)
