r"""Estimation model 2: linear dynamics, nonlinear measurements (DESIGN.md §4.2).

State ``x = (q_a, qd_a, qdd_a)`` (6) [+ ``b_qm, b_acc`` (4)]; a discrete triple integrator
driven by the jerk of the arm reference ``u = dddq_r`` (2) and a jerk disturbance ``v`` (2):

.. math::

    x_{k+1} = F x_k + G_u u_k + G_v v_k,

    F = \begin{pmatrix} I & T_s I & T_s^2/2\, I\\ 0 & I & T_s I\\ 0 & 0 & I\end{pmatrix},
    \quad G_u = G_v = \begin{pmatrix} T_s^3/6\, I\\ T_s^2/2\, I\\ T_s I\end{pmatrix}

(the exact zero-order-hold discretisation of ``dddq = u + v``).  Measurements:
``y = (q_a + T^{-1}(M_a qdd_a + C + G) + b_qm,  y_acc(q_a, qd_a, qdd_a) + b_acc)`` — the motor
angle is the arm angle plus the gearbox deflection that transmits the rigid-body torque
(``T^{-1}`` the inverse of the nonlinear spring; the seed's ``K^{-1}`` for a linear one).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._checks import as_array
from .._linalg import small_matmul as mm
from .._types import Array
from ..robot._accelerometer import accelerometer
from ..robot.dynamics import rigid_inverse_dynamics, spring_inverse
from ..robot.params import TwoLinkFlexible
from ..ssm import NonlinearGaussianSSM
from . import _common as C

N_CORE = 6


def triple_integrator(Ts, dtype=float) -> tuple[Array, Array]:
    """``(F (6,6), G (6,2))`` of the exactly discretised two-axis triple integrator."""
    I = jnp.eye(2, dtype=dtype)
    Z = jnp.zeros((2, 2), dtype=dtype)
    F = jnp.block([[I, Ts * I, 0.5 * Ts**2 * I], [Z, I, Ts * I], [Z, Z, I]])
    G = jnp.concatenate([Ts**3 / 6 * I, 0.5 * Ts**2 * I, Ts * I])
    return F, G


class LinearDynamicsModel(eqx.Module):
    """Callables of model 2."""

    robot: TwoLinkFlexible
    F: Array
    Gu: Array
    bias: bool = eqx.field(static=True, default=False)

    def f(self, x, u):
        xn = mm(self.F, x[:N_CORE]) + mm(self.Gu, u)  # small products fuse (one kernel)
        return C.with_bias_transition(xn, x, N_CORE, self.bias)

    def f_and_jacobian(self, x, u):
        """``(f(x, u), df/dx)``: the transition is linear, its Jacobian ``F`` (bias states:
        identity).  Spares the filters a forward-mode pass whose matrix products would keep
        their scan from compiling to one kernel."""
        F = self.F
        if self.bias:
            F = C.blockdiag(F, jnp.eye(C.N_BIAS, dtype=F.dtype))
        return self.f(x, u), F

    def h(self, x, u):
        r = self.robot
        qa, qda, qdda = x[0:2], x[2:4], x[4:6]
        b_qm, b_acc = C.split_bias(x, N_CORE, self.bias)
        qm = qa + spring_inverse(r, rigid_inverse_dynamics(r, qa, qda, qdda))
        return jnp.concatenate([qm + b_qm, accelerometer(r, qa, qda, qdda) + b_acc])


def linear_dynamics(
    robot: TwoLinkFlexible,
    Ts: float,
    bias: bool = False,
    *,
    qa0=(0.0, 0.0),
    jerk_std=(200.0, 200.0),
    qm_std: float = C.QM_STD,
    acc_std: float = C.ACC_STD,
) -> NonlinearGaussianSSM:
    """Build estimation model 2 (input ``u`` = arm reference jerk ``(2,)``).

    Args:
        robot: nominal robot; Ts: sample time [s] ``> 0``; bias: add the four bias states.
        qa0: prior mean of the arm angles (velocity and acceleration zero).
        jerk_std: std of the jerk disturbance ``v`` [rad/s^3] (``Q = diag(std^2)``).  The
            default is large enough for the particle filter (OBS4): with 20 rad/s^3 its
            particles lose the track on SIM2/SIM3 (the one-step spread of the positions is too
            small to follow a model error), with 100–200 they follow it; the EKF's error is
            the same for 20–200.
        qm_std, acc_std: measurement noise std.
    """
    C.check_common(Ts, "exact", ("exact",), 1)
    dt = robot.l.dtype
    qa0 = as_array("qa0", qa0, shape=(2,)).astype(dt)
    jerk_std = as_array("jerk_std", jerk_std, shape=(2,)).astype(dt)
    F, Gv = triple_integrator(Ts, dt)
    mod = LinearDynamicsModel(robot, F, Gv, bool(bias))
    m0 = jnp.concatenate([qa0, jnp.zeros(4, dtype=dt)])
    P0 = C.diag_sq(1e-3, 1e-3, 1e-2, 1e-2, 1e-1, 1e-1, dtype=dt)
    G, Q, m0, P0 = C.augment_noise(Gv, jnp.diag(jerk_std**2), m0, P0, bias)
    R = C.diag_sq(qm_std, qm_std, acc_std, acc_std, dtype=dt)
    return NonlinearGaussianSSM(C.WithJacobian(mod, "f"), mod.h, Q, R, m0, P0, G=_ConstantMap(G))


class _ConstantMap(eqx.Module):
    """A state-independent noise map ``G(x) = G``."""

    G: Array

    def __call__(self, x):
        return self.G
