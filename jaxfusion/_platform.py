"""One computation written twice, for XLA:CPU and for the other platforms: :func:`by_platform`.
Public JAX API only (``jax.lax.platform_dependent``, ``jax.devices``)."""

from __future__ import annotations

import functools

import jax

__all__ = ["by_platform"]


@functools.cache
def _cpu_only() -> bool:
    """Whether the CPU is this process's only platform (the default one, and no GPU or TPU)."""
    if jax.default_backend() != "cpu":
        return False
    for other in ("gpu", "tpu"):
        try:
            jax.devices(other)
        except RuntimeError:  # not present
            continue
        return False
    return True


def by_platform(*args, cpu, default):
    """``cpu(*args)`` when the program runs on a CPU, ``default(*args)`` elsewhere (the same
    values, computed in forms that suit each).

    ``jax.lax.platform_dependent`` where a GPU or TPU is present (it picks the branch when the
    program is lowered for its device).  Where the CPU is the only platform it is ``cpu(*args)``
    itself: XLA compiles the same program (it drops the other branch), but JAX no longer
    traces, differentiates and transposes both branches, which halves the tracing of a
    kernel's gradient."""
    if _cpu_only():
        return cpu(*args)
    return jax.lax.platform_dependent(*args, cpu=cpu, default=default)
