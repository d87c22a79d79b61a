r"""Accelerometer position from a constant-speed rotation of axis 1 (DESIGN.md §6).

**Set-up.**  Base frame z up, axis 1 is the base z-axis through the base origin (standard DH,
see :mod:`jaxfusion.robot.sixaxis`).  The flange pose :math:`(R_f(q), p_f(q))` is known from
the forward kinematics; the unknown is the sensor position :math:`l` in flange coordinates,
so the sensor point is :math:`p_s = p_f(q) + R_f(q)\,l`.  The sensor orientation is known
from the static calibration (:func:`~jaxfusion.calibration.fit_orientation`): a raw reading
:math:`y` (sensor axes) becomes :math:`m = \kappa R y + \rho_0` in flange axes.

**Kinematics.**  Axis 1 turns at constant speed :math:`\omega` while axes 2–6 are held, so the
whole arm rotates rigidly about :math:`e_z`: :math:`p_s(t) = R_z(\omega t)\,p_s(0)` and

.. math::

    \ddot p_s = -\omega^2 P\,p_s, \qquad P = {\rm diag}(1, 1, 0)

(centripetal, pointing at the axis, in the horizontal plane; no tangential term because
:math:`\dot\omega = 0`).  The calibrated reading is the proper acceleration in flange axes,
:math:`m = R_f^T(\ddot p_s + g e_z) + \varepsilon`.

**Linear equations.**  Rotate the reading into base axes, :math:`w = R_f m`, and keep the two
horizontal components with :math:`E = \begin{pmatrix}1&0&0\\0&1&0\end{pmatrix}`.  Since
:math:`E e_z = 0` the static gravity part drops out exactly, and :math:`EP = E`:

.. math::

    E w = -\omega^2 E\,(p_f + R_f l) + E\varepsilon
    \quad\Longrightarrow\quad
    \underbrace{-\omega^2 E R_f(q)}_{A_k\ (2\times 3)}\; l
    = \underbrace{E R_f(q)\, m + \omega^2 E\, p_f(q)}_{b_k\ (2)} - E\varepsilon .

(The vertical component carries only :math:`g` and no information on :math:`l`.)  One
configuration determines the two components of :math:`l` perpendicular to the axis
direction seen from the flange, :math:`R_f^T e_z`; stacking samples from (at least) two, in
the seed three, configurations with different :math:`R_f^T e_z` gives the full-rank system
:math:`A l = b`, ``A`` ``(2n, 3)``.  The seed's equations are this system for mountings where
gravity lies along one sensor axis.

Optionally a *static* reading :math:`y^{st}` of the same configuration (axis 1 at rest) is
subtracted first, :math:`m = \kappa R(y - y^{st})`.  In flange axes the gravity term
:math:`g R_f^Te_z` is the same at rest and while turning, so it cancels together with the
sensor bias and, above all, with the leak :math:`g\,\delta\times R_f^Te_z` that a small
orientation error :math:`\delta` puts into the horizontal components (an error of
:math:`g\delta/\omega^2` in :math:`l`); only the far smaller rotation of the centripetal
term by :math:`\delta` remains.  The static reading brings its own noise, though: in the
calibration study (0.02 m/s^2 noise, 100 static samples per pose) the two effects are of the
same size and the plain fit is slightly better; the subtraction pays off when the orientation
is poorly known or the static reading is averaged longer.

**Solution.**  Least squares by QR, :math:`A = QR_A`, :math:`\hat l = R_A^{-1}Q^Tb`
(triangular solve), residual variance :math:`\hat\sigma^2 = \|b - A\hat l\|^2/(2n - 3)` and

.. math::

    {\rm Cov}(\hat l) = \hat\sigma^2 (A^TA)^{-1} = \hat\sigma^2 R_A^{-1} R_A^{-T},

for independent, equal-variance reading errors, *given* the orientation calibration, the
kinematics and :math:`\omega` (their errors are not propagated).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .._checks import as_array, check_finite, is_concrete
from .._types import Array, ArrayLike, Float
from ..robot.sixaxis import SixAxisDH, fk
from .rotations import matrix_from_rotvec

__all__ = ["PositionFit", "position_system", "fit_position", "axis1_speed"]


class PositionFit(NamedTuple):
    r"""Result of :func:`fit_position`.

    Fields:
        l: ``(3,)`` sensor position in flange coordinates [m].
        cov: ``(3, 3)`` its covariance [m^2].
        std: ``(3,)`` per-coordinate standard deviation [m].
        cov_total: ``(3, 3)`` ``cov`` plus the propagated orientation uncertainty (equal to
            ``cov`` when the orientation carries no covariance) [m^2].
        std_total: ``(3,)`` square roots of its diagonal [m].
        sigma: ``()`` residual standard deviation :math:`\hat\sigma` [m/s^2] (``2n - 3`` dof).
        residual_rms: ``()`` :math:`\|b - A\hat l\|/\sqrt{2n}` [m/s^2].
        residuals: ``(n, 2)`` :math:`b_k - A_k\hat l` [m/s^2] (horizontal base axes).
    """

    l: Array
    cov: Array
    std: Array
    cov_total: Array
    std_total: Array
    sigma: Array
    residual_rms: Array
    residuals: Array


def _unpack_orientation(orientation, dtype):
    try:
        R, kappa, rho0 = orientation[0], orientation[1], orientation[2]
    except (TypeError, IndexError) as e:
        raise ValueError("orientation must be an OrientationFit or a tuple (R, kappa, rho0)") from e
    R = as_array("orientation R", R, shape=(3, 3)).astype(dtype)
    kappa = as_array("orientation kappa", kappa, shape=()).astype(dtype)
    rho0 = as_array("orientation rho0", rho0, shape=(3,)).astype(dtype)
    return R, kappa, rho0


def _check_inputs(q, acc, omega, static_acc):
    q = as_array("q", q, shape=(None, 6))
    n = q.shape[0]
    acc = as_array("acc", acc, shape=(n, 3))
    omega = as_array("omega", omega)
    if omega.ndim == 0:
        omega = jnp.broadcast_to(omega, (n,))
    omega = as_array("omega", omega, shape=(n,))
    if static_acc is not None:
        static_acc = as_array("static_acc", static_acc, shape=(n, 3))
    for name, x in (("q", q), ("acc", acc), ("omega", omega), ("static_acc", static_acc)):
        check_finite(name, x)
    if is_concrete(omega) and np.any(np.asarray(omega) == 0):
        raise ValueError(
            "omega must be nonzero: with axis 1 at rest there is no centripetal acceleration, "
            "so the readings say nothing about the sensor position"
        )
    dtype = jnp.result_type(q.dtype, acc.dtype, omega.dtype, float)
    return q.astype(dtype), acc.astype(dtype), omega.astype(dtype), static_acc, n, dtype


def _rows(robot, q, m, omega):
    Rf, pf = fk(robot, q)
    w2 = omega * omega
    A = -w2 * Rf[:2, :]
    b = (Rf @ m)[:2] + w2 * pf[:2]
    return A, b


def _calibrated(acc, static_acc, R, kappa, rho0):
    """Readings in flange axes, ``m = kappa R y + rho0`` (or ``kappa R (y - y_static)``)."""
    if static_acc is None:
        return kappa * acc @ R.T + rho0
    return kappa * (acc - static_acc) @ R.T


def _system(robot, q, m, omega):
    A, b = jax.vmap(lambda qk, mk, wk: _rows(robot, qk, mk, wk))(q, m, omega)
    n = q.shape[0]
    return A.reshape(2 * n, 3), b.reshape(2 * n)


_system_jit = jax.jit(_system)


def position_system(
    robot: SixAxisDH,
    q: Float[ArrayLike, "n 6"],
    acc: Float[ArrayLike, "n 3"],
    omega: Float[ArrayLike, " n"] | float,
    orientation,
    *,
    static_acc: Float[ArrayLike, "n 3"] | None = None,
) -> tuple[Float[Array, "2n 3"], Float[Array, " 2n"]]:
    r"""The stacked system :math:`A l = b` of the module docstring, ``A`` ``(2n, 3)``,
    ``b`` ``(2n,)`` (rows ``2k, 2k+1`` = sample ``k``, base x and y).

    Args:
        robot: the DH table (gives :math:`R_f(q_k), p_f(q_k)`).
        q: ``(n, 6)`` joint angles at each sample [rad] (axis 1 turning, axes 2–6 held).
        acc: ``(n, 3)`` raw accelerometer readings in sensor axes [m/s^2].
        omega: axis-1 speed [rad/s], a scalar or ``(n,)`` per sample; must be nonzero.
        orientation: :class:`~jaxfusion.calibration.OrientationFit` or ``(R, kappa, rho0)``.
        static_acc: optional ``(n, 3)`` raw static reading of each sample's configuration.
    """
    q, acc, omega, static_acc, n, dtype = _check_inputs(q, acc, omega, static_acc)
    R, kappa, rho0 = _unpack_orientation(orientation, dtype)
    if static_acc is not None:
        static_acc = static_acc.astype(dtype)
    return _system_jit(robot, q, _calibrated(acc, static_acc, R, kappa, rho0), omega)


def _lstsq(A, b):
    Q, RA = jnp.linalg.qr(A)
    return jsl.solve_triangular(RA, Q.T @ b), RA


def fit_position(
    robot: SixAxisDH,
    q: Float[ArrayLike, "n 6"],
    acc: Float[ArrayLike, "n 3"],
    omega: Float[ArrayLike, " n"] | float,
    orientation,
    *,
    static_acc: Float[ArrayLike, "n 3"] | None = None,
) -> PositionFit:
    r"""Sensor position :math:`\hat l` in the flange frame from constant-speed axis-1 rotations.

    Builds :math:`A l = b` (:func:`position_system`, equations in the module docstring) from
    all samples of all configurations and solves it by QR least squares, with
    :math:`{\rm Cov}(\hat l) = \hat\sigma^2 R_A^{-1}R_A^{-T}` (``cov``, given the
    orientation).  When ``orientation`` carries a covariance (an :class:`OrientationFit`),
    ``cov_total`` adds its first-order effect, :math:`J_o \Sigma_o J_o^T` with
    :math:`J_o = \partial\hat l/\partial(\delta, \kappa, \rho_0)` (forward-mode
    autodiff through the solve): a small orientation error :math:`\delta` leaks
    :math:`g\,\delta` into the horizontal components, i.e. :math:`g\delta/\omega^2` of
    position error, which usually dominates ``cov`` unless ``static_acc`` is given.

    Args:
        robot: the DH table.
        q: ``(n, 6)`` joint angles per sample [rad].
        acc: ``(n, 3)`` raw readings in sensor axes [m/s^2].
        omega: axis-1 speed [rad/s], scalar or ``(n,)`` (e.g. from :func:`axis1_speed`).
        orientation: the static calibration, :class:`OrientationFit` or ``(R, kappa, rho0)``.
        static_acc: optional ``(n, 3)`` static reading of each sample's configuration,
            subtracted to cancel gravity and constant errors (module docstring).

    Raises:
        ValueError: wrong shapes (naming the argument), a zero ``omega``, fewer than 2
            samples, or configurations that leave a component of :math:`l` undetermined.

    jit/vmap-able (value checks are skipped under tracing).
    """
    q, acc, omega, static_acc, n, dtype = _check_inputs(q, acc, omega, static_acc)
    R, kappa, rho0 = _unpack_orientation(orientation, dtype)
    if static_acc is not None:
        static_acc = static_acc.astype(dtype)
    if n < 2:
        raise ValueError(f"q: need at least 2 samples to fit the 3 position coordinates, got {n}")
    cov_o = getattr(orientation, "cov", None)
    if cov_o is not None:
        cov_o = as_array("orientation cov", cov_o, shape=(7, 7)).astype(dtype)
    fit, sv = _fit(robot, q, acc, omega, R, kappa, rho0, static_acc, cov_o)
    if is_concrete(sv) and not float(sv[-1]) > 1e-8 * float(sv[0]):
        raise ValueError(
            "q: the configurations do not determine the sensor position; the axis-1 "
            "direction seen from the flange must differ between configurations (one "
            "configuration leaves the position along that direction unknown)"
        )
    return fit


@jax.jit
def _fit(robot, q, acc, omega, R, kappa, rho0, static_acc, cov_o):
    n, dtype = q.shape[0], q.dtype
    A, b = _system(robot, q, _calibrated(acc, static_acc, R, kappa, rho0), omega)
    l, RA = _lstsq(A, b)
    # Rank indicator from the QR factor itself (|R_ii|, largest first) rather than a separate
    # SVD of A: two independent batched LAPACK calls under vmap were seen to deadlock on a
    # 2-core CPU with jaxlib 0.10.2.
    sv = jnp.sort(jnp.abs(jnp.diag(RA)))[::-1]
    r = b - A @ l
    sigma2 = (r @ r) / (2 * n - 3)
    RAinv = jsl.solve_triangular(RA, jnp.eye(3, dtype=dtype))
    cov = sigma2 * (RAinv @ RAinv.T)

    cov_total = cov
    if cov_o is not None:

        def l_of(p):
            Rp = matrix_from_rotvec(p[:3]) @ R
            m = _calibrated(acc, static_acc, Rp, p[3], p[4:])
            return _lstsq(A, _system(robot, q, m, omega)[1])[0]

        p0 = jnp.concatenate([jnp.zeros(3, dtype=dtype), kappa[None], rho0])
        Jo = jax.jacfwd(l_of)(p0)
        cov_total = cov + Jo @ cov_o @ Jo.T
    fit = PositionFit(
        l=l,
        cov=cov,
        std=jnp.sqrt(jnp.diag(cov)),
        cov_total=cov_total,
        std_total=jnp.sqrt(jnp.diag(cov_total)),
        sigma=jnp.sqrt(sigma2),
        residual_rms=jnp.sqrt((r @ r) / (2 * n)),
        residuals=r.reshape(n, 2),
    )
    return fit, sv


def axis1_speed(t: Float[ArrayLike, " n"], q1: Float[ArrayLike, " n"]) -> Array:
    r"""Constant axis-1 speed [rad/s] as the least-squares slope of :math:`q_1(t)`:
    :math:`\hat\omega = \sum (t_k - \bar t)(q_{1,k} - \bar q_1) / \sum (t_k - \bar t)^2`.

    Args: ``t`` ``(n,)`` sample times [s] and ``q1`` ``(n,)`` axis-1 angles [rad] of *one*
    configuration.  Raises ``ValueError`` unless there are two distinct times."""
    t = as_array("t", t, ndim=1)
    q1 = as_array("q1", q1, shape=(t.shape[0],))
    tc = t - t.mean()
    if is_concrete(tc) and not np.any(np.asarray(tc) != 0):
        raise ValueError("t: need at least two distinct sample times to estimate the speed")
    # q1 - q1[0] (not the mean) keeps a constant q1 at an exact zero speed
    return (tc @ (q1 - q1[0])) / (tc @ tc)
