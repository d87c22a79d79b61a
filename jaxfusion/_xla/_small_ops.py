r""":func:`fusible`: a function with its small matrix products, linear solves and constant-index
scatters written elementwise, so that a model written in plain ``jnp`` compiles into one kernel.

Why.  :func:`~jaxfusion._xla.one_kernel` compiles a filter's scan as a single XLA:CPU kernel
only if every operation in it is one the legacy emitter compiles, and a user's plain model is
full of operations that are not: ``jnp.linalg.solve`` / ``inv`` (LAPACK custom calls behind
``custom_linear_solve``), ``@`` (``dot_general``), ``x.at[i:j].set(v)`` (``scatter``).  On the
state sizes of a robot model all three are a few dozen multiplications, so :func:`fusible`
traces the function to a jaxpr and evaluates it again, equation by equation, replacing

- ``dot_general`` of rank <= 2 operands (one contracted dimension, no batch dimensions, every
  dimension at most :data:`MAX_DIM`) by :func:`~jaxfusion._linalg.small_matmul`;
- ``custom_linear_solve`` with at most :data:`MAX_UNKNOWNS` unknowns (what ``jnp.linalg.solve``
  and ``inv`` build; a matrix right-hand side counts its rows) by Gaussian elimination with
  partial pivoting written on the entries, the matrix taken from the solve's own ``matvec``
  (the operand of ``A @ x``; for any other operator on vectors, its columns), so it is right
  for any linear operator; the LU factorisation it no longer needs is never evaluated;
- ``scatter`` / ``scatter-add`` of one window at constant, in-bounds start indices (what
  ``x.at[static slices].set / add`` builds) by a ``pad`` and a ``select`` / an ``add``;
- ``broadcast_in_dim`` that only inserts dimensions of size 1 (``jnp.array([[a, b], [c, d]])``
  builds them) by a ``reshape``, whose transpose the kernel compiles;

and binding every other equation as it was (nested ``jit`` calls are evaluated the same way).
Integer bookkeeping on constants (the scatter's start indices) is evaluated at trace time.

Values are those of the original function up to rounding (the same algorithms, another order
of operations); derivatives are autodiff of the rewritten form, equal to those of the original
up to rounding.  This reads jaxprs (``jax.make_jaxpr``, equations, ``Primitive.bind``), which
is below JAX's stable API: any failure falls back to the original function with one
:class:`~jaxfusion._xla.FastPathWarning`, and the fast-path switch turns it off.
"""

from __future__ import annotations

import contextlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._linalg import small_matmul
from . import _switch

__all__ = ["MAX_DIM", "MAX_UNKNOWNS", "fusible"]

MAX_DIM = 16
"""Largest dimension of a matrix product :func:`fusible` writes elementwise."""

MAX_UNKNOWNS = 8
"""Largest number of unknowns of a linear solve :func:`fusible` writes elementwise."""

try:
    from jax.extend.core import Literal as _Literal
except Exception as e:  # noqa: BLE001 - any failure only costs the speed-up
    _switch.mark_unavailable(f"cannot import jax.extend.core: {type(e).__name__}: {e}")

_CALLS = frozenset({"pjit", "jit", "closed_call", "core_call"})

# Primitives evaluated at trace time when all their operands are constants: the integer
# arithmetic that builds a scatter's start indices.
_FOLD = frozenset(
    "iota broadcast_in_dim concatenate convert_element_type reshape squeeze expand_dims "
    "add sub mul neg select_n lt gt le ge eq ne and or not max min clamp slice transpose "
    "dynamic_slice".split()
)

_warned = False
_nothing = contextlib.nullcontext


def _is_constant(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _floating(*avals) -> bool:
    return all(jnp.issubdtype(a.dtype, jnp.floating) for a in avals)


# ---------------------------------------------------------------------------------------
# The rewrites
# ---------------------------------------------------------------------------------------
def _dot_ok(eqn) -> bool:
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    la, ra = eqn.invars[0].aval, eqn.invars[1].aval
    return (
        not lb
        and not rb
        and len(lc) == 1
        and la.ndim in (1, 2)
        and ra.ndim in (1, 2)
        and max(la.shape + ra.shape) <= MAX_DIM
        and _floating(la, ra, eqn.outvars[0].aval)
    )


def _dot(eqn, lhs, rhs):
    (lc, rc), _ = eqn.params["dimension_numbers"]
    out = eqn.outvars[0].aval
    A = lhs.T if lhs.ndim == 2 and lc == (0,) else lhs  # (m, k) or (k,)
    B = rhs.T if rhs.ndim == 2 and rc == (1,) else rhs  # (k, n) or (k,)
    # Products with a vector as sums over k of columns times entries, without reductions or
    # (1, k) matrices: the transposes of those are reductions over size-1 dimensions (under
    # vmap, rank 3), which abort the one-kernel emitter (see _one_kernel._small_reduction).
    if A.ndim == 2 and B.ndim == 2:
        C = small_matmul(A, B)
    else:
        k = A.shape[-1]
        a = [lax.index_in_dim(A, i, A.ndim - 1, keepdims=False) for i in range(k)]
        b = [lax.index_in_dim(B, i, 0, keepdims=False) for i in range(k)]
        C = a[0] * b[0]
        for i in range(1, k):
            C = C + a[i] * b[i]
    return C.astype(out.dtype)


def _inserts_unit_dims(eqn) -> bool:
    """Whether a ``broadcast_in_dim`` only inserts dimensions of size 1 (keeps the order)."""
    op, out = eqn.invars[0].aval, eqn.outvars[0].aval
    dims = tuple(eqn.params["broadcast_dimensions"])
    return (
        len(eqn.invars) == 1
        and op.size == out.size
        and dims == tuple(sorted(dims))
        and all(out.shape[d] == n for d, n in zip(dims, op.shape, strict=True))
    )


def _solve_split(eqn):
    """``(matvec consts, b operands)`` of a ``custom_linear_solve`` equation."""
    lengths = eqn.params["const_lengths"]
    n_consts = sum(lengths)
    return eqn.invars[: lengths.matvec], eqn.invars[n_consts:]


def _matrix_product_const(mv) -> tuple[int, bool] | None:
    """``(index of A among the matvec constants, rows)`` when ``matvec`` is ``x -> A @ x``
    (``rows=False``) or ``X -> (A @ X^T)^T``, ``A`` applied to each row of ``X`` (``rows=True``;
    what ``jnp.linalg.solve`` builds for a matrix right-hand side); otherwise None."""
    jaxpr = mv.jaxpr
    if mv.consts or not 1 <= len(jaxpr.eqns) <= 2 or jaxpr.eqns[0].primitive.name != "dot_general":
        return None
    dot, x, rows = jaxpr.eqns[0], jaxpr.invars[-1], len(jaxpr.eqns) == 2
    (lc, rc), (lb, rb) = dot.params["dimension_numbers"]
    lhs, rhs = dot.invars
    if lb or rb or lc != (1,) or rc != ((1,) if rows else (0,)) or rhs is not x:
        return None
    if rows:
        tr = jaxpr.eqns[1]
        if tr.primitive.name != "transpose" or tr.params["permutation"] != (1, 0):
            return None
        if tr.invars[0] is not dot.outvars[0] or tr.outvars != jaxpr.outvars:
            return None
    elif dot.outvars != jaxpr.outvars:
        return None
    if lhs not in jaxpr.invars[:-1] or lhs.aval.ndim != 2:
        return None
    if lhs.aval.shape[0] != lhs.aval.shape[1] or x.aval.ndim != (2 if rows else 1):
        return None
    return jaxpr.invars.index(lhs), rows


def _solve_ok(eqn) -> bool:
    mv = eqn.params["jaxprs"].matvec
    _, bs = _solve_split(eqn)
    if mv is None or len(bs) != 1 or not _floating(bs[0].aval):
        return False
    if _matrix_product_const(mv) is not None:
        return bs[0].aval.shape[-1] <= MAX_UNKNOWNS
    return bs[0].aval.ndim == 1 and bs[0].aval.size <= MAX_UNKNOWNS


def _gauss_solve(A, b):
    """``A^{-1} b`` for a small dense ``A (n, n)`` and ``b (n,)`` or ``(n, k)``: Gaussian
    elimination with partial pivoting (row swaps by selects) and back substitution, on the
    entries of ``A`` and the rows of ``b``."""
    n = A.shape[0]
    rows = [[A[i, j] for j in range(n)] + [b[i]] for i in range(n)]
    for j in range(n):
        for i in range(j + 1, n):
            swap = jnp.abs(rows[i][j]) > jnp.abs(rows[j][j])
            top, low = rows[j][j:], rows[i][j:]
            rows[j][j:] = [jnp.where(swap, lo, tp) for tp, lo in zip(top, low, strict=True)]
            rows[i][j:] = [jnp.where(swap, tp, lo) for tp, lo in zip(top, low, strict=True)]
        for i in range(j + 1, n):
            factor = rows[i][j] / rows[j][j]
            for c in range(j + 1, n + 1):
                rows[i][c] = rows[i][c] - factor * rows[j][c]
    x = [None] * n
    for i in reversed(range(n)):
        s = rows[i][n]
        for c in range(i + 1, n):
            s = s - rows[i][c] * x[c]
        x[i] = s / rows[i][i]
    return jnp.stack(x)


def _solve(eqn, read):
    mv_consts, (b_var,) = _solve_split(eqn)
    mv = eqn.params["jaxprs"].matvec
    consts = [read(v) for v in mv_consts]
    b = read(b_var)
    product = _matrix_product_const(mv)
    if product is not None:
        at, rows = product
        return _gauss_solve(consts[at], b.T).T if rows else _gauss_solve(consts[at], b)
    # Any other linear operator on vectors: its matrix, column by column.
    (n,), dtype = b_var.aval.shape, b_var.aval.dtype
    basis = np.eye(n, dtype=dtype)
    cols = [_eval(mv.jaxpr, mv.consts, [*consts, basis[i]])[0] for i in range(n)]
    return _gauss_solve(jnp.stack(cols, axis=1), b)


def _scatter_window(eqn, indices):
    """``(start, window)`` of a one-window scatter at constant in-bounds indices, else None."""
    dn = eqn.params["dimension_numbers"]
    op, upd = eqn.invars[0].aval, eqn.invars[2].aval
    idx = np.asarray(indices)
    if getattr(dn, "operand_batching_dims", ()) or not jnp.issubdtype(idx.dtype, jnp.integer):
        return None
    if eqn.params.get("update_jaxpr") is not None and eqn.primitive.name == "scatter":
        return None
    inserted = tuple(dn.inserted_window_dims)
    window_dims = [d for d in range(op.ndim) if d not in inserted]
    sd = tuple(dn.scatter_dims_to_operand_dims)
    if (
        tuple(dn.update_window_dims) != tuple(range(upd.ndim))
        or len(window_dims) != upd.ndim
        or idx.shape != (len(sd),)
        or len(set(sd)) != len(sd)
    ):
        return None
    start = [0] * op.ndim
    for j, d in enumerate(sd):
        start[d] = int(idx[j])
    window = [1] * op.ndim
    for pos, d in enumerate(window_dims):
        window[d] = upd.shape[pos]
    if any(s < 0 or s + w > n for s, w, n in zip(start, window, op.shape, strict=True)):
        return None
    return start, window


def _scatter(eqn, operand, updates, start, window):
    op = eqn.invars[0].aval
    upd = jnp.reshape(updates, window).astype(op.dtype)
    config = [(s, n - s - w, 0) for s, w, n in zip(start, window, op.shape, strict=True)]
    placed = lax.pad(upd, jnp.zeros((), op.dtype), config)
    if eqn.primitive.name == "scatter-add":
        return operand + placed
    mask = np.zeros(op.shape, bool)
    mask[tuple(slice(s, s + w) for s, w in zip(start, window, strict=True))] = True
    return jnp.where(mask, placed, operand)


# ---------------------------------------------------------------------------------------
# The evaluator
# ---------------------------------------------------------------------------------------
def _live(jaxpr) -> list:
    """The equations whose results reach the outputs (a rewritten solve needs only its
    ``matvec`` constants and right-hand side, so the factorisation feeding its ``solve`` is
    dead)."""
    needed = {v for v in jaxpr.outvars if not isinstance(v, _Literal)}
    live = []
    for eqn in reversed(jaxpr.eqns):
        if not any(v in needed for v in eqn.outvars):
            continue
        live.append(eqn)
        if eqn.primitive.name == "custom_linear_solve" and _solve_ok(eqn):
            mv, bs = _solve_split(eqn)
            ins = [*mv, *bs]
        else:
            ins = eqn.invars
        needed.update(v for v in ins if not isinstance(v, _Literal))
    return live[::-1]


def _bind(eqn, ins) -> list:
    """Bind ``eqn``'s primitive to ``ins`` as ``jax.core.eval_jaxpr`` does (the bind-parameter
    hook returns ``(subfunctions, params)`` on older jax, ``params`` on newer)."""
    bound = eqn.primitive.get_bind_params(eqn.params)
    subfuns, params = ([], bound) if isinstance(bound, dict) else bound
    outs = eqn.primitive.bind(*subfuns, *ins, **params)
    return outs if eqn.primitive.multiple_results else [outs]


def _eval(jaxpr, consts, args) -> list:
    env = {}

    def read(v):
        return v.val if isinstance(v, _Literal) else env[v]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in _live(jaxpr):
        name = eqn.primitive.name
        if name == "custom_linear_solve" and _solve_ok(eqn):
            outs = [_solve(eqn, read)]
        else:
            ins = [read(v) for v in eqn.invars]
            outs = None
            if name == "dot_general" and _dot_ok(eqn):
                outs = [_dot(eqn, *ins)]
            elif name == "broadcast_in_dim" and _inserts_unit_dims(eqn):
                # A reshape: it transposes to a reshape, where the broadcast transposes to a
                # reduction over size-1 dimensions (see _dot).
                outs = [jnp.reshape(ins[0], eqn.outvars[0].aval.shape)]
            elif name in ("scatter", "scatter-add") and _is_constant(ins[1]):
                where = _scatter_window(eqn, ins[1])
                if where is not None:
                    outs = [_scatter(eqn, ins[0], ins[2], *where)]
            elif name in _CALLS and hasattr(eqn.params.get("jaxpr"), "consts"):
                inner = eqn.params["jaxpr"]
                outs = _eval(inner.jaxpr, inner.consts, ins)
            if outs is None:
                fold = name in _FOLD and all(map(_is_constant, ins))
                with eqn.ctx.manager, jax.ensure_compile_time_eval() if fold else _nothing():
                    outs = _bind(eqn, ins)
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def _fall_back(fn, e: Exception) -> None:
    global _warned
    if not _warned:
        _warned = True
        warnings.warn(
            f"jaxfusion: could not rewrite {getattr(fn, '__name__', fn)!r} for one kernel "
            f"({type(e).__name__}: {e}); it runs as written (same values, slower).",
            _switch.FastPathWarning,
            stacklevel=3,
        )


class _Fusible:
    """``fn`` rewritten (:func:`fusible`); every other attribute is ``fn``'s (a model function
    may carry methods its filter reads)."""

    __slots__ = ("_fn", "__wrapped__", "__weakref__")

    def __init__(self, fn):
        self._fn = fn
        self.__wrapped__ = fn

    def __getattr__(self, name):
        return getattr(self._fn, name)

    def __call__(self, *args):
        fn = self._fn
        if not _switch.fast_path_enabled():
            return fn(*args)
        flat, tree = jax.tree_util.tree_flatten(args)
        closed, shapes = jax.make_jaxpr(
            lambda *a: fn(*jax.tree_util.tree_unflatten(tree, a)), return_shape=True
        )(*flat)
        if closed.jaxpr.effects:
            return fn(*args)
        try:
            outs = _eval(closed.jaxpr, closed.consts, flat)
        except Exception as e:  # noqa: BLE001 - the rewrite is only a speed-up
            _fall_back(fn, e)
            return fn(*args)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shapes), outs)


def fusible(fn):
    """``fn`` with its small products, solves and constant scatters written elementwise (see
    the module docstring); ``fn`` itself when the fast path is off.  Arguments are arrays (or
    pytrees of arrays); the result has ``fn``'s structure.  Other attributes of the returned
    callable are ``fn``'s."""
    return _Fusible(fn)
