r"""Sensitivity of the estimates to model parameters, by autodiff through the EKF.

For parameters ``x`` of ``build(x)`` (as for :func:`~jaxfusion.tuning.fit`),
:func:`sensitivity` returns the normalised derivatives

.. math::

    S^{\ell}_i = c_i \frac{\partial \ell}{\partial x_i}, \qquad
    S^{e}_i = \frac{c_i}{e} \frac{\partial e}{\partial x_i},

of the EKF log-likelihood ``l`` (nats per relative change of the parameter) and of the RMS
output error ``e = sqrt(mean_k |output(xhat_k|k) - target_k|^2)`` (relative change of the error
per relative change of the parameter), with ``c_i = x_i``, or a given scale where ``x_i = 0``
(an accelerometer bias, say).  One compiled program, a reverse pass for each, exact up to
rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array
from .._types import Array, Float
from ._fit import _check_params0, _Spec, labels_of
from .likelihood import check_target, negative_log_likelihood, output_error

__all__ = ["Sensitivity", "sensitivity"]


class Sensitivity(NamedTuple):
    """Result of :func:`sensitivity` (vectors ordered as ``labels``).

    Attributes:
        labels: one name per scalar parameter (``"k[0]"``).
        scale: the normalisation ``c`` ``(n,)``.
        log_likelihood: ``l`` at ``params`` (scalar).
        d_log_likelihood: ``c_i dl/dx_i`` ``(n,)`` [nats].
        error: the RMS output error ``e`` (``None`` without ``target``).
        d_error: ``(c_i / e) de/dx_i`` ``(n,)`` (``None`` without ``target``).
        ranking: the labels by decreasing ``|d_error|`` (``|d_log_likelihood|`` without
            ``target``).
    """

    labels: tuple[str, ...]
    scale: Float[Array, " n"]
    log_likelihood: float
    d_log_likelihood: Float[Array, " n"]
    error: float | None
    d_error: Float[Array, " n"] | None
    ranking: tuple[str, ...]


@eqx.filter_jit
def _values_and_jacobian(build, spec: _Spec, flat, ys, us, output, target, mask):
    """``(l, e)`` (``(l,)`` without ``target``) and their gradients ``(2 or 1, n)``: one
    program, two reverse passes."""

    def both(x):
        model = build(spec.split(x))
        v = [-negative_log_likelihood(model, ys, us)]
        if target is not None:
            v.append(jnp.sqrt(output_error(model, ys, us, output, target, mask)))
        return jnp.stack(v)

    return both(flat), jax.jacrev(both)(flat)


def sensitivity(
    build: Callable,
    params: dict,
    ys,
    us=None,
    *,
    output: Callable | None = None,
    target=None,
    mask=None,
    scale: dict | None = None,
) -> Sensitivity:
    r"""Normalised derivatives of the log-likelihood and of the output error (module doc).

    Args:
        build: ``params -> NonlinearGaussianSSM`` (see :func:`~jaxfusion.tuning.fit`).
        params: the parameters ``{name: array}`` at which to differentiate.
        ys, us: the record.
        output, target, mask: the output error (e.g. :class:`jaxfusion.models.TCPOutput` of
            the states against the true TCP on the evaluation part); without ``target`` only
            the log-likelihood's sensitivities are computed.
        scale: optional ``{name: scale}`` used instead of ``x_i`` as the normalisation (default
            ``|x_i|``, or 1 where ``x_i = 0``).

    Returns:
        :class:`Sensitivity`.

    Raises:
        ValueError: an empty or non-finite ``params``; an unknown name in ``scale``; a
            ``target`` without ``output``.
    """
    params = _check_params0(params)
    names = tuple(params)
    ys = as_array("ys", ys, ndim=2)
    us = None if us is None else jnp.asarray(us)
    for n in scale or {}:
        if n not in params:
            raise ValueError(f"scale: unknown parameter {n!r} (params has {list(names)})")
    flat = jnp.concatenate([jnp.ravel(params[n]) for n in names])
    c = []
    for n in names:
        x = params[n]
        if scale and n in scale:
            c.append(jnp.ravel(jnp.broadcast_to(jnp.asarray(scale[n], x.dtype), x.shape)))
        else:
            c.append(jnp.ravel(jnp.where(jnp.abs(x) > 0, jnp.abs(x), 1.0)))
    c = jnp.concatenate(c)
    shapes = tuple(tuple(params[n].shape) for n in names)
    spec = _Spec(names, shapes, (False,) * len(names), jnp.zeros_like(flat), jnp.ones_like(c))
    if target is not None:
        if output is None:
            raise ValueError("sensitivity: target= needs output=")
        target, mask = check_target(target, ys.shape[0], mask)
    v, J = _values_and_jacobian(build, spec, flat, ys, us, output, target, mask)
    d_ll = c * J[0]
    err = d_err = None
    if target is not None:
        err, d_err = float(v[1]), c * J[1] / v[1]
    key = np.abs(np.asarray(d_ll if d_err is None else d_err))
    labels = labels_of(params)
    ranking = tuple(labels[i] for i in np.argsort(-key, kind="stable"))
    return Sensitivity(labels, c, float(v[0]), d_ll, err, d_err, ranking)
