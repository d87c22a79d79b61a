r"""EM for the process-noise covariance ``Q`` (DESIGN.md §6), and Alt. 2.

For ``x_{k+1} = F_1(x_k, u_k) + F_2(x_k) v_k``, ``v_k ~ N(0, Q)`` (``F_1 = model.f``,
``F_2 = model.G``), start at ``Q_0 = model.Q`` and repeat for ``l = 0, 1, ...``:

1. run the extended RTS smoother with ``Q_l``: smoothed ``xs_i``, ``P^s_i`` and the lag-one
   cross-covariances ``C_i = Cov(x_i, x_{i-1} | y)``;
2. for ``i = 1 .. N-1`` (the seed's ``i = 2 .. N``), with ``J_{1,i-1} = dF_1/dx`` at
   ``xs_{i-1}`` and the joint covariance ``P^{xi,s}`` of ``(x_{i-1}, x_i)``,

   .. math::
      M_i = (-J_{1,i-1}\ \ I)\, P^{\xi,s}_{i|N}\, (-J_{1,i-1}\ \ I)^T
            + (xs_i - F_1(xs_{i-1}))(xs_i - F_1(xs_{i-1}))^T
          = J P^s_{i-1} J^T - J C_i^T - C_i J^T + P^s_i + r_i r_i^T;

3. ``Q_{l+1} = 1/(N-1) sum_i F_2^+(xs_{i-1}) M_i F_2^+(xs_{i-1})^T`` (``F_2^+`` the
   pseudo-inverse, by a Cholesky solve of the normal equations; identity if ``G`` is None);

until ``|L_{Q_l}(y) - L_{Q_{l-m}}(y)| <= gamma`` (``L`` the log-likelihood of the smoother's
forward EKF) or ``max_iter``.  **Alt. 2** drops the covariance term of ``M_i`` and keeps only
the residuals of the smoothed states, ``M_i = r_i r_i^T``.

Both loops are a ``lax.while_loop`` (the whole EM is one jitted function), so ``jax.vmap``
over starting values runs many EMs in parallel, each lane stopping by its own rule;
:func:`em_batch` spreads them over the devices with :func:`~jaxfusion.monte_carlo`.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import check_count, check_positive, check_spd
from .._monte_carlo import monte_carlo
from .._types import Array, Float
from ..filters import _batched as bl
from ..filters import ekf, eks
from ..filters._core import value_and_jacobian
from ..ssm import NonlinearGaussianSSM
from .likelihood import with_Q


class EMResult(NamedTuple):
    """Result of :func:`em` / :func:`alt2`.

    Attributes:
        Q: final estimate ``(nv, nv)``.
        log_likelihoods: ``(max_iter + 1,)``, ``L_{Q_l}`` for ``l = 0 .. num_iters`` then NaN.
        num_iters: number of updates made.
        converged: whether the stopping rule fired before ``max_iter``.
    """

    Q: Float[Array, "nv nv"]
    log_likelihoods: Float[Array, " L"]
    num_iters: Array
    converged: Array


def q_update(model: NonlinearGaussianSSM, sr, us, covariance_term: bool = True):
    """One M-step: ``Q_{l+1}`` from a smoother result ``sr`` (EM, or Alt. 2 without the
    covariance term).  ``(nv, nv)``, symmetric.

    All ``N - 1`` terms are formed at once with the batched products of
    :mod:`jaxfusion.filters._batched`; ``F_2^+ = (F_2^T F_2)^{-1} F_2^T`` by a Cholesky solve
    (``F_2`` of full column rank).
    """
    xs, Ps, Cs = sr.smoothed_means, sr.smoothed_covs, sr.smoothed_cross_covs
    N = xs.shape[0]
    u_prev = us[:-1] if us is not None else jnp.zeros((N - 1, 0), xs.dtype)
    fx, J = jax.vmap(lambda x, u: value_and_jacobian(model.f, x, u))(xs[:-1], u_prev)
    r = xs[1:] - fx
    M = r[:, :, None] * r[:, None, :]
    if covariance_term:
        J = J.astype(xs.dtype)
        JCt = bl.mm(J, bl.mT(Cs))
        M = M + bl.mm(bl.mm(J, Ps[:-1]), bl.mT(J)) - JCt - bl.mT(JCt) + Ps[1:]
    if model.G is not None:
        G = jax.vmap(model.noise_map)(xs[:-1])  # (N-1, nx, nv)
        Gp = bl.cho_solve(bl.mm(bl.mT(G), G), bl.mT(G))  # F_2^+, (N-1, nv, nx)
        M = bl.mm(bl.mm(Gp, M), bl.mT(Gp))
    Q = jnp.sum(M, axis=0) / (N - 1)
    return 0.5 * (Q + Q.T)


def _check(model, ys, max_iter, m, gamma):
    check_spd("Q0 (model.Q)", model.Q)
    N = jnp.shape(ys)[0]
    if N < 3:
        raise ValueError(f"ys must have at least 3 samples for EM, got {N}")
    check_count("max_iter", max_iter)
    check_count("m", m)
    check_positive("gamma", gamma, strict=False)


def _run(model, ys, us, max_iter, m, gamma, covariance_term, diagonal):
    max_iter = int(max_iter)
    dtype = model.Q.dtype
    lls0 = jnp.full((max_iter + 1,), jnp.nan, dtype=dtype)

    def body(carry):
        Q, l, lls, _ = carry
        sr = eks(with_Q(model, Q), ys, us)
        lls = lls.at[l].set(sr.log_likelihood)
        Q_new = q_update(model, sr, us, covariance_term)
        if diagonal:
            Q_new = jnp.diag(jnp.diag(Q_new))
        lagged = lls[jnp.maximum(l - m, 0)]
        done = (l >= m) & (jnp.abs(sr.log_likelihood - lagged) <= gamma)
        # When the rule fires, Q_l is kept (its likelihood is the one that was checked).
        Q = jnp.where(done, Q, Q_new)
        return Q, l + jnp.where(done, 0, 1), lls, done

    def cond(carry):
        _, l, _, done = carry
        return (~done) & (l < max_iter)

    Q, l, lls, done = jax.lax.while_loop(cond, body, (model.Q, jnp.asarray(0), lls0, False))
    # Likelihood of the final Q when the loop ran out of iterations: one forward filter (the
    # smoother's likelihood is its forward pass's), skipped when the rule fired.
    final_ll = jax.lax.cond(
        done, lambda: lls[l], lambda: ekf(with_Q(model, Q), ys, us).log_likelihood
    )
    lls = lls.at[l].set(final_ll)
    return EMResult(Q=Q, log_likelihoods=lls, num_iters=l, converged=done)


_run_jit = eqx.filter_jit(_run)


def _traced(model, m, gamma):
    """``m`` and ``gamma`` as arrays, so that new values reuse the compiled loop (Python
    scalars would be static arguments of ``eqx.filter_jit``: one compilation per value)."""
    return jnp.asarray(int(m), jnp.int32), jnp.asarray(float(gamma), model.Q.dtype)


class _FromStart(eqx.Module):
    """One EM run as a function of its starting value, for :func:`~jaxfusion.monte_carlo`:
    the model, record and stopping rule are arrays (arguments of the compiled loop, so new
    values reuse it), the loop's sizes and flags static."""

    model: NonlinearGaussianSSM
    ys: Array
    us: Array | None
    m: Array
    gamma: Array
    max_iter: int = eqx.field(static=True)
    covariance_term: bool = eqx.field(static=True)
    diagonal: bool = eqx.field(static=True)

    def __call__(self, Q0):
        return _run(with_Q(self.model, Q0), self.ys, self.us, self.max_iter, self.m,
                    self.gamma, self.covariance_term, self.diagonal)  # fmt: skip


def em(
    model: NonlinearGaussianSSM,
    ys,
    us=None,
    *,
    max_iter: int = 50,
    m: int = 1,
    gamma: float = 1e-3,
    diagonal: bool = False,
) -> EMResult:
    """EM estimate of ``Q`` starting from ``model.Q`` (see the module docstring).

    Args:
        model: the model (``f`` is ``F_1``, ``G`` is ``F_2``); ``model.Q`` is ``Q_0`` and must be
            positive definite.
        ys, us: the record (``N >= 3``).
        max_iter: largest number of updates.
        m, gamma: stop when ``|L_{Q_l} - L_{Q_{l-m}}| <= gamma``.
        diagonal: keep only the diagonal of each update (EM for a diagonal ``Q``).

    Returns:
        :class:`EMResult`; ``log_likelihoods`` never decreases from one iteration to the next
        for a linear Gaussian model (EM's monotonicity).
    """
    _check(model, ys, max_iter, m, gamma)
    m, gamma = _traced(model, m, gamma)
    return _run_jit(model, ys, us, int(max_iter), m, gamma, True, bool(diagonal))


def alt2(
    model: NonlinearGaussianSSM,
    ys,
    us=None,
    *,
    max_iter: int = 50,
    m: int = 1,
    gamma: float = 1e-3,
    diagonal: bool = False,
) -> EMResult:
    """Alt. 2: ``Q`` computed directly from the model and the smoothed states (the residuals
    ``xs_i - F_1(xs_{i-1})`` mapped through ``F_2^+``), iterated with the smoother like EM."""
    _check(model, ys, max_iter, m, gamma)
    m, gamma = _traced(model, m, gamma)
    return _run_jit(model, ys, us, int(max_iter), m, gamma, False, bool(diagonal))


def em_batch(model, Q0s: Float[Array, "B nv nv"], ys, us=None, **kw) -> EMResult:
    """EM (``method="em"``, default) or Alt. 2 (``method="alt2"``) from each of ``B`` starting
    values, the runs spread over ``devices`` (default all) by :func:`~jaxfusion.monte_carlo`;
    the other keywords as :func:`em`.  Each field of the result gets a leading axis ``B``."""
    method = kw.pop("method", "em")
    devices = kw.pop("devices", None)
    cov = method == "em"
    _check(model, ys, kw.get("max_iter", 50), kw.get("m", 1), kw.get("gamma", 1e-3))
    for i, Q0 in enumerate(jnp.asarray(Q0s)):
        check_spd(f"Q0s[{i}]", Q0)
    m, gamma = _traced(model, kw.get("m", 1), kw.get("gamma", 1e-3))
    diag = bool(kw.get("diagonal", False))
    Q0s = jnp.asarray(Q0s, dtype=model.Q.dtype)
    us = None if us is None else jnp.asarray(us)
    run = _FromStart(model, jnp.asarray(ys), us, m, gamma, int(kw.get("max_iter", 50)), cov, diag)
    return monte_carlo(run, Q0s, devices=devices)
