r"""The closed-loop simulator: true robot + controller + sensors, one ``lax.scan``.

For ``k = 0 .. N-1`` (the time indexing of :class:`jaxfusion.NonlinearGaussianSSM`):

1. sample the sensors at ``t_k``: ``q_m^a + b_q + e_q`` and
   ``y_acc(q_a, qd_a, qdd_a) + e_acc`` with ``qdd_a`` from the arm equation at ``x_k``;
2. the controller turns the measured motor angles into the torque ``u_k``;
3. the true robot is integrated over ``[t_k, t_k + Ts)`` with RK4 at ``substeps`` sub-steps,
   holding ``u_k + w_k`` (zero-order hold; ``w_k`` a white torque disturbance).

The simulator is a pure function of (scenario, trajectory, key): ``jit``, ``vmap`` over keys
and ``grad`` with respect to robot parameters all work.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import check_positive
from .._types import Array, Float, PRNGKeyArray
from ..robot._accelerometer import accelerometer
from ..robot.dynamics import arm_acceleration, state_derivative, static_state
from ..robot.kinematics import tcp
from ..ssm import rk4
from .controller import PIDGains, default_gains, feedforward, pid_init, pid_step
from .scenarios import Scenario
from .trajectory import Trajectory


class SimLog(eqx.Module):
    """A simulated record of ``N`` samples.

    Attributes:
        t: ``(N,)`` [s].
        u: ``(N, 2)`` commanded arm-side motor torque ``tau_m^a`` (what the estimator sees).
        y: ``(N, 4)`` measurements ``(q_m^a (2), y_acc (2))`` with noise and bias.
        x: ``(N, 8)`` true state ``(q_a, q_m^a, qd_a, qd_m^a)`` at ``t_k``.
        qdda: ``(N, 2)`` true arm acceleration at ``t_k``.
        tcp: ``(N, 2)`` true TCP [m].
        tcp_ref: ``(N, 2)`` TCP reference [m].
        qa_ref: ``(N, 2)`` arm reference.
        jerk_ref: ``(N, 2)`` arm reference jerk (model 2's input).
        eval_mask: ``(N,)`` evaluation part of the path.
        Ts: sample time [s].
    """

    t: Float[Array, " N"]
    u: Float[Array, "N 2"]
    y: Float[Array, "N 4"]
    x: Float[Array, "N 8"]
    qdda: Float[Array, "N 2"]
    tcp: Float[Array, "N 2"]
    tcp_ref: Float[Array, "N 2"]
    qa_ref: Float[Array, "N 2"]
    jerk_ref: Float[Array, "N 2"]
    eval_mask: Array
    Ts: float = eqx.field(static=True)


initial_state = static_state  # the true robot starts at rest at the first reference point


def simulate(
    scenario: Scenario,
    traj: Trajectory,
    key: PRNGKeyArray,
    gains: PIDGains | None = None,
) -> SimLog:
    """Simulate the closed loop of ``scenario`` along ``traj``.

    Args:
        scenario: true robot, nominal robot (used by the controller's feedforward), noise.
        traj: reference trajectory; its ``Ts`` must equal ``scenario.Ts``.
        key: PRNG key for the sensor noise and the torque disturbance.
        gains: PID gains (default :func:`default_gains` of the nominal robot).

    Returns:
        :class:`SimLog`.
    """
    check_positive("scenario.Ts", scenario.Ts)
    if abs(traj.Ts - scenario.Ts) > 1e-12:
        raise ValueError(f"traj.Ts ({traj.Ts}) must equal scenario.Ts ({scenario.Ts})")
    if int(scenario.substeps) < 1:
        raise ValueError(f"scenario.substeps must be >= 1, got {scenario.substeps}")
    true, nom, noise, Ts = scenario.true, scenario.nominal, scenario.noise, scenario.Ts
    gains = default_gains(nom) if gains is None else gains
    ff = feedforward(nom, traj)
    N = traj.t.shape[0]
    dtype = traj.qa.dtype
    k_y, k_w = jax.random.split(key)
    e_y = jax.random.normal(k_y, (N, 4), dtype=dtype) * jnp.concatenate(
        [noise.qm_std, noise.acc_std]
    )
    w = jax.random.normal(k_w, (N, 2), dtype=dtype) * noise.torque_std

    x0 = initial_state(true, traj.qa[0])
    fc = lambda x, u: state_derivative(true, x, u)

    def measure(x):
        qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
        qdda = arm_acceleration(true, qa, qm, qda, qdm)
        return jnp.concatenate([qm + noise.qm_bias, accelerometer(true, qa, qda, qdda)]), qdda

    def step(carry, inp):
        x, pid = carry
        ey, wk, qm_r, qdm_r, tau_ff = inp
        y_clean, qdda = measure(x)
        y = y_clean + ey
        pid, u = pid_step(gains, Ts, pid, y[0:2], qm_r, qdm_r, tau_ff)
        x_next = rk4(fc, x, u + wk, Ts, scenario.substeps)
        return (x_next, pid), (u, y, x, qdda, tcp(true, x[0:2]))

    pid0 = pid_init(x0[2:4] + noise.qm_bias)
    _, (u, y, x, qdda, p) = jax.lax.scan(step, (x0, pid0), (e_y, w, ff.qm, ff.qdm, ff.tau))
    return SimLog(
        t=traj.t,
        u=u,
        y=y,
        x=x,
        qdda=qdda,
        tcp=p,
        tcp_ref=traj.tcp,
        qa_ref=traj.qa,
        jerk_ref=traj.qddda,
        eval_mask=traj.eval_mask,
        Ts=Ts,
    )


_simulate_jit = jax.jit(simulate)


def simulate_jit(scenario: Scenario, traj, key: PRNGKeyArray) -> SimLog:
    """``jax.jit(simulate)``, compiled once per scenario structure and trajectory length.

    The scenario's ``name`` (a static field, unused by the simulation) is blanked before the
    call, so scenarios that differ only in their values (SIM1, SIM2, SIM3) share one
    compilation instead of one each.
    """
    return _simulate_jit(dataclasses.replace(scenario, name=""), traj, key)


def still_record(
    scenario: Scenario, key: PRNGKeyArray, duration: float = 2.0, qa=(1.2, -1.5)
) -> SimLog:
    """A still-robot record (the controller holds ``qa``): for estimating ``R`` from data."""
    from .trajectory import hold_trajectory

    traj = hold_trajectory(scenario.nominal, scenario.Ts, jnp.asarray(qa, dtype=float), duration)
    return simulate_jit(scenario, traj, key)
