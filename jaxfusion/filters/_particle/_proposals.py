r"""The proposals, as objects (static configuration, hashable): :class:`Bootstrap` and
:class:`EKFProposal` (the maths in :mod:`jaxfusion.filters._particle`).

Each has ``propose(model, a, B, key, y, u, R, log_w, shared_a) -> (x (n, nx), log_alpha (n,))``:
sample ``x^i = a^i + B^i w^i`` and return the weight increments.  The strings ``"bootstrap"``
and ``"ekf"`` (with ``linearise_at=``) of the public functions map to them (:func:`as_proposal`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from ..._linalg import backward_rows, cholesky_entries, forward_rows, small_matmul
from ..._types import Array, Float
from .._core import measurement_update, value_and_jacobian
from ._measurement import UNROLL_MAX, Whitener, log_lik_batch, residuals, whitener
from ._noise import affine, box_muller
from ._reductions import row_norms2, weighted_sum

__all__ = ["LINEARISE_AT", "PROPOSALS", "Bootstrap", "EKFProposal", "as_proposal"]

LINEARISE_AT = ("particles", "mean")
"""Where :class:`EKFProposal` may linearise ``h``."""


class Bootstrap(eqx.Module):
    r"""The bootstrap proposal: the transition itself, :math:`q(w) = \mathcal N(0, I)`, weight
    increment :math:`\log p(y_k \mid x_k^i)`."""

    def propose(self, model, a, B, key, y, u, R, log_w=None, shared_a=False):
        """``(x (n, nx), log alpha (n,))`` for ``x^i = a^i + B^i z^i``, ``z^i ~ N(0, I)``."""
        n = a.shape[0]
        z = box_muller(key, B.shape[-1], n, a.dtype).T
        x = affine(a, B, z)
        return x, log_lik_batch(jax.vmap(model.h, in_axes=(0, None))(x, u), y, R)


class EKFProposal(eqx.Module):
    """The EKF approximation of the optimal proposal ``p(x_k | x_{k-1}^i, y_k)``: one EKF
    measurement update of the noise prior ``N(0, I)`` per particle.

    Attributes:
        linearise_at: where ``h`` is linearised: ``"particles"`` (default; at every particle's
            predicted mean, the textbook EKF proposal) or ``"mean"`` (once, at the cloud's
            weighted mean; about the bootstrap's cost).
    """

    linearise_at: str = eqx.field(default="particles", static=True)

    def __check_init__(self):
        if not isinstance(self.linearise_at, str) or self.linearise_at not in LINEARISE_AT:
            raise ValueError(
                f"linearise_at must be one of {LINEARISE_AT}, got {self.linearise_at!r}"
            )

    def propose(self, model, a, B, key, y, u, R, log_w=None, shared_a=False):
        """``(x (n, nx), log alpha (n,))``.

        ``log_w``: normalised log-weights of the particles behind ``a`` (for ``"mean"``;
        uniform if ``None``); ``shared_a``: all ``a^i`` equal (the prior at ``k = 0``), so one
        linearisation there is the per-particle one, exactly.
        """
        n = a.shape[0]
        per_particle = self.linearise_at == "particles" and not shared_a
        if per_particle and min(B.shape[-1], y.shape[0]) > UNROLL_MAX:
            return _propose_dense(model, a, B, key, y, u, R)
        if log_w is None:
            log_w = jnp.full((n,), -math.log(n), a.dtype)
        return _propose_ekf(model, a, B, key, y, u, R, log_w, shared_a, self.linearise_at)


PROPOSALS = {"ekf": EKFProposal, "bootstrap": Bootstrap}
"""The proposals by name (the strings the ``proposal=`` argument accepts)."""


def as_proposal(proposal, linearise_at: str | None = None) -> Bootstrap | EKFProposal:
    """The proposal object for the public arguments ``proposal=`` and ``linearise_at=``.

    ``proposal``: a :class:`Bootstrap` or :class:`EKFProposal`, or one of the names of
    :data:`PROPOSALS`; ``linearise_at`` (``None``: ``"particles"``) configures ``"ekf"``,
    is checked but ignored for ``"bootstrap"`` and must be ``None`` with an object (the object
    holds it).  ``ValueError`` naming the argument otherwise.
    """
    if linearise_at is not None and (
        not isinstance(linearise_at, str) or linearise_at not in LINEARISE_AT
    ):
        raise ValueError(f"linearise_at must be one of {LINEARISE_AT}, got {linearise_at!r}")
    if isinstance(proposal, Bootstrap | EKFProposal):
        if linearise_at is not None:
            raise ValueError(
                "linearise_at configures proposal='ekf' only; with a proposal object pass "
                f"EKFProposal(linearise_at={linearise_at!r}) instead, got {proposal!r}"
            )
        return proposal
    if isinstance(proposal, str) and proposal in PROPOSALS:
        if proposal == "ekf":
            return EKFProposal("particles" if linearise_at is None else linearise_at)
        return Bootstrap()
    raise ValueError(
        "proposal must be Bootstrap(), EKFProposal(linearise_at=...) or one of "
        f"{tuple(PROPOSALS)}, got {proposal!r}"
    )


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
        return hx, small_matmul(H, B, max_size=None)
    zero = jnp.zeros((nw,), a.dtype)

    def h_w(w, u):  # h(a + B w), the product written out: its tangents stay elementwise
        return h(a + sum(B[:, j] * w[j] for j in range(nw)), u)

    return value_and_jacobian(h_w, zero, u)


def _shared_gaussian(Hw: Float[Array, "ny nw"], r: Float[Array, "n ny"], z, wh: Whitener):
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
    if nw <= UNROLL_MAX:  # unrolled on scalar entries: no LAPACK call (one-kernel scan)
        L, inv_d, log_d = cholesky_entries(eye + small_matmul(Ht.T, Ht))
        back = lambda rows: jnp.stack(backward_rows(L, inv_d, rows))  # noqa: E731 - L^{-T} rows
        Lit = back([eye[i] for i in range(nw)])  # L^{-T}
        gain = back(forward_rows(L, inv_d, [HtW[i] for i in range(nw)]))  # Lambda^{-1} H~^T W
        half_log_det = 0.5 * sum(log_d)
    else:
        L = jnp.linalg.cholesky(eye + Ht.T @ Ht)
        Lit = jsl.solve_triangular(L, eye, lower=True).T  # L^{-T}
        gain = Lit @ (Lit.T @ HtW)  # Lambda^{-1} H~^T W, (nw, ny)
        half_log_det = jnp.sum(jnp.log(jnp.diag(L)))
    w = small_matmul(r, gain.T, max_size=None) + small_matmul(z, Lit.T, max_size=None)
    corr = 0.5 * row_norms2(z) - 0.5 * row_norms2(w) - half_log_det
    return w, corr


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
        L, inv_d, log_d = cholesky_entries(lam)
        c = forward_rows(L, inv_d, [sum(Hw[k][i] * r[k] for k in range(ny)) for i in range(nw)])
        w = backward_rows(L, inv_d, [c[i] + z[i] for i in range(nw)])
        # (w - mu)^T Lambda (w - mu) = ||z||^2
        return w, 0.5 * sq(z) - 0.5 * sq(w) - 0.5 * sum(log_d)
    S = [
        [float(k == m) + sum(Hw[k][j] * Hw[m][j] for j in range(nw)) for m in range(ny)]
        for k in range(ny)
    ]
    L, inv_d, log_d = cholesky_entries(S)
    g = [sum(Hw[k][j] * z[j] for j in range(nw)) + e[k] for k in range(ny)]
    p = backward_rows(L, inv_d, forward_rows(L, inv_d, r))  # S^{-1} r
    q = backward_rows(L, inv_d, forward_rows(L, inv_d, g))  # S^{-1} (H_w z + e)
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
    wh = whitener(y, R)
    h_batch = jax.vmap(model.h, in_axes=(0, None))
    if shared_a:
        hx, Hw = _noise_jacobian(model.h, a[0], B, u)  # B is shared at k = 0
    elif linearise_at == "mean":
        # h(a^i) ~ h(abar) + H (a^i - abar): one Jacobian and one value for the cloud
        abar = weighted_sum(jnp.exp(log_w), a)
        h0, H = value_and_jacobian(model.h, abar, u)
        hx = h0 + small_matmul(a - abar, H.T, max_size=None)
        Hw = (
            small_matmul(H, B, max_size=None)
            if B.ndim == 2
            else jnp.sum(H[None, :, :, None] * B[:, None], axis=2)
        )
    else:
        B_axis = None if B.ndim == 2 else 0
        hx, Hw = jax.vmap(_noise_jacobian, in_axes=(None, 0, B_axis, None))(model.h, a, B, u)
    Hw = jnp.where(wh.observed[:, None], Hw, 0)  # missing rows removed, (ny, nw) or (n, ny, nw)
    r = jnp.broadcast_to(residuals(wh, y, hx), (n, ny))
    if Hw.ndim == 2:  # one Jacobian for all particles
        z = box_muller(key, nw, n, dtype).T  # (nw, n): the fast layout on CPU
        w, corr = _shared_gaussian(Hw, r, z, wh)
    else:
        # Batch-last from here: one transpose of the Jacobians and residuals to (ny, nw, n) and
        # (ny, n), then whitening (W H_w^i, W r^i; W lower triangular, shared) and the
        # per-particle algebra on rows of n values (a (n, ny, ny, nw) broadcast product for
        # the whitening would cost more than the whole per-particle algebra).
        HwT = jnp.transpose(Hw, (1, 2, 0))
        rT = r.T
        Wl = [[wh.W[k, m] for m in range(k + 1)] for k in range(ny)]
        Ht = [
            [sum(Wl[k][m] * HwT[m, j] for m in range(k + 1)) for j in range(nw)] for k in range(ny)
        ]
        rt = [sum(Wl[k][m] * rT[m] for m in range(k + 1)) for k in range(ny)]
        ze = box_muller(key, nw + (ny if nw > ny else 0), n, dtype)
        w, corr = _batched_gaussian(
            Ht,
            rt,
            [ze[j] for j in range(nw)],
            [ze[nw + k] for k in range(ny)] if nw > ny else None,
        )
        w = jnp.stack(w, axis=-1)
    x = affine(a, B, w)
    return x, log_lik_batch(h_batch(x, u), y, R, wh) + corr


def _propose_dense(model, a, B, key, y, u, R):
    """Per-particle EKF proposal for large ``ny`` and ``nw`` (more than ``UNROLL_MAX``): one
    :func:`~jaxfusion.filters.measurement_update` of ``N(0, I)`` per particle (``vmap``)."""
    n = a.shape[0]
    nw = B.shape[-1]
    z = box_muller(key, nw, n, a.dtype).T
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
    x = affine(a, B, w)
    return x, log_lik_batch(jax.vmap(model.h, in_axes=(0, None))(x, u), y, R) + corr
