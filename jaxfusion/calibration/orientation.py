r"""Accelerometer orientation and scale from static gravity readings (DESIGN.md §6).

The sensor is held still in ``n`` poses.  In pose ``k`` it reads :math:`\rho_{a,k}` (sensor
axes) while the gravity reaction expressed in the reference frame (e.g. the flange),
:math:`\rho_{s,k}`, is known from the robot's kinematics — for the seed's six poses
:math:`\pm g` along each reference axis.  The seed's model is the similarity

.. math::

    \rho_s = \kappa\,R\,\rho_a + \rho_0, \qquad R = R_{a/s} \in SO(3),

(``R`` maps sensor-axis components to reference-axis components, ``kappa > 0`` undoes the
sensor scale, ``rho_0`` its offset), fitted by least squares

.. math::

    \min_{R\in SO(3),\,\kappa > 0,\,\rho_0}\ \sum_{k=1}^n \|e_k\|^2, \qquad
    e_k = \rho_{s,k} - \kappa R \rho_{a,k} - \rho_0 .

**Closed form** (Umeyama 1991, the scaled Kabsch problem).  For fixed :math:`R, \kappa` the
optimal offset is :math:`\rho_0 = \bar\rho_s - \kappa R \bar\rho_a` (bars: means), which leaves
the centred problem :math:`\min \sum\|s_k - \kappa R a_k\|^2` with
:math:`a_k = \rho_{a,k} - \bar\rho_a`, :math:`s_k = \rho_{s,k} - \bar\rho_s`.  Expanding,
:math:`R` must maximise :math:`{\rm tr}(H^T R)` with :math:`H = \sum_k s_k a_k^T = U\Sigma V^T`
(SVD); over :math:`SO(3)` the maximiser is

.. math::

    R = U D V^T, \quad D = {\rm diag}(1, 1, \det(U V^T)), \qquad
    \kappa = \frac{{\rm tr}(\Sigma D)}{\sum_k \|a_k\|^2}, \qquad
    \rho_0 = \bar\rho_s - \kappa R \bar\rho_a .

The factor :math:`D` is the determinant correction: when the data are closer to a reflection
than to any rotation, plain Kabsch would return :math:`\det R = -1`; with :math:`D` the result
is always a proper rotation (the best one) and :math:`\kappa \ge 0`.  (A scale is positive by
definition: with :math:`\kappa < 0` allowed, :math:`-R` would absorb a reflection, e.g. a
sensor wired with one axis reversed; such a sensor shows up here as a large residual.)
This is the exact global minimiser; optional Gauss–Newton steps on :math:`SO(3)` (below)
only polish rounding.

**Uncertainty.**  Parameterise :math:`R = \exp([\delta]_\times)\hat R` (a rotation vector
:math:`\delta` in *reference-frame* axes) and stack :math:`p = (\delta, \kappa, \rho_0)`
(7 numbers).  With :math:`J = \partial e/\partial p` ``(3n, 7)`` at the estimate (forward-mode
autodiff) and the residual variance :math:`\hat\sigma^2 = \sum\|e_k\|^2/(3n - 7)`,

.. math::

    {\rm Cov}(\hat p) \approx \hat\sigma^2 (J^TJ)^{-1} = \hat\sigma^2 R_J^{-1}R_J^{-T},
    \qquad J = Q_J R_J \ \text{(QR, no normal equations)},

valid for independent, equal-variance reading errors that are small compared with ``g``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._checks import as_array, check_finite, is_concrete
from .._types import Array, ArrayLike, Float
from .rotations import matrix_from_rotvec

__all__ = ["OrientationFit", "fit_orientation", "orientation_residuals"]


class OrientationFit(NamedTuple):
    r"""Result of :func:`fit_orientation` (the first three fields unpack as ``R, kappa, rho0``).

    Fields:
        R: ``(3, 3)`` proper rotation :math:`R_{a/s}`, sensor axes → reference axes.
        kappa: ``()`` scale.
        rho0: ``(3,)`` offset [m/s^2], reference axes.
        cov: ``(7, 7)`` covariance of :math:`(\delta, \kappa, \rho_0)`, :math:`\delta` the
            rotation-vector error in reference axes [rad] (:math:`R_{true} \approx
            \exp([\delta]_\times)\hat R`).
        rotvec_std: ``(3,)`` standard deviation of :math:`\delta` [rad].
        kappa_std: ``()`` standard deviation of ``kappa``.
        rho0_std: ``(3,)`` standard deviation of ``rho0`` [m/s^2].
        sigma: ``()`` residual standard deviation :math:`\hat\sigma` [m/s^2] (``3n - 7`` dof).
        residual_rms: ``()`` :math:`\sqrt{\sum\|e_k\|^2/(3n)}` [m/s^2].
        residuals: ``(n, 3)`` :math:`e_k` [m/s^2].
    """

    R: Array
    kappa: Array
    rho0: Array
    cov: Array
    rotvec_std: Array
    kappa_std: Array
    rho0_std: Array
    sigma: Array
    residual_rms: Array
    residuals: Array


def orientation_residuals(rho_a, rho_s, R, kappa, rho0) -> Float[Array, "n 3"]:
    r"""Residuals :math:`e_k = \rho_{s,k} - \kappa R\rho_{a,k} - \rho_0` ``(n, 3)``.

    Args: ``rho_a``, ``rho_s`` ``(n, 3)``; ``R`` ``(3, 3)``; ``kappa`` scalar; ``rho0`` ``(3,)``.
    """
    return rho_s - kappa * rho_a @ R.T - rho0


def _closed_form(rho_a, rho_s):
    abar, sbar = rho_a.mean(0), rho_s.mean(0)
    A, S = rho_a - abar, rho_s - sbar
    H = S.T @ A
    U, sv, Vt = jnp.linalg.svd(H)
    sign = jnp.sign(jnp.linalg.det(U @ Vt))
    sign = jnp.where(sign == 0, 1.0, sign)
    D = jnp.stack([jnp.ones_like(sign), jnp.ones_like(sign), sign])
    R = (U * D) @ Vt
    kappa = (sv * D).sum() / jnp.sum(A * A)
    rho0 = sbar - kappa * R @ abar
    return R, kappa, rho0


def _jacobian(rho_a, rho_s, R, kappa, rho0):
    def res(p):
        return orientation_residuals(rho_a, rho_s, matrix_from_rotvec(p[:3]) @ R, p[3], p[4:])

    p0 = jnp.concatenate([jnp.zeros(3, dtype=R.dtype), kappa[None], rho0])
    r = res(p0).reshape(-1)
    J = jax.jacfwd(lambda p: res(p).reshape(-1))(p0)
    return r, J


def _gauss_newton(rho_a, rho_s, R, kappa, rho0, steps: int):
    """``steps`` Gauss–Newton iterations on (rotation vector, kappa, rho0) from a start."""
    for _ in range(steps):
        r, J = _jacobian(rho_a, rho_s, R, kappa, rho0)
        Q, RJ = jnp.linalg.qr(J)
        dp = -jsl.solve_triangular(RJ, Q.T @ r)
        R = matrix_from_rotvec(dp[:3]) @ R
        kappa, rho0 = kappa + dp[3], rho0 + dp[4:]
    return R, kappa, rho0


def _check_spread(name: str, x) -> None:
    """Raise unless the rows of ``x`` (concrete) are not all on one line (centred rank >= 2)."""
    if not is_concrete(x):
        return
    X = np.asarray(x, dtype=np.float64)
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    if sv[0] == 0 or sv[1] <= 1e-6 * sv[0]:
        raise ValueError(
            f"{name}: the gravity directions are collinear (all poses on one line), so the "
            "rotation about that line is undetermined; use at least three poses with two "
            "independent directions, e.g. +-g along each reference axis"
        )


def fit_orientation(
    rho_a: Float[ArrayLike, "n 3"],
    rho_s: Float[ArrayLike, "n 3"],
    *,
    refine_steps: int = 0,
) -> OrientationFit:
    r"""Fit :math:`\rho_s = \kappa R \rho_a + \rho_0` with :math:`R\in SO(3)` (module docstring).

    Args:
        rho_a: ``(n, 3)`` static accelerometer readings in sensor axes [m/s^2].
        rho_s: ``(n, 3)`` the known gravity reaction (what an ideal, aligned sensor would read,
            "up" times ``g``) in the reference frame for the same poses [m/s^2].  The seed
            uses six poses, :math:`\pm g` along each reference axis; repeats and other poses
            are fine.
        refine_steps: Gauss–Newton iterations on :math:`(\delta,\kappa,\rho_0)` after the
            closed form (0: none; the closed form is already the exact minimiser).

    Returns:
        :class:`OrientationFit` with ``R`` (a proper rotation, always), ``kappa``, ``rho0``,
        their covariance and standard deviations, and the residuals.

    Raises:
        ValueError: on wrong shapes (naming the argument), fewer than 3 poses, non-finite
            values, or collinear gravity directions (checked on concrete inputs).

    jit/vmap-able (value checks are skipped under tracing).
    """
    rho_a = as_array("rho_a", rho_a, shape=(None, 3))
    rho_s = as_array("rho_s", rho_s, shape=(None, 3))
    if rho_a.shape[0] != rho_s.shape[0]:
        raise ValueError(
            f"rho_a and rho_s must have the same number of rows, got {rho_a.shape[0]} "
            f"and {rho_s.shape[0]}"
        )
    n = rho_a.shape[0]
    if n < 3:
        raise ValueError(
            f"rho_a: need at least 3 static poses to fit R, kappa, rho0 (7 unknowns) and a "
            f"residual variance, got {n}"
        )
    check_finite("rho_a", rho_a)
    check_finite("rho_s", rho_s)
    _check_spread("rho_s", rho_s)
    _check_spread("rho_a", rho_a)
    dtype = jnp.result_type(rho_a.dtype, rho_s.dtype, float)
    rho_a, rho_s = rho_a.astype(dtype), rho_s.astype(dtype)

    return _fit(rho_a, rho_s, int(refine_steps))


@partial(jax.jit, static_argnums=2)
def _fit(rho_a, rho_s, refine_steps):
    n, dtype = rho_a.shape[0], rho_a.dtype
    R, kappa, rho0 = _closed_form(rho_a, rho_s)
    R, kappa, rho0 = _gauss_newton(rho_a, rho_s, R, kappa, rho0, refine_steps)

    r, J = _jacobian(rho_a, rho_s, R, kappa, rho0)
    dof = 3 * n - 7
    sigma2 = (r @ r) / dof
    _, RJ = jnp.linalg.qr(J)
    RJinv = jsl.solve_triangular(RJ, jnp.eye(7, dtype=dtype))
    cov = sigma2 * (RJinv @ RJinv.T)
    std = jnp.sqrt(jnp.diag(cov))
    return OrientationFit(
        R=R,
        kappa=kappa,
        rho0=rho0,
        cov=cov,
        rotvec_std=std[:3],
        kappa_std=std[3],
        rho0_std=std[4:],
        sigma=jnp.sqrt(sigma2),
        residual_rms=jnp.sqrt((r @ r) / (3 * n)),
        residuals=r.reshape(n, 3),
    )
