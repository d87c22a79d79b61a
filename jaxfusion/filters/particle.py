r"""Particle filter (OBS4): bootstrap or EKF-approximated optimal proposal, in log space.

Model (any :class:`~jaxfusion.NonlinearGaussianSSM`), ``k = 0 .. N-1``:

.. math::

    x_0 \sim \mathcal N(m_0, P_0), \quad
    y_k = h(x_k, u_k) + e_k,\ e_k \sim \mathcal N(0, R), \quad
    x_{k+1} = f(x_k, u_k) + G(x_k) v_k,\ v_k \sim \mathcal N(0, Q).

**Noise coordinates.**  Every "transition" into ``x_k`` is written as an affine map of a
standard normal vector,

.. math::

    x_k^i = a^i + B^i w^i, \qquad w^i \sim \mathcal N(0, I_{n_w}),

with :math:`a^i = f(x_{k-1}^i, u_{k-1})`, :math:`B^i = G(x_{k-1}^i) S`, :math:`S S^\top = Q`
(``n_w = nv``) for ``k >= 1``, and :math:`a = m_0`, :math:`B = \mathrm{chol}(P_0)`
(``n_w = nx``) for ``k = 0``.  Sampling and weighting happen in ``w``, whose prior is always
non-degenerate, so a singular :math:`G Q G^\top` (fewer noise inputs than states, or a
semidefinite ``Q``) needs no special case: directions of ``w`` that do not move ``x`` keep
their prior and cancel from the weights.  ``S`` is the Cholesky factor of ``Q``, or, when
that fails (``Q`` singular with rounding), the symmetric square root from ``eigh``.

**Proposals.**

* ``"bootstrap"``: :math:`q(w) = \mathcal N(0, I)`, weight increment
  :math:`\log \alpha^i = \log p(y_k \mid x_k^i)`.
* ``"ekf"`` (default; the optimal proposal :math:`p(x_k \mid x_{k-1}^i, y_k)` approximated by one
  EKF measurement update per particle, ``vmap``-ed): the prior :math:`\mathcal N(0, I)` of
  :math:`w^i` is updated with :math:`y_k = h(a^i + B^i w, u_k) + e_k` by
  :func:`~jaxfusion.filters.measurement_update` (linearised at :math:`w = 0`), giving
  :math:`q^i = \mathcal N(\mu^i, \Sigma^i)`, :math:`\Sigma^i = L^i L^{i\top}`;
  :math:`w^i = \mu^i + L^i z^i`, :math:`z^i \sim \mathcal N(0, I)`, and

  .. math::

      \log \alpha^i = \log p(y_k \mid x_k^i) + \log \mathcal N(w^i; 0, I)
                      - \log q^i(w^i)
                    = \log p(y_k \mid x_k^i) - \tfrac12 \|w^i\|^2 + \tfrac12 \|z^i\|^2
                      + \textstyle\sum_j \log L^i_{jj}.

  On a linear Gaussian model this *is* the optimal proposal and :math:`\alpha^i` equals
  :math:`p(y_k \mid x_{k-1}^i)`, independent of the sample drawn.

**Weights and likelihood.**  With normalised log-weights :math:`\log W_{k-1}^i` carried from the
previous step (uniform after resampling, and at ``k = 0``),

.. math::

    \log \hat p(y_k \mid y_{0:k-1}) = \log \sum_i W_{k-1}^i \alpha_k^i, \qquad
    W_k^i \propto W_{k-1}^i \alpha_k^i ,

both by ``logsumexp``; the sum over ``k`` is the usual unbiased estimate of
:math:`p(y_{0:N-1})` (in the likelihood, not its log), with or without resampling.
Filtered moments are the weighted mean and covariance of :math:`\{x_k^i, W_k^i\}` (computed
before resampling), and :math:`\mathrm{ESS}_k = 1 / \sum_i (W_k^i)^2`.  When
:math:`\mathrm{ESS}_k < \text{ess\_threshold} \cdot n` the particles are resampled (ancestors
from :mod:`~jaxfusion.filters.resampling`, static shapes, ``lax.cond``) and the weights reset
to :math:`1/n`; ``ess_threshold = 1`` resamples at every step, ``0`` never.

**Underflow guard.**  ``NaN`` weight increments count as ``-inf``.  If every
:math:`W_{k-1}^i \alpha_k^i` is zero (all log-weights ``-inf``), the weights fall back to
uniform and the step contributes :data:`LOG_LIKELIHOOD_FLOOR` (``-1e30``) to the
log-likelihood instead of ``-inf``; every increment is also clipped below at that floor, so
the output stays finite.  A log-likelihood at or below ``-1e30`` therefore means "the
particles could not explain the data".  (The weights are guarded, not the particles: with the
EKF proposal an absurd outlier such as ``y = 1e200`` moves the particles to ``~1e200`` and their
covariance overflows; the means, ESS and log-likelihood stay finite.)

**Time indexing** (DESIGN §7): the step for ``k`` proposes ``x_k`` (from the prior at ``k = 0``),
weights it with ``y_k``, resamples, and then evaluates :math:`a^i = f(x_k^i, u_k)` for the next
step, so :func:`pf_step` takes ``(y_k, u_k)`` exactly as :func:`~jaxfusion.filters.ekf_step`.
The same pure step runs in the :func:`particle_filter` scan and online (:func:`pf_init`,
:func:`pf_step`).  PRNG keys are explicit; the same key gives the same result.

The particle filter is not meant to be differentiated (resampling is discontinuous).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._types import Array, Float, PRNGKeyArray
from ..ssm import NonlinearGaussianSSM
from ._core import measurement_update
from .ekf import _check_output_shapes, _dtype, _prepare
from .resampling import SCHEMES, normalise_log_weights

__all__ = [
    "LOG_LIKELIHOOD_FLOOR",
    "ParticleFilterResult",
    "ParticleFilterState",
    "particle_filter",
    "pf_init",
    "pf_step",
]

LOG_LIKELIHOOD_FLOOR = -1e30
"""Lower bound of each step's log-likelihood increment (used when every weight underflows)."""

PROPOSALS = ("ekf", "bootstrap")

_LOG_2PI = math.log(2.0 * math.pi)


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


# ---------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------
def _check_options(proposal, resampling, ess_threshold) -> float:
    if not isinstance(proposal, str) or proposal not in PROPOSALS:
        raise ValueError(f"proposal must be one of {PROPOSALS}, got {proposal!r}")
    if not isinstance(resampling, str) or resampling not in SCHEMES:
        raise ValueError(f"resampling must be one of {tuple(SCHEMES)}, got {resampling!r}")
    if isinstance(ess_threshold, jax.core.Tracer):
        raise ValueError("ess_threshold must be a Python number in [0, 1], not a traced array")
    try:
        thr = float(ess_threshold)
    except (TypeError, ValueError) as e:
        raise ValueError(f"ess_threshold must be a number in [0, 1], got {ess_threshold!r}") from e
    if not (0.0 <= thr <= 1.0):  # also rejects NaN
        raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
    return thr


def _check_num_particles(num_particles) -> int:
    if (
        isinstance(num_particles, bool)
        or not isinstance(num_particles, int | np.integer)
        or num_particles < 1
    ):
        raise ValueError(f"num_particles must be an integer >= 1, got {num_particles!r}")
    return int(num_particles)


def _check_key(key):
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


def _check_model(model):
    if not isinstance(model, NonlinearGaussianSSM):
        raise ValueError(f"model must be a NonlinearGaussianSSM, got {type(model).__name__}")
    model.check()
    return model


# ---------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------
def _psd_factor(Q: Float[Array, "nv nv"]) -> Float[Array, "nv nv"]:
    """``S`` with ``S S^T = Q``: Cholesky, or the symmetric square root if that fails."""
    L = jnp.linalg.cholesky(Q)

    def sqrtm(Q):
        lam, V = jnp.linalg.eigh(0.5 * (Q + Q.T))
        return (V * jnp.sqrt(jnp.clip(lam, 0.0))) @ V.T

    return jax.lax.cond(jnp.all(jnp.isfinite(L)), lambda Q: L, sqrtm, Q)


def _factors(model: NonlinearGaussianSSM):
    """Per-model constants of the step: ``(chol(P0), S)`` with ``S S^T = Q``."""
    return jnp.linalg.cholesky(model.P0), _psd_factor(model.Q)


def _log_lik_batch(
    hx: Float[Array, "n ny"], y: Float[Array, " ny"], R: Float[Array, "ny ny"]
) -> Float[Array, " n"]:
    r"""``log N(y; hx^i, R)`` for every row of ``hx``, over the observed (non-NaN) entries.

    Missing entries are removed exactly as in :func:`~jaxfusion.filters.measurement_update`
    (zero residual, unit variance decoupled from the rest, no ``2 pi`` term).  One Cholesky
    factor of the masked ``R`` is shared by all particles.
    """
    observed = ~jnp.isnan(y)
    o = observed.astype(hx.dtype)
    Rm = R * (o[:, None] * o[None, :]) + jnp.diag(1 - o)
    LR = jnp.linalg.cholesky(Rm)
    r = jnp.where(observed, jnp.where(observed, y, 0) - hx, 0)  # (n, ny)
    z = jsl.solve_triangular(LR, r.T, lower=True)  # (ny, n)
    const = -jnp.sum(jnp.log(jnp.diagonal(LR))) - 0.5 * _LOG_2PI * jnp.sum(o)
    return -0.5 * jnp.sum(z * z, axis=0) + const


def _affine(a, B, w):
    """``a^i + B^i w^i`` for shared ``B (nx, nw)`` or per-particle ``B (n, nx, nw)``."""
    if B.ndim == 2:
        return a + w @ B.T
    return a + jnp.einsum("nij,nj->ni", B, w)


def _propose(model, proposal, a, B, key, y, u, R):
    """Sample ``x^i = a^i + B^i w^i`` from the proposal; return ``(x (n, nx), log alpha (n,))``."""
    n = a.shape[0]
    nw = B.shape[-1]
    z = jax.random.normal(key, (n, nw), dtype=a.dtype)
    h_batch = jax.vmap(model.h, in_axes=(0, None))

    if proposal == "bootstrap":
        x = _affine(a, B, z)
        return x, _log_lik_batch(h_batch(x, u), y, R)

    eye = jnp.eye(nw, dtype=a.dtype)
    zero = jnp.zeros((nw,), dtype=a.dtype)

    def one(a_i, B_i, z_i):
        def h_w(w, u):
            return model.h(a_i + B_i @ w, u)

        mu, Sigma, _ = measurement_update(zero, eye, y, h_w, u, R)
        L = jnp.linalg.cholesky(Sigma)
        w = mu + L @ z_i
        # log N(w; 0, I) - log N(w; mu, L L^T); the 2 pi terms cancel.
        corr = 0.5 * (z_i @ z_i) - 0.5 * (w @ w) + jnp.sum(jnp.log(jnp.diagonal(L)))
        return w, corr

    w, corr = jax.vmap(one, in_axes=(0, 0 if B.ndim == 3 else None, 0))(a, B, z)
    x = _affine(a, B, w)
    return x, _log_lik_batch(h_batch(x, u), y, R) + corr


def _noise_factor(model: NonlinearGaussianSSM, particles: Float[Array, "n nx"]) -> Array:
    """``G(x^i)`` for every particle: ``(n, nx, nv)``, or ``(nx, nv)`` if ``G`` ignores ``x``.

    A constant noise map (a common case, e.g. ``lambda x: G0``) is detected at trace time
    (``vmap`` with ``out_axes=None`` only succeeds when the output does not depend on the
    batched input); the shared matrix keeps the proposal's per-particle work minimal.
    """
    try:
        return jax.vmap(model.noise_map, out_axes=None)(particles)
    except ValueError:
        return jax.vmap(model.noise_map)(particles)


def _weighted_moments(x: Float[Array, "n nx"], log_W: Float[Array, " n"]):
    W = jnp.exp(log_W)
    mean = W @ x
    d = x - mean
    cov = (d * W[:, None]).T @ d
    return mean, 0.5 * (cov + cov.T)


def _step(
    model: NonlinearGaussianSSM,
    factors,
    state: ParticleFilterState,
    y: Float[Array, " ny"],
    u: Array,
    proposal: str,
    resampling: str,
    ess_threshold: float,
):
    """One particle-filter step for sample ``k = state.step`` (see the module docstring).

    Args:
        model: the model, arrays in the working dtype.
        factors: ``(chol(P0) (nx, nx), S (nv, nv))`` from :func:`_factors`.
        state: :class:`ParticleFilterState` after sample ``k - 1``.
        y: measurement ``(ny,)`` (``NaN`` = missing).
        u: input ``(nu,)`` (``nu`` may be 0).
        proposal, resampling, ess_threshold: static options (validated by the caller).

    Returns:
        ``(new_state, (mean (nx,), cov (nx, nx), ess (), resampled ()))``.
    """
    L0, S = factors
    n, nx = state.particles.shape
    key, k_prop, k_res = jax.random.split(state.key, 3)
    R = model.R

    def from_prior(state):
        a = jnp.broadcast_to(model.m0, (n, nx))
        return _propose(model, proposal, a, L0, k_prop, y, u, R)

    def from_transition(state):
        if model.G is None:
            B = S
        else:
            B = _noise_factor(model, state.particles) @ S
        return _propose(model, proposal, state.predicted, B, k_prop, y, u, R)

    dtype = state.log_weights.dtype

    def cast(fn):  # user callables may compute in a wider dtype than the model's arrays
        return lambda state: tuple(a.astype(dtype) for a in fn(state))

    x, log_alpha = jax.lax.cond(state.step == 0, cast(from_prior), cast(from_transition), state)

    log_W, log_sum = normalise_log_weights(state.log_weights + log_alpha)
    floor = jnp.asarray(LOG_LIKELIHOOD_FLOOR, log_W.dtype)
    ll_inc = jnp.maximum(jnp.where(jnp.isnan(log_sum), floor, log_sum), floor)
    mean, cov = _weighted_moments(x, log_W)
    ess = jnp.exp(-jax.nn.logsumexp(2.0 * log_W))

    scheme = SCHEMES[resampling]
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
            lambda lw: scheme(k_res, lw, n),
            lambda lw: jnp.arange(n, dtype=jnp.int32),
            log_W,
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


def _init(model: NonlinearGaussianSSM, key, n: int) -> ParticleFilterState:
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


@eqx.filter_jit
def _pf_jit(model, ys, us, key, num_particles, proposal, resampling, ess_threshold):
    model = model.astype(_dtype(model))
    dtype = model.m0.dtype
    N = ys.shape[0]
    u0 = jnp.zeros((0,), dtype) if us is None else us[0]
    _check_output_shapes(model, model.m0, u0)
    factors = _factors(model)

    def step(state, inputs):
        y, u = inputs
        if u is None:
            u = jnp.zeros((0,), dtype)
        return _step(model, factors, state, y, u, proposal, resampling, ess_threshold)

    final, (means, covs, ess, res) = jax.lax.scan(
        step, _init(model, key, num_particles), (ys, us), length=N
    )
    return ParticleFilterResult(means, covs, ess, final.log_likelihood, res)


# ---------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------
def particle_filter(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None,
    key: PRNGKeyArray,
    num_particles: int,
    proposal: str = "ekf",
    resampling: str = "systematic",
    ess_threshold: float = 0.5,
) -> ParticleFilterResult:
    r"""Particle filter over ``N`` samples (OBS4; maths in the module docstring).

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM` (any ``G``, ``Q`` may be singular).
        ys: measurements ``(N, ny)``, ``N >= 1``; ``NaN`` entries are missing.
        us: inputs ``(N, nu)`` or ``None`` (then ``f`` and ``h`` get a ``(0,)`` array).
        key: PRNG key (``jax.random.key`` or ``jax.random.PRNGKey``); same key, same result.
        num_particles: number of particles ``n >= 1`` (static).
        proposal: ``"ekf"`` (EKF approximation of the optimal proposal, per particle) or
            ``"bootstrap"`` (the transition).
        resampling: ``"systematic"``, ``"stratified"`` or ``"multinomial"``.
        ess_threshold: resample when ``ESS < ess_threshold * n``; in ``[0, 1]`` (``1``: every
            step, ``0``: never).

    Returns:
        :class:`ParticleFilterResult` with ``means (N, nx)``, ``covs (N, nx, nx)`` (weighted,
        of ``p(x_k | y_0..y_k)``), ``ess (N,)``, the scalar ``log_likelihood`` estimate and
        ``resampled (N,)``.

    Raises:
        ValueError: naming the argument: ``num_particles < 1``, an unknown ``proposal`` or
            ``resampling``, ``ess_threshold`` outside ``[0, 1]``, a malformed ``key``, and the
            shape/value errors of :func:`~jaxfusion.filters.ekf` for ``model``, ``ys``, ``us``.

    Jitted internally; works under ``jit`` and ``vmap`` (e.g. over keys).  Cost per step is
    ``O(n)`` model evaluations (plus an ``O(n log n)`` resampling); the EKF proposal adds one
    Jacobian of ``h`` and small ``(nw, nw)`` factorisations per particle.
    """
    n = _check_num_particles(num_particles)
    thr = _check_options(proposal, resampling, ess_threshold)
    key = _check_key(key)
    model = _check_model(model)
    model, ys, us, _, _ = _prepare(model, ys, us, None, None)
    return _pf_jit(model, ys, us, key, n, proposal, resampling, thr)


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
    n = _check_num_particles(num_particles)
    key = _check_key(key)
    model = _check_model(model)
    return _init(model.astype(_dtype(model)), key, n)


def pf_step(
    model: NonlinearGaussianSSM,
    state: ParticleFilterState,
    y: Float[Array, " ny"],
    u: Float[Array, " nu"] | None = None,
    *,
    proposal: str = "ekf",
    resampling: str = "systematic",
    ess_threshold: float = 0.5,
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
        proposal, resampling, ess_threshold: as in :func:`particle_filter`.

    Returns:
        ``(new_state, mean (nx,), cov (nx, nx))`` of ``p(x_k | y_0..y_k)``; ``new_state``
        also holds ``ess``, ``resampled`` and the accumulated ``log_likelihood``.
    """
    thr = _check_options(proposal, resampling, ess_threshold)
    return _pf_step_jit(model, state, y, u, proposal, resampling, thr)


@eqx.filter_jit
def _pf_step_jit(model, state, y, u, proposal, resampling, ess_threshold):
    model = model.astype(_dtype(model))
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
    _check_output_shapes(model, model.m0, u)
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
    new, (mean, cov, _, _) = _step(
        model, _factors(model), state, y.astype(dtype), u, proposal, resampling, ess_threshold
    )
    return new, mean, cov
