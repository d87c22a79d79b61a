r"""Sigma-point (Gaussian-assumed density) filter and RTS smoother for any
:class:`~jaxfusion.NonlinearGaussianSSM`: a pure step, a ``lax.scan`` driver, the online API.

The time indexing is the EKF's (:mod:`jaxfusion.filters._ekf`): for ``k = 0 .. N-1``, update the
prior of ``x_k`` with ``y_k``, then predict ``x_{k+1}`` with ``u_k``.  Each of the two steps is a
statistical linearisation by the sigma points of a rule
(:func:`~jaxfusion.filters.statistical_linearisation`, :mod:`._sigma_rules`):

1. *update*, points :math:`X_i` of :math:`N(m_{k|k-1}, P_{k|k-1})`, :math:`Y_i = h(X_i, u_k)`:
   :math:`\bar y, S_y, C` as in :mod:`._sigma_rules`, :math:`S = S_y + R_k`,
   :math:`K = C S^{-1}`, :math:`m_{k|k} = m + K (y_k - \bar y)`,
   :math:`P_{k|k} = P - K S K^\top` -- evaluated as the EKF's masked Joseph-form update
   (:func:`~._core.linear_gaussian_update`) of the linearisation :math:`H = A = C^\top P^{-1}`,
   :math:`H P = C^\top`, with :math:`R + \Omega` as the noise, which is the same update
   (:math:`A P A^\top + R + \Omega = S`) and shares its handling of missing components and of
   the log-likelihood :math:`\log N(y_k; \bar y, S)`;
2. *predict*, points of :math:`N(m_{k|k}, P_{k|k})`, :math:`X'_i = f(X_i, u_k)`:
   :math:`m_{k+1|k} = \sum_i w^m_i X'_i`,
   :math:`P_{k+1|k} = \sum_i w^c_i (X'_i - m_{k+1|k})(\cdot)^\top + Q_{x,k}`.

How the process noise enters: additively, :math:`Q_{x,k} = G(m_{k|k}) (s_k Q) G(m_{k|k})^\top`
at the filtered mean (``_core.process_cov``), exactly as in the EKF.  So the
two filters differ only in how ``f`` and ``h`` are linearised (on a linear model with any noise
map both are the Kalman filter), and the noise map's own ``process_cov`` hook serves; the
sigma-point expectation :math:`E[G(x) Q G(x)^\top]` would differ from it only through the
curvature of ``G`` over the posterior's spread (second order), at ``p`` times the cost.

Smoother (unscented RTS, Särkkä 2008): with the cross-covariance
:math:`D_k = \sum_i w^c_i (X_i - m_{k|k})(X'_i - m_{k+1|k})^\top` of the prediction,
:math:`J_k = D_k P_{k+1|k}^{-1}`; this is the extended RTS recursion
(:mod:`jaxfusion.filters._eks`) with the statistical linearisation :math:`F_k = D_k^\top
P_{k|k}^{-1}` of ``f`` in place of its Jacobian (then :math:`P_{k|k} F_k^\top = D_k`, and
:math:`P_{k+1|k} = F_k P_{k|k} F_k^\top + \Omega_k + Q_{x,k}`), which is what runs.

Square-root form (``square_root=True``): the carry holds the Cholesky factor of the covariance
(:math:`P = L L^\top`) and every covariance is formed as a factor with
:func:`jaxfusion._linalg.tria`: for the constant factor :math:`M = B B^\top` of the rule's
weights (:mod:`._sigma_rules`; a negative central weight needs no downdate), the weighted
deviations of a set of points :math:`Z` have the factor :math:`Z^\top B`, so that
:math:`P_{k+1|k}` has the factor ``tria([X'^T B, G(m) sqrt(s Q)])`` and the update is the
triangularisation of the joint factor of :math:`(y, x)`.  It computes the same quantities
(equal to rounding in float64) with the conditioning of the factors.

Precision and transforms: the working dtype is the model's; jitted internally, safe under
``jit``, ``vmap`` and ``grad`` (the step is rematerialised in reverse mode, like the EKF's).
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import tria
from .._types import Array, Float
from ..ssm import FilterResult, NonlinearGaussianSSM, SmootherResult
from . import _batched as bl
from ._core import _LOG_2PI, _symmetrise, linear_gaussian_update, process_cov
from ._ekf import EKFState, _advance, _forward, _init, _step_args
from ._eks import _smooth
from ._inputs import check_model, check_output_shapes, prepare, working_dtype
from ._sigma_rules import (
    SigmaPointRule,
    Unscented,
    _cholesky,
    _linearise,
    _moments,
    _points_from_factor,
    _propagate,
    _unit_points,
    _weighted_mean,
)

_UNSCENTED = Unscented()  # the default rule (rules are immutable)

__all__ = [
    "sigma_point_filter",
    "sigma_point_init",
    "sigma_point_smoother",
    "sigma_point_step",
    "ukf",
    "uks",
]


# ---------------------------------------------------------------------------------------
# The step (standard form)
# ---------------------------------------------------------------------------------------
def _update(points, m, P, y, h, u, R):
    """Sigma-point measurement update (module docstring, 1): ``(m_post, P_post, log_lik)``."""
    xi, wm, wc = points
    L, entries = _cholesky(P)
    A, _, Omega, (ybar, Sy, C) = _linearise(h, m, L, entries, xi, wm, wc, u)
    S = _symmetrise(Sy + R)
    return linear_gaussian_update(m, P, y, ybar, A, C.T, S, R + Omega)


def _predict(points, m, P, f, u, Qx, linearise: bool = False):
    """Sigma-point time update (module docstring, 2): ``(m_pred, P_pred, F, Omega)`` with
    ``F, Omega`` the statistical linearisation of ``f`` (for the smoother) if ``linearise``,
    else ``None`` (not computed: XLA does not remove them from the one-kernel scan)."""
    xi, wm, wc = points
    L, entries = _cholesky(P)
    if linearise:
        F, _, Omega, (m_p, Sx, _) = _linearise(f, m, L, entries, xi, wm, wc, u)
    else:
        F = Omega = None
        m_p, Sx, _ = _moments(f, _points_from_factor(xi, m, L), m, wm, wc, u, cross=False)
    return m_p, _symmetrise(Sx + Qx), F, Omega


def _step(points, model, state: EKFState, inputs, keep_F: bool = False):
    """One sigma-point step, the EKF's :func:`~._ekf._step` with the sigma-point update and
    prediction; with ``keep_F`` also ``(F_k, Omega_k)``."""
    y, u, q_scale, R = inputs
    dtype = state.mean.dtype
    points = (points[0], *(jnp.asarray(a, dtype) for a in points[1:]))  # xi stays NumPy
    u = jnp.zeros((0,), dtype) if u is None else u
    R = model.R if R is None else R
    m_f, P_f, ll = _update(points, state.mean, state.cov, y, model.h, u, R)
    Qx = process_cov(model.G, m_f, model.Q, 1.0 if q_scale is None else q_scale)
    m_p, P_p, F, Omega = _predict(points, m_f, P_f, model.f, u, Qx, keep_F)
    new, outs = _advance(state, dtype, m_p, P_p, ll, m_f, P_f)
    return new, (outs + ((F, Omega),) if keep_F else outs)


# ---------------------------------------------------------------------------------------
# The step (square-root form)
# ---------------------------------------------------------------------------------------
def _weight_factor(points) -> np.ndarray:
    """A factor of the rule's weighted outer products for centred points, NumPy, once per
    rule: ``sum_i wc_i d_i d_i^T = (d^T W)(d^T W)^T`` for ``d_i = Z_i - sum_j wm_j Z_j``.

    Nonnegative weights: ``W = sqrt(wc)`` (a vector, applied elementwise).  Otherwise the
    matrix ``W = U V sqrt(Lambda)`` with ``U`` an orthonormal basis of ``wm^perp`` (where the
    centred points' weights live, see :class:`~jaxfusion.filters.SigmaPointRule`) and
    ``U^T diag(wc) U = V Lambda V^T``, positive semidefinite by the rule's check; formed on
    that basis, not from ``M``, which a small ``alpha`` would fill with cancelling terms."""
    _, wm, wc = points
    if np.all(wc >= 0):
        return np.sqrt(wc)
    U = np.linalg.qr(wm[:, None], mode="complete")[0][:, 1:]
    lam, V = np.linalg.eigh((U * wc[:, None]).T @ U)
    keep = lam > 1e-12 * np.abs(lam).max()
    return (U @ V[:, keep]) * np.sqrt(lam[keep])[None, :]


def _deviations(W, Z, zbar):
    """``(Z - zbar)^T W`` ``(k, r)`` for points ``Z (p, k)`` (:func:`_weight_factor`)."""
    d = Z - zbar[None, :]
    return (d * W[:, None]).T if W.ndim == 1 else d.T @ W


def _noise_factor(model, m, q_scale):
    """A factor ``(nx, nv)`` of ``Qx = G(m) (s Q) G(m)^T``: ``G(m) sqrt(s) chol(Q)``."""
    LQ = jnp.linalg.cholesky(model.Q) * jnp.sqrt(1.0 if q_scale is None else q_scale)
    return LQ if model.G is None else jnp.asarray(model.G(m)) @ LQ


def _sqrt_update(points, B, m, L, y, h, u, R):
    """Square-root update: ``(m_post, L_post, log_lik)``; the joint factor of ``(y, x)``,
    ``tria([[Y^T B, chol R], [X^T B, 0]]) = [[L_S, 0], [K L_S, L_post]]``."""
    xi, wm, _ = points
    ny, nx = R.shape[0], m.shape[0]
    observed = ~jnp.isnan(y)
    o = observed.astype(m.dtype)
    X = _points_from_factor(xi, m, L)
    Y = _propagate(h, X, u)
    ybar = _weighted_mean(wm, Y)
    r = jnp.where(observed, jnp.where(observed, y, 0) - ybar, 0)
    # Missing components as in measurement_update: rows of the y-block zeroed, S_ii = 1.
    Rm = R * (o[:, None] * o[None, :]) + jnp.diag(1 - o)
    dY = _deviations(B, Y, ybar) * o[:, None]
    top = jnp.concatenate([dY, jnp.linalg.cholesky(Rm)], axis=1)
    dX = _deviations(B, X, _weighted_mean(wm, X))  # centred as the factor assumes (= m)
    bottom = jnp.concatenate([dX, jnp.zeros((nx, ny), m.dtype)], axis=1)
    T = tria(jnp.concatenate([top, bottom], axis=0))
    LS, KLS, L_post = T[:ny, :ny], T[ny:, :ny], T[ny:, ny:]
    z = jax.scipy.linalg.solve_triangular(LS, r, lower=True)  # L_S^{-1} r
    m_post = m + KLS @ z  # K r = (K L_S)(L_S^{-1} r)
    log_lik = -0.5 * jnp.sum(z * z) - jnp.sum(jnp.log(jnp.diagonal(LS)))
    return m_post, L_post, log_lik - 0.5 * _LOG_2PI * jnp.sum(o)


def _sqrt_predict(points, B, m, L, f, u, LQx):
    """Square-root prediction: ``(m_pred, L_pred)``, ``L_pred = tria([X'^T B, LQx])``."""
    xi, wm, _ = points
    X = _points_from_factor(xi, m, L)
    Xp = _propagate(f, X, u)
    m_p = _weighted_mean(wm, Xp)
    return m_p, tria(jnp.concatenate([_deviations(B, Xp, m_p), LQx], axis=1))


def _sqrt_step(points, model, state: EKFState, inputs):
    """:func:`_step` in square-root form: ``state.cov`` holds the Cholesky factor; the outputs
    are factors too."""
    y, u, q_scale, R = inputs
    dtype = state.mean.dtype
    B = jnp.asarray(_weight_factor(points), dtype)
    points = (points[0], *(jnp.asarray(a, dtype) for a in points[1:]))
    u = jnp.zeros((0,), dtype) if u is None else u
    R = model.R if R is None else R
    m_f, L_f, ll = _sqrt_update(points, B, state.mean, state.cov, y, model.h, u, R)
    m_p, L_p = _sqrt_predict(points, B, m_f, L_f, model.f, u, _noise_factor(model, m_f, q_scale))
    return _advance(state, dtype, m_p, L_p, ll, m_f, L_f)


def _sqrt_smooth(model, points, fr, us, q_scale) -> tuple:
    """Square-root unscented RTS backward pass over factors: ``(m^s, L^s, J^T)``, with
    ``L^s_k = tria([(X - m_f)^T B - J (X' - m_p)^T B, J G sqrt(sQ), J L^s_{k+1}])``."""
    dtype = fr.filtered_means.dtype
    B = jnp.asarray(_weight_factor(points), dtype)
    points = (points[0], *(jnp.asarray(a, dtype) for a in points[1:]))
    N = fr.filtered_means.shape[0]
    last = (fr.filtered_means[-1], fr.filtered_covs[-1])

    def step(carry, k):
        ms_next, Ls_next = carry
        m_f, L_f = fr.filtered_means[k], fr.filtered_covs[k]
        m_pn, L_pn = fr.predicted_means[k + 1], fr.predicted_covs[k + 1]
        u = jnp.zeros((0,), m_f.dtype) if us is None else us[k]
        q = None if q_scale is None else q_scale[k]
        X = _points_from_factor(points[0], m_f, L_f)
        Xp = _propagate(model.f, X, u)
        # Centred on the points' own weighted means (what the factor assumes); equal to
        # m_{k|k}, m_{k+1|k} of the forward pass up to rounding.
        dX = _deviations(B, X, _weighted_mean(points[1], X))
        dXp = _deviations(B, Xp, _weighted_mean(points[1], Xp))
        D = dX @ dXp.T  # Cov(x_k, x_{k+1}) = sum wc (X - m_f)(X' - m_p)^T
        # J^T = P_{k+1|k}^{-1} D^T by two triangular solves with L_{k+1|k}.
        W = jax.scipy.linalg.solve_triangular(L_pn, D.T, lower=True)
        Jt = jax.scipy.linalg.solve_triangular(L_pn, W, lower=True, trans="T")
        J = Jt.T
        m_s = m_f + J @ (ms_next - m_pn)
        L_s = tria(
            jnp.concatenate([dX - J @ dXp, J @ _noise_factor(model, m_f, q), J @ Ls_next], axis=1)
        )
        return (m_s, L_s), (m_s, L_s, Jt)

    _, (ms, Ls, Jts) = jax.lax.scan(step, last, jnp.arange(N - 1), reverse=True)
    return (
        jnp.concatenate([ms, last[0][None]], axis=0),
        jnp.concatenate([Ls, last[1][None]], axis=0),
        Jts,
    )


def _covs(Ls):
    """``L L^T`` for a stack of factors."""
    return bl.mm(Ls, jnp.swapaxes(Ls, -1, -2))


def _sqrt_init(model) -> EKFState:
    s = _init(model)
    return s._replace(cov=jnp.linalg.cholesky(s.cov))


# ---------------------------------------------------------------------------------------
# Drivers
# ---------------------------------------------------------------------------------------
def _sqrt_forward(model, points, ys, us, q_scale, Rs) -> FilterResult:
    """The square-root scan; the result holds factors in place of covariances."""
    N = ys.shape[0]
    check_output_shapes(model, model.m0, jnp.zeros((0,), model.m0.dtype) if us is None else us[0])
    step = jax.checkpoint(partial(_sqrt_step, points, model), prevent_cse=False)
    final, outs = jax.lax.scan(step, _sqrt_init(model), (ys, us, q_scale, Rs), length=N)
    return FilterResult(*outs, final.log_likelihood)


def _with_covs(fr: FilterResult) -> FilterResult:
    return fr._replace(
        filtered_covs=_covs(fr.filtered_covs), predicted_covs=_covs(fr.predicted_covs)
    )


@eqx.filter_jit
def _filter_jit(model, rule, ys, us, q_scale, Rs, square_root) -> FilterResult:
    model = model.astype(working_dtype(model))
    points = _unit_points(rule, model.nx)
    if square_root:
        return _with_covs(_sqrt_forward(model, points, ys, us, q_scale, Rs))
    return _forward(model, ys, us, q_scale, Rs, step_fn=partial(_step, points))


@eqx.filter_jit
def _smoother_jit(model, rule, ys, us, q_scale, Rs, square_root) -> SmootherResult:
    model = model.astype(working_dtype(model))
    points = _unit_points(rule, model.nx)
    if square_root:
        fr = _sqrt_forward(model, points, ys, us, q_scale, Rs)
        ms, Ls, Jts = _sqrt_smooth(model, points, fr, us, q_scale)
        Ps = _covs(Ls)
        return SmootherResult(ms, Ps, bl.mm(Ps[1:], Jts), fr.log_likelihood, _with_covs(fr))
    fr, (Fs, Omegas) = _forward(
        model, ys, us, q_scale, Rs, keep_F=True, step_fn=partial(_step, points)
    )
    # In float64 the RTS recursion needs no Omega (see jaxfusion.filters._eks).
    return _smooth(model, fr, Fs, us, q_scale, None if ys.dtype == jnp.float64 else Omegas)


def _check_rule(rule, model):
    _unit_points(rule, model.nx)  # ValueError naming rule (or kappa) before tracing
    return rule


# ---------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------
def sigma_point_filter(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    rule: SigmaPointRule = _UNSCENTED,
    *,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> FilterResult:
    """Sigma-point Kalman filter over ``N`` samples (module docstring): the update with
    ``y_k``, then the prediction with ``u_k``, each by the sigma points of ``rule``.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 1``; ``NaN`` entries are missing (component by
            component, as in :func:`~jaxfusion.filters.ekf`).
        us: inputs ``(N, nu)`` or ``None``.
        rule: :class:`~jaxfusion.filters.Unscented` (default), :class:`~jaxfusion.filters.Cubature`,
            :class:`~jaxfusion.filters.GaussHermite` or any
            :class:`~jaxfusion.filters.SigmaPointRule`.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances (replace ``R``).
        square_root: propagate Cholesky factors (``tria`` of the weighted deviations of the
            points, never refactorising a covariance); the result holds covariances either
            way.  Needs ``Q`` positive definite.  It does not make float32 safe where the
            points' offsets are near the state's rounding level (model 1's encoder
            directions): see ``benchmarks/results/sigma_points.md``.

    Returns:
        :class:`~jaxfusion.FilterResult`, as :func:`~jaxfusion.filters.ekf`; the
        log-likelihood is :math:`\\sum_k \\log N(y_k; \\bar y_k, S_k)` over observed components.

    Raises:
        ValueError: naming the argument: as :func:`~jaxfusion.filters.ekf`, and for an unknown
            ``rule`` or one whose weights fail the criterion of
            :class:`~jaxfusion.filters.SigmaPointRule` (``kappa`` for
            :class:`~jaxfusion.filters.Unscented`).

    Each update and prediction is a statistical linearisation by the rule's points
    (:func:`~jaxfusion.filters.statistical_linearisation`); the update is the EKF's masked
    Joseph-form update of that linearisation (its error covariance added to ``R``), which is
    the textbook :math:`P - K S K^\top`.  Process noise enters additively, as in the EKF:
    :math:`Q_{x,k} = G(m_{k|k}) (s_k Q) G(m_{k|k})^\top` at the filtered mean, so that on a
    linear model every rule is the Kalman filter and the filters differ from the EKF only in
    how ``f`` and ``h`` are linearised.  Jitted internally; safe under ``jit``, ``vmap`` and
    ``grad``; the standard form's scan compiles as one kernel on a CPU.
    """
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs)
    rule = _check_rule(rule, model)
    return _filter_jit(model, rule, ys, us, q_scale, Rs, bool(square_root))


def sigma_point_smoother(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    rule: SigmaPointRule = _UNSCENTED,
    *,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> SmootherResult:
    r"""Sigma-point RTS smoother: forward :func:`sigma_point_filter`, then the unscented
    RTS recursion with :math:`J_k = D_k P_{k+1|k}^{-1}`,
    :math:`D_k = \sum_i w^c_i (X_i - m_{k|k})(X'_i - m_{k+1|k})^\top` (the points of
    :math:`N(m_{k|k}, P_{k|k})` and their images under ``f``), run as the extended RTS
    recursion of :func:`~jaxfusion.filters.eks` with the statistical linearisation of ``f``.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 2``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None``.
        rule: a :class:`~jaxfusion.filters.SigmaPointRule` (default ``Unscented()``).
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.
        square_root: propagate Cholesky factors forward and backward.

    Returns:
        :class:`~jaxfusion.SmootherResult` as :func:`~jaxfusion.filters.eks`:
        ``smoothed_cross_covs[k] = Cov(x_{k+1}, x_k | all y) = P^s_{k+1} J_k^T``.

    Raises:
        ValueError: as :func:`sigma_point_filter`, and for ``N < 2``.
    """
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs, min_len=2)
    rule = _check_rule(rule, model)
    return _smoother_jit(model, rule, ys, us, q_scale, Rs, bool(square_root))


def ukf(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    alpha: float = 1.0,
    beta: float = 0.0,
    kappa: float | None = None,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> FilterResult:
    """Unscented Kalman filter: :func:`sigma_point_filter` with ``Unscented(alpha, beta,
    kappa)`` (``kappa=None`` means ``3 - nx``, rejected for ``nx > 3`` with ``beta = 0``: see
    :class:`~jaxfusion.filters.Unscented`)."""
    rule = Unscented(alpha, beta, kappa)
    return sigma_point_filter(model, ys, us, rule, q_scale=q_scale, Rs=Rs, square_root=square_root)


def uks(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    alpha: float = 1.0,
    beta: float = 0.0,
    kappa: float | None = None,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> SmootherResult:
    """Unscented RTS smoother: :func:`sigma_point_smoother` with ``Unscented(alpha, beta,
    kappa)``."""
    rule = Unscented(alpha, beta, kappa)
    return sigma_point_smoother(
        model, ys, us, rule, q_scale=q_scale, Rs=Rs, square_root=square_root
    )


def sigma_point_init(model: NonlinearGaussianSSM, rule: SigmaPointRule = _UNSCENTED) -> EKFState:
    """Initial online state (an :class:`~jaxfusion.filters.EKFState`): the prior ``N(m0, P0)``
    of ``x_0``.  Validates the model and the rule (``ValueError`` naming the argument)."""
    model = check_model(model)
    _check_rule(rule, model)
    return _init(model.astype(working_dtype(model)))


@eqx.filter_jit
def _online_step_jit(model, rule, state, y, u, q_scale, R):
    model, state, y, u, q_scale, R = _step_args(model, state, y, u, q_scale, R)
    points = _unit_points(rule, model.nx)
    new, (m_f, P_f, _, _) = _step(points, model, state, (y, u, q_scale, R))
    return new, m_f, P_f


def sigma_point_step(
    model: NonlinearGaussianSSM,
    state: EKFState,
    y: Float[Array, " ny"],
    u: Float[Array, " nu"] | None = None,
    *,
    rule: SigmaPointRule = _UNSCENTED,
    q_scale: Float[Array, ""] | None = None,
    R: Float[Array, "ny ny"] | None = None,
) -> tuple[EKFState, Float[Array, " nx"], Float[Array, "nx nx"]]:
    """One online sigma-point step (jitted; the step :func:`sigma_point_filter` scans), as
    :func:`~jaxfusion.filters.ekf_step`: ``(new_state, filtered_mean, filtered_cov)``."""
    _check_rule(rule, model)
    return _online_step_jit(model, rule, state, y, u, q_scale, R)
