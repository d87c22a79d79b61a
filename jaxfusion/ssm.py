r"""The nonlinear Gaussian state-space model, result types and discretisation helpers.

A :class:`NonlinearGaussianSSM` describes, for ``k = 0 .. N-1``,

.. math::

    x_0 \sim \mathcal N(m_0, P_0), \qquad
    y_k = h(x_k, u_k) + e_k, \quad e_k \sim \mathcal N(0, R), \qquad
    x_{k+1} = f(x_k, u_k) + G(x_k)\, v_k, \quad v_k \sim \mathcal N(0, Q).

Filters update the prior of ``x_k`` with ``y_k`` and then predict ``x_{k+1}``.  The module
knows nothing about robots; every filter and tuning routine in jaxfusion takes this one type.

Design: ``Q, R, m0, P0`` are array leaves of the pytree, so ``jax.grad`` / ``optax`` see them.
The callables ``f, h, G`` are fields too: a plain Python function is a non-array leaf that
equinox's filtered transforms (``eqx.filter_jit``, ``eqx.filter_grad``, ``eqx.partition``)
treat as static, while an ``eqx.Module`` callable (for instance the robot models in
:mod:`jaxfusion.models`) exposes its own arrays as leaves, so gradients with respect to
model parameters work as well.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from ._checks import as_float_array, check_finite, check_spd
from ._types import Array, Float

__all__ = [
    "NonlinearGaussianSSM",
    "FilterResult",
    "SmootherResult",
    "euler",
    "rk4",
    "zoh",
]


class NonlinearGaussianSSM(eqx.Module):
    """Discrete-time nonlinear model with additive Gaussian noise.

    Args:
        f: transition ``f(x, u) -> x'`` with ``x`` of shape ``(nx,)``.
        h: measurement ``h(x, u) -> y`` with ``y`` of shape ``(ny,)``.
        Q: process-noise covariance ``(nv, nv)``, symmetric positive semidefinite.
        R: measurement-noise covariance ``(ny, ny)``, symmetric positive definite.
        m0: prior mean of ``x_0``, ``(nx,)``.
        P0: prior covariance of ``x_0``, ``(nx, nx)``, symmetric positive definite.
        G: optional noise map ``G(x) -> (nx, nv)``; ``None`` means identity (``nv == nx``).

    The constructor converts integer arrays to floating point, refuses complex ones, checks
    shapes always and finiteness (``m0``) and symmetry/definiteness when the arrays are
    concrete, raising ``ValueError`` naming the offending argument.  ``eqx.tree_at`` replaces
    fields without re-running the checks; the filters call :meth:`check` on entry.

    Structure hooks (optional, for speed; they must agree with the plain definitions): ``f``
    or ``h`` with a ``value_and_jacobian(x, u)`` attribute supplies its own Jacobian
    (:func:`jaxfusion.filters._core.value_and_jacobian`), ``G`` with a
    ``process_cov(x, Qs)`` attribute its own ``G(x) Qs G(x)^T``
    (:func:`jaxfusion.filters._core.process_cov`).
    """

    f: Callable
    h: Callable
    Q: Float[Array, "nv nv"]
    R: Float[Array, "ny ny"]
    m0: Float[Array, " nx"]
    P0: Float[Array, "nx nx"]
    G: Callable | None = None

    def __init__(self, f, h, Q, R, m0, P0, G=None):
        if not callable(f):
            raise ValueError("f must be callable f(x, u) -> x'")
        if not callable(h):
            raise ValueError("h must be callable h(x, u) -> y")
        if G is not None and not callable(G):
            raise ValueError("G must be None or callable G(x) -> (nx, nv)")
        self.f = f
        self.h = h
        self.G = G
        self.m0 = as_float_array("m0", m0, ndim=1)
        self.P0 = as_float_array("P0", P0, ndim=2)
        self.Q = as_float_array("Q", Q, ndim=2)
        self.R = as_float_array("R", R, ndim=2)
        self.check()

    # -- sizes -------------------------------------------------------------------------
    @property
    def nx(self) -> int:
        """State dimension."""
        return self.m0.shape[0]

    @property
    def ny(self) -> int:
        """Measurement dimension."""
        return self.R.shape[0]

    @property
    def nv(self) -> int:
        """Process-noise dimension."""
        return self.Q.shape[0]

    # -- validation --------------------------------------------------------------------
    def check(self) -> NonlinearGaussianSSM:
        """Validate shapes (always) and values (when concrete: ``m0`` finite, covariances
        symmetric positive (semi)definite); return self."""
        nx = self.m0.shape[0]
        check_finite("m0", self.m0)
        check_spd("P0", self.P0, nx)
        check_spd("R", self.R)
        check_spd("Q", self.Q, semi=True)
        if self.G is None and self.Q.shape[0] != nx:
            raise ValueError(
                f"Q must have shape ({nx}, {nx}) when G is None (identity), got {self.Q.shape}"
            )
        return self

    # -- convenience -------------------------------------------------------------------
    def noise_map(self, x: Float[Array, " nx"]) -> Float[Array, "nx nv"]:
        """``G(x)``, or the identity when ``G`` is ``None``."""
        if self.G is None:
            return jnp.eye(self.nx, dtype=x.dtype)
        return jnp.asarray(self.G(x))

    def astype(self, dtype) -> NonlinearGaussianSSM:
        """Copy with every floating array leaf (also inside ``f``/``h``) cast to ``dtype``."""

        def cast(x):
            if eqx.is_inexact_array(x):
                return x.astype(dtype)
            return x

        return jax.tree_util.tree_map(cast, self)


class FilterResult(NamedTuple):
    """Output of a filter over ``N`` samples.

    Attributes:
        filtered_means: ``(N, nx)``, ``E[x_k | y_0..y_k]``.
        filtered_covs: ``(N, nx, nx)``.
        predicted_means: ``(N, nx)``, the prior ``E[x_k | y_0..y_{k-1}]`` (``m0`` at k=0).
        predicted_covs: ``(N, nx, nx)``.
        log_likelihood: scalar ``log p(y_0..y_{N-1})`` (missing entries excluded).
    """

    filtered_means: Float[Array, "N nx"]
    filtered_covs: Float[Array, "N nx nx"]
    predicted_means: Float[Array, "N nx"]
    predicted_covs: Float[Array, "N nx nx"]
    log_likelihood: Float[Array, ""]


class SmootherResult(NamedTuple):
    """Output of a fixed-interval smoother over ``N`` samples.

    Attributes:
        smoothed_means: ``(N, nx)``, ``E[x_k | all y]``.
        smoothed_covs: ``(N, nx, nx)``.
        smoothed_cross_covs: ``(N-1, nx, nx)``; entry ``k`` is ``Cov(x_{k+1}, x_k | all y)``.
        log_likelihood: scalar, from the forward filter.
        filter: the forward :class:`FilterResult` the smoother was run on.
    """

    smoothed_means: Float[Array, "N nx"]
    smoothed_covs: Float[Array, "N nx nx"]
    smoothed_cross_covs: Float[Array, "Nm1 nx nx"]
    log_likelihood: Float[Array, ""]
    filter: FilterResult | None = None


# ---------------------------------------------------------------------------------------
# Discretisation of continuous-time dynamics  xdot = fc(x, u)
# ---------------------------------------------------------------------------------------
def euler(fc: Callable, x, u, Ts, substeps: int = 1):
    """Explicit Euler: ``x + Ts fc(x, u)`` (``substeps`` steps of ``Ts/substeps``)."""
    h = Ts / substeps
    for _ in range(substeps):
        x = x + h * fc(x, u)
    return x


def rk4(fc: Callable, x, u, Ts, substeps: int = 1):
    """Classical fourth-order Runge–Kutta with zero-order-hold input ``u``."""
    h = Ts / substeps
    for _ in range(substeps):
        k1 = fc(x, u)
        k2 = fc(x + 0.5 * h * k1, u)
        k3 = fc(x + 0.5 * h * k2, u)
        k4 = fc(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def zoh(A: Float[Array, "n n"], B: Float[Array, "n m"], Ts) -> tuple[Array, Array]:
    r"""Exact zero-order-hold discretisation of ``xdot = A x + B u``.

    Returns ``(F, Gu)`` with :math:`F = e^{A T_s}`, :math:`G_u = \int_0^{T_s} e^{A s} ds\, B`,
    both from one matrix exponential of the augmented matrix ``[[A, B], [0, 0]] Ts``.
    """
    A = jnp.asarray(A)
    B = jnp.asarray(B)
    n, m = B.shape
    Maug = jnp.zeros((n + m, n + m), dtype=A.dtype)
    Maug = Maug.at[:n, :n].set(A).at[:n, n:].set(B)
    E = jsl.expm(Maug * Ts)
    return E[:n, :n], E[:n, n:]
