"""Sigma-point rules, statistical linearisation, and the sigma-point filter and smoother.

References are independent of the code under test: closed-form Gaussian moments (Isserlis,
double factorials), the Kalman filter / RTS smoother written here in NumPy, a NumPy
sigma-point filter and smoother written here from the textbook equations (Särkkä, *Bayesian
Filtering and Smoothing*, algorithms 5.x / 9.x), and central finite differences in float64.
"""

import functools
import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.filters._sigma_rules import (
    Cubature,
    GaussHermite,
    Unscented,
    sigma_points,
    statistical_linearisation,
)

# ---------------------------------------------------------------------------------------
# Rules
# ---------------------------------------------------------------------------------------
RULES = {
    "unscented": (Unscented(), 3),
    "unscented scaled": (Unscented(alpha=0.5, beta=2.0, kappa=1.0), 3),
    "cubature": (Cubature(), 3),
    "gauss-hermite 2": (GaussHermite(2), 3),
    "gauss-hermite 3": (GaussHermite(3), 5),
    "gauss-hermite 4": (GaussHermite(4), 7),
}


def _unit_moment(k):
    """E[z_1^k_1 ... z_n^k_n] for z ~ N(0, I): product of (k_j - 1)!! (0 for an odd k_j)."""
    return math.prod(0 if kj % 2 else math.prod(range(kj - 1, 0, -2)) for kj in k)


def _exact(rule, k) -> bool:
    """Whether the rule is exact for the monomial of exponents ``k``."""
    _, degree = RULES[rule]
    if isinstance(RULES[rule][0], GaussHermite):
        return max(k) <= degree  # tensor product: exponent by exponent
    return sum(k) <= degree


@pytest.mark.parametrize("rule", list(RULES))
def test_rules_integrate_polynomials_up_to_their_degree(rule):
    r, degree = RULES[rule]
    n = 3
    xi, wm, _ = r.unit_points(n)
    exact_seen = inexact_seen = 0
    for k in itertools.product(range(degree + 2), repeat=n):
        if sum(k) > degree + 1 and not isinstance(r, GaussHermite):
            continue
        est = float(wm @ np.prod(xi ** np.array(k)[None, :], axis=1))
        if _exact(rule, k):
            np.testing.assert_allclose(est, _unit_moment(k), atol=1e-10, err_msg=str(k))
            exact_seen += 1
        elif abs(est - _unit_moment(k)) > 1e-6:
            inexact_seen += 1
    # The degree is sharp: some monomial one degree higher is not integrated exactly.
    assert exact_seen > 10 and inexact_seen > 0


@pytest.mark.parametrize("rule", list(RULES))
def test_sigma_points_give_the_third_moments_of_a_general_gaussian(rule):
    r, _ = RULES[rule]
    rng = np.random.default_rng(0)
    n = 3
    m = rng.normal(size=n)
    B = rng.normal(size=(n, n))
    P = B @ B.T + 0.5 * np.eye(n)
    X, wm, wc = (np.asarray(a) for a in sigma_points(r, jnp.asarray(m), jnp.asarray(P)))
    assert X.dtype == wm.dtype == wc.dtype == np.float64
    np.testing.assert_allclose(wm @ X, m, atol=1e-12)
    np.testing.assert_allclose(((X - m) * wc[:, None]).T @ (X - m), P, atol=1e-12)
    # Isserlis: E[x_i x_j x_k] = m_i m_j m_k + m_i P_jk + m_j P_ik + m_k P_ij.
    third = np.einsum("p,pi,pj,pk->ijk", wm, X, X, X)
    ref = (
        np.einsum("i,j,k->ijk", m, m, m)
        + np.einsum("i,jk->ijk", m, P)
        + np.einsum("j,ik->ijk", m, P)
        + np.einsum("k,ij->ijk", m, P)
    )
    np.testing.assert_allclose(third, ref, atol=1e-10)


def test_statistical_linearisation_of_an_affine_map_is_exact_and_of_a_quadratic_closed_form():
    rng = np.random.default_rng(1)
    n = 3
    m = rng.normal(size=n)
    B = rng.normal(size=(n, n))
    P = B @ B.T + 0.5 * np.eye(n)
    A0 = rng.normal(size=(2, n))
    b0 = rng.normal(size=2)
    sl = jax.jit(statistical_linearisation, static_argnums=(0, 3))
    for rule in (Unscented(), Cubature(), GaussHermite(3)):
        A, b, Om = sl(lambda x, u: A0 @ x + b0, m, P, rule)
        np.testing.assert_allclose(A, A0, atol=1e-12)
        np.testing.assert_allclose(b, b0, atol=1e-12)
        np.testing.assert_allclose(Om, 0, atol=1e-12)
    # y = x_0^2 under N(m, P): Cov(x, y) = 2 m_0 P[:, 0], so A = 2 m_0 e_0^T; Var y = 4 m_0^2
    # P_00 + 2 P_00^2, so Omega = 2 P_00^2; b = E[y] - A m = P_00 + m_0^2 - 2 m_0^2.  Every
    # rule here is exact to degree 3 (Cov(x, y) and E[y]); the variance needs degree 4,
    # which Gauss-Hermite of order 3 integrates.
    A, b, Om = sl(lambda x, u: x[:1] ** 2, m, P, GaussHermite(3))
    np.testing.assert_allclose(A, 2 * m[0] * np.eye(n)[:1], atol=1e-12)
    np.testing.assert_allclose(b, [P[0, 0] - m[0] ** 2], atol=1e-12)
    np.testing.assert_allclose(Om, [[2 * P[0, 0] ** 2]], atol=1e-12)


@pytest.mark.parametrize(
    ("make", "arg"),
    [
        (lambda: Unscented(alpha=0.0), "alpha"),
        (lambda: Unscented(alpha=-1.0), "alpha"),
        (lambda: Unscented(alpha="big"), "alpha"),
        (lambda: GaussHermite(0), "order"),
        (lambda: GaussHermite(2.5), "order"),
        (lambda: GaussHermite(True), "order"),
    ],
)
def test_bad_rule_arguments_raise(make, arg):
    with pytest.raises(ValueError, match=arg):
        make()


def test_rules_whose_weights_give_an_indefinite_covariance_raise():
    m, P = jnp.zeros(4), jnp.eye(4)
    # kappa = 3 - n < 0 with beta = 0: negative central weights, and the estimate of the
    # variance of |x|^2 from these points is negative.
    xi, wm, wc = Unscented().unit_points(4)
    y = (xi**2).sum(axis=1)
    assert wc @ (y - wm @ y) ** 2 < 0
    with pytest.raises(ValueError, match="kappa"):
        sigma_points(Unscented(), m, P)
    with pytest.raises(ValueError, match="kappa"):
        sigma_points(Unscented(kappa=-4.0), m, P)  # n + kappa = 0: no points
    sigma_points(Unscented(beta=2.0), m, P)  # the same kappa with beta = 2 is valid
    sigma_points(Unscented(), m[:3], P[:3, :3])  # and kappa = 3 - n = 0 for n = 3
    with pytest.raises(ValueError, match="rule"):
        sigma_points(GaussHermite(1), m, P)  # the mean alone: no covariance
    with pytest.raises(ValueError, match="rule"):
        sigma_points("unscented", m, P)


# ---------------------------------------------------------------------------------------
# Independent NumPy references: Kalman filter / RTS smoother and a textbook sigma-point
# filter / smoother (additive noise, Särkkä 2013 algorithms 5.14 and 9.3), with missing
# components dropped, time-varying R_k, Q_k = q_k G(m_{k|k}) Q G(m_{k|k})^T.
# ---------------------------------------------------------------------------------------
def _np_points(name, m, P):
    """(X (p, n), wm, wc) written here from the textbook (not the library's rule classes)."""
    n = m.shape[0]
    L = np.linalg.cholesky(P)
    if name == "gauss-hermite":  # physicists' Hermite nodes, x = sqrt(2) t, w / sqrt(pi)
        t, w = np.polynomial.hermite.hermgauss(3)
        xi = np.array(list(itertools.product(np.sqrt(2) * t, repeat=n)))
        wm = np.prod(np.array(list(itertools.product(w / np.sqrt(np.pi), repeat=n))), axis=1)
        wc = wm
    elif name == "cubature":
        xi = np.sqrt(n) * np.concatenate([np.eye(n), -np.eye(n)])
        wm = wc = np.full(2 * n, 1 / (2 * n))
    else:  # unscented (alpha, beta, kappa)
        alpha, beta, kappa = name
        lam = alpha**2 * (n + kappa) - n
        xi = np.sqrt(n + lam) * np.concatenate([np.zeros((1, n)), np.eye(n), -np.eye(n)])
        wm = np.full(2 * n + 1, 1 / (2 * (n + lam)))
        wm[0] = lam / (n + lam)
        wc = wm.copy()
        wc[0] += 1 - alpha**2 + beta
    return m + xi @ L.T, wm, wc


def _np_filter(points, f, h, Q, R, m0, P0, ys, us, qs=None, Rs=None, G=None):
    """Textbook sigma-point filter; ``points(m, P)`` gives (X, wm, wc).  Returns
    (filtered means, covs, predicted means, covs, log-likelihood)."""
    m, P, ll = m0, P0, 0.0
    out = ([], [], [], [])
    for k, y in enumerate(ys):
        out[2].append(m)
        out[3].append(P)
        o = ~np.isnan(y)
        X, wm, wc = points(m, P)
        Y = np.array([h(x, us[k]) for x in X])[:, o]
        mu = wm @ Y
        S = (wc[:, None] * (Y - mu)).T @ (Y - mu) + (R if Rs is None else Rs[k])[np.ix_(o, o)]
        C = (wc[:, None] * (X - m)).T @ (Y - mu)
        K = C @ np.linalg.inv(S)
        r = y[o] - mu
        m, P = m + K @ r, P - K @ S @ K.T
        ll += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
        out[0].append(m)
        out[1].append(P)
        X, wm, wc = points(m, P)
        Xp = np.array([f(x, us[k]) for x in X])
        Gm = np.eye(m.shape[0]) if G is None else G(m)
        Qx = (1.0 if qs is None else qs[k]) * Gm @ Q @ Gm.T
        m = wm @ Xp
        P = (wc[:, None] * (Xp - m)).T @ (Xp - m) + Qx
    return (*(np.array(a) for a in out), ll)


def _np_smoother(points, f, Q, fr, us, qs=None, G=None):
    """Textbook unscented RTS smoother from the filter's output: (means, covs, cross)."""
    mf, Pf = fr[0], fr[1]
    ms, Ps, cross = [mf[-1]], [Pf[-1]], []
    for k in range(len(mf) - 2, -1, -1):
        X, wm, wc = points(mf[k], Pf[k])
        Xp = np.array([f(x, us[k]) for x in X])
        mp = wm @ Xp
        Gm = np.eye(mf.shape[1]) if G is None else G(mf[k])
        Pp = (wc[:, None] * (Xp - mp)).T @ (Xp - mp) + (
            1.0 if qs is None else qs[k]
        ) * Gm @ Q @ Gm.T
        D = (wc[:, None] * (X - mf[k])).T @ (Xp - mp)
        J = D @ np.linalg.inv(Pp)
        cross.insert(0, Ps[0] @ J.T)
        ms.insert(0, mf[k] + J @ (ms[0] - mp))
        Ps.insert(0, Pf[k] + J @ (Ps[0] - Pp) @ J.T)
    return np.array(ms), np.array(Ps), np.array(cross)


def _np_kalman(A, B, H, Q, R, m0, P0, ys, us):
    """Kalman filter and RTS smoother: (mf, Pf, mp, Pp, ll), (ms, Ps, cross)."""
    m, P, ll = m0, P0, 0.0
    mf, Pf, mp, Pp = [], [], [], []
    for k, y in enumerate(ys):
        mp.append(m)
        Pp.append(P)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        r = y - H @ m
        ll += -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(2 * np.pi * S)[1])
        m, P = m + K @ r, P - K @ S @ K.T
        mf.append(m)
        Pf.append(P)
        m, P = A @ m + B @ us[k], A @ P @ A.T + Q
    ms, Ps, cross = [mf[-1]], [Pf[-1]], []
    for k in range(len(ys) - 2, -1, -1):
        J = Pf[k] @ A.T @ np.linalg.inv(Pp[k + 1])
        cross.insert(0, Ps[0] @ J.T)
        ms.insert(0, mf[k] + J @ (ms[0] - mp[k + 1]))
        Ps.insert(0, Pf[k] + J @ (Ps[0] - Pp[k + 1]) @ J.T)
    return (mf, Pf, mp, Pp, ll), (ms, Ps, cross)


# ---------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------
N_SMALL = 25
DT = 0.05


@functools.cache  # one model object: its programs compile once for the whole module
def _linear_model():
    rng = np.random.default_rng(3)
    A = np.array([[1.0, DT, 0.0], [0.0, 0.97, DT], [0.0, -0.2, 0.9]])
    B = np.array([[0.0], [DT], [0.1]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Q = 0.01 * np.array([[1.0, 0.2, 0.0], [0.2, 1.0, 0.1], [0.0, 0.1, 0.5]])
    R = np.array([[0.05, 0.01], [0.01, 0.08]])
    m0, P0 = np.array([0.1, -0.2, 0.3]), np.diag([0.5, 0.4, 0.3])
    us = rng.normal(size=(N_SMALL, 1))
    ys = rng.normal(size=(N_SMALL, 2))
    model = jf.NonlinearGaussianSSM(
        lambda x, u: jnp.asarray(A) @ x + jnp.asarray(B) @ u,
        lambda x, u: jnp.asarray(H) @ x,
        jnp.asarray(Q), jnp.asarray(R), jnp.asarray(m0), jnp.asarray(P0),
    )  # fmt: skip
    return model, (A, B, H, Q, R, m0, P0), ys, us


class _PendulumF(eqx.Module):
    """Särkkä's pendulum (example 5.1), Euler step, with a torque input; ``g`` is a leaf (so
    a new value needs no recompilation, and gradients see it)."""

    g: jax.Array

    def __call__(self, x, u):
        return jnp.stack([x[0] + DT * x[1], x[1] - DT * self.g * jnp.sin(x[0]) + DT * u[0]])


def _h(x, u):
    """The angle's sine and the angular rate."""
    return jnp.stack([jnp.sin(x[0]), x[1]])


def _f_np(x, u, g=9.81):
    return np.array([x[0] + DT * x[1], x[1] - DT * g * np.sin(x[0]) + DT * u[0]])


def _h_np(x, u):
    return np.array([np.sin(x[0]), x[1]])


_QC = 0.5
_Q = _QC * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
_R = np.diag([0.1, 0.2])
_M0, _P0 = np.array([1.2, 0.0]), np.diag([0.3, 0.5])


def _pendulum(g=9.81, G=None, Q=_Q):
    return jf.NonlinearGaussianSSM(
        _PendulumF(jnp.asarray(g)),
        _h,
        jnp.asarray(Q),
        jnp.asarray(_R),
        jnp.asarray(_M0),
        jnp.asarray(_P0),
        G=G,
    )


def _pendulum_data():
    rng = np.random.default_rng(4)
    f_np, h_np = _f_np, _h_np
    x, ys, us = _M0.copy(), [], rng.normal(size=(N_SMALL, 1))
    for k in range(N_SMALL):
        ys.append(h_np(x, us[k]) + rng.multivariate_normal(np.zeros(2), _R))
        x = f_np(x, us[k]) + rng.multivariate_normal(np.zeros(2), _Q)
    return np.array(ys), us


LIB_RULES = {
    "unscented": (Unscented(), (1.0, 0.0, None)),
    "unscented scaled": (Unscented(alpha=0.5, beta=2.0, kappa=1.0), (0.5, 2.0, 1.0)),
    "cubature": (Cubature(), "cubature"),
    "gauss-hermite": (GaussHermite(3), "gauss-hermite"),
}


def _np_rule(name, n):
    ref = LIB_RULES[name][1]
    if isinstance(ref, tuple) and ref[2] is None:
        ref = (ref[0], ref[1], 3.0 - n)
    return lambda m, P: _np_points(ref, m, P)


def _close(a, b, tol=1e-10):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol * max(1.0, float(np.abs(b).max())))


# ---------------------------------------------------------------------------------------
# Filter and smoother
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("square_root", [False, True], ids=["standard", "square-root"])
@pytest.mark.parametrize("rule", list(LIB_RULES))
def test_on_a_linear_model_every_rule_is_the_kalman_filter_and_rts_smoother(rule, square_root):
    model, (A, B, H, Q, R, m0, P0), ys, us = _linear_model()
    r = LIB_RULES[rule][0]
    sr = jf.sigma_point_smoother(model, ys, us, r, square_root=square_root)
    (mf, Pf, mp, Pp, ll), (ms, Ps, cross) = _np_kalman(A, B, H, Q, R, m0, P0, ys, us)
    fr = sr.filter
    for got, ref in zip(fr[:4], (mf, Pf, mp, Pp), strict=True):
        _close(got, ref)
    _close(fr.log_likelihood, ll)
    _close(sr.smoothed_means, ms)
    _close(sr.smoothed_covs, Ps)
    _close(sr.smoothed_cross_covs, cross)
    # and the library's EKF / EKS, exact on this model
    es = jf.eks(model, ys, us)
    for got, ref in zip(jax.tree_util.tree_leaves(sr), jax.tree_util.tree_leaves(es), strict=True):
        _close(got, ref)
    if rule == "unscented":  # the filter alone is the smoother's forward pass
        filt = jf.sigma_point_filter(model, ys, us, r, square_root=square_root)
        for got, ref in zip(filt, fr, strict=True):
            _close(got, ref, 1e-12)


@pytest.mark.parametrize("square_root", [False, True], ids=["standard", "square-root"])
@pytest.mark.parametrize("rule", list(LIB_RULES))
def test_on_the_pendulum_every_rule_equals_the_textbook_numpy_filter_and_smoother(
    rule, square_root
):
    ys, us = _pendulum_data()
    ys[3, 0] = ys[7, 1] = np.nan  # missing components
    ys[11] = np.nan  # a missing sample
    f_np, h_np = _f_np, _h_np
    points = _np_rule(rule, 2)
    sr = jf.sigma_point_smoother(_pendulum(), ys, us, LIB_RULES[rule][0], square_root=square_root)
    ref = _np_filter(points, f_np, h_np, _Q, _R, _M0, _P0, ys, us)
    for got, want in zip(sr.filter, ref, strict=True):
        _close(got, want)
    for got, want in zip(sr[:3], _np_smoother(points, f_np, _Q, ref, us), strict=True):
        _close(got, want)
    # The nonlinearity matters here: the sigma-point filter is not the EKF.
    assert (
        np.abs(jf.ekf(_pendulum(), ys, us).filtered_means - sr.filter.filtered_means).max() > 1e-4
    )


class _NoiseMap(eqx.Module):
    """A state-dependent noise map G(x) (nx, nv) = (2, 1) with an array leaf."""

    scale: jax.Array

    def __call__(self, x):
        return jnp.stack([jnp.asarray([0.0]), self.scale * (1.0 + 0.5 * jnp.cos(x[:1]))])


def test_time_varying_R_q_scale_and_a_noise_map_match_the_numpy_filter():
    ys, us = _pendulum_data()
    rng = np.random.default_rng(5)
    qs = rng.uniform(0.5, 2.0, size=N_SMALL)
    Rs = np.array([_R * s for s in rng.uniform(0.5, 2.0, size=N_SMALL)])
    G = _NoiseMap(jnp.asarray(0.3))
    Q1 = np.array([[0.4]])
    model = _pendulum(G=G, Q=Q1)
    f_np, h_np = _f_np, _h_np
    Gnp = lambda x: np.array([[0.0], [0.3 * (1 + 0.5 * np.cos(x[0]))]])  # noqa: E731
    points = _np_rule("cubature", 2)
    ref = _np_filter(points, f_np, h_np, Q1, _R, _M0, _P0, ys, us, qs, Rs, Gnp)
    kw = dict(q_scale=qs, Rs=Rs)
    sr = jf.sigma_point_smoother(model, ys, us, Cubature(), **kw)
    for got, want in zip(sr.filter, ref, strict=True):
        _close(got, want)
    for got, want in zip(sr[:3], _np_smoother(points, f_np, Q1, ref, us, qs, Gnp), strict=True):
        _close(got, want)
    # The square-root form with a noise map of fewer columns than states (Q_x singular).
    sq = jf.sigma_point_smoother(model, ys, us, Cubature(), square_root=True, **kw)
    for got, want in zip(jax.tree_util.tree_leaves(sq), jax.tree_util.tree_leaves(sr), strict=True):
        _close(got, want)


def test_vmap_float32_and_the_online_step():
    ys, us = _pendulum_data()
    model = _pendulum()
    fr = jf.ukf(model, ys, us)
    batch = np.stack([ys, ys + 0.1, ys - 0.2])
    vm = jax.vmap(lambda y: jf.ukf(model, y, us))(batch)
    for i in range(3):
        one = jf.ukf(model, batch[i], us)
        for a, b in zip(vm, one, strict=True):
            _close(a[i], b, 1e-12)
    # float32: the model's dtype decides; finite and close to float64
    for sqrt in (False, True):
        f32 = jf.ukf(model.astype(jnp.float32), ys, us, square_root=sqrt)
        assert f32.filtered_means.dtype == jnp.float32
        assert all(bool(jnp.all(jnp.isfinite(a))) for a in f32)
        np.testing.assert_allclose(f32.filtered_means, fr.filtered_means, atol=1e-4)
        np.testing.assert_allclose(f32.log_likelihood, fr.log_likelihood, rtol=1e-4)
    s32 = jf.uks(model.astype(jnp.float32), ys, us)
    np.testing.assert_allclose(s32.smoothed_covs, jf.uks(model, ys, us).smoothed_covs, atol=1e-5)
    # online: init + step over the record is the scan
    rule = Cubature()
    fr = jf.sigma_point_filter(model, ys, us, rule)
    state = jf.filters.sigma_point_init(model, rule)
    for k in range(N_SMALL):
        state, m_f, P_f = jf.filters.sigma_point_step(model, state, ys[k], us[k], rule=rule)
        _close(m_f, fr.filtered_means[k], 1e-12)
        _close(P_f, fr.filtered_covs[k], 1e-12)
    _close(state.log_likelihood, fr.log_likelihood, 1e-12)


@pytest.mark.parametrize("square_root", [False, True], ids=["standard", "square-root"])
def test_log_likelihood_gradient_equals_central_finite_differences(square_root):
    ys, us = _pendulum_data()
    ys[5, 1] = np.nan

    base = _pendulum()

    def loglik(theta):
        model = eqx.tree_at(lambda m: (m.f.g, m.R), base, (theta[0], jnp.asarray(_R) * theta[1]))
        return jf.ukf(model, ys, us, square_root=square_root).log_likelihood

    theta = jnp.array([9.0, 1.3])
    grad = jax.grad(loglik)(theta)
    eps = 1e-5
    fd = [(loglik(theta + eps * e) - loglik(theta - eps * e)) / (2 * eps) for e in jnp.eye(2)]
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_bad_input_raises_naming_the_argument():
    ys, us = _pendulum_data()
    model = _pendulum()
    with pytest.raises(ValueError, match="rule"):
        jf.sigma_point_filter(model, ys, us, "unscented")
    with pytest.raises(ValueError, match="rule"):
        jf.sigma_point_smoother(model, ys, us, jf.filters.EKFProposal())
    with pytest.raises(ValueError, match="alpha"):
        jf.ukf(model, ys, us, alpha=0.0)
    with pytest.raises(ValueError, match="kappa"):
        jf.uks(model, ys, us, kappa=-2.0)  # n + kappa = 0
    with pytest.raises(ValueError, match="order"):
        jf.filters.GaussHermite(order=0)
    with pytest.raises(ValueError, match="ys"):
        jf.ukf(model, ys[:, :1], us)
    with pytest.raises(ValueError, match="q_scale"):
        jf.ukf(model, ys, us, q_scale=-np.ones(N_SMALL))
    with pytest.raises(ValueError, match="N >= 2"):
        jf.uks(model, ys[:1], us[:1])
    with pytest.raises(ValueError, match="rule"):
        jf.filters.sigma_point_init(model, rule=GaussHermite(1))
    # the default unscented rule (kappa = 3 - nx, beta = 0) on a model with nx > 3
    big = jf.NonlinearGaussianSSM(
        lambda x, u: x, lambda x, u: x[:1], jnp.eye(4), jnp.eye(1), jnp.zeros(4), jnp.eye(4)
    )
    with pytest.raises(ValueError, match="kappa"):
        jf.ukf(big, np.zeros((3, 1)))
    jf.ukf(big, np.zeros((3, 1)), beta=2.0)  # valid


def test_the_ukf_scan_runs_as_one_kernel_on_cpu():
    from test_fast_path import N, _events_executed

    if jax.default_backend() != "cpu":
        pytest.skip("the fast path is an XLA:CPU one")
    m1 = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), 5e-4)
    fn = jax.jit(lambda y, u: jf.ukf(m1, y, u, kappa=0.0).filtered_means)
    events = _events_executed(fn, jnp.zeros((N, m1.ny)), jnp.zeros((N, 2)))
    if jf._xla.fast_path_enabled():
        assert events < N // 2, f"{events} thunks executed over {N} steps"
    else:
        assert events >= N, f"{events} thunks executed over {N} steps"
