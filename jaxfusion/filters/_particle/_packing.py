"""The online particle filter's state as one vector (:class:`Packing`), for the packed
executable of :class:`~jaxfusion.filters.OnlinePF`."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..._types import Array, Float
from ._state import ParticleFilterState

__all__ = ["Packing"]

_BYTE_SHIFTS = (0, 8, 16, 24)  # a uint32 word as four bytes, exact in any floating dtype


class Packing:
    """The filtered mean and a :class:`ParticleFilterState` as one vector of the working dtype,

    ``[mean (nx) | particles (n nx) | log_weights (n) | predicted (n nx) | log_likelihood |
    ess | resampled | started | key]``,

    for the online executable (one array in and out instead of ten: JAX's dispatch pays per
    array).  ``started`` is ``step > 0`` (all the step needs; the count is kept in
    Python).  The key's ``uint32`` words are stored as their four bytes, integers ``0..255``,
    exact in any floating dtype (so float32 loses nothing either).
    """

    def __init__(self, template: ParticleFilterState, dtype):
        self.n, self.nx = template.particles.shape
        self.dtype = jnp.dtype(dtype)
        key = template.key
        self.typed_key = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
        self.impl = jax.random.key_impl(key) if self.typed_key else None
        self.key_shape = self._words(key).shape
        n, nx = self.n, self.nx
        self._sizes = (nx, n * nx, n, n * nx, 1, 1, 1, 1, 4 * math.prod(self.key_shape))
        self.size = sum(self._sizes)

    def _words(self, key) -> Array:
        return jax.random.key_data(key) if self.typed_key else key

    def check(self, state: ParticleFilterState) -> None:
        """``ValueError`` unless ``state`` has this filter's shapes and kind of key."""
        n, nx = self.n, self.nx
        shapes = [jnp.shape(state.particles), jnp.shape(state.log_weights)]
        shapes.append(jnp.shape(state.predicted))
        if shapes != [(n, nx), (n,), (n, nx)]:
            raise ValueError(
                f"state must hold particles ({n}, {nx}), log_weights ({n},) and predicted "
                f"({n}, {nx}), got {shapes[0]}, {shapes[1]} and {shapes[2]}"
            )
        typed = jax.dtypes.issubdtype(jnp.asarray(state.key).dtype, jax.dtypes.prng_key)
        if typed != self.typed_key or self._words(state.key).shape != self.key_shape:
            raise ValueError("state.key must be the same kind of PRNG key as the filter's key")

    def pack(self, mean: Float[Array, " nx"], state: ParticleFilterState) -> Array:
        words = self._words(state.key).reshape(-1, 1).astype(jnp.uint32)
        key_bytes = (words >> jnp.asarray(_BYTE_SHIFTS, jnp.uint32)) & 0xFF
        scalars = [state.log_likelihood, state.ess, state.resampled, state.step > 0]
        parts = [mean, state.particles, state.log_weights, state.predicted]
        parts += [jnp.reshape(a, (1,)) for a in scalars] + [key_bytes]
        return jnp.concatenate([jnp.ravel(a).astype(self.dtype) for a in parts])

    def _split(self, s: Array) -> list:
        return jnp.split(s, np.cumsum(self._sizes)[:-1])

    def started(self, s: Array) -> Array:
        """``step > 0`` (``0`` or ``1``, int32) from the vector."""
        return self._split(s)[7][0].astype(jnp.int32)

    def unpack(self, s: Array, step) -> ParticleFilterState:
        """The state in ``s`` with the given ``step``."""
        n, nx = self.n, self.nx
        _, x, log_w, pred, ll, ess, res, _, key_bytes = self._split(s)
        b = key_bytes.reshape(-1, 4).astype(jnp.uint32)
        words = b[:, 0]
        for j, shift in enumerate(_BYTE_SHIFTS[1:], start=1):
            words = words | (b[:, j] << shift)
        words = words.reshape(self.key_shape)
        key = jax.random.wrap_key_data(words, impl=self.impl) if self.typed_key else words
        return ParticleFilterState(
            particles=x.reshape(n, nx),
            log_weights=log_w,
            predicted=pred.reshape(n, nx),
            key=key,
            log_likelihood=ll[0],
            ess=ess[0],
            resampled=res[0] != 0,
            step=jnp.asarray(step, jnp.int32),
        )
