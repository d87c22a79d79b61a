"""Noise-covariance estimation (``jaxfusion.tuning``), float64 (see conftest).

Independent references: NumPy sample covariances (``estimate_R``), the sampling error of the
covariance of the *true* process noise (EM on long records), ``pykalman``'s EM (the same
M-step on a linear model), a NumPy transcription of DESIGN §6's M-step (``q_update``),
central finite differences (gradients of both losses) and EM's own fixed point (the gradient
optimiser's ML estimate).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxfusion as jf
from jaxfusion import tuning
from jaxfusion.filters import eks
from jaxfusion.tuning import (
    alt2,
    block_mask,
    em,
    em_batch,
    estimate_R,
    from_matrix,
    make_loss,
    negative_log_likelihood,
    optimise_Q,
    output_error,
    q_update,
    run_optimiser,
    with_Q,
)


# ---------------------------------------------------------------------------------------
# Models.  Callables are bound methods of eqx.Modules, so models that differ only in their
# arrays share one compilation.
# ---------------------------------------------------------------------------------------
class Lin(eqx.Module):
    """``x' = F x + B u``, ``y = H x``, constant noise map ``Gm``."""

    F: jax.Array
    H: jax.Array
    Gm: jax.Array

    def f(self, x, u):
        return self.F @ x

    def h(self, x, u):
        return self.H @ x

    def G(self, x):
        return self.Gm


class Pendulum(eqx.Module):
    """Damped pendulum driven by a torque, angle and rate measured through sines, with a
    state-dependent noise map (nx = 2, nv = 2, nu = 1)."""

    dt: float = eqx.field(static=True, default=0.05)

    def f(self, x, u):
        th, om = x[0], x[1]
        return jnp.stack(
            [th + self.dt * om, om + self.dt * (-9.81 * jnp.sin(th) - 0.3 * om + u[0])]
        )

    def h(self, x, u):
        return jnp.stack([jnp.sin(x[0]), x[1] + 0.1 * x[0] ** 2])

    def G(self, x):
        return jnp.array([[0.5 * self.dt, 0.0], [self.dt * jnp.cos(x[0]), self.dt]])


def _first_state(xs):
    """Output map for the output-error loss: the first state component, ``(N, 1)``."""
    return xs[:, :1]


def _zero_output(xs):
    """An output that does not depend on the states (a loss that is flat in ``Q``)."""
    return 0.0 * xs[:, :1]


Q_TRUE = np.array([[1.0, 0.3], [0.3, 0.5]])


def lin_case(kind="id"):
    """``(Lin, R)``: nx = 2 with identity noise map, or nx = 3 with a constant G (nv = 2)."""
    if kind == "id":
        F = np.array([[0.9, 0.1], [0.0, 0.8]])
        H, Gm, R = np.eye(2), np.eye(2), 0.1 * np.eye(2)
    else:
        F = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [0.05, 0.0, 0.7]])
        H, Gm, R = np.eye(3), np.array([[1.0, 0.0], [0.0, 1.0], [0.5, -0.5]]), 0.1 * np.eye(3)
    return Lin(jnp.asarray(F), jnp.asarray(H), jnp.asarray(Gm)), R


def simulate_lin(lin, Q, R, N, seed):
    """True states, measurements and the realised process noise ``w_0..w_{N-1}``."""
    rng = np.random.default_rng(seed)
    F, H, Gm = (np.asarray(a) for a in (lin.F, lin.H, lin.Gm))
    nx = F.shape[0]
    w = rng.multivariate_normal(np.zeros(len(Q)), Q, size=N)
    e = rng.multivariate_normal(np.zeros(len(R)), R, size=N)
    x = rng.standard_normal(nx)  # x_0 ~ N(0, I) = the prior
    xs = np.empty((N, nx))
    for k in range(N):
        xs[k] = x
        x = F @ x + Gm @ w[k]
    return xs, xs @ H.T + e, w


def lin_model(lin, R, Q0, identity_G=True):
    nx = lin.F.shape[0]
    G = None if identity_G else lin.G
    return jf.NonlinearGaussianSSM(lin.f, lin.h, Q0, R, np.zeros(nx), np.eye(nx), G=G)


@pytest.fixture(scope="module")
def short_lin():
    """nx = 2, identity noise map, N = 300: the workhorse of the faster tests."""
    lin, R = lin_case("id")
    xs, ys, _ = simulate_lin(lin, Q_TRUE, R, 300, seed=1)
    return lin_model(lin, R, 0.2 * np.eye(2)), jnp.asarray(ys), xs


def pendulum_record(N=120, seed=3):
    rng = np.random.default_rng(seed)
    p = Pendulum()
    Q = np.array([[0.4, 0.1], [0.1, 0.3]])
    R = np.diag([0.02**2, 0.05**2])
    us = 2.0 * np.sin(0.3 * np.arange(N))[:, None]
    x = np.array([0.8, 0.0])
    xs, ys = np.empty((N, 2)), np.empty((N, 2))
    for k in range(N):
        xs[k] = x
        ys[k] = np.asarray(p.h(jnp.asarray(x), None)) + rng.multivariate_normal(np.zeros(2), R)
        w = rng.multivariate_normal(np.zeros(2), Q)
        x = np.asarray(p.f(jnp.asarray(x), jnp.asarray(us[k]))) + np.asarray(p.G(x)) @ w
    model = jf.NonlinearGaussianSSM(p.f, p.h, Q, R, np.array([0.8, 0.0]), 0.01 * np.eye(2), G=p.G)
    return model, jnp.asarray(ys), jnp.asarray(us), xs


def sample_cov_sd(S, N):
    """Standard error of each entry of a sample covariance of ``N`` draws of ``N(0, S)``:
    ``sqrt((S_ii S_jj + S_ij^2) / N)``."""
    d = np.diag(S)
    return np.sqrt((np.outer(d, d) + S**2) / N)


def is_spd(M):
    M = np.asarray(M)
    return (
        np.allclose(M, M.T, rtol=0, atol=1e-12 * np.abs(M).max())
        and np.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0
    )


# ---------------------------------------------------------------------------------------
# estimate_R
# ---------------------------------------------------------------------------------------
R_STILL = np.array([[4.0, 1.0, 0.5], [1.0, 2.0, -0.3], [0.5, -0.3, 1.0]]) * 1e-4


def still_data(N=20000, drift=False, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.multivariate_normal(np.zeros(3), R_STILL, size=N)
    offset = np.array([0.7, -9.81, 3.0])  # sensor bias / gravity reading
    y = offset + e
    if drift:
        y = y + np.outer(np.arange(N) / N, [0.5, -2.0, 1.0])  # 20-100x the noise std
    return y, e


def test_estimate_R_recovers_covariance_with_offset():
    ys, e = still_data()
    Rh = np.asarray(estimate_R(ys))
    sd = sample_cov_sd(R_STILL, len(ys))
    assert np.all(np.abs(Rh - R_STILL) <= 4 * sd)
    # exactly the unbiased sample covariance (mean removed)
    np.testing.assert_allclose(Rh, np.cov(ys, rowvar=False, ddof=1), rtol=1e-10)
    assert Rh.shape == (3, 3) and np.allclose(Rh, Rh.T, rtol=0, atol=0)


def test_estimate_R_linear_detrend_removes_drift():
    ys, _ = still_data(drift=True)
    sd = sample_cov_sd(R_STILL, len(ys))
    Rl = np.asarray(estimate_R(ys, detrend="linear"))
    assert np.all(np.abs(Rl - R_STILL) <= 4 * sd)
    # the mean alone leaves the drift in (power check: the tolerance above is discriminating)
    Rm = np.asarray(estimate_R(ys, detrend="mean"))
    assert np.abs(Rm - R_STILL).max() > 100 * sd.max()


def test_estimate_R_drops_nan_rows():
    ys, _ = still_data(N=500)
    bad = ys.copy()
    bad[[3, 50, 400], 1] = np.nan
    keep = np.ones(len(ys), bool)
    keep[[3, 50, 400]] = False
    np.testing.assert_allclose(estimate_R(bad), estimate_R(ys[keep]), rtol=1e-12)


def test_estimate_R_bad_input():
    ys, _ = still_data(N=10)
    with pytest.raises(ValueError, match="ys"):
        estimate_R(ys[:2])  # mean: needs 3 rows
    with pytest.raises(ValueError, match="ys"):
        estimate_R(ys[:3], detrend="linear")  # linear: needs 4 rows
    with pytest.raises(ValueError, match="ys"):
        estimate_R(ys[:, 0])  # not 2-D
    with pytest.raises(ValueError, match="detrend"):
        estimate_R(ys, detrend="quadratic")
    estimate_R(ys[:3])  # the minimum is accepted
    estimate_R(ys[:4], detrend="linear")


# ---------------------------------------------------------------------------------------
# parameterisation
# ---------------------------------------------------------------------------------------
def _spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T + 0.5 * np.eye(n)


def test_from_matrix_round_trip():
    rng = np.random.default_rng(0)
    Qd = np.diag([1e-4, 2.0, 3e3, 0.5])
    p = from_matrix(Qd, "diag")
    assert p.theta.shape == (4,) and p.kind == "diag" and p.n == 4
    np.testing.assert_allclose(p.matrix(), Qd, rtol=1e-13, atol=0)
    Qf = _spd(rng, 4)
    p = from_matrix(Qf, "full")
    assert p.theta.shape == (10,)
    np.testing.assert_allclose(p.matrix(), Qf, rtol=1e-12, atol=1e-12)
    # "diag" keeps the diagonal of a full matrix
    np.testing.assert_allclose(from_matrix(Qf, "diag").matrix(), np.diag(np.diag(Qf)), rtol=1e-13)


@pytest.mark.parametrize("kind", ["diag", "full"])
def test_any_theta_gives_spd(kind):
    rng = np.random.default_rng(1)
    p = from_matrix(np.eye(5), kind)
    mat = jax.jit(lambda th: eqx.tree_at(lambda q: q.theta, p, th).matrix())
    for _ in range(50):
        th = 2.0 * rng.standard_normal(p.theta.shape)
        M = np.asarray(mat(jnp.asarray(th)))
        assert np.abs(M - M.T).max() <= 1e-14 * np.abs(M).max()  # symmetric to rounding
        assert np.linalg.eigvalsh(M).min() > 0
        np.linalg.cholesky(M)


@pytest.mark.parametrize("kind", ["diag", "full"])
def test_trainable_mask_freezes_entries(kind):
    n, train = 4, [2, 3]
    mask = block_mask(n, train, kind)
    if kind == "diag":
        np.testing.assert_array_equal(mask, [False, False, True, True])
    else:  # entries (2,2), (3,2), (3,3) of L (row-major lower triangle)
        np.testing.assert_array_equal(mask, [False] * 5 + [True, False, False, True, True])
    rng = np.random.default_rng(2)
    p = from_matrix(_spd(rng, n), kind, trainable=mask)
    W = jnp.asarray(rng.standard_normal((n, n)))
    g = eqx.filter_grad(lambda q: jnp.sum(W * q.matrix()) + jnp.sum(q.matrix() ** 2))(p)
    g = np.asarray(g.theta)
    assert np.all(g[~mask] == 0.0)
    assert np.all(np.abs(g[mask]) > 0)


def test_from_matrix_bad_input():
    with pytest.raises(ValueError, match="kind"):
        from_matrix(np.eye(2), "cholesky")
    with pytest.raises(ValueError, match="Q"):
        from_matrix(np.diag([1.0, -1.0]), "diag")
    with pytest.raises(ValueError, match="Q"):
        from_matrix(np.diag([1.0, 0.0]), "full")  # semidefinite is not enough
    with pytest.raises(ValueError, match="Q"):
        from_matrix(np.array([[1.0, 0.5], [0.0, 1.0]]), "full")  # not symmetric
    with pytest.raises(ValueError, match="trainable"):
        from_matrix(np.eye(3), "full", trainable=[True, False, True])  # needs 6
    with pytest.raises(ValueError, match="trainable"):
        from_matrix(np.eye(3), "diag", trainable=[True, False])


# ---------------------------------------------------------------------------------------
# EM on long linear records
# ---------------------------------------------------------------------------------------
N_LONG = 5000


@pytest.mark.parametrize("case", ["id", "G"])
def test_em_recovers_true_Q_on_long_linear_record(case):
    """Tolerance: each entry of the EM estimate within 4 standard errors ``sd_ij =
    sqrt((Q_ii Q_jj + Q_ij^2) / N)`` of the sample covariance of the *true* noises
    ``w_0..w_{N-2}`` (the oracle) and of the true ``Q``.  (In 12 Monte Carlo seeds the EM-oracle
    differences had std 0.45-0.8 sd and EM-truth 1.0-1.2 sd.)  Alt. 2, which drops the
    smoothed covariance term, is biased by 8-15 sd here — the tolerance separates the two."""
    lin, R = lin_case(case)
    xs, ys, w = simulate_lin(lin, Q_TRUE, R, N_LONG, seed=7)
    model = lin_model(lin, R, 0.2 * np.eye(2), identity_G=(case == "id"))
    res = em(model, ys, max_iter=200, gamma=1e-6)
    assert bool(res.converged) and int(res.num_iters) < 200
    Q = np.asarray(res.Q)
    oracle = w[:-1].T @ w[:-1] / (N_LONG - 1)
    sd = sample_cov_sd(Q_TRUE, N_LONG)
    assert np.all(np.abs(Q - oracle) <= 4 * sd), (Q, oracle)
    assert np.all(np.abs(Q - Q_TRUE) <= 4 * sd), (Q, Q_TRUE)
    assert is_spd(Q)
    # monotone likelihood along the way (EM on a linear Gaussian model)
    ll = np.asarray(res.log_likelihoods)
    n = int(res.num_iters)
    assert np.all(np.isfinite(ll[: n + 1])) and np.all(np.isnan(ll[n + 1 :]))
    assert np.all(np.diff(ll[: n + 1]) >= -1e-9 * np.abs(ll[n]))
    # the reported likelihood is that of the returned Q
    np.testing.assert_allclose(
        ll[n], -negative_log_likelihood(with_Q(model, res.Q), ys), rtol=1e-12
    )
    # power check: Alt. 2 is biased beyond the tolerance on the diagonal
    Qa = np.asarray(alt2(model, ys, max_iter=200, gamma=1e-6).Q)
    assert is_spd(Qa)
    assert np.all(np.abs(np.diag(Qa) - np.diag(Q_TRUE)) > 4 * np.diag(sd))


FREE_ITERS = 25
Q0_FAR = np.array([[20.0, 3.0], [3.0, 10.0]])


@pytest.fixture(scope="module")
def free_run(short_lin):
    """25 EM updates from a start far above the truth, no stopping rule (gamma = 0)."""
    model, ys, _ = short_lin
    model = with_Q(model, Q0_FAR)
    return model, em(model, ys, max_iter=FREE_ITERS, gamma=0.0)


def _ll(model, Q, ys):
    return float(-negative_log_likelihood(with_Q(model, Q), ys))


@pytest.mark.parametrize("scale", [1e-2, 30.0])
def test_em_likelihood_never_decreases(short_lin, scale):
    """From starts far below and far above the truth, 25 updates with no stopping rule: every
    step of the log-likelihood is >= -1e-9 |L| (rounding); running out of iterations is not
    convergence, and the last entry is the likelihood of the returned Q."""
    model, ys, _ = short_lin
    model = with_Q(model, scale * np.array([[1.0, -0.4], [-0.4, 2.0]]))
    res = em(model, ys, max_iter=FREE_ITERS, gamma=0.0)
    ll = np.asarray(res.log_likelihoods)
    assert int(res.num_iters) == FREE_ITERS and not bool(res.converged)
    assert ll.shape == (FREE_ITERS + 1,) and np.all(np.isfinite(ll))
    steps = np.diff(ll)
    assert np.all(steps >= -1e-9 * np.abs(ll[-1])), steps.min()
    assert ll[-1] - ll[0] > 1.0  # and it did climb
    np.testing.assert_allclose(ll[-1], _ll(model, res.Q, ys), rtol=1e-12)
    assert is_spd(res.Q)


def test_em_equals_pykalman(short_lin, free_run):
    """25 EM updates of the transition covariance (from Q0 = [[20, 3], [3, 10]], no stopping)
    equal pykalman's ``em(ys, n_iter=25, em_vars=['transition_covariance'])`` to 1e-9
    relative, and so does the log-likelihood of the result; the single M-step ``q_update``
    equals pykalman's first update.  pykalman's ``initial_state_mean/covariance`` is the prior
    of x_0, as ours."""
    import pykalman

    model, res = free_run
    _, ys, _ = short_lin
    ys = np.asarray(ys)

    def kf(Q0):
        return pykalman.KalmanFilter(
            transition_matrices=np.asarray(model.f.__self__.F),
            observation_matrices=np.asarray(model.h.__self__.H),
            transition_covariance=Q0,
            observation_covariance=np.asarray(model.R),
            initial_state_mean=np.asarray(model.m0),
            initial_state_covariance=np.asarray(model.P0),
            em_vars=["transition_covariance"],
        )

    ref = kf(Q0_FAR).em(ys, n_iter=FREE_ITERS)
    assert np.abs(ref.transition_covariance - Q0_FAR).max() > 1.0  # it moved a lot
    np.testing.assert_allclose(res.Q, ref.transition_covariance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(res.log_likelihoods[-1], ref.loglikelihood(ys), rtol=1e-10)
    np.testing.assert_allclose(res.log_likelihoods[0], kf(Q0_FAR).loglikelihood(ys), rtol=1e-10)
    one = kf(Q0_FAR).em(ys, n_iter=1).transition_covariance
    np.testing.assert_allclose(
        jax.jit(q_update)(model, eks(model, ys), None), one, rtol=1e-9, atol=1e-12
    )


# ---------------------------------------------------------------------------------------
# the stopping rule
# ---------------------------------------------------------------------------------------
def test_large_gamma_stops_at_first_check(short_lin, free_run):
    """gamma huge: the rule fires at the first check, l = m (m = 3 here): Q_m is kept and the
    history holds L_{Q_0} .. L_{Q_m} of the unstopped run."""
    model, free = free_run
    _, ys, _ = short_lin
    m = 3
    res = em(model, ys, max_iter=FREE_ITERS, m=m, gamma=1e12)
    assert bool(res.converged) and int(res.num_iters) == m
    ll = np.asarray(res.log_likelihoods)
    np.testing.assert_allclose(ll[: m + 1], free.log_likelihoods[: m + 1], rtol=1e-12)
    assert np.all(np.isnan(ll[m + 1 :]))
    np.testing.assert_allclose(_ll(model, res.Q, ys), free.log_likelihoods[m], rtol=1e-12)


def test_stopping_rule_with_lag(short_lin, free_run):
    """With lag m = 2 (and m = 1) and a gamma between two consecutive |L_l - L_{l-m}|, EM
    stops at the first l >= m with |L_l - L_{l-m}| <= gamma, computed from the unstopped run;
    it keeps Q_l (identified by its likelihood)."""
    model, free = free_run
    _, ys, _ = short_lin
    L = np.asarray(free.log_likelihoods)
    for m in (2, 1):
        d = np.abs(L[m:] - L[:-m])  # d[j] = |L_{j+m} - L_j|
        assert np.all(np.diff(d[:8]) < 0)
        gamma = float(np.sqrt(d[4] * d[5]))
        expect = m + int(np.argmax(d <= gamma))
        assert expect == m + 5
        res = em(model, ys, max_iter=FREE_ITERS, m=m, gamma=gamma)
        assert bool(res.converged) and int(res.num_iters) == expect
        ll = np.asarray(res.log_likelihoods)
        np.testing.assert_allclose(ll[: expect + 1], L[: expect + 1], rtol=1e-12)
        np.testing.assert_allclose(_ll(model, res.Q, ys), L[expect], rtol=1e-12)


# ---------------------------------------------------------------------------------------
# the M-step by hand, Alt. 2, em_batch
# ---------------------------------------------------------------------------------------
class Tiny(eqx.Module):
    """nx = 3, nv = 2, nu = 1, nonlinear f and a state-dependent noise map."""

    def f(self, x, u):
        return jnp.stack([
            0.9 * x[0] + 0.1 * jnp.sin(x[1]),
            0.8 * x[1] + 0.2 * x[0] * x[2] + u[0],
            0.7 * x[2] + 0.1 * x[0] ** 2,
        ])  # fmt: skip

    def h(self, x, u):
        return jnp.stack([x[0] + 0.1 * x[1] ** 2, x[2]])

    def G(self, x):
        return jnp.array([[1.0, 0.0], [0.0, 1.0 + 0.2 * jnp.sin(x[0])], [0.3 * x[1], 0.5]])


def _tiny_f_np(x, u):
    return np.array([
        0.9 * x[0] + 0.1 * np.sin(x[1]),
        0.8 * x[1] + 0.2 * x[0] * x[2] + u[0],
        0.7 * x[2] + 0.1 * x[0] ** 2,
    ])  # fmt: skip


def _tiny_J_np(x):
    return np.array([
        [0.9, 0.1 * np.cos(x[1]), 0.0],
        [0.2 * x[2], 0.8, 0.2 * x[0]],
        [0.2 * x[0], 0.0, 0.7],
    ])  # fmt: skip


def _tiny_G_np(x):
    return np.array([[1.0, 0.0], [0.0, 1.0 + 0.2 * np.sin(x[0])], [0.3 * x[1], 0.5]])


def test_q_update_equals_numpy_formula():
    """DESIGN §6: M_i = (-J I) P^{xi} (-J I)^T + r r^T with the joint smoothed covariance
    P^{xi} of (x_{i-1}, x_i), Q = 1/(N-1) sum F2^+ M_i F2^+^T (np.linalg.pinv)."""
    rng = np.random.default_rng(4)
    N = 7
    t = Tiny()
    ys = rng.standard_normal((N, 2))
    us = rng.standard_normal((N, 1))
    model = jf.NonlinearGaussianSSM(
        t.f, t.h, np.array([[0.5, 0.1], [0.1, 0.3]]), 0.2 * np.eye(2), np.zeros(3),
        np.eye(3), G=t.G,
    )  # fmt: skip
    sr = eks(model, ys, us)
    xs, Ps, Cs = (
        np.asarray(a) for a in (sr.smoothed_means, sr.smoothed_covs, sr.smoothed_cross_covs)
    )
    ref_em, ref_a2 = np.zeros((2, 2)), np.zeros((2, 2))
    for i in range(1, N):
        J = _tiny_J_np(xs[i - 1])
        A = np.hstack([-J, np.eye(3)])
        C = Cs[i - 1]  # Cov(x_i, x_{i-1} | y)
        Pxi = np.block([[Ps[i - 1], C.T], [C, Ps[i]]])
        r = xs[i] - _tiny_f_np(xs[i - 1], us[i - 1])
        Gp = np.linalg.pinv(_tiny_G_np(xs[i - 1]))
        ref_em += Gp @ (A @ Pxi @ A.T + np.outer(r, r)) @ Gp.T
        ref_a2 += Gp @ np.outer(r, r) @ Gp.T
    ref_em /= N - 1
    ref_a2 /= N - 1
    qu = eqx.filter_jit(q_update)
    np.testing.assert_allclose(qu(model, sr, us), ref_em, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(
        qu(model, sr, us, covariance_term=False), ref_a2, rtol=1e-11, atol=1e-14
    )
    # identity noise map: no pseudo-inverse
    lin, R = lin_case("id")
    m2 = lin_model(lin, R, np.eye(2))
    y2 = rng.standard_normal((N, 2))
    s2 = eks(m2, y2)
    x2, P2, C2 = (
        np.asarray(a) for a in (s2.smoothed_means, s2.smoothed_covs, s2.smoothed_cross_covs)
    )
    F = np.asarray(lin.F)
    ref = sum(
        F @ P2[i - 1] @ F.T - F @ C2[i - 1].T - C2[i - 1] @ F.T + P2[i]
        + np.outer(x2[i] - F @ x2[i - 1], x2[i] - F @ x2[i - 1])
        for i in range(1, N)
    ) / (N - 1)  # fmt: skip
    np.testing.assert_allclose(qu(m2, s2, None), ref, rtol=1e-11)


def test_alt2_runs_and_gives_spd():
    model, ys, us, _ = pendulum_record()
    res = alt2(model, ys, us, max_iter=20, gamma=1e-4)
    assert is_spd(res.Q)
    n = int(res.num_iters)
    assert 1 <= n <= 20
    assert np.all(np.isfinite(np.asarray(res.log_likelihoods)[: n + 1]))
    assert np.abs(np.asarray(res.Q) - np.asarray(model.Q)).max() > 1e-3  # it did update


BATCH_ITERS = 100


def test_em_batch_equals_em_one_by_one(short_lin):
    """vmap over starts: the same Q, history, iterations and convergence flag as separate
    runs (1e-10 relative), with lanes stopping at different iterations."""
    model, ys, _ = short_lin
    Q0s = np.stack([0.05 * np.eye(2), np.array([[2.0, 0.5], [0.5, 1.0]]), 40.0 * np.eye(2)])
    kw = dict(max_iter=BATCH_ITERS, gamma=1e-9)
    batch = em_batch(model, Q0s, ys, **kw)
    assert batch.Q.shape == (3, 2, 2) and batch.log_likelihoods.shape == (3, BATCH_ITERS + 1)
    iters = []
    for b, Q0 in enumerate(Q0s):
        one = em(with_Q(model, Q0), ys, **kw)
        np.testing.assert_allclose(batch.Q[b], one.Q, rtol=1e-10)
        np.testing.assert_allclose(batch.log_likelihoods[b], one.log_likelihoods, rtol=1e-10)
        assert int(batch.num_iters[b]) == int(one.num_iters)
        assert bool(batch.converged[b]) == bool(one.converged)
        iters.append(int(one.num_iters))
    assert all(batch.converged) and len(set(iters)) > 1  # lanes stopped at different iterations


# ---------------------------------------------------------------------------------------
# gradients of the losses
# ---------------------------------------------------------------------------------------
def _fd_check(loss, p, eps=1e-6, rtol=1e-6):
    """Gradient of ``loss`` w.r.t. ``p.theta`` against central differences."""
    vg = jax.jit(jax.value_and_grad(lambda th: loss(eqx.tree_at(lambda q: q.theta, p, th))))
    f = lambda th: float(vg(jnp.asarray(th))[0])  # one compilation serves both
    g = np.asarray(vg(p.theta)[1])
    th = np.asarray(p.theta)
    fd = np.empty_like(th)
    for i in range(th.size):
        e = np.zeros_like(th)
        e[i] = eps
        fd[i] = (f(th + e) - f(th - e)) / (2 * eps)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, fd, rtol=rtol, atol=rtol * np.abs(fd).max())
    assert np.abs(g).max() > 0
    return g


@pytest.mark.parametrize("objective", ["nll", "output"])
def test_loss_gradients_equal_finite_differences_pendulum(objective):
    model, ys, us, xs = pendulum_record()
    mask = np.arange(len(ys)) >= 20
    loss = make_loss(model, ys, us, objective=objective, output=_first_state,
                     target=xs[:, :1], mask=mask)  # fmt: skip
    p = from_matrix(model.Q, "full")
    _fd_check(loss, p)
    # the loss is the public functions' value
    want = (
        negative_log_likelihood(model, ys, us) / len(ys)
        if objective == "nll"
        else output_error(model, ys, us, _first_state, xs[:, :1], mask)
    )
    np.testing.assert_allclose(loss(p), want, rtol=1e-12)


def test_loss_gradients_equal_finite_differences_linear(short_lin):
    model, ys, xs = short_lin
    for objective in ("nll", "output"):
        loss = make_loss(model, ys, objective=objective, output=_first_state, target=xs[:, :1])
        _fd_check(loss, from_matrix(np.array([[0.7, 0.2], [0.2, 0.4]]), "full"))


def _model1_record(N=150, seed=5):
    """A short model-1 record simulated with the estimation model itself (held still by the
    gravity torques, plus a torque sinusoid)."""
    robot = jf.robot.TwoLinkFlexible()
    qa0 = jnp.array([0.3, 0.5])
    model = jf.models.nonlinear(robot, 5e-4, qa0=qa0)
    rng = np.random.default_rng(seed)
    t = np.arange(N) * 5e-4
    us = np.asarray(jf.robot.gravity(robot, qa0))[None, :] + np.outer(
        np.sin(2 * np.pi * 3 * t), [200.0, 80.0]
    )
    f, h, G = eqx.filter_jit(model.f), eqx.filter_jit(model.h), eqx.filter_jit(model.G)
    x = np.asarray(model.m0)
    xs, ys = [], []
    Lq, Lr = np.linalg.cholesky(np.asarray(model.Q)), np.linalg.cholesky(np.asarray(model.R))
    for k in range(N):
        xs.append(x)
        ys.append(np.asarray(h(x, us[k])) + Lr @ rng.standard_normal(4))
        x = np.asarray(f(x, us[k])) + np.asarray(G(x)) @ (Lq @ rng.standard_normal(4))
    return model, jnp.asarray(np.array(ys)), jnp.asarray(us), np.array(xs)


def test_loss_gradients_equal_finite_differences_model1():
    """The EKF on model 1 (nonlinear, state-dependent G): nll and the TCP loss, diagonal
    parameterisation (log torque variances).  Step 1e-3: the loss carries rounding noise of
    ~1e-11 relative through 150 samples of a stiff model, so smaller steps are noise-limited
    (at 1e-3 the differences agree to ~1e-6)."""
    model, ys, us, xs = _model1_record()
    robot = jf.robot.TwoLinkFlexible()
    tcp = jf.models.tcp_from_states(robot, jnp.asarray(xs))
    p = from_matrix(model.Q, "diag")
    _fd_check(make_loss(model, ys, us, objective="nll"), p, eps=1e-3, rtol=1e-5)
    out = make_loss(
        model, ys, us, objective="output", output=jf.models.TCPOutput(robot), target=tcp
    )
    _fd_check(out, p, eps=1e-3, rtol=1e-5)


# ---------------------------------------------------------------------------------------
# optimise_Q
# ---------------------------------------------------------------------------------------
def test_optimiser_iterates_stay_spd(short_lin):
    """Large Adam steps (0.5) in the log-Cholesky space: every iterate the loss sees is SPD
    (recorded with a debug callback inside the scan), and the loss still goes down."""
    model, ys, _ = short_lin
    loss = make_loss(model, ys)
    seen = []

    def spy(p):
        jax.debug.callback(lambda M: seen.append(np.asarray(M)), p.matrix())
        return loss(p)

    p0 = from_matrix(np.array([[3.0, -1.0], [-1.0, 0.5]]), "full")
    best, best_l, hist, best_k, stopped = run_optimiser(spy, p0, optax.adam(0.5), 40, 40, 0.0)
    jax.block_until_ready(hist)
    assert len(seen) == 41  # 40 steps + the start, evaluated once to scale the loss
    assert all(is_spd(M) for M in seen)
    assert is_spd(best.matrix())
    assert float(best_l) < float(hist[0]) and float(best_l) == float(np.min(hist))
    np.testing.assert_allclose(loss(best), best_l, rtol=1e-12)


OPT = dict(kind="full", steps=60, learning_rate=0.1)  # one compilation per objective


def test_optimise_Q_decreases_loss_and_returns_best(short_lin):
    """Both objectives: the loss goes down, the returned Q is SPD and is the best iterate
    (with min_delta = 0), its loss the one reported."""
    model, ys, xs = short_lin
    for objective in ("nll", "output"):
        res = optimise_Q(model, ys, objective=objective, output=_first_state, target=xs[:, :1],
                         min_delta=0.0, **OPT)  # fmt: skip
        h = np.asarray(res.history)
        assert h.shape == (60,) and np.all(np.isfinite(h))
        assert is_spd(res.Q)
        assert float(res.loss) < 0.99 * h[0] and float(res.loss) == h.min()
        assert h[int(res.best_step)] == float(res.loss)
        loss = make_loss(model, ys, objective=objective, output=_first_state, target=xs[:, :1])
        np.testing.assert_allclose(loss(from_matrix(res.Q, "full")), res.loss, rtol=1e-9)


def test_optimise_Q_trainable_mask_freezes_entries(short_lin):
    """Train only L[1, 1] of the log-Cholesky factor: Q[0, 0] and Q[0, 1] stay, Q[1, 1] moves."""
    model, ys, _ = short_lin
    Q0 = np.array([[0.2, 0.05], [0.05, 0.2]])
    mask = block_mask(2, [1], "full")
    np.testing.assert_array_equal(mask, [False, False, True])
    res = optimise_Q(with_Q(model, Q0), ys, trainable=mask, **OPT)
    Q = np.asarray(res.Q)
    np.testing.assert_allclose(Q[0, :], Q0[0, :], rtol=1e-13)
    assert abs(Q[1, 1] - 0.2) > 1e-2
    assert float(res.loss) < float(res.history[0])


def test_early_stopping_on_flat_problem(short_lin):
    """A loss that does not depend on Q (the output error on an empty mask) never improves
    after step 0: the parameters freeze at step patience + 1 (< steps) and Q is the start."""
    model, ys, xs = short_lin
    res = optimise_Q(model, ys, objective="output", output=_first_state, target=xs[:, :1],
                     mask=np.zeros(len(ys), bool), patience=5, **OPT)  # fmt: skip
    assert int(res.stopped_at) == 6 < 60
    assert int(res.best_step) == 0
    np.testing.assert_allclose(res.Q, model.Q, rtol=1e-14)
    # a real problem where no step improves by min_delta = 50 %: stops as well, and the
    # parameters are frozen from then on (constant history)
    slow = optimise_Q(model, ys, patience=5, min_delta=0.5, **OPT)
    assert int(slow.stopped_at) == 6
    h = np.asarray(slow.history)
    assert np.all(h[7:] == h[7]) and not np.all(h[:7] == h[7])
    # the returned Q is still the lowest loss seen (min_delta only gates the patience)
    assert float(slow.loss) == h.min() == h[int(slow.best_step)]
    # with a patience longer than the run, it never stops
    assert int(optimise_Q(model, ys, patience=60, min_delta=0.5, **OPT).stopped_at) == 60


def test_optimise_Q_finds_em_solution(short_lin):
    """The ML Q by gradient descent on the nll (5 restarts of 60 Adam steps) and EM's
    converged Q agree (loose: 3 % of the largest entry); EM's likelihood is not worse."""
    model, ys, _ = short_lin
    res_em = em(model, ys, max_iter=BATCH_ITERS, gamma=1e-9)
    assert bool(res_em.converged)
    Q_em = np.asarray(res_em.Q)
    m = model
    for _ in range(5):
        res = optimise_Q(m, ys, min_delta=0.0, **OPT)
        m = with_Q(m, res.Q)
    Q_opt = np.asarray(res.Q)
    np.testing.assert_allclose(Q_opt, Q_em, atol=0.03 * np.abs(Q_em).max())
    assert _ll(model, Q_em, ys) >= _ll(model, Q_opt, ys) - 1e-6
    assert _ll(model, Q_em, ys) > _ll(model, model.Q, ys) + 1.0


class CountingLin(eqx.Module):
    """``Lin`` that counts how often ``f`` is traced (a Python side effect)."""

    F: jax.Array
    H: jax.Array

    def f(self, x, u):
        TRACES[0] += 1
        return self.F @ x

    def h(self, x, u):
        return self.H @ x


TRACES = [0]


def test_no_recompilation_for_new_values(short_lin):
    """New starting values, gamma, m, patience, min_delta, or a second em_batch call reuse the
    compiled loops (f is not traced again)."""
    model, ys, _ = short_lin
    lin = model.f.__self__
    c = CountingLin(lin.F, lin.H)
    m = jf.NonlinearGaussianSSM(c.f, c.h, np.eye(2), model.R, model.m0, model.P0)
    runs = [
        lambda q, g: em(with_Q(m, q * np.eye(2)), ys, max_iter=4, gamma=g, m=1 + int(g > 0.1)),
        lambda q, g: optimise_Q(with_Q(m, q * np.eye(2)), ys, steps=3, patience=1 + int(g > 0.1),
                                min_delta=g),
        lambda q, g: em_batch(m, q * np.stack([np.eye(2)] * 2), ys, max_iter=4, gamma=g),
    ]  # fmt: skip
    TRACES[0] = 0
    for i, run in enumerate(runs):
        jax.block_until_ready(run(1.0, 0.0))
        before = TRACES[0]
        # The first run traces f; later ones may reuse inner jitted pieces it traced (em's final
        # likelihood is the same jitted EKF the optimiser uses), so only the first must count.
        assert before > 0 or i > 0
        jax.block_until_ready(run(2.0, 0.5))
        assert TRACES[0] == before


# ---------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------
def test_bad_input(short_lin):
    model, ys, xs = short_lin
    bad = eqx.tree_at(lambda m: m.Q, model, jnp.diag(jnp.array([1.0, -0.5])))
    semi = with_Q(model, np.diag([1.0, 0.0]))  # passes the model's semidefinite check
    for m in (bad, semi):
        with pytest.raises(ValueError, match="Q0"):
            optimise_Q(m, ys, steps=2)
        with pytest.raises(ValueError, match="Q0"):
            em(m, ys, max_iter=2)
        with pytest.raises(ValueError, match="Q0"):
            alt2(m, ys, max_iter=2)
    with pytest.raises(ValueError, match=r"Q0s\[1\]"):
        em_batch(model, np.stack([np.eye(2), np.diag([1.0, -1.0])]), ys, max_iter=2)
    with pytest.raises(ValueError, match="ys"):
        optimise_Q(model, ys[:1], steps=2)
    with pytest.raises(ValueError, match="ys"):
        em(model, ys[:2], max_iter=2)
    with pytest.raises(ValueError, match="ys"):
        em_batch(model, np.eye(2)[None], ys[:2], max_iter=2)
    target = np.array(xs[:, :1])
    target[10, 0] = np.nan
    with pytest.raises(ValueError, match="target"):
        optimise_Q(model, ys, objective="output", output=_first_state, target=target, steps=2)
    with pytest.raises(ValueError, match="target"):
        make_loss(model, ys, objective="output", output=_first_state, target=target)
    with pytest.raises(ValueError, match="target"):
        output_error(model, ys, None, _first_state, target)
    with pytest.raises(ValueError, match="target"):
        make_loss(model, ys, objective="output", output=_first_state, target=xs[:-1, :1])
    with pytest.raises(ValueError, match="objective"):
        make_loss(model, ys, objective="mse")
    with pytest.raises(ValueError, match="kind"):
        optimise_Q(model, ys, kind="chol", steps=2)
    with pytest.raises(ValueError, match="steps"):
        optimise_Q(model, ys, steps=0)
    with pytest.raises(ValueError, match="max_iter"):
        em(model, ys, max_iter=0)
    with pytest.raises(ValueError, match="m"):
        em(model, ys, m=0)
    with pytest.raises(ValueError, match="gamma"):
        em(model, ys, gamma=-1.0)


def test_public_names():
    for name in ("estimate_R", "CovarianceParam", "from_matrix", "block_mask",
                 "negative_log_likelihood", "output_error", "with_Q", "optimise_Q",
                 "make_loss", "run_optimiser", "em", "alt2", "em_batch", "q_update"):  # fmt: skip
        assert hasattr(tuning, name), name
