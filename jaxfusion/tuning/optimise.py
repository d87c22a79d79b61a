r"""Alt. 1: Q by gradient-based optimisation through the filter (optax).

Minimises either the negative log-likelihood (no truth needed) or the seed's criterion, the
TCP error of the EKF on a record with known truth, over an unconstrained parameterisation of
``Q`` (:mod:`.parameterisation`), so every step yields a valid covariance.  The whole loop is
one ``lax.scan`` (jit-compiled once, ``vmap``-able over starting values); early stopping
keeps the best iterate and freezes the parameters once ``patience`` steps pass without an
improvement of at least ``min_delta`` (relative).

The gradients are reverse-mode autodiff through :func:`~jaxfusion.filters.ekf`, whose forward
and backward passes each run as one compiled kernel on a CPU (a few times the cost of the
filter itself; ``benchmarks/results/gradients.md``); under ``vmap`` over starting values they
are XLA's ordinary batched programs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from .._checks import check_positive, check_spd
from .._types import Array, Float
from ..ssm import NonlinearGaussianSSM
from .likelihood import check_target, negative_log_likelihood, output_error, with_Q
from .parameterisation import CovarianceParam, from_matrix


class OptimiseResult(NamedTuple):
    """Result of :func:`optimise_Q`.

    Attributes:
        Q: best covariance found ``(nv, nv)``.
        loss: its loss (scalar).
        history: loss at every step ``(steps,)`` (the loss *before* that step's update).
        best_step: index of the best step.
        stopped_at: step at which early stopping froze the parameters (``steps`` if never).
    """

    Q: Float[Array, "nv nv"]
    loss: Float[Array, ""]
    history: Float[Array, " steps"]
    best_step: Array
    stopped_at: Array


class Loss(eqx.Module):
    """A scalar loss of a :class:`CovarianceParam`; its arrays (model, record) are pytree
    leaves, so one compiled optimiser serves every record of the same shapes.

    ``objective="nll"``: negative log-likelihood per sample.  ``objective="output"``: mean
    squared error of ``output(states)`` against ``target`` on ``mask``.  ``output`` should be
    an ``eqx.Module`` (e.g. :class:`jaxfusion.models.TCPOutput`) or a module-level function,
    so that it compares equal between calls and does not trigger recompilation.
    """

    model: NonlinearGaussianSSM
    ys: Array
    us: Array | None
    target: Array | None
    mask: Array | None
    output: Callable | None
    objective: str = eqx.field(static=True)

    def __call__(self, p: CovarianceParam) -> Array:
        model = with_Q(self.model, p.matrix())
        if self.objective == "nll":
            return negative_log_likelihood(model, self.ys, self.us) / self.ys.shape[0]
        return output_error(model, self.ys, self.us, self.output, self.target, self.mask)


def make_loss(
    model: NonlinearGaussianSSM,
    ys,
    us=None,
    *,
    objective: str = "nll",
    output: Callable | None = None,
    target=None,
    mask=None,
) -> Loss:
    """The scalar loss ``param -> loss(model with Q = param.matrix())`` (see :class:`Loss`)."""
    ys = jnp.asarray(ys)
    us = None if us is None else jnp.asarray(us)
    if objective == "nll":
        return Loss(model, ys, us, None, None, None, "nll")
    if objective == "output":
        if output is None or target is None:
            raise ValueError("objective='output' needs output= and target=")
        target, mask = check_target(target, ys.shape[0], mask)
        return Loss(model, ys, us, target, mask, output, "output")
    raise ValueError(f"objective must be 'nll' or 'output', got {objective!r}")


def run_optimiser(
    loss_fn: Callable,
    param: CovarianceParam,
    optimizer: optax.GradientTransformation,
    steps: int,
    patience: int,
    min_delta: float,
):
    """Pure optimisation loop (``lax.scan``); returns ``(best_param, best_loss, history,
    best_step, stopped_at)``.  Usable under ``jit`` and ``vmap`` (over ``param``).

    The optimiser sees the loss divided by its (positive) value at the start, so Adam's
    ``eps`` does not swamp the tiny gradients of a loss in m^2 (a TCP error of a few µm);
    the history and the returned loss are unscaled.  The best iterate is the lowest loss
    seen; ``min_delta`` (relative) only decides what counts as progress for ``patience``.
    """
    params, static = eqx.partition(param, eqx.is_inexact_array)
    full = lambda p: loss_fn(eqx.combine(p, static))
    inf = jnp.asarray(jnp.inf, dtype=param.theta.dtype)
    l0 = jax.lax.stop_gradient(full(params))
    scale = jnp.where(jnp.isfinite(l0) & (jnp.abs(l0) > 0), jnp.abs(l0), 1.0)
    value_and_grad = jax.value_and_grad(lambda p: full(p) / scale)
    opt_state = optimizer.init(params)

    def step(carry, k):
        p, s, best_p, best_l, best_k, ref_l, ref_k, stopped = carry
        loss, g = value_and_grad(p)
        loss = jnp.where(jnp.isfinite(loss), loss * scale, inf)
        better = loss < best_l
        best_p = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), p, best_p)
        best_k = jnp.where(better, k, best_k)
        best_l = jnp.where(better, loss, best_l)
        bar = jnp.where(jnp.isfinite(ref_l), ref_l - min_delta * jnp.abs(ref_l), inf)
        progress = loss < bar
        ref_l = jnp.where(progress, loss, ref_l)
        ref_k = jnp.where(progress, k, ref_k)
        stopped = jnp.where((k - ref_k > patience) & (stopped == steps), k, stopped)
        g = jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)
        upd, s_new = optimizer.update(g, s, p)
        p_new = optax.apply_updates(p, upd)
        frozen = stopped < steps
        p = jax.tree_util.tree_map(lambda a, b: jnp.where(frozen, b, a), p_new, p)
        s = jax.tree_util.tree_map(lambda a, b: jnp.where(frozen, b, a), s_new, s)
        return (p, s, best_p, best_l, best_k, ref_l, ref_k, stopped), loss

    zero = jnp.asarray(0)
    init = (params, opt_state, params, inf, zero, inf, zero, jnp.asarray(steps))
    carry, hist = jax.lax.scan(step, init, jnp.arange(steps))
    _, _, best_p, best_l, best_k, _, _, stopped = carry
    return eqx.combine(best_p, static), best_l, hist, best_k, stopped


_run_optimiser_jit = eqx.filter_jit(run_optimiser)


@functools.lru_cache(maxsize=64)
def _default_optimizer(learning_rate: float) -> optax.GradientTransformation:
    """``optax.adam(learning_rate)``, one object per step size: its ``init``/``update`` are
    static (hashed by identity) in the jitted loop, so a fresh one per call would recompile."""
    return optax.adam(learning_rate)


def optimise_Q(
    model: NonlinearGaussianSSM,
    ys,
    us=None,
    *,
    objective: str = "nll",
    output: Callable | None = None,
    target=None,
    mask=None,
    kind: str = "diag",
    trainable=None,
    steps: int = 100,
    learning_rate: float = 0.1,
    patience: int = 20,
    min_delta: float = 1e-4,
    optimizer: optax.GradientTransformation | None = None,
) -> OptimiseResult:
    """Estimate ``Q`` by gradient descent through the EKF, starting from ``model.Q``.

    The gradient is plain reverse-mode autodiff of the loss through :func:`~jaxfusion.ekf`
    (no approximation); on a CPU its forward and backward passes each run as one compiled
    kernel, at about 4x the cost of one filter pass, and the whole Adam loop is one compiled
    ``lax.scan`` (figures: ``benchmarks/results/gradients.md``).

    Args:
        model: the model; its ``Q`` is the starting value (must be positive definite).
        ys, us: the record.
        objective: ``"nll"`` (negative log-likelihood per sample) or ``"output"`` (mean squared
            error of ``output(states)`` against ``target`` on ``mask`` — the seed's TCP
            criterion when ``output`` maps states to the TCP).
        kind: ``"diag"`` (log-variances) or ``"full"`` (log-Cholesky) parameterisation.
        trainable: optional mask over the parameter vector (see :func:`from_matrix`).
        steps, learning_rate, patience, min_delta: Adam steps, its step size (in the
            log-parameter space), and the early-stopping rule.
        optimizer: any optax transformation (overrides ``learning_rate``).

    Returns:
        :class:`OptimiseResult`.

    Raises:
        ValueError: non-positive-definite starting ``Q``, a record with fewer than 2 samples,
            NaN in ``target``, bad ``kind``/``objective``/``steps``.
    """
    check_spd("Q0 (model.Q)", model.Q)
    if jnp.shape(ys)[0] < 2:
        raise ValueError(f"ys must have at least 2 samples, got {jnp.shape(ys)[0]}")
    if int(steps) < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    check_positive("learning_rate", learning_rate)
    param = from_matrix(model.Q, kind, trainable)
    loss_fn = make_loss(model, ys, us, objective=objective, output=output, target=target, mask=mask)
    opt = _default_optimizer(float(learning_rate)) if optimizer is None else optimizer
    # patience and min_delta as arrays: new values reuse the compiled loop.
    patience = jnp.asarray(int(patience), jnp.int32)
    min_delta = jnp.asarray(float(min_delta), param.theta.dtype)
    best, loss, hist, best_k, stopped = _run_optimiser_jit(
        loss_fn, param, opt, int(steps), patience, min_delta
    )
    return OptimiseResult(best.matrix(), loss, hist, best_k, stopped)
