r"""Pure building blocks of the extended Kalman filter: one prediction, one measurement update.

These are shared by the EKF (:func:`jaxfusion.filters.ekf`), the extended RTS smoother
(:func:`jaxfusion.filters.eks`) and the particle filter's EKF proposal (which calls
:func:`measurement_update` once per particle under ``vmap``).  They take plain arrays and
callables, never a model, hold no state, and are safe under ``jit``, ``vmap`` and ``grad``.

Numerics (STYLE §8): Jacobians by forward-mode autodiff (one ``jacfwd`` per function, which also
yields the function value; or the function's own ``value_and_jacobian``, see
:func:`value_and_jacobian`; the process covariance likewise from the noise map's own
``process_cov``, see :func:`process_cov`), one Cholesky factor of the innovation covariance,
triangular solves instead of inverses, the Joseph form for the posterior covariance, one
symmetrisation per covariance produced.  Speed: per step the cost on a CPU is the number of
XLA kernels, not the arithmetic, so the small products and factorisations below are written to
fuse (:mod:`jaxfusion._linalg`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .._batching import batch_specialised
from .._linalg import backward_rows, cholesky_entries, forward_rows
from .._linalg import small_matmul as _mm
from .._types import Array, Float

__all__ = [
    "measurement_update",
    "predict",
    "process_cov",
    "value_and_jacobian",
]

_LOG_2PI = math.log(2.0 * math.pi)


def value_and_jacobian(
    fn: Callable, x: Float[Array, " n"], u: Array
) -> tuple[Float[Array, " m"], Float[Array, "m n"]]:
    """``(fn(x, u), d fn / dx)``.

    By default from a single forward-mode pass (``jax.jacfwd``, the primal value returned as its
    auxiliary output, so ``fn`` is traced once).  Structure-aware fast path: if ``fn`` has a
    ``value_and_jacobian(x, u) -> (value (m,), jacobian (m, n))`` attribute (a method of an
    ``eqx.Module`` model function, say, exploiting a sparse or analytic Jacobian), it is used
    instead.  It must agree with autodiff; gradients flow through it as through any JAX code.
    """
    custom = getattr(fn, "value_and_jacobian", None)
    if custom is not None:
        y, J = custom(x, u)
        return jnp.asarray(y), jnp.asarray(J)

    def both(x):
        y = jnp.asarray(fn(x, u))
        return y, y

    J, y = jax.jacfwd(both, has_aux=True)(x)
    return y, J


def _symmetrise(P: Float[Array, "n n"]) -> Float[Array, "n n"]:
    return 0.5 * (P + P.T)


# The innovation covariance of the usual sensors (ny <= 4) is factorised unrolled
# (jaxfusion._linalg.cholesky_entries, the same algorithm as LAPACK's): it fuses with its
# neighbours instead of paying a library call per step (and per run, batched).
_UNROLL_MAX = 4


def _whitened_terms(L, inv_d, log_d, r):
    """``(||L^{-1} r||^2, log det S / 2)`` from :func:`~jaxfusion._linalg.cholesky_entries`
    of ``S``."""
    z = forward_rows(L, inv_d, [r[i] for i in range(len(log_d))])
    return sum(zi * zi for zi in z), 0.5 * sum(log_d)


def _solve_by_columns(S, B, r):
    """``(S^{-1} B, ||L^{-1} r||^2, log det S / 2)`` with the unrolled factor ``S = L L^T``,
    substituting each column of ``B`` on its scalar entries: independent chains, the fast
    form inside one kernel."""
    n = S.shape[0]
    L, inv_d, log_d = cholesky_entries(S)
    cols = [
        backward_rows(L, inv_d, forward_rows(L, inv_d, [B[i, c] for i in range(n)]))
        for c in range(B.shape[1])
    ]
    X = jnp.stack([jnp.stack(col) for col in cols], axis=1)
    return (X, *_whitened_terms(L, inv_d, log_d, r))


def _solve_by_rows(S, B, r):
    """:func:`_solve_by_columns` substituting whole rows of ``B``: one chain of row operations,
    the fast form batched (rows of a batch are wide)."""
    n = S.shape[0]
    L, inv_d, log_d = cholesky_entries(S)
    X = jnp.stack(backward_rows(L, inv_d, forward_rows(L, inv_d, [B[i] for i in range(n)])))
    return (X, *_whitened_terms(L, inv_d, log_d, r))


# S^{-1} B for a small S (n <= 8): columns on one instance, rows under vmap (jaxfusion._batching).
_solve_unrolled = batch_specialised(_solve_by_columns, _solve_by_rows)


def process_cov(
    G: Callable | None, x: Float[Array, " nx"], Q: Float[Array, "nv nv"], q_scale=1.0
) -> Float[Array, "nx nx"]:
    r"""Process covariance :math:`G(x)\,(s Q)\,G(x)^\top` at the state ``x`` for a noise map
    ``G`` (``s Q`` when ``G`` is None), :math:`s` = ``q_scale``.

    Structure-aware fast path, as for :func:`value_and_jacobian`: if ``G`` has a
    ``process_cov(x, Qs) -> (nx, nx)`` attribute it is called with ``Qs = q_scale * Q`` and
    must return ``G(x) Qs G(x)^T`` (a model whose noise map has zero rows, say, computes the
    non-zero block only); otherwise the product of ``G(x)``, written to fuse.

    Raises:
        ValueError: (at trace time) if the hook returns a shape other than ``(nx, nx)``.
    """
    if G is None:
        return q_scale * Q
    custom = getattr(G, "process_cov", None)
    if custom is not None:
        out = jnp.asarray(custom(x, q_scale * Q))
        nx = x.shape[0]
        if out.shape != (nx, nx):
            raise ValueError(f"G.process_cov must return shape ({nx}, {nx}), got {out.shape}")
        return out
    Gx = jnp.asarray(G(x))
    return _mm(_mm(Gx, q_scale * Q), Gx.T)


def predict(
    m: Float[Array, " nx"],
    P: Float[Array, "nx nx"],
    f: Callable,
    u: Array,
    Qx: Float[Array, "nx nx"],
) -> tuple[Float[Array, " nx"], Float[Array, "nx nx"], Float[Array, "nx nx"]]:
    r"""EKF time update of ``N(m, P)`` through ``x' = f(x, u) + w``, ``w ~ N(0, Qx)``.

    .. math::

        m^- = f(m, u), \qquad F = \frac{\partial f}{\partial x}\Big|_{m},
        \qquad P^- = F P F^\top + Q_x .

    Args:
        m: mean ``(nx,)``.
        P: covariance ``(nx, nx)``, symmetric.
        f: transition ``f(x, u) -> (nx,)``.
        u: input ``(nu,)`` (``nu`` may be 0).
        Qx: state-space process covariance ``(nx, nx)`` (for a noise map ``G``,
            ``G Q G^T``; see :func:`process_cov`).

    Returns:
        ``(m_pred (nx,), P_pred (nx, nx), F (nx, nx))``; ``F`` is the Jacobian of ``f`` at ``m``
        (the extended RTS smoother reuses it).
    """
    m_pred, F = value_and_jacobian(f, m, u)
    P_pred = _symmetrise(_mm(_mm(F, P), F.T) + Qx)
    return m_pred, P_pred, F


def measurement_update(
    m: Float[Array, " nx"],
    P: Float[Array, "nx nx"],
    y: Float[Array, " ny"],
    h: Callable,
    u: Array,
    R: Float[Array, "ny ny"],
    *,
    symmetrise: bool = True,
) -> tuple[Float[Array, " nx"], Float[Array, "nx nx"], Float[Array, ""]]:
    r"""EKF measurement update of the prior ``N(m, P)`` with ``y = h(x, u) + e``, ``e ~ N(0, R)``.

    With :math:`H = \partial h / \partial x |_m`, innovation :math:`r = y - h(m, u)`,
    :math:`S = H P H^\top + R = L L^\top` (Cholesky) and gain :math:`K = P H^\top S^{-1}`
    (two triangular solves, no inverse):

    .. math::

        m^+ = m + K r, \qquad
        P^+ = (I - K H) P (I - K H)^\top + K R K^\top \quad\text{(Joseph form, symmetrised)},

    .. math::

        \log p(y) = -\tfrac12 \|L^{-1} r\|^2 - \textstyle\sum_i \log L_{ii}
                    - \tfrac{n_{obs}}{2} \log 2\pi .

    Missing data: ``NaN`` entries of ``y`` are ignored exactly, component by component, with
    static shapes (no recompilation).  For a missing component ``i`` the innovation is set to 0,
    row ``i`` of ``H P`` to 0, row and column ``i`` of ``S`` to 0 and ``S_ii = 1`` (the same
    ``S`` as with row ``i`` of ``H`` and row and column ``i`` of ``R`` zeroed, ``R_ii = 1``);
    then the gain's column ``i`` is zero, the component contributes nothing to the update
    (in the Joseph form ``H`` and ``R`` meet ``K`` only through that zero column), ``log L_ii =
    0`` and only observed components count in the ``2 pi`` term.  With every component missing
    the update returns the prior and ``log_lik = 0``.

    Args:
        m: prior mean ``(nx,)``.
        P: prior covariance ``(nx, nx)``, symmetric positive definite.
        y: measurement ``(ny,)``; ``NaN`` marks a missing component.
        h: measurement function ``h(x, u) -> (ny,)``.
        u: input ``(nu,)`` (``nu`` may be 0).
        R: measurement-noise covariance ``(ny, ny)``, symmetric positive definite.
        symmetrise: return ``(P_post + P_post^T) / 2``; ``False`` leaves the rounding-level
            asymmetry to a caller that symmetrises later (the EKF's prediction, whose
            ``sym(F P F^T) = F sym(P) F^T``, and its output: one pass fewer over the covariance
            per step).

    Returns:
        ``(m_post (nx,), P_post (nx, nx), log_lik ())``: posterior mean and covariance and
        ``log N(y; h(m, u), H P H^T + R)`` over the observed components.
    """
    y_pred, H = value_and_jacobian(h, m, u)
    HP = _mm(H, P)  # (ny, nx); P symmetric so (P H^T)^T
    S = _symmetrise(_mm(HP, H.T) + R)  # S = H P H^T + R = L L^T
    return linear_gaussian_update(m, P, y, y_pred, H, HP, S, R, symmetrise=symmetrise)


def linear_gaussian_update(
    m: Float[Array, " nx"],
    P: Float[Array, "nx nx"],
    y: Float[Array, " ny"],
    y_pred: Float[Array, " ny"],
    H: Float[Array, "ny nx"],
    HP: Float[Array, "ny nx"],
    S: Float[Array, "ny ny"],
    R: Float[Array, "ny ny"],
    *,
    symmetrise: bool = True,
) -> tuple[Float[Array, " nx"], Float[Array, "nx nx"], Float[Array, ""]]:
    r"""The update of :func:`measurement_update` for a measurement linearised as
    ``y ~ y_pred + H (x - m) + e``, ``e ~ N(0, R)``, given ``H P`` and ``S = H P H^T + R``
    (symmetric): masking of missing components, gain, Joseph form and log-likelihood, as
    documented there.

    Shared by the EKF (``H`` the Jacobian) and the sigma-point filters (``H = A``, ``HP = C^T``,
    ``S = S_y + R`` and ``R + Omega`` in place of ``R`` from the statistical linearisation,
    :func:`~jaxfusion.filters.statistical_linearisation`, for which ``S = A P A^T + R +
    Omega``: the same Gaussian update, exact for that linearisation).
    """
    observed = ~jnp.isnan(y)
    o = observed.astype(P.dtype)
    r = jnp.where(observed, jnp.where(observed, y, 0) - y_pred, 0)
    # Missing components masked on H P and S, not on H and R: R stays the model's (one matrix
    # for a whole batch, not one per run under vmap).
    S = S * (o[:, None] * o[None, :]) + jnp.diag(1 - o)
    HP = HP * o[:, None]
    ny = S.shape[0]
    if 0 < ny <= _UNROLL_MAX:
        # Unrolled: the factor stays a list of scalars and the solves work on the rows of HP
        # and the entries of r, so no matrix is stacked only to be sliced again (each such
        # round trip is a kernel).  The gain and the innovation are substituted separately:
        # concatenating the rows [HP_i | r_i] to share one substitution made extra kernels.
        Kt, z_sq, log_det_half = _solve_unrolled(S, HP, r)  # S^{-1} H P = K^T
    else:
        L = jnp.linalg.cholesky(S)
        # One forward solve for both the gain and the whitened innovation: L^{-1} [H P | r].
        W = jsl.solve_triangular(L, jnp.concatenate([HP, r[:, None]], axis=1), lower=True)
        Kt = jsl.solve_triangular(L, W[:, :-1], lower=True, trans="T")  # S^{-1} H P = K^T
        z = W[:, -1]
        z_sq = jnp.sum(z * z)
        log_det_half = jnp.sum(jnp.log(jnp.diagonal(L)))

    K = Kt.T
    m_post = m + _mm(K, r)
    # Joseph form with (I - K H) P = P - K (H P) =: M (H P is at hand) and, multiplied out on
    # the right, M (I - K H)^T + K R K^T = M - (M H^T - K R) K^T: every product has ny as one
    # of its dimensions, none is nx x nx x nx, and I - K H is not formed.  Each error of M is
    # still multiplied by (I - K H)^T, so the small posterior of a precise sensor stays accurate
    # (tests/test_ekf.py, float32); forms that expand M H^T as well (P H^T - K H P H^T ...)
    # cancel catastrophically there.
    M = P - _mm(K, HP)
    P_post = M - _mm(_mm(M, H.T) - _mm(K, R), Kt)
    if symmetrise:
        P_post = _symmetrise(P_post)
    log_lik = -0.5 * z_sq - log_det_half
    log_lik = log_lik - 0.5 * _LOG_2PI * jnp.sum(o)
    return m_post, P_post, log_lik
