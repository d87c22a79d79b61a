"""Extended RTS smoother against the dense Gaussian conditional, pykalman and a hand-derived
NumPy extended RTS smoother (float64, see conftest)."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.filters import ekf, eks

NX, NY, NU, N = 3, 2, 1, 20
DT, GRAV = 0.05, 9.81


def _spd(rng, n, scale=1.0):
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.5 * np.eye(n))


def linear_problem(seed=0, N=N, G=None, NX=NX, NY=NY):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((NX, NX))
    F = 0.9 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((NX, NU))
    H = rng.standard_normal((NY, NX))
    D = rng.standard_normal((NY, NU))
    nv = NX if G is None else G.shape[1]
    Q = _spd(rng, nv, 0.1)
    R = _spd(rng, NY, 0.2)
    m0, P0 = rng.standard_normal(NX), _spd(rng, NX)
    us = rng.standard_normal((N, NU))
    ys = rng.standard_normal((N, NY))  # any data will do for conditioning checks
    Fj, Bj, Hj, Dj = map(jnp.asarray, (F, B, H, D))
    Gj = None if G is None else jnp.asarray(G)
    Gfun = None if G is None else (lambda x: Gj)
    model = jf.NonlinearGaussianSSM(
        lambda x, u: Fj @ x + Bj @ u, lambda x, u: Hj @ x + Dj @ u, Q, R, m0, P0, G=Gfun
    )
    Qx = Q if G is None else G @ Q @ G.T
    mats = dict(F=F, B=B, H=H, D=D, Q=Qx, R=R, m0=m0, P0=P0)
    return model, mats, ys, us


def _sizes(mats):
    return mats["H"].shape[1], mats["H"].shape[0]


def dense_conditional(mats, ys, us, Qs=None, Rs=None):
    """E[X | observed y] and Cov[X | observed y] of the stacked state X = (x_0..x_{N-1})."""
    F, B, H, D = (mats[k] for k in ("F", "B", "H", "D"))
    N = len(ys)
    NX, NY = _sizes(mats)
    Qs = [mats["Q"]] * N if Qs is None else Qs
    Rs = [mats["R"]] * N if Rs is None else Rs
    mu = [mats["m0"]]
    for k in range(N - 1):
        mu.append(F @ mu[-1] + B @ us[k])
    mu = np.concatenate(mu)
    S = np.zeros((N * NX, N * NX))
    S[:NX, :NX] = mats["P0"]
    for k in range(N - 1):
        i, j = slice(k * NX, (k + 1) * NX), slice((k + 1) * NX, (k + 2) * NX)
        S[j, : (k + 1) * NX] = F @ S[i, : (k + 1) * NX]
        S[: (k + 1) * NX, j] = S[j, : (k + 1) * NX].T
        S[j, j] = F @ S[i, i] @ F.T + Qs[k]
    Hb = np.kron(np.eye(N), H)
    Rb = np.zeros((N * NY, N * NY))
    for k in range(N):
        Rb[k * NY : (k + 1) * NY, k * NY : (k + 1) * NY] = Rs[k]
    mean_y = Hb @ mu + np.concatenate([D @ u for u in us])
    obs = ~np.isnan(ys.reshape(-1))
    Syy = (Hb @ S @ Hb.T + Rb)[np.ix_(obs, obs)]
    Sxy = (S @ Hb.T)[:, obs]
    G = np.linalg.solve(Syy, Sxy.T).T
    mean = mu + G @ (ys.reshape(-1)[obs] - mean_y[obs])
    cov = S - G @ Sxy.T
    return mean.reshape(N, NX), cov


def _blocks(cov, N, NX):
    diag = np.stack([cov[k * NX : (k + 1) * NX, k * NX : (k + 1) * NX] for k in range(N)])
    cross = np.stack(
        [cov[(k + 1) * NX : (k + 2) * NX, k * NX : (k + 1) * NX] for k in range(N - 1)]
    )
    return diag, cross


def _close(a, b, tol=1e-9):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


def _check_against_dense(sr, mats, ys, us, **kw):
    mean, cov = dense_conditional(mats, ys, us, **kw)
    diag, cross = _blocks(cov, len(ys), _sizes(mats)[0])
    _close(sr.smoothed_means, mean)
    _close(sr.smoothed_covs, diag)
    _close(sr.smoothed_cross_covs, cross)


@pytest.mark.parametrize("nx, ny", [(NX, NY), (7, 3)])
def test_linear_eks_equals_dense_conditional(nx, ny):
    model, mats, ys, us = linear_problem(NX=nx, NY=ny)
    sr = eks(model, ys, us)
    assert sr.smoothed_means.shape == (N, nx)
    assert sr.smoothed_covs.shape == (N, nx, nx)
    assert sr.smoothed_cross_covs.shape == (N - 1, nx, nx)
    assert sr.log_likelihood.shape == ()
    _check_against_dense(sr, mats, ys, us)
    # the last smoothed marginal is the last filtered one
    _close(sr.smoothed_means[-1], sr.filter.filtered_means[-1], 0)


def test_forward_filter_is_stored():
    model, _, ys, us = linear_problem(seed=1)
    sr, fr = eks(model, ys, us), ekf(model, ys, us)
    for a, b in zip(sr.filter, fr, strict=True):
        _close(a, b, 1e-13)
    _close(sr.log_likelihood, fr.log_likelihood, 1e-13)


def test_noise_map_missing_data_and_time_varying_covariances():
    rng = np.random.default_rng(2)
    G = rng.standard_normal((NX, 2))
    model, mats, ys, us = linear_problem(seed=2, G=G)
    ys = ys.copy()
    ys[3, 0] = np.nan
    ys[8] = np.nan
    ys[-1, 1] = np.nan
    q_scale = rng.uniform(0.3, 3.0, N)
    Rs = np.stack([_spd(rng, NY, 0.3) for _ in range(N)])
    sr = eks(model, ys, us, q_scale=q_scale, Rs=Rs)
    _check_against_dense(sr, mats, ys, us, Qs=[q * mats["Q"] for q in q_scale], Rs=list(Rs))


def test_linear_eks_equals_pykalman():
    import pykalman
    from pykalman.standard import _smooth, _smooth_pair

    model, mats, ys, us = linear_problem(seed=3)
    kf = pykalman.KalmanFilter(
        transition_matrices=mats["F"],
        observation_matrices=mats["H"],
        transition_covariance=mats["Q"],
        observation_covariance=mats["R"],
        transition_offsets=us @ mats["B"].T,
        observation_offsets=us @ mats["D"].T,
        initial_state_mean=mats["m0"],
        initial_state_covariance=mats["P0"],
    )
    means, covs = kf.smooth(ys)
    sr = eks(model, ys, us)
    _close(sr.smoothed_means, means)
    _close(sr.smoothed_covs, covs)
    fr = sr.filter
    _, Ps, gains = _smooth(
        mats["F"],
        np.asarray(fr.filtered_means),
        np.asarray(fr.filtered_covs),
        np.asarray(fr.predicted_means),
        np.asarray(fr.predicted_covs),
    )
    _close(sr.smoothed_cross_covs, _smooth_pair(Ps, gains)[1:])


def test_nonlinear_eks_equals_hand_derived_numpy_smoother():
    def f(x, u):
        return jnp.array([x[0] + DT * x[1], x[1] - DT * GRAV * jnp.sin(x[0]) + DT * u[0]])

    def h(x, u):
        return jnp.array([jnp.sin(x[0]), x[1]])

    def G(x):
        return jnp.array([[0.0], [DT * (1.0 + 0.5 * jnp.cos(x[0]))]])

    rng = np.random.default_rng(4)
    n = 30
    us = 0.5 * np.sin(0.3 * np.arange(n))[:, None]
    t = np.arange(n) * DT
    ys = np.stack([np.sin(0.8 * np.cos(2 * t)), -1.6 * np.sin(2 * t)], 1)
    ys += 0.05 * rng.standard_normal(ys.shape)
    Q, R = np.array([[4.0]]), np.diag([0.01, 0.04])
    m0, P0 = np.array([0.8, 0.0]), np.diag([0.05, 0.1])
    model = jf.NonlinearGaussianSSM(f, h, Q, R, m0, P0, G=G)
    sr = eks(model, ys, us)

    # NumPy reference: EKF with analytic Jacobians, then the textbook RTS recursion.
    m, P = m0, P0
    mf, Pf, mp, Pp, Fs = [], [], [], [], []
    for y, u in zip(ys, us, strict=True):
        Hk = np.array([[np.cos(m[0]), 0.0], [0.0, 1.0]])
        S = Hk @ P @ Hk.T + R
        K = P @ Hk.T @ np.linalg.inv(S)
        m_f = m + K @ (y - np.array([np.sin(m[0]), m[1]]))
        P_f = P - K @ S @ K.T
        Fk = np.array([[1.0, DT], [-DT * GRAV * np.cos(m_f[0]), 1.0]])
        Gk = np.array([[0.0], [DT * (1 + 0.5 * np.cos(m_f[0]))]])
        mf.append(m_f)
        Pf.append(P_f)
        Fs.append(Fk)
        m = np.array([m_f[0] + DT * m_f[1], m_f[1] - DT * GRAV * np.sin(m_f[0]) + DT * u[0]])
        P = Fk @ P_f @ Fk.T + Gk @ Q @ Gk.T
        mp.append(m)
        Pp.append(P)
    ms, Ps, Cs = [mf[-1]], [Pf[-1]], []
    for k in range(n - 2, -1, -1):
        J = Pf[k] @ Fs[k].T @ np.linalg.inv(Pp[k])
        Cs.append(Ps[0] @ J.T)
        ms.insert(0, mf[k] + J @ (ms[0] - mp[k]))
        Ps.insert(0, Pf[k] + J @ (Ps[0] - Pp[k]) @ J.T)
    _close(sr.smoothed_means, np.array(ms))
    _close(sr.smoothed_covs, np.array(Ps))
    _close(sr.smoothed_cross_covs, np.array(Cs[::-1]))


def test_float32_eks_close_to_float64():
    model, mats, ys, us = linear_problem(seed=5, N=100)
    sr64 = eks(model, ys, us)
    sr32 = eks(model.astype(jnp.float32), ys.astype(np.float32), us.astype(np.float32))
    assert sr32.smoothed_covs.dtype == jnp.float32
    assert sr32.smoothed_cross_covs.dtype == jnp.float32
    np.testing.assert_allclose(sr32.smoothed_means, sr64.smoothed_means, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(sr32.smoothed_covs, sr64.smoothed_covs, rtol=1e-2, atol=1e-4)
    np.testing.assert_allclose(
        sr32.smoothed_cross_covs, sr64.smoothed_cross_covs, rtol=1e-2, atol=1e-4
    )
    for P in np.asarray(sr32.smoothed_covs):
        assert np.linalg.eigvalsh(P).min() > 0


def test_eks_bad_inputs():
    model, _, ys, us = linear_problem(seed=6)
    with pytest.raises(ValueError, match="ys"):
        eks(model, ys[:1], us[:1])
    with pytest.raises(ValueError, match="ys"):
        eks(model, ys[:, :1], us)
    with pytest.raises(ValueError, match="us"):
        eks(model, ys, us[:-1])
