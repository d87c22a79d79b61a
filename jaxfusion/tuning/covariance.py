"""R from data: the measurement-noise covariance from a still-robot record."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._checks import as_array
from .._types import Array, Float


def estimate_R(ys: Float[Array, "N ny"], detrend: str = "mean") -> Float[Array, "ny ny"]:
    r"""Sample covariance of the measurements of a still robot.

    .. math:: \hat R = \frac{1}{N - p} \sum_k (y_k - \hat\mu_k)(y_k - \hat\mu_k)^T

    where ``mu_k`` is the sample mean (``detrend="mean"``, ``p = 1``: robust to any constant
    offset such as a sensor bias or the gravity reading) or a least-squares straight line
    per channel (``detrend="linear"``, ``p = 2``: also robust to a slow drift).  NaN rows
    (missing samples) are dropped.

    Args:
        ys: ``(N, ny)`` measurements, ``N >= 3``.
        detrend: ``"mean"`` or ``"linear"``.

    Returns:
        ``(ny, ny)`` symmetric positive semidefinite.
    """
    ys = as_array("ys", ys, ndim=2)
    if detrend not in ("mean", "linear"):
        raise ValueError(f"detrend must be 'mean' or 'linear', got {detrend!r}")
    y = np.asarray(ys, dtype=np.float64)
    y = y[np.all(np.isfinite(y), axis=1)]
    p = 1 if detrend == "mean" else 2
    if y.shape[0] < p + 2:
        raise ValueError(f"ys must have at least {p + 2} finite rows, got {y.shape[0]}")
    t = np.arange(y.shape[0], dtype=np.float64)
    X = np.ones((y.shape[0], 1)) if p == 1 else np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ coef
    R = r.T @ r / (y.shape[0] - p)
    return jnp.asarray(0.5 * (R + R.T), dtype=ys.dtype)
