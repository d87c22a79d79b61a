"""The ahead-of-time compilation and argument handling shared by the online steppers
(:class:`~jaxfusion.filters.OnlineEKF`, :class:`~jaxfusion.filters.OnlinePF`,
:class:`~jaxfusion.filters.OnlineObserver`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def aot_compile(step, initial_state, ny: int, nu: int, dtype):
    """``jax.jit(step)`` lowered and compiled for ``(state, y (ny,), u (nu,))`` of ``dtype``."""
    spec = lambda *shape: jax.ShapeDtypeStruct(shape, dtype)
    state_spec = jax.tree_util.tree_map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), initial_state
    )
    return jax.jit(step).lower(state_spec, spec(ny), spec(nu)).compile()


def aliased_buffer(n: int, dtype) -> tuple[np.ndarray, jax.Array | np.ndarray]:
    """A zeroed NumPy buffer ``(n,)`` of ``dtype`` and an array to pass to a jitted function in
    its place, on the same memory: a JAX array made from it without a copy (DLPack) where the
    default backend is the CPU, else the buffer itself.

    Why: a NumPy argument of a jitted call is copied into a new device buffer on every call,
    a sizeable part of a small step's latency; a JAX array is passed as it is.  Writing the
    NumPy buffer changes the JAX array's values, which JAX assumes immutable, so the pair is
    for a caller that writes the buffer only while no computation reading it is in flight
    (:meth:`OnlineArgs.update` reads each result back before it returns) and never reads the
    JAX array itself (its host copy could be cached).  The sharing is checked (same address),
    not assumed: if DLPack copies (an unaligned buffer, another JAX version), the buffer
    itself is returned.
    """
    dtype = np.dtype(dtype)
    pad = max(1, 64 // dtype.itemsize)
    raw = np.zeros((n + pad,), dtype)  # 64-byte aligned view: XLA:CPU shares aligned memory
    offset = (-raw.ctypes.data % 64) // dtype.itemsize if 64 % dtype.itemsize == 0 else 0
    buf = raw[offset : offset + n]
    if n == 0 or jax.default_backend() != "cpu":
        return buf, buf
    try:
        arr = jnp.from_dlpack(buf)
        shared = arr.unsafe_buffer_pointer() == buf.ctypes.data
    except Exception:  # noqa: BLE001 - no zero-copy import here: pass the buffer itself
        return buf, buf
    return (buf, arr) if shared else (buf, buf)


class OnlineArgs:
    """Mixin of the online steppers: converts ``(y, u)`` to the exact NumPy arrays the
    executable takes (compiling on the first call when ``nu`` was not given), and the stateful
    :meth:`update` / :meth:`reset` on top of the subclass's pure ``step``.  Needs ``model``,
    ``nu``, ``state``, ``initial_state``, ``_np_dtype``, ``_zero_u``, ``_compiled``,
    ``_compile(nu)`` and ``step(state, y, u) -> (state, mean, cov)`` on the subclass."""

    def _setup(self, model, dtype, make_state, nu) -> None:
        """Fix the working ``dtype``, cast the model, build the initial state with
        ``make_state(model)`` and compile now when ``nu`` is given."""
        self.dtype = jnp.dtype(dtype)
        if not jnp.issubdtype(self.dtype, jnp.floating):
            raise ValueError(f"dtype must be a floating dtype, got {self.dtype}")
        self.model = model.astype(self.dtype)
        # plain ints for the per-call checks: the module's nx/ny properties are slow to read
        self._nx, self._ny = self.model.nx, self.model.ny
        self.initial_state = make_state(self.model)
        self.state = self.initial_state
        self.nu = None
        self._np_dtype = np.dtype(self.dtype)
        self._zero_u = np.zeros((0,), self._np_dtype)
        self._compiled = None
        if nu is not None:
            self._compile(int(nu))

    def update(self, y, u=None) -> np.ndarray:
        """Advance the internal ``state`` by one sample; return the estimate as NumPy."""
        self.state, mean, *_ = self.step(self.state, y, u)
        return np.asarray(mean)

    def reset(self, state=None) -> None:
        """Restart :meth:`update` from ``state`` (default: ``initial_state``)."""
        self.state = self.initial_state if state is None else state

    def _packed_stepper(self, packed_step, nu: int):
        """``jax.jit(packed_step)`` for ``packed_step(s, yu) -> s'`` on the packed state and
        ``[y | u]`` (``(ny + nu,)``), compiled now, and the input buffer for ``[y | u]``
        (:func:`aliased_buffer`: a NumPy array :meth:`_packed_input` writes and the JAX array on
        the same memory that is passed to the step).

        A jitted function rather than an ahead-of-time ``Compiled``: called with arguments of
        the types it was compiled for, it takes JAX's C++ dispatch path, which does less
        Python work per call.  It is compiled by
        two pure calls whose results are dropped: one with the current packed state and one
        with that call's result, a state committed to the device as all later ones are, so that
        neither kind of state makes a later call trace or compile.
        """
        self._yu, self._yu_arg = aliased_buffer(self._ny + nu, self._np_dtype)
        call = jax.jit(packed_step)
        call(call(self._packed_state, self._yu_arg), self._yu_arg)
        return call

    def _packed_input(self, y, u):
        """``[y | u]`` for the packed step, checked, written into the object's input buffer;
        returns the array to pass (:func:`aliased_buffer`).

        Reusing the buffer is safe: :meth:`update` reads the step's result back to NumPy before
        it returns, so the executable has finished with the buffer before the next call writes
        it (also with JAX's asynchronous dispatch)."""
        y, u = self._args(y, u)
        buf, ny = self._yu, self._ny
        buf[:ny] = y
        buf[ny:] = u
        return self._yu_arg

    def _packed_program(self) -> str:
        """The optimised HLO text of :meth:`update`'s executable (for inspection and tests;
        lowered again, so under the settings in force now)."""
        return self._packed_call.lower(self._packed_state, self._yu_arg).compile().as_text()

    _none_u_is_zero = False  # u=None: the zero input of any size, or only for nu = 0

    def _args(self, y, u):
        y = np.asarray(y, self._np_dtype)
        if u is None and (self._none_u_is_zero or self.nu in (None, 0)):
            u = self._zero_u
        else:
            u = np.asarray(u, self._np_dtype)
        if self._compiled is None:
            if u.ndim != 1:
                raise ValueError(f"u must have shape (nu,), got {tuple(u.shape)}")
            self._compile(u.shape[0])
        if y.shape != (self._ny,):
            raise ValueError(f"y must have shape ({self._ny},), got {tuple(y.shape)}")
        if u.shape != (self.nu,):
            raise ValueError(f"u must have shape ({self.nu},), got {tuple(u.shape)}")
        return y, u
