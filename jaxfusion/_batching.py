"""Custom batching rules that choose, under ``vmap``, a different program from the single
instance's: :func:`batch_specialised` and :func:`one_at_a_time`.  Public JAX API only
(``jax.custom_batching``; the platform choice: :mod:`._platform`).
"""

from __future__ import annotations

import jax

from ._platform import by_platform

__all__ = ["batch_specialised", "one_at_a_time"]


def batch_specialised(unbatched, batched, *, derivatives=None):
    """One function from two implementations of it: ``unbatched(*arrays)`` on a single
    instance and ``jax.vmap(batched)`` under ``vmap`` (a ``custom_vmap`` rule); derivatives are
    those of ``derivatives`` (default ``batched``; ``jax.jvp``, hence also reverse mode:
    ``custom_vmap`` alone has none).  Both must return the same
    values (a tuple of arrays); they differ in how XLA:CPU runs them — e.g. many independent
    scalar chains, fast in one kernel, against whole-row operations, fast when each row is a
    batch of rows."""

    @jax.custom_batching.custom_vmap
    def by_instance(*xs):
        return unbatched(*xs)

    @by_instance.def_vmap
    def _rule(axis_size, in_batched, *xs):
        in_axes = tuple(0 if b else None for b in in_batched)
        out = jax.vmap(batched, in_axes=in_axes, axis_size=axis_size)(*xs)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return _with_derivatives_of(by_instance, batched if derivatives is None else derivatives)


def _with_derivatives_of(fn, reference):
    """``fn``'s values with ``reference``'s derivatives (``jax.jvp``, hence also reverse mode):
    a ``custom_vmap`` function alone has none."""

    @jax.custom_jvp
    def wrapped(*xs):
        return fn(*xs)

    @wrapped.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(reference, primals, tangents)

    return wrapped


def one_at_a_time(fn):
    """``fn`` (pytrees of arrays in and out) that, under ``vmap`` on a CPU, runs once per batch
    element — ``lax.map``, a loop whose body is the unbatched program — instead of as one
    batched program; on other platforms ``vmap`` batches it as usual.  Same values up to
    rounding (the unbatched program may sum in another order), derivatives those of ``fn``.

    For computations already wide on one instance, where batching only adds a dimension that
    XLA:CPU handles worse (gathers, scatters and reductions with batch dimensions) and takes
    the unbatched program's one-kernel form (:func:`jaxfusion._xla.one_kernel`) away: the
    particle filter under ``vmap`` over keys (``benchmarks/pf_vmap.py``).
    """

    @jax.custom_batching.custom_vmap
    def by_instance(*xs):
        return fn(*xs)

    @by_instance.def_vmap
    def _rule(axis_size, in_batched, *xs):
        leaves, tree = jax.tree_util.tree_flatten(xs)
        flags = jax.tree_util.tree_leaves(in_batched)
        batched = [x for x, b in zip(leaves, flags, strict=True) if b]

        def call(batch_leaves):
            it = iter(batch_leaves)
            full = [next(it) if b else x for x, b in zip(leaves, flags, strict=True)]
            return fn(*jax.tree_util.tree_unflatten(tree, full))

        def looped(*batch_leaves):
            return jax.lax.map(call, list(batch_leaves))

        def vmapped(*batch_leaves):
            return jax.vmap(lambda *b: call(list(b)))(*batch_leaves)

        out = by_platform(*batched, cpu=looped, default=vmapped)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return _with_derivatives_of(by_instance, fn)
