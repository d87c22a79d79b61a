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

* :class:`Bootstrap` (``"bootstrap"``): :math:`q(w) = \mathcal N(0, I)`, weight increment
  :math:`\log \alpha^i = \log p(y_k \mid x_k^i)`.
* :class:`EKFProposal` (``"ekf"``, the default; the optimal proposal
  :math:`p(x_k \mid x_{k-1}^i, y_k)` approximated by one EKF measurement update per
  particle): the prior :math:`\mathcal N(0, I)` of :math:`w^i` is updated with
  :math:`y_k = h(a^i + B^i w, u_k) + e_k`, linearised at :math:`w = 0`,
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
  (``EKFProposal(linearise_at=...)``):

  - ``"particles"`` (default, the textbook EKF proposal): at every :math:`a^i`, Jacobians by
    forward mode along the ``nw`` columns of :math:`B^i` (or ``h``'s own
    ``value_and_jacobian``), ``vmap``-ed; the per-particle algebra is written out entry by
    entry (:mod:`jaxfusion._linalg`'s entry lists) so that it runs as a few fused loops over
    the particles.  Cost: ``h`` and ``nw``
    tangents per particle, plus one more ``h`` for the weights.
  - ``"mean"``: once, at the weighted mean :math:`\bar a` of the :math:`a^i`:
    :math:`h^i = h(\bar a) + H (a^i - \bar a)`, one :math:`H`, so one ``(nw, nw)``
    factorisation and gain serve every particle.  Cost: about a bootstrap filter's (one ``h``
    per particle, for the weights).  The weights use the exact ``h``, so the filter remains
    consistent as the number of particles grows; but when the cloud is wide compared with the
    curvature of ``h`` (a bimodal posterior, say) the proposal can all but miss a mode, and the
    estimate is then biased at any practical number of particles.  For model 2 on the SIM
    records (a cloud of ~1e-5 rad) it is as efficient as ``"particles"`` (same ESS and TCP
    error).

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
from the ``resampling`` callable, :mod:`._resampling`; static shapes, ``lax.cond``) and the
weights reset to :math:`1/n`; ``ess_threshold = 1`` resamples at every step, ``0`` never.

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

**Layout.**  One concept per module: :mod:`._state` (the carry and the result),
:mod:`._options` (checks of the arguments), :mod:`._noise` (noise coordinates and normal
draws), :mod:`._reductions` (sums over the cloud), :mod:`._measurement` (the particles'
measurement log-likelihood), :mod:`._proposals` (:class:`Bootstrap`, :class:`EKFProposal`),
:mod:`._resampling` (:func:`systematic`, :func:`stratified`, :func:`multinomial`),
:mod:`._moments`, :mod:`._step` (the pure step), :mod:`._policy` (when the scan is one
kernel), :mod:`._api` (:func:`particle_filter`, :func:`pf_init`, :func:`pf_step`),
:mod:`._packing` and :mod:`._online` (:class:`OnlinePF`, :func:`pf_online`).
"""

from ._api import particle_filter as particle_filter
from ._api import pf_init as pf_init
from ._api import pf_step as pf_step
from ._online import OnlinePF as OnlinePF
from ._online import pf_online as pf_online
from ._proposals import Bootstrap as Bootstrap
from ._proposals import EKFProposal as EKFProposal
from ._resampling import multinomial as multinomial
from ._resampling import stratified as stratified
from ._resampling import systematic as systematic
from ._state import LOG_LIKELIHOOD_FLOOR as LOG_LIKELIHOOD_FLOOR
from ._state import ParticleFilterResult as ParticleFilterResult
from ._state import ParticleFilterState as ParticleFilterState
