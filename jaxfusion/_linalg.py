r"""Small dense linear algebra, written so that XLA:CPU runs it well on the toolkit's sizes.

On state sizes of ~4..8, XLA:CPU runs every ``dot`` as a separate library call whose fixed
cost dwarfs the arithmetic, and batched tiny dots are slow as well; a ``dot``, a LAPACK call or
a scatter also keeps a scan from compiling as one kernel (:mod:`jaxfusion._xla`).  Below the
sizes here the operations are therefore written out elementwise, so that XLA fuses them with
their neighbours (and float32 is never rounded through TF32 on GPUs):

- products: :func:`small_matmul` (``A @ B`` as a sum of ``k`` outer products, a plain product
  above the size bound), built on :func:`columns_times_rows`, whose broadcasting also serves
  stacks of matrices kept batch-last (``(m, k, B)``, see :mod:`jaxfusion.filters._batched`);
- an unrolled Cholesky factorisation and substitutions on *entry lists*
  (:func:`cholesky_entries`, :func:`forward_rows`, :func:`backward_rows`): a matrix is a nested
  list of its entries, each a scalar or an array of any shape (one value per particle, per
  sample of a stack, ...), so ``n`` small factorisations become elementwise arithmetic;
- :func:`solve2`, a 2 x 2 system in closed form;
- :func:`tria`, the triangular square root of ``A A^T`` (square-root filters).

Public JAX API only; every layer of the package may import this module (it sits below all).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._types import Array, Float

__all__ = [
    "MAX_UNROLLED_INNER",
    "backward_rows",
    "cholesky_entries",
    "columns_times_rows",
    "forward_rows",
    "small_matmul",
    "solve2",
    "tria",
]

MAX_UNROLLED_INNER = 16
"""Inner dimension ``k`` up to which :func:`small_matmul` writes ``A @ B`` elementwise."""

_MM_MAX = 512  # default bound on m * k * n for the elementwise product (nx <= 8)


def _matmul(A, B):
    return jnp.matmul(A, B, precision=jax.lax.Precision.HIGHEST)


def columns_times_rows(A: Array, B: Array) -> Array:
    """``A @ B`` for ``A (m, k, ...)``, ``B (k, n, ...)`` as the sum over ``i`` of column ``i``
    of ``A`` times row ``i`` of ``B``: elementwise, so XLA fuses it with its neighbours.

    Trailing axes broadcast, so a stack of matrices kept batch-last (``(m, k, B)`` times
    ``(k, n, B)``) multiplies as one matrix whose entries are vectors over the stack.
    """
    out = A[:, 0:1] * B[0:1, :]
    for i in range(1, A.shape[1]):
        out = out + A[:, i : i + 1] * B[i : i + 1, :]
    return out


def _mm_elementwise(A, B):
    """``A @ B`` as a broadcast product summed over the trailing axis of a rank-2 array: a
    handful of operations, in the derivatives too (a sum transposes to a broadcast), all of
    which :func:`~jaxfusion._xla.one_kernel` compiles -- instead of ``k`` slices per factor."""
    if B.ndim == 1:
        return (A * B[None, :]).sum(axis=1)
    (m, k), n = A.shape, B.shape[1]
    # No rank-3 intermediate with a unit dimension: XLA folds the reshapes around its
    # reductions into multi-dimensional reductions over that dimension, on which the
    # one-kernel emitter aborts (ir_emitter.cc: "All or none of the slices ...").
    if k == 1:
        return A * B
    if m == 1:
        return (B.T * A).sum(axis=1).reshape(1, n)
    if n == 1:
        return (A * B.T).sum(axis=1).reshape(m, 1)
    # New axes by reshape, not indexing: a reshape transposes to a reshape, an inserted axis
    # to a sum over a dimension of size 1.
    a = jnp.broadcast_to(A.reshape(m, 1, k), (m, n, k))
    b = jnp.broadcast_to(B.T.reshape(1, n, k), (m, n, k))
    return (a * b).reshape(m * n, k).sum(axis=1).reshape(m, n)


_mm_unrolled = jax.custom_batching.custom_vmap(_mm_elementwise)


@_mm_unrolled.def_vmap
def _mm_unrolled_vmap(axis_size, in_batched, A, B):
    # Batched (vmap over runs, particles, ...): the elementwise form would turn into strided
    # slices of (batch, m, k) arrays that XLA:CPU neither vectorises nor fuses well; a batched
    # matrix product is faster there.
    a_b, b_b = in_batched
    if not (a_b or b_b):  # traced under vmap, but neither factor batched (a JVP's primal)
        return _mm_elementwise(A, B), False
    if not a_b and b_b and B.ndim == 2:
        # One matrix times a batch of vectors (a transition applied to every particle): columns
        # of the batch times rows of A, elementwise -- it fuses with its neighbours, and a dot
        # would keep a one_kernel program (the particle filter's scan) from compiling.
        return columns_times_rows(B, A.T), True
    if B.ndim - b_b == 1:  # matrix times vector
        spec = ("bmk" if a_b else "mk") + "," + ("bk" if b_b else "k") + "->bm"
    else:
        spec = ("bmk" if a_b else "mk") + "," + ("bkn" if b_b else "kn") + "->bmn"
    return jnp.einsum(spec, A, B, precision=jax.lax.Precision.HIGHEST), True


@jax.custom_jvp
def _mm_small(A, B):
    return _mm_unrolled(A, B)


@_mm_small.defjvp
def _mm_small_jvp(primals, tangents):
    # The elementwise product in the tangent too (not a dot), so that JVPs and gradients of a
    # one-kernel scan compile as kernels as well; without the batching rule, which has no
    # transpose (under vmap the tangent is batched elementwise arithmetic).
    A, B = primals
    dA, dB = tangents
    return _mm_small(A, B), _mm_elementwise(dA, B) + _mm_elementwise(A, dB)


def small_matmul(A: Array, B: Array, *, max_size: int | None = _MM_MAX) -> Array:
    """``A @ B`` for a matrix ``A (m, k)`` and a matrix ``(k, n)`` or vector ``(k,)`` ``B``,
    written elementwise when small (see the module docstring), so that it fuses and compiles
    inside :func:`~jaxfusion._xla.one_kernel`; a full-precision ``matmul`` otherwise.

    Args:
        A, B: the factors.
        max_size: small means ``0 < k <= MAX_UNROLLED_INNER`` and ``m k n <= max_size`` (the
            filters' ``nx x nx`` matrices); there the product goes through ``vmap`` as a batched
            ``matmul`` and its tangent is a ``matmul``.  ``None``: the tall form, for ``A`` of
            one row per particle times a small matrix ``B (k, n)``: only ``k`` is bounded, and
            the product stays elementwise under ``vmap`` and in its tangent (the rows already
            are the batch, and a ``dot`` would keep a one-kernel scan from compiling).
    """
    k = A.shape[1]
    n = B.shape[1] if B.ndim == 2 else 1
    if max_size is None and B.ndim == 2 and 0 < k <= MAX_UNROLLED_INNER:
        return columns_times_rows(A, B)
    too_big = max_size is not None and A.shape[0] * k * n > max_size
    if k == 0 or k > MAX_UNROLLED_INNER or too_big:
        return _matmul(A, B)
    return _mm_small(A, B)


def cholesky_entries(S):
    """Unrolled Cholesky ``S = L L^T`` of a small ``S`` (an ``(n, n)`` array or a nested list of
    entries ``S[i][j]``): ``(L, inv_d, log_d)`` with ``L`` a nested list of entries
    (``L[i][j]``, ``j <= i``), ``inv_d[j] = 1 / L[j][j]`` (from one ``rsqrt`` per pivot, so the
    solves multiply instead of divide) and ``log_d[j] = log L_jj^2`` (``sum = log det S``).
    NaN where ``S`` is not positive definite.
    """
    n = len(S)
    L = [[None] * n for _ in range(n)]
    inv_d, log_d = [], []
    for j in range(n):
        d = S[j][j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        rs = jax.lax.rsqrt(d)
        L[j][j] = d * rs
        inv_d.append(rs)
        log_d.append(jnp.log(d))
        for i in range(j + 1, n):
            t = S[i][j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * rs
    return L, inv_d, log_d


def forward_rows(L, inv_d, B: list) -> list:
    """Rows of ``L^{-1} B`` (forward substitution) for ``L`` from :func:`cholesky_entries`;
    ``B`` a list of ``n`` rows (arrays of any common shape)."""
    rows = []
    for i, b in enumerate(B):
        for k in range(i):
            b = b - L[i][k] * rows[k]
        rows.append(b * inv_d[i])
    return rows


def backward_rows(L, inv_d, B: list) -> list:
    """Rows of ``L^{-T} B`` (back substitution) for ``L`` from :func:`cholesky_entries`."""
    n = len(B)
    rows = [None] * n
    for i in reversed(range(n)):
        b = B[i]
        for k in range(i + 1, n):
            b = b - L[k][i] * rows[k]
        rows[i] = b * inv_d[i]
    return rows


def solve2(M: Float[Array, "2 2"], b: Float[Array, " 2"]) -> Float[Array, " 2"]:
    """``M^{-1} b`` for a nonsingular 2 x 2 ``M`` in closed form (Cramer's rule)."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.stack([M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]]) / det


_TRIA_MAX_ROWS = 16  # rows up to which tria is written out as Householder reflections
_TRIA_MAX_COLS = 32  # ... and columns (model 1's square-root update is 12 x 16)


def _tria_householder(A):
    """``L`` of :func:`tria` by ``n`` Householder reflections applied from the right, each on
    the whole array (a handful of elementwise operations and one row sum per row of ``A``).

    Reflection ``i`` maps the tail ``x = A[i, i:]`` of row ``i`` to ``(||x||, 0, ..)``, its
    vector's first entry formed without cancellation (``-sum x_j^2 / (x_i + ||x||)`` for
    ``x_i > 0``), so the diagonal comes out nonnegative without sign flips; a tail that already
    is ``(x_i >= 0, 0, ..)`` is left alone.
    """
    n, m = A.shape
    cols = jnp.arange(m)
    row_ids = jnp.arange(n)
    for i in range(n):
        row = A[i]
        xi = row[i]
        tail = jnp.where(cols > i, row, 0)
        sigma = jnp.sum(tail * tail)
        norm = jnp.sqrt(xi * xi + sigma)
        vi = jnp.where(xi <= 0, xi - norm, -sigma / jnp.where(xi > 0, xi + norm, 1))
        vtv = vi * vi + sigma
        nontrivial = vtv > 0
        tau = jnp.where(nontrivial, 2 / jnp.where(nontrivial, vtv, 1), 0)
        v = jnp.where(cols == i, vi, tail)
        # Rows above i are zero on the reflection's support, row i is known: only the rows
        # below are reflected.
        w = jnp.where(row_ids > i, tau * jnp.sum(A * v, axis=1), 0)
        A = A - w[:, None] * v
        A = jnp.where((row_ids[:, None] == i) & (cols >= i), jnp.where(cols == i, norm, 0), A)
    return A[:, :n]


@jax.custom_jvp
def _tria_small(A):
    return _tria_householder(A)


@_tria_small.defjvp
def _tria_small_jvp(primals, tangents):
    # The tangent of the Cholesky factor of M = A A^T, dL = L Phi(L^{-1} dM L^{-T}) with Phi
    # the lower triangle and half the diagonal: the derivative of the result, right wherever
    # A A^T is nonsingular -- unlike differentiating the reflections, which are not smooth
    # where a row's tail vanishes.  Unrolled substitutions, so the tangent fuses as well.
    (A,), (dA,) = primals, tangents
    L = _tria_small(A)
    n = L.shape[0]
    dM = _mm_elementwise(dA, A.T)
    dM = dM + dM.T
    Le = [[L[i, j] for j in range(i + 1)] for i in range(n)]
    inv_d = [1 / L[i, i] for i in range(n)]
    Y = jnp.stack(forward_rows(Le, inv_d, [dM[i] for i in range(n)]))  # L^{-1} dM
    X = jnp.stack(forward_rows(Le, inv_d, [Y[:, i] for i in range(n)]))  # L^{-1} dM L^{-T}
    ii, jj = jnp.arange(n)[:, None], jnp.arange(n)[None, :]
    Phi = jnp.where(ii > jj, X, jnp.where(ii == jj, 0.5 * X, 0))
    return L, _mm_elementwise(L, Phi)


def tria(A: Float[Array, "n m"]) -> Float[Array, "n n"]:
    r"""Lower-triangular square root of :math:`A A^\top`: ``L`` with ``L L^T = A A^T``,
    ``L_ii >= 0`` (never forming ``A A^T``).

    The building block of square-root filters: a sum of covariances
    ``S1 S1^T + S2 S2^T`` has the factor ``tria([S1, S2])``, with the conditioning of the
    factors rather than of their square.  Needs ``m >= n``; differentiable where ``A`` has
    full row rank.

    Up to 16 rows and 32 columns the ``n`` Householder reflections are written out on the
    array (:func:`_tria_householder`) and the derivative is that of the Cholesky factor of
    ``A A^T`` (a custom JVP), both elementwise so that they fuse and compile inside
    :func:`~jaxfusion._xla.one_kernel`; above, a LAPACK QR factorisation of ``A^T``.
    """
    n, m = A.shape
    if m < n:
        raise ValueError(f"tria needs at least as many columns as rows, got shape {A.shape}")
    if n <= _TRIA_MAX_ROWS and m <= _TRIA_MAX_COLS:
        return _tria_small(A)
    return _tria_qr(A)


def _tria_qr(A):
    R = jnp.linalg.qr(A.T, mode="r")  # (n, n) upper, A^T = Q R, A A^T = R^T R
    sign = jnp.where(jnp.diagonal(R) < 0, -1.0, 1.0).astype(A.dtype)
    return (R * sign[:, None]).T
