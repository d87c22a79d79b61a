"""Checks of the particle filter's arguments; each raises ``ValueError`` naming the argument."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._proposals import as_proposal
from ._resampling import as_resampling

__all__ = ["check_ess_threshold", "check_key", "check_num_particles", "check_options"]


def check_ess_threshold(ess_threshold) -> float:
    """``ess_threshold`` as a Python float in ``[0, 1]``."""
    if isinstance(ess_threshold, jax.core.Tracer):
        raise ValueError("ess_threshold must be a Python number in [0, 1], not a traced array")
    try:
        thr = float(ess_threshold)
    except (TypeError, ValueError) as e:
        raise ValueError(f"ess_threshold must be a number in [0, 1], got {ess_threshold!r}") from e
    if not (0.0 <= thr <= 1.0):  # also rejects NaN
        raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
    return thr


def check_options(proposal, resampling, ess_threshold, linearise_at=None):
    """``(proposal object, resampling callable, ess_threshold float)`` from the public
    arguments (:func:`~._proposals.as_proposal`, :func:`~._resampling.as_resampling`)."""
    return (
        as_proposal(proposal, linearise_at),
        as_resampling(resampling),
        check_ess_threshold(ess_threshold),
    )


def check_num_particles(num_particles) -> int:
    """``num_particles`` as a Python int ``>= 1``."""
    if (
        isinstance(num_particles, bool)
        or not isinstance(num_particles, int | np.integer)
        or num_particles < 1
    ):
        raise ValueError(f"num_particles must be an integer >= 1, got {num_particles!r}")
    return int(num_particles)


def check_key(key):
    """``key`` as a single PRNG key (typed, or a raw ``uint32 (2,)`` key)."""
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        if key.shape != ():
            raise ValueError(f"key must be a single PRNG key, got shape {tuple(key.shape)}")
        return key
    if key.dtype != jnp.uint32 or key.shape != (2,):
        raise ValueError(
            "key must be a PRNG key (jax.random.key(...) or jax.random.PRNGKey(...)), "
            f"got dtype {key.dtype} shape {tuple(key.shape)}"
        )
    return key
