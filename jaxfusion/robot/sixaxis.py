r"""A rigid six-axis serial robot from Denavit–Hartenberg parameters, and a mounted sensor.

Used to simulate the accelerometer calibration experiments (DESIGN.md §6): static poses for
orientation and scale, and a constant-speed rotation of axis 1 for the sensor position.

Conventions (standard, "distal" DH; base frame 0 has z up, gravity along :math:`-z_0`).
Joint :math:`i` turns about :math:`z_{i-1}`; the link transform is

.. math::

    T_i = R_z(\theta_i)\,T_z(d_i)\,T_x(a_i)\,R_x(\alpha_i), \qquad
    \theta_i = q_i + \theta^{\rm off}_i, \qquad
    T_{0,6}(q) = T_1 T_2 \cdots T_6 ,

and :math:`T_{0,6} = \begin{pmatrix} R_f & p_f \\ 0 & 1\end{pmatrix}` is the flange pose.
Axis 1 is the base z-axis through the base origin.  A :class:`SensorMount` gives the sensor
frame in the flange frame: ``R`` (``R_{f/s}``, maps sensor-axis components to flange-axis
components) and ``p`` (sensor origin in flange coordinates [m]), so

.. math::

    R_s(q) = R_f(q)\,R_{f/s}, \qquad p_s(q) = p_f(q) + R_f(q)\,p .

An accelerometer measures the *proper* acceleration of its point in its own axes,

.. math::

    y = R_s(q)^T\big(\ddot p_s + g\,e_z\big), \qquad
    \ddot p_s = J_s(q)\,\ddot q + \big(\tfrac{d}{dt}J_s(q)\big)\dot q ,

with :math:`J_s = \partial p_s/\partial q`; both terms come from forward-mode autodiff of
:func:`sensor_pose` (no hand-derived Jacobians).  At rest :math:`\|y\| = g`.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, is_concrete
from .._types import Array, ArrayLike, Float

__all__ = [
    "SixAxisDH",
    "SensorMount",
    "dh_transform",
    "fk",
    "sensor_pose",
    "sensor_velocity",
    "sensor_acceleration",
    "accelerometer",
]

G_DEFAULT = 9.81  # m/s^2, DESIGN.md §3


def _f(*v) -> Array:
    return jnp.asarray(v, dtype=float)


class SixAxisDH(eqx.Module):
    """A rigid six-axis arm given by its standard DH table (every entry a pytree leaf).

    Fields, each ``(6,)`` (index ``i`` = joint ``i + 1``):
        a: link lengths along :math:`x_i` [m].
        alpha: link twists about :math:`x_i` [rad].
        d: link offsets along :math:`z_{i-1}` [m].
        theta_offset: joint-angle offsets, :math:`\\theta_i = q_i + \\theta^{off}_i` [rad].

    The defaults are *assumptions*, plausible for an ABB IRB4600-40/2.55-class arm (about
    2.5 m reach), not a vendor table: base height 0.495 m, axis-2 offset 0.175 m, upper arm
    1.095 m, elbow offset 0.175 m, forearm 1.2305 m, wrist centre to flange 0.085 m.  At
    ``q = 0`` the upper arm is vertical and the forearm horizontal along base +x; the flange
    sits at ``(1.4905, 0, 1.765)`` m with flange z along base +x and flange x pointing down
    (the ``pi`` offset on joint 6), as for ABB's ``tool0``.  Pass your own table with
    ``SixAxisDH(a=..., alpha=..., d=..., theta_offset=...)``.
    """

    # a_1: axis 2 sits 0.175 m in front of axis 1; a_2: upper arm; a_3: elbow offset.
    a: Float[Array, "6"] = eqx.field(
        default_factory=lambda: _f(0.175, 1.095, 0.175, 0.0, 0.0, 0.0), converter=jnp.asarray
    )
    # Twists of an "anthropomorphic arm + spherical wrist" layout.
    alpha: Float[Array, "6"] = eqx.field(
        default_factory=lambda: _f(-math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0),
        converter=jnp.asarray,
    )
    # d_1: height of axis 2 above the floor; d_4: forearm length; d_6: wrist centre -> flange.
    d: Float[Array, "6"] = eqx.field(
        default_factory=lambda: _f(0.495, 0.0, 0.0, 1.2305, 0.0, 0.085), converter=jnp.asarray
    )
    # -pi/2 on joint 2 makes q2 = 0 the vertical upper arm; pi on joint 6 turns flange x down.
    theta_offset: Float[Array, "6"] = eqx.field(
        default_factory=lambda: _f(0.0, -math.pi / 2, 0.0, 0.0, 0.0, math.pi),
        converter=jnp.asarray,
    )

    def __check_init__(self):
        for name in ("a", "alpha", "d", "theta_offset"):
            v = getattr(self, name)
            if v.shape != (6,):
                raise ValueError(f"{name} must have shape (6,), got {tuple(v.shape)}")
            if is_concrete(v) and not np.all(np.isfinite(np.asarray(v))):
                raise ValueError(f"{name} must not contain NaN or inf")


class SensorMount(eqx.Module):
    """Where a sensor sits on the flange: ``R`` = ``R_{f/s}`` ``(3, 3)`` (sensor axes →
    flange axes, a proper rotation) and ``p`` ``(3,)`` the sensor origin in flange
    coordinates [m].  ``R`` is checked to be orthogonal with det +1 when concrete."""

    R: Float[Array, "3 3"] = eqx.field(default_factory=lambda: jnp.eye(3), converter=jnp.asarray)
    p: Float[Array, "3"] = eqx.field(default_factory=lambda: jnp.zeros(3), converter=jnp.asarray)

    def __check_init__(self):
        if self.R.shape != (3, 3):
            raise ValueError(f"R must have shape (3, 3), got {tuple(self.R.shape)}")
        if self.p.shape != (3,):
            raise ValueError(f"p must have shape (3,), got {tuple(self.p.shape)}")
        if is_concrete(self.R):
            Rn = np.asarray(self.R, dtype=np.float64)
            tol = 1e-5 if self.R.dtype == jnp.float32 else 1e-8
            if not np.all(np.isfinite(Rn)) or np.abs(Rn.T @ Rn - np.eye(3)).max() > tol:
                raise ValueError("R must be a rotation matrix (R^T R = I)")
            if np.linalg.det(Rn) < 0:
                raise ValueError("R must be a proper rotation (det R = +1), got a reflection")


def dh_transform(theta, d, a, alpha) -> Float[Array, "4 4"]:
    r"""One standard DH link transform :math:`R_z(\theta)T_z(d)T_x(a)R_x(\alpha)` ``(4, 4)``.

    All arguments are scalars (angles in rad, lengths in m)."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([zero, sa, ca, d + zero]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def _q(q):
    return as_array("q", q, shape=(6,))


@jax.jit
def _fk(robot, q):
    theta = q + robot.theta_offset
    T = jnp.eye(4, dtype=theta.dtype)
    for i in range(6):
        T = T @ dh_transform(theta[i], robot.d[i], robot.a[i], robot.alpha[i])
    return T[:3, :3], T[:3, 3]


def fk(robot: SixAxisDH, q: Float[ArrayLike, "6"]) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    r"""Flange pose :math:`(R_f(q), p_f(q))`: rotation ``(3, 3)`` (flange axes → base axes)
    and position ``(3,)`` [m] in the base frame, from :math:`T_1\cdots T_6` (module docstring).

    Args:
        robot: the DH table.
        q: joint angles ``(6,)`` [rad].
    """
    return _fk(robot, _q(q))


def sensor_pose(
    robot: SixAxisDH, q: Float[ArrayLike, "6"], mount: SensorMount
) -> tuple[Float[Array, "3 3"], Float[Array, "3"]]:
    r"""Sensor pose in the base frame: :math:`R_s = R_f R_{f/s}` ``(3, 3)`` (sensor axes →
    base axes) and :math:`p_s = p_f + R_f\,p` ``(3,)`` [m].

    Args:
        robot: the DH table.
        q: joint angles ``(6,)`` [rad].
        mount: the sensor's rotation and position in the flange frame.
    """
    Rf, pf = _fk(robot, _q(q))
    return Rf @ mount.R, pf + Rf @ mount.p


def _position(robot, mount):
    def pos(q):
        Rf, pf = _fk(robot, q)
        return pf + Rf @ mount.p

    return pos


def sensor_velocity(robot: SixAxisDH, q, qd, mount: SensorMount) -> Float[Array, "3"]:
    r""":math:`\dot p_s = J_s(q)\dot q` ``(3,)`` [m/s], base frame (forward-mode autodiff).

    Args: ``q``, ``qd`` joint angles and speeds, each ``(6,)``."""
    q, qd = _q(q), as_array("qd", qd, shape=(6,))
    return jax.jvp(_position(robot, mount), (q,), (qd,))[1]


@jax.jit
def _acceleration(robot, q, qd, qdd, mount):
    pos = _position(robot, mount)
    vel = lambda q_: jax.jvp(pos, (q_,), (qd,))[1]
    return jax.jvp(vel, (q,), (qd,))[1] + jax.jvp(pos, (q,), (qdd,))[1]


def sensor_acceleration(robot: SixAxisDH, q, qd, qdd, mount: SensorMount) -> Float[Array, "3"]:
    r"""Kinematic acceleration :math:`\ddot p_s = J_s\ddot q + \dot J_s\dot q` ``(3,)``
    [m/s^2] of the sensor point in the base frame.

    :math:`\dot J_s\dot q` is the directional derivative of :math:`q\mapsto J_s(q)\dot q`
    along :math:`\dot q` (a jvp of a jvp).  Args: ``q, qd, qdd`` each ``(6,)``."""
    q = _q(q)
    qd = as_array("qd", qd, shape=(6,))
    qdd = as_array("qdd", qdd, shape=(6,))
    return _acceleration(robot, q, qd, qdd, mount)


@jax.jit
def _accelerometer(robot, q, qd, qdd, mount, g):
    Rf, _ = _fk(robot, q)
    acc = _acceleration(robot, q, qd, qdd, mount)
    up = jnp.zeros(3, dtype=acc.dtype).at[2].set(g)
    return (Rf @ mount.R).T @ (acc + up)


def accelerometer(
    robot: SixAxisDH,
    q: Float[ArrayLike, "6"],
    qd: Float[ArrayLike, "6"],
    qdd: Float[ArrayLike, "6"],
    mount: SensorMount,
    g: float = G_DEFAULT,
) -> Float[Array, "3"]:
    r"""Ideal accelerometer reading ``(3,)`` [m/s^2] in sensor axes:
    :math:`y = R_s(q)^T(\ddot p_s + g\,e_z)` (proper acceleration, z up).

    Static pose: ``qd = qdd = 0`` gives :math:`y = g R_s^T e_z` (norm ``g``).  Constant-speed
    rotation of axis 1: ``qd = (omega, 0, ..., 0)``, ``qdd = 0`` gives the centripetal
    :math:`\ddot p_s = -\omega^2\,{\rm diag}(1, 1, 0)\,p_s`.  No bias, scale or noise: see
    :func:`jaxfusion.calibration.simulate_static` / ``simulate_rotation`` for those.

    Args:
        robot: the DH table.
        q, qd, qdd: joint angles [rad], speeds [rad/s], accelerations [rad/s^2], each ``(6,)``.
        mount: the sensor mount on the flange.
        g: gravitational acceleration [m/s^2].
    """
    q = _q(q)
    qd = as_array("qd", qd, shape=(6,))
    qdd = as_array("qdd", qdd, shape=(6,))
    return _accelerometer(robot, q, qd, qdd, mount, g)
