r"""Control over what XLA recomputes: :func:`materialise` and :func:`sincos`.

Why this exists.  XLA:CPU fuses elementwise producers into their consumers and emits a fusion
as one loop over the elements of its *output*; every output element evaluates the expressions
it needs from scratch.  When a function of a state returns several components (``h(x)``
returns 4 measurements, its Jacobian 4 x nx entries) that share expensive pieces (the
sines and cosines of the arm angles, a Newton solve), the shared pieces are evaluated once per
output *component*, not once per state.  Batched over 1000 particles or Monte Carlo runs this
dominates: measured on model 2's ``h``, the trigonometry ran 4x per particle, in its noise
Jacobian 8x.  XLA's ``optimization_barrier`` does not stop it on CPU (the barrier is removed
before fusion); a conditional does, because a branch's result is a buffer.

:func:`materialise` is the identity.  Applied to a *batched* value (inside ``vmap``) on a CPU it
routes the value through a ``lax.cond`` whose predicate XLA cannot evaluate at compile time,
which makes XLA compute it into memory once for the whole batch; consumers read it.  On one
state (no ``vmap``) it does nothing, since there the extra kernel would cost more than the
recomputation (a few scalars); on other platforms it does nothing either.  Derivatives pass
through it unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["materialise", "sincos"]


def _through_conditional(x):
    """``x``, computed into a buffer: the result of a conditional.  The predicate is false only
    for a NaN first element, and then the other branch returns ``x * 1``, the same values;
    the two branches must differ in form, or XLA merges them and drops the conditional."""
    if x.size == 0 or not jnp.issubdtype(x.dtype, jnp.inexact):
        return x  # nothing to compute once (empty), or no float to route (ints, bools)
    flat = x.reshape(-1)
    return jax.lax.cond(flat[0] == flat[0], lambda v: v, lambda v: v * 1, x)


def _batched(x):
    return jax.lax.platform_dependent(x, cpu=_through_conditional, default=lambda v: v)


@jax.custom_batching.custom_vmap
def _materialise_vmap(x):
    return x


@_materialise_vmap.def_vmap
def _materialise_vmap_rule(axis_size, in_batched, x):
    (batched,) = in_batched
    return (_batched(x) if batched else x), batched


@jax.custom_jvp
def materialise(x: jax.Array) -> jax.Array:
    """Identity that, under ``vmap`` on a CPU, makes XLA compute ``x`` once (module docstring).

    Args:
        x: an array; only a non-empty floating-point one is routed (others pass unchanged).

    Returns:
        ``x``.  Its derivative is the identity (tangents are not materialised).
    """
    return _materialise_vmap(x)


@materialise.defjvp
def _materialise_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return materialise(x), dx


@jax.custom_jvp
def sincos(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""``(sin a, cos a)``, materialised under ``vmap`` (:func:`materialise`), with the
    derivative :math:`(\cos a\, da, -\sin a\, da)` taken from the same two values — so that
    forward-mode Jacobians reuse them instead of evaluating new cosines and sines.

    Args:
        a: angles, any shape.
    """
    sc = materialise(jnp.stack([jnp.sin(a), jnp.cos(a)]))
    return sc[0], sc[1]


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    s, c = sincos(a)
    return (s, c), (c * da, -s * da)
