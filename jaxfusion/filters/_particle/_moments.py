"""Weighted mean and covariance of the particle cloud."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..._types import Array, Float
from ._reductions import sum_rows, weighted_sum

__all__ = ["weighted_moments"]


def weighted_moments(x: Float[Array, "n nx"], W: Float[Array, " n"], by_product: bool = False):
    r"""Weighted mean and covariance of the particles ``x`` (normalised weights ``W``), two-pass:
    :math:`\bar x = \sum_i W^i x^i`, :math:`P = \sum_i W^i d^i d^{i\top}` with
    :math:`d^i = x^i - \bar x`; returns ``(mean (nx,), cov (nx, nx))``, ``cov`` exactly
    symmetric.

    ``by_product``: :math:`P` as one matrix product :math:`(W \odot d)^\top d`, symmetrised,
    for XLA's ordinary program.  Otherwise elementwise, as a one-kernel step can compile it:
    row ``j`` of the upper triangle, :math:`\sum_i W^i d^i_j d^i_{j:}`, is one sum over the
    particles (:func:`~._reductions.sum_rows`), mirrored below the diagonal (half the sums of
    all ``nx^2`` outer-product entries).
    """
    n, nx = x.shape
    mean = weighted_sum(W, x)
    d = x - mean
    dw = d * W[:, None]
    if by_product:
        cov = jnp.matmul(dw.T, d, precision=jax.lax.Precision.HIGHEST)
        return mean, 0.5 * (cov + cov.T)
    rows = [sum_rows(dw[:, j, None] * d[:, j:]) for j in range(nx)]  # row j: entries j.. nx-1
    cov = jnp.stack(
        [jnp.stack([rows[min(j, k)][abs(k - j)] for k in range(nx)]) for j in range(nx)]
    )
    return mean, cov
