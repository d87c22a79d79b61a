"""Estimation model 1 (DESIGN.md §4.1) of the default robot, written out in plain JAX.

A self-contained copy of ``jaxfusion.models.nonlinear(TwoLinkFlexible(), Ts)``'s transition
``f``, measurement ``h`` and noise map ``G``: it imports only ``jax`` (no jaxfusion, no equinox),
so that the benchmark can hand *the same* functions to jaxfusion and, in its own virtual
environment (``.venv-ref``), to dynamax.  The closed forms are written from DESIGN.md §2–§3
(planar two-link arm, gearbox spring ``k d + k3 d^3``, accelerometer = proper acceleration of
the sensor point in sensor axes); ``benchmarks/filters.py`` checks them numerically against
jaxfusion's model 1 before timing anything.

State ``x = (q_a, q_m^a, qd_a, qd_m^a)`` (8), input ``u = tau_m^a`` (2), measurement
``y = (q_m^a, y_acc)`` (4), Euler forward at ``TS``.
"""

import jax.numpy as jnp

TS = 5e-4

# jaxfusion.robot.TwoLinkFlexible() defaults
L1, L2 = 1.10, 1.30
M1, M2 = 80.0, 60.0
LC1, LC2 = 0.50, 0.60
I1, I2 = 8.0, 9.0
MOTOR_INERTIA = (160.0**2 * 5.0e-3, 120.0**2 * 5.0e-3)  # eta^2 Jm
K = (1.0e6, 1.0e5)
K3 = (2.5e10, 2.5e9)
D = (1500.0, 150.0)
FV = (250.0, 150.0)
FC = (300.0, 200.0)
FC_EPS = (0.01, 0.01)
GRAV = 9.81
ACC_POS = (1.20, 0.05)
ACC_ANGLE = 0.0
ACC_BIAS = (0.0, 0.0)


def _vec(v, like):
    return jnp.asarray(v, dtype=like.dtype)


def mass_matrix(qa):
    c2 = jnp.cos(qa[1])
    m22 = I2 + M2 * LC2**2
    m12 = m22 + M2 * L1 * LC2 * c2
    m11 = I1 + M1 * LC1**2 + M2 * L1**2 + m22 + 2 * M2 * L1 * LC2 * c2
    return jnp.array([[m11, m12], [m12, m22]])


def arm_acceleration(x, k=K):
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    hc = M2 * L1 * LC2 * jnp.sin(qa[1])
    cor = jnp.stack([-hc * (2 * qda[0] * qda[1] + qda[1] ** 2), hc * qda[0] ** 2])
    g2 = M2 * LC2 * GRAV * jnp.cos(qa[0] + qa[1])
    grav = jnp.stack([(M1 * LC1 + M2 * L1) * GRAV * jnp.cos(qa[0]) + g2, g2])
    delta = qa - qm
    spring = _vec(k, x) * delta + _vec(K3, x) * delta**3
    damp = _vec(D, x) * (qda - qdm)
    return jnp.linalg.solve(mass_matrix(qa), -(cor + grav + spring + damp))


def state_derivative(x, u, k=K):
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    delta = qa - qm
    spring = _vec(k, x) * delta + _vec(K3, x) * delta**3
    damp = _vec(D, x) * (qda - qdm)
    fric = _vec(FV, x) * qdm + _vec(FC, x) * jnp.tanh(qdm / _vec(FC_EPS, x))
    qddm = (u + spring + damp - fric) / _vec(MOTOR_INERTIA, x)
    return jnp.concatenate([qda, qdm, arm_acceleration(x, k), qddm])


def f(x, u, k=K):
    """Euler forward ``x + TS xdot(x, u)`` (``k``: the gearbox stiffnesses)."""
    return x + TS * state_derivative(x, u, k)


def _rot(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s], [s, c]])


def accelerometer(qa, qda, qdda):
    """Proper acceleration of the sensor point on link 2, in sensor axes, plus bias."""
    c1, s1 = jnp.cos(qa[0]), jnp.sin(qa[0])
    th, thd, thdd = qa[0] + qa[1], qda[0] + qda[1], qdda[0] + qdda[1]
    elbow_acc = L1 * jnp.stack([-s1 * qdda[0] - c1 * qda[0] ** 2, c1 * qdda[0] - s1 * qda[0] ** 2])
    a = _vec(ACC_POS, qa)
    Sa = jnp.stack([-a[1], a[0]])  # the mount turned +90 degrees
    link_acc = _rot(th) @ (thdd * Sa - thd**2 * a)
    g_b = jnp.stack([jnp.zeros((), qa.dtype), jnp.asarray(GRAV, qa.dtype)])
    return _rot(th + ACC_ANGLE).T @ (elbow_acc + link_acc + g_b) + _vec(ACC_BIAS, qa)


def h(x, u, k=K):
    """``(q_m^a, y_acc(q_a, qd_a, qdd_a))`` with ``qdd_a`` from the arm equation."""
    return jnp.concatenate([x[2:4], accelerometer(x[0:2], x[4:6], arm_acceleration(x, k))])


def G(x):
    """Noise map ``(8, 4)``: arm and motor torque disturbances into the velocities."""
    Gm = jnp.zeros((8, 4), x.dtype)
    Gm = Gm.at[4:6, 0:2].set(TS * jnp.linalg.inv(mass_matrix(x[0:2])))
    return Gm.at[6:8, 2:4].set(jnp.diag(TS / _vec(MOTOR_INERTIA, x)))
