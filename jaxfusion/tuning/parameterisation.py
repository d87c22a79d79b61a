r"""Covariance parameterisations that stay valid under any optimiser step (STYLE §4).

* ``"diag"``: ``Q = diag(exp(theta))`` — ``theta`` the log-variances, ``(n,)``.
* ``"full"``: ``Q = L L^T`` with ``L`` lower triangular, ``L_ii = exp(theta_ii)`` and free
  off-diagonal entries — ``theta`` the ``n(n+1)/2`` entries of the lower triangle, row by row.

Both map every real ``theta`` to a symmetric positive definite matrix, so gradient steps can
never leave the cone.  A boolean ``trainable`` mask over ``theta`` freezes entries (e.g. train
only the motor-side block): frozen entries receive no gradient.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, check_spd
from .._types import Array, Float

KINDS = ("diag", "full")


class CovarianceParam(eqx.Module):
    """An unconstrained parameter vector ``theta`` and the SPD matrix it encodes.

    Attributes:
        theta: ``(n,)`` for ``"diag"``, ``(n(n+1)/2,)`` for ``"full"``.
        trainable: boolean mask like ``theta`` (all True by default).
        n: matrix size (static).
        kind: ``"diag"`` or ``"full"`` (static).
    """

    theta: Float[Array, " p"]
    trainable: Array
    n: int = eqx.field(static=True)
    kind: str = eqx.field(static=True)

    def effective_theta(self) -> Array:
        """``theta`` with gradients stopped on the frozen entries."""
        return jnp.where(self.trainable, self.theta, jax.lax.stop_gradient(self.theta))

    def matrix(self) -> Float[Array, "n n"]:
        """The symmetric positive definite matrix ``(n, n)``."""
        th = self.effective_theta()
        if self.kind == "diag":
            return jnp.diag(jnp.exp(th))
        rows, cols = np.tril_indices(self.n)
        L = jnp.zeros((self.n, self.n), dtype=th.dtype).at[rows, cols].set(th)
        d = jnp.arange(self.n)
        L = L.at[d, d].set(jnp.exp(L[d, d]))
        return L @ L.T


def from_matrix(Q, kind: str = "diag", trainable=None) -> CovarianceParam:
    """Parameterise the SPD matrix ``Q`` ``(n, n)``.

    ``"diag"`` keeps only the diagonal of ``Q``.  ``trainable``: mask over ``theta`` (for
    ``"diag"`` a mask over the diagonal entries), default all True.

    Raises:
        ValueError: unknown ``kind``; ``Q`` not symmetric positive definite; mask of wrong shape.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    Q = as_array("Q", Q, ndim=2)
    check_spd("Q", Q)
    n = Q.shape[0]
    if kind == "diag":
        theta = jnp.log(jnp.diag(Q))
    else:
        L = jnp.linalg.cholesky(Q)
        d = jnp.arange(n)
        L = L.at[d, d].set(jnp.log(L[d, d]))
        rows, cols = np.tril_indices(n)
        theta = L[rows, cols]
    if trainable is None:
        mask = jnp.ones(theta.shape, dtype=bool)
    else:
        mask = jnp.asarray(trainable, dtype=bool)
        if mask.shape != theta.shape:
            raise ValueError(f"trainable must have shape {tuple(theta.shape)}, got {mask.shape}")
    return CovarianceParam(theta=theta, trainable=mask, n=n, kind=kind)


def block_mask(n: int, indices, kind: str = "diag") -> np.ndarray:
    """``trainable`` mask that trains only the rows/columns ``indices`` of an ``n × n`` matrix
    (for ``"full"``: the entries of ``L`` whose row *and* column are in ``indices``)."""
    idx = set(int(i) for i in indices)
    if kind == "diag":
        return np.array([i in idx for i in range(n)])
    rows, cols = np.tril_indices(n)
    return np.array([(r in idx) and (c in idx) for r, c in zip(rows, cols, strict=True)])
