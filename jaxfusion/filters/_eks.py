r"""Extended Rauch–Tung–Striebel smoother: a forward EKF, then a backward ``lax.scan``.

With the forward pass giving ``N(m_{k|k}, P_{k|k})``, the predictions
``N(m_{k+1|k}, P_{k+1|k})`` and ``F_k = df/dx`` at ``m_{k|k}`` (kept from the forward pass, not
recomputed), the backward recursion for ``k = N-2 .. 0`` is

.. math::

    J_k &= P_{k|k} F_k^\top P_{k+1|k}^{-1}
          \quad\text{(Cholesky solve, no inverse)}, \\
    m^s_k &= m_{k|k} + J_k (m^s_{k+1} - m_{k+1|k}), \\
    P^s_k &= P_{k|k} + J_k (P^s_{k+1} - P_{k+1|k}) J_k^\top
          \quad\text{(float64)}, \\
    \operatorname{Cov}(x_{k+1}, x_k \mid y_{0:N-1}) &= P^s_{k+1} J_k^\top .

In lower precision the covariance recursion is evaluated, using
:math:`P_{k+1|k} = F_k P_{k|k} F_k^\top + Q_{x,k}` with
:math:`Q_{x,k} = G(m_{k|k}) (s_k Q) G(m_{k|k})^\top`, as the equal sum of positive
semidefinite terms
:math:`(I - J_k F_k) P_{k|k} (I - J_k F_k)^\top + J_k (Q_{x,k} + P^s_{k+1}) J_k^\top`, which
cannot lose definiteness to cancellation in float32 (three more products per step).

Structure (speed): the whole backward pass — gains with an unrolled Cholesky factor of
``P_{k+1|k}`` and both recursions — is one ``lax.scan`` compiled on a CPU as a single kernel
(:func:`jaxfusion._xla.one_kernel`), like the forward pass; the cross-covariances are one
batched product (:mod:`._batched`) afterwards.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._linalg import tria
from .._types import Array, Float
from .._xla import one_kernel
from ..ssm import NonlinearGaussianSSM, SmootherResult
from . import _batched as bl
from ._core import _mm, _solve_unrolled, _symmetrise, process_cov
from ._ekf import _forward
from ._inputs import prepare, working_dtype
from ._square_root import check_square_root, factors, sqrt_backward_step

__all__ = ["eks"]


def _rts_step(model, carry, inputs):
    """One RTS step (module docstring): ``carry`` is ``(m^s_{k+1}, P^s_{k+1})``, ``inputs``
    ``(m_{k|k}, P_{k|k}, m_{k+1|k}, P_{k+1|k}, F_k, u_k, q_k)``; returns the new carry and
    ``(m^s_k, P^s_k, J_k^T)``.  The Cholesky factor of ``P_{k+1|k}`` and the two
    substitutions for ``J_k^T`` are unrolled (``_core._solve_unrolled``, as in the EKF
    update)."""
    ms_next, Ps_next = carry
    m_f, P_f, m_pn, P_pn, F, *u_q = inputs  # u_q: (u_k, q_k) or (u_k, q_k, Omega_k)
    nx = m_f.shape[0]
    FP = _mm(F, P_f)
    # J_k^T = P_{k+1|k}^{-1} F_k P_{k|k}; the whitened-vector terms are not needed (any r;
    # XLA drops them).
    Jt, _, _ = _solve_unrolled(P_pn, FP, m_pn)
    J = Jt.T
    if P_f.dtype == jnp.float64:
        P_s = _symmetrise(P_f + _mm(_mm(J, Ps_next - P_pn), Jt))
    else:  # the positive semidefinite sum (module docstring)
        q = u_q[1]  # q_scale_k or None
        Qx = process_cov(model.G, m_f, model.Q, 1.0 if q is None else q)
        if len(u_q) > 2:  # P_{k+1|k} = F P F^T + Omega + Qx (statistical linearisation)
            Qx = Qx + u_q[2]
        A = jnp.eye(nx, dtype=P_f.dtype) - _mm(J, F)
        P_s = _symmetrise(_mm(_mm(A, P_f), A.T) + _mm(_mm(J, Qx + Ps_next), Jt))
    m_s = m_f + _mm(J, ms_next - m_pn)
    return (m_s, P_s), (m_s, P_s, Jt)


def _backward(model, fr, Fs, us, q_scale, Omegas=None):
    """The backward scan for ``k = N-2 .. 0`` from ``(m_{N-1|N-1}, P_{N-1|N-1})``, reading the
    forward results by index (no sliced copies of them): ``(m^s (N, nx), P^s (N, nx, nx),
    J^T (N-1, nx, nx))``.  ``Fs`` may be statistical linearisations of ``f`` (the sigma-point
    smoother), with their error covariances ``Omegas (N, nx, nx)`` (needed in lower precision
    only)."""
    N = fr.filtered_means.shape[0]
    last = (fr.filtered_means[-1], fr.filtered_covs[-1])

    def step(carry, k):
        inputs = (
            fr.filtered_means[k],
            fr.filtered_covs[k],
            fr.predicted_means[k + 1],
            fr.predicted_covs[k + 1],
            Fs[k],
            None if us is None else us[k],
            None if q_scale is None else q_scale[k],
        ) + (() if Omegas is None else (Omegas[k],))
        return _rts_step(model, carry, inputs)

    _, (ms, Ps, Jts) = jax.lax.scan(step, last, jnp.arange(N - 1), reverse=True)
    ms = jnp.concatenate([ms, last[0][None]], axis=0)
    Ps = jnp.concatenate([Ps, last[1][None]], axis=0)
    return ms, Ps, Jts


def _sqrt_backward(model, fr, kept, LQ, sq):
    """The square-root backward scan (:func:`._square_root.sqrt_backward_step`), as
    :func:`_backward`; ``LQ = chol(Q)``, ``sq = sqrt(q_scale)`` or None."""
    S_f, S_p, Fs = kept
    N = S_f.shape[0]
    last = (fr.filtered_means[-1], tria(S_f[-1]))  # the filtered factors are (nx, nx + ny)

    def step(carry, k):
        inputs = (fr.filtered_means[k], S_f[k], fr.predicted_means[k + 1], S_p[k + 1], Fs[k],
                  None if sq is None else sq[k])  # fmt: skip
        return sqrt_backward_step(model, LQ, carry, inputs)

    _, (ms, Ps, Jts) = jax.lax.scan(step, last, jnp.arange(N - 1), reverse=True)
    ms = jnp.concatenate([ms, last[0][None]], axis=0)
    Ps = jnp.concatenate([Ps, fr.filtered_covs[-1][None]], axis=0)
    return ms, Ps, Jts


def _eks_traced(model, ys, us, q_scale, Rs, square_root=False) -> SmootherResult:
    """The extended RTS smoother, traced (also each pass of the iterated smoothers)."""
    model = model.astype(working_dtype(model))
    fr, kept = _forward(model, ys, us, q_scale, Rs, keep_F=True, square_root=square_root)
    if square_root:
        LQ, _, _, sq, _ = factors(model, q_scale, None)  # outside: LAPACK is no kernel
        ms, Ps, Jts = one_kernel(lambda *a: _sqrt_backward(model, *a))(fr, kept, LQ, sq)
        return SmootherResult(ms, Ps, bl.mm(Ps[1:], Jts), fr.log_likelihood, fr)
    return _smooth(model, fr, kept, us, q_scale)


def _smooth(model, fr, Fs, us, q_scale, Omegas=None) -> SmootherResult:
    """The backward pass (:func:`_backward`) and the result, from the forward pass."""
    # One kernel on CPU, as the forward scan (_xla.one_kernel).  The cross-covariances
    # P^s_{k+1} J_k^T are one batched product afterwards: a matrix product inside the kernel
    # costs more than the batched library call.
    ms, Ps, Jts = one_kernel(lambda *a: _backward(model, *a))(fr, Fs, us, q_scale, Omegas)
    cross = bl.mm(Ps[1:], Jts)
    return SmootherResult(ms, Ps, cross, fr.log_likelihood, fr)


_eks_jit = eqx.filter_jit(_eks_traced)


def eks(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> SmootherResult:
    """Extended RTS smoother (forward :func:`~jaxfusion.filters.ekf`, backward RTS pass).

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 2``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None``.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.
        square_root: the square-root (Cholesky-factor) forms of the forward filter and of the
            backward pass (:mod:`jaxfusion.filters._square_root`): every covariance positive
            semidefinite by construction; the same values in exact arithmetic.

    Returns:
        :class:`~jaxfusion.SmootherResult`: ``smoothed_means (N, nx)``, ``smoothed_covs
        (N, nx, nx)``, ``smoothed_cross_covs (N-1, nx, nx)`` (entry ``k`` is
        ``Cov(x_{k+1}, x_k | all y) = P^s_{k+1} J_k^T``), the forward filter's
        ``log_likelihood`` and the forward :class:`~jaxfusion.FilterResult` in ``.filter``.

    Raises:
        ValueError: as :func:`~jaxfusion.filters.ekf`, and for ``N < 2``.

    The one-step predicted covariances must be positive definite (they are whenever ``Q`` is,
    or ``F_k`` is nonsingular).  Jitted internally; safe under ``jit``, ``vmap`` and ``grad``.
    Derivatives with respect to every array of the model: as for
    :func:`~jaxfusion.filters.ekf` (plain autodiff, run as kernels on a CPU).
    A diverged run is not an error here: its means and covariances are NaN or inf from some
    sample on; :func:`~jaxfusion.filters.check_finite` finds the first such sample.
    """
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs, min_len=2)
    if check_square_root(square_root):
        return _eks_jit(model, ys, us, q_scale, Rs, True)
    return _eks_jit(model, ys, us, q_scale, Rs)
