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

import jax
import jax.numpy as jnp

from .._fusion import sincos
from .._types import Array, Float
from .kinematics import _matvec2, _rot, arm_trig, sensor_point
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
    _, _, s2, c2, s12, c12 = arm_trig(qa)
    sa, ca = sincos(robot.acc_angle)
    sb, cb = s2 * ca + c2 * sa, c2 * ca - s2 * sa  # beta = q2 + acc_angle
    st, ct = s12 * ca + c12 * sa, c12 * ca - s12 * sa  # theta = q1 + q2 + acc_angle
    w1, w12 = qda[0], qda[0] + qda[1]
    a1, a12 = qdda[0], qdda[0] + qdda[1]
    l1 = robot.l[0]
    pa, pb = robot.acc_pos[0], robot.acc_pos[1]
    c1, c2 = l1 * a1, l1 * w1 * w1  # link 1: tangential and centripetal
    t12, r12 = pa * a12 - pb * w12 * w12, pb * a12 + pa * w12 * w12  # link 2, in link axes
    y_x = c1 * sb - c2 * cb + t12 * sa - r12 * ca + robot.g * st
    y_z = c1 * cb + c2 * sb + t12 * ca + r12 * sa + robot.g * ct
    return jnp.stack([y_x, y_z]) + robot.acc_bias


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
    from .dynamics import _solve2
    from .kinematics import point_jacobian_dot_times_qd, sensor_jacobian

    g_b = jnp.stack([jnp.zeros_like(robot.g), robot.g])
    rhs = _matvec2(sensor_rotation(robot, qa).T, y_acc - robot.acc_bias) - g_b
    rhs = rhs - point_jacobian_dot_times_qd(sensor_point, robot, qa, qda)
    return _solve2(sensor_jacobian(robot, qa), rhs)  # closed-form 2x2 solve (Cramer)


def accelerometer_and_jacobians(
    robot: TwoLinkFlexible,
    qa: Float[Array, "2"],
    qda: Float[Array, "2"],
    qdda: Float[Array, "2"],
) -> tuple[Float[Array, "2"], tuple[Array, Array, Array]]:
    """``y_acc`` (as :func:`accelerometer`) and its 2×2 Jacobians with respect to ``qa``,
    ``qda`` and ``qdda``, from one 6-wide forward-mode pass (the value as its auxiliary)."""

    def both(q, w, a):
        y = accelerometer(robot, q, w, a)
        return y, y

    jacs, y = jax.jacfwd(both, argnums=(0, 1, 2), has_aux=True)(qa, qda, qdda)
    return y, jacs
