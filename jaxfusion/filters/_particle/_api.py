"""The public offline and online functions: :func:`particle_filter` (a ``lax.scan`` over a
record), :func:`pf_init` and :func:`pf_step` (one sample at a time, jitted)."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._types import Array, Float, PRNGKeyArray
from ..._xla import one_kernel
from ...ssm import NonlinearGaussianSSM
from .._inputs import check_model, check_output_shapes, prepare, working_dtype
from ._noise import factors
from ._options import check_key, check_num_particles, check_options
from ._policy import one_run_at_a_time, scan_is_one_kernel
from ._proposals import Bootstrap, EKFProposal
from ._state import ParticleFilterResult, ParticleFilterState
from ._step import init, step

__all__ = ["particle_filter", "pf_init", "pf_step"]


@eqx.filter_jit
def _pf_jit(model, ys, us, key, num_particles, proposal, resampling, ess_threshold):
    model = model.astype(working_dtype(model))
    dtype = model.m0.dtype
    N = ys.shape[0]
    u0 = jnp.zeros((0,), dtype) if us is None else us[0]
    check_output_shapes(model, model.m0, u0)
    kernel = scan_is_one_kernel(num_particles)

    def result(model, ys, us, key):
        consts = factors(model)

        def scan_step(state, inputs):
            y, u = inputs
            if u is None:
                u = jnp.zeros((0,), dtype)
            return step(
                model,
                consts,
                state,
                y,
                u,
                proposal,
                resampling,
                ess_threshold,
                ordinary=not kernel,
            )

        def run(state, ys, us):
            return jax.lax.scan(scan_step, state, (ys, us), length=N)

        if kernel:
            run = one_kernel(run)  # on CPU, where XLA can compile it so (jaxfusion._xla)
        final, (means, covs, ess, res) = run(init(model, key, num_particles), ys, us)
        return ParticleFilterResult(means, covs, ess, final.log_likelihood, res)

    return one_run_at_a_time(result, model, ys, us, key)


def particle_filter(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None,
    key: PRNGKeyArray,
    num_particles: int,
    proposal: Bootstrap | EKFProposal | str = "ekf",
    resampling: Callable | str = "systematic",
    ess_threshold: float = 0.5,
    linearise_at: str | None = None,
) -> ParticleFilterResult:
    r"""Particle filter over ``N`` samples (OBS4; maths in :mod:`jaxfusion.filters._particle`).

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM` (any ``G``, ``Q`` may be singular).
        ys: measurements ``(N, ny)``, ``N >= 1``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None`` (then ``f`` and ``h`` get a ``(0,)`` array).
        key: PRNG key (``jax.random.key`` or ``jax.random.PRNGKey``); same key, same result.
        num_particles: number of particles ``n >= 1`` (static).
        proposal: :class:`~jaxfusion.filters.EKFProposal` (EKF approximation of the optimal
            proposal) or :class:`~jaxfusion.filters.Bootstrap` (the transition); or their
            names ``"ekf"`` (default) and ``"bootstrap"``.
        resampling: a callable ``(key, log_weights (n,), n) -> ancestor indices (n,)``
            (:mod:`~jaxfusion.filters._particle._resampling`): one of
            :func:`~jaxfusion.filters.systematic` (default), :func:`~jaxfusion.filters.
            stratified`, :func:`~jaxfusion.filters.multinomial` (or their names), or one's own.
        ess_threshold: resample when ``ESS < ess_threshold * n``; in ``[0, 1]`` (``1``: every
            step, ``0``: never).
        linearise_at: with ``proposal="ekf"``, where ``h`` is linearised: ``"particles"``
            (default, at every particle's predicted mean) or ``"mean"`` (once, at the cloud's
            weighted mean; about the bootstrap's cost); the same as
            ``EKFProposal(linearise_at=...)``.  Ignored by ``"bootstrap"``; with a proposal
            object it must be left ``None``.

    Returns:
        :class:`ParticleFilterResult` with ``means (N, nx)``, ``covs (N, nx, nx)`` (weighted,
        of ``p(x_k | y_0..y_k)``), ``ess (N,)``, the scalar ``log_likelihood`` estimate and
        ``resampled (N,)``.  A diverged run is not an error here: its means and covariances
        are NaN or inf from some sample on; :func:`~jaxfusion.filters.check_finite` finds the
        first.

    Raises:
        ValueError: naming the argument: ``num_particles < 1``, an unknown ``proposal``,
            ``resampling`` or ``linearise_at``, ``ess_threshold`` outside ``[0, 1]``, a
            malformed ``key``, a ``resampling`` callable whose output is not ``(n,)``
            integers, and the shape/value errors of :func:`~jaxfusion.filters.ekf` for
            ``model``, ``ys``, ``us``.

    Jitted internally; works under ``jit`` and ``vmap`` (over keys, records, models).  Under
    ``vmap`` on a CPU the runs go one at a time through the single-run program
    (:func:`~jaxfusion._batching.one_at_a_time`: the cloud is already wide), so each run of a
    batch equals the single call with its key; elsewhere (GPU) ``vmap`` batches.  Cost per
    step is ``O(n)`` model evaluations (plus an ``O(n log n)`` resampling); the EKF proposal
    linearised at the particles adds ``nw`` tangents of ``h`` and small factorisations per
    particle.
    """
    n = check_num_particles(num_particles)
    options = check_options(proposal, resampling, ess_threshold, linearise_at)
    key = check_key(key)
    model, ys, us, _, _ = prepare(model, ys, us)
    return _pf_jit(model, ys, us, key, n, *options)


def pf_init(
    model: NonlinearGaussianSSM, key: PRNGKeyArray, num_particles: int
) -> ParticleFilterState:
    """Initial online state: no sample processed yet, the next step draws from ``N(m0, P0)``.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM` (validated here).
        key: PRNG key.
        num_particles: number of particles ``n >= 1``.

    Returns:
        :class:`ParticleFilterState` with ``step = 0`` and zero log-likelihood.
    """
    n = check_num_particles(num_particles)
    key = check_key(key)
    model = check_model(model)
    return init(model.astype(working_dtype(model)), key, n)


def pf_step(
    model: NonlinearGaussianSSM,
    state: ParticleFilterState,
    y: Float[Array, " ny"],
    u: Float[Array, " nu"] | None = None,
    *,
    proposal: Bootstrap | EKFProposal | str = "ekf",
    resampling: Callable | str = "systematic",
    ess_threshold: float = 0.5,
    linearise_at: str | None = None,
) -> tuple[ParticleFilterState, Float[Array, " nx"], Float[Array, "nx nx"]]:
    """One online particle-filter step (jitted; the same step :func:`particle_filter` scans).

    Proposes ``x_k`` (from ``N(m0, P0)`` when ``state.step == 0``), weights it with ``y``
    (``NaN`` = missing), resamples if the ESS is low and evaluates ``f(x_k, u)`` for the next
    step.  Compiled once per model structure, shapes and options.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM` (validated by :func:`pf_init`).
        state: :class:`ParticleFilterState` from :func:`pf_init` or the previous call.
        y: measurement ``(ny,)``.
        u: input ``(nu,)`` or ``None``.
        proposal, resampling, ess_threshold, linearise_at: as in :func:`particle_filter`.

    Returns:
        ``(new_state, mean (nx,), cov (nx, nx))`` of ``p(x_k | y_0..y_k)``; ``new_state``
        also holds ``ess``, ``resampled`` and the accumulated ``log_likelihood``.
    """
    options = check_options(proposal, resampling, ess_threshold, linearise_at)
    return _pf_step_jit(model, state, y, u, *options)


@eqx.filter_jit
def _pf_step_jit(model, state, y, u, proposal, resampling, ess_threshold):
    model = model.astype(working_dtype(model))
    dtype = model.m0.dtype
    ny = model.ny
    y = jnp.asarray(y)
    if y.shape != (ny,):
        raise ValueError(f"y must have shape ({ny},), got {tuple(y.shape)}")
    if u is None:
        u = jnp.zeros((0,), dtype)
    else:
        u = jnp.asarray(u)
        if u.ndim != 1:
            raise ValueError(f"u must have shape (nu,), got {tuple(u.shape)}")
        if jnp.issubdtype(u.dtype, jnp.floating):
            u = u.astype(dtype)
    check_output_shapes(model, model.m0, u)
    if state.particles.ndim != 2 or state.particles.shape[1] != model.nx:
        raise ValueError(
            f"state.particles must have shape (n, {model.nx}), got {state.particles.shape}"
        )
    state = state._replace(
        particles=jnp.asarray(state.particles, dtype),
        log_weights=jnp.asarray(state.log_weights, dtype),
        predicted=jnp.asarray(state.predicted, dtype),
        log_likelihood=jnp.asarray(state.log_likelihood, dtype),
        ess=jnp.asarray(state.ess, dtype),
        step=jnp.asarray(state.step, jnp.int32),
    )
    # as the scan at this size (_pf_jit), so that stepping reproduces it
    ordinary = not scan_is_one_kernel(state.particles.shape[0])

    def one(model, state, y, u):
        new, (mean, cov, _, _) = step(
            model,
            factors(model),
            state,
            y,
            u,
            proposal,
            resampling,
            ess_threshold,
            ordinary=ordinary,
        )
        return new, mean, cov

    return one_run_at_a_time(one, model, state, y.astype(dtype), u)
