r"""Extended Rauch–Tung–Striebel smoother: a forward EKF, then a backward ``lax.scan``.

With the forward pass giving ``N(m_{k|k}, P_{k|k})``, the predictions
``N(m_{k+1|k}, P_{k+1|k})`` and ``F_k = df/dx`` at ``m_{k|k}`` (kept from the forward pass, not
recomputed), the backward recursion for ``k = N-2 .. 0`` is

.. math::

    J_k &= P_{k|k} F_k^\top P_{k+1|k}^{-1}
          \quad\text{(Cholesky solve, no inverse)}, \\
    m^s_k &= m_{k|k} + J_k (m^s_{k+1} - m_{k+1|k}), \\
    P^s_k &= (I - J_k F_k) P_{k|k} (I - J_k F_k)^\top + J_k (Q_{x,k} + P^s_{k+1}) J_k^\top, \\
    \operatorname{Cov}(x_{k+1}, x_k \mid y_{0:N-1}) &= P^s_{k+1} J_k^\top ,

with :math:`Q_{x,k} = G(m_{k|k}) (s_k Q) G(m_{k|k})^\top`.  The covariance recursion is the
usual :math:`P_{k|k} + J_k (P^s_{k+1} - P_{k+1|k}) J_k^\top` rewritten (using
:math:`P_{k+1|k} = F_k P_{k|k} F_k^\top + Q_{x,k}`) as a sum of positive semidefinite terms, so
it cannot lose definiteness to cancellation in float32.

Structure (speed): only the two recursions are sequential.  Everything that depends on the
forward pass alone — ``F_k`` (recomputed at ``m_{k|k}``, batched), the gains ``J_k`` with
their Cholesky solves, ``B_k = (I - J_k F_k) P_{k|k} (I - J_k F_k)^T + J_k Q_{x,k} J_k^T`` and,
afterwards, the cross-covariances — is computed for all ``k`` at once with the batched small
linear algebra of :mod:`._batched`; the backward scans then only do
``P^s_k = B_k + J_k P^s_{k+1} J_k^T`` and ``m^s_k = m_{k|k} + J_k (m^s_{k+1} - m_{k+1|k})``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._types import Array, Float
from ..ssm import NonlinearGaussianSSM, SmootherResult
from . import _batched as bl
from ._core import _mm, _symmetrise, value_and_jacobian
from .ekf import _dtype, _forward, _prepare

__all__ = ["eks"]


def _gains(model: NonlinearGaussianSSM, m_f, P_f, P_pn, us, q_scale):
    """The parts of the RTS steps ``k = 0 .. N-2`` that do not depend on the future, for all
    ``k`` at once (batched, :mod:`._batched`): the Jacobians ``F_k`` at ``m_{k|k}`` (the same
    as the forward pass's), the gains ``J_k`` and
    ``B_k = (I - J_k F_k) P_{k|k} (I - J_k F_k)^T + J_k Q_{x,k} J_k^T``, each ``(N-1, nx, nx)``.
    """
    nx = m_f.shape[-1]
    if us is None:
        us = jnp.zeros((m_f.shape[0], 0), m_f.dtype)
    F = jax.vmap(lambda m, u: value_and_jacobian(model.f, m, u)[1])(m_f, us).astype(P_f.dtype)
    if model.G is None:
        Qx = model.Q
    else:
        G = jax.vmap(model.noise_map)(m_f)
        Qx = bl.mm(bl.mm(G, model.Q), bl.mT(G))
    if q_scale is not None:
        Qx = Qx * q_scale[:, None, None]
    Jt = bl.cho_solve(P_pn, bl.mm(F, P_f))  # J_k^T = P_{k+1|k}^{-1} F_k P_{k|k}
    J = bl.mT(Jt)
    A = jnp.eye(nx, dtype=P_f.dtype) - bl.mm(J, F)
    B = bl.mm(bl.mm(A, P_f), bl.mT(A)) + bl.mm(bl.mm(J, Qx), Jt)
    return J, B


def _cov_step(Ps_next, inputs):
    """``P^s_k = B_k + J_k P^s_{k+1} J_k^T`` (symmetrised)."""
    J, B = inputs
    P_s = _symmetrise(B + _mm(_mm(J, Ps_next), J.T))
    return P_s, P_s


def _mean_step(ms_next, inputs):
    """``m^s_k = m_{k|k} + J_k (m^s_{k+1} - m_{k+1|k})``."""
    m_f, m_pn, J = inputs
    m_s = m_f + _mm(J, ms_next - m_pn)
    return m_s, m_s


@eqx.filter_jit
def _eks_jit(model, ys, us, q_scale, Rs) -> SmootherResult:
    model = model.astype(_dtype(model))
    fr = _forward(model, ys, us, q_scale, Rs)
    # Everything of the backward recursion that depends only on the forward pass (F_k, the
    # gains J_k with their Cholesky solves, and the future-independent part B_k of P^s_k) is
    # computed for all k at once, batched; the sequential scans are left with a few products.
    # (F_k is recomputed rather than kept from the forward scan: an extra output of that loop
    # alone makes XLA:CPU run its body's kernels concurrently, measured ~5x slower.)
    Js, Bs = _gains(
        model,
        fr.filtered_means[:-1],
        fr.filtered_covs[:-1],
        fr.predicted_covs[1:],
        None if us is None else us[:-1],
        None if q_scale is None else q_scale[:-1],
    )
    last = (fr.filtered_means[-1], fr.filtered_covs[-1])
    # Two scans, not one: the covariance and mean recursions are independent of each other,
    # and in one loop body XLA:CPU would run them concurrently on its thread pool (for kernels
    # this small the hand-off costs more than it saves; measured 3x).
    _, Ps = jax.lax.scan(_cov_step, last[1], (Js, Bs), reverse=True)
    xs = (fr.filtered_means[:-1], fr.predicted_means[1:], Js)
    _, ms = jax.lax.scan(_mean_step, last[0], xs, reverse=True)
    ms = jnp.concatenate([ms, last[0][None]], axis=0)
    Ps = jnp.concatenate([Ps, last[1][None]], axis=0)
    cross = bl.mm(Ps[1:], bl.mT(Js))  # P^s_{k+1} J_k^T
    return SmootherResult(ms, Ps, cross, fr.log_likelihood, fr)


def eks(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
) -> SmootherResult:
    """Extended RTS smoother (forward :func:`~jaxfusion.filters.ekf`, backward RTS pass).

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 2``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None``.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.

    Returns:
        :class:`~jaxfusion.SmootherResult`: ``smoothed_means (N, nx)``, ``smoothed_covs
        (N, nx, nx)``, ``smoothed_cross_covs (N-1, nx, nx)`` (entry ``k`` is
        ``Cov(x_{k+1}, x_k | all y) = P^s_{k+1} J_k^T``), the forward filter's
        ``log_likelihood`` and the forward :class:`~jaxfusion.FilterResult` in ``.filter``.

    Raises:
        ValueError: as :func:`~jaxfusion.filters.ekf`, and for ``N < 2``.

    The one-step predicted covariances must be positive definite (they are whenever ``Q`` is,
    or ``F_k`` is nonsingular).  Jitted internally; safe under ``jit``, ``vmap`` and ``grad``.
    """
    model, ys, us, q_scale, Rs = _prepare(model, ys, us, q_scale, Rs, min_len=2)
    return _eks_jit(model, ys, us, q_scale, Rs)
