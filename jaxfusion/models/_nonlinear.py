r"""Estimation model 1: the nonlinear flexible-joint model (DESIGN.md §4.1).

State ``x = (q_a, q_m^a, qd_a, qd_m^a)`` (8) [+ ``b_qm, b_acc`` (4)], input ``u = tau_m^a``
(2), measurement ``y = (q_m^a + b_qm, y_acc + b_acc)`` (4) with ``qdd_a`` from the arm
equation.  Transition: the continuous physics of :func:`jaxfusion.robot.state_derivative`
discretised with Euler forward (as in the seed) or RK4,

.. math:: x_{k+1} = f(x_k, u_k) + G(x_k) v_k, \qquad v = (w_a, w_m) \sim N(0, Q),

where ``w_a`` and ``w_m`` are torque disturbances on the arm and motor sides [N m], so
``G(x) = [0; T_s M_a(q_a)^{-1}, 0; 0, T_s M_m^{-1}]`` (state dependent, as the seed's
``g(x_k)``).

Discretisation (computed by :mod:`jaxfusion.models.discretisation`; asserted in
``tests/test_models.py``): at ``Ts = 0.5 ms`` Euler forward is stable for the default robot —
its stability limit is ``Ts ≈ 1.19 ms`` — but a 4× stiffer gearbox with half the damping moves
the limit to ``≈ 0.19 ms`` and Euler *diverges* at 0.5 ms although the physics is stable.
RK4 is stable up to ``≈ 10 ms`` and far more accurate: one step from a moving state differs
from a fine reference by ``1.6e-5`` (Euler) vs ``4.7e-10`` (RK4) in the largest state
component.  Euler stays the default because it is the seed's choice and the cheapest.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._checks import as_array
from .._linalg import columns_times_rows
from ..robot._accelerometer import accelerometer, accelerometer_and_jacobians
from ..robot.dynamics import (
    arm_acceleration,
    arm_acceleration_and_jacobian,
    mass_matrix_inverse,
    state_derivative,
    state_derivative_and_jacobian,
    static_state,
)
from ..robot.params import TwoLinkFlexible
from ..ssm import NonlinearGaussianSSM
from . import _common as C

N_CORE = 8
_N_ANGLES = 4  # q_a, q_m^a: the states no noise enters directly (zero rows of G)


class NonlinearModel(eqx.Module):
    """Callables of model 1; ``robot`` is a pytree leaf (differentiable)."""

    robot: TwoLinkFlexible
    Ts: float = eqx.field(static=True)
    method: str = eqx.field(static=True, default="euler")
    substeps: int = eqx.field(static=True, default=1)
    bias: bool = eqx.field(static=True, default=False)

    def f(self, x, u):
        """``x_{k+1} = disc(xdot)`` with the bias states carried unchanged."""
        fc = lambda xc, uc: state_derivative(self.robot, xc, uc)
        xn = C.discretise(self.method, fc, x[:N_CORE], u, self.Ts, self.substeps)
        return C.with_bias_transition(xn, x, N_CORE, self.bias)

    def h(self, x, u):
        """``(q_m^a + b_qm, y_acc(q_a, qd_a, qdd_a) + b_acc)``."""
        r = self.robot
        qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
        b_qm, b_acc = C.split_bias(x, N_CORE, self.bias)
        qdda = arm_acceleration(r, qa, qm, qda, qdm)
        return jnp.concatenate([qm + b_qm, accelerometer(r, qa, qda, qdda) + b_acc])

    # -- structure-aware Jacobians (used by the EKF/EKS through ``value_and_jacobian``) ------
    def f_and_jacobian(self, x, u):
        """``(f(x, u), df/dx)``.

        Euler: ``x_{j+1} = x_j + h xdot(x_j)`` has Jacobian ``I + h A(x_j)`` with the block
        structure of :func:`~jaxfusion.robot.dynamics.state_derivative_and_jacobian` (2-wide
        autodiff of the pieces, closed-form 2×2 solves), chained over the sub-steps; the bias
        states are carried with an identity block.  RK4: one forward-mode pass (``jacfwd``).
        """
        nx = x.shape[0]
        if self.method != "euler":
            both = lambda z: (lambda v: (v, v))(self.f(z, u))
            F, xn = jax.jacfwd(both, has_aux=True)(x)
            return xn, F
        hstep = self.Ts / self.substeps
        xc = x[:N_CORE]
        Fc = None
        for _ in range(self.substeps):
            xdot, A = state_derivative_and_jacobian(self.robot, xc, u)
            Fj = jnp.eye(N_CORE, dtype=x.dtype) + hstep * A
            Fc = Fj if Fc is None else jnp.matmul(Fj, Fc, precision=jax.lax.Precision.HIGHEST)
            xc = xc + hstep * xdot
        xn = C.with_bias_transition(xc, x, N_CORE, self.bias)
        if not self.bias:
            return xn, Fc
        return xn, C.blockdiag(Fc, jnp.eye(nx - N_CORE, dtype=x.dtype))

    def h_and_jacobian(self, x, u):
        """``(h(x, u), dh/dx)``: the motor-angle rows select ``q_m^a`` (and ``b_qm``); the
        accelerometer rows are ``dy/d(q_a, qd_a)`` plus ``dy/dqdd_a`` times
        ``d qdd_a / dx`` (:func:`~jaxfusion.robot.dynamics.arm_acceleration_and_jacobian`),
        all 2×2 pieces; ``qdd_a`` and ``M_a`` are computed once for the value and the Jacobian.
        """
        r = self.robot
        dt = x.dtype
        nx = x.shape[0]
        qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
        b_qm, b_acc = C.split_bias(x, N_CORE, self.bias)
        qdda, Ja = arm_acceleration_and_jacobian(r, qa, qm, qda, qdm)
        yacc, (dy_dq, dy_dw, dy_da) = accelerometer_and_jacobians(r, qa, qda, qdda)
        z = jnp.zeros((2, 2), dt)
        direct = jnp.concatenate([dy_dq, z, dy_dw, z], axis=1)
        H_acc = (direct + columns_times_rows(dy_da, Ja)).astype(dt)
        eye = jnp.eye(2, dtype=dt)
        H_qm = jnp.concatenate([z, eye, z, z], axis=1)
        if self.bias:
            zb = jnp.zeros((2, 2), dt)
            H_qm = jnp.concatenate([H_qm, eye, zb], axis=1)
            H_acc = jnp.concatenate([H_acc, zb, eye], axis=1)
        H = jnp.concatenate([H_qm, H_acc], axis=0)
        assert H.shape == (4, nx)
        return jnp.concatenate([qm + b_qm, yacc + b_acc]), H

    def G(self, x):
        """Noise map ``(nx, nv)``: torque disturbances into the velocities."""
        dt = x.dtype
        # Built by concatenation, not scatters: see _xla.one_kernel.
        Gc = C.velocity_noise_map(
            self.Ts * mass_matrix_inverse(self.robot, x[0:2]),
            jnp.diag(self.Ts / self.robot.motor_inertia),
        ).astype(dt)
        if not self.bias:
            return Gc
        return C.blockdiag(Gc, jnp.eye(C.N_BIAS, dtype=dt))

    def G_process_cov(self, x, Qs):
        """``G(x) Qs G(x)^T`` ``(nx, nx)`` for any ``Qs (nv, nv)``, from the structure of ``G``:
        zero angle rows, ``T_s M_a(q_a)^{-1}`` into the arm velocities, the constant diagonal
        ``T_s / (eta^2 J_m)`` into the motor velocities, the identity into the bias states —
        only the products of non-zero entries, by :func:`~jaxfusion.models._common.
        sparse_congruence` (the filters' process covariance; under ``vmap`` this does less
        work than products of the velocity rows of ``G`` or of the full ``(nx, nv)`` map)."""
        a = self.Ts * mass_matrix_inverse(self.robot, x[0:2])
        dm = self.Ts / self.robot.motor_inertia
        nv = Qs.shape[0]
        rows = [[None] * nv for _ in range(_N_ANGLES)]
        rows += [[a[i, 0], a[i, 1]] + [None] * (nv - 2) for i in range(2)]
        rows += [[None] * (2 + i) + [dm[i]] + [None] * (nv - 3 - i) for i in range(2)]
        for b in range(x.shape[0] - N_CORE):  # bias states: identity
            rows.append([None] * (4 + b) + [1.0] + [None] * (nv - 5 - b))
        return C.sparse_congruence(rows, Qs, x.dtype)


def nonlinear(
    robot: TwoLinkFlexible,
    Ts: float,
    bias: bool = False,
    *,
    method: str = "euler",
    substeps: int = 1,
    qa0=(0.0, 0.0),
    torque_std=(30.0, 10.0, 30.0, 10.0),
    qm_std: float = C.QM_STD,
    acc_std: float = C.ACC_STD,
) -> NonlinearGaussianSSM:
    """Build estimation model 1 as a :class:`~jaxfusion.NonlinearGaussianSSM`.

    Args:
        robot: the (nominal) robot parameters.
        Ts: sample time [s], ``> 0``.
        bias: add the four bias states (random walks) after the eight physical states.
        method: ``"euler"`` (the seed's, default) or ``"rk4"``.
        substeps: integration sub-steps per sample.
        qa0: arm angles ``(2,)`` of the prior mean; the prior is the static equilibrium there.
        torque_std: std of ``v = (w_a1, w_a2, w_m1, w_m2)`` [N m] (``Q = diag(std^2)``).
        qm_std, acc_std: measurement noise std (``R`` diagonal).

    Returns:
        The model; replace ``Q``, ``R``, ``m0``, ``P0`` with ``eqx.tree_at``.
    """
    C.check_common(Ts, method, ("euler", "rk4"), substeps)
    qa0 = as_array("qa0", qa0, shape=(2,)).astype(robot.l.dtype)
    torque_std = as_array("torque_std", torque_std, shape=(4,))
    dt = robot.l.dtype
    mod = NonlinearModel(robot, float(Ts), method, int(substeps), bool(bias))
    m0 = static_state(robot, qa0)
    P0 = C.diag_sq(1e-3, 1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2, 1e-2, dtype=dt)
    Q = jnp.diag(torque_std.astype(dt) ** 2)
    _, Q, m0, P0 = C.augment_noise(None, Q, m0, P0, bias)  # G is the model's method
    R = C.diag_sq(qm_std, qm_std, acc_std, acc_std, dtype=dt)
    return NonlinearGaussianSSM(
        C.WithJacobian(mod, "f"), C.WithJacobian(mod, "h"), Q, R, m0, P0, G=C.NoiseMap(mod)
    )
