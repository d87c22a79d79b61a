r"""Sums over the particle cloud, as XLA:CPU runs them fast and a one-kernel step compiles them.

XLA:CPU's reductions are scalar loops, whereas elementwise additions are vectorised; and it
gives a reduction of :data:`~jaxfusion._xla.LARGE_REDUCTION` or more entries to a YNNPACK
fusion, which keeps the filter's scan from compiling as one kernel (:mod:`jaxfusion._xla`).
So a sum over the particles first adds contiguous blocks of rows elementwise and then reduces
what is left in blocks below that size.  The order of the additions differs from
``jnp.sum``'s, so results agree to rounding.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..._linalg import MAX_UNROLLED_INNER
from ..._types import Array, Float
from ..._xla import LARGE_REDUCTION

__all__ = ["row_norms2", "sum_rows", "weighted_sum"]

_FOLDS = 8  # contiguous blocks of rows added elementwise before the reduction


def _sum_blocks(a: Float[Array, "n m"]) -> Float[Array, " m"]:
    """``a.sum(axis=0)`` in blocks of rows of fewer than ``LARGE_REDUCTION`` entries each."""
    n, m = a.shape
    rows = max(1, (LARGE_REDUCTION - 1) // max(m, 1))
    if n <= rows:
        return jnp.sum(a, axis=0)
    total = jnp.sum(a[:rows], axis=0)
    for i in range(rows, n, rows):
        total = total + jnp.sum(a[i : i + rows], axis=0)
    return total


def sum_rows(a: Float[Array, "n m"]) -> Float[Array, " m"]:
    """``a.sum(axis=0)`` (a sum over the particles): ``_FOLDS`` contiguous blocks of rows added
    elementwise (one vectorised pass, leaving ``n / _FOLDS`` rows), then the rest summed in
    blocks of fewer than ``LARGE_REDUCTION`` entries."""
    n = a.shape[0]
    if n < 4 * _FOLDS:
        return _sum_blocks(a)
    r = n // _FOLDS
    head = a[:r]
    for i in range(1, _FOLDS):
        head = head + a[i * r : (i + 1) * r]
    total = _sum_blocks(head)
    if n > _FOLDS * r:
        total = total + _sum_blocks(a[_FOLDS * r :])
    return total


def weighted_sum(W: Float[Array, " n"], x: Float[Array, "n m"]) -> Float[Array, " m"]:
    """``sum_i W^i x^i``, ``W @ x`` as a :func:`sum_rows`."""
    return sum_rows(W[:, None] * x)


def row_norms2(z: Float[Array, "... k"]) -> Float[Array, "..."]:
    """``sum(z * z, axis=-1)``; for a few columns as a sum of columns, elementwise (no
    reduction over ``n x k`` entries)."""
    if not 0 < z.shape[-1] <= MAX_UNROLLED_INNER:
        return jnp.sum(z * z, axis=-1)
    return sum(z[..., j] * z[..., j] for j in range(z.shape[-1]))
