r"""Iterated extended Kalman filter and smoother (Gauss–Newton), derivatives at the fixed point.

*Iterated EKF* (:func:`iekf`).  Each measurement update of the prior ``N(m, P)`` is the
Gauss–Newton minimisation of
:math:`\tfrac12 \|y - h(x)\|^2_{R^{-1}} + \tfrac12 \|x - m\|^2_{P^{-1}}`:

.. math::

    x_{i+1} = m + K_i \bigl(y - h(x_i) - H_i (m - x_i)\bigr), \qquad
    H_i = \partial h / \partial x |_{x_i}, \quad K_i = P H_i^\top (H_i P H_i^\top + R)^{-1},

from ``x_0 = m``: that is the EKF update of ``N(m, P)`` with ``h`` replaced by its tangent at
``x_i`` (:func:`~jaxfusion.filters.measurement_update` on that tangent: missing components, the
Joseph form and the log-likelihood are its own).  ``num_iter`` updates; the last one's
covariance and ``log N(y; h(x_{n-1}) + H_{n-1}(m - x_{n-1}), S)`` are returned.

*Iterated extended smoother* (:func:`ieks`).  Gauss–Newton on the whole trajectory: pass 1 is
:func:`~jaxfusion.filters.eks`; pass ``j + 1`` linearises ``f`` and ``h`` around the smoothed
means ``xbar_{0:N-1}`` of pass ``j``,

.. math::

    f(x, u_k) \approx f(\bar x_k, u_k) + F_k (x - \bar x_k), \qquad
    h(x, u_k) \approx h(\bar x_k, u_k) + H_k (x - \bar x_k),

and runs the Kalman filter and RTS smoother of that affine model (the EKS's own forward and
backward scans, on a model whose ``f`` and ``h`` are the tangents: :class:`_Tangents`).  Its
smoothed means are the minimiser of the MAP cost with ``f`` and ``h`` so linearised,

.. math::

    J(x_{0:N-1}) = \tfrac12 \|x_0 - m_0\|^2_{P_0^{-1}}
      + \tfrac12 \sum_k \|y_k - h(x_k, u_k)\|^2_{R^{-1}}
      + \tfrac12 \sum_{k<N-1} \|x_{k+1} - f(x_k, u_k)\|^2_{Q_{x,k}^{-1}},

so a fixed point of the iteration is a stationary point of :math:`J`.  The noise map's
:math:`Q_{x,k} = G Q G^\top` is evaluated where the EKF evaluates it (the pass's filtered mean)
and held fixed in the linearisation; with a constant ``G`` the statement is exact.

*Damping* (``damping = lambda > 0``): Levenberg–Marquardt, as a pseudo-measurement
``xbar_k = x_k + e``, ``e ~ N(0, I / lambda)``, at every sample of passes 2 .. ``num_iter - 1``
(the step minimises :math:`J_{lin} + \tfrac\lambda2 \sum_k \|x_k - \bar x_k\|^2`, shorter and
more robust far from the solution).  At a stationary point of :math:`J` the damped step is zero,
so damping does not move the fixed point; the last pass is undamped, so the covariances and the
log-likelihood are those of the plain linearisation there.

*Derivatives* by the implicit-function theorem, not by differentiating the iterations.  With
``T(x, theta)`` one pass (``theta``: every array of the model and the data) and ``x*`` the
trajectory after passes 1 .. ``num_iter - 1``, the result is one more, differentiable pass
``T(x*, theta)``, and ``x*`` is given the derivative of the fixed point,
``dx*/dtheta = (I - dT/dx)^{-1} dT/dtheta`` (a ``jax.custom_jvp``); the linear system is
solved by its Neumann series, ``w <- (dT/dx) w + b`` (transposed in reverse mode), the
iterations' contraction, until it stops changing (at most :data:`_NEUMANN_MAX` terms).  Memory
and cost do not grow with ``num_iter``.  The derivative is that of the fixed point: exact at
convergence, an approximation of the derivative of the returned iterate when the iterations have
not converged, and meaningless where they do not contract (then the series does not converge
either: a Gauss–Newton iteration that oscillates, say; damping helps both).  ``jax.grad``,
``jax.jvp``, their compositions and ``vmap`` all work.  The iterated update of :func:`iekf` is
differentiated the same way, sample by sample.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .._checks import as_array, check_count, check_finite, check_positive
from .._types import Array, Float
from ..ssm import FilterResult, NonlinearGaussianSSM, SmootherResult
from ._core import _mm, measurement_update, value_and_jacobian
from ._ekf import _ekf_jit, _forward, _step
from ._eks import _eks_jit, _eks_traced
from ._inputs import prepare, working_dtype

__all__ = ["iekf", "ieks"]

# Most terms of the Neumann series of the implicit derivative's linear system.
_NEUMANN_MAX = 100


# ---------------------------------------------------------------------------------------
# The fixed point and its derivative
# ---------------------------------------------------------------------------------------
def _neumann(matvec, b):
    """Solve ``matvec(w) = b`` for ``matvec(w) = J w - w`` (or its transpose), ``J`` a
    contraction, ``w`` and ``b`` pytrees of arrays: ``w <- J w - b = matvec(w) + w - b`` from
    ``w = -b``, until the largest change is below ``100 eps`` of the largest entry or after
    :data:`_NEUMANN_MAX` terms."""
    leaves = jax.tree_util.tree_leaves(b)
    dtype = jnp.result_type(*leaves)
    tol = 100 * jnp.finfo(dtype).eps

    def largest(tree):
        return jnp.max(jnp.stack([jnp.max(jnp.abs(a)) for a in jax.tree_util.tree_leaves(tree)]))

    def cond(c):
        i, _, change = c
        return (i < _NEUMANN_MAX) & (change > tol)

    def body(c):
        i, w, _ = c
        w_new = jax.tree_util.tree_map(lambda a, w, b: a + w - b, matvec(w), w, b)
        diff = jax.tree_util.tree_map(jnp.subtract, w_new, w)
        return i + 1, w_new, largest(diff) / jnp.maximum(largest(w_new), jnp.finfo(dtype).tiny)

    w0 = jax.tree_util.tree_map(jnp.negative, b)
    return jax.lax.while_loop(cond, body, (0, w0, jnp.asarray(jnp.inf, dtype)))[1]


def _fixed_point(T, T_iterate, x0, iters):
    """``iters`` (an integer, may be traced) applications of ``T_iterate`` from ``x0``,
    differentiated as the fixed point ``x = T(x)`` (``T_iterate`` must have the same fixed
    points, e.g. a damped ``T``).

    A ``custom_jvp`` rather than ``jax.lax.custom_root``: the latter traces the linearisation
    and transposition of ``T`` whenever it is called, so a plain forward run of the smoother
    paid for its derivative's tracing too; here the rule is traced only when differentiated."""
    x0 = jax.lax.stop_gradient(x0)
    T_c, consts = jax.closure_convert(T, x0)
    Ti_c, iconsts = (T_c, consts) if T_iterate is T else jax.closure_convert(T_iterate, x0)
    return _iterate(T_c, Ti_c, iters, x0, consts, iconsts)


@partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _iterate(T_c, Ti_c, iters, x0, consts, iconsts):
    return jax.lax.fori_loop(0, iters, lambda i, x: Ti_c(x, *iconsts), x0)


@_iterate.defjvp
def _iterate_jvp(T_c, Ti_c, primals, tangents):
    # The implicit-function theorem at x = T(x, c): (dT/dx - I) dx = -(dT/dc) dc.
    iters, x0, consts, iconsts = primals
    dconsts = tangents[2]
    x = _iterate(T_c, Ti_c, iters, x0, consts, iconsts)
    b = jax.jvp(lambda *c: T_c(x, *c), tuple(consts), tuple(dconsts))[1]

    def matvec(w):
        Jw = jax.jvp(lambda x: T_c(x, *consts), (x,), (w,))[1]
        return jax.tree_util.tree_map(jnp.subtract, Jw, w)

    minus_b = jax.tree_util.tree_map(jnp.negative, b)
    return x, jax.lax.custom_linear_solve(matvec, minus_b, _neumann, _neumann)


# ---------------------------------------------------------------------------------------
# Linearisation around a nominal point
# ---------------------------------------------------------------------------------------
class _Tangent(eqx.Module):
    """``x -> v + J (x - xbar)``: a function's tangent at ``xbar`` (value ``v``, Jacobian ``J``),
    with the ``value_and_jacobian`` hook, so the filters' update uses ``J`` as is."""

    v: Array
    J: Array
    xbar: Array

    def value_and_jacobian(self, x, u):
        return self.v + _mm(self.J, x - self.xbar), self.J

    def __call__(self, x, u):
        return self.value_and_jacobian(x, u)[0]


def _tangent(fn, xbar, u) -> _Tangent:
    return _Tangent(*value_and_jacobian(fn, xbar, u), xbar)


class _Tangents(eqx.Module):
    """``fn`` linearised around a nominal point carried in the input: called with
    ``(x, [u | xbar])`` it is ``fn``'s tangent at ``xbar`` for the input ``u``; ``pseudo``
    appends ``x`` itself to the output (the damping's pseudo-measurement)."""

    fn: Any
    nx: int = eqx.field(static=True)
    u_dtype: Any = eqx.field(static=True)
    pseudo: bool = eqx.field(static=True, default=False)

    def value_and_jacobian(self, x, ux):
        u, xbar = ux[: -self.nx].astype(self.u_dtype), ux[-self.nx :]
        y, J = _tangent(self.fn, xbar, u).value_and_jacobian(x, u)
        if self.pseudo:
            y = jnp.concatenate([y, x])
            J = jnp.concatenate([J, jnp.eye(self.nx, dtype=J.dtype)])
        return y, J

    def __call__(self, x, ux):
        return self.value_and_jacobian(x, ux)[0]


def _linearised_pass(model, ys, us, q_scale, Rs, xbar, damping=None) -> SmootherResult:
    """One Gauss–Newton pass: the affine Kalman smoother of ``model`` linearised around the
    trajectory ``xbar (N, nx)`` (with the pseudo-measurement of ``damping``, module docstring)."""
    nx = model.nx
    u_dtype = xbar.dtype if us is None else us.dtype
    ux = xbar if us is None else jnp.concatenate([us.astype(xbar.dtype), xbar], axis=1)
    pseudo = damping is not None
    lin = eqx.tree_at(
        lambda m: (m.f, m.h),
        model,
        (_Tangents(model.f, nx, u_dtype), _Tangents(model.h, nx, u_dtype, pseudo)),
    )
    if pseudo:
        eye = jnp.eye(nx, dtype=xbar.dtype) / damping
        ys = jnp.concatenate([ys, xbar], axis=1)
        lin = eqx.tree_at(lambda m: m.R, lin, jsl.block_diag(model.R, eye))
        if Rs is not None:
            Rs = jax.vmap(lambda R: jsl.block_diag(R, eye))(Rs)
    return _eks_traced(lin, ys, ux, q_scale, Rs)


# ---------------------------------------------------------------------------------------
# Iterated EKF
# ---------------------------------------------------------------------------------------
def iterated_update(m, P, y, h, u, R, *, iters, symmetrise: bool = True):
    """The iterated EKF update (module docstring): :func:`measurement_update` of ``N(m, P)``
    with ``h``'s tangent at ``x_iters``, the ``iters``-th Gauss–Newton iterate from ``m`` (a
    fixed point, differentiated as such; ``iters`` may be traced)."""

    def U(x):
        return measurement_update(m, P, y, _tangent(h, x, u), u, R)[0]

    x = _fixed_point(U, U, m, iters)
    return measurement_update(m, P, y, _tangent(h, x, u), u, R, symmetrise=symmetrise)


@eqx.filter_jit
def _iekf_jit(model, ys, us, q_scale, Rs, iters) -> FilterResult:
    step = partial(_step, update=partial(iterated_update, iters=iters))
    return _forward(model, ys, us, q_scale, Rs, step_fn=step)


def iekf(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    num_iter: int = 10,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
) -> FilterResult:
    r"""Iterated extended Kalman filter: each measurement update iterated by Gauss–Newton.

    The EKF (:func:`~jaxfusion.filters.ekf`, same time indexing and prediction) whose update of
    the prior ``N(m, P)`` of ``x_k`` relinearises ``h`` ``num_iter`` times,
    ``x_{i+1} = m + K_i (y_k - h(x_i) - H_i (m - x_i))`` from ``x_0 = m`` (``K_i``, ``H_i`` at
    ``x_i``); the filtered mean is ``x_{num_iter}``, its covariance the Joseph form of the last
    linearisation, and the log-likelihood term
    ``log N(y_k; h(x_{n-1}) + H_{n-1} (m - x_{n-1}), H_{n-1} P H_{n-1}^T + R)``.  The predicted
    mean and covariance are the EKF's, from the filtered ones.  ``num_iter = 1`` is the EKF.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``; ``NaN`` entries are missing (as in the EKF).
        us: inputs ``(N, nu)`` or ``None``.
        num_iter: Gauss–Newton iterations per update, an integer ``>= 1``.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.

    Returns:
        :class:`~jaxfusion.FilterResult`, shapes as for :func:`~jaxfusion.filters.ekf`.

    Raises:
        ValueError: as :func:`~jaxfusion.filters.ekf`, and for ``num_iter`` not an integer
            ``>= 1``.

    Derivatives: each update's iterate is differentiated as the fixed point of its iteration
    (implicit-function theorem, module docstring of :mod:`jaxfusion.filters._iterated`), so
    memory does not grow with ``num_iter``; exact when the iterations have converged.
    """
    num_iter = check_count("num_iter", num_iter, 1)
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs)
    if num_iter == 1:
        return _ekf_jit(model, ys, us, q_scale, Rs)
    # the count is traced: one compilation serves every num_iter >= 2
    return _iekf_jit(model, ys, us, q_scale, Rs, jnp.asarray(num_iter - 1, jnp.int32))


# ---------------------------------------------------------------------------------------
# Iterated extended smoother
# ---------------------------------------------------------------------------------------
@eqx.filter_jit
def _ieks_jit(model, ys, us, q_scale, Rs, init, todo, damping) -> SmootherResult:
    model = model.astype(working_dtype(model))
    x0 = _eks_traced(model, ys, us, q_scale, Rs).smoothed_means if init is None else init

    def T(x, damping=None):
        return _linearised_pass(model, ys, us, q_scale, Rs, x, damping).smoothed_means

    T_iterate = T if damping is None else partial(T, damping=damping)
    x = _fixed_point(T, T_iterate, x0.astype(model.m0.dtype), todo)
    return _linearised_pass(model, ys, us, q_scale, Rs, x)


def _check_damping(damping):
    if damping is None:
        return None
    check_positive("damping", damping, strict=False)
    damping = float(damping)
    return None if damping == 0 else damping


def ieks(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    num_iter: int = 10,
    init: Float[Array, "N nx"] | None = None,
    damping: float | None = None,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
) -> SmootherResult:
    r"""Iterated extended RTS smoother: Gauss–Newton on the whole trajectory.

    Pass 1 is :func:`~jaxfusion.filters.eks` (so ``num_iter = 1`` equals it); each later pass
    linearises ``f`` and ``h`` around the previous pass's smoothed means and runs the Kalman
    filter and RTS smoother of that affine model (module docstring of
    :mod:`jaxfusion.filters._iterated`: the MAP cost, the noise map, the damping, the
    derivatives).  The result is pass ``num_iter``.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 2``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None``.
        num_iter: number of passes, an integer ``>= 1``.
        init: optional trajectory ``(N, nx)`` to linearise pass 1 around instead of the EKS.
        damping: Levenberg–Marquardt ``lambda >= 0`` (``None`` or 0: none): the
            pseudo-measurement ``x_k = xbar_k`` with covariance ``I / lambda`` in passes
            ``2 .. num_iter - 1``; it does not change the fixed point.
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances.

    Returns:
        :class:`~jaxfusion.SmootherResult` of the last pass: smoothed means, covariances and
        cross-covariances of the model linearised around the previous pass's means, the
        log-likelihood of that affine model's Kalman filter, and that filter in ``.filter``.

    Raises:
        ValueError: as :func:`~jaxfusion.filters.eks`, and for ``num_iter`` not an integer
            ``>= 1``, a negative or non-finite ``damping``, an ``init`` not ``(N, nx)`` or not
            finite.

    Derivatives (``jax.grad`` and ``jax.jvp`` with respect to every array of the model and the
    data) are those of the fixed point, by the implicit-function theorem: memory does not grow
    with ``num_iter``; exact when the iterations have converged.
    """
    num_iter = check_count("num_iter", num_iter, 1)
    damping = _check_damping(damping)
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs, min_len=2)
    if init is not None:
        init = as_array("init", init, shape=(ys.shape[0], model.nx))
        check_finite("init", init)
    elif num_iter == 1:
        return _eks_jit(model, ys, us, q_scale, Rs)
    # Passes after the first and the damping are traced: one compilation serves them all.
    todo = num_iter - (1 if init is None else 0) - 1
    dtype = working_dtype(model)
    damping = None if damping is None else jnp.asarray(damping, dtype)
    return _ieks_jit(model, ys, us, q_scale, Rs, init, jnp.asarray(todo, jnp.int32), damping)
