r""":func:`one_kernel`: a function compiled by XLA:CPU as a single kernel.

Why.  XLA:CPU executes a compiled program as a sequence of separately dispatched *thunks*
(one per fusion, dot, copy, ...).  A filter step on 8 x 8 matrices is dozens of them, each a
fraction of a microsecond of arithmetic, so dispatch, not arithmetic, sets the speed.  XLA:CPU
can instead compile a computation into one function, a single thunk, with its legacy IR
emitter: it does so by itself for while loops that touch under 1 KiB
(``SmallWhileLoopHoistingPass``, which turns the loop into a ``call`` with the frontend
attribute ``xla_cpu_small_call``).  :func:`one_kernel` puts such a tagged, non-inlined
``call`` around a function of our choosing, on CPU only; elsewhere it is a plain ``jax.jit``.

The legacy emitter cannot compile custom calls (LAPACK), matrix products, scatters, sorts or
reductions of :data:`LARGE_REDUCTION` or more entries; the lowered program is checked and such
a call is left an ordinary one.

Derivatives.  The call sits between two identity primitives, ``enter`` (its inputs) and
``leave`` (its outputs, whose lowering tags the call producing them).  JAX differentiates the
call itself as any ``jax.jit`` (its JVP, the known and linear halves of that JVP, the
transpose of the linear half: each a call); the two primitives' JVP, transposition and
dead-code rules carry the tag to every one of those calls, so ``jax.jvp`` and ``jax.grad`` of a
kernel run as kernels too (when they qualify, checked like the primal).  ``vmap`` drops the
tags: batched, the ordinary program is the faster one.

Private APIs used, all imported here and nowhere else: ``jax._src.interpreters.partial_eval``
(dead-code elimination of a jaxpr: a call parameter without uses aborts the legacy emitter;
and its table of dead-code rules), ``jax.interpreters.ad`` (JVP and transpose rules),
``jaxlib.mlir.ir`` (to inspect the callee and set the attributes) and the lowering registry
``jax.interpreters.mlir``.  If any is missing or changed, :func:`one_kernel` is ``jax.jit``
and :mod:`._switch` warns once.
"""

from __future__ import annotations

import functools
import math

import jax

from .._batching import batch_specialised
from .._platform import by_platform
from . import _switch

__all__ = ["LARGE_REDUCTION", "one_kernel"]

# XLA:CPU hands a reduction whose operand has at least this many elements to a YNNPACK fusion
# (``IsInstructionPreferredByYnn`` in xla/backends/cpu/ynn_support.cc), which the legacy
# emitter cannot compile ("Fusion kind not implemented on CPU").  Callers that want one kernel
# (the particle filter's sums over its cloud) keep their reductions below it.
LARGE_REDUCTION = 4096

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

try:
    import jax.extend as jex
    from jax._src.interpreters import partial_eval as pe  # dce_jaxpr: no public equivalent
    from jax.interpreters import ad, batching, mlir
    from jaxlib.mlir import ir
    from jaxlib.mlir.dialects import stablehlo as hlo

    _convert_constvars_jaxpr, _dce_jaxpr = pe.convert_constvars_jaxpr, pe.dce_jaxpr
except Exception as e:  # noqa: BLE001 - any failure only costs the speed-up
    _switch.mark_unavailable(f"cannot import JAX's internals: {type(e).__name__}: {e}")


def _small_reduction(op) -> bool:
    """A reduction the legacy emitter compiles: under :data:`LARGE_REDUCTION` entries, and of
    rank <= 2 or over one dimension of size > 1.  (The emitter aborts the process on a rank-3
    reduction over a dimension of size 1 -- ``ir_emitter.cc``: "All or none of the slices
    should have an explicit index" -- and multi-dimension ones are not needed.)"""
    t = ir.RankedTensorType(op.operands[0].type)
    if math.prod(t.shape) >= LARGE_REDUCTION:
        return False
    dims = list(ir.DenseI64ArrayAttr(op.attributes["dimensions"]))
    return t.rank <= 2 or (len(dims) == 1 and t.shape[dims[0]] > 1)


def _callee(module, call):
    name = ir.FlatSymbolRefAttr(call.attributes["callee"]).value
    return ir.SymbolTable(module.operation)[name]


def _compilable(module, op, seen) -> bool:
    """Whether every operation nested in ``op`` (through regions and called functions) is one
    the legacy emitter compiles (``_SAFE_OPS``; small reductions, :func:`_small_reduction`)."""
    for region in op.regions:
        for block in region.blocks:
            for inner in block.operations:
                name = inner.operation.name
                if name not in _SAFE_OPS:
                    return False
                if name == "stablehlo.reduce" and not _small_reduction(inner.operation):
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


def _integer_scalar_operand(call) -> bool:
    """Whether ``call`` takes an integer scalar.  A derivative's call built outside ``jit`` (an
    eager ``jax.grad``) receives such residuals -- loop counters, a platform index -- which
    XLA's simplifications can leave without uses inside the callee, and the legacy emitter
    aborts the process on a callee parameter without uses (``ir_emitter.cc``: "All or none of
    the slices should have an explicit index"); such a derived call stays an ordinary one."""
    for v in call.operands:
        t = ir.ShapedType(v.type)
        if t.has_rank and t.rank == 0 and str(t.element_type).startswith(("i", "ui")):
            return True
    return False


def _operation(value):
    owner = value.owner
    return owner.operation if hasattr(owner, "operation") else owner


def _tag_call(module, call, derived: bool = False) -> None:
    """Give ``call`` the one-kernel attributes if its callee is compilable as one kernel, behind
    an optimisation barrier on its operands: it keeps XLA from propagating constant arguments
    into the callee, which would leave parameters without uses (the legacy emitter aborts on
    those).  ``derived``: the call is a derivative's (see :func:`_integer_scalar_operand`)."""
    if derived and _integer_scalar_operand(call):
        return
    if not _compilable(module, _callee(module, call), set()):
        return
    attrs = {}
    if "mhlo.frontend_attributes" in call.attributes:
        old = ir.DictAttr(call.attributes["mhlo.frontend_attributes"])
        attrs = {old[i].name: old[i].attr for i in range(len(old))}
    if all(k in attrs for k in _ONE_KERNEL_ATTRIBUTES):
        return  # already tagged (a derivative tags a call once per output group)
    for k, v in _ONE_KERNEL_ATTRIBUTES.items():
        attrs[k] = ir.StringAttr.get(v)
    call.attributes["mhlo.frontend_attributes"] = ir.DictAttr.get(attrs)
    operands = list(call.operands)
    if operands:
        with ir.InsertionPoint(call), call.location:
            barrier = hlo.OptimizationBarrierOp(operands)
        for i, v in enumerate(barrier.results):
            call.operands[i] = v


def _tag_lowering(ctx, *values, strict):
    """Tag the ``func.call`` producing ``values`` (:func:`_tag_call`).  ``strict``: the values
    of a :func:`one_kernel` call itself, which must come from one ``func.call`` (anything else
    is an unexpected IR shape and turns the fast path off, warned); otherwise the values of a
    derivative of one (a JVP, its linear part or its transpose), tagged where they come
    from a call and left alone where not (a symbolic zero, say)."""
    if not _switch.fast_path_enabled():
        return list(values)
    try:
        module = ctx.module_context.module
        if strict:
            call = _operation(values[0])
            if call.name != "func.call" or any(_operation(v) != call for v in values):
                raise TypeError(f"the tagged values come from {call.name}, not from one func.call")
            _tag_call(module, call)
        else:
            for v in values:
                op = _operation(v)
                if op.name == "func.call":
                    _tag_call(module, op, derived=True)
    except Exception as e:  # noqa: BLE001 - an unexpected IR shape only costs the speed-up
        _switch.mark_unavailable(f"unexpected lowered program: {type(e).__name__}: {e}")
        _switch.warn_if_off()
    return list(values)


def _bind_nonzero(p, values, **params):
    """``p.bind`` on the values that are not symbolic zeros (``ad.Zero``), the zeros kept."""
    live = [v for v in values if type(v) is not ad.Zero]
    out = iter(p.bind(*live, **params) if live else [])
    return [v if type(v) is ad.Zero else next(out) for v in values]


def _register():
    """The two identity primitives around a kernel's call, ``enter(inputs)`` and
    ``leave(outputs)``; ``leave``'s lowering tags the call producing its operands.  Their
    derivative rules carry the tags over to the calls JAX derives from the kernel's: the JVP
    tags the JVP's call, and since transposition swaps them (``enter``'s transpose is a
    ``leave`` of the cotangents the transposed call produces), reverse mode tags the linear
    part's transposed call too.  So JVPs and gradients of a kernel run as kernels."""
    enter = jex.core.Primitive("jaxfusion_kernel_enter")
    leave = jex.core.Primitive("jaxfusion_kernel_leave")
    for p in (enter, leave):
        p.multiple_results = True
        p.def_impl(lambda *xs, **_: list(xs))
        p.def_abstract_eval(lambda *avals, **_: list(avals))
        batching.primitive_batchers[p] = lambda args, dims, **_: (list(args), list(dims))
    mlir.register_lowering(enter, lambda ctx, *xs: list(xs))
    try:
        # The rule inspects the caller's module, so its lowering must not be cached apart.
        mlir.register_lowering(leave, _tag_lowering, cacheable=False)
    except TypeError:  # jax < 0.6: no lowering cache, no keyword
        mlir.register_lowering(leave, _tag_lowering)

    def enter_jvp(primals, tangents):
        return enter.bind(*primals), _bind_nonzero(enter, tangents)

    def leave_jvp(primals, tangents, *, strict):
        return leave.bind(*primals, strict=strict), _bind_nonzero(leave, tangents, strict=False)

    def enter_transpose(cts, *args):
        return _bind_nonzero(leave, cts, strict=False)

    def leave_transpose(cts, *args, strict):
        cts = [ad.instantiate_zeros(c) for c in cts]
        return enter.bind(*cts)

    def leave_dce(used_outputs, eqn):
        # A gradient uses the residuals of a kernel's forward pass, not its outputs; the tag
        # must survive on one of them (the smallest, so the call keeps computing only it).
        keep = list(used_outputs)
        if not any(keep):
            sizes = [math.prod(v.aval.shape) for v in eqn.invars]
            keep[sizes.index(min(sizes))] = True
        pick = lambda vs: [v for v, k in zip(vs, keep, strict=True) if k]  # noqa: E731
        return keep, eqn.replace(invars=pick(eqn.invars), outvars=pick(eqn.outvars))

    pe.dce_rules[leave] = leave_dce
    ad.primitive_jvps[enter], ad.primitive_jvps[leave] = enter_jvp, leave_jvp
    ad.primitive_transposes[enter] = enter_transpose
    ad.primitive_transposes[leave] = leave_transpose
    return enter, leave


_enter_p = _leave_p = None
if _switch.possible():
    try:
        _enter_p, _leave_p = _register()
    except Exception as e:  # noqa: BLE001
        _switch.mark_unavailable(f"cannot register the lowering: {type(e).__name__}: {e}")


def _kernel_call(flat_fn, inputs):
    """``flat_fn(*inputs)`` (flat lists in and out) as a tagged call on CPU, its JVP and
    gradient as tagged calls too (:func:`_register`); batched it is the plain
    ``jax.jit(flat_fn)``."""
    plain = jax.jit(flat_fn)

    def cpu(*xs):
        out = plain(*_enter_p.bind(*xs))
        return _leave_p.bind(*out, strict=True) if out else out

    def unbatched(*xs):
        return by_platform(*xs, cpu=cpu, default=plain)

    # Batched, the operations are as wide as the batch and their dispatch no longer
    # dominates, and the legacy emitter vectorises them worse than the fusion emitters: no
    # kernel under vmap, the ordinary batched program.
    return batch_specialised(unbatched, plain, derivatives=unbatched)(*inputs)


def _dead_code_eliminated(closed):
    """The jaxpr of ``closed`` with its constants as leading inputs, and which inputs it uses."""
    jaxpr = _convert_constvars_jaxpr(closed.jaxpr)
    return _dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))


def one_kernel(fn):
    """``fn`` (a function of arrays, pytrees in and out), compiled on a CPU as one kernel.

    Returns a function with ``fn``'s signature and values.  On a CPU, the body is a
    ``jax.jit`` of ``fn`` whose call XLA neither inlines nor splits into thunks (module
    docstring), provided every operation in it is one the legacy emitter compiles (checked on
    the lowered program; if not, it is an ordinary call).  On other platforms, and where the
    fast path is off (:func:`~jaxfusion._xla.fast_path_enabled`), it is ``jax.jit(fn)``.
    Derivatives are those of ``jax.jit(fn)`` (the same values); their JVP and gradient
    programs are kernels as well (module docstring).  Under ``vmap`` it is the ordinary
    batched program, and so are its batched derivatives.  Values ``fn`` closes over (traced
    ones included) become explicit arguments of the call.
    """
    plain = jax.jit(fn)

    @functools.wraps(fn)
    def call(*args):
        if not _switch.fast_path_enabled():
            _switch.warn_if_off()
            return plain(*args)
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        out_tree = jax.tree_util.tree_structure(out_shape)
        inputs = [*closed.consts, *jax.tree_util.tree_leaves(args)]
        try:
            # Inputs the body does not use are dropped: the legacy emitter aborts the process
            # on a call parameter without uses (a CHECK in IrEmitter::EmitGlobalBufferPointer).
            jaxpr, used = _dead_code_eliminated(closed)
        except Exception as e:  # noqa: BLE001 - JAX internals moved: no kernel, same values
            _switch.mark_unavailable(f"jaxpr dead-code elimination failed: {type(e).__name__}")
            _switch.warn_if_off()
            return plain(*args)
        inputs = [x for x, u in zip(inputs, used, strict=True) if u]
        body = jex.core.jaxpr_as_fun(jex.core.ClosedJaxpr(jaxpr, []))
        out = _kernel_call(lambda *xs: body(*xs), inputs)
        return jax.tree_util.tree_unflatten(out_tree, out)

    return call
