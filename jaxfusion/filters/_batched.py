r"""Stacks of small matrices: products and Cholesky solves of ``B`` tiny matrices at once.

Used where a recursion's work does not depend on the recursion itself and can be taken out of
the ``lax.scan`` (the smoother's gains in :func:`jaxfusion.filters.eks`, EM's M-step): one
batched operation over all ``N`` samples instead of ``N`` sequential tiny ones.

Arrays are batch-first, ``(B, m, n)``; a plain ``(m, n)`` matrix broadcasts against a stack.
The implementation depends on the size (on XLA:CPU):

- up to 4 x 4, each matrix entry is handled as a vector over the batch (the stack is moved to
  the batch-last layout ``(m, n, B)``) and a product or an unrolled Cholesky solve
  (:mod:`jaxfusion._linalg`) becomes elementwise arithmetic on contiguous vectors, which XLA
  fuses into a few vectorised loops, where a batched ``dot`` pays per tiny matrix;
- above, the entry-by-entry form grows as ``n^3`` separate vectors through memory and XLA's
  batched ``dot`` / LAPACK Cholesky and triangular solves are faster.

Everything is plain ``jax.numpy``, safe under ``jit``, ``vmap`` and ``grad``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .._linalg import backward_rows, cholesky_entries, columns_times_rows, forward_rows
from .._types import Array

__all__ = ["cho_solve", "mm", "mT"]

_ENTRYWISE_MAX = 4  # largest matrix dimension handled entry by entry (batch-last)


def _last(A: Array) -> Array:
    """``(B, m, n) -> (m, n, B)``; a plain ``(m, n)`` matrix -> ``(m, n, 1)``."""
    return A[:, :, None] if A.ndim == 2 else jnp.moveaxis(A, 0, -1)


def mT(A: Array) -> Array:
    """Transpose of each matrix of a stack ``(..., m, n) -> (..., n, m)``."""
    return jnp.swapaxes(A, -1, -2)


def mm(A: Array, B: Array) -> Array:
    """``A_b @ B_b`` for each ``b``: ``(B, m, k) x (B, k, n) -> (B, m, n)`` (either may be a
    plain matrix, broadcast over the stack)."""
    (m, k), n = A.shape[-2:], B.shape[-1]
    if B.shape[-2] != k:
        raise ValueError(f"inner dimensions differ: {A.shape} x {B.shape}")
    if max(m, k, n) > _ENTRYWISE_MAX:
        return jnp.matmul(A, B, precision=jax.lax.Precision.HIGHEST)
    # sum of k outer products, entries vectors over B
    return jnp.moveaxis(columns_times_rows(_last(A), _last(B)), -1, 0)


def cho_solve(S: Array, B: Array) -> Array:
    """``S_b^{-1} B_b`` for each symmetric positive definite ``S_b (n, n)`` and ``B_b (n, k)``:
    a Cholesky factor and two triangular solves, no inverse.  NaN where ``S_b`` is not
    positive definite."""
    n = S.shape[-1]
    if n > _ENTRYWISE_MAX:
        L = jnp.linalg.cholesky(S)
        return jsl.solve_triangular(
            L, jsl.solve_triangular(L, B, lower=True), lower=True, trans="T"
        )
    s, b = _last(S), _last(B)
    L, inv_d, _ = cholesky_entries(s)
    rows = forward_rows(L, inv_d, [b[i] for i in range(n)])
    return jnp.moveaxis(jnp.stack(backward_rows(L, inv_d, rows)), -1, 0)
