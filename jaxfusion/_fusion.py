r"""Control over how XLA:CPU compiles the filters: :func:`materialise`, :func:`sincos`,
:func:`small_matmul`, :func:`batch_specialised`, :func:`one_at_a_time` and :func:`one_kernel`
(used by the filters and by the models' functions, hence here, below both).  :func:`sincos`
also replaces XLA:CPU's scalar float64 sine and cosine by a vectorised polynomial where there
are many angles (the note above it).

Why this exists.  XLA:CPU fuses elementwise producers into their consumers and emits a fusion
as one loop over the elements of its *output*; every output element evaluates the expressions
it needs from scratch.  When a function of a state returns several components (``h(x)``
returns 4 measurements, its Jacobian 4 x nx entries) that share expensive pieces (the
sines and cosines of the arm angles, the spring inverse), the shared pieces are evaluated once per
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

:func:`one_kernel` is about the other cost of small programs on XLA:CPU: its runtime executes
a compiled program as a sequence of *thunks* (one per fusion, dot, copy, ...), each dispatched
separately, ~70-100 ns apiece.  A filter step is ~60 of them on 8 x 8 matrices, so dispatch,
not arithmetic, sets the speed (the EKF on model 1: ~6 µs per step of which the arithmetic is
well under 1).  XLA:CPU can instead compile a computation into one function, a single thunk,
with its legacy emitter: it does so by itself for while loops that touch under 1 KiB
(``SmallWhileLoopHoistingPass``, which tags the loop as a ``call`` with the frontend attribute
``xla_cpu_small_call``).  :func:`one_kernel` puts such a tagged, non-inlined ``call`` around a
function of our choosing, on CPU only; elsewhere it is a plain ``jax.jit``.  Use it only for
functions without custom calls (LAPACK), matrix products, scatters, sorts or reductions of
4096 or more entries: the legacy emitter cannot compile those (and it checks: see
:func:`one_kernel`).  The environment
variable ``JAXFUSION_ONE_KERNEL=0`` turns the tagging off (same values, the ordinary thunks),
should a program ever trip XLA's legacy emitter.
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.extend as jex
import jax.numpy as jnp
from jax._src.interpreters import partial_eval as pe  # dce_jaxpr: no public equivalent
from jax.interpreters import batching, mlir
from jaxlib.mlir import ir

__all__ = [
    "batch_specialised",
    "log_many",
    "materialise",
    "one_at_a_time",
    "one_kernel",
    "sincos",
    "small_matmul",
]


def _through_conditional(x, key):
    """``x``, computed into a buffer: the result of a conditional.  The predicate is false only
    for a NaN first element of ``key``, and then the other branch returns ``x * 1``, the same
    values; the two branches must differ in form, or XLA merges them and drops the
    conditional.  ``key`` should be cheap and already computed (an input of ``x``'s
    computation): a predicate read from ``x`` itself made XLA compute ``x`` twice, once for
    the predicate and once, in another layout, for the conditional (measured on ``sincos``)."""
    if x.size == 0 or not jnp.issubdtype(x.dtype, jnp.inexact):
        return x  # nothing to compute once (empty), or no float to route (ints, bools)
    k = key.reshape(-1)
    return jax.lax.cond(k[0] == k[0], lambda v: v, lambda v: v * 1, x)


def _batched(x, key):
    return jax.lax.platform_dependent(x, key, cpu=_through_conditional, default=lambda v, k: v)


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
# Sines and cosines of many float64 angles.  XLA:CPU evaluates a float64 sine or cosine as a
# scalar library call, ~10-20 ns each on this project's machines (a float64 ``exp`` is
# vectorised, ~0.3 ns); the arm's trigonometry of 1000 particles or Monte Carlo runs is a
# large part of a filter step.  For many angles (a batch, or an explicit array of at least
# ``_POLY_MIN_SIZE``) :func:`sincos` therefore uses a polynomial written in multiplications and
# additions, which XLA vectorises (measured: 4000 angles, 100 -> 18 µs for both functions):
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
# only on CPU.  A ``cond``'s result is a buffer, so it is also materialised (module docstring).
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
        return jax.lax.platform_dependent(a, cpu=_sincos_many_cpu, default=_sincos_library)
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
# Logarithms of many float64 numbers.  Like sine and cosine, XLA:CPU's float64 ``log`` is a
# scalar library call (~7-16 ns each here); the particle filter's Box-Muller draws take one per
# pair of normals.  :func:`log_many` uses, for arrays of at least ``_POLY_MIN_SIZE`` positive
# normal numbers on CPU, the classic reduction (as in fdlibm's ``log``):
#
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
        return jax.lax.platform_dependent(x, cpu=_log_many_cpu, default=jnp.log)
    return jnp.log(x)


@log_many.defjvp
def _log_many_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return log_many(x), dx / x


# ---------------------------------------------------------------------------------------
# Small matrix products.  On the state sizes of this toolkit (nx ~ 4..8) XLA:CPU runs every
# ``dot`` as a separate library call whose fixed cost dwarfs the arithmetic, and batched
# (under ``vmap``) tiny dots are slow as well.  Below these sizes we write ``A @ B`` as a sum of
# ``k`` outer products, elementwise: XLA fuses it into one loop, fast alone and batched, and it
# never rounds float32 through TF32 on GPUs.  Its tangent uses ordinary matmuls (``custom_jvp``)
# so that reverse mode transposes dots, not a long chain of slices, and compiles quickly.
# ---------------------------------------------------------------------------------------
_MM_MAX = 512  # m * k * n up to which A @ B is written elementwise (nx <= 8; measured)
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
    # matrix product is ~1.5x faster there (measured: vmap of the EKF over 1000 runs).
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
    :func:`one_kernel` (a ``dot`` does not)."""
    k = A.shape[1]
    n = B.shape[1] if B.ndim == 2 else 1
    if k == 0 or k > _MM_K_MAX or A.shape[0] * k * n > _MM_MAX:
        return _matmul(A, B)
    return _mm_small(A, B)


def batch_specialised(unbatched, batched):
    """One function from two implementations of it: ``unbatched(*arrays)`` on a single
    instance and ``jax.vmap(batched)`` under ``vmap`` (a ``custom_vmap`` rule); derivatives are
    ``batched``'s (``jax.jvp``; ``custom_vmap`` alone has none).  Both must return the same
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

    return _with_derivatives_of(by_instance, batched)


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
    the unbatched program's one-kernel form (:func:`one_kernel`) away: measured, the particle
    filter on model 2 under ``vmap`` over 16 keys, µs per run-step, batched -> one at a time,
    bootstrap 100 particles 16.1 -> 9.8, 1000: 157 -> 92; EKF proposal at every particle,
    1000: 373 -> 243 (``benchmarks/pf_vmap.py``; at 10 particles, 64 keys, 3.5 -> 3.1).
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

        out = jax.lax.platform_dependent(*batched, cpu=looped, default=vmapped)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return _with_derivatives_of(by_instance, fn)


# ---------------------------------------------------------------------------------------
# one_kernel
# ---------------------------------------------------------------------------------------
# Frontend attributes of the call: ``inlineable="false"`` keeps XLA's call inliner away from it
# (call_inliner.cc); ``xla_cpu_small_call="true"`` makes the CPU thunk emitter compile the
# callee as one kernel with the legacy IR emitter (the tag SmallWhileLoopHoistingPass puts on
# small while loops).
_ONE_KERNEL_ATTRIBUTES = {"inlineable": "false", "xla_cpu_small_call": "true"}

# StableHLO operations the legacy emitter is known to compile inside such a call.  Anything
# else (dot_general and rank >= 3 reductions, which XLA:CPU hands to its YNNPACK fusions;
# custom calls such as LAPACK; scatter; sort; ...) leaves the call an ordinary one.
_SAFE_OPS = frozenset(
    "stablehlo." + name
    for name in (
        "abs add and atan2 bitcast_convert broadcast_in_dim case cbrt ceil clamp compare "
        "concatenate constant convert cosine divide dynamic_slice dynamic_update_slice "
        "exponential exponential_minus_one floor gather get_tuple_element if iota is_finite "
        "log log_plus_one logistic maximum minimum multiply negate not optimization_barrier or "
        "pad power reduce remainder reshape return reverse round_nearest_even rsqrt select "
        "shift_left shift_right_arithmetic shift_right_logical sign sine slice sqrt subtract "
        "tan tanh transpose tuple while xor"
    ).split()
) | {"func.call", "func.return", "chlo.erf", "chlo.erf_inv"}


# XLA:CPU hands a reduction whose operand has at least this many elements to a YNNPACK fusion
# (``IsInstructionPreferredByYnn`` in xla/backends/cpu/ynn_support.cc), which the legacy
# emitter cannot compile ("Fusion kind not implemented on CPU"); measured: the particle
# filter's weighted mean of 1000 x 6 particles.  Larger reductions leave the call ordinary.
_YNN_MIN_ELEMENTS = 4096


def _too_large_reduction(value) -> bool:
    t = ir.RankedTensorType(value.type)
    return t.rank > 2 or math.prod(t.shape) >= _YNN_MIN_ELEMENTS


def _callee(module, call):
    name = ir.FlatSymbolRefAttr(call.attributes["callee"]).value
    return ir.SymbolTable(module.operation)[name]


def _compilable(module, op, seen) -> bool:
    """Whether every operation nested in ``op`` (through regions and called functions) is one
    the legacy emitter compiles (``_SAFE_OPS``; reductions of rank <= 2 only)."""
    for region in op.regions:
        for block in region.blocks:
            for inner in block.operations:
                name = inner.operation.name
                if name not in _SAFE_OPS:
                    return False
                if name == "stablehlo.reduce":
                    if any(_too_large_reduction(v) for v in inner.operands):
                        return False
                if name == "func.call":
                    callee = _callee(module, inner)
                    key = ir.StringAttr(callee.attributes["sym_name"]).value
                    if key not in seen:
                        seen.add(key)
                        if not _compilable(module, callee, seen):
                            return False
                elif not _compilable(module, inner.operation, seen):
                    return False
    return True


def _tag_lowering(ctx, *values):
    """Attach ``_ONE_KERNEL_ATTRIBUTES`` to the ``func.call`` producing ``values`` if its callee
    is compilable as one kernel; otherwise (or on any surprise) leave it alone."""
    if os.environ.get("JAXFUSION_ONE_KERNEL", "1") == "0":
        return list(values)
    try:
        call = values[0].owner
        call = call.operation if hasattr(call, "operation") else call
        if call.name == "func.call" and all(
            (v.owner.operation if hasattr(v.owner, "operation") else v.owner) == call
            for v in values
        ):
            module = ctx.module_context.module
            if _compilable(module, _callee(module, call), set()):
                attrs = {}
                if "mhlo.frontend_attributes" in call.attributes:
                    old = ir.DictAttr(call.attributes["mhlo.frontend_attributes"])
                    attrs = {old[i].name: old[i].attr for i in range(len(old))}
                for k, v in _ONE_KERNEL_ATTRIBUTES.items():
                    attrs[k] = ir.StringAttr.get(v)
                call.attributes["mhlo.frontend_attributes"] = ir.DictAttr.get(attrs)
    except Exception:  # noqa: BLE001 - an unexpected IR shape only costs the speed-up
        pass
    return list(values)


_tag_p = jex.core.Primitive("jaxfusion_one_kernel")
_tag_p.multiple_results = True
_tag_p.def_impl(lambda *xs: list(xs))
_tag_p.def_abstract_eval(lambda *avals: list(avals))
batching.primitive_batchers[_tag_p] = lambda args, dims: (list(args), list(dims))
mlir.register_lowering(_tag_p, _tag_lowering, cacheable=False)


def _kernel_call(flat_fn, inputs):
    """``flat_fn(*inputs)`` (flat lists in and out) as a tagged call on CPU; batched and
    differentiated it is the plain ``jax.jit(flat_fn)`` (:func:`batch_specialised`)."""
    plain = jax.jit(flat_fn)

    def cpu(*xs):
        # The barrier keeps XLA from propagating constant arguments into the callee, which
        # would leave parameters without uses: the legacy emitter aborts on those.
        out = plain(*jax.lax.optimization_barrier(xs))
        return _tag_p.bind(*out) if out else out

    def unbatched(*xs):
        return jax.lax.platform_dependent(*xs, cpu=cpu, default=plain)

    # Batched, the operations are as wide as the batch and their dispatch no longer
    # dominates; the legacy emitter vectorises them worse than the fusion emitters
    # (measured: vmap of the EKF over 1000 runs, 2.4-3.0 µs per run-step as one kernel
    # vs 2.2-2.4 without).  So no kernel under vmap: the ordinary batched program.
    return batch_specialised(unbatched, plain)(*inputs)


def one_kernel(fn):
    """``fn`` (a function of arrays, pytrees in and out), compiled on a CPU as one kernel.

    Returns a function with ``fn``'s signature and values.  On a CPU, the body is a
    ``jax.jit`` of ``fn`` whose call XLA neither inlines nor splits into thunks (module
    docstring), provided every operation in it is one the legacy emitter compiles (checked on
    the lowered program; if not, it is an ordinary call).  On other platforms it is
    ``jax.jit(fn)``.  Under ``vmap`` it is the ordinary batched program (there the
    operations are as wide as the batch and one kernel measured slower), and derivatives are
    those of ``jax.jit(fn)``, compiled the ordinary way.  Values ``fn`` closes over (traced ones
    included) become explicit arguments of the call.
    """

    @functools.wraps(fn)
    def call(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        out_tree = jax.tree_util.tree_structure(out_shape)
        inputs = [*closed.consts, *jax.tree_util.tree_leaves(args)]
        try:
            # Inputs the body does not use are dropped: the legacy emitter aborts the process
            # on a call parameter without uses (a CHECK in IrEmitter::EmitGlobalBufferPointer).
            jaxpr = pe.convert_constvars_jaxpr(closed.jaxpr)
            jaxpr, used = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
        except Exception:  # noqa: BLE001 - JAX internals moved: no kernel, same values
            return jax.jit(fn)(*args)
        inputs = [x for x, u in zip(inputs, used, strict=True) if u]
        body = jex.core.jaxpr_as_fun(jex.core.ClosedJaxpr(jaxpr, []))
        out = _kernel_call(lambda *xs: body(*xs), inputs)
        return jax.tree_util.tree_unflatten(out_tree, out)

    return call
