"""When the particle filter's scan compiles as one kernel, and how it runs under ``vmap``.

Up to :data:`ONE_KERNEL_MAX_PARTICLES` particles the whole scan is compiled as one kernel on
CPU (:func:`~jaxfusion._xla.one_kernel`: no per-operation dispatch in the loop); above, as XLA's
ordinary program, whose loop emitters vectorise large loops better, and some reduction over a
larger cloud exceeds what the one-kernel emitter compiles.  The ordinary program resamples
the built-in schemes by offspring counts and forms the covariance as a matrix product
(the same values; :func:`~._step.step`'s ``ordinary``).  The online step
(:func:`~jaxfusion.filters.pf_online`) is one kernel at every size.
"""

from __future__ import annotations

import equinox as eqx

from ..._batching import one_at_a_time
from ...ssm import NonlinearGaussianSSM

__all__ = ["ONE_KERNEL_MAX_PARTICLES", "one_run_at_a_time", "scan_is_one_kernel"]

ONE_KERNEL_MAX_PARTICLES = 1024
"""Largest cloud for which :func:`~jaxfusion.filters.particle_filter`'s scan is one kernel."""


def scan_is_one_kernel(num_particles: int) -> bool:
    """Whether ``particle_filter``'s scan compiles as one kernel at this size (above it, the
    ordinary program; ``pf_step`` follows it, so that stepping reproduces the scan)."""
    return num_particles <= ONE_KERNEL_MAX_PARTICLES


def one_run_at_a_time(fn, model: NonlinearGaussianSSM, *args):
    """``fn(model, *args)``; under ``vmap`` (over keys, records, models) one run at a time on
    CPU (:func:`~jaxfusion._batching.one_at_a_time`, the model's arrays explicit arguments): the
    cloud is already wide, and the batched program is slower per run there."""
    params, static = eqx.partition(model, eqx.is_array)
    return one_at_a_time(lambda params, *a: fn(eqx.combine(params, static), *a))(params, *args)
