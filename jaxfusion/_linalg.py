"""Small dense linear algebra, written so that XLA:CPU runs it well on the toolkit's sizes.

On state sizes of ~4..8, XLA:CPU runs every ``dot`` as a separate library call whose fixed
cost dwarfs the arithmetic, and batched tiny dots are slow as well; a dot also keeps a scan
from compiling as one kernel (:mod:`jaxfusion._xla`).  Below the sizes here ``A @ B`` is
therefore written as a sum of ``k`` outer products, elementwise: XLA fuses it into one loop,
and it never rounds float32 through TF32 on GPUs.  Its tangent uses ordinary matmuls
(``custom_jvp``) so that reverse mode transposes dots, not a chain of slices, and compiles
quickly.  Public JAX API only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["columns_times_rows", "small_matmul"]

_MM_MAX = 512  # m * k * n up to which A @ B is written elementwise (nx <= 8)
_MM_K_MAX = 16  # ... and inner dimension k up to which


def _matmul(A, B):
    return jnp.matmul(A, B, precision=jax.lax.Precision.HIGHEST)


def columns_times_rows(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for matrices ``A (m, k)``, ``B (k, n)`` as the sum over ``i`` of column ``i``
    of ``A`` times row ``i`` of ``B``: elementwise, so XLA fuses it with its neighbours."""
    out = A[:, 0:1] * B[0:1, :]
    for i in range(1, A.shape[1]):
        out = out + A[:, i : i + 1] * B[i : i + 1, :]
    return out


@jax.custom_batching.custom_vmap
def _mm_unrolled(A, B):
    if B.ndim == 1:
        out = A[:, 0] * B[0]
        for i in range(1, A.shape[1]):
            out = out + A[:, i] * B[i]
        return out
    return columns_times_rows(A, B)


@_mm_unrolled.def_vmap
def _mm_unrolled_vmap(axis_size, in_batched, A, B):
    # Batched (vmap over runs, particles, ...): the elementwise form would turn into strided
    # slices of (batch, m, k) arrays that XLA:CPU neither vectorises nor fuses well; a batched
    # matrix product is faster there.
    a_b, b_b = in_batched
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
    A, B = primals
    dA, dB = tangents
    return _mm_small(A, B), _matmul(dA, B) + _matmul(A, dB)


def small_matmul(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for a matrix ``A (m, k)`` and a matrix ``(k, n)`` or vector ``(k,)`` ``B``,
    written elementwise when small (see the note above), so that it fuses, and compiles inside
    :func:`~jaxfusion._xla.one_kernel` (a ``dot`` does not)."""
    k = A.shape[1]
    n = B.shape[1] if B.ndim == 2 else 1
    if k == 0 or k > _MM_K_MAX or A.shape[0] * k * n > _MM_MAX:
        return _matmul(A, B)
    return _mm_small(A, B)
