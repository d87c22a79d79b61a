r"""The robot's own motion controller, at sample time ``Ts``.

As industrial controllers do (DESIGN.md §2, seed "Regulator"):

* **Feedforward** from the nominal *rigid* model: the arm torque
  :math:`\tau_a = M_a(q_r)\ddot q_r + C(q_r,\dot q_r) + G(q_r)`, the motor torque
  :math:`\tau_{ff} = \tau_a + M_m \ddot q_r + F(\dot q_{m,r})`, and the motor reference from
  the spring deflection that transmits :math:`\tau_a`:
  :math:`q_{m,r} = q_r + T^{-1}(\tau_a)` (its rate from the reference jerk by autodiff).
* **Feedback**: a diagonal PID on the measured motor angles (arm side),
  :math:`\tau = \tau_{ff} + K_p e + K_i \sum T_s e + K_d \dot e`, with the motor speed
  estimated by a backward difference of the measured angle.

The feedforward is computed once for a whole trajectory (vectorised); the feedback is the
pure per-sample :func:`pid_step` the simulator scans.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .._types import Array, Float
from ..robot.dynamics import friction, rigid_inverse_dynamics, spring_inverse
from ..robot.params import TwoLinkFlexible
from .trajectory import Trajectory


class PIDGains(eqx.Module):
    """Diagonal PID gains on the arm-side motor angles: ``kp`` [N m/rad], ``ki`` [N m/(rad s)],
    ``kd`` [N m s/rad], each ``(2,)``."""

    kp: Float[Array, "2"]
    ki: Float[Array, "2"]
    kd: Float[Array, "2"]


def default_gains(robot: TwoLinkFlexible, bandwidth: float = 25.0) -> PIDGains:
    """PID gains placing a critically damped pair at ``bandwidth`` rad/s for the total
    (arm + motor) inertia of each axis at mid-workspace, with the integrator 10× slower.

    25 rad/s (4 Hz) sits well below the first resonance (~8.5 Hz with motors held).
    """
    from ..robot.dynamics import mass_matrix

    dtype = jnp.result_type(robot.motor_inertia)  # the robot's working precision
    J = jnp.diag(mass_matrix(robot, jnp.array([1.2, -1.5], dtype))) + robot.motor_inertia
    w = bandwidth
    return PIDGains(kp=J * w**2, ki=J * w**3 / 10.0, kd=2.0 * J * w)


class Feedforward(NamedTuple):
    """Per-sample feedforward for a trajectory: ``tau (N,2)``, ``qm (N,2)``, ``qdm (N,2)``."""

    tau: Float[Array, "N 2"]
    qm: Float[Array, "N 2"]
    qdm: Float[Array, "N 2"]


def feedforward(robot: TwoLinkFlexible, traj: Trajectory) -> Feedforward:
    """Rigid-model feedforward torque and motor reference for every sample of ``traj``."""

    def one(q, qd, qdd, qddd):
        tau_a, dtau_a = jax.jvp(
            lambda a, b, c: rigid_inverse_dynamics(robot, a, b, c), (q, qd, qdd), (qd, qdd, qddd)
        )
        delta = spring_inverse(robot, tau_a)
        ddelta = dtau_a / (robot.k + 3 * robot.k3 * delta**2)
        qm = q + delta
        qdm = qd + ddelta
        tau = tau_a + robot.motor_inertia * qdd + friction(robot, qdm)
        return tau, qm, qdm

    tau, qm, qdm = jax.vmap(one)(traj.qa, traj.qda, traj.qdda, traj.qddda)
    return Feedforward(tau=tau, qm=qm, qdm=qdm)


class PIDState(NamedTuple):
    """Controller memory: integral of the error and the previous measured motor angle."""

    integral: Float[Array, "2"]
    qm_prev: Float[Array, "2"]


def pid_init(qm0: Float[Array, "2"]) -> PIDState:
    return PIDState(integral=jnp.zeros_like(qm0), qm_prev=qm0)


def pid_step(
    gains: PIDGains,
    Ts: float,
    state: PIDState,
    qm_meas: Float[Array, "2"],
    qm_ref: Float[Array, "2"],
    qdm_ref: Float[Array, "2"],
    tau_ff: Float[Array, "2"],
) -> tuple[PIDState, Float[Array, "2"]]:
    """One controller sample: returns the new state and the arm-side motor torque."""
    e = qm_ref - qm_meas
    integral = state.integral + Ts * e
    ed = qdm_ref - (qm_meas - state.qm_prev) / Ts
    tau = tau_ff + gains.kp * e + gains.ki * integral + gains.kd * ed
    return PIDState(integral=integral, qm_prev=qm_meas), tau


__all__ = [
    "PIDGains",
    "default_gains",
    "Feedforward",
    "feedforward",
    "PIDState",
    "pid_init",
    "pid_step",
]
