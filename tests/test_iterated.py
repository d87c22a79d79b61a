"""Iterated EKF, extended smoother and IPLS: on a linear model the Kalman filter and RTS
smoother (a NumPy implementation written here); the EKF/EKS/UKS for one iteration; a NumPy
posterior linearisation; stationary points of the MAP cost on a nonlinear model; derivatives of
the fixed point against central finite differences (float64, see conftest)."""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf

DT = 0.05


# ---------------------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------------------
def numpy_kf_rts(F, H, Q, R, m0, P0, ys, b=None, d=None):
    """Kalman filter (NaN components dropped) and RTS smoother from the textbook equations, for
    x' = F_k x + b_k + N(0, Q_k), y = H_k x + d_k + N(0, R_k) (each a matrix or a list over k)."""
    N = len(ys)
    at = lambda A, k: A[k] if isinstance(A, list) else A  # noqa: E731
    b = [np.zeros(len(m0))] * N if b is None else b
    d = [np.zeros(ys.shape[1])] * N if d is None else d
    m, P, ll = m0.copy(), P0.copy(), 0.0
    mf, Pf, mp, Pp = [], [], [], []
    for k, y in enumerate(ys):
        mp.append(m), Pp.append(P)
        o = ~np.isnan(y)
        if o.any():
            Ho, Ro = at(H, k)[o], at(R, k)[np.ix_(o, o)]
            S = Ho @ P @ Ho.T + Ro
            K = P @ Ho.T @ np.linalg.inv(S)
            r = y[o] - Ho @ m - d[k][o]
            ll += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
            m, P = m + K @ r, P - K @ S @ K.T
        mf.append(m), Pf.append(P)
        m, P = at(F, k) @ m + b[k], at(F, k) @ P @ at(F, k).T + at(Q, k)
    ms, Ps = [mf[-1]], [Pf[-1]]
    for k in range(N - 2, -1, -1):
        J = Pf[k] @ at(F, k).T @ np.linalg.inv(Pp[k + 1])
        ms.insert(0, mf[k] + J @ (ms[0] - mp[k + 1]))
        Ps.insert(0, Pf[k] + J @ (Ps[0] - Pp[k + 1]) @ J.T)
    return tuple(map(np.array, (mf, Pf, mp, Pp, ms, Ps))) + (ll,)


def numpy_unscented_slr(fn, m, P):
    """Statistical linear regression of fn under N(m, P) by the unscented points (alpha = 1,
    beta = 0, kappa = 3 - n): (A, b, Omega)."""
    n = len(m)
    lam = 3.0 - n  # alpha^2 (n + kappa) - n
    L = np.linalg.cholesky(P)
    X = [m] + [m + np.sqrt(n + lam) * L[:, i] for i in range(n)]
    X += [m - np.sqrt(n + lam) * L[:, i] for i in range(n)]
    w = np.array([lam / (n + lam)] + [1 / (2 * (n + lam))] * (2 * n))
    Y = np.array([np.asarray(fn(x, None)) for x in X])
    X = np.array(X)
    ybar = w @ Y
    C = (w[:, None] * (X - m)).T @ (Y - ybar)
    Sy = (w[:, None] * (Y - ybar)).T @ (Y - ybar)
    A = np.linalg.solve(P, C).T
    return A, ybar - A @ m, Sy - A @ P @ A.T


class Pendulum(eqx.Module):
    """Särkkä's pendulum, Euler-discretised: x = (angle, rate); g is a differentiable leaf."""

    g: jax.Array

    def __call__(self, x, u):
        return jnp.array([x[0] + DT * x[1], x[1] - self.g * DT * jnp.sin(x[0])])


def pendulum(N=40, seed=0, g=9.81, r=0.1):
    Q = 0.5 * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
    h = lambda x, u: jnp.sin(x[:1])  # noqa: E731
    model = jf.NonlinearGaussianSSM(
        Pendulum(jnp.asarray(g)), h, Q, [[r]], [1.5, 0.0], 0.1 * np.eye(2)
    )
    rng = np.random.default_rng(seed)
    x, ys = np.array([1.5, 0.0]), []
    for _ in range(N):
        ys.append(np.sin(x[:1]) + np.sqrt(r) * rng.standard_normal(1))
        x = np.asarray(model.f(x, None)) + rng.multivariate_normal([0, 0], Q)
    return model, np.array(ys)


def map_cost(model, ys, xs):
    """The MAP cost of a trajectory (module docstring of jaxfusion.filters._iterated)."""
    Pi, Ri, Qi = (jnp.linalg.inv(A) for A in (model.P0, model.R, model.Q))
    e0 = xs[0] - model.m0
    ey = ys - jax.vmap(lambda x: model.h(x, None))(xs)
    ex = xs[1:] - jax.vmap(lambda x: model.f(x, None))(xs[:-1])
    return 0.5 * (
        e0 @ Pi @ e0 + jnp.einsum("ki,ij,kj", ey, Ri, ey) + jnp.einsum("ki,ij,kj", ex, Qi, ex)
    )


def _close(a, b, tol=1e-10):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


# ---------------------------------------------------------------------------------------
# Linear model: the Kalman filter and RTS smoother
# ---------------------------------------------------------------------------------------
def test_linear_model_iekf_and_ieks_equal_kalman_filter_and_rts_smoother():
    rng = np.random.default_rng(3)
    nx, ny, N = 3, 2, 25
    A = rng.standard_normal((nx, nx))
    F = 0.9 * A / np.max(np.abs(np.linalg.eigvals(A)))
    H = rng.standard_normal((ny, nx))
    Q, R = 0.1 * np.eye(nx) + 0.02, 0.2 * np.eye(ny)
    m0, P0 = rng.standard_normal(nx), np.eye(nx)
    ys = rng.standard_normal((N, ny))
    ys[4, 0] = ys[9] = np.nan  # a missing component and a missing sample
    Fj, Hj = jnp.asarray(F), jnp.asarray(H)
    model = jf.NonlinearGaussianSSM(lambda x, u: Fj @ x, lambda x, u: Hj @ x, Q, R, m0, P0)
    mf, Pf, mp, Pp, ms, Ps, ll = numpy_kf_rts(F, H, Q, R, m0, P0, ys)
    fr = jf.iekf(model, ys, num_iter=3)
    for a, b in zip(fr, (mf, Pf, mp, Pp, ll), strict=True):
        _close(a, b)
    sr = jf.ieks(model, ys, num_iter=3)
    _close(sr.smoothed_means, ms)
    _close(sr.smoothed_covs, Ps)
    _close(sr.log_likelihood, ll)
    _close(sr.smoothed_cross_covs, jf.eks(model, ys).smoothed_cross_covs)
    sr = jf.ipls(model, ys, rule=jf.filters.Cubature(), num_iter=2)
    _close(sr.smoothed_means, ms)
    _close(sr.smoothed_covs, Ps)
    _close(sr.log_likelihood, ll)
    # time-varying R and Q, and the damping (which cannot move the linear model's optimum)
    q = rng.uniform(0.5, 2.0, N)
    Rs = np.stack([np.diag(rng.uniform(0.1, 0.4, ny)) for _ in range(N)])
    mf, Pf, mp, Pp, ms, Ps, ll = numpy_kf_rts(F, H, [qk * Q for qk in q], list(Rs), m0, P0, ys)
    _close(jf.iekf(model, ys, num_iter=3, q_scale=q, Rs=Rs).filtered_means, mf)
    sr = jf.ieks(model, ys, num_iter=3, damping=3.0, q_scale=q, Rs=Rs)
    _close(sr.smoothed_means, ms)
    _close(sr.smoothed_covs, Ps)
    _close(sr.log_likelihood, ll)


# ---------------------------------------------------------------------------------------
# Nonlinear model
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def pend():
    model, ys = pendulum()
    return model, ys, jf.ieks(model, ys, num_iter=30)


def test_one_iteration_is_the_ekf_and_the_eks(pend):
    model, ys, _ = pend
    for a, b in zip(jf.iekf(model, ys, num_iter=1), jf.ekf(model, ys), strict=True):
        np.testing.assert_array_equal(a, b)
    sr, eks = jf.ieks(model, ys, num_iter=1), jf.eks(model, ys)
    for a, b in zip(jax.tree_util.tree_leaves(sr), jax.tree_util.tree_leaves(eks), strict=True):
        np.testing.assert_array_equal(a, b)


def test_ipls_pass_equals_a_numpy_posterior_linearisation(pend):
    model, ys, _ = pend
    first = jf.uks(model, ys)
    for a, b in zip(
        jax.tree_util.tree_leaves(jf.ipls(model, ys, num_iter=1)),
        jax.tree_util.tree_leaves(first),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    # pass 2 by hand: unscented linearisations around the unscented smoother's posteriors
    post = list(zip(np.asarray(first.smoothed_means), np.asarray(first.smoothed_covs), strict=True))
    lf = [numpy_unscented_slr(model.f, m, P) for m, P in post]
    lh = [numpy_unscented_slr(model.h, m, P) for m, P in post]
    Q, R = np.asarray(model.Q), np.asarray(model.R)
    ref = numpy_kf_rts(
        [A for A, _, _ in lf], [C for C, _, _ in lh], [Q + Om for *_, Om in lf],
        [R + Om for *_, Om in lh], np.asarray(model.m0), np.asarray(model.P0), ys,
        b=[b for _, b, _ in lf], d=[d for _, d, _ in lh],
    )  # fmt: skip
    sr = jf.ipls(model, ys, num_iter=2)
    _close(sr.smoothed_means, ref[4])
    _close(sr.smoothed_covs, ref[5])
    _close(sr.log_likelihood, ref[6])
    _close(sr.filter.filtered_means, ref[0])
    # the passes converge: a fixed point
    fixed = jf.ipls(model, ys, num_iter=40)
    _close(fixed.smoothed_means, jf.ipls(model, ys, num_iter=41).smoothed_means, 1e-9)


def test_ieks_fixed_point_is_a_stationary_point_of_the_map_cost(pend):
    model, ys, sr = pend
    grad = jax.grad(lambda xs: map_cost(model, jnp.asarray(ys), xs))
    g_eks = np.abs(grad(jf.eks(model, ys).smoothed_means)).max()
    g_ieks = np.abs(grad(sr.smoothed_means)).max()
    assert g_eks > 1e-2  # the EKS is not the MAP trajectory...
    assert g_ieks < 1e-9 * g_eks  # ...the IEKS is
    assert map_cost(model, ys, sr.smoothed_means) < map_cost(
        model, ys, jf.eks(model, ys).smoothed_means
    )


def test_damping_and_init_do_not_change_the_fixed_point(pend):
    model, ys, sr = pend
    damped = jf.ieks(model, ys, num_iter=40, damping=0.2)
    _close(damped.smoothed_means, sr.smoothed_means, 1e-9)
    _close(damped.smoothed_covs, sr.smoothed_covs, 1e-9)
    # damping holds the step back: very strong, pass 2 stays at the EKS, pass 3 is pass 2
    held = jf.ieks(model, ys, num_iter=3, damping=1e9).smoothed_means
    _close(held, jf.ieks(model, ys, num_iter=2).smoothed_means, 1e-6)
    assert np.abs(held - jf.ieks(model, ys, num_iter=3).smoothed_means).max() > 1e-3
    start = np.zeros((len(ys), 2)) + np.array([1.0, 0.0])
    _close(jf.ieks(model, ys, num_iter=30, init=start).smoothed_means, sr.smoothed_means, 1e-9)


def test_iekf_update_is_the_map_estimate_of_each_sample(pend):
    model, ys, _ = pend
    fr = jf.iekf(model, ys, num_iter=60)
    Ri = 1 / model.R[0, 0]

    def cost(x, m, P, y):  # the update's Gauss-Newton objective
        e = y - model.h(x, None)
        return 0.5 * (Ri * e @ e + (x - m) @ jnp.linalg.solve(P, x - m))

    g = jax.vmap(jax.grad(cost))(fr.filtered_means, fr.predicted_means, fr.predicted_covs, ys)
    assert np.abs(g).max() < 1e-8
    ekf = jf.ekf(model, ys)
    g_ekf = jax.vmap(jax.grad(cost))(
        ekf.filtered_means, ekf.predicted_means, ekf.predicted_covs, ys
    )
    assert np.abs(g_ekf).max() > 1e-2


# ---------------------------------------------------------------------------------------
# Derivatives of the fixed point
# ---------------------------------------------------------------------------------------
def test_fixed_point_gradients_equal_central_finite_differences(pend):
    model, ys, _ = pend

    def build(theta):  # theta = (R, g): the noise and a parameter inside f
        return eqx.tree_at(lambda m: (m.R, m.f.g), model, (theta[0] * jnp.eye(1), theta[1]))

    def smoothed(theta):
        sr = jf.ieks(build(theta), ys, num_iter=30)
        return jnp.sum(sr.smoothed_means) + jnp.sum(jnp.diagonal(sr.smoothed_covs, 0, 1, 2))

    def filtered(theta):
        return jnp.sum(jf.iekf(build(theta), ys, num_iter=60).filtered_means)

    def posterior(theta):
        sr = jf.ipls(build(theta), ys, num_iter=20)
        return jnp.sum(sr.smoothed_means) + jnp.sum(jnp.diagonal(sr.smoothed_covs, 0, 1, 2))

    theta = jnp.array([0.1, 9.81])
    # float64 central differences (step 1e-6 theta_i) of converged fixed points; the IPLS's
    # has the sigma-point covariances in it and converges more slowly
    tol = {smoothed: 1e-6, filtered: 1e-6, posterior: 1e-5}
    grads = {}
    for fn in (smoothed, filtered, posterior):
        g = grads[fn] = jax.jit(jax.grad(fn))(theta)
        for i in range(2):
            e = jnp.zeros(2).at[i].set(1e-6 * theta[i])
            fd = (fn(theta + e) - fn(theta - e)) / (2 * e[i])
            assert abs(g[i] - fd) <= tol[fn] * abs(fd), (fn.__name__, i, g, fd)
    # forward mode gives the same derivative
    _, jvp = jax.jit(lambda t: jax.jvp(smoothed, (t,), (jnp.array([1.0, 0.0]),)))(theta)
    _close(jvp, grads[smoothed][0], 1e-8)


def test_the_derivative_program_does_not_depend_on_the_iteration_count(pend):
    # The count is a value of one compiled program (no unrolled iterations to store).
    model, ys, _ = pend

    def program(n):
        def fn(R):
            return jf.ieks(
                eqx.tree_at(lambda m: m.R, model, R), ys, num_iter=n
            ).smoothed_means.sum()

        return re.sub(r"\d+", "", str(jax.make_jaxpr(jax.grad(fn))(model.R)))

    assert program(4) == program(40)


# ---------------------------------------------------------------------------------------
# Precision, bad input
# ---------------------------------------------------------------------------------------
def test_float32_runs_finite_and_near_float64(pend):
    model, ys, sr = pend
    m32, y32 = model.astype(jnp.float32), ys.astype(np.float32)
    s32 = jf.ieks(m32, y32, num_iter=10)
    f32 = jf.iekf(m32, y32, num_iter=10)
    p32 = jf.ipls(m32, y32, num_iter=3)
    for res in (s32, f32, p32):
        for a in jax.tree_util.tree_leaves(res):
            assert a.dtype == jnp.float32 and np.all(np.isfinite(a))
    np.testing.assert_allclose(s32.smoothed_means, sr.smoothed_means, atol=1e-3)
    p64 = jf.ipls(model, ys, num_iter=3).smoothed_means
    np.testing.assert_allclose(p32.smoothed_means, p64, atol=1e-3)


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(num_iter=0), "num_iter"),
        (dict(num_iter=2.5), "num_iter"),
        (dict(num_iter=True), "num_iter"),
        (dict(damping=-1.0), "damping"),
        (dict(damping=float("nan")), "damping"),
        (dict(init=np.zeros((3, 2))), "init"),
        (dict(init=np.full((40, 2), np.nan)), "init"),
    ],
)
def test_bad_input_raises_naming_the_argument(pend, kw, match):
    model, ys, _ = pend
    with pytest.raises(ValueError, match=match):
        jf.ieks(model, ys, **kw)
    if "num_iter" in kw:
        for fn in (jf.iekf, jf.ipls):
            with pytest.raises(ValueError, match=match):
                fn(model, ys, **kw)


@pytest.mark.fast_path
def test_each_pass_runs_as_one_kernel_on_cpu():
    if jax.default_backend() != "cpu":
        pytest.skip("the fast path is an XLA:CPU one")
    from test_fast_path import N, _events_executed

    model, _ = pendulum(N=2)
    ys = jnp.zeros((N, 1))
    for fn in (
        lambda y: jf.ieks(model, y, num_iter=3).smoothed_means,
        lambda y: jf.iekf(model, y, num_iter=3).filtered_means,
    ):
        events = _events_executed(jax.jit(fn), ys)
        assert events < N // 2, f"{events} thunks executed over {N} steps"
