"""From a record (simulated or real) to each model's measurements ``ys`` and inputs ``us``,
and from any model's state estimate to the TCP.

A record here is anything with arrays ``u`` (N, 2: arm-side motor torque), ``y`` (N, 4: arm-side
motor angles, accelerometer) and, for model 2, ``jerk_ref`` (N, 2: arm reference jerk) — a
:class:`jaxfusion.sim.SimLog` or a log read by :mod:`jaxfusion.io`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import as_array
from .._types import Array, Float
from ..robot.kinematics import tcp
from ..robot.params import TwoLinkFlexible
from ._linear_acceleration_input import acceleration_input_signal, friction_compensated_torque

MODEL_NAMES = ("nonlinear", "linear_dynamics", "acceleration_input", "linear_acceleration_input")


def model_data(name: str, robot: TwoLinkFlexible, Ts: float, record) -> tuple[Array, Array]:
    """``(ys, us)`` for estimation model ``name`` from ``record``.

    * ``nonlinear``: ``ys = (q_m^a, y_acc)``, ``us = tau_m^a``.
    * ``linear_dynamics``: ``ys = (q_m^a, y_acc)``, ``us = jerk_ref`` (needs the reference).
    * ``acceleration_input``: ``ys = q_m^a``, ``us = (tau_m^a, y_acc)``.
    * ``linear_acceleration_input``: ``ys = q_m^a``, ``us = (qdd_a^IN, tau_m^a - F_c)`` with
      the Coulomb friction ``F_c`` compensated at the measured motor speed.
    """
    if name not in MODEL_NAMES:
        raise ValueError(f"name must be one of {MODEL_NAMES}, got {name!r}")
    y = as_array("record.y", record.y, ndim=2)
    if y.shape[1] != 4:
        raise ValueError(f"record.y must have shape (N, 4), got {tuple(y.shape)}")
    u = as_array("record.u", record.u, shape=(y.shape[0], 2))
    if name == "nonlinear":
        return y, u
    if name == "linear_dynamics":
        jerk = getattr(record, "jerk_ref", None)
        if jerk is None:
            raise ValueError("record.jerk_ref is needed by the linear_dynamics model")
        return y, as_array("record.jerk_ref", jerk, shape=(y.shape[0], 2))
    if name == "acceleration_input":
        return y[:, 0:2], jnp.concatenate([u, y[:, 2:4]], axis=1)
    qdd_in = acceleration_input_signal(robot, Ts, y[:, 0:2], y[:, 2:4])
    tau = friction_compensated_torque(robot, Ts, y[:, 0:2], u)
    return y[:, 0:2], jnp.concatenate([qdd_in, tau], axis=1)


def tcp_from_states(robot: TwoLinkFlexible, states: Float[Array, "*N nx"]) -> Float[Array, "*N 2"]:
    """TCP ``(..., 2)`` of state estimates of any of the four models (``q_a`` is ``x[0:2]``)."""
    states = jnp.asarray(states)
    flat = states.reshape(-1, states.shape[-1])
    p = jax.vmap(lambda x: tcp(robot, x[0:2]))(flat)
    return p.reshape(states.shape[:-1] + (2,))


class TCPOutput(eqx.Module):
    """``states (..., nx) -> TCP (..., 2)`` as a pytree (the robot's arrays are leaves), for
    losses that compare the TCP with a known truth (:mod:`jaxfusion.tuning`)."""

    robot: TwoLinkFlexible

    def __call__(self, states):
        return tcp_from_states(self.robot, states)


def motor_angle_tcp(robot: TwoLinkFlexible, qm: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
    """The baseline: TCP from the (arm-side) motor angles through rigid kinematics."""
    return jax.vmap(lambda q: tcp(robot, q))(jnp.asarray(qm))
