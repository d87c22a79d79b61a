r"""The objectives shared by every Q-estimation method — one jitted EKF underneath.

* :func:`negative_log_likelihood`: ``-log p(y_{0:N-1} | Q)`` from the EKF's prediction-error
  decomposition (needs no ground truth).
* :func:`output_error`: mean squared error, on a masked part of the record, between a function
  of the filtered states (e.g. the TCP) and its known true value — the seed's criterion.

EM and Alt. 2 call the smoother (:func:`jaxfusion.filters.eks`), whose forward pass is this
same EKF, so all methods report the same likelihood.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp

from .._checks import as_array, check_finite
from .._types import Array, Float
from ..filters import ekf
from ..ssm import NonlinearGaussianSSM


def with_Q(model: NonlinearGaussianSSM, Q) -> NonlinearGaussianSSM:
    """``model`` with its process-noise covariance replaced."""
    return eqx.tree_at(lambda m: m.Q, model, jnp.asarray(Q, dtype=model.Q.dtype))


def negative_log_likelihood(model: NonlinearGaussianSSM, ys, us=None) -> Float[Array, ""]:
    """``-log p(ys)`` under ``model`` (scalar); differentiable in every array of the model."""
    return -ekf(model, ys, us).log_likelihood


def check_target(target, N: int, mask=None):
    """Validate a training target ``(N, d)`` (no NaN) and mask ``(N,)``; returns arrays."""
    target = as_array("target", target, ndim=2)
    if target.shape[0] != N:
        raise ValueError(f"target must have shape ({N}, d), got {tuple(target.shape)}")
    check_finite("target", target)
    if mask is None:
        mask = jnp.ones(N, dtype=bool)
    mask = as_array("mask", mask, shape=(N,)).astype(bool)
    return target, mask


def output_error(
    model: NonlinearGaussianSSM,
    ys,
    us,
    output: Callable,
    target: Float[Array, "N d"],
    mask=None,
) -> Float[Array, ""]:
    r"""``mean_{k in mask} |output(xhat_{k|k}) - target_k|^2`` with ``xhat`` the EKF means.

    Args:
        model, ys, us: as for :func:`jaxfusion.filters.ekf`.
        output: ``output(states (N, nx)) -> (N, d)``, e.g. the TCP of the states.
        target: true outputs ``(N, d)`` (must be finite).
        mask: ``(N,)`` bool, the part of the record that counts (default all).
    """
    target, mask = check_target(target, jnp.shape(ys)[0], mask)
    xs = ekf(model, ys, us).filtered_means
    e2 = jnp.sum((output(xs) - target) ** 2, axis=-1)
    w = mask.astype(e2.dtype)
    return jnp.sum(w * e2) / jnp.maximum(jnp.sum(w), 1.0)
