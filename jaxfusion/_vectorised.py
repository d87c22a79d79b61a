r"""Elementwise pieces that XLA:CPU computes better in a form of our choosing, written with
JAX's public API only: :func:`materialise`, :func:`sincos`, :func:`log_many`.

Why :func:`materialise`.  XLA:CPU fuses elementwise producers into their consumers and emits a
fusion as one loop over the elements of its *output*, each element evaluating what it needs
from scratch.  A function of a state that returns several components sharing an expensive
piece (``h(x)`` of the arm angles' sines and cosines, the spring inverse) then evaluates that
piece once per output component; batched over particles or Monte Carlo runs this dominates.
XLA's ``optimization_barrier`` does not stop it on CPU (it is removed before fusion), a
conditional does, because a branch's result is a buffer.  :func:`materialise` is the
identity: under ``vmap`` on a CPU it routes the value through such a conditional, so XLA
computes it into memory once for the whole batch.  On one state, and on other platforms, it
does nothing.  Derivatives pass through it unchanged.

Why :func:`sincos` and :func:`log_many`.  XLA:CPU evaluates a float64 sine, cosine or
logarithm as a scalar library call, while multiplications and additions vectorise; for many
angles (the particles', a Monte Carlo batch's) a polynomial is faster.  Timings:
``docs/performance.md``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ._platform import by_platform

__all__ = ["log_many", "materialise", "sincos"]


def _through_conditional(x, key):
    """``x``, computed into a buffer: the result of a conditional.  The predicate is false only
    for a NaN first element of ``key``, and then the other branch returns ``x * 1``, the same
    values; the two branches must differ in form, or XLA merges them and drops the
    conditional.  ``key`` should be cheap and already computed (an input of ``x``'s
    computation): a predicate read from ``x`` itself made XLA compute ``x`` twice, once for
    the predicate and once, in another layout, for the conditional."""
    if x.size == 0 or not jnp.issubdtype(x.dtype, jnp.inexact):
        return x  # nothing to compute once (empty), or no float to route (ints, bools)
    k = key.reshape(-1)
    return jax.lax.cond(k[0] == k[0], lambda v: v, lambda v: v * 1, x)


def _batched(x, key):
    return by_platform(x, key, cpu=_through_conditional, default=lambda v, k: v)


@jax.custom_batching.custom_vmap
def _materialise_vmap(x, key):
    return x


@_materialise_vmap.def_vmap
def _materialise_vmap_rule(axis_size, in_batched, x, key):
    x_batched, key_batched = in_batched
    if not x_batched:
        return x, False
    # An unbatched key may be a constant (XLA would fold the predicate): then use x.
    usable = key_batched and key.size > 0 and jnp.issubdtype(key.dtype, jnp.inexact)
    return _batched(x, key if usable else x), True


@jax.custom_jvp
def _materialise(x, key):
    return _materialise_vmap(x, key)


@_materialise.defjvp
def _materialise_jvp(primals, tangents):
    (x, key), (dx, _) = primals, tangents
    return _materialise(x, key), dx


def materialise(x: jax.Array, key: jax.Array | None = None) -> jax.Array:
    """Identity that, under ``vmap`` on a CPU, makes XLA compute ``x`` once (module docstring).

    Args:
        x: an array; only a non-empty floating-point one is routed (others pass unchanged).
        key: optional floating array the routing's predicate reads one element of (default
            ``x``): pass an input of ``x``'s computation (see :func:`_through_conditional`).

    Returns:
        ``x``.  Its derivative is the identity (tangents are not materialised).
    """
    return _materialise(x, x if key is None else key)


# ---------------------------------------------------------------------------------------
# Sines and cosines of many float64 angles.  For many angles (a batch, or an explicit array of
# at least ``_POLY_MIN_SIZE``) :func:`sincos` uses a polynomial written in multiplications and
# additions, which XLA vectorises:
#
# * reduction: ``k = round(a 2/pi)``, ``r = a - k pi/2`` in ``[-pi/4, pi/4]`` with pi/2 split
#   in three parts (Cody & Waite); the first two have 33 significant bits, so ``k C_1`` and
#   ``k C_2`` are exact for ``|k| < 2^20``, and ``r`` is accurate to ~1e-16 absolute for
#   ``|a| < _POLY_LIMIT``;
# * ``sin r``, ``cos r``: their Taylor series to ``r^17`` and ``r^18`` (truncation below
#   ``5e-17`` on the interval), by Horner's rule;
# * the quadrant ``k mod 4`` swaps them and sets the signs.
#
# Accuracy: within 2 ulp of NumPy's ``sin``/``cos`` (tested).  The path is taken only if every
# angle of the array is finite and below ``_POLY_LIMIT`` in magnitude (one reduction and a
# ``lax.cond`` on the whole array; otherwise the library functions), only for float64, and
# only on CPU.  A ``cond``'s result is a buffer, so it is also materialised.
# ---------------------------------------------------------------------------------------
_PIO2_PARTS = (1.5707963267341256, 6.077100506303966e-11, 2.0222662487959506e-21)
_SIN_TAYLOR = tuple((-1) ** i / math.factorial(2 * i + 1) for i in range(1, 9))  # r^3 .. r^17
_COS_TAYLOR = tuple((-1) ** i / math.factorial(2 * i) for i in range(1, 10))  # r^2 .. r^18
_POLY_LIMIT = 1e5
_POLY_MIN_SIZE = 64


def _horner(z, coefficients):
    acc = coefficients[-1]
    for c in reversed(coefficients[:-1]):
        acc = acc * z + c
    return acc


def _parity(v):
    """``v mod 2`` (0 or 1) of integer-valued floats."""
    return v - 2.0 * jnp.floor(0.5 * v)


def _sincos_polynomial(a):
    """``stack([sin a, cos a])`` by range reduction and Taylor polynomials (note above)."""
    c1, c2, c3 = _PIO2_PARTS
    k = jnp.round(a * (2.0 / math.pi))
    r = ((a - k * c1) - k * c2) - k * c3
    z = r * r
    s = r + r * z * _horner(z, _SIN_TAYLOR)
    c = 1.0 + z * _horner(z, _COS_TAYLOR)
    odd = _parity(k) == 1.0  # quadrants 1 and 3 swap sine and cosine
    sin = jnp.where(odd, c, s) * (1.0 - 2.0 * _parity(jnp.floor(0.5 * k)))  # - in 2, 3
    cos = jnp.where(odd, s, c) * (1.0 - 2.0 * _parity(jnp.floor(0.5 * (k + 1.0))))  # - in 1, 2
    return jnp.stack([sin, cos])


def _sincos_library(a):
    return jnp.stack([jnp.sin(a), jnp.cos(a)])


def _sincos_many_cpu(a):
    small = jnp.all(jnp.abs(a) < _POLY_LIMIT)  # False for NaN and infinities
    return jax.lax.cond(small, _sincos_polynomial, _sincos_library, a)


def _sincos_values(a, batched: bool):
    """``stack([sin a, cos a])``: the polynomial path for many float64 angles on CPU, else the
    library functions (materialised when ``batched``, as :func:`materialise` does)."""
    if a.dtype == jnp.float64 and a.size >= _POLY_MIN_SIZE:
        return by_platform(a, cpu=_sincos_many_cpu, default=_sincos_library)
    out = _sincos_library(a)
    return _batched(out, a) if batched and a.size > 0 else out


@jax.custom_batching.custom_vmap
def _sincos_vmap(a):
    return _sincos_values(a, batched=False)


@_sincos_vmap.def_vmap
def _sincos_vmap_rule(axis_size, in_batched, a):
    if not in_batched[0]:
        return _sincos_values(a, batched=False), False
    return jnp.moveaxis(_sincos_values(a, batched=True), 0, 1), True  # batch axis first


@jax.custom_jvp
def sincos(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""``(sin a, cos a)``, with the derivative :math:`(\cos a\, da, -\sin a\, da)` taken from
    the same two values — so that forward-mode Jacobians reuse them instead of evaluating new
    cosines and sines.  Under ``vmap`` the values are computed once for the whole batch
    (materialised, :func:`materialise`); for many float64 angles (a batch, or an array of at
    least 64) on CPU by a vectorised polynomial, within 2 ulp of the library functions (note
    above); otherwise by ``jnp.sin`` and ``jnp.cos``.

    Args:
        a: angles, any shape.
    """
    sc = _sincos_vmap(a)
    return sc[0], sc[1]


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    s, c = sincos(a)
    return (s, c), (c * da, -s * da)


# ---------------------------------------------------------------------------------------
# Logarithms of many float64 numbers (the particle filter's Box-Muller draws take one per pair
# of normals).  :func:`log_many` uses, for arrays of at least ``_POLY_MIN_SIZE`` positive
# normal numbers on CPU, the classic reduction (as in fdlibm's ``log``):
# * ``x = 2^e m`` with ``m`` in ``[sqrt(1/2), sqrt(2))`` from the bits of ``x``;
# * ``f = m - 1``, ``s = f / (2 + f)``: ``log m = 2 atanh s = 2s + s R(s^2)`` with
#   ``R(z) = sum_k 2 z^k / (2k + 1)``, ``|s| <= 0.1716``, summed to ``k = 11`` (truncation below
#   ``1e-18`` relative), and ``log m = f - (f^2/2 - s (f^2/2 + R))`` to keep the rounding of the
#   large terms exact;
# * ``log x = e ln2_hi + (log m + e ln2_lo)`` with ``ln 2`` in two parts (``e ln2_hi`` exact).
#
# Accuracy: within 1 ulp of NumPy's ``log`` (tested).  Other values (zero, negative,
# subnormal, infinite, NaN) anywhere in the array send the whole array to the library (one
# ``lax.cond``); float32 and other platforms use the library.
# ---------------------------------------------------------------------------------------
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_LOG_SERIES = tuple(2.0 / (2 * k + 1) for k in range(1, 12))  # z^1 .. z^11
_TINY = 2.2250738585072014e-308  # smallest positive normal float64


def _log_polynomial(x):
    bits = jax.lax.bitcast_convert_type(x, jnp.uint64)
    e = (bits >> 52).astype(jnp.int32) - 1023  # x positive: no sign bit
    m = jax.lax.bitcast_convert_type(
        (bits & jnp.uint64(0x000FFFFFFFFFFFFF)) | jnp.uint64(0x3FF0000000000000), jnp.float64
    )  # in [1, 2)
    big = m > math.sqrt(2.0)
    m = jnp.where(big, 0.5 * m, m)
    e = (e + big.astype(jnp.int32)).astype(jnp.float64)
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    R = z * _horner(z, _LOG_SERIES)
    hfsq = 0.5 * f * f
    return e * _LN2_HI + (f - (hfsq - (s * (hfsq + R) + e * _LN2_LO)))


def _log_many_cpu(x):
    normal = jnp.all((x >= _TINY) & (x < jnp.inf))  # False for NaN
    return jax.lax.cond(normal, _log_polynomial, jnp.log, x)


@jax.custom_jvp
def log_many(x: jax.Array) -> jax.Array:
    """``log x`` (natural logarithm, derivative ``dx / x``); for a float64 array of at least 64
    positive normal numbers on CPU by the vectorised reduction above (within 1 ulp of the
    library function), otherwise ``jnp.log``.

    Args:
        x: any shape (under ``vmap``, the size of one instance counts: unlike :func:`sincos`
            there is no batching rule; the particle filter calls it on whole arrays).
    """
    if x.dtype == jnp.float64 and x.size >= _POLY_MIN_SIZE:
        return by_platform(x, cpu=_log_many_cpu, default=jnp.log)
    return jnp.log(x)


@log_many.defjvp
def _log_many_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return log_many(x), dx / x
