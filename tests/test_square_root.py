"""Square-root (Cholesky-factor) EKF and EKS (``square_root=True``) against the standard forms
and the NumPy Kalman filter, ``tria`` against NumPy's Cholesky factor of ``A A^T``, and
gradients against central finite differences (float64, see conftest)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_ekf import _check_grad_fd, _spd, linear_problem, numpy_kf, pendulum_problem
from test_fast_path import _events_executed

import jaxfusion as jf
from jaxfusion import _xla
from jaxfusion._linalg import _tria_qr, tria

TOL = 1e-10


def _rel(a, b, tol=TOL):
    a, b = np.asarray(a), np.asarray(b)
    err = np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)
    assert err <= tol, err


def _assert_same(res, ref, tol=TOL):
    for name in ref._fields:
        if name != "filter":
            _rel(getattr(res, name), getattr(ref, name), tol)


# ---------------------------------------------------------------------------------------
# tria
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("n, m", [(1, 1), (3, 3), (4, 7), (12, 16), (18, 20)])
def test_tria_is_the_triangular_factor_of_A_At(n, m):
    # (18, 20) is beyond the written-out reflections: the QR path
    A = np.random.default_rng(n).standard_normal((n, m))
    L = np.asarray(jax.jit(tria)(A))
    assert np.all(np.triu(L, 1) == 0)
    assert np.all(np.diag(L) >= 0)
    np.testing.assert_allclose(L @ L.T, A @ A.T, atol=1e-13 * m)
    np.testing.assert_allclose(L, np.linalg.cholesky(A @ A.T), atol=1e-12)


def test_tria_of_a_triangular_array_and_negative_diagonal():
    # tails already zero (no reflection) and negative pivots (a reflection flips them)
    A = np.array([[2.0, 0.0, 0.0], [1.0, 3.0, 0.0], [0.5, -1.0, 4.0]])
    np.testing.assert_allclose(tria(jnp.asarray(A)), A, atol=1e-15)
    B = np.array([[-2.0, 0.0], [1.0, -3.0]])
    np.testing.assert_allclose(tria(jnp.asarray(B)), np.linalg.cholesky(B @ B.T), atol=1e-15)
    with pytest.raises(ValueError, match="columns"):
        tria(jnp.ones((3, 2)))


@pytest.mark.parametrize("triangular", [False, True])
def test_tria_gradient_matches_finite_differences(triangular):
    # a lower-triangular A is where differentiating the reflections themselves would be wrong
    rng = np.random.default_rng(3)
    A = rng.standard_normal((4, 6))
    if triangular:
        A = np.concatenate([np.tril(A[:, :4]) + 3 * np.eye(4), np.zeros((4, 2))], axis=1)
    W = rng.standard_normal((4, 4))

    @jax.jit
    def loss(A):
        return jnp.sum(W * jnp.sin(tria(A)))

    g = np.asarray(jax.grad(loss)(jnp.asarray(A)))
    # the written-out reflections and the LAPACK QR path agree, values and gradients
    qr = jax.jit(lambda A: jnp.sum(W * jnp.sin(_tria_qr(A))))
    np.testing.assert_allclose(float(loss(A)), float(qr(A)), rtol=1e-13)
    np.testing.assert_allclose(g, jax.grad(qr)(jnp.asarray(A)), atol=1e-12)
    eps = 1e-6
    for i in range(4):
        for j in range(6):
            E = np.zeros_like(A)
            E[i, j] = eps
            fd = (float(loss(A + E)) - float(loss(A - E))) / (2 * eps)
            assert abs(g[i, j] - fd) <= 1e-7 * max(1.0, abs(fd)), (i, j, g[i, j], fd)


# ---------------------------------------------------------------------------------------
# Linear model: square-root == standard == NumPy Kalman filter
# ---------------------------------------------------------------------------------------
def test_linear_square_root_equals_numpy_kalman_filter():
    model, mats, ys, us = linear_problem(seed=3)
    fr = jf.ekf(model, ys, us, square_root=True)
    ref, ll = numpy_kf(mats, ys, us)
    for name, key in (("filtered_means", "mf"), ("filtered_covs", "Pf"),
                      ("predicted_means", "mp"), ("predicted_covs", "Pp")):  # fmt: skip
        _rel(getattr(fr, name), ref[key], 1e-9)
    _rel(fr.log_likelihood, ll, 1e-9)


def test_linear_missing_q_scale_Rs_and_noise_map_equal_the_standard_forms():
    model, mats, ys, us = linear_problem(seed=4, N=30)
    rng = np.random.default_rng(4)
    ys = ys.copy()
    ys[3, 1] = ys[5] = ys[9, 0] = np.nan
    q_scale = rng.uniform(0.2, 2.0, 30)
    q_scale[6] = 0.0  # a sample without process noise
    Rs = np.stack([mats["R"] * s for s in rng.uniform(0.5, 2.0, 30)])
    G = jnp.asarray(rng.standard_normal((model.nx, 2)))
    mg = jf.NonlinearGaussianSSM(
        model.f, model.h, _spd(rng, 2, 0.2), model.R, model.m0, model.P0, G=lambda x: G
    )
    for m, kw in ((model, dict(q_scale=q_scale, Rs=Rs)), (mg, {})):
        ref = jf.eks(m, ys, us, **kw)
        res = jf.eks(m, ys, us, square_root=True, **kw)
        _assert_same(res, ref)
        _assert_same(res.filter, ref.filter)


def test_grad_loglik_square_root_matches_finite_differences():
    # state-dependent noise map, a missing component, correlated R
    model, ys, us = pendulum_problem(seed=1)
    ys = ys.copy()
    ys[5, 0] = np.nan
    _check_grad_fd(model, ys, us, ["Q", "R", "P0"], square_root=True)


def test_vmap_over_records_equals_one_at_a_time():
    model, ys, us = pendulum_problem(seed=2, N=20)
    batch = np.stack([ys, ys + 0.01, ys - 0.02])
    out = jax.vmap(lambda y: jf.eks(model, y, us, square_root=True))(jnp.asarray(batch))
    for b in range(3):
        one = jf.eks(model, batch[b], us, square_root=True)
        _rel(out.smoothed_covs[b], one.smoothed_covs, 1e-12)
        _rel(out.smoothed_means[b], one.smoothed_means, 1e-12)
        _rel(out.log_likelihood[b], one.log_likelihood, 1e-12)


def test_bad_square_root_argument():
    model, ys, us = pendulum_problem(N=5)
    for fn in (jf.ekf, jf.eks):
        with pytest.raises(ValueError, match="square_root"):
            fn(model, ys, us, square_root="yes")


# ---------------------------------------------------------------------------------------
# Model 1 on a short SIM1 record
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model1_record():
    """Model 1, 600 samples of a SIM1 record with an accelerometer drop-out and a missing row,
    per-sample ``q_scale`` and ``Rs``, and the standard EKS on them (float64)."""
    from jaxfusion.studies._common import simulated_record
    from jaxfusion.studies.sizes import observer_path

    sc, _, log = simulated_record("SIM1", observer_path("tiny"), 1)
    model = jf.models.nonlinear(sc.nominal, sc.Ts)
    n = 600
    ys, us = np.array(log.y)[:n], np.asarray(log.u)[:n]
    ys[100:140, 2:] = np.nan
    ys[300] = np.nan
    q_scale = np.random.default_rng(5).uniform(0.5, 2.0, n)
    Rs = np.stack([model.R] * n) * 1.5
    ref = jf.eks(model, ys, us, q_scale=q_scale, Rs=Rs)
    return model, (ys, us, q_scale, Rs), ref


def _sqrt_eks(model):
    return jax.jit(lambda y, u, q, R: jf.eks(model, y, u, q_scale=q, Rs=R, square_root=True))


def test_model1_square_root_equals_standard(model1_record):
    model, args, ref = model1_record
    fn = _sqrt_eks(model)
    res = fn(*args)
    # the stiff model amplifies rounding: 1e-12 of a scale rather than 1e-15
    _assert_same(res, ref)
    _assert_same(res.filter, ref.filter)
    if jax.default_backend() == "cpu" and _xla.fast_path_enabled():
        # tria, the products and the substitutions are elementwise: both scans are kernels
        n = args[0].shape[0]
        events = _events_executed(fn, *args)
        assert events < n // 2, f"{events} thunks executed over {n} steps"


def test_model1_float32_square_root_is_finite_and_psd(model1_record):
    model, args, ref = model1_record
    res = _sqrt_eks(model.astype(jnp.float32))(*(a.astype(np.float32) for a in args))
    for name in ("smoothed_means", "smoothed_covs", "smoothed_cross_covs"):
        a = np.asarray(getattr(res, name))
        assert a.dtype == np.float32 and np.all(np.isfinite(a)), name
    for P in (res.filter.filtered_covs, res.filter.predicted_covs, res.smoothed_covs):
        P = np.asarray(P, np.float64)
        assert np.all(P == np.swapaxes(P, 1, 2))
        # S S^T is PSD in exact arithmetic; its float32 rounding moves eigenvalues by ~eps |P|
        lam = np.linalg.eigvalsh(P).min(axis=1)
        assert np.all(lam >= -1e-6 * np.abs(P).max(axis=(1, 2))), lam.min()
    # the four angles: within a few float32 roundings of ~1 rad of the float64 run
    err = np.abs(np.asarray(res.smoothed_means[:, :4], np.float64) - ref.smoothed_means[:, :4])
    assert err.max() < 1e-5, err.max()
