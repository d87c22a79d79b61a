r"""The accelerometer model (DESIGN.md §3).

The sensor sits on link 2 at ``rho_b = Y_acc(q_a)`` (see
:func:`jaxfusion.robot.kinematics.sensor_point`).  It measures the *proper* acceleration of
that point, expressed in sensor axes, plus a bias:

.. math::

    \ddot\rho_b = J_{acc}(q_a)\ddot q_a + \big(\tfrac{d}{dt}J_{acc}(q_a)\big)\dot q_a, \qquad
    y_{acc} = R_{b/s}(q_a)\,(\ddot\rho_b + G_b) + b_{acc}, \quad G_b = (0, g).

Sensor x runs along link 2 (joint 2 → tool), sensor z along the normal (x turned +90° toward
+z), both turned by ``acc_angle``; ``R_{b/s}`` rotates base components into sensor axes, i.e.
it is the transpose of the rotation by ``q_1 + q_2 + acc_angle``.  At rest the reading has
norm ``g`` and points "up" in sensor axes (at ``q_a = 0``, ``acc_angle = 0``: ``(0, g)``).

:func:`accelerometer` evaluates this in closed form in sensor axes (two sines and two cosines
of the arm angles, cheap under ``vmap`` over particles or runs); ``tests/test_robot.py`` checks
it against :func:`~jaxfusion.robot.kinematics.point_acceleration` (nested ``jvp``s of the
sensor point) and against finite differences of the sensor point's path.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._linalg import solve2
from .._types import Array, Float
from .._vectorised import sincos
from .kinematics import _mat2, _matvec2, _rot, arm_trig, sensor_point
from .params import TwoLinkFlexible


def sensor_rotation(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """``R_{b/s}(q_a)``: maps base-frame components to sensor-axis components."""
    return _rot(qa[0] + qa[1] + robot.acc_angle).T


def accelerometer(
    robot: TwoLinkFlexible,
    qa: Float[Array, "2"],
    qda: Float[Array, "2"],
    qdda: Float[Array, "2"],
) -> Float[Array, "2"]:
    """Noise-free accelerometer reading ``y_acc`` ``(2,)`` [m/s^2] in sensor axes (with bias).

    Args:
        robot: parameters (mount ``acc_pos``, ``acc_angle``, ``acc_bias``, gravity ``g``).
        qa, qda, qdda: arm angles, velocities and accelerations, each ``(2,)``.
    """
    # Written in sensor axes, where every term is a fixed vector turned by one angle:
    # ``R_{b/s}`` turns a base direction at angle ``phi`` to ``phi - theta`` with
    # ``theta = q1 + q2 + acc_angle``, so link 1 appears at ``-(q2 + acc_angle)``, link 2 at
    # ``-acc_angle`` and gravity ``(0, g)`` at ``90° - theta``.  With ``e(a) = (cos a, sin a)``,
    # ``n(a) = (-sin a, cos a)`` and ``acc_pos = (p_a, p_b)``:
    #   rhodd = l1 (qdd1 n(q1) - qd1^2 e(q1))
    #         + p_a (qdd12 n(q12) - qd12^2 e(q12)) - p_b (qdd12 e(q12) + qd12^2 n(q12)).
    # Two sines and two cosines of the arm angles (:func:`~jaxfusion.robot.kinematics.arm_trig`)
    # instead of the nested ``jvp``s of :func:`~jaxfusion.robot.kinematics.point_acceleration`
    # (to which it is equal; tested).
    return _SensorTerms(robot, qa, qda, qdda).reading(robot.g) + robot.acc_bias


def arm_acceleration_from_accelerometer(
    robot: TwoLinkFlexible,
    qa: Float[Array, "2"],
    qda: Float[Array, "2"],
    y_acc: Float[Array, "2"],
) -> Float[Array, "2"]:
    r"""Solve the accelerometer model for the arm acceleration (model 3's input ``qdd_a^IN``).

    .. math::
        \ddot q_a = J_{acc}(q_a)^{-1}\big(R_{b/s}(q_a)^T (y_{acc} - b_{acc}) - G_b
                    - (\tfrac{d}{dt} J_{acc}) \dot q_a\big)

    given the (estimated) ``qa, qda``.  ``J_acc`` is 2×2 and invertible away from the
    singular configurations where the sensor point lies on the line through joint 1.
    """
    from .kinematics import point_jacobian_dot_times_qd, sensor_jacobian

    g_b = jnp.stack([jnp.zeros_like(robot.g), robot.g])
    rhs = _matvec2(sensor_rotation(robot, qa).T, y_acc - robot.acc_bias) - g_b
    rhs = rhs - point_jacobian_dot_times_qd(sensor_point, robot, qa, qda)
    return solve2(sensor_jacobian(robot, qa), rhs)  # closed-form 2x2 solve (Cramer)


def accelerometer_and_jacobians(
    robot: TwoLinkFlexible,
    qa: Float[Array, "2"],
    qda: Float[Array, "2"],
    qdda: Float[Array, "2"],
) -> tuple[Float[Array, "2"], tuple[Array, Array, Array]]:
    r"""``y_acc`` (as :func:`accelerometer`) and its 2×2 Jacobians ``d y / d qa``,
    ``d y / d qda`` and ``d y / d qdda`` (``J[i, j] = d y_i / d x_j``), in closed form from the
    same terms: with ``beta = q2 + acc_angle``, ``theta = q1 + beta``, only ``e(beta)`` and
    ``e(theta)`` depend on ``qa`` (``d/dq2`` of both, ``d/dq1`` of the gravity term), the
    centripetal terms are quadratic in ``qd1`` and ``qd12 = qd1 + qd2`` and the reading is
    linear in ``qdd_a``.  Equal to ``jax.jacfwd`` of :func:`accelerometer` (tested), and
    cheaper inside a ``vmap``-ed EKF step than a 6-wide forward-mode pass.
    """
    t = _SensorTerms(robot, qa, qda, qdda)
    g = robot.g
    y = t.reading(g)
    dy_dq = _mat2(
        g * t.ct, t.c1 * t.cb + t.c2 * t.sb + g * t.ct,
        -g * t.st, -t.c1 * t.sb + t.c2 * t.cb - g * t.st,
    )  # fmt: skip
    l1, pa, pb = robot.l[0], robot.acc_pos[0], robot.acc_pos[1]
    dl1, dw12 = 2 * l1 * qda[0], 2 * (qda[0] + qda[1])  # d c2 / d qd1; d (qd12^2) / d qd12
    ex, ez = -dw12 * (pb * t.sa + pa * t.ca), dw12 * (pa * t.sa - pb * t.ca)
    dy_dw = _mat2(ex - dl1 * t.cb, ex, ez + dl1 * t.sb, ez)
    fx, fz = pa * t.sa - pb * t.ca, pa * t.ca + pb * t.sa
    dy_da = _mat2(fx + l1 * t.sb, fx, fz + l1 * t.cb, fz)
    return y + robot.acc_bias, (dy_dq, dy_dw, dy_da)


class _SensorTerms:
    """The terms of :func:`accelerometer` (sensor axes): ``e(beta) = (cb, sb)``, ``e(theta) =
    (ct, st)``, ``e(acc_angle) = (ca, sa)``, link 1's tangential ``c1 = l1 qdd1`` and
    centripetal ``c2 = l1 qd1^2``, link 2's ``t12 = p_a qdd12 - p_b qd12^2`` and ``r12 = p_b
    qdd12 + p_a qd12^2``."""

    def __init__(self, robot, qa, qda, qdda):
        _, _, s2, c2, s12, c12 = arm_trig(qa)
        sa, ca = sincos(robot.acc_angle)
        self.sa, self.ca = sa, ca
        self.sb, self.cb = s2 * ca + c2 * sa, c2 * ca - s2 * sa  # beta = q2 + acc_angle
        self.st, self.ct = s12 * ca + c12 * sa, c12 * ca - s12 * sa  # theta = q1 + beta
        w1, w12 = qda[0], qda[0] + qda[1]
        a1, a12 = qdda[0], qdda[0] + qdda[1]
        l1, pa, pb = robot.l[0], robot.acc_pos[0], robot.acc_pos[1]
        self.c1, self.c2 = l1 * a1, l1 * w1 * w1  # link 1: tangential and centripetal
        self.t12 = pa * a12 - pb * w12 * w12  # link 2, in link axes
        self.r12 = pb * a12 + pa * w12 * w12

    def reading(self, g):
        """``y_acc`` without the bias ``(2,)``, gravity ``(0, g)`` turned to sensor axes."""
        y_x = self.c1 * self.sb - self.c2 * self.cb + self.t12 * self.sa - self.r12 * self.ca
        y_z = self.c1 * self.cb + self.c2 * self.sb + self.t12 * self.ca + self.r12 * self.sa
        return jnp.stack([y_x + g * self.st, y_z + g * self.ct])
