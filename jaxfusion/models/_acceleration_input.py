r"""Estimation model 3: nonlinear, arm acceleration from the accelerometer as an input
(DESIGN.md §4.3).

State as model 1, ``x = (q_a, q_m^a, qd_a, qd_m^a)`` (8) [+ ``b_qm, b_acc`` (4)]; input
``u = (tau_m^a, y_acc)`` (4).  In each transition the arm acceleration is *solved from the
accelerometer reading at the current estimate* (:func:`~jaxfusion.robot.
arm_acceleration_from_accelerometer`, with the bias state subtracted), and the motor side
follows the motor equation:

.. math::

    \dot x = (\dot q_a,\ \dot q_m^a,\ \ddot q_a^{IN}(q_a, \dot q_a, y_{acc} - b_{acc}),\
              M_m^{-1}(\tau + T + D - F)),

discretised by Euler (default) or RK4.  Noise ``v = (w_qdd (2) [rad/s^2], w_m (2) [N m])``:
the arm-acceleration error (accelerometer noise seen through ``J_acc^{-1}``) and a motor torque
disturbance, ``G = [0; T_s I, 0; 0, T_s M_m^{-1}]``.  Measurement ``y = q_m^a + b_qm`` (2).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._checks import as_array
from ..robot._accelerometer import arm_acceleration_from_accelerometer
from ..robot.dynamics import motor_acceleration, static_state
from ..robot.params import TwoLinkFlexible
from ..ssm import NonlinearGaussianSSM
from . import _common as C
from ._linear_dynamics import _ConstantMap

N_CORE = 8


def _velocity_noise_map(robot: TwoLinkFlexible, Ts):
    """``G`` of model 3: arm-acceleration and motor-torque noise into the velocities."""
    dt = robot.l.dtype
    return C.velocity_noise_map(
        Ts * jnp.eye(2, dtype=dt), jnp.diag(Ts / robot.motor_inertia)
    ).astype(dt)


class AccelerationInputModel(eqx.Module):
    """Callables of model 3."""

    robot: TwoLinkFlexible
    Ts: float = eqx.field(static=True)
    method: str = eqx.field(static=True, default="euler")
    substeps: int = eqx.field(static=True, default=1)
    bias: bool = eqx.field(static=True, default=False)

    def f(self, x, u):
        r = self.robot
        _, b_acc = C.split_bias(x, N_CORE, self.bias)
        tau, y_acc = u[0:2], u[2:4]

        def fc(xc, _):
            qa, qm, qda, qdm = xc[0:2], xc[2:4], xc[4:6], xc[6:8]
            qdda = arm_acceleration_from_accelerometer(r, qa, qda, y_acc - b_acc)
            qddm = motor_acceleration(r, qa, qm, qda, qdm, tau)
            return jnp.concatenate([qda, qdm, qdda, qddm])

        xn = C.discretise(self.method, fc, x[:N_CORE], u, self.Ts, self.substeps)
        return C.with_bias_transition(xn, x, N_CORE, self.bias)

    def h(self, x, u):
        b_qm, _ = C.split_bias(x, N_CORE, self.bias)
        return x[2:4] + b_qm


def acceleration_input(
    robot: TwoLinkFlexible,
    Ts: float,
    bias: bool = False,
    *,
    method: str = "euler",
    substeps: int = 1,
    qa0=(0.0, 0.0),
    noise_std=(0.05, 0.05, 30.0, 10.0),
    qm_std: float = C.QM_STD,
) -> NonlinearGaussianSSM:
    """Build estimation model 3 (input ``u = (tau_m^a (2), y_acc (2))``).

    Args:
        robot: nominal robot; Ts: sample time [s] ``> 0``; bias: add the four bias states.
        method: ``"euler"`` (default) or ``"rk4"``; substeps: sub-steps per sample.
        qa0: arm angles of the prior mean (static equilibrium).
        noise_std: std of ``v = (w_qdd1, w_qdd2 [rad/s^2], w_m1, w_m2 [N m])``.
        qm_std: motor-angle measurement noise std.
    """
    C.check_common(Ts, method, ("euler", "rk4"), substeps)
    dt = robot.l.dtype
    qa0 = as_array("qa0", qa0, shape=(2,)).astype(dt)
    noise_std = as_array("noise_std", noise_std, shape=(4,)).astype(dt)
    mod = AccelerationInputModel(robot, float(Ts), method, int(substeps), bool(bias))
    m0 = static_state(robot, qa0)
    P0 = C.diag_sq(1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2, dtype=dt)
    Gc = _velocity_noise_map(robot, Ts)
    G, Q, m0, P0 = C.augment_noise(Gc, jnp.diag(noise_std**2), m0, P0, bias)
    R = C.diag_sq(qm_std, qm_std, dtype=dt)
    return NonlinearGaussianSSM(mod.f, mod.h, Q, R, m0, P0, G=_ConstantMap(G))
