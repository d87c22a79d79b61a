"""The pure particle-filter step, shared by the scan, :func:`~jaxfusion.filters.pf_step` and
:class:`~jaxfusion.filters.OnlinePF`, and the state before the first sample."""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..._linalg import small_matmul
from ..._types import Array, Float
from ...ssm import NonlinearGaussianSSM
from ._moments import weighted_moments
from ._noise import noise_factor
from ._proposals import Bootstrap, EKFProposal
from ._resampling import ancestors, normalise_log_weights
from ._state import LOG_LIKELIHOOD_FLOOR, ParticleFilterState

__all__ = ["init", "step"]


def step(
    model: NonlinearGaussianSSM,
    factors,
    state: ParticleFilterState,
    y: Float[Array, " ny"],
    u: Array,
    proposal: Bootstrap | EKFProposal,
    resampling: Callable,
    ess_threshold: float,
    ordinary: bool = False,
):
    """One particle-filter step for sample ``k = state.step`` (see
    :mod:`jaxfusion.filters._particle`).

    Args:
        model: the model, arrays in the working dtype.
        factors: ``(chol(P0) (nx, nx), S (nv, nv))`` from :func:`~._noise.factors`.
        state: :class:`ParticleFilterState` after sample ``k - 1``.
        y: measurement ``(ny,)`` (``NaN`` = missing).
        u: input ``(nu,)`` (``nu`` may be 0).
        proposal, resampling, ess_threshold: static options, as returned by
            :func:`~._options.check_options`.
        ordinary: the step is compiled as XLA's ordinary program, not as one kernel
            (:func:`~jaxfusion._xla.one_kernel`), so scatters and matrix products are
            fine: built-in systematic / stratified ancestors come from offspring counts (a
            scatter; :func:`~._resampling.ancestors_normalised`) rather than by a search, and
            the weighted covariance is one matrix product — the same values, faster there.
            ``False`` where the step is one kernel (either would prevent it).

    Returns:
        ``(new_state, (mean (nx,), cov (nx, nx), ess (), resampled ()))``.
    """
    L0, S = factors
    n, nx = state.particles.shape
    key, k_prop, k_res = jax.random.split(state.key, 3)
    R = model.R

    def from_prior(state):
        a = jnp.broadcast_to(model.m0, (n, nx))
        return proposal.propose(model, a, L0, k_prop, y, u, R, shared_a=True)

    def from_transition(state):
        if model.G is None:
            B = S
        else:
            G = noise_factor(model, state.particles)
            B = small_matmul(G, S) if G.ndim == 2 else G @ S  # shared: no dot kernel
        return proposal.propose(model, state.predicted, B, k_prop, y, u, R, state.log_weights)

    dtype = state.log_weights.dtype

    def cast(fn):  # user callables may compute in a wider dtype than the model's arrays
        return lambda state: tuple(a.astype(dtype) for a in fn(state))

    x, log_alpha = jax.lax.cond(state.step == 0, cast(from_prior), cast(from_transition), state)

    log_W, log_sum = normalise_log_weights(state.log_weights + log_alpha)
    floor = jnp.asarray(LOG_LIKELIHOOD_FLOOR, log_W.dtype)
    ll_inc = jnp.maximum(jnp.where(jnp.isnan(log_sum), floor, log_sum), floor)
    W = jnp.exp(log_W)
    mean, cov = weighted_moments(x, W, by_product=ordinary)
    ess = 1.0 / jnp.sum(W * W)
    if ess_threshold >= 1.0:
        do_res = jnp.asarray(True)
    elif ess_threshold <= 0.0:
        do_res = jnp.asarray(False)
    else:
        do_res = ess < ess_threshold * n
    if ess_threshold <= 0.0:
        x_new, log_W_new = x, log_W
    else:
        idx = jax.lax.cond(
            do_res,
            lambda W: ancestors(resampling, k_res, W, log_W, n, by_counts=ordinary),
            lambda W: jnp.arange(n, dtype=jnp.int32),
            W,
        )
        x_new = x[idx]
        uniform = jnp.full_like(log_W, -math.log(n))
        log_W_new = jnp.where(do_res, uniform, log_W)

    predicted = jax.vmap(model.f, in_axes=(0, None))(x_new, u)
    new = ParticleFilterState(
        particles=x_new,
        log_weights=log_W_new,
        predicted=predicted.astype(x_new.dtype),
        key=key,
        log_likelihood=state.log_likelihood + ll_inc,
        ess=ess,
        resampled=do_res,
        step=state.step + 1,
    )
    return new, (mean, cov, ess, do_res)


def init(model: NonlinearGaussianSSM, key, n: int) -> ParticleFilterState:
    """The state before the first sample: ``n`` copies of ``m0``, uniform weights, ``step = 0``
    (the first step draws from ``N(m0, P0)``)."""
    dtype = model.m0.dtype
    x = jnp.broadcast_to(model.m0, (n, model.nx))
    return ParticleFilterState(
        particles=x,
        log_weights=jnp.full((n,), -math.log(n), dtype),
        predicted=x,
        key=key,
        log_likelihood=jnp.zeros((), dtype),
        ess=jnp.asarray(n, dtype),
        resampled=jnp.asarray(False),
        step=jnp.zeros((), jnp.int32),
    )
