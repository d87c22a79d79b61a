r"""The particles' measurement log-likelihood :math:`\log \mathcal N(y; h(x^i), R)`, with one
whitening matrix of the (masked) ``R`` shared by all particles."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import jax.scipy.linalg as jsl

from ..._linalg import cholesky_entries, forward_rows, small_matmul
from ..._types import Array, Float
from ._reductions import row_norms2

__all__ = ["UNROLL_MAX", "Whitener", "log_lik_batch", "residuals", "whitener"]

UNROLL_MAX = 8
"""Size up to which the particle filter's small factorisations (the whitening of ``R``, the EKF
proposal's per-particle algebra, up to ``min(ny, nw)``) are unrolled on scalar entries: they
fuse, with no LAPACK call per step (which would keep the scan from being one kernel)."""

_LOG_2PI = math.log(2.0 * math.pi)


class Whitener(NamedTuple):
    """``W = L_R^{-1}`` for the masked ``R`` (missing components: unit variance, decoupled;
    as in :func:`~jaxfusion.filters.measurement_update`) and the constant
    ``-log det L_R - n_obs/2 log 2 pi`` of ``log N(y; hx, R)``."""

    observed: Array
    W: Float[Array, "ny ny"]
    const: Float[Array, ""]


def whitener(y: Float[Array, " ny"], R: Float[Array, "ny ny"]) -> Whitener:
    """:class:`Whitener` of ``R`` for the observed (non-NaN) components of ``y``."""
    observed = ~jnp.isnan(y)
    o = observed.astype(R.dtype)
    Rm = R * (o[:, None] * o[None, :]) + jnp.diag(1 - o)
    ny = R.shape[0]
    eye = jnp.eye(ny, dtype=R.dtype)
    if ny <= UNROLL_MAX:
        L, inv_d, log_d = cholesky_entries(Rm)
        W = jnp.stack(forward_rows(L, inv_d, [eye[i] for i in range(ny)]))
        half_log_det = 0.5 * sum(log_d)
    else:
        LR = jnp.linalg.cholesky(Rm)
        W = jsl.solve_triangular(LR, eye, lower=True)
        half_log_det = jnp.sum(jnp.log(jnp.diagonal(LR)))
    return Whitener(observed, W, -half_log_det - 0.5 * _LOG_2PI * jnp.sum(o))


def residuals(wh: Whitener, y: Float[Array, " ny"], hx: Float[Array, "... ny"]) -> Array:
    """``y - hx`` with missing components set to zero, ``(..., ny)``."""
    return jnp.where(wh.observed, jnp.where(wh.observed, y, 0) - hx, 0)


def log_lik_batch(
    hx: Float[Array, "n ny"], y: Float[Array, " ny"], R: Float[Array, "ny ny"], wh=None
) -> Float[Array, " n"]:
    r"""``log N(y; hx^i, R)`` for every row of ``hx``, over the observed (non-NaN) entries.

    Missing entries are removed exactly as in :func:`~jaxfusion.filters.measurement_update`
    (zero residual, unit variance decoupled from the rest, no ``2 pi`` term).  One whitening
    matrix ``L_R^{-1}`` of the masked ``R`` is shared by all particles (``wh``, if given).
    """
    wh = whitener(y, R) if wh is None else wh
    z = small_matmul(residuals(wh, y, hx), wh.W.T, max_size=None)
    return -0.5 * row_norms2(z) + wh.const
