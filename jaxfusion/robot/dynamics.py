r"""Rigid-arm dynamics, gearbox elasticity, friction and the flexible-joint state derivative.

The full flexible model (DESIGN.md §2), all in arm-side coordinates:

.. math::

    M_a(q_a)\ddot q_a + C(q_a,\dot q_a) + G(q_a) + T(q_a - q_m^a) + D(\dot q_a - \dot q_m^a) = 0

    M_m \ddot q_m^a + F(\dot q_m^a) - T(q_a - q_m^a) - D(\dot q_a - \dot q_m^a) = \tau_m^a

with ``T(d) = k d + k3 d^3``, ``D(w) = d w``, ``F(w) = fv w + fc tanh(w / fc_eps)`` and
``M_m = diag(eta^2 Jm)``.  ``M_a``, ``C`` and ``G`` are the closed forms of the planar
two-link arm; ``tests/test_robot.py`` checks them against a Lagrangian built by autodiff and
against an energy balance.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .._linalg import columns_times_rows, solve2
from .._types import Array, Float
from .kinematics import _mat2, _matvec2, arm_trig
from .params import TwoLinkFlexible


def mass_matrix(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    r"""Rigid-arm mass matrix ``M_a(q_a)`` ``(2, 2)``, symmetric positive definite.

    .. math::
        M_{11} = I_1 + I_2 + m_1 l_{c1}^2 + m_2 (l_1^2 + l_{c2}^2 + 2 l_1 l_{c2} \cos q_2),\;
        M_{12} = I_2 + m_2 (l_{c2}^2 + l_1 l_{c2} \cos q_2),\;
        M_{22} = I_2 + m_2 l_{c2}^2.
    """
    m1, m2 = robot.m[0], robot.m[1]
    l1 = robot.l[0]
    c1, c2 = robot.lc[0], robot.lc[1]
    I1, I2 = robot.Ic[0], robot.Ic[1]
    cq2 = arm_trig(qa)[3]
    m22 = I2 + m2 * c2**2
    m12 = m22 + m2 * l1 * c2 * cq2
    m11 = I1 + m1 * c1**2 + m2 * l1**2 + m22 + 2 * m2 * l1 * c2 * cq2
    return jnp.array([[m11, m12], [m12, m22]])


def coriolis(robot: TwoLinkFlexible, qa: Float[Array, "2"], qda: Float[Array, "2"]):
    r"""Coriolis and centrifugal torques ``C(q_a, qd_a)`` as a vector ``(2,)``.

    With :math:`h = m_2 l_1 l_{c2} \sin q_2`:
    :math:`C = (-h (2\dot q_1 \dot q_2 + \dot q_2^2),\; h \dot q_1^2)`.
    """
    h = robot.m[1] * robot.l[0] * robot.lc[1] * arm_trig(qa)[2]
    return jnp.stack([-h * (2 * qda[0] * qda[1] + qda[1] ** 2), h * qda[0] ** 2])


def gravity(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2"]:
    r"""Gravity torques ``G(q_a)`` ``(2,)`` (gravity along -z):

    :math:`G_1 = (m_1 l_{c1} + m_2 l_1) g \cos q_1 + m_2 l_{c2} g \cos(q_1+q_2)`,
    :math:`G_2 = m_2 l_{c2} g \cos(q_1+q_2)`.
    """
    g = robot.g
    _, c1, _, _, _, c12 = arm_trig(qa)
    g2 = robot.m[1] * robot.lc[1] * g * c12
    g1 = (robot.m[0] * robot.lc[0] + robot.m[1] * robot.l[0]) * g * c1 + g2
    return jnp.stack([g1, g2])


def spring(robot: TwoLinkFlexible, delta: Float[Array, "2"]) -> Float[Array, "2"]:
    """Gearbox spring torque ``T(delta) = k delta + k3 delta^3``, ``delta = q_a - q_m^a``."""
    return _cubic_spring(robot.k, robot.k3, delta)


def _cubic_spring(k, k3, delta):
    return k * delta + k3 * delta**3


def spring_inverse(robot: TwoLinkFlexible, torque: Float[Array, "2"], iters: int = 4):
    r"""Deflection ``delta`` with ``T(delta) = torque`` (Halley's method from the linear guess).

    ``T`` is strictly increasing, so the solution is unique.  With :math:`r = T(\delta) - \tau`
    and :math:`s = T'(\delta) = k + 3 k_3 \delta^2`, each step is
    :math:`\delta \leftarrow \delta - r s / (s^2 - 3 k_3 \delta r)` (Halley, cubic
    convergence, one division like a Newton step), from :math:`\delta = \tau / k`.  Four steps
    reach machine precision up to 2.5x the gearbox's working range (``|delta| <= 5e-3`` on
    the default robot) and ~3e-11 relative at 5x, more accurate than Newton's method in
    more steps.  Derivatives (with
    respect to ``torque``, ``k`` and ``k3``) come from the implicit function theorem rather
    than by differentiating the iteration: :math:`T(\delta) = \tau` gives
    :math:`d\delta = (d\tau - \delta\, dk - \delta^3 dk_3) / (k + 3 k_3 \delta^2)`, one
    division per tangent however many steps the value took.
    """
    return _cubic_spring_root(robot.k, robot.k3, torque, iters)


@partial(jax.custom_jvp, nondiff_argnums=(3,))
def _cubic_spring_root(k, k3, torque, iters):
    """The root ``delta`` of ``k delta + k3 delta^3 = torque`` by Halley's method."""
    delta = torque / k
    for _ in range(iters):
        r = _cubic_spring(k, k3, delta) - torque
        s = k + 3 * k3 * delta**2
        delta = delta - r * s / (s * s - 3 * k3 * delta * r)
    return delta


@_cubic_spring_root.defjvp
def _cubic_spring_root_jvp(iters, primals, tangents):
    k, k3, torque = primals
    dk, dk3, dtorque = tangents
    delta = _cubic_spring_root(k, k3, torque, iters)
    slope = k + 3 * k3 * delta**2
    return delta, (dtorque - delta * dk - delta**3 * dk3) / slope


def damping(robot: TwoLinkFlexible, ddelta: Float[Array, "2"]) -> Float[Array, "2"]:
    """Gearbox damping torque ``D(ddelta) = d * ddelta``, ``ddelta = qd_a - qd_m^a``."""
    return robot.d * ddelta


def friction(robot: TwoLinkFlexible, qdm: Float[Array, "2"]) -> Float[Array, "2"]:
    """Motor friction ``F(w) = fv w + fc tanh(w / fc_eps)`` (viscous + smooth Coulomb)."""
    return robot.fv * qdm + robot.fc * jnp.tanh(qdm / robot.fc_eps)


def motor_mass_matrix(robot: TwoLinkFlexible) -> Float[Array, "2 2"]:
    """``M_m = diag(eta^2 Jm)`` ``(2, 2)``."""
    return jnp.diag(robot.motor_inertia)


def arm_acceleration(robot: TwoLinkFlexible, qa, qm, qda, qdm) -> Float[Array, "2"]:
    """``qdd_a`` from the arm equation: ``M_a^{-1} (-C - G - T(q_a - q_m) - D(qd_a - qd_m))``."""
    rhs = -(
        coriolis(robot, qa, qda)
        + gravity(robot, qa)
        + spring(robot, qa - qm)
        + damping(robot, qda - qdm)
    )
    return solve2(mass_matrix(robot, qa), rhs)


def motor_acceleration(robot: TwoLinkFlexible, qa, qm, qda, qdm, tau) -> Float[Array, "2"]:
    """``qdd_m^a = M_m^{-1} (tau + T(q_a - q_m) + D(qd_a - qd_m) - F(qd_m))``."""
    rhs = tau + spring(robot, qa - qm) + damping(robot, qda - qdm) - friction(robot, qdm)
    return rhs / robot.motor_inertia


def state_derivative(
    robot: TwoLinkFlexible, x: Float[Array, "8"], tau: Float[Array, "2"]
) -> Float[Array, "8"]:
    """Continuous-time ``xdot`` of the flexible model, ``x = (q_a, q_m^a, qd_a, qd_m^a)``.

    Args:
        robot: parameters.
        x: state ``(8,)``.
        tau: arm-side motor torque ``tau_m^a`` ``(2,)``.
    """
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    qdda = arm_acceleration(robot, qa, qm, qda, qdm)
    qddm = motor_acceleration(robot, qa, qm, qda, qdm, tau)
    return jnp.concatenate([qda, qdm, qdda, qddm])


def rigid_inverse_dynamics(robot: TwoLinkFlexible, qa, qda, qdda) -> Float[Array, "2"]:
    """Arm-side torque the *arm* needs: ``M_a qdd + C + G`` (the gearbox must transmit it)."""
    return _matvec2(mass_matrix(robot, qa), qdda) + coriolis(robot, qa, qda) + gravity(robot, qa)


def kinetic_energy(robot: TwoLinkFlexible, x: Float[Array, "8"]) -> Float[Array, ""]:
    """``0.5 qd_a^T M_a qd_a + 0.5 qd_m^T M_m qd_m``."""
    qa, qda, qdm = x[0:2], x[4:6], x[6:8]
    return 0.5 * jnp.sum(qda * _matvec2(mass_matrix(robot, qa), qda)) + 0.5 * jnp.sum(
        robot.motor_inertia * qdm**2
    )


def potential_energy(robot: TwoLinkFlexible, x: Float[Array, "8"]) -> Float[Array, ""]:
    """Gravity potential of both links plus spring energy ``k d^2/2 + k3 d^4/4``."""
    qa, qm = x[0:2], x[2:4]
    z1 = robot.lc[0] * jnp.sin(qa[0])
    z2 = robot.l[0] * jnp.sin(qa[0]) + robot.lc[1] * jnp.sin(qa[0] + qa[1])
    delta = qa - qm
    spring_e = jnp.sum(0.5 * robot.k * delta**2 + 0.25 * robot.k3 * delta**4)
    return robot.g * (robot.m[0] * z1 + robot.m[1] * z2) + spring_e


def static_state(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "8"]:
    """Static equilibrium state ``(q_a, q_m^a, 0, 0)`` at arm angles ``qa``.

    The motor angle is set so that the spring holds the arm against gravity:
    ``T(q_a - q_m) = -G(q_a)``, i.e. ``q_m = q_a + T^{-1}(G(q_a))``.
    """
    qa = jnp.asarray(qa)
    qm = qa + spring_inverse(robot, gravity(robot, qa))
    return jnp.concatenate([qa, qm, jnp.zeros(4, dtype=qa.dtype)])


def mass_matrix_inverse(robot: TwoLinkFlexible, qa: Float[Array, "2"]) -> Float[Array, "2 2"]:
    """``M_a(q_a)^{-1}`` in closed form (adjugate over determinant of the 2×2 SPD matrix)."""
    return _inverse2(mass_matrix(robot, qa))


def _inverse2(M: Float[Array, "2 2"]) -> Float[Array, "2 2"]:
    """Inverse of a nonsingular 2x2 matrix: adjugate over determinant."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return _mat2(M[1, 1], -M[0, 1], -M[1, 0], M[0, 0]) / det


# ---------------------------------------------------------------------------------------
# Values with their Jacobians, for the EKF (structure-aware: 2-wide autodiff of the pieces)
# ---------------------------------------------------------------------------------------
def _elementwise_derivative(fn, x):
    """``(fn(x), fn'(x))`` for an elementwise ``fn`` (one forward-mode pass, tangent ones)."""
    return jax.jvp(fn, (x,), (jnp.ones_like(x),))


def arm_acceleration_and_jacobian(
    robot: TwoLinkFlexible, qa, qm, qda, qdm
) -> tuple[Float[Array, "2"], Float[Array, "2 8"]]:
    r"""``qdd_a`` (as :func:`arm_acceleration`) and its Jacobian with respect to
    ``x = (q_a, q_m^a, qd_a, qd_m^a)``, ``(2,)`` and ``(2, 8)``.

    Differentiating ``M_a(q_a) qdd_a = b(x)``, ``b = -(C + G + T(q_a - q_m) + D(qd_a - qd_m))``:

    .. math::
        \frac{\partial \ddot q_a}{\partial x} = M_a^{-1}\Big(\frac{\partial b}{\partial x}
        - \frac{\partial (M_a \ddot q_a)}{\partial q_a}\Big|_{\ddot q_a\ \text{fixed}}\Big),

    where the spring and damping parts are diagonal 2×2 blocks and the derivatives of
    ``C + G`` and of ``M_a qdd_a`` are the closed forms of the two-link arm: with
    ``beta = m_2 l_1 l_{c2}`` only ``M_{11} = .. + 2 beta cos q_2`` and ``M_{12} = .. + beta cos
    q_2`` vary, ``C = beta sin q_2 (-(2 qd_1 qd_2 + qd_2^2), qd_1^2)`` and ``G`` is a sum of
    ``cos q_1`` and ``cos q_{12}`` terms; ``M_a^{-1}`` in closed form.  ``tests/test_online.py``
    checks the result against ``jax.jacfwd`` of :func:`arm_acceleration`; the closed form is
    cheaper inside a ``vmap``-ed EKF step than 2-wide forward-mode autodiff of the pieces.
    """
    delta = qa - qm
    T, Tp = _elementwise_derivative(lambda dl: spring(robot, dl), delta)
    M = mass_matrix(robot, qa)
    qdda = solve2(
        M, -(coriolis(robot, qa, qda) + gravity(robot, qa) + T + damping(robot, qda - qdm))
    )
    s1, _, s2, c2, s12, _ = arm_trig(qa)
    beta = robot.m[1] * robot.l[0] * robot.lc[1]
    g2 = robot.m[1] * robot.lc[1] * robot.g  # gravity: G_2 = g2 cos q12, G_1 = g1 cos q1 + G_2
    g1 = (robot.m[0] * robot.lc[0] + robot.m[1] * robot.l[0]) * robot.g
    w1, w2 = qda[0], qda[1]
    a1, a2 = qdda[0], qdda[1]
    bs, bc = beta * s2, beta * c2
    # d (C + G + M qdd) / dq at fixed qdd, and d C / d qd
    dq = _mat2(
        -g1 * s1 - g2 * s12, -bc * (2 * w1 * w2 + w2 * w2) - g2 * s12 - bs * (2 * a1 + a2),
        -g2 * s12, bc * w1 * w1 - g2 * s12 - bs * a1,
    )  # fmt: skip
    dw = _mat2(-2 * bs * w2, -2 * bs * (w1 + w2), 2 * bs * w1, jnp.zeros_like(bs))
    d = jnp.broadcast_to(robot.d, (2,))
    db = jnp.concatenate(
        [-(dq + jnp.diag(Tp)), jnp.diag(Tp), -(dw + jnp.diag(d)), jnp.diag(d)],
        axis=1,
    )
    return qdda, columns_times_rows(_inverse2(M), db)  # the M of qdda, not computed again


def state_derivative_and_jacobian(
    robot: TwoLinkFlexible, x: Float[Array, "8"], tau: Float[Array, "2"]
) -> tuple[Float[Array, "8"], Float[Array, "8 8"]]:
    r"""``xdot`` (as :func:`state_derivative`) and ``A = d xdot / dx`` ``(8, 8)``.

    ``A`` has the block structure of the flexible model: rows of ``q_a, q_m^a`` are the
    identity on the velocities, the arm-acceleration rows come from
    :func:`arm_acceleration_and_jacobian`, and the motor-acceleration rows are diagonal 2×2
    blocks ``(T', -T', d, -d - F') / (eta^2 J_m)``.
    """
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    qdda, Ja = arm_acceleration_and_jacobian(robot, qa, qm, qda, qdm)
    T, Tp = _elementwise_derivative(lambda dl: spring(robot, dl), qa - qm)
    Fr, Fp = _elementwise_derivative(lambda w: friction(robot, w), qdm)
    jm = robot.motor_inertia
    qddm = (tau + T + damping(robot, qda - qdm) - Fr) / jm
    d = jnp.broadcast_to(robot.d, (2,))
    Jm = jnp.concatenate(
        [jnp.diag(Tp / jm), jnp.diag(-Tp / jm), jnp.diag(d / jm), jnp.diag(-(d + Fp) / jm)],
        axis=1,
    )
    z, eye = jnp.zeros((2, 2), x.dtype), jnp.eye(2, dtype=x.dtype)
    A = jnp.concatenate(
        [
            jnp.concatenate([z, z, eye, z], axis=1),
            jnp.concatenate([z, z, z, eye], axis=1),
            Ja.astype(x.dtype),
            Jm.astype(x.dtype),
        ],
        axis=0,
    )
    return jnp.concatenate([qda, qdm, qdda, qddm]), A
