r"""Iterated posterior-linearisation smoother (IPLS; García-Fernández, Svensson, Särkkä 2017).

Pass 1 is the sigma-point RTS smoother of the rule
(:func:`~jaxfusion.filters.sigma_point_smoother`).  Pass ``j + 1`` statistically linearises
``f`` and ``h`` with the rule's sigma points around pass ``j``'s smoothed posterior
``N(m^s_k, P^s_k)`` (:func:`~jaxfusion.filters.statistical_linearisation`),

.. math::

    f(x, u_k) \approx A_k x + b_k + e^f_k, \quad e^f_k \sim N(0, \Omega^f_k), \qquad
    h(x, u_k) \approx C_k x + d_k + e^h_k, \quad e^h_k \sim N(0, \Omega^h_k),

and runs the Kalman filter and RTS smoother of that affine model with the linearisation errors
added to the noises, :math:`Q_{x,k} + \Omega^f_k` and :math:`R_k + \Omega^h_k` (the EKF's update
and prediction, :func:`~jaxfusion.filters.measurement_update` / :func:`~jaxfusion.filters.predict`,
on the affine functions; the EKS's backward pass).  The process noise enters as in the EKF and
the sigma-point filter: ``Q_x = G(m_{k|k}) (s_k Q) G(m_{k|k})^T``.

A fixed point is a trajectory of posteriors each of which linearises to itself.  Derivatives
are those of the fixed point of the means and covariances, by the implicit-function theorem,
as for :func:`~jaxfusion.filters.ieks` (module docstring of :mod:`jaxfusion.filters._iterated`).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import equinox as eqx
import jax.numpy as jnp

from .._checks import check_count
from .._types import Array, Float
from ..ssm import NonlinearGaussianSSM, SmootherResult
from ._core import _symmetrise, measurement_update, predict, process_cov
from ._ekf import EKFState, _forward
from ._eks import _smooth
from ._inputs import prepare, working_dtype
from ._iterated import _fixed_point, _Tangent
from ._sigma_point import _UNSCENTED, _check_rule, _smoother_jit
from ._sigma_rules import SigmaPointRule, statistical_linearisation

__all__ = ["ipls"]


class _Stripped(eqx.Module):
    """``fn`` called with ``(x, [u | m | vec P])``: the input ``u`` only reaches ``fn`` (the
    posterior to linearise around rides along in the input of the scan)."""

    fn: Any
    nx: int = eqx.field(static=True)
    u_dtype: Any = eqx.field(static=True)

    def split(self, up):
        nx = self.nx
        u, m, P = up[: -nx - nx * nx], up[-nx - nx * nx : -nx * nx], up[-nx * nx :]
        return u.astype(self.u_dtype), m, P.reshape(nx, nx)

    def __call__(self, x, up):
        return self.fn(x, self.split(up)[0])


def _step(rule, model, state: EKFState, inputs, keep_F: bool = False):
    """One step of the affine Kalman filter of the posterior linearisation (module docstring);
    with ``keep_F`` also ``(A_k, Omega^f_k)`` for the backward pass."""
    y, up, q_scale, R = inputs
    u, m_s, P_s = model.f.split(up)
    R = model.R if R is None else R
    C, d, Om_h = statistical_linearisation(model.h.fn, m_s, P_s, rule, u)
    A, b, Om_f = statistical_linearisation(model.f.fn, m_s, P_s, rule, u)
    zero = jnp.zeros_like(m_s)
    h_lin, f_lin = _Tangent(d, C, zero), _Tangent(b, A, zero)  # x -> C x + d, A x + b
    m_f, P_f, ll = measurement_update(state.mean, state.cov, y, h_lin, u, R + Om_h)
    Qx = process_cov(model.G, m_f, model.Q, 1.0 if q_scale is None else q_scale) + Om_f
    m_p, P_p, F = predict(m_f, P_f, f_lin, u, Qx)
    new = EKFState(m_p, P_p, state.log_likelihood + ll, state.step + 1)
    outs = (m_f, _symmetrise(P_f), state.mean, state.cov)
    return new, (outs + ((F, Om_f),) if keep_F else outs)


def _linearised_pass(model, rule, ys, us, q_scale, Rs, posterior) -> SmootherResult:
    """One IPLS pass around the smoothed ``posterior = (means (N, nx), covs (N, nx, nx))``."""
    ms, Ps = posterior
    N, nx = ms.shape
    u_dtype = ms.dtype if us is None else us.dtype
    parts = ([] if us is None else [us.astype(ms.dtype)]) + [ms, Ps.reshape(N, nx * nx)]
    up = jnp.concatenate(parts, axis=1)
    lin = eqx.tree_at(
        lambda m: (m.f, m.h),
        model,
        (_Stripped(model.f, nx, u_dtype), _Stripped(model.h, nx, u_dtype)),
    )
    fr, (Fs, Omegas) = _forward(lin, ys, up, q_scale, Rs, keep_F=True, step_fn=partial(_step, rule))
    # In float64 the RTS recursion needs no Omega (jaxfusion.filters._eks).
    return _smooth(lin, fr, Fs, up, q_scale, None if ms.dtype == jnp.float64 else Omegas)


@eqx.filter_jit
def _ipls_jit(model, rule, ys, us, q_scale, Rs, todo) -> SmootherResult:
    model = model.astype(working_dtype(model))
    first = _smoother_jit(model, rule, ys, us, q_scale, Rs, False)

    def T(posterior):
        sr = _linearised_pass(model, rule, ys, us, q_scale, Rs, posterior)
        return sr.smoothed_means, sr.smoothed_covs

    posterior = _fixed_point(T, T, (first.smoothed_means, first.smoothed_covs), todo)
    return _linearised_pass(model, rule, ys, us, q_scale, Rs, posterior)


def ipls(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    rule: SigmaPointRule = _UNSCENTED,
    *,
    num_iter: int = 10,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
) -> SmootherResult:
    r"""Iterated posterior-linearisation smoother (module docstring of
    :mod:`jaxfusion.filters._ipls`).

    Pass 1 is :func:`~jaxfusion.filters.sigma_point_smoother` with ``rule`` (so ``num_iter =
    1`` equals it); each later pass statistically linearises ``f`` and ``h`` around the previous
    pass's smoothed posteriors, the linearisation errors added to the noises, and runs the
    affine Kalman filter and RTS smoother.  The result is pass ``num_iter``.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 2``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None``.
        rule: :class:`~jaxfusion.filters.Unscented` (default),
            :class:`~jaxfusion.filters.Cubature`, :class:`~jaxfusion.filters.GaussHermite`.
        num_iter: number of passes, an integer ``>= 1``.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.

    Returns:
        :class:`~jaxfusion.SmootherResult` of the last pass (its log-likelihood that of the
        affine model's Kalman filter, that filter in ``.filter``).

    Raises:
        ValueError: as :func:`~jaxfusion.filters.sigma_point_smoother`, and for ``num_iter``
            not an integer ``>= 1``.

    Derivatives: those of the fixed point (implicit-function theorem), exact at convergence;
    memory does not grow with ``num_iter``.
    """
    num_iter = check_count("num_iter", num_iter, 1)
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs, min_len=2)
    rule = _check_rule(rule, model)
    if num_iter == 1:
        return _smoother_jit(model, rule, ys, us, q_scale, Rs, False)
    return _ipls_jit(model, rule, ys, us, q_scale, Rs, jnp.asarray(num_iter - 2, jnp.int32))
