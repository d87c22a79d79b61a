"""The particle filter's carry between samples and its result over a record."""

from __future__ import annotations

from typing import NamedTuple

from ..._types import Array, Float, PRNGKeyArray

__all__ = ["LOG_LIKELIHOOD_FLOOR", "ParticleFilterResult", "ParticleFilterState"]

LOG_LIKELIHOOD_FLOOR = -1e30
"""Lower bound of each step's log-likelihood increment (used when every weight underflows)."""


class ParticleFilterResult(NamedTuple):
    """Output of :func:`particle_filter` over ``N`` samples.

    Attributes:
        means: ``(N, nx)``, weighted particle mean of ``p(x_k | y_0..y_k)``.
        covs: ``(N, nx, nx)``, weighted particle covariance of the same distribution.
        ess: ``(N,)``, effective sample size ``1 / sum_i (W_k^i)^2`` before resampling.
        log_likelihood: ``()``, estimate of ``log p(y_0..y_{N-1})``.
        resampled: ``(N,)`` bool, whether the particles were resampled at step ``k``.
    """

    means: Float[Array, "N nx"]
    covs: Float[Array, "N nx nx"]
    ess: Float[Array, " N"]
    log_likelihood: Float[Array, ""]
    resampled: Array


class ParticleFilterState(NamedTuple):
    """Carry of the particle filter between samples (online use and the scan).

    Attributes:
        particles: ``(n, nx)``, particles ``x_{k-1}^i`` of the last processed sample (after
            resampling, if it happened); ``m0`` copies before the first sample.
        log_weights: ``(n,)``, their normalised log-weights (``logsumexp == 0``).
        predicted: ``(n, nx)``, ``f(x_{k-1}^i, u_{k-1})``, the mean part of the next
            transition; ``m0`` copies before the first sample.
        key: PRNG key for the next step.
        log_likelihood: ``()``, estimate of ``log p(y_0..y_{k-1})`` accumulated so far.
        ess: ``()``, effective sample size of the last step (``n`` initially).
        resampled: ``()`` bool, whether the last step resampled.
        step: ``()`` int32, number of samples processed (``k``).
    """

    particles: Float[Array, "n nx"]
    log_weights: Float[Array, " n"]
    predicted: Float[Array, "n nx"]
    key: PRNGKeyArray
    log_likelihood: Float[Array, ""]
    ess: Float[Array, ""]
    resampled: Array
    step: Array
