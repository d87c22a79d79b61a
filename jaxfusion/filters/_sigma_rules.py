r"""Sigma-point rules and statistical linearisation (Gaussian-assumed density filters).

A *rule* is a set of ``p`` unit points :math:`\xi_i \in \mathbb R^n` with mean weights
:math:`w^m_i` and covariance weights :math:`w^c_i` for :math:`N(0, I_n)`; for
:math:`x \sim N(m, P)`, :math:`P = L L^\top` (Cholesky), the points are
:math:`X_i = m + L \xi_i` and, for a function :math:`g`, :math:`Y_i = g(X_i)`,

.. math::

    \bar y = \sum_i w^m_i Y_i, \qquad
    S_y = \sum_i w^c_i (Y_i - \bar y)(Y_i - \bar y)^\top, \qquad
    C = \sum_i w^c_i (X_i - m)(Y_i - \bar y)^\top .

Rules (all reproduce the mean and covariance of the Gaussian exactly):

- :class:`Unscented` (Julier & Uhlmann; scaled form of Wan & van der Merwe): ``2n + 1``
  points :math:`0, \pm\sqrt{n + \lambda}\, e_j`, :math:`\lambda = \alpha^2 (n + \kappa) - n`,
  :math:`w^m_0 = \lambda / (n + \lambda)`, :math:`w^c_0 = w^m_0 + 1 - \alpha^2 + \beta`,
  :math:`w^m_j = w^c_j = 1 / (2(n + \lambda))`; exact for polynomials of degree 3.
- :class:`Cubature` (third-degree spherical-radial, Arasaratnam & Haykin): ``2n`` points
  :math:`\pm\sqrt n\, e_j`, weights :math:`1/(2n)`; exact for polynomials of degree 3.
- :class:`GaussHermite`: the tensor product of the ``order``-point Gauss–Hermite rule for
  :math:`N(0, 1)`, ``order**n`` points, exact for every monomial whose exponents are all
  at most ``2 order - 1``.

Validity criterion (``ValueError``): a rule must integrate ``1``, ``x`` and ``x x^T`` exactly
under :math:`N(0, I_n)`, and its weights must make the estimate
:math:`\sum_i w^c_i (Z_i - \sum_j w^m_j Z_j)(\,\cdot\,)^\top` positive semidefinite for
*every* set of values :math:`Z_i`, i.e.

.. math::

    M = (I - \mathbf 1 w_m^\top)^\top \operatorname{diag}(w_c) (I - \mathbf 1 w_m^\top)
    \succeq 0 .

This is what the filters need: the joint estimate of the covariance of :math:`(X, Y)` is then
positive semidefinite whatever the model, so the statistical-linearisation error covariance
:math:`\Omega` (its Schur complement) is too, and the updated and predicted covariances stay
positive semidefinite.  Nonnegative covariance weights always pass.  For :class:`Unscented`
:math:`M \succeq 0` holds exactly when :math:`w^c_0 (1 - w^m_0) + (w^m_0)^2 \ge 0`: with
``beta = 0, alpha = 1`` that is ``kappa >= 0``, so the classic ``kappa = 3 - n`` is rejected
for ``n > 3`` (its negative central weight gives, e.g., a negative variance estimate for
:math:`\|x\|^2`); ``beta = 2`` or ``kappa >= 0`` are valid for every ``n``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import backward_rows, cholesky_entries, columns_times_rows, forward_rows
from .._linalg import small_matmul as _mm
from .._types import Array, Float

__all__ = [
    "Cubature",
    "GaussHermite",
    "SigmaPointRule",
    "Unscented",
    "sigma_points",
    "statistical_linearisation",
]

# Cholesky factors of P up to this size are unrolled (jaxfusion._linalg.cholesky_entries), so
# that the sigma points fuse with their neighbours instead of costing a library call per step.
_UNROLL_MAX = 12


class SigmaPointRule(eqx.Module):
    """Abstract base of the sigma-point rules: a rule is a small ``eqx.Module`` whose fields are
    static Python numbers, and :meth:`unit_points` gives its points for :math:`N(0, I_n)`."""

    def unit_points(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(xi (p, n), wm (p,), wc (p,))``, NumPy float64: points and weights for
        :math:`N(0, I_n)`; for :math:`N(m, P)`, :math:`P = L L^\\top`, the points are
        ``X = m + L xi``."""
        raise NotImplementedError


def _as_float(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


class Unscented(SigmaPointRule):
    r"""The (scaled) unscented transform: ``2n + 1`` points (module docstring).

    Attributes:
        alpha: spread, ``> 0`` (points at :math:`\pm\alpha\sqrt{n + \kappa}` standard
            deviations).
        beta: prior-knowledge term added to the central covariance weight (2 is optimal for a
            Gaussian, 0 the original transform).
        kappa: secondary scaling; ``None`` means ``3 - n`` (matching the fourth moments along
            the axes).  ``alpha^2 (n + kappa)`` must be ``> 0``.
    """

    alpha: float = eqx.field(static=True, default=1.0)
    beta: float = eqx.field(static=True, default=0.0)
    kappa: float | None = eqx.field(static=True, default=None)

    def __init__(self, alpha=1.0, beta=0.0, kappa=None):
        self.alpha = _as_float("alpha", alpha)
        if not self.alpha > 0:
            raise ValueError(f"alpha must be > 0, got {self.alpha}")
        self.beta = _as_float("beta", beta)
        self.kappa = None if kappa is None else _as_float("kappa", kappa)

    def unit_points(self, n: int):
        kappa = 3.0 - n if self.kappa is None else self.kappa
        c = self.alpha**2 * (n + kappa)  # n + lambda
        if not c > 0:
            raise ValueError(
                f"kappa: alpha^2 (n + kappa) must be > 0 (n = {n}, kappa = {kappa:g}, "
                f"alpha = {self.alpha:g})"
            )
        lam = c - n
        s = math.sqrt(c)
        eye = np.eye(n)
        xi = np.concatenate([np.zeros((1, n)), s * eye, -s * eye])
        wm = np.full(2 * n + 1, 0.5 / c)
        wm[0] = lam / c
        wc = wm.copy()
        wc[0] = wm[0] + 1.0 - self.alpha**2 + self.beta
        return xi, wm, wc


class Cubature(SigmaPointRule):
    r"""Third-degree spherical-radial cubature: ``2n`` points :math:`\pm\sqrt n\, e_j`, equal
    weights :math:`1/(2n)`."""

    def unit_points(self, n: int):
        eye = math.sqrt(n) * np.eye(n)
        xi = np.concatenate([eye, -eye])
        w = np.full(2 * n, 0.5 / n)
        return xi, w, w.copy()


class GaussHermite(SigmaPointRule):
    """Tensor-product Gauss–Hermite rule: ``order**n`` points, exact for every monomial whose
    exponents are each at most ``2 order - 1`` (``order = 3``: degree 5 in each coordinate).

    Attributes:
        order: points per dimension, an integer ``>= 1`` (1 is the mean alone: the rule then
            fails the covariance criterion of the module docstring).
    """

    order: int = eqx.field(static=True, default=3)

    def __init__(self, order=3):
        if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
            raise ValueError(f"order must be an integer >= 1, got {order!r}")
        if order < 1:
            raise ValueError(f"order must be an integer >= 1, got {order}")
        self.order = int(order)

    def unit_points(self, n: int):
        x1, w1 = np.polynomial.hermite_e.hermegauss(self.order)  # weight exp(-x^2 / 2)
        w1 = w1 / w1.sum()
        xi = np.array(list(itertools.product(x1, repeat=n)), dtype=np.float64).reshape(-1, n)
        w = np.prod(np.array(list(itertools.product(w1, repeat=n))).reshape(-1, n), axis=1)
        return xi, w, w.copy()


def _unit_points(rule, n: int):
    """The rule's unit points, checked against the criterion of the module docstring."""
    if not isinstance(rule, SigmaPointRule):
        raise ValueError(
            f"rule must be a SigmaPointRule (Unscented(), Cubature(), GaussHermite()), "
            f"got {type(rule).__name__}"
        )
    return _checked_points(type(rule).__name__, rule, n)


_CHECKED: dict = {}  # (rule, n) -> points: rules are immutable and hashable (static fields)


def _checked_points(name, rule, n):
    key = (rule, n)
    try:
        return _CHECKED[key]
    except KeyError:
        pass
    except TypeError:  # an unhashable user rule: check it every time
        key = None
    xi, wm, wc = (np.asarray(a, dtype=np.float64) for a in rule.unit_points(n))
    p = wm.shape[0]
    if xi.shape != (p, n) or wc.shape != (p,):
        raise ValueError(
            f"rule: {name}.unit_points({n}) must return xi (p, {n}), wm (p,), wc (p,), got "
            f"{xi.shape}, {wm.shape}, {wc.shape}"
        )
    tol = 1e-9
    if not (
        abs(wm.sum() - 1.0) < tol
        and np.allclose(wm @ xi, 0.0, atol=tol)
        and np.allclose((xi * wc[:, None]).T @ xi, np.eye(n), atol=tol)
    ):
        raise ValueError(
            f"rule: {name} for n = {n} must reproduce N(0, I): sum(wm) = 1, sum(wm xi) = 0, "
            "sum(wc xi xi^T) = I"
        )
    D = np.eye(p) - wm[None, :]  # I - 1 wm^T
    M = D.T @ (wc[:, None] * D)
    lam = np.linalg.eigvalsh(0.5 * (M + M.T)).min()
    if lam < -tol * max(1.0, np.abs(M).max()):
        arg = "kappa" if isinstance(rule, Unscented) else "rule"
        raise ValueError(
            f"{arg}: the weights of {rule} for n = {n} give covariance estimates that are not "
            f"positive semidefinite (central weights wm0 = {wm[0]:.3g}, wc0 = {wc[0]:.3g}; "
            "criterion in jaxfusion.filters._sigma_rules); for Unscented use kappa >= 0 or "
            "beta = 2"
        )
    if key is not None:
        _CHECKED[key] = (xi, wm, wc)
    return xi, wm, wc


# ---------------------------------------------------------------------------------------
# Points and moments (traced)
# ---------------------------------------------------------------------------------------
def _cholesky(P):
    """``(L (n, n), entries)`` with ``entries = (L, inv_d)`` for the substitutions of
    :mod:`jaxfusion._linalg` (unrolled for small ``n``) or ``None`` (library factor)."""
    n = P.shape[0]
    if n <= _UNROLL_MAX:
        Le, inv_d, _ = cholesky_entries(P)
        zero = jnp.zeros((), P.dtype)
        L = jnp.stack(
            [jnp.stack([Le[i][j] if j <= i else zero for j in range(n)]) for i in range(n)]
        )
        return L, (Le, inv_d)
    return jnp.linalg.cholesky(P), None


def _points_from_factor(xi, m, L):
    """``X = m + xi L^T`` ``(p, n)``, elementwise (the unit points are constants)."""
    return m[None, :] + columns_times_rows(jnp.asarray(xi, m.dtype), L.T)


def sigma_points(
    rule: SigmaPointRule, m: Float[Array, " n"], P: Float[Array, "n n"]
) -> tuple[Float[Array, "p n"], Float[Array, " p"], Float[Array, " p"]]:
    """Sigma points of :math:`N(m, P)`: ``(X (p, n), wm (p,), wc (p,))``, ``X_i = m + L xi_i``
    with ``L`` the Cholesky factor of ``P``; the weights as arrays in ``m``'s dtype.

    Raises:
        ValueError: for an unknown ``rule`` or one failing the module docstring's criterion.
    """
    m = jnp.asarray(m)
    xi, wm, wc = _unit_points(rule, m.shape[0])
    L, _ = _cholesky(jnp.asarray(P, m.dtype))
    return _points_from_factor(xi, m, L), jnp.asarray(wm, m.dtype), jnp.asarray(wc, m.dtype)


def _weighted_mean(w, Y):
    """``sum_i w_i Y_i`` for ``Y (p, k)``: a reduction, which fuses."""
    return (w[:, None] * Y).sum(axis=0)


def _weighted_outer(w, A, B):
    """``sum_i w_i A_i B_i^T`` ``(a, b)`` for ``A (p, a)``, ``B (p, b)``: a broadcast product
    and a reduction over the points (which fuse), not a ``dot``."""
    return (w[:, None, None] * A[:, :, None] * B[:, None, :]).sum(axis=0)


def _propagate(fn, X, u):
    """``Y_i = fn(X_i, u)`` ``(p, k)``."""
    return jax.vmap(lambda x: jnp.asarray(fn(x, u)))(X)


def _moments(fn, X, m, wm, wc, u):
    """``(ybar, S_y, C)`` of the module docstring for the points ``X`` of ``N(m, P)``."""
    Y = _propagate(fn, X, u)
    ybar = _weighted_mean(wm, Y)
    dY = Y - ybar[None, :]
    return ybar, _weighted_outer(wc, dY, dY), _weighted_outer(wc, X - m[None, :], dY)


def _solve_factor(L, entries, C):
    """``P^{-1} C`` for ``P = L L^T`` (two triangular solves, no inverse)."""
    if entries is not None:
        Le, inv_d = entries
        rows = backward_rows(Le, inv_d, forward_rows(Le, inv_d, [C[i] for i in range(C.shape[0])]))
        return jnp.stack(rows)
    W = jax.scipy.linalg.solve_triangular(L, C, lower=True)
    return jax.scipy.linalg.solve_triangular(L, W, lower=True, trans="T")


def _linearise(fn, m, L, entries, xi, wm, wc, u):
    """:func:`statistical_linearisation` from the factor ``L`` of ``P``; also returns
    ``(ybar, S_y, C)``."""
    X = _points_from_factor(xi, m, L)
    ybar, Sy, C = _moments(fn, X, m, wm, wc, u)
    At = _solve_factor(L, entries, C)  # P^{-1} C = A^T
    A = At.T
    b = ybar - _mm(A, m)
    # A P A^T = C^T P^{-1} C = C^T A^T: no product with P needed.
    Omega = Sy - _mm(C.T, At)
    return A, b, 0.5 * (Omega + Omega.T), (ybar, Sy, C)


def statistical_linearisation(
    fn: Callable,
    m: Float[Array, " nx"],
    P: Float[Array, "nx nx"],
    rule: SigmaPointRule,
    u: Array | None = None,
) -> tuple[Float[Array, "ny nx"], Float[Array, " ny"], Float[Array, "ny ny"]]:
    r"""Statistical linear regression of ``fn`` under :math:`x \sim N(m, P)` by sigma points:
    :math:`\mathrm{fn}(x, u) \approx A x + b + e`, :math:`e \sim N(0, \Omega)`, with

    .. math::

        A = C^\top P^{-1}, \qquad b = \bar y - A m, \qquad
        \Omega = S_y - A P A^\top = S_y - C^\top P^{-1} C \quad\text{(symmetrised)},

    :math:`\bar y, S_y, C` as in the module docstring; :math:`P^{-1} C` by two triangular
    solves with the Cholesky factor of ``P``, no inverse.  For an affine ``fn`` the result is
    exact (:math:`\Omega = 0`).

    Args:
        fn: ``fn(x (nx,), u) -> (ny,)``.
        m: mean ``(nx,)``.
        P: covariance ``(nx, nx)``, symmetric positive definite.
        rule: a :class:`SigmaPointRule`.
        u: input passed to ``fn`` (``None``: a ``(0,)`` array).

    Returns:
        ``(A (ny, nx), b (ny,), Omega (ny, ny))``.
    """
    m = jnp.asarray(m)
    xi, wm, wc = _unit_points(rule, m.shape[0])
    u = jnp.zeros((0,), m.dtype) if u is None else u
    L, entries = _cholesky(jnp.asarray(P, m.dtype))
    wm, wc = jnp.asarray(wm, m.dtype), jnp.asarray(wc, m.dtype)
    A, b, Omega, _ = _linearise(fn, m, L, entries, xi, wm, wc, u)
    return A, b, Omega
