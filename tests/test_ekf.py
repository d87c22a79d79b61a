"""EKF against independent references: a NumPy Kalman filter, the dense joint Gaussian,
pykalman, a hand-derived NumPy EKF, and central finite differences (float64, see conftest)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

import jaxfusion as jf
from jaxfusion.filters import (
    EKFState,
    ekf,
    ekf_init,
    ekf_step,
    measurement_update,
    predict,
)

NX, NY, NU, N = 3, 2, 1, 25


# ---------------------------------------------------------------------------------------
# Reference problems
# ---------------------------------------------------------------------------------------
def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.5 * np.eye(n))


def linear_problem(seed=0, N=N, NX=NX, NY=NY):
    """Random stable linear Gaussian model with inputs, its matrices and simulated data."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((NX, NX))
    F = 0.9 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((NX, NU))
    H = rng.standard_normal((NY, NX))
    D = rng.standard_normal((NY, NU))
    Q = _spd(rng, NX, 0.1)
    R = _spd(rng, NY, 0.2)
    m0 = rng.standard_normal(NX)
    P0 = _spd(rng, NX)
    us = rng.standard_normal((N, NU))
    x = rng.multivariate_normal(m0, P0)
    ys = np.empty((N, NY))
    for k in range(N):
        ys[k] = H @ x + D @ us[k] + rng.multivariate_normal(np.zeros(NY), R)
        x = F @ x + B @ us[k] + rng.multivariate_normal(np.zeros(NX), Q)
    mats = dict(F=F, B=B, H=H, D=D, Q=Q, R=R, m0=m0, P0=P0)
    Fj, Bj, Hj, Dj = map(jnp.asarray, (F, B, H, D))
    model = jf.NonlinearGaussianSSM(
        lambda x, u: Fj @ x + Bj @ u, lambda x, u: Hj @ x + Dj @ u, Q, R, m0, P0
    )
    return model, mats, ys, us


def numpy_kf(mats, ys, us, Qs=None, Rs=None):
    """Textbook Kalman filter (covariance form, explicit inverse) in NumPy."""
    F, B, H, D, m, P = (mats[k] for k in ("F", "B", "H", "D", "m0", "P0"))
    out = {k: [] for k in ("mf", "Pf", "mp", "Pp")}
    ll = 0.0
    for k in range(len(ys)):
        Q = mats["Q"] if Qs is None else Qs[k]
        R = mats["R"] if Rs is None else Rs[k]
        out["mp"].append(m)
        out["Pp"].append(P)
        S = H @ P @ H.T + R
        r = ys[k] - H @ m - D @ us[k]
        ll += multivariate_normal(np.zeros(len(r)), S).logpdf(r)
        K = P @ H.T @ np.linalg.inv(S)
        mf, Pf = m + K @ r, P - K @ S @ K.T
        out["mf"].append(mf)
        out["Pf"].append(Pf)
        m, P = F @ mf + B @ us[k], F @ Pf @ F.T + Q
    return {k: np.array(v) for k, v in out.items()}, ll


def dense_measurement_joint(mats, us, N):
    """Mean and covariance of the stacked (y_0, .., y_{N-1}) by brute force."""
    F, B, H, D, Q, R = (mats[k] for k in ("F", "B", "H", "D", "Q", "R"))
    mu = [mats["m0"]]
    for k in range(N - 1):
        mu.append(F @ mu[-1] + B @ us[k])
    S = np.zeros((N * NX, N * NX))
    S[:NX, :NX] = mats["P0"]
    for k in range(N - 1):
        i, j = slice(k * NX, (k + 1) * NX), slice((k + 1) * NX, (k + 2) * NX)
        S[j, : (k + 1) * NX] = F @ S[i, : (k + 1) * NX]
        S[: (k + 1) * NX, j] = S[j, : (k + 1) * NX].T
        S[j, j] = F @ S[i, i] @ F.T + Q
    Hb = np.kron(np.eye(N), H)
    mean_y = Hb @ np.concatenate(mu) + np.concatenate([D @ u for u in us])
    cov_y = Hb @ S @ Hb.T + np.kron(np.eye(N), R)
    return mean_y, cov_y


def _close(a, b, tol=1e-9):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


# ---------------------------------------------------------------------------------------
# Linear Gaussian model: EKF == Kalman filter == dense Gaussian == pykalman
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("nx, ny", [(NX, NY), (1, 1), (5, 4), (10, 6)])
def test_linear_equals_numpy_kalman_filter(nx, ny):
    # sizes cover both code paths of the small-matrix kernels (unrolled / LAPACK and matmul)
    model, mats, ys, us = linear_problem(NX=nx, NY=ny)
    fr = ekf(model, ys, us)
    ref, ll = numpy_kf(mats, ys, us)
    assert fr.filtered_means.shape == (N, nx)
    assert fr.filtered_covs.shape == (N, nx, nx)
    assert fr.predicted_means.shape == (N, nx)
    assert fr.predicted_covs.shape == (N, nx, nx)
    assert fr.log_likelihood.shape == ()
    _close(fr.filtered_means, ref["mf"])
    _close(fr.filtered_covs, ref["Pf"])
    _close(fr.predicted_means, ref["mp"])
    _close(fr.predicted_covs, ref["Pp"])
    _close(fr.log_likelihood, ll)
    _close(fr.predicted_means[0], mats["m0"], 0)


def test_loglik_equals_dense_joint_gaussian():
    model, mats, ys, us = linear_problem(seed=1)
    mean_y, cov_y = dense_measurement_joint(mats, us, N)
    ref = multivariate_normal(mean_y, cov_y).logpdf(ys.reshape(-1))
    _close(ekf(model, ys, us).log_likelihood, ref)


def test_linear_equals_pykalman():
    import pykalman

    model, mats, ys, us = linear_problem(seed=2)
    kf = pykalman.KalmanFilter(
        transition_matrices=mats["F"],
        observation_matrices=mats["H"],
        transition_covariance=mats["Q"],
        observation_covariance=mats["R"],
        transition_offsets=us @ mats["B"].T,  # row k drives x_k -> x_{k+1}
        observation_offsets=us @ mats["D"].T,
        initial_state_mean=mats["m0"],
        initial_state_covariance=mats["P0"],
    )
    means, covs = kf.filter(ys)
    fr = ekf(model, ys, us)
    _close(fr.filtered_means, means)
    _close(fr.filtered_covs, covs)
    _close(fr.log_likelihood, kf.loglikelihood(ys))


def test_time_varying_q_scale_and_Rs():
    model, mats, ys, us = linear_problem(seed=3)
    rng = np.random.default_rng(3)
    q_scale = rng.uniform(0.2, 3.0, N)
    Rs = np.stack([_spd(rng, NY, 0.3) for _ in range(N)])
    fr = ekf(model, ys, us, q_scale=q_scale, Rs=Rs)
    ref, ll = numpy_kf(mats, ys, us, Qs=q_scale[:, None, None] * mats["Q"], Rs=Rs)
    _close(fr.filtered_means, ref["mf"])
    _close(fr.filtered_covs, ref["Pf"])
    _close(fr.log_likelihood, ll)
    # and it is not a no-op
    assert abs(float(fr.log_likelihood) - float(ekf(model, ys, us).log_likelihood)) > 1e-3


def test_single_sample_and_no_inputs():
    model, mats, ys, _ = linear_problem(seed=4)
    Fj, Hj = jnp.asarray(mats["F"]), jnp.asarray(mats["H"])
    m2 = jf.NonlinearGaussianSSM(
        lambda x, u: Fj @ x, lambda x, u: Hj @ x, mats["Q"], mats["R"], mats["m0"], mats["P0"]
    )
    zeros = np.zeros((N, NU))
    fr = ekf(m2, ys)
    ref, ll = numpy_kf({**mats, "B": np.zeros((NX, NU)), "D": np.zeros((NY, NU))}, ys, zeros)
    _close(fr.filtered_means, ref["mf"])
    _close(fr.log_likelihood, ll)
    fr1 = ekf(m2, ys[:1])
    _close(fr1.filtered_means, ref["mf"][:1])
    assert fr1.filtered_covs.shape == (1, NX, NX)


# ---------------------------------------------------------------------------------------
# Missing data
# ---------------------------------------------------------------------------------------
def test_missing_component_equals_reduced_model():
    model, mats, ys, us = linear_problem(seed=5)
    k_miss = 7
    ys_nan = ys.copy()
    ys_nan[k_miss, 1] = np.nan
    fr = ekf(model, ys_nan, us)

    # Reference: the same filter, but at sample k_miss a model that only measures y[0].
    Hj, Dj = jnp.asarray(mats["H"][:1]), jnp.asarray(mats["D"][:1])
    reduced = jf.NonlinearGaussianSSM(
        model.f,
        lambda x, u: Hj @ x + Dj @ u,
        mats["Q"],
        mats["R"][:1, :1],
        mats["m0"],
        mats["P0"],
    )
    state = ekf_init(model)
    for k in range(N):
        if k == k_miss:
            state, mf, Pf = ekf_step(reduced, state, ys[k, :1], us[k])
        else:
            state, mf, Pf = ekf_step(model, state, ys[k], us[k])
        _close(fr.filtered_means[k], mf, 1e-11)
        _close(fr.filtered_covs[k], Pf, 1e-11)
    _close(fr.log_likelihood, state.log_likelihood, 1e-11)
    # the NaN changed the result (the test can fail)
    assert not np.allclose(fr.filtered_means[k_miss], ekf(model, ys, us).filtered_means[k_miss])


def test_fully_missing_row_is_pure_prediction():
    model, mats, ys, us = linear_problem(seed=6)
    k_miss = 10
    ys_nan = ys.copy()
    ys_nan[k_miss] = np.nan
    fr = ekf(model, ys_nan, us)
    _close(fr.filtered_means[k_miss], fr.predicted_means[k_miss], 0)
    _close(fr.filtered_covs[k_miss], fr.predicted_covs[k_miss], 0)
    F, B, Q = mats["F"], mats["B"], mats["Q"]
    _close(fr.predicted_means[k_miss + 1], F @ fr.filtered_means[k_miss] + B @ us[k_miss])
    _close(fr.predicted_covs[k_miss + 1], F @ fr.filtered_covs[k_miss] @ F.T + Q)
    # pykalman treats a masked row as missing too
    import pykalman

    kf = pykalman.KalmanFilter(
        transition_matrices=F,
        observation_matrices=mats["H"],
        transition_covariance=Q,
        observation_covariance=mats["R"],
        transition_offsets=us @ B.T,
        observation_offsets=us @ mats["D"].T,
        initial_state_mean=mats["m0"],
        initial_state_covariance=mats["P0"],
    )
    means, covs = kf.filter(np.ma.masked_invalid(ys_nan))
    _close(fr.filtered_means, means)
    _close(fr.filtered_covs, covs)


def test_missing_loglik_equals_dense_marginal():
    model, mats, ys, us = linear_problem(seed=7)
    rng = np.random.default_rng(7)
    ys_nan = ys.copy()
    ys_nan[rng.random(ys.shape) < 0.3] = np.nan
    ys_nan[3] = np.nan
    obs = ~np.isnan(ys_nan.reshape(-1))
    mean_y, cov_y = dense_measurement_joint(mats, us, N)
    ref = multivariate_normal(mean_y[obs], cov_y[np.ix_(obs, obs)]).logpdf(ys_nan.reshape(-1)[obs])
    fr = ekf(model, ys_nan, us)
    assert np.all(np.isfinite(np.asarray(fr.filtered_covs)))
    _close(fr.log_likelihood, ref)


# ---------------------------------------------------------------------------------------
# Noise map G
# ---------------------------------------------------------------------------------------
def test_constant_noise_map_equals_kf_with_GQGt():
    model, mats, ys, us = linear_problem(seed=8)
    rng = np.random.default_rng(8)
    Gm = rng.standard_normal((NX, 2))
    Qv = _spd(rng, 2, 0.2)
    Gj = jnp.asarray(Gm)
    mg = jf.NonlinearGaussianSSM(
        model.f, model.h, Qv, mats["R"], mats["m0"], mats["P0"], G=lambda x: Gj
    )
    fr = ekf(mg, ys, us)
    ref, ll = numpy_kf({**mats, "Q": Gm @ Qv @ Gm.T}, ys, us)
    _close(fr.filtered_means, ref["mf"])
    _close(fr.predicted_covs, ref["Pp"])
    _close(fr.log_likelihood, ll)


DT, GRAV = 0.05, 9.81


def pendulum_problem(seed=0, N=40, state_dependent_G=True):
    """Pendulum x = (theta, omega), torque input, measured sin(theta) and omega;
    process noise enters through G(x) = [[0], [dt (1 + 0.5 cos theta)]]."""
    rng = np.random.default_rng(seed)

    def f(x, u):
        return jnp.array([x[0] + DT * x[1], x[1] - DT * GRAV * jnp.sin(x[0]) + DT * u[0]])

    def h(x, u):
        return jnp.array([jnp.sin(x[0]), x[1]])

    def G(x):
        c = 1.0 + 0.5 * jnp.cos(x[0]) if state_dependent_G else 1.0
        return jnp.array([[0.0], [DT * c]])

    Q = np.array([[4.0]])
    R = np.array([[0.01, 0.002], [0.002, 0.04]])
    m0, P0 = np.array([0.8, 0.0]), np.diag([0.05, 0.1])
    us = 0.5 * np.sin(0.3 * np.arange(N))[:, None]
    x = np.array([0.9, 0.1])
    ys = np.empty((N, 2))
    for k in range(N):
        ys[k] = np.asarray(h(x, us[k])) + rng.multivariate_normal(np.zeros(2), R)
        x = np.asarray(f(x, us[k])) + np.asarray(G(x))[:, 0] * rng.normal() * 2.0
    return jf.NonlinearGaussianSSM(f, h, Q, R, m0, P0, G=G), ys, us


def numpy_pendulum_ekf(model, ys, us):
    """Hand-derived EKF for the pendulum (analytic Jacobians, G at the filtered mean)."""
    Q, R = np.asarray(model.Q), np.asarray(model.R)
    m, P = np.asarray(model.m0), np.asarray(model.P0)
    mf_all, Pf_all, ll = [], [], 0.0
    for y, u in zip(ys, us, strict=True):
        H = np.array([[np.cos(m[0]), 0.0], [0.0, 1.0]])
        S = H @ P @ H.T + R
        r = y - np.array([np.sin(m[0]), m[1]])
        ll += multivariate_normal(np.zeros(2), S).logpdf(r)
        K = P @ H.T @ np.linalg.inv(S)
        mf, Pf = m + K @ r, (np.eye(2) - K @ H) @ P
        mf_all.append(mf)
        Pf_all.append(Pf)
        Fk = np.array([[1.0, DT], [-DT * GRAV * np.cos(mf[0]), 1.0]])
        Gk = np.array([[0.0], [DT * (1 + 0.5 * np.cos(mf[0]))]])
        m = np.array([mf[0] + DT * mf[1], mf[1] - DT * GRAV * np.sin(mf[0]) + DT * u[0]])
        P = Fk @ Pf @ Fk.T + Gk @ Q @ Gk.T
    return np.array(mf_all), np.array(Pf_all), ll


def test_nonlinear_state_dependent_G_equals_hand_derived_ekf():
    model, ys, us = pendulum_problem()
    fr = ekf(model, ys, us)
    mf, Pf, ll = numpy_pendulum_ekf(model, ys, us)
    _close(fr.filtered_means, mf)
    _close(fr.filtered_covs, Pf)
    _close(fr.log_likelihood, ll)


# ---------------------------------------------------------------------------------------
# Gradients against central finite differences
# ---------------------------------------------------------------------------------------
def _sym_dirs(n):
    dirs = []
    for i in range(n):
        for j in range(i, n):
            E = np.zeros((n, n))
            E[i, j] = E[j, i] = 1.0
            dirs.append(E)
    return dirs


def _check_grad_fd(model, ys, us, names, eps=1e-6, tol=1e-6, **kw):
    """jax.grad of the log-likelihood w.r.t. the named covariances vs central differences
    along every symmetric direction (one compiled gradient for all of them); ``kw`` go to
    :func:`ekf` (``square_root=True``, say)."""

    def ll(mats):
        m = eqx.tree_at(lambda m: [getattr(m, n) for n in names], model, list(mats))
        return ekf(m, ys, us, **kw).log_likelihood

    M0 = [jnp.asarray(getattr(model, n)) for n in names]
    grads = jax.grad(ll)(M0)
    for i, name in enumerate(names):
        for E in _sym_dirs(M0[i].shape[0]):
            plus = [M + eps * E if j == i else M for j, M in enumerate(M0)]
            minus = [M - eps * E if j == i else M for j, M in enumerate(M0)]
            fd = (float(ll(plus)) - float(ll(minus))) / (2 * eps)
            ad = float(np.sum(np.asarray(grads[i]) * E))
            assert abs(ad - fd) <= tol * max(1.0, abs(fd)), (name, ad, fd)


def test_grad_loglik_linear_matches_finite_differences():
    model, _, ys, us = linear_problem(seed=9)
    _check_grad_fd(model, ys, us, ["Q", "R"])


def test_grad_loglik_pendulum_matches_finite_differences():
    model, ys, us = pendulum_problem(seed=1)
    ys = ys.copy()
    ys[5, 0] = np.nan  # gradients flow through the missing-data path too
    _check_grad_fd(model, ys, us, ["Q", "R", "P0"])


# ---------------------------------------------------------------------------------------
# Online use, precision, building blocks
# ---------------------------------------------------------------------------------------
def test_online_step_loop_reproduces_scan():
    model, ys, us = pendulum_problem(seed=2)
    ys = ys.copy()
    ys[4, 1] = np.nan
    fr = ekf(model, ys, us)
    state = ekf_init(model)
    assert isinstance(state, EKFState)
    for k in range(len(ys)):
        _close(state.mean, fr.predicted_means[k], 1e-12)
        _close(state.cov, fr.predicted_covs[k], 1e-12)
        state, mf, Pf = ekf_step(model, state, ys[k], us[k])
        _close(mf, fr.filtered_means[k], 1e-12)
        _close(Pf, fr.filtered_covs[k], 1e-12)
    _close(state.log_likelihood, fr.log_likelihood, 1e-12)
    assert int(state.step) == len(ys)


def test_online_step_with_q_scale_and_R():
    model, mats, ys, us = linear_problem(seed=10)
    rng = np.random.default_rng(10)
    q_scale = rng.uniform(0.5, 2.0, N)
    Rs = np.stack([_spd(rng, NY, 0.3) for _ in range(N)])
    fr = ekf(model, ys, us, q_scale=q_scale, Rs=Rs)
    state = ekf_init(model)
    for k in range(N):
        state, mf, _ = ekf_step(model, state, ys[k], us[k], q_scale=q_scale[k], R=Rs[k])
        _close(mf, fr.filtered_means[k], 1e-12)
    _close(state.log_likelihood, fr.log_likelihood, 1e-12)


def test_float32_close_to_float64():
    model, ys, us = pendulum_problem(seed=3, N=200)
    fr64 = ekf(model, ys, us)
    m32 = model.astype(jnp.float32)
    fr32 = ekf(m32, ys.astype(np.float32), us.astype(np.float32))
    for a in fr32:
        assert a.dtype == jnp.float32
    np.testing.assert_allclose(fr32.filtered_means, fr64.filtered_means, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(fr32.filtered_covs, fr64.filtered_covs, rtol=1e-2, atol=1e-5)
    np.testing.assert_allclose(fr32.log_likelihood, fr64.log_likelihood, rtol=1e-4)
    # the online step keeps float32 too
    state, mf, _ = ekf_step(m32, ekf_init(m32), ys[0], us[0])
    assert mf.dtype == jnp.float32 and state.cov.dtype == jnp.float32


def test_measurement_update_and_predict_contract():
    rng = np.random.default_rng(11)
    nx, ny = 3, 2
    Hm = rng.standard_normal((ny, nx))
    h = lambda x, u: jnp.asarray(Hm) @ x + u
    m, P, R = rng.standard_normal(nx), _spd(rng, nx), _spd(rng, ny, 0.1)
    y, u = rng.standard_normal(ny), rng.standard_normal(ny)
    update = jax.jit(measurement_update, static_argnums=3)  # h is a static callable
    mp, Pp, ll = update(m, P, y, h, u, R)
    S = Hm @ P @ Hm.T + R
    K = P @ Hm.T @ np.linalg.inv(S)
    _close(mp, m + K @ (y - Hm @ m - u))
    _close(Pp, P - K @ S @ K.T)
    _close(ll, multivariate_normal(Hm @ m + u, S).logpdf(y))
    assert ll.shape == ()
    # every component missing: the prior comes back, zero log-likelihood
    mp, Pp, ll = update(m, P, np.full(ny, np.nan), h, u, R)
    _close(mp, m, 0)
    _close(Pp, P, 1e-15)
    _close(ll, 0.0, 0)
    # under vmap over particles (the particle filter's EKF proposal)
    ms = rng.standard_normal((5, nx))
    out = jax.vmap(measurement_update, in_axes=(0, None, None, None, None, None))(ms, P, y, h, u, R)
    assert out[0].shape == (5, nx) and out[1].shape == (5, nx, nx) and out[2].shape == (5,)
    _close(out[0][2], update(ms[2], P, y, h, u, R)[0])
    # predict returns the Jacobian at the mean
    f = lambda x, u: jnp.array([x[0] * x[1], jnp.sin(x[2]), x[0]])
    Qx = _spd(rng, nx, 0.1)
    m1, P1, F = jax.jit(predict, static_argnums=(2, 3))(m, P, f, None, Qx)
    Fref = np.array([[m[1], m[0], 0], [0, 0, np.cos(m[2])], [1, 0, 0]])
    _close(F, Fref)
    _close(m1, f(m, None))
    _close(P1, Fref @ P @ Fref.T + Qx)


def test_returned_covariances_are_exactly_symmetric():
    # Inside the recursion the EKF leaves P_{k|k} as the update computes it (the prediction
    # symmetrises F P F^T + Qx); the covariances it returns are symmetrised, single and batched.
    model, _, ys, us = linear_problem(seed=12, N=30, NX=6, NY=3)
    runs = jnp.stack([ys, ys + 0.1, ys - 0.2])
    single = ekf(model, ys, us)
    batched = jax.vmap(lambda y: ekf(model, y, us))(runs)
    for fr in (single, batched):
        for P in (fr.filtered_covs, fr.predicted_covs):
            P = np.asarray(P)
            np.testing.assert_array_equal(P, np.swapaxes(P, -1, -2))
    _close(batched.filtered_covs[0], single.filtered_covs, 1e-12)
    # ... and the update left unsymmetrised differs from the symmetrised one by rounding only
    # (but does differ: the test above would see a missing symmetrisation)
    rng = np.random.default_rng(3)
    asym = 0.0
    for _ in range(5):
        m, P, R = rng.standard_normal(6), _spd(rng, 6), _spd(rng, 3, 0.1)
        Hm = jnp.asarray(rng.standard_normal((3, 6)))
        args = (jnp.asarray(m), jnp.asarray(P), jnp.asarray(rng.standard_normal(3)))
        h = lambda x, u, Hm=Hm: Hm @ x
        _, Praw, _ = measurement_update(*args, h, jnp.zeros(0), jnp.asarray(R), symmetrise=False)
        _, Psym, _ = measurement_update(*args, h, jnp.zeros(0), jnp.asarray(R))
        np.testing.assert_array_equal(Psym, 0.5 * (Praw + Praw.T))
        asym = max(asym, float(np.abs(Praw - Praw.T).max()))
    assert 0 < asym < 1e-12


def test_float32_update_of_an_ill_conditioned_prior_keeps_the_small_posterior_accurate():
    # Encoder-like sensors: the posterior variance along the measured directions is orders of
    # magnitude below the prior's.  The factored Joseph form keeps it accurate in float32 (its
    # errors are attenuated by I - KH on both sides); expanded forms such as P - K H P
    # (+ correction) cancel catastrophically there (measured: relative errors ~1, negative
    # eigenvalues), so this pins the form of the update.
    rng = np.random.default_rng(0)
    nx, ny = 8, 4
    worst_err, worst_eig = 0.0, np.inf
    for _ in range(40):
        Hm = np.zeros((ny, nx))
        Hm[0, 2] = Hm[1, 3] = 1.0
        Hm[2:] = rng.standard_normal((2, nx))
        A = rng.standard_normal((nx, nx))
        P = A @ A.T * 10 ** rng.uniform(-1, 2) + np.eye(nx)
        R = np.diag([10 ** rng.uniform(-5, -3)] * 2 + [10 ** rng.uniform(-3, -1)] * 2)
        m = rng.standard_normal(nx)
        y = Hm @ m + 0.01 * rng.standard_normal(ny)
        h = lambda x, u, Hm=Hm: jnp.asarray(Hm, x.dtype) @ x
        K = np.linalg.solve(Hm @ P @ Hm.T + R, Hm @ P).T  # float64 reference, Joseph form
        Aj = np.eye(nx) - K @ Hm
        Pref = Aj @ P @ Aj.T + K @ R @ K.T
        f32 = lambda a: jnp.asarray(a, jnp.float32)
        _, P32, _ = measurement_update(f32(m), f32(P), f32(y), h, f32(np.zeros(0)), f32(R))
        d = np.sqrt(np.diag(Pref))
        C = np.asarray(P32, np.float64) / np.outer(d, d)  # scaled to unit diagonal
        worst_err = max(worst_err, np.abs(C - Pref / np.outer(d, d)).max())
        worst_eig = min(worst_eig, np.linalg.eigvalsh(C).min())
    assert worst_err < 1e-3, worst_err  # Joseph: ~1e-5; expanded forms: ~1
    assert worst_eig > 0, worst_eig


def test_unrolled_solves_by_columns_and_by_rows_equal_a_dense_solve():
    from jaxfusion.filters._core import _solve_by_columns, _solve_by_rows, _solve_unrolled

    rng = np.random.default_rng(4)
    for n, k in ((1, 3), (4, 8), (8, 8)):
        S, B, r = _spd(rng, n), rng.standard_normal((n, k)), rng.standard_normal(n)
        L = np.linalg.cholesky(S)
        ref = (np.linalg.solve(S, B), np.sum(np.linalg.solve(L, r) ** 2),
               np.sum(np.log(np.diag(L))))  # fmt: skip
        for solve in (_solve_by_columns, _solve_by_rows, jax.jit(_solve_unrolled)):
            got = solve(jnp.asarray(S), jnp.asarray(B), jnp.asarray(r))
            for g, want in zip(got, ref, strict=True):
                _close(g, want)
        batched = jax.vmap(_solve_unrolled, (None, 0, None))(S, jnp.stack([B, 2 * B]), r)
        _close(batched[0][1], 2 * ref[0])


def test_structure_aware_value_and_jacobian_is_used():
    model, ys, us = pendulum_problem(seed=4)
    calls = {"n": 0}

    class Pendulum(eqx.Module):
        def __call__(self, x, u):
            return model.f(x, u)

        def value_and_jacobian(self, x, u):
            calls["n"] += 1
            F = jnp.array([[1.0, DT], [-DT * GRAV * jnp.cos(x[0]), 1.0]])
            return self(x, u), F

    fast = jf.NonlinearGaussianSSM(
        Pendulum(), model.h, model.Q, model.R, model.m0, model.P0, G=model.G
    )
    fr_fast, fr = ekf(fast, ys, us), ekf(model, ys, us)
    assert calls["n"] >= 1
    for a, b in zip(fr_fast, fr, strict=True):
        _close(a, b, 1e-12)


# ---------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------
def test_bad_inputs_raise_value_error_naming_argument():
    model, mats, ys, us = linear_problem(seed=12)
    with pytest.raises(ValueError, match="ys"):
        ekf(model, ys[:, :1], us)
    with pytest.raises(ValueError, match="ys"):
        ekf(model, ys[0], us)
    with pytest.raises(ValueError, match="ys"):
        ekf(model, ys[:0], us[:0])
    with pytest.raises(ValueError, match="us"):
        ekf(model, ys, us[:-1])
    bad_us = us.copy()
    bad_us[3, 0] = np.nan
    with pytest.raises(ValueError, match="us"):
        ekf(model, ys, bad_us)
    with pytest.raises(ValueError, match="q_scale"):
        ekf(model, ys, us, q_scale=-np.ones(N))
    with pytest.raises(ValueError, match="q_scale"):
        ekf(model, ys, us, q_scale=np.ones(N - 1))
    with pytest.raises(ValueError, match="Rs"):
        ekf(model, ys, us, Rs=np.ones((N, NY, NY)) * np.eye(NY) * -1.0)
    with pytest.raises(ValueError, match="Rs"):
        ekf(model, ys, us, Rs=np.ones((N, NY + 1, NY + 1)))
    Qbad = mats["Q"].copy()
    Qbad[0, 1] += 0.1
    with pytest.raises(ValueError, match="Q"):
        ekf(eqx.tree_at(lambda m: m.Q, model, jnp.asarray(Qbad)), ys, us)
    with pytest.raises(ValueError, match="R"):
        ekf(eqx.tree_at(lambda m: m.R, model, -jnp.eye(NY)), ys, us)
    with pytest.raises(ValueError, match="P0"):
        P0bad = jnp.diag(jnp.array([1.0, 0.0, 1.0]))
        ekf(eqx.tree_at(lambda m: m.P0, model, P0bad), ys, us)
    with pytest.raises(ValueError, match="P0"):
        ekf_init(eqx.tree_at(lambda m: m.P0, model, -jnp.eye(NX)))
    # h returning the wrong size is caught at trace time
    wrong_h = jf.NonlinearGaussianSSM(
        model.f, lambda x, u: x, mats["Q"], mats["R"], mats["m0"], mats["P0"]
    )
    with pytest.raises(ValueError, match="h must return"):
        ekf(wrong_h, ys, us)
    with pytest.raises(ValueError, match="y must"):
        ekf_step(model, ekf_init(model), ys[0, :1], us[0])
