"""The particle filter against independent references written here in NumPy.

* The exact Kalman filter, on a linear-Gaussian model with inputs in both ``f`` and ``h``
  (``f(x, u) = A x + B u``, ``h(x, u) = C x + D u``), a non-identity noise map ``G`` and one
  missing measurement.
* A point-mass (grid) filter, on a nonlinear 1-D model whose posterior is skewed and at times
  bimodal: densities on a fine uniform grid, the predictive density by the quadrature of the
  Gaussian transition kernel, Bayes' rule pointwise.  It is exact up to the quadrature error,
  which is checked (the grid reproduces the Kalman filter on a linear model and does not move
  when the grid is refined).

Only the public API is used (``jf.particle_filter``, ``jf.ekf``).

Monte Carlo tolerances.  Each check runs the filter with ``K = 64`` fixed keys (so the test is
deterministic) and compares the average over the keys with the reference in units of its
standard error ``SE = std / sqrt(K)``: ``z = (average - reference) / SE``.  For a correct filter
``z`` is approximately normal (the runs are independent; the self-normalised estimator's bias
is ``O(1/n)``, a fraction of an SE at these particle counts), so ``P(|z| > 5) < 1e-6`` per
entry, and a check of up to a hundred entries fails a correct filter with probability below
1e-4, even allowing for the heavier tails of a t statistic of 64 skewed runs (a bimodal
posterior's moments; over six other sets of 64 keys the largest ``|z|`` was 4.3).  That the
checks have power is asserted too: the standard errors are at most 2 % of the posterior
standard deviation (5 % of a variance), so a bias of a tenth of a posterior standard deviation
(a wrong weight, a missing input, ``G`` transposed) fails them.  (No bound on the mean of
``z**2``: the ``z`` of neighbouring steps are strongly correlated, so it scatters almost like a
single ``z**2``.)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf

K = 64  # independent keys per check
KEYS = jax.random.split(jax.random.key(2026), K)
Z_MAX = 5.0  # |z| bound (module docstring)


def _runs(model, ys, us, n, proposal):
    """``K`` independent particle-filter runs (one per key), as NumPy arrays."""
    run = jax.vmap(lambda k: jf.particle_filter(model, ys, us, k, n, proposal=proposal))
    return jax.tree_util.tree_map(np.asarray, run(KEYS))


def _z(samples, ref):
    """``z`` of the key average of ``samples (K, ...)`` against ``ref (...)``, and its SE."""
    se = samples.std(axis=0, ddof=1) / np.sqrt(len(samples))
    return (samples.mean(axis=0) - ref) / se, se


def _assert_z(z, what):
    assert np.abs(z).max() < Z_MAX, (what, np.abs(z).max())


def _assert_log_likelihood(ll, ll_ref):
    """The likelihood estimate (not its log) is unbiased.  With ``log Zhat ~ N(log Z - s^2/2,
    s^2)`` (its asymptotic law), ``mean + var/2`` estimates ``log Z`` with standard error
    ``sqrt(s^2/K + s^4/(2(K-1)))``; it must be within 4 of them, and they must be small."""
    assert np.all(np.isfinite(ll))
    m, v = ll.mean(), ll.var(ddof=1)
    se = np.sqrt(v / len(ll) + v**2 / (2 * (len(ll) - 1)))
    assert se < 0.05, se  # power: an error of 0.2 nats in log p(y) is > 4 SE
    assert abs(m + v / 2 - ll_ref) < 4 * se, (m + v / 2 - ll_ref, se)


# ---------------------------------------------------------------------------------------
# Linear-Gaussian model with inputs and G: the exact Kalman filter
# ---------------------------------------------------------------------------------------
A = np.array([[0.95, 0.2], [-0.3, 0.8]])
B = np.array([[0.1], [0.5]])
C = np.array([[1.0, 0.4]])
D = np.array([[0.8]])
G = np.array([[0.3, 0.0], [0.6, 1.0]])  # not symmetric: G and G^T give different G Q G^T
Q = np.diag([0.2, 0.05])
R = np.array([[0.1]])
M0 = np.array([0.5, -0.3])
P0 = np.array([[0.5, 0.1], [0.1, 0.3]])
N_LIN = 25


def _linear_data(seed=1):
    rng = np.random.default_rng(seed)
    us = 2.0 * np.sin(0.4 * np.arange(N_LIN))[:, None]
    x = M0 + np.linalg.cholesky(P0) @ rng.normal(size=2)
    ys = []
    for k in range(N_LIN):
        ys.append(C @ x + D @ us[k] + np.sqrt(R[0, 0]) * rng.normal(size=1))
        x = A @ x + B @ us[k] + G @ (np.sqrt(np.diag(Q)) * rng.normal(size=2))
    ys = np.array(ys)
    ys[9] = np.nan  # one missing measurement: predict only
    return ys, us


def _kalman(ys, us):
    """Exact filtering means, covariances and log-likelihood (``y_k`` updates the prior of
    ``x_k``, then ``x_{k+1} = A x_k + B u_k + G v_k``)."""
    m, P, ll, ms, Ps = M0, P0, 0.0, [], []
    for y, u in zip(ys, us, strict=True):
        if not np.any(np.isnan(y)):
            S = C @ P @ C.T + R
            K_ = np.linalg.solve(S, C @ P).T
            r = y - C @ m - D @ u
            ll -= 0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
            m, P = m + K_ @ r, P - K_ @ S @ K_.T
        ms.append(m)
        Ps.append(P)
        m, P = A @ m + B @ u, A @ P @ A.T + G @ Q @ G.T
    return np.array(ms), np.array(Ps), ll


def _linear_model():
    Aj, Bj, Cj, Dj, Gj = map(jnp.asarray, (A, B, C, D, G))
    return jf.NonlinearGaussianSSM(
        lambda x, u: Aj @ x + Bj @ u, lambda x, u: Cj @ x + Dj @ u, Q, R, M0, P0, G=lambda x: Gj
    )


LIN_YS, LIN_US = _linear_data()
KF_MEANS, KF_COVS, KF_LL = _kalman(LIN_YS, LIN_US)
LIN_PARTICLES = {"ekf": 500, "bootstrap": 2000}


@pytest.fixture(scope="module")
def linear_runs():
    model = _linear_model()
    return {p: _runs(model, LIN_YS, LIN_US, n, p) for p, n in LIN_PARTICLES.items()}


def test_kalman_reference_is_the_ekf_on_the_linear_model():
    # The NumPy reference and the library's EKF are independent codes for the same recursion.
    fr = jf.ekf(_linear_model(), LIN_YS, LIN_US)
    np.testing.assert_allclose(fr.filtered_means, KF_MEANS, atol=1e-12)
    np.testing.assert_allclose(fr.filtered_covs, KF_COVS, atol=1e-12)
    np.testing.assert_allclose(fr.log_likelihood, KF_LL, rtol=1e-12)


@pytest.mark.parametrize("proposal", ["ekf", "bootstrap"])
def test_linear_gaussian_moments_and_likelihood_match_kalman(linear_runs, proposal):
    r = linear_runs[proposal]
    sd = np.sqrt(np.diagonal(KF_COVS, axis1=1, axis2=2))
    z, se = _z(r.means, KF_MEANS)
    assert (se / sd).max() < 0.02, (se / sd).max()  # power: 0.1 sd of bias is > 5 SE
    _assert_z(z, "means")
    z, se = _z(r.covs, KF_COVS)
    assert (se / np.sqrt(np.einsum("ki,kj->kij", sd**2, sd**2))).max() < 0.05
    _assert_z(z, "covs")
    _assert_log_likelihood(r.log_likelihood, KF_LL)


def _whitened_deviation(covs, ref):
    """``max_k max |eig(L_k^{-1} P_k L_k^{-T}) - 1|`` with ``L_k L_k^T = ref_k``: the largest
    relative error of ``P_k`` along any direction (0.2 for ``P = 1.2 ref``)."""
    Li = np.linalg.inv(np.linalg.cholesky(ref))
    W = Li @ covs @ np.swapaxes(Li, 1, 2)
    return np.abs(np.linalg.eigvalsh(0.5 * (W + np.swapaxes(W, 1, 2))) - 1).max()


def test_bootstrap_covariance_is_tight(linear_runs):
    # The key-averaged bootstrap covariance along every direction, at every step, against the
    # Kalman covariance.  Monte Carlo error of a whitened entry of a weighted covariance:
    # sqrt(2 / ESS) per run (Gaussian), sqrt(2 / (K ESS)) for the average; with ESS >= 300
    # (asserted) that is <= 0.0102, and the plug-in estimator's bias -1/ESS is >= -0.0033.
    # TOL = 0.06 is ~6 SE over the 50 eigenvalues (a single run is off by up to 0.2, so only
    # the average over keys can resolve 20 %), and it rejects a covariance 10 % off.
    TOL = 0.06
    r = linear_runs["bootstrap"]
    assert r.ess.min() >= 300, r.ess.min()
    assert _whitened_deviation(r.covs.mean(axis=0), KF_COVS) < TOL
    # the tolerance has teeth: 20 % (and 10 %) too large or too small covariances fail it
    for scale in (1.2, 1 / 1.2, 1.1, 1 / 1.1):
        assert _whitened_deviation(scale * KF_COVS, KF_COVS) > TOL, scale
    # ... and so does the right size in the wrong orientation (G^T instead of G)
    wrong = _kalman_covs_with(G.T)
    assert _whitened_deviation(wrong, KF_COVS) > TOL


def _kalman_covs_with(Gm):
    """Kalman filtered covariances with another noise map (same measurement pattern)."""
    P, Ps = P0, []
    for y in LIN_YS:
        if not np.any(np.isnan(y)):
            S = C @ P @ C.T + R
            K_ = np.linalg.solve(S, C @ P).T
            P = P - K_ @ S @ K_.T
        Ps.append(P)
        P = A @ P @ A.T + Gm @ Q @ Gm.T
    return np.array(Ps)


# ---------------------------------------------------------------------------------------
# Nonlinear 1-D model: a point-mass grid filter
# ---------------------------------------------------------------------------------------
# x' = 0.5 x + 2.5 x / (1 + x^2) + u + v (the growth model, its cosine an input here),
# y = x^2 / 5 + e: the sign of x is seen only through the dynamics, so the posterior is skewed
# and at times bimodal, and the EKF (which linearises x^2 at its own mean) is far off.
Q1, R1, M01, P01 = 1.0, 1.0, 0.3, 1.0
N_NL = 20
GRID = np.linspace(-15.0, 15.0, 1201)  # dx = 0.025: 40 points per transition sd


def _f1(x, u):
    return 0.5 * x + 2.5 * x / (1 + x**2) + u


def _h1(x, u):
    return x**2 / 5


def _normal(x, mean, var):
    return np.exp(-0.5 * (x - mean) ** 2 / var) / np.sqrt(2 * np.pi * var)


def _grid_filter(f, h, q, r, m0, p0, ys, us, grid):
    """Point-mass filter for a scalar state: filtered means, variances, log-likelihood.

    ``p_k(x)`` on the uniform ``grid`` (spacing ``dx``); update ``p <- N(y_k; h(x), r) p / c_k``
    with ``c_k = sum N(y_k; h(x), r) p dx = p(y_k | y_0..y_{k-1})``; predict
    ``p(x') <- sum_x N(x'; f(x, u_k), q) p(x) dx``.  The rectangle rule on a uniform grid is
    spectrally accurate for these smooth, rapidly decaying densities.
    """
    dx = grid[1] - grid[0]
    p, ll, ms, vs = _normal(grid, m0, p0), 0.0, [], []
    for y, u in zip(ys[:, 0], us[:, 0], strict=True):
        lik = _normal(y, h(grid, u), r)
        c = np.sum(lik * p) * dx
        ll += np.log(c)
        p = lik * p / c
        m = np.sum(grid * p) * dx
        ms.append(m)
        vs.append(np.sum((grid - m) ** 2 * p) * dx)
        assert max(p[0], p[-1]) < 1e-12  # no mass at the edges of the grid
        p = _normal(grid[:, None], f(grid, u)[None, :], q) @ p * dx
    return np.array(ms), np.array(vs), ll


def _nonlinear_data(seed=0):
    rng = np.random.default_rng(seed)
    us = np.cos(1.2 * np.arange(N_NL))
    x, ys = M01 + np.sqrt(P01) * rng.normal(), []
    for u in us:
        ys.append(_h1(x, u) + np.sqrt(R1) * rng.normal())
        x = _f1(x, u) + np.sqrt(Q1) * rng.normal()
    return np.array(ys)[:, None], us[:, None]


NL_YS, NL_US = _nonlinear_data()
GRID_MEANS, GRID_VARS, GRID_LL = _grid_filter(_f1, _h1, Q1, R1, M01, P01, NL_YS, NL_US, GRID)
NL_MODEL = jf.NonlinearGaussianSSM(_f1, _h1, [[Q1]], [[R1]], [M01], [[P01]])
NL_PARTICLES = {"ekf": 4000, "bootstrap": 4000}


def test_grid_filter_reference_is_exact():
    # On a linear model the grid filter reproduces the 1-D Kalman filter ...
    a, b, c, q, r = 0.9, 0.5, 1.5, 0.3, 0.2
    ys, us = NL_YS / 3.0, NL_US
    ms, vs, ll = _grid_filter(
        lambda x, u: a * x + b * u, lambda x, u: c * x, q, r, M01, P01, ys, us, GRID
    )
    m, p, ll_kf = M01, P01, 0.0
    for k, (y, u) in enumerate(zip(ys[:, 0], us[:, 0], strict=True)):
        s = c * p * c + r
        ll_kf += np.log(_normal(y, c * m, s))
        m, p = m + p * c / s * (y - c * m), p - (p * c) ** 2 / s
        np.testing.assert_allclose([ms[k], vs[k]], [m, p], rtol=1e-9, atol=1e-11)
        m, p = a * m + b * u, a * p * a + q
    np.testing.assert_allclose(ll, ll_kf, rtol=1e-10)
    # ... and on the nonlinear model it is converged: a grid of twice the spacing on a wider
    # interval agrees with it, so the quadrature error of GRID is smaller still.
    coarse = _grid_filter(_f1, _h1, Q1, R1, M01, P01, NL_YS, NL_US, np.linspace(-20, 20, 801))
    np.testing.assert_allclose(coarse[0], GRID_MEANS, atol=1e-9)
    np.testing.assert_allclose(coarse[1], GRID_VARS, rtol=1e-9)
    np.testing.assert_allclose(coarse[2], GRID_LL, rtol=1e-12)


@pytest.fixture(scope="module")
def nonlinear_runs():
    return {p: _runs(NL_MODEL, NL_YS, NL_US, n, p) for p, n in NL_PARTICLES.items()}


@pytest.mark.parametrize("proposal", ["ekf", "bootstrap"])
def test_nonlinear_moments_and_likelihood_match_grid_filter(nonlinear_runs, proposal):
    r = nonlinear_runs[proposal]
    sd = np.sqrt(GRID_VARS)
    z, se = _z(r.means[:, :, 0], GRID_MEANS)
    assert (se / sd).max() < 0.02, (se / sd).max()
    _assert_z(z, "means")
    z, se = _z(r.covs[:, :, 0, 0], GRID_VARS)
    assert (se / GRID_VARS).max() < 0.05, (se / GRID_VARS).max()
    _assert_z(z, "variances")
    _assert_log_likelihood(r.log_likelihood, GRID_LL)


def test_ekf_is_far_from_the_grid_filter(nonlinear_runs):
    # Why the reference matters: a Gaussian filter on this model is off by about two
    # posterior standard deviations on average (it linearises x^2 at a single point and
    # cannot represent the sign ambiguity) and misjudges log p(y) by nats, while every
    # particle-filter run is within a tenth of a standard deviation.
    fr = jf.ekf(NL_MODEL, NL_YS, NL_US)
    sd = np.sqrt(GRID_VARS)
    ekf_err = np.sqrt(np.mean(((np.asarray(fr.filtered_means[:, 0]) - GRID_MEANS) / sd) ** 2))
    pf_err = np.sqrt(np.mean(((nonlinear_runs["bootstrap"].means[:, :, 0] - GRID_MEANS) / sd) ** 2))
    assert ekf_err > 1.0, ekf_err
    assert pf_err < 0.1, pf_err
    assert abs(float(fr.log_likelihood) - GRID_LL) > 1.0
