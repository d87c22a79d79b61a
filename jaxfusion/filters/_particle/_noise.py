r"""Noise coordinates: every transition into ``x_k`` as ``x^i = a^i + B^i w^i``,
``w^i ~ N(0, I)`` (see :mod:`jaxfusion.filters._particle`), the factors ``B`` and the
standard normal draws.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from ..._linalg import small_matmul
from ..._types import Array, Float
from ..._vectorised import log_many, sincos
from ...ssm import NonlinearGaussianSSM

__all__ = ["affine", "box_muller", "factors", "noise_factor", "psd_factor"]


def psd_factor(Q: Float[Array, "nv nv"]) -> Float[Array, "nv nv"]:
    """``S`` with ``S S^T = Q``: Cholesky, or the symmetric square root if that fails."""
    L = jnp.linalg.cholesky(Q)

    def sqrtm(Q):
        lam, V = jnp.linalg.eigh(0.5 * (Q + Q.T))
        return (V * jnp.sqrt(jnp.clip(lam, 0.0))) @ V.T

    return jax.lax.cond(jnp.all(jnp.isfinite(L)), lambda Q: L, sqrtm, Q)


def factors(model: NonlinearGaussianSSM):
    """Per-model constants of the step: ``(chol(P0), S)`` with ``S S^T = Q``."""
    return jnp.linalg.cholesky(model.P0), psd_factor(model.Q)


def noise_factor(model: NonlinearGaussianSSM, particles: Float[Array, "n nx"]) -> Array:
    """``G(x^i)`` for every particle: ``(n, nx, nv)``, or ``(nx, nv)`` if ``G`` ignores ``x``.

    A constant noise map (a common case, e.g. ``lambda x: G0``) is detected at trace time
    (``vmap`` with ``out_axes=None`` only succeeds when the output does not depend on the
    batched input); the shared matrix keeps the proposal's per-particle work minimal.
    """
    try:
        return jax.vmap(model.noise_map, out_axes=None)(particles)
    except ValueError:
        return jax.vmap(model.noise_map)(particles)


def affine(a: Float[Array, "n nx"], B: Array, w: Float[Array, "n nw"]) -> Float[Array, "n nx"]:
    """``a^i + B^i w^i`` for shared ``B (nx, nw)`` or per-particle ``B (n, nx, nw)``."""
    if B.ndim == 2:
        return a + small_matmul(w, B.T, max_size=None)
    return a + jnp.sum(B * w[:, None, :], axis=-1)


def box_muller(key, rows: int, n: int, dtype) -> Float[Array, "rows n"]:
    r"""``(rows, n)`` independent standard normal draws by the Box–Muller transform,
    :math:`z = \sqrt{-2 \log u_1}\,(\cos 2\pi u_2, \sin 2\pi u_2)`.

    Every normal draw of the filter comes from here, rather than ``jax.random.normal`` (an
    inverse error function per draw, a polynomial that XLA duplicated into every consumer
    fusion of the per-particle proposal): ``log``, ``cos`` and ``sin`` are computed once, one
    logarithm serves two draws, the sine and cosine come from
    :func:`~jaxfusion._vectorised.sincos`'s vectorised polynomial and the logarithm from
    :func:`~jaxfusion._vectorised.log_many`'s vectorised float64 form instead of the scalar
    library call.
    """
    half = -(-rows // 2)
    u = jax.random.uniform(key, (2, half, n), dtype)
    radius = jnp.sqrt(-2.0 * log_many(1.0 - u[0]))  # 1 - u in (0, 1], exact
    sin, cos = sincos((2.0 * math.pi) * u[1])  # vectorised for float64 (many angles)
    return jnp.concatenate([radius * cos, radius * sin])[:rows]
