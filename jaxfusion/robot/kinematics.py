r"""Forward and inverse kinematics of the two-link arm; Jacobians by autodiff.

Conventions (DESIGN.md §2): the arm moves in the base x–z plane, z up.  Joint 2 is relative
to link 1; ``q_a = 0`` puts both links along +x and a positive angle turns +x toward +z:

.. math::

    \mathrm{TCP}(q) = \begin{pmatrix} l_1 \cos q_1 + l_2 \cos(q_1+q_2) \\
                                      l_1 \sin q_1 + l_2 \sin(q_1+q_2) \end{pmatrix}.

For any point map ``Y(q)`` the velocity is ``J(q) qd`` and the acceleration
``J(q) qdd + (d/dt J(q)) qd``; both come from :func:`jax.jvp`, never hand derivations.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from .._checks import as_array, is_concrete
from .._types import Array, Float
from .._vectorised import sincos
from .params import TwoLinkFlexible


def _rot(a) -> Array:
    """2-D rotation matrix turning +x toward +z by ``a``."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s], [s, c]])


def _matvec2(A: Float[Array, "2 2"], v: Float[Array, "2"]) -> Float[Array, "2"]:
    """``A @ v`` for a 2x2 ``A``, written elementwise: XLA fuses it with its neighbours instead
    of calling a matrix-product kernel for four multiplications (also under ``jacfwd``)."""
    return A[:, 0] * v[0] + A[:, 1] * v[1]


def _mat2(a, b, c, d) -> Array:
    """``[[a, b], [c, d]]`` from four scalars (or equal-shaped arrays), by stacking: no
    scatter, so that it fuses."""
    return jnp.stack([jnp.stack([a, b]), jnp.stack([c, d])])


def arm_trig(qa: Float[Array, "2"]) -> tuple[Array, Array, Array, Array, Array, Array]:
    """``(sin q1, cos q1, sin q2, cos q2, sin q12, cos q12)`` with ``q12 = q1 + q2``.

    Two sines and two cosines (:func:`jaxfusion._vectorised.sincos`, materialised once per state
    under ``vmap``); ``q12``'s by the angle-addition formulas.  The arm's dynamics and sensor
    models take their trigonometry from here.
    """
    s, c = sincos(qa)
    s1, s2, c1, c2 = s[0], s[1], c[0], c[1]
    return s1, c1, s2, c2, s1 * c2 + c1 * s2, c1 * c2 - s1 * s2


def elbow(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2"]:
    """Position of joint 2 in the base x–z plane, ``(2,)``."""
    return robot.l[0] * jnp.stack([jnp.cos(qa[0]), jnp.sin(qa[0])])


def tcp(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2"]:
    """Tool centre point ``(x, z)`` [m] for arm angles ``qa`` ``(2,)``; batches via ``vmap``."""
    q12 = qa[0] + qa[1]
    return elbow(robot, qa) + robot.l[1] * jnp.stack([jnp.cos(q12), jnp.sin(q12)])


def sensor_point(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2"]:
    """Accelerometer position ``rho_b = Y_acc(q_a)`` in the base frame, ``(2,)``.

    ``acc_pos = (a, b)``: ``a`` along link 2 from joint 2, ``b`` along the link's normal
    (link axis turned +90° toward +z).
    """
    return elbow(robot, qa) + _matvec2(_rot(qa[0] + qa[1]), robot.acc_pos)


def point_jacobian(point: Callable, robot, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """``J(q) = dY/dq`` of a point map ``point(robot, q)`` by forward-mode autodiff."""
    return jax.jacfwd(lambda q: point(robot, q))(qa)


def point_velocity(point: Callable, robot, qa, qda) -> Float[Array, "2"]:
    """``J(q) qd``."""
    return jax.jvp(lambda q: point(robot, q), (qa,), (qda,))[1]


def point_jacobian_dot_times_qd(point: Callable, robot, qa, qda) -> Float[Array, "2"]:
    """``(d/dt J(q)) qd``, the velocity-product part of the acceleration (second-order jvp)."""
    vel = lambda q: jax.jvp(lambda p: point(robot, p), (q,), (qda,))[1]
    return jax.jvp(vel, (qa,), (qda,))[1]


def point_acceleration(point: Callable, robot, qa, qda, qdda) -> Float[Array, "2"]:
    """``J(q) qdd + (d/dt J(q)) qd``."""
    return point_velocity(point, robot, qa, qdda) + point_jacobian_dot_times_qd(
        point, robot, qa, qda
    )


def tcp_jacobian(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """Jacobian of :func:`tcp` with respect to ``qa``."""
    return point_jacobian(tcp, robot, qa)


def tcp_jacobian_dot(robot: TwoLinkFlexible, qa, qda) -> Float[Array, "2 2"]:
    """Time derivative ``d/dt J(q_a)`` along ``qda`` (directional derivative of the Jacobian)."""
    return jax.jvp(lambda q: tcp_jacobian(robot, q), (qa,), (qda,))[1]


def sensor_jacobian(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """``J_acc(q_a)``, Jacobian of :func:`sensor_point`."""
    return point_jacobian(sensor_point, robot, qa)


def sensor_jacobian_dot(robot: TwoLinkFlexible, qa, qda) -> Float[Array, "2 2"]:
    """``d/dt J_acc(q_a)`` along ``qda``."""
    return jax.jvp(lambda q: sensor_jacobian(robot, q), (qa,), (qda,))[1]


def inverse_kinematics(
    robot: TwoLinkFlexible, p: Float[Array, "*batch 2"], elbow_up: bool = True
) -> Float[Array, "*batch 2"]:
    r"""Analytic inverse of :func:`tcp`.

    With :math:`c_2 = (x^2 + z^2 - l_1^2 - l_2^2) / (2 l_1 l_2)`, ``q2 = -acos(c2)`` for
    ``elbow_up=True`` (the elbow above the line joint 1 → TCP when the TCP is in front),
    ``+acos(c2)`` otherwise, and ``q1 = atan2(z, x) - atan2(l2 sin q2, l1 + l2 cos q2)``.

    Args:
        robot: the robot (only ``l`` is used).
        p: TCP position(s) ``(..., 2)`` in metres.
        elbow_up: which of the two solutions.

    Raises:
        ValueError: (concrete input) if ``p`` has the wrong shape or any point is outside the
            annulus ``|l1 - l2| <= |p| <= l1 + l2``.  Under ``jit`` the cosine is clipped.
    """
    p = as_array("p", p)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"p must have shape (..., 2), got {tuple(p.shape)}")
    l1, l2 = robot.l[0], robot.l[1]
    x, z = p[..., 0], p[..., 1]
    c2 = (x**2 + z**2 - l1**2 - l2**2) / (2 * l1 * l2)
    if is_concrete(c2) and is_concrete(robot.l):
        bad = jnp.abs(c2) > 1 + 1e-12
        if bool(jnp.any(bad)):
            r = jnp.sqrt(x**2 + z**2)
            worst = float(jnp.max(jnp.where(bad, r, -jnp.inf)))
            raise ValueError(
                f"p is unreachable: distance {worst:.4f} m from joint 1 is outside "
                f"[{float(jnp.abs(l1 - l2)):.4f}, {float(l1 + l2):.4f}] m"
            )
    c2 = jnp.clip(c2, -1.0, 1.0)
    q2 = jnp.arccos(c2)
    q2 = -q2 if elbow_up else q2
    q1 = jnp.arctan2(z, x) - jnp.arctan2(l2 * jnp.sin(q2), l1 + l2 * jnp.cos(q2))
    return jnp.stack([q1, q2], axis=-1)
