r"""Square-root (Cholesky-factor) forms of the EKF and the extended RTS smoother.

The filter carries a factor ``S`` of each covariance, ``P = S S^T``, and never forms a
covariance to propagate it: a new factor is either a product of factors or the triangular
square root :func:`~jaxfusion._linalg.tria` of a stack of them (``L L^T = A A^T``).  A
covariance computed so is positive semidefinite and symmetric by construction, whatever the
rounding; the standard form (:mod:`._core`) relies on the Joseph form and symmetrisation for
that.  The covariances the results report are ``S S^T``, so the result types are those of the
standard form.

- Prediction: ``m^- = f(m, u)``, ``S^- = tria([F S, G(m) chol(s Q)])`` (lower triangular).
- Measurement update, with ``L_R = chol(R)`` and the missing components masked as in
  :func:`~jaxfusion.filters.measurement_update` (rows ``i`` of ``H S`` and of ``L_R`` zero,
  a unit column ``D = diag(missing)`` for them, residual 0):

  .. math::

      X = \operatorname{tria}[\,L_R \;\; H S \;\; D\,], \qquad
      K^\top = (X X^\top)^{-1} H S S^\top, \qquad
      S^+ = [\,S - K H S \;\; K L_R\,],

  so ``X X^T = H P H^T + R`` (masked), ``S^+ (S^+)^T`` is the Joseph form
  ``(I - K H) P (I - K H)^T + K R K^T`` (an ``(nx, nx + ny)`` factor, triangularised by the
  next prediction's ``tria``), ``m^+ = m + K r`` and
  ``log p(y) = -||X^{-1} r||^2 / 2 - sum_i log X_ii - (n_obs / 2) log 2 pi``: substitutions
  with ``X``, no inverse.
- RTS step (the PSD sum of :mod:`._eks`, in factors): ``J = P_f F^T (P^-)^{-1}`` from two
  substitutions with the predicted factor ``S^-`` kept from the forward pass, then
  ``S^s = tria([(I - J F) S_f, J G chol(s Q), J S^s_next])`` and
  ``m^s = m_f + J (m^s_next - m^-)``.

Speed: on the toolkit's sizes :func:`~jaxfusion._linalg.tria`, the products and the
substitutions are written out elementwise, so the scans still compile as one kernel on a CPU
(:mod:`jaxfusion._xla`).  Triangularising only the ``ny`` rows of the innovation and the
prediction's ``nx`` rows (instead of the ``(ny + nx)``-row array of the QR form of the update)
does a third of the reflections' work.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._linalg import backward_rows, forward_rows, small_matmul, tria
from .._types import Array, Float
from . import _batched as bl
from ._core import value_and_jacobian

__all__ = [
    "SquareRootState",
    "check_square_root",
    "factors",
    "noise_factor",
    "sqrt_backward_step",
    "sqrt_forward_step",
    "sqrt_measurement_update",
    "sqrt_predict",
    "with_covariances",
]

_LOG_2PI = math.log(2.0 * math.pi)
_UNROLLED_MAX = 16  # triangular factors up to this size are substituted on their entries


def _mm(A, B):
    # Factors are (nx, nx + ny) and wider: the elementwise product up to inner size 16 (the
    # filters' default bound is for nx x nx products), so that the scans stay one kernel.
    return small_matmul(A, B, max_size=4096)


class SquareRootState(NamedTuple):
    """Carry of the square-root EKF: the prior ``N(mean, chol chol^T)`` of the next sample,
    the log-likelihood so far and the number of samples processed."""

    mean: Float[Array, " nx"]
    chol: Float[Array, "nx nx"]
    log_likelihood: Float[Array, ""]
    step: Array


def _entries(L):
    n = L.shape[0]
    return [[L[i, j] for j in range(i + 1)] for i in range(n)], [1 / L[i, i] for i in range(n)]


def _forward_subst(L: Float[Array, "n n"], B: Float[Array, "n ..."]) -> Array:
    """``L^{-1} B`` for a lower-triangular ``L``."""
    n = L.shape[0]
    if n > _UNROLLED_MAX:
        return jsl.solve_triangular(L, B, lower=True)
    Le, inv_d = _entries(L)
    return jnp.stack(forward_rows(Le, inv_d, [B[i] for i in range(n)]))


def _cho_solve_factor(L: Float[Array, "n n"], B: Float[Array, "n k"]) -> Array:
    """``(L L^T)^{-1} B`` for a lower-triangular ``L``: two substitutions."""
    n = L.shape[0]
    if n > _UNROLLED_MAX:
        W = jsl.solve_triangular(L, B, lower=True)
        return jsl.solve_triangular(L, W, lower=True, trans="T")
    Le, inv_d = _entries(L)
    return jnp.stack(backward_rows(Le, inv_d, forward_rows(Le, inv_d, [B[i] for i in range(n)])))


def check_square_root(square_root) -> bool:
    """The ``square_root`` keyword of the filters, checked: ``True`` or ``False``."""
    if not isinstance(square_root, (bool, np.bool_)):
        raise ValueError(f"square_root must be True or False, got {square_root!r}")
    return bool(square_root)


def factors(model, q_scale, Rs):
    """What the square-root scans need besides the record, factorised once before them:
    ``(chol(Q), chol(R), initial state, sqrt(q_scale) | None, chol(Rs) | None)``."""
    chol = jnp.linalg.cholesky
    m0 = model.m0
    init = SquareRootState(m0, chol(model.P0), jnp.zeros((), m0.dtype), jnp.zeros((), jnp.int32))
    sq = None if q_scale is None else jnp.sqrt(q_scale)
    return chol(model.Q), chol(model.R), init, sq, None if Rs is None else chol(Rs)


def noise_factor(G, x: Float[Array, " nx"], LQ: Float[Array, "nv nv"], sq) -> Array:
    r"""A factor ``(nx, nv)`` of the process covariance :math:`G(x)\,(s Q)\,G(x)^\top`:
    ``G(x) (sqrt(s) L_Q)`` with ``L_Q = chol(Q)`` and ``sq = sqrt(s)`` (``sqrt(s) L_Q`` when
    ``G`` is None)."""
    LQs = LQ if sq is None else sq * LQ
    if G is None:
        return LQs
    return _mm(jnp.asarray(G(x)), LQs)


def sqrt_predict(m, S, f, u, LQx):
    """Square-root time update (module docstring): ``(m^- (nx,), S^- (nx, nx), F (nx, nx))``
    for the factor ``S`` of the covariance of ``x`` and a factor ``LQx (nx, nv)`` of the
    state-space process covariance."""
    m_pred, F = value_and_jacobian(f, m, u)
    return m_pred, tria(jnp.concatenate([_mm(F, S), LQx], axis=1)), F


def sqrt_measurement_update(m, S, y, h, u, LR):
    """Square-root measurement update (module docstring) of ``N(m, S S^T)`` (``S (nx, k)``,
    any factor) with ``y`` (NaN = missing component) and the factor ``LR`` of ``R``:
    ``(m^+ (nx,), S^+ (nx, nx + ny), log_lik ())``, the same values as
    :func:`~jaxfusion.filters.measurement_update` (``P^+ = S^+ (S^+)^T``)."""
    y_pred, H = value_and_jacobian(h, m, u)
    observed = ~jnp.isnan(y)
    o = observed.astype(S.dtype)
    r = jnp.where(observed, jnp.where(observed, y, 0) - y_pred, 0)
    HS = _mm(H, S) * o[:, None]
    LRo = LR * o[:, None]
    X = tria(jnp.concatenate([LRo, HS, jnp.diag(1 - o)], axis=1))  # X X^T = H P H^T + R
    Kt = _cho_solve_factor(X, _mm(HS, S.T))  # (X X^T)^{-1} H P = K^T
    K = Kt.T
    z = _forward_subst(X, r)
    m_post = m + _mm(K, r)
    # Joseph form in factors: (I - K H) P (I - K H)^T + K R K^T = S+ S+^T; the missing
    # components' columns of K are zero, so the masked H S and L_R give the same products.
    S_post = jnp.concatenate([S - _mm(K, HS), _mm(K, LRo)], axis=1)
    # log det by entries: jnp.diagonal is a gather, whose transpose (a scatter) is no kernel
    ny = X.shape[0]
    log_lik = -0.5 * jnp.sum(z * z) - sum(jnp.log(X[i, i]) for i in range(ny))
    return m_post, S_post, log_lik - 0.5 * _LOG_2PI * jnp.sum(o)


def sqrt_forward_step(model, LQ, LR, state: SquareRootState, inputs, keep: bool = False):
    """One square-root EKF step: update the prior of ``x_k`` with ``y_k``, predict ``x_{k+1}``.

    Args:
        model: the model, its arrays in the working dtype.
        LQ, LR: ``chol(Q)`` ``(nv, nv)`` and ``chol(R)`` ``(ny, ny)`` (factorised once, outside
            the scan: a LAPACK call would keep it from compiling as one kernel).
        state: :class:`SquareRootState` holding the prior of ``x_k``.
        inputs: ``(y_k, u_k | None, sqrt(q_scale_k) | None, chol(R_k) | None)``.

    Returns:
        ``(new_state, (m_{k|k}, S_{k|k}, m_{k|k-1}, S_{k|k-1}))`` (factors, ``S_{k|k}`` of shape
        ``(nx, nx + ny)``; :func:`with_covariances` turns the stacks into covariances), and
        with ``keep`` also ``F_k`` for the smoother.
    """
    y, u, sq, LR_k = inputs
    dtype = state.mean.dtype
    if u is None:
        u = jnp.zeros((0,), dtype)
    LR = LR if LR_k is None else LR_k
    m_f, S_f, ll = sqrt_measurement_update(state.mean, state.chol, y, model.h, u, LR)
    m_p, S_p, F = sqrt_predict(m_f, S_f, model.f, u, noise_factor(model.G, m_f, LQ, sq))
    new = SquareRootState(m_p, S_p, state.log_likelihood + ll, state.step + 1)
    outs = (m_f, S_f, state.mean, state.chol)
    return new, (outs + (F,) if keep else outs)


def with_covariances(outs):
    """The stacked outputs of :func:`sqrt_forward_step` with the covariances ``S S^T`` in
    place of the factors (one batched product each, after the scan: nothing downstream in the
    recursion needs them) and, when the Jacobians were kept, ``(S_{k|k}, S_{k|k-1}, F_k)``
    appended as one tuple."""
    m_f, S_f, m_p, S_p, *F = outs
    covs = (m_f, bl.mm(S_f, bl.mT(S_f)), m_p, bl.mm(S_p, bl.mT(S_p)))
    return covs + ((S_f, S_p, F[0]),) if F else covs


def sqrt_backward_step(model, LQ, carry, inputs):
    """One square-root RTS step (module docstring): ``carry`` is ``(m^s_{k+1}, S^s_{k+1})``,
    ``inputs`` ``(m_{k|k}, S_{k|k}, m_{k+1|k}, S_{k+1|k}, F_k, sqrt(q_scale_k) | None)``;
    returns the new carry and ``(m^s_k, P^s_k, J_k^T)``."""
    ms_next, Ss_next = carry
    m_f, S_f, m_pn, S_pn, F, sq = inputs
    FS = _mm(F, S_f)
    Jt = _cho_solve_factor(S_pn, _mm(FS, S_f.T))  # (P^-)^{-1} F P_f = J^T
    J = Jt.T
    LQx = noise_factor(model.G, m_f, LQ, sq)
    S_s = tria(jnp.concatenate([S_f - _mm(J, FS), _mm(J, LQx), _mm(J, Ss_next)], axis=1))
    m_s = m_f + _mm(J, ms_next - m_pn)
    return (m_s, S_s), (m_s, _mm(S_s, S_s.T), Jt)
