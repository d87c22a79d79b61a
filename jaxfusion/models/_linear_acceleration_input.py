r"""Estimation model 4: linear, arm acceleration as an input (DESIGN.md §4.4).

Model 3 with a linear spring ``K``, damping ``D`` and viscous friction ``F_v`` only (Coulomb
friction dropped), so that

.. math::

    \dot x = A x + B \begin{pmatrix}\ddot q_a^{IN}\\ \tau_m^a\end{pmatrix},\quad
    A = \begin{pmatrix} 0 & 0 & I & 0\\ 0 & 0 & 0 & I\\ 0 & 0 & 0 & 0\\
        M_m^{-1}K & -M_m^{-1}K & M_m^{-1}D & -M_m^{-1}(D + F_v)\end{pmatrix},\quad
    B = \begin{pmatrix} 0 & 0\\ 0 & 0\\ I & 0\\ 0 & M_m^{-1}\end{pmatrix},

discretised exactly (zero-order hold, one matrix exponential): ``x_{k+1} = F x_k + G_u u_k
+ G_v v_k`` with ``v = (w_qdd, w_m)`` entering like the input.  Measurement ``y = C x = q_m^a``
(+ ``b_qm``).  The inputs are computed *outside* the filter from the measurements, which keeps
the model exactly linear (:func:`acceleration_input_signal`): ``qdd_a^IN`` from the
accelerometer at the measured motor angles, and the torque with the Coulomb friction the
linear model lacks compensated at the measured motor speed, ``tau - fc tanh(qd_m / fc_eps)``
(:func:`friction_compensated_torque`; without it the missing Coulomb torque is a large part
of the TCP error).  With ``bias=True`` the second bias pair is an
arm-acceleration input bias ``b_qdd`` [rad/s^2] (``qdd_a = qdd_a^IN - b_qdd``), linear too.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import as_array, check_positive
from .._linalg import small_matmul as mm
from .._types import Array, Float
from ..robot._accelerometer import arm_acceleration_from_accelerometer
from ..robot.dynamics import static_state
from ..robot.params import TwoLinkFlexible
from ..ssm import NonlinearGaussianSSM, zoh
from . import _common as C
from ._linear_dynamics import _ConstantMap

N_CORE = 8


def continuous_matrices(robot: TwoLinkFlexible) -> tuple[Array, Array]:
    """``(A (8,8), B (8,4))`` of model 4, input ``(qdd_a^IN, tau_m^a)``."""
    dt = robot.l.dtype
    I = jnp.eye(2, dtype=dt)
    Z = jnp.zeros((2, 2), dtype=dt)
    Mi = jnp.diag(1.0 / robot.motor_inertia)
    K, D, Fv = jnp.diag(robot.k), jnp.diag(robot.d), jnp.diag(robot.fv)
    A = jnp.block(
        [
            [Z, Z, I, Z],
            [Z, Z, Z, I],
            [Z, Z, Z, Z],
            [Mi @ K, -Mi @ K, Mi @ D, -Mi @ (D + Fv)],
        ]
    )
    B = jnp.block([[Z, Z], [Z, Z], [I, Z], [Z, Mi]])
    return A, B


class LinearAccelerationInputModel(eqx.Module):
    """Matrices of model 4 (the transition and measurement are affine)."""

    F: Array
    Gu: Array
    Cm: Array
    bias: bool = eqx.field(static=True, default=False)

    def f(self, x, u):
        uc = u
        if self.bias:
            uc = u.at[0:2].add(-x[N_CORE + 2 : N_CORE + 4])
        xn = mm(self.F, x[:N_CORE]) + mm(self.Gu, uc)  # small products fuse (one kernel)
        return C.with_bias_transition(xn, x, N_CORE, self.bias)

    def h(self, x, u):
        b_qm, _ = C.split_bias(x, N_CORE, self.bias)
        return mm(self.Cm, x[:N_CORE]) + b_qm


def linear_acceleration_input(
    robot: TwoLinkFlexible,
    Ts: float,
    bias: bool = False,
    *,
    method: str = "zoh",
    qa0=(0.0, 0.0),
    noise_std=(0.5, 0.5, 30.0, 10.0),
    qm_std: float = C.QM_STD,
) -> NonlinearGaussianSSM:
    """Build estimation model 4 (input ``u = (qdd_a^IN (2), tau_m^a (2))``).

    Args:
        robot: nominal robot (``k, d, fv, eta, Jm`` are used); Ts: sample time [s] ``> 0``.
        bias: add ``b_qm`` (measurement) and ``b_qdd`` (input) bias states.
        method: ``"zoh"`` (exact, default) or ``"euler"``.
        qa0: arm angles of the prior mean.
        noise_std: std of ``v = (w_qdd [rad/s^2], w_m [N m])``.
        qm_std: motor-angle measurement noise std.
    """
    C.check_common(Ts, method, ("zoh", "euler"), 1)
    dt = robot.l.dtype
    qa0 = as_array("qa0", qa0, shape=(2,)).astype(dt)
    noise_std = as_array("noise_std", noise_std, shape=(4,)).astype(dt)
    A, B = continuous_matrices(robot)
    if method == "zoh":
        F, Gu = zoh(A, B, Ts)
    else:
        F, Gu = jnp.eye(N_CORE, dtype=dt) + Ts * A, Ts * B
    Cm = jnp.zeros((2, N_CORE), dtype=dt).at[:, 2:4].set(jnp.eye(2, dtype=dt))
    mod = LinearAccelerationInputModel(F, Gu, Cm, bool(bias))
    m0 = static_state(robot, qa0)
    P0 = C.diag_sq(1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2, dtype=dt)
    G, Q, m0, P0 = C.augment_noise(Gu, jnp.diag(noise_std**2), m0, P0, bias)
    R = C.diag_sq(qm_std, qm_std, dtype=dt)
    return NonlinearGaussianSSM(mod.f, mod.h, Q, R, m0, P0, G=_ConstantMap(G))


def acceleration_input_signal(
    robot: TwoLinkFlexible, Ts: float, qm: Float[Array, "N 2"], y_acc: Float[Array, "N 2"]
) -> Float[Array, "N 2"]:
    """Model 4's input ``qdd_a^IN``: the accelerometer solved for the arm acceleration at the
    *measured* configuration (``q_a ≈ q_m^a``, ``qd_a`` by a backward difference).

    The gearbox deflection (~1 mrad) makes this a small approximation; it keeps model 4 linear.
    """
    check_positive("Ts", Ts)
    qm = as_array("qm", qm, ndim=2)
    y_acc = as_array("y_acc", y_acc, shape=(qm.shape[0], 2))
    qd = measured_speed(Ts, qm)
    return jax.vmap(lambda q, w, a: arm_acceleration_from_accelerometer(robot, q, w, a))(
        qm, qd, y_acc
    )


def measured_speed(Ts: float, qm: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
    """Backward-difference speed of measured angles ``(N, 2)`` (zero at the first sample)."""
    return jnp.concatenate([jnp.zeros((1, qm.shape[1]), dtype=qm.dtype), jnp.diff(qm, axis=0) / Ts])


def friction_compensated_torque(
    robot: TwoLinkFlexible, Ts: float, qm: Float[Array, "N 2"], tau: Float[Array, "N 2"]
) -> Float[Array, "N 2"]:
    """Model 4's torque input: ``tau - fc tanh(qd_m / fc_eps)`` with the measured motor speed
    (the Coulomb friction the linear model cannot represent, compensated outside it)."""
    qd = measured_speed(Ts, jnp.asarray(qm))
    return jnp.asarray(tau) - robot.fc * jnp.tanh(qd / robot.fc_eps)
