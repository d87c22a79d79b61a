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
  EKF measurement update per particle): the prior :math:`\mathcal N(0, I)` of :math:`w^i` is
  updated with :math:`y_k = h(a^i + B^i w, u_k) + e_k`, linearised at :math:`w = 0`,
  :math:`h \approx h^i + H_w^i w` with :math:`H_w^i = \partial h/\partial x\, B^i`, giving
  :math:`q^i = \mathcal N(\mu^i, \Sigma^i)`.  Because the prior is the identity this needs no
  Joseph form: with the whitened :math:`\tilde H = L_R^{-1} H_w^i`,
  :math:`\tilde r = L_R^{-1}(y_k - h^i)`, :math:`\Lambda = (\Sigma^i)^{-1} = I + \tilde H^\top
  \tilde H` and :math:`\mu^i = \Lambda^{-1} \tilde H^\top \tilde r`.  Sampling is exact and
  factorisation-light: for ``nw <= ny`` (information form) :math:`\Lambda = L L^\top`,
  :math:`w^i = L^{-\top}(L^{-1} \tilde H^\top \tilde r + z^i)`; for ``nw > ny``
  (perturbation form) :math:`S = I + \tilde H \tilde H^\top` (``ny x ny``),
  :math:`w^i = z^i + \tilde H^\top S^{-1} (\tilde r - e^i - \tilde H z^i)` with
  :math:`z^i \sim \mathcal N(0, I_{n_w})`, :math:`e^i \sim \mathcal N(0, I_{n_y})` — a draw
  from :math:`\mathcal N(\mu^i, I - \tilde H^\top S^{-1} \tilde H)` without a square root of
  :math:`\Sigma^i`, and :math:`\log\det\Sigma^i = -\log\det S`.  The weight increment is

  .. math::

      \log \alpha^i = \log p(y_k \mid x_k^i) + \log \mathcal N(w^i; 0, I)
                      - \log q^i(w^i)
                    = \log p(y_k \mid x_k^i) - \tfrac12 \|w^i\|^2
                      + \tfrac12 (w^i - \mu^i)^\top \Lambda (w^i - \mu^i)
                      + \tfrac12 \log\det \Sigma^i .

  On a linear Gaussian model this *is* the optimal proposal and :math:`\alpha^i` equals
  :math:`p(y_k \mid x_{k-1}^i)`, independent of the sample drawn.  Where ``h`` is linearised
  (``linearise_at``):

  - ``"particles"`` (default, the textbook EKF proposal): at every :math:`a^i`, Jacobians by
    forward mode along the ``nw`` columns of :math:`B^i` (or ``h``'s own
    ``value_and_jacobian``), ``vmap``-ed; the per-particle algebra is written out entry by
    entry so that it runs as a few fused loops over the particles.  Cost: ``h`` and ``nw``
    tangents per particle, plus one more ``h`` for the weights.
  - ``"mean"``: once, at the weighted mean :math:`\bar a` of the :math:`a^i`:
    :math:`h^i = h(\bar a) + H (a^i - \bar a)`, one :math:`H`, so one ``(nw, nw)``
    factorisation and gain serve every particle.  Cost: about a bootstrap filter's (one ``h``
    per particle, for the weights).  The filter stays exact (the weights use the exact
    ``h``); only the proposal is less tailored when the cloud is wide compared with the
    curvature of ``h``.  For model 2 on the SIM records (a cloud of ~1e-5 rad) it is as
    efficient as ``"particles"`` (same ESS and TCP error) at a third of the cost.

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
:func:`pf_step`, or :func:`pf_online`: compiled ahead of time with the model frozen in, the
lowest latency in a robot loop).  PRNG keys are explicit; the same key gives the same result.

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

from .._batching import one_at_a_time
from .._linalg import columns_times_rows, small_matmul
from .._types import Array, Float, PRNGKeyArray
from .._vectorised import log_many, sincos
from .._xla import LARGE_REDUCTION as _YNN_MIN_ELEMENTS
from .._xla import one_kernel
from ..ssm import NonlinearGaussianSSM
from ._core import (
    _backward_rows,
    _cholesky_entries,
    _forward_rows,
    measurement_update,
    value_and_jacobian,
)
from ._ekf import _check_output_shapes, _dtype, _prepare
from ._online import OnlineArgs, aot_compile
from .resampling import SCHEMES, ancestors_normalised, normalise_log_weights

__all__ = [
    "LOG_LIKELIHOOD_FLOOR",
    "OnlinePF",
    "ParticleFilterResult",
    "ParticleFilterState",
    "particle_filter",
    "pf_init",
    "pf_online",
    "pf_step",
]

LOG_LIKELIHOOD_FLOOR = -1e30
"""Lower bound of each step's log-likelihood increment (used when every weight underflows)."""

PROPOSALS = ("ekf", "bootstrap")
LINEARISE_AT = ("particles", "mean")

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
def _check_options(proposal, resampling, ess_threshold, linearise_at="particles") -> float:
    if not isinstance(proposal, str) or proposal not in PROPOSALS:
        raise ValueError(f"proposal must be one of {PROPOSALS}, got {proposal!r}")
    if not isinstance(linearise_at, str) or linearise_at not in LINEARISE_AT:
        raise ValueError(f"linearise_at must be one of {LINEARISE_AT}, got {linearise_at!r}")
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


# ---------------------------------------------------------------------------------------
# Measurement whitening and the log-likelihood of the particles
# ---------------------------------------------------------------------------------------
class _Whitener(NamedTuple):
    """``W = L_R^{-1}`` for the masked ``R`` (missing components: unit variance, decoupled;
    as in :func:`~jaxfusion.filters.measurement_update`) and the constant
    ``-log det L_R - n_obs/2 log 2 pi`` of ``log N(y; hx, R)``."""

    observed: Array
    W: Float[Array, "ny ny"]
    const: Float[Array, ""]


def _whitener(y: Float[Array, " ny"], R: Float[Array, "ny ny"]) -> _Whitener:
    observed = ~jnp.isnan(y)
    o = observed.astype(R.dtype)
    Rm = R * (o[:, None] * o[None, :]) + jnp.diag(1 - o)
    ny = R.shape[0]
    eye = jnp.eye(ny, dtype=R.dtype)
    if ny <= _UNROLL_MAX:  # unrolled on scalar entries: fuses, no LAPACK calls per step
        L, inv_d, log_d = _chol_entries(Rm)
        W = jnp.stack(_forward(L, inv_d, [eye[i] for i in range(ny)]))
        half_log_det = 0.5 * sum(log_d)
    else:
        LR = jnp.linalg.cholesky(Rm)
        W = jsl.solve_triangular(LR, eye, lower=True)
        half_log_det = jnp.sum(jnp.log(jnp.diagonal(LR)))
    return _Whitener(observed, W, -half_log_det - 0.5 * _LOG_2PI * jnp.sum(o))


_MM_K_MAX = 16  # inner dimension up to which the products below are written elementwise


def _mm(A: Array, B: Array) -> Array:
    """``A @ B`` in full precision for the particle filter's shapes: a matrix of particle rows
    ``(n, k)`` times a small ``(k, m)``, or weights ``(n,)`` times ``(n, m)``.  Written
    elementwise (a sum of ``k`` products of columns; a weighted sum over the particles) up to
    ``k = _MM_K_MAX``: XLA fuses that into the loops around it, where a ``dot`` is a separate
    library call (measured on the ``particle_filter`` scan, model 2, with the elementwise
    moments and whitening: 1000 particles, bootstrap 172 -> 150 µs per step, EKF proposal
    345 -> 314 µs; 100 particles, bootstrap 29.5 -> 25.1 µs; the online step about the same).
    Not :func:`~jaxfusion._linalg.small_matmul`: that one bounds ``m k n`` (the filters' 8 x 8
    matrices), whereas here ``n`` is the number of particles and only ``k`` must be small."""
    if B.ndim == 2 and A.ndim == 2 and A.shape[1] <= _MM_K_MAX:
        return columns_times_rows(A, B)
    if A.ndim == 1 and B.ndim == 2:
        return _sum_rows(A[:, None] * B)
    return jnp.matmul(A, B, precision=jax.lax.Precision.HIGHEST)


def _sum_rows(a: Float[Array, "n m"]) -> Float[Array, " m"]:
    """``a.sum(axis=0)`` (a sum over the particles), as XLA:CPU runs it fast and a one-kernel
    step can compile it.

    First ``_FOLDS`` contiguous blocks of rows are added elementwise (one vectorised pass over
    ``a``, leaving ``n / _FOLDS`` rows): XLA:CPU's reductions are scalar loops, ~0.5 ns per
    entry here, elementwise additions several times faster (measured, the ``particle_filter``
    scan on model 2, one core, per step: bootstrap 100 particles 11.9 -> 10.3-10.7 µs, 300:
    32 -> 29; EKF proposal at the mean, 1000 particles, 106 -> 92; 4 or 16 blocks no better).
    The remaining rows are summed in blocks of fewer than ``_YNN_MIN_ELEMENTS`` entries each:
    XLA:CPU gives a larger reduction to a YNNPACK fusion, which keeps the filter's scan from
    compiling as one kernel (see :mod:`jaxfusion._xla`).  The order of the additions
    differs from ``jnp.sum``'s, so results agree to rounding.
    """
    n = a.shape[0]
    if n < 4 * _FOLDS:
        return _sum_blocks(a)
    r = n // _FOLDS
    head = a[:r]
    for i in range(1, _FOLDS):
        head = head + a[i * r : (i + 1) * r]
    total = _sum_blocks(head)
    if n > _FOLDS * r:
        total = total + _sum_blocks(a[_FOLDS * r :])
    return total


_FOLDS = 8


def _sum_blocks(a: Float[Array, "n m"]) -> Float[Array, " m"]:
    """``a.sum(axis=0)`` in blocks of rows of fewer than ``_YNN_MIN_ELEMENTS`` entries each."""
    n, m = a.shape
    rows = max(1, (_YNN_MIN_ELEMENTS - 1) // max(m, 1))
    if n <= rows:
        return jnp.sum(a, axis=0)
    total = jnp.sum(a[:rows], axis=0)
    for i in range(rows, n, rows):
        total = total + jnp.sum(a[i : i + rows], axis=0)
    return total


def _residuals(wh: _Whitener, y: Float[Array, " ny"], hx: Float[Array, "... ny"]) -> Array:
    """``y - hx`` with missing components set to zero, ``(..., ny)``."""
    return jnp.where(wh.observed, jnp.where(wh.observed, y, 0) - hx, 0)


def _log_lik_batch(
    hx: Float[Array, "n ny"], y: Float[Array, " ny"], R: Float[Array, "ny ny"], wh=None
) -> Float[Array, " n"]:
    r"""``log N(y; hx^i, R)`` for every row of ``hx``, over the observed (non-NaN) entries.

    Missing entries are removed exactly as in :func:`~jaxfusion.filters.measurement_update`
    (zero residual, unit variance decoupled from the rest, no ``2 pi`` term).  One whitening
    matrix ``L_R^{-1}`` of the masked ``R`` is shared by all particles (``wh``, if given).
    """
    wh = _whitener(y, R) if wh is None else wh
    z = _mm(_residuals(wh, y, hx), wh.W.T)
    return -0.5 * _row_norms2(z) + wh.const


def _row_norms2(z: Float[Array, "... k"]) -> Float[Array, "..."]:
    """``sum(z * z, axis=-1)``; for a few columns as a sum of columns, elementwise (no
    reduction over ``n x k`` entries, see :func:`_sum_rows`)."""
    if not 0 < z.shape[-1] <= _MM_K_MAX:
        return jnp.sum(z * z, axis=-1)
    return sum(z[..., j] * z[..., j] for j in range(z.shape[-1]))


def _affine(a, B, w):
    """``a^i + B^i w^i`` for shared ``B (nx, nw)`` or per-particle ``B (n, nx, nw)``."""
    if B.ndim == 2:
        return a + _mm(w, B.T)
    return a + jnp.sum(B * w[:, None, :], axis=-1)


# ---------------------------------------------------------------------------------------
# The EKF proposal in noise coordinates
# ---------------------------------------------------------------------------------------
def _noise_jacobian(h, a: Float[Array, " nx"], B: Float[Array, "nx nw"], u):
    """``(h(a, u), H_w)`` with ``H_w = dh/dx(a) B``, the Jacobian in noise coordinates.

    Forward mode along the ``nw`` columns of ``B`` (cheaper than ``nx`` directions when
    ``nw < nx``), unless ``h`` brings its own ``value_and_jacobian`` (then ``H B``) or
    ``nw >= nx``.
    """
    nx, nw = B.shape
    if getattr(h, "value_and_jacobian", None) is not None or nw >= nx:
        hx, H = value_and_jacobian(h, a, u)
        return hx, _mm(H, B)
    zero = jnp.zeros((nw,), a.dtype)

    def h_w(w, u):  # h(a + B w), the product written out: its tangents stay elementwise
        return h(a + sum(B[:, j] * w[j] for j in range(nw)), u)

    return value_and_jacobian(h_w, zero, u)


def _shared_gaussian(Hw: Float[Array, "ny nw"], r: Float[Array, "n ny"], z, wh: _Whitener):
    r"""The EKF proposal with one Jacobian ``H_w`` for all particles (per-particle ``r``).

    With the whitened ``\tilde H = W H_w``: ``Lambda = I + \tilde H^T \tilde H = L L^T``,
    ``mu^i = Lambda^{-1} \tilde H^T W r^i``, ``w^i = mu^i + L^{-T} z^i`` and
    ``corr^i = ||z^i||^2/2 - ||w^i||^2/2 - sum log L_jj``; the ``(nw, nw)`` factorisation and
    the gain are computed once, the per-particle work is two small products.
    """
    nw = Hw.shape[1]
    eye = jnp.eye(nw, dtype=Hw.dtype)
    Ht = small_matmul(wh.W, Hw)
    HtW = small_matmul(Ht.T, wh.W)  # H~^T W, (nw, ny)
    if nw <= _UNROLL_MAX:  # unrolled on scalar entries: no LAPACK call (one-kernel scan)
        L, inv_d, log_d = _chol_entries(eye + small_matmul(Ht.T, Ht))
        back = lambda rows: jnp.stack(_backward(L, inv_d, rows))  # noqa: E731 - L^{-T} rows
        Lit = back([eye[i] for i in range(nw)])  # L^{-T}
        gain = back(_forward(L, inv_d, [HtW[i] for i in range(nw)]))  # Lambda^{-1} H~^T W
        half_log_det = 0.5 * sum(log_d)
    else:
        L = jnp.linalg.cholesky(eye + Ht.T @ Ht)
        Lit = jsl.solve_triangular(L, eye, lower=True).T  # L^{-T}
        gain = Lit @ (Lit.T @ HtW)  # Lambda^{-1} H~^T W, (nw, ny)
        half_log_det = jnp.sum(jnp.log(jnp.diag(L)))
    w = _mm(r, gain.T) + _mm(z, Lit.T)
    corr = 0.5 * _row_norms2(z) - 0.5 * _row_norms2(w) - half_log_det
    return w, corr


_UNROLL_MAX = 8  # per-particle algebra written out up to min(ny, nw) = 8


# Per-particle Jacobians: the small dense algebra on "entry lists", a matrix being a nested
# list of its entries, each an (n,) array (one value per particle).  Written out like this
# (ny, nw are small), every product, factorisation and solve of the n per-particle updates is
# elementwise: XLA fuses them into a few loops over the particles instead of n tiny matrix
# kernels each.
# Unrolled small Cholesky and substitutions on entry lists, shared with the EKF.
_chol_entries = _cholesky_entries
_forward = _forward_rows
_backward = _backward_rows


def _box_muller(key, rows: int, n: int, dtype) -> Float[Array, "rows n"]:
    r"""``(rows, n)`` independent standard normal draws by the Box–Muller transform,
    :math:`z = \sqrt{-2 \log u_1}\,(\cos 2\pi u_2, \sin 2\pi u_2)`.

    Every normal draw of the filter comes from here.  Against ``jax.random.normal`` (an inverse
    error function per draw): XLA duplicated that polynomial into every consumer fusion of the
    per-particle proposal, whereas ``log``, ``cos`` and ``sin`` are computed once (measured,
    model 2 at 1000 particles: the filter step 535 -> 496 µs); and one logarithm serves two
    draws, whose sine and cosine come from :func:`~jaxfusion._vectorised.sincos`'s vectorised
    polynomial (bootstrap and ``"mean"`` steps ~5% faster).  The logarithm is
    :func:`~jaxfusion._vectorised.log_many`'s vectorised float64 reduction rather than the scalar
    library call (bootstrap scan, A/B: 100 particles 11.6 -> 10.5 µs per step, 1000
    particles 123 -> 113).
    """
    half = -(-rows // 2)
    u = jax.random.uniform(key, (2, half, n), dtype)
    radius = jnp.sqrt(-2.0 * log_many(1.0 - u[0]))  # 1 - u in (0, 1], exact
    sin, cos = sincos((2.0 * math.pi) * u[1])  # vectorised for float64 (many angles)
    return jnp.concatenate([radius * cos, radius * sin])[:rows]


def _batched_gaussian(Hw: list, r: list, z: list, e: list | None):
    r"""The EKF proposal with one Jacobian per particle, in whitened noise coordinates.

    ``Hw[k][j]`` and ``r[k]`` are the whitened ``W H_w^i`` and ``W r^i`` (entries ``(n,)``),
    ``z[j]`` standard normal draws.  Posterior ``N(mu, Sigma)``,
    ``Lambda = Sigma^{-1} = I + H_w^T H_w``, ``mu = Sigma H_w^T r``:

    * information form (``e is None``, used when ``nw <= ny``): ``Lambda = L L^T``
      (``nw x nw``), ``w = L^{-T} (L^{-1} H_w^T r + z)``;
    * perturbation form (``e[k]`` extra standard normals, used when ``nw > ny``): with
      ``S = I + H_w H_w^T = L L^T`` (``ny x ny``) and ``K = H_w^T S^{-1}``,
      ``w = z + K (r - e - H_w z)``, an exact draw from ``N(mu, I - K H_w)`` that needs no
      square root of ``Sigma``; ``log det Sigma = -log det S``.

    Returns ``(w (list of nw rows), corr)`` with ``corr = log N(w; 0, I) - log N(w; mu, Sigma)
    = -||w||^2/2 + (w - mu)^T Lambda (w - mu)/2 + log det(Sigma)/2``.
    """
    ny, nw = len(r), len(z)
    sq = lambda v: sum(vi * vi for vi in v)  # noqa: E731
    if e is None:
        lam = [
            [float(i == j) + sum(Hw[k][i] * Hw[k][j] for k in range(ny)) for j in range(nw)]
            for i in range(nw)
        ]
        L, inv_d, log_d = _chol_entries(lam)
        c = _forward(L, inv_d, [sum(Hw[k][i] * r[k] for k in range(ny)) for i in range(nw)])
        w = _backward(L, inv_d, [c[i] + z[i] for i in range(nw)])
        # (w - mu)^T Lambda (w - mu) = ||z||^2
        return w, 0.5 * sq(z) - 0.5 * sq(w) - 0.5 * sum(log_d)
    S = [
        [float(k == m) + sum(Hw[k][j] * Hw[m][j] for j in range(nw)) for m in range(ny)]
        for k in range(ny)
    ]
    L, inv_d, log_d = _chol_entries(S)
    g = [sum(Hw[k][j] * z[j] for j in range(nw)) + e[k] for k in range(ny)]
    p = _backward(L, inv_d, _forward(L, inv_d, r))  # S^{-1} r
    q = _backward(L, inv_d, _forward(L, inv_d, g))  # S^{-1} (H_w z + e)
    d = [z[j] - sum(Hw[k][j] * q[k] for k in range(ny)) for j in range(nw)]  # w - mu
    w = [sum(Hw[k][j] * p[k] for k in range(ny)) + d[j] for j in range(nw)]
    Hd = [sum(Hw[k][j] * d[j] for j in range(nw)) for k in range(ny)]
    return w, -0.5 * sq(w) + 0.5 * (sq(d) + sq(Hd)) - 0.5 * sum(log_d)


def _propose_ekf(model, a, B, key, y, u, R, log_w, shared_a: bool, linearise_at: str):
    """EKF proposal in noise coordinates (module docstring); ``(x (n, nx), log alpha (n,))``.

    ``shared_a``: every ``a^i`` is the same point (the prior at ``k = 0``), so one
    linearisation there is the per-particle one, exactly.
    """
    n = a.shape[0]
    nw = B.shape[-1]
    ny = y.shape[0]
    dtype = a.dtype
    wh = _whitener(y, R)
    h_batch = jax.vmap(model.h, in_axes=(0, None))
    if shared_a:
        hx, Hw = _noise_jacobian(model.h, a[0], B, u)  # B is shared at k = 0
    elif linearise_at == "mean":
        # h(a^i) ~ h(abar) + H (a^i - abar): one Jacobian and one value for the cloud
        abar = _mm(jnp.exp(log_w), a)
        h0, H = value_and_jacobian(model.h, abar, u)
        hx = h0 + _mm(a - abar, H.T)
        Hw = _mm(H, B) if B.ndim == 2 else jnp.sum(H[None, :, :, None] * B[:, None], axis=2)
    else:
        B_axis = None if B.ndim == 2 else 0
        hx, Hw = jax.vmap(_noise_jacobian, in_axes=(None, 0, B_axis, None))(model.h, a, B, u)
    Hw = jnp.where(wh.observed[:, None], Hw, 0)  # missing rows removed, (ny, nw) or (n, ny, nw)
    r = jnp.broadcast_to(_residuals(wh, y, hx), (n, ny))
    if Hw.ndim == 2:  # one Jacobian for all particles
        z = _box_muller(key, nw, n, dtype).T  # (nw, n): the fast layout on CPU
        w, corr = _shared_gaussian(Hw, r, z, wh)
    else:
        # Batch-last from here: one transpose of the Jacobians and residuals to (ny, nw, n) and
        # (ny, n), then whitening (W H_w^i, W r^i; W lower triangular, shared) and the
        # per-particle algebra on rows of n values (measured: a (n, ny, ny, nw) broadcast
        # product for the whitening cost twice the whole per-particle algebra).
        HwT = jnp.transpose(Hw, (1, 2, 0))
        rT = r.T
        Wl = [[wh.W[k, m] for m in range(k + 1)] for k in range(ny)]
        Ht = [
            [sum(Wl[k][m] * HwT[m, j] for m in range(k + 1)) for j in range(nw)] for k in range(ny)
        ]
        rt = [sum(Wl[k][m] * rT[m] for m in range(k + 1)) for k in range(ny)]
        ze = _box_muller(key, nw + (ny if nw > ny else 0), n, dtype)
        w, corr = _batched_gaussian(
            Ht,
            rt,
            [ze[j] for j in range(nw)],
            [ze[nw + k] for k in range(ny)] if nw > ny else None,
        )
        w = jnp.stack(w, axis=-1)
    x = _affine(a, B, w)
    return x, _log_lik_batch(h_batch(x, u), y, R, wh) + corr


def _propose_dense(model, a, B, key, y, u, R):
    """Per-particle EKF proposal for large ``ny`` and ``nw`` (more than ``_UNROLL_MAX``): one
    :func:`~jaxfusion.filters.measurement_update` of ``N(0, I)`` per particle (``vmap``)."""
    n = a.shape[0]
    nw = B.shape[-1]
    z = _box_muller(key, nw, n, a.dtype).T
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
    return x, _log_lik_batch(jax.vmap(model.h, in_axes=(0, None))(x, u), y, R) + corr


def _propose(
    model, proposal, a, B, key, y, u, R, log_w=None, shared_a=False, linearise_at="particles"
):
    """Sample ``x^i = a^i + B^i w^i`` from the proposal; return ``(x (n, nx), log alpha (n,))``.

    ``log_w``: normalised log-weights of the particles behind ``a`` (for ``linearise_at =
    "mean"``); ``shared_a``: all ``a^i`` equal (the prior at ``k = 0``).
    """
    n = a.shape[0]
    if proposal == "bootstrap":
        z = _box_muller(key, B.shape[-1], n, a.dtype).T
        x = _affine(a, B, z)
        return x, _log_lik_batch(jax.vmap(model.h, in_axes=(0, None))(x, u), y, R)
    per_particle = linearise_at == "particles" and not shared_a
    if per_particle and min(B.shape[-1], y.shape[0]) > _UNROLL_MAX:
        return _propose_dense(model, a, B, key, y, u, R)
    if log_w is None:
        log_w = jnp.full((n,), -math.log(n), a.dtype)
    return _propose_ekf(model, a, B, key, y, u, R, log_w, shared_a, linearise_at)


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


def _weighted_moments(x: Float[Array, "n nx"], W: Float[Array, " n"], by_product: bool = False):
    r"""Weighted mean and covariance of the particles ``x`` (normalised weights ``W``), two-pass:
    :math:`\bar x = \sum_i W^i x^i`, :math:`P = \sum_i W^i d^i d^{i\top}` with
    :math:`d^i = x^i - \bar x`; returns ``(mean (nx,), cov (nx, nx))``, ``cov`` exactly
    symmetric.

    ``by_product``: :math:`P` as one matrix product :math:`(W \odot d)^\top d`, symmetrised,
    for XLA's ordinary program.  Otherwise elementwise, as a one-kernel step can compile it:
    row ``j`` of the upper triangle, :math:`\sum_i W^i d^i_j d^i_{j:}`, is one sum over the
    particles (:func:`_sum_rows`), mirrored below the diagonal.  Measured (model 2, one core),
    against the elementwise sum of all ``nx^2`` outer-product entries this replaced: the
    moments alone, 1000 particles, 66 -> 19 µs per step as a product, 74 -> 18 as one kernel;
    256 particles as one kernel 11.3 -> 5.5; the ``particle_filter`` scan (bootstrap, full
    result) at 1000 particles 132 -> 109 µs per step, as one kernel at 256 31.7 -> 26.2 and at
    100 13.0 -> 11.7.
    """
    n, nx = x.shape
    mean = _mm(W, x)
    d = x - mean
    dw = d * W[:, None]
    if by_product:
        cov = jnp.matmul(dw.T, d, precision=jax.lax.Precision.HIGHEST)
        return mean, 0.5 * (cov + cov.T)
    rows = [_sum_rows(dw[:, j, None] * d[:, j:]) for j in range(nx)]  # row j: entries j.. nx-1
    cov = jnp.stack(
        [jnp.stack([rows[min(j, k)][abs(k - j)] for k in range(nx)]) for j in range(nx)]
    )
    return mean, cov


def _step(
    model: NonlinearGaussianSSM,
    factors,
    state: ParticleFilterState,
    y: Float[Array, " ny"],
    u: Array,
    proposal: str,
    resampling: str,
    ess_threshold: float,
    linearise_at: str = "particles",
    ordinary: bool = False,
):
    """One particle-filter step for sample ``k = state.step`` (see the module docstring).

    Args:
        model: the model, arrays in the working dtype.
        factors: ``(chol(P0) (nx, nx), S (nv, nv))`` from :func:`_factors`.
        state: :class:`ParticleFilterState` after sample ``k - 1``.
        y: measurement ``(ny,)`` (``NaN`` = missing).
        u: input ``(nu,)`` (``nu`` may be 0).
        proposal, resampling, ess_threshold, linearise_at: static options (validated by the
            caller).
        ordinary: the step is compiled as XLA's ordinary program, not as one kernel
            (:func:`~jaxfusion._xla.one_kernel`), so scatters and matrix products are
            fine: systematic / stratified ancestors come from offspring counts (a scatter;
            :func:`~jaxfusion.filters.resampling.ancestors_normalised`) rather than by a
            search, and the weighted covariance is one matrix product — the same values,
            faster there.  ``False`` where the step is one kernel (either would prevent it).

    Returns:
        ``(new_state, (mean (nx,), cov (nx, nx), ess (), resampled ()))``.
    """
    L0, S = factors
    n, nx = state.particles.shape
    key, k_prop, k_res = jax.random.split(state.key, 3)
    R = model.R

    def from_prior(state):
        a = jnp.broadcast_to(model.m0, (n, nx))
        return _propose(model, proposal, a, L0, k_prop, y, u, R, shared_a=True)

    def from_transition(state):
        if model.G is None:
            B = S
        else:
            G = _noise_factor(model, state.particles)
            B = small_matmul(G, S) if G.ndim == 2 else G @ S  # shared: no dot kernel
        return _propose(
            model,
            proposal,
            state.predicted,
            B,
            k_prop,
            y,
            u,
            R,
            state.log_weights,
            linearise_at=linearise_at,
        )

    dtype = state.log_weights.dtype

    def cast(fn):  # user callables may compute in a wider dtype than the model's arrays
        return lambda state: tuple(a.astype(dtype) for a in fn(state))

    x, log_alpha = jax.lax.cond(state.step == 0, cast(from_prior), cast(from_transition), state)

    log_W, log_sum = normalise_log_weights(state.log_weights + log_alpha)
    floor = jnp.asarray(LOG_LIKELIHOOD_FLOOR, log_W.dtype)
    ll_inc = jnp.maximum(jnp.where(jnp.isnan(log_sum), floor, log_sum), floor)
    W = jnp.exp(log_W)
    mean, cov = _weighted_moments(x, W, by_product=ordinary)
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
            lambda W: ancestors_normalised(resampling, k_res, W, n, by_counts=ordinary),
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


# Up to this many particles the whole scan is compiled as one kernel on CPU (``one_kernel``:
# no per-operation dispatch in the loop); above, XLA's ordinary program, whose loop emitters
# vectorise large loops better.  Measured on model 2 (400 samples, float64, one core, A/B in
# one process), µs per step, ordinary -> one kernel, the full result (means only, where the
# ordinary program drops the covariances but a kernel cannot): bootstrap at 300 particles
# 42.5 -> 32.5 (37.1 -> 32.7), 500: 63.1 -> 51.1 (54.4 -> 51.3), 700: 76.0 -> 63.1 (64.4 ->
# 63.8), 1000: 104.2 -> 91.3 (88.3 -> 90.1); EKF proposal at the mean, 1000: 157.2 -> 107.3
# (140.8 -> 107.3); at the particles, 1000: 279.0 -> 270.8 (261.9 -> 269.3).  At 1500
# particles the ordinary program is faster for every proposal, and above 1024 some reduction
# exceeds what the one-kernel emitter compiles.  The online step (``pf_online``) is one kernel
# at every size: it measured faster throughout (1000 particles, bootstrap 225 -> 171 µs per
# call).
_ONE_KERNEL_MAX_PARTICLES = 1024


def _scan_is_one_kernel(num_particles: int) -> bool:
    """Whether ``particle_filter``'s scan compiles as one kernel at this size (above it, the
    ordinary program, where resampling goes by offspring counts and the covariance is a matrix
    product; ``pf_step`` follows it)."""
    return num_particles <= _ONE_KERNEL_MAX_PARTICLES


def _one_run_at_a_time(fn, model: NonlinearGaussianSSM, *args):
    """``fn(model, *args)``; under ``vmap`` (over keys, records, models) one run at a time on
    CPU (:func:`~jaxfusion._batching.one_at_a_time`, the model's arrays explicit arguments): the
    cloud is already wide, and the batched program measured 1.5-2x slower per run."""
    params, static = eqx.partition(model, eqx.is_array)
    return one_at_a_time(lambda params, *a: fn(eqx.combine(params, static), *a))(params, *args)


@eqx.filter_jit
def _pf_jit(model, ys, us, key, num_particles, proposal, resampling, ess_threshold, linearise_at):
    model = model.astype(_dtype(model))
    dtype = model.m0.dtype
    N = ys.shape[0]
    u0 = jnp.zeros((0,), dtype) if us is None else us[0]
    _check_output_shapes(model, model.m0, u0)
    kernel = _scan_is_one_kernel(num_particles)

    def result(model, ys, us, key):
        factors = _factors(model)

        def step(state, inputs):
            y, u = inputs
            if u is None:
                u = jnp.zeros((0,), dtype)
            return _step(
                model,
                factors,
                state,
                y,
                u,
                proposal,
                resampling,
                ess_threshold,
                linearise_at,
                ordinary=not kernel,
            )

        def run(state, ys, us):
            return jax.lax.scan(step, state, (ys, us), length=N)

        if kernel:
            run = one_kernel(run)  # on CPU, where XLA can compile it so (jaxfusion._xla)
        final, (means, covs, ess, res) = run(_init(model, key, num_particles), ys, us)
        return ParticleFilterResult(means, covs, ess, final.log_likelihood, res)

    return _one_run_at_a_time(result, model, ys, us, key)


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
    linearise_at: str = "particles",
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
        linearise_at: where the EKF proposal linearises ``h``: ``"particles"`` (at every
            particle's predicted mean) or ``"mean"`` (once, at the cloud's weighted mean; about
            the bootstrap's cost).  Ignored by ``"bootstrap"``.

    Returns:
        :class:`ParticleFilterResult` with ``means (N, nx)``, ``covs (N, nx, nx)`` (weighted,
        of ``p(x_k | y_0..y_k)``), ``ess (N,)``, the scalar ``log_likelihood`` estimate and
        ``resampled (N,)``.

    Raises:
        ValueError: naming the argument: ``num_particles < 1``, an unknown ``proposal``,
            ``resampling`` or ``linearise_at``, ``ess_threshold`` outside ``[0, 1]``, a
            malformed ``key``, and the shape/value errors of :func:`~jaxfusion.filters.ekf`
            for ``model``, ``ys``, ``us``.

    Jitted internally; works under ``jit`` and ``vmap`` (over keys, records, models).  Under
    ``vmap`` on a CPU the runs go one at a time through the single-run program
    (:func:`~jaxfusion._batching.one_at_a_time`: the cloud is already wide, and the batched
    program measured 1.5-2x slower per run), so each run of a batch equals the single call with
    its key; elsewhere (GPU) ``vmap`` batches.  Cost per step is
    ``O(n)`` model evaluations (plus an ``O(n log n)`` resampling); the EKF proposal with
    ``linearise_at="particles"`` adds ``nw`` tangents of ``h`` and small factorisations per
    particle.
    """
    n = _check_num_particles(num_particles)
    thr = _check_options(proposal, resampling, ess_threshold, linearise_at)
    key = _check_key(key)
    model = _check_model(model)
    model, ys, us, _, _ = _prepare(model, ys, us, None, None)
    return _pf_jit(model, ys, us, key, n, proposal, resampling, thr, linearise_at)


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
    linearise_at: str = "particles",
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
    thr = _check_options(proposal, resampling, ess_threshold, linearise_at)
    return _pf_step_jit(model, state, y, u, proposal, resampling, thr, linearise_at)


@eqx.filter_jit
def _pf_step_jit(model, state, y, u, proposal, resampling, ess_threshold, linearise_at):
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
    # as the scan at this size (_pf_jit), so that stepping reproduces it
    ordinary = not _scan_is_one_kernel(state.particles.shape[0])

    def one(model, state, y, u):
        new, (mean, cov, _, _) = _step(
            model,
            _factors(model),
            state,
            y,
            u,
            proposal,
            resampling,
            ess_threshold,
            linearise_at,
            ordinary=ordinary,
        )
        return new, mean, cov

    return _one_run_at_a_time(one, model, state, y.astype(dtype), u)


# ---------------------------------------------------------------------------------------
# Ahead-of-time compiled online stepper
# ---------------------------------------------------------------------------------------
_BYTE_SHIFTS = (0, 8, 16, 24)


class _Packing:
    """The filtered mean and a :class:`ParticleFilterState` as one vector of the working dtype,

    ``[mean (nx) | particles (n nx) | log_weights (n) | predicted (n nx) | log_likelihood |
    ess | resampled | started | key]``,

    for the online executable (one array in and out instead of ten: JAX's dispatch costs
    ~2-5 µs per array).  ``started`` is ``step > 0`` (all the step needs; the count is kept in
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


class OnlinePF(OnlineArgs):
    """A particle filter for a real-time loop: :func:`_step` compiled ahead of time with the
    model frozen in.  Build it with :func:`pf_online`.

    :meth:`step` is pure (``(state, y, u) -> (state, mean, cov)``, the state holds the PRNG
    key); :meth:`update` keeps the state in the object.  Both run the same step as
    :func:`particle_filter`, so a loop over a record from ``initial_state`` reproduces the scan
    at the same key.

    Trade-off (as :class:`~jaxfusion.filters.OnlineEKF`): the model's arrays and the options are
    constants of the executable, so only ``state, y, u`` cross into it per call; changing a
    value needs a new :func:`pf_online`.

    Latency: :meth:`update` runs a second executable of the same step on one packed vector
    (:class:`_Packing`: the mean, the state's arrays and the key's bytes) and one ``[y | u]``
    vector, instead of the ten arrays of :meth:`step` (JAX's dispatch costs a few µs per array;
    measured, model 2, 100 particles: ~50 µs less per call), called as a jitted function
    (JAX's C++ dispatch path; :meth:`~._online.OnlineArgs._packed_stepper`).  :attr:`state`
    unpacks it on access and is assignable (shapes and kind of key checked).

    Attributes:
        model: the model, cast to the working ``dtype``.
        dtype: working floating dtype.
        num_particles: ``n``.
        initial_state: :class:`ParticleFilterState` before the first sample.
        state: the current state of :meth:`update` (starts at ``initial_state``; assigning a
            :class:`ParticleFilterState` sets it).
        nu: input size the step was compiled for (``None`` until the first call if not given).
    """

    def __init__(
        self,
        model: NonlinearGaussianSSM,
        key: PRNGKeyArray,
        num_particles: int,
        *,
        proposal: str = "ekf",
        resampling: str = "systematic",
        ess_threshold: float = 0.5,
        linearise_at: str = "particles",
        dtype=None,
        nu: int | None = None,
    ):
        n = _check_num_particles(num_particles)
        self._options = (
            proposal,
            resampling,
            _check_options(proposal, resampling, ess_threshold, linearise_at),
            linearise_at,
        )
        key = _check_key(key)
        model = _check_model(model)
        self.num_particles = n
        dt = _dtype(model) if dtype is None else dtype
        self._setup(model, dt, lambda m: _init(m, key, n), nu)

    @property
    def state(self) -> ParticleFilterState:
        return self._packing.unpack(self._packed_state, self._step_count)

    @state.setter
    def state(self, state: ParticleFilterState) -> None:
        if "_packing" not in self.__dict__:  # the first assignment: initial_state, by _setup
            self._packing = _Packing(state, self.dtype)
        self._packing.check(state)
        self._packed_state = self._packing.pack(jnp.zeros((self.model.nx,), self.dtype), state)
        self._step_count = int(state.step)

    def _compile(self, nu: int) -> None:
        if nu < 0:
            raise ValueError(f"nu must be >= 0, got {nu}")
        model, dtype, ny = self.model, self.dtype, self.model.ny
        _check_output_shapes(model, model.m0, jnp.zeros((nu,), dtype))
        factors = _factors(model)  # concrete (computed here, once): constants of the step
        proposal, resampling, thr, linearise_at = self._options
        packing = self._packing

        def step(state, y, u):
            new, (mean, cov, _, _) = _step(
                model, factors, state, y, u, proposal, resampling, thr, linearise_at
            )
            return new, mean, cov

        def packed_step(s, yu):  # s: _Packing's vector, yu = [y | u]
            new, mean, _ = step(packing.unpack(s, packing.started(s)), yu[:ny], yu[ny:])
            return packing.pack(mean, new)

        # one kernel on CPU where XLA can compile it so (as the particle_filter scan)
        self._compiled = aot_compile(one_kernel(step), self.initial_state, ny, nu, dtype)
        self._packed_call = self._packed_stepper(one_kernel(packed_step), nu)
        self.nu = nu

    def update(self, y: Float[Array, " ny"], u: Float[Array, " nu"] | None = None) -> np.ndarray:
        """Advance :attr:`state` by one sample (the packed executable); return the weighted
        mean ``(nx,)`` of ``p(x_k | y_0..y_k)`` as NumPy."""
        yu = self._packed_input(y, u)
        self._packed_state = self._packed_call(self._packed_state, yu)
        self._step_count += 1
        # a NumPy view, then a copy of the mean: indexing the JAX array would cost a dispatch
        return np.asarray(self._packed_state)[: self._nx].copy()

    def step(
        self,
        state: ParticleFilterState,
        y: Float[Array, " ny"],
        u: Float[Array, " nu"] | None = None,
    ) -> tuple[ParticleFilterState, Float[Array, " nx"], Float[Array, "nx nx"]]:
        """One particle-filter step, pure: ``(new_state, mean (nx,), cov (nx, nx))`` of
        ``p(x_k | y_0..y_k)``.

        Args:
            state: :class:`ParticleFilterState` (``initial_state`` or a previous result).
            y: measurement ``(ny,)`` (NumPy or JAX; ``NaN`` = missing component).
            u: input ``(nu,)``, or ``None`` for a model without inputs.
        """
        y, u = self._args(y, u)
        return self._compiled(state, y, u)


def pf_online(
    model: NonlinearGaussianSSM,
    key: PRNGKeyArray,
    num_particles: int,
    *,
    proposal: str = "ekf",
    resampling: str = "systematic",
    ess_threshold: float = 0.5,
    linearise_at: str = "particles",
    dtype=None,
    nu: int | None = None,
) -> OnlinePF:
    """An :class:`OnlinePF`: the particle-filter step compiled ahead of time
    (``jax.jit(...).lower(...).compile()``) with the model's arrays closed over.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`; its values are frozen in.
        key: PRNG key of the filter (held in the state; same key, same result as
            :func:`particle_filter`).
        num_particles: ``n >= 1``.
        proposal, resampling, ess_threshold, linearise_at: as in :func:`particle_filter`.
        dtype: working dtype (default: the model's).
        nu: input size; compiles now if given, else on the first call.

    Returns:
        :class:`OnlinePF` with ``step(state, y, u) -> (state, mean, cov)`` (pure) and
        ``update(y, u) -> mean`` (state kept inside, NumPy out).

    Raises:
        ValueError: as :func:`particle_filter` for the options, key and model.

    Example::

        pf = pf_online(model, jax.random.key(0), 1000, linearise_at="mean", nu=2)
        for y, u in robot_loop():
            x_hat = pf.update(y, u)
    """
    return OnlinePF(
        model,
        key,
        num_particles,
        proposal=proposal,
        resampling=resampling,
        ess_threshold=ess_threshold,
        linearise_at=linearise_at,
        dtype=dtype,
        nu=nu,
    )
