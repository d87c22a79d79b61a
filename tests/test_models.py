"""Estimation models 1–4 (DESIGN.md §4), their data helpers and the discretisation analysis,
each checked against something independent: scipy (``solve_ivp``, ``expm``, ``quad_vec``),
closed forms written out here, finite differences, and the physics of the robot model."""

from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import jaxfusion.models as M
import jaxfusion.robot as R
from jaxfusion.filters import ekf
from jaxfusion.models import discretisation as D
from jaxfusion.sim import Path, get_scenario, make_trajectory, simulate

TS = 5e-4
ROBOT = R.TwoLinkFlexible()
QA = np.array([1.2, -1.5])  # mid-workspace
QDA = np.array([0.4, -0.7])
QDM = np.array([0.43, -0.66])
TAU = np.array([900.0, -250.0])

# name: (nx, ny, nv, nu) without bias states (DESIGN.md §4); bias adds 4 states and 4 noises.
SIZES = {
    "nonlinear": (8, 4, 4, 2),
    "linear_dynamics": (6, 4, 2, 2),
    "acceleration_input": (8, 2, 4, 4),
    "linear_acceleration_input": (8, 2, 4, 4),
}


def moving_state(robot=ROBOT, qa=QA, extra_deflection=(2e-4, -1e-4)):
    """A moving flexible state ``(q_a, q_m^a, qd_a, qd_m^a)`` near the static deflection."""
    x = np.array(R.static_state(robot, jnp.asarray(qa)))
    x[2:4] += np.asarray(extra_deflection)
    x[4:6] = QDA
    x[6:8] = QDM
    return jnp.asarray(x)


def jit(fn):
    """``jax.jit`` of any callable (bound methods of models included); eager dispatch of the
    robot functions is slow."""
    return jax.jit(lambda *a: fn(*a))


def jac(fn, *args, argnum=0):
    return np.asarray(jit(jax.jacfwd(lambda *a: fn(*a), argnums=argnum))(*args))


# ---------------------------------------------------------------------------------------
# Independent closed forms (written from DESIGN.md §2–§3, not from the library)
# ---------------------------------------------------------------------------------------
def np_rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def np_tcp(robot, q):
    l1, l2 = np.asarray(robot.l)
    q = np.asarray(q)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([l1 * np.cos(q1) + l2 * np.cos(q12), l1 * np.sin(q1) + l2 * np.sin(q12)], -1)


def np_sensor_point(robot, q):
    l1 = float(robot.l[0])
    return l1 * np.array([np.cos(q[0]), np.sin(q[0])]) + np_rot(q[0] + q[1]) @ np.asarray(
        robot.acc_pos
    )


def np_accelerometer(robot, qa, qda, qdda, h=2e-4):
    """Proper acceleration of the sensor point in sensor axes, by a central second difference
    in time along ``q(t) = qa + qda t + qdda t^2 / 2`` (exact second derivative at t = 0)."""
    qa, qda, qdda = (np.asarray(v, dtype=float) for v in (qa, qda, qdda))
    q = lambda t: qa + qda * t + 0.5 * qdda * t**2
    p = [np_sensor_point(robot, q(t)) for t in (-2 * h, -h, 0.0, h, 2 * h)]
    # fourth-order central second difference
    rhodd = (-p[0] + 16 * p[1] - 30 * p[2] + 16 * p[3] - p[4]) / (12 * h**2)
    Rbs = np_rot(qa[0] + qa[1] + float(robot.acc_angle)).T
    return Rbs @ (rhodd + np.array([0.0, float(robot.g)])) + np.asarray(robot.acc_bias)


def np_arm_acceleration(robot, x):
    """``qdd_a`` from the arm equation, solved with numpy."""
    x = np.asarray(x)
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    dl = qa - qm
    T = np.asarray(robot.k) * dl + np.asarray(robot.k3) * dl**3
    Dm = np.asarray(robot.d) * (qda - qdm)
    Ma = np.asarray(R.mass_matrix(robot, qa))
    rhs = -(np.asarray(R.coriolis(robot, qa, qda)) + np.asarray(R.gravity(robot, qa)) + T + Dm)
    return np.linalg.solve(Ma, rhs)


def np_motor_acceleration(robot, x, tau):
    x = np.asarray(x)
    qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
    dl = qa - qm
    T = np.asarray(robot.k) * dl + np.asarray(robot.k3) * dl**3
    Dm = np.asarray(robot.d) * (qda - qdm)
    Fr = np.asarray(robot.fv) * qdm + np.asarray(robot.fc) * np.tanh(qdm / np.asarray(robot.fc_eps))
    return (np.asarray(tau) + T + Dm - Fr) / (np.asarray(robot.eta) ** 2 * np.asarray(robot.Jm))


def affine_parts(model, x, u):
    """``(df/dx, df/du)`` of a model's transition (exact for the affine models 2 and 4)."""
    return jac(model.f, x, u, argnum=0), jac(model.f, x, u, argnum=1)


# ---------------------------------------------------------------------------------------
# A short SIM1 record (two moves) shared by the data and filter tests
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim1():
    sc = get_scenario("SIM1")
    c = np.array([1.6, 0.6])
    pts = c + np.array([[-0.10, 0.08], [0.08, 0.10], [0.10, -0.06]])
    path = Path(points=pts, speed=0.6, t_before=0.05, t_after=0.1)
    traj = make_trajectory(sc.nominal, sc.Ts, path)
    log = simulate(sc, traj, jax.random.PRNGKey(0))
    return SimpleNamespace(sc=sc, traj=traj, log=log)


# ---------------------------------------------------------------------------------------
# Shapes, state order, default covariances
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", M.MODEL_NAMES)
@pytest.mark.parametrize("bias", [False, True])
def test_sizes_shapes_and_default_covariances(name, bias):
    nx, ny, nv, nu = SIZES[name]
    if bias:
        nx, nv = nx + 4, nv + 4
    model = M.BUILDERS[name](ROBOT, TS, bias=bias, qa0=QA)
    assert (model.nx, model.ny, model.nv) == (nx, ny, nv)
    x, u = model.m0, jnp.ones(nu)
    assert jax.eval_shape(model.f, x, u).shape == (nx,)
    assert jax.eval_shape(model.h, x, u).shape == (ny,)
    assert jax.eval_shape(model.noise_map, x).shape == (nx, nv)
    assert model.P0.shape == (nx, nx) and model.R.shape == (ny, ny)
    for C in (model.Q, model.R, model.P0):
        C = np.asarray(C)
        np.testing.assert_array_equal(C, C.T)
        assert np.linalg.eigvalsh(C).min() > 0
    # q_a first: the prior mean sits at qa0 ...
    np.testing.assert_allclose(model.m0[0:2], QA)
    if bias:
        # ... and the bias states are last and start at zero.
        np.testing.assert_array_equal(model.m0[-4:], 0.0)


@pytest.mark.parametrize("name", M.MODEL_NAMES)
def test_bias_states_are_last_and_enter_the_measurement(name):
    """Setting the last four states to ``b`` shifts the motor-angle measurement by ``b[0:2]``
    (and, for model 1 and 2, the accelerometer by ``b[2:4]``); the bias is a random walk."""
    nu = SIZES[name][3]
    m_plain = M.BUILDERS[name](ROBOT, TS, qa0=QA)
    m_bias = M.BUILDERS[name](ROBOT, TS, bias=True, qa0=QA)
    x = m_plain.m0 + 1e-3
    u = jnp.full(nu, 0.5)
    b = jnp.array([1e-4, -2e-4, 0.3, -0.2])
    xb = jnp.concatenate([x, b])
    shift = b if SIZES[name][1] == 4 else b[0:2]
    hb, h = jit(m_bias.h)(xb, u), jit(m_plain.h)(x, u)
    np.testing.assert_allclose(hb, h + shift, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(jit(m_bias.f)(xb, u)[-4:], b)
    # noise of the bias states enters only there, with an identity map
    G = np.asarray(m_bias.noise_map(xb))
    np.testing.assert_array_equal(G[-4:, -4:], np.eye(4))
    np.testing.assert_array_equal(G[:-4, -4:], 0.0)
    np.testing.assert_array_equal(G[-4:, :-4], 0.0)


# ---------------------------------------------------------------------------------------
# Model 1
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ivp_step():
    """One Ts from the moving state, integrated by scipy (DOP853, rtol 1e-10)."""
    fc = jax.jit(lambda x, u: R.state_derivative(ROBOT, x, u))
    x0 = moving_state()
    sol = scipy.integrate.solve_ivp(
        lambda t, x: np.asarray(fc(jnp.asarray(x), jnp.asarray(TAU))),
        (0.0, TS),
        np.asarray(x0),
        method="DOP853",
        rtol=1e-10,
        atol=1e-13,
    )
    assert sol.success
    return x0, sol.y[:, -1]


def test_model1_rk4_equals_fine_integration(ivp_step):
    x0, ref = ivp_step
    u = jnp.asarray(TAU)
    scale = np.abs(ref - np.asarray(x0)).max()  # the largest change over one sample
    err = {}
    for sub in (1, 2, 8):
        xn = np.asarray(M.nonlinear(ROBOT, TS, method="rk4", substeps=sub).f(x0, u))
        err[sub] = np.abs(xn - ref).max()
    assert err[8] < 1e-9 * scale
    assert 10 < err[1] / err[2] < 25  # fourth order: halving the step divides the error by 16
    # the default (Euler) is first order: its one-step error is far larger (documented 1.6e-5)
    xe = np.asarray(M.nonlinear(ROBOT, TS).f(x0, u))
    err_e = np.abs(xe - ref).max()
    assert 1e-6 < err_e < 1e-3
    # discretisation.one_step_error measures exactly these one-step errors
    assert D.one_step_error(ROBOT, TS, "euler", x0, u) == pytest.approx(err_e, rel=1e-3)
    err_rk = D.one_step_error(ROBOT, TS, "rk4", x0, u)
    assert err_rk == pytest.approx(err[1], rel=1e-2)
    assert err_rk < 1e-3 * err_e


def test_model1_euler_is_one_forward_step():
    x0 = moving_state()
    model = M.nonlinear(ROBOT, TS)
    xdot = np.concatenate(
        [x0[4:6], x0[6:8], np_arm_acceleration(ROBOT, x0), np_motor_acceleration(ROBOT, x0, TAU)]
    )
    np.testing.assert_allclose(model.f(x0, jnp.asarray(TAU)), x0 + TS * xdot, rtol=1e-12)


def test_model1_measurement():
    x0 = moving_state()
    qdda = np_arm_acceleration(ROBOT, x0)
    want = np.concatenate([x0[2:4], np_accelerometer(ROBOT, x0[0:2], x0[4:6], qdda)])
    model = M.nonlinear(ROBOT, TS)
    np.testing.assert_allclose(model.h(x0, jnp.asarray(TAU)), want, rtol=1e-7, atol=1e-8)
    assert np.abs(qdda).max() > 1.0  # not a trivial check: the arm accelerates
    b = np.array([3e-4, -1e-4, 0.2, 0.1])
    mb = M.nonlinear(ROBOT, TS, bias=True)
    np.testing.assert_allclose(
        mb.h(jnp.concatenate([x0, jnp.asarray(b)]), jnp.asarray(TAU)),
        want + b,
        rtol=1e-7,
        atol=1e-8,
    )


def test_model1_noise_map_is_torque_disturbance():
    """``G(x) v`` equals ``Ts`` times the velocity change that the torques ``v`` cause."""
    x0 = moving_state()
    model = M.nonlinear(ROBOT, TS)
    G = np.asarray(model.noise_map(x0))
    assert G.shape == (8, 4)
    w_a = np.array([40.0, -15.0])
    w_m = np.array([-25.0, 12.0])
    v = np.concatenate([w_a, w_m])
    dx = G @ v
    # motor side: the extra motor torque in the motor equation
    sd = lambda tau: np.asarray(R.state_derivative(ROBOT, x0, jnp.asarray(tau)))
    np.testing.assert_allclose(dx[6:8], TS * (sd(TAU + w_m) - sd(TAU))[6:8], rtol=1e-9)
    # arm side: M_a^{-1} times the arm torque
    Ma = np.asarray(R.mass_matrix(ROBOT, x0[0:2]))
    np.testing.assert_allclose(dx[4:6], TS * np.linalg.solve(Ma, w_a), rtol=1e-12)
    np.testing.assert_array_equal(dx[0:4], 0.0)
    # and an arm torque does not move the motor, nor a motor torque the arm
    np.testing.assert_array_equal(G[6:8, 0:2], 0.0)
    np.testing.assert_array_equal(G[4:6, 2:4], 0.0)


@pytest.mark.parametrize("bias", [False, True])
def test_model1_structured_process_covariance(bias):
    """``G.process_cov`` (the non-zero block only) equals the dense ``G Q G^T`` for any
    ``Q``, cross terms included, and the filters' ``process_cov`` takes it."""
    from jaxfusion.filters._core import process_cov

    model = M.nonlinear(ROBOT, TS, bias=bias)
    nx, nv = model.nx, model.nv
    x = jnp.concatenate([moving_state(), 1e-3 * jnp.arange(nx - 8.0)])
    A = np.random.default_rng(3).standard_normal((nv, nv))
    Q = jnp.asarray(A @ A.T + nv * np.eye(nv))
    G = np.asarray(model.noise_map(x))
    dense = G @ np.asarray(Q) @ G.T
    fast = np.asarray(model.G.process_cov(x, Q))
    assert fast.shape == (nx, nx)
    np.testing.assert_allclose(fast, dense, rtol=1e-13, atol=1e-13 * np.abs(dense).max())
    np.testing.assert_array_equal(fast[:4], 0.0)
    np.testing.assert_array_equal(fast, fast.T)  # built symmetric (sparse_congruence)
    got = np.asarray(process_cov(model.G, x, Q, 0.7))
    np.testing.assert_allclose(got, 0.7 * dense, rtol=1e-13, atol=1e-13 * np.abs(dense).max())


def test_process_cov_uses_a_process_cov_hook_and_falls_back_to_the_product():
    from jaxfusion.filters._core import process_cov

    x, Q = jnp.ones(3), jnp.diag(jnp.array([1.0, 2.0]))
    Gm = jnp.array([[1.0, 0.0], [0.5, 1.0], [0.0, 2.0]])

    class Hooked:
        def __call__(self, x):
            return Gm

        def process_cov(self, x, Qs):
            return jnp.full((3, 3), jnp.sum(Qs))  # a sentinel, not G Q G^T

    np.testing.assert_array_equal(process_cov(Hooked(), x, Q, 2.0), jnp.full((3, 3), 6.0))
    np.testing.assert_allclose(process_cov(lambda x: Gm, x, Q, 2.0), 2.0 * Gm @ Q @ Gm.T)
    np.testing.assert_array_equal(process_cov(None, x, Q, 2.0), 2.0 * Q)

    class WrongShape(Hooked):
        def process_cov(self, x, Qs):
            return Qs  # (nv, nv), not (nx, nx)

    with pytest.raises(ValueError, match=r"G.process_cov must return shape \(3, 3\)"):
        process_cov(WrongShape(), x, Q)


def test_ekf_and_eks_with_the_hook_equal_a_plain_noise_map(sim1):
    log = sim1.log
    ys, us = log.y[:300], log.u[:300]
    model = M.nonlinear(ROBOT, TS, qa0=log.x[0, 0:2])
    plain = eqx.tree_at(lambda m: m.G, model, lambda x, mod=model.G.model: mod.G(x))
    assert not hasattr(plain.G, "process_cov")
    from jaxfusion.filters import eks

    a, b = eks(model, ys, us), eks(plain, ys, us)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-10, atol=1e-14)
    fa, fb = ekf(model, ys, us), ekf(plain, ys, us)
    np.testing.assert_allclose(fa.filtered_covs, fb.filtered_covs, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(fa.log_likelihood, fb.log_likelihood, rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Model 2
# ---------------------------------------------------------------------------------------
def test_model2_transition_is_exact_zoh_of_triple_integrator():
    I, Z = np.eye(2), np.zeros((2, 2))
    A = np.block([[Z, I, Z], [Z, Z, I], [Z, Z, Z]])
    B = np.vstack([Z, Z, I])
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((2, 8))]]) * TS)
    F_ref, Gu_ref = E[:6, :6], E[:6, 6:]
    model = M.linear_dynamics(ROBOT, TS)
    x = jnp.asarray(np.r_[QA, QDA, 2.0, -3.0])
    F, Gu = affine_parts(model, x, jnp.array([30.0, -10.0]))
    np.testing.assert_allclose(F, F_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Gu, Gu_ref, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(model.noise_map(x), Gu_ref, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(model.f(x, jnp.zeros(2)), F_ref @ np.asarray(x), rtol=1e-12)
    F2, G2 = M.triple_integrator(TS)
    np.testing.assert_allclose(F2, F_ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(G2, Gu_ref, rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("bias", [False, True])
def test_model2_transition_jacobian_equals_jacfwd(bias):
    model = M.linear_dynamics(ROBOT, TS, bias=bias)
    rng = np.random.default_rng(2)
    x, u = jnp.asarray(rng.normal(size=model.nx)), jnp.asarray(rng.normal(size=2))
    value, J = model.f.value_and_jacobian(x, u)
    np.testing.assert_allclose(value, model.f(x, u), rtol=0, atol=0)
    np.testing.assert_allclose(J, jax.jacfwd(model.f)(x, u), rtol=1e-15, atol=1e-18)
    assert model.f.__self__.F.shape == (6, 6)


def test_model2_motor_angle_is_arm_angle_plus_transmitting_deflection():
    qdda = np.array([2.5, -4.0])
    x = jnp.asarray(np.r_[QA, QDA, qdda])
    model = M.linear_dynamics(ROBOT, TS)
    y = np.asarray(model.h(x, jnp.zeros(2)))
    delta = y[0:2] - QA
    Ma = np.asarray(R.mass_matrix(ROBOT, QA))
    torque = Ma @ qdda + np.asarray(R.coriolis(ROBOT, QA, QDA)) + np.asarray(R.gravity(ROBOT, QA))
    np.testing.assert_allclose(R.spring(ROBOT, jnp.asarray(delta)), torque, rtol=1e-10)
    # the cubic spring matters: the linear K^{-1} would be off by more than the tolerance
    lin = torque / np.asarray(ROBOT.k)
    assert np.abs(lin - delta).max() > 1e-8
    np.testing.assert_allclose(y[2:4], np_accelerometer(ROBOT, QA, QDA, qdda), rtol=1e-7, atol=1e-8)
    # at rest the motor angle is that of the static equilibrium
    y0 = model.h(jnp.asarray(np.r_[QA, 0, 0, 0, 0.0]), jnp.zeros(2))
    np.testing.assert_allclose(y0[0:2], R.static_state(ROBOT, jnp.asarray(QA))[2:4], rtol=1e-12)


# ---------------------------------------------------------------------------------------
# Model 3
# ---------------------------------------------------------------------------------------
def test_model3_acceleration_from_accelerometer_round_trip():
    robot = ROBOT.replace(acc_angle=0.1, acc_bias=jnp.array([0.2, -0.1]))
    rng = np.random.default_rng(0)
    acc = jax.jit(R.accelerometer)
    solve = jax.jit(R.arm_acceleration_from_accelerometer)
    sjac = jax.jit(R.sensor_jacobian)
    n_ok = 0
    for _ in range(40):
        qa = rng.uniform(-np.pi, np.pi, 2)
        J = np.asarray(sjac(robot, jnp.asarray(qa)))
        if abs(np.linalg.det(J)) < 0.2:  # near the singular line through joint 1
            continue
        qda, qdd = rng.normal(0, 1, 2), rng.normal(0, 5, 2)
        y = acc(robot, jnp.asarray(qa), jnp.asarray(qda), jnp.asarray(qdd))
        # the reading is the independent one
        np.testing.assert_allclose(y, np_accelerometer(robot, qa, qda, qdd), rtol=1e-7, atol=1e-7)
        back = solve(robot, jnp.asarray(qa), jnp.asarray(qda), y)
        np.testing.assert_allclose(back, qdd, rtol=1e-9, atol=1e-9)
        n_ok += 1
    assert n_ok >= 25


def test_model3_transition_and_measurement():
    x0 = moving_state()
    qdd = np.array([1.5, -2.5])
    y_acc = np_accelerometer(ROBOT, x0[0:2], x0[4:6], qdd)
    u = jnp.asarray(np.r_[TAU, y_acc])
    model = M.acceleration_input(ROBOT, TS)
    xn = np.asarray(model.f(x0, u))
    x = np.asarray(x0)
    np.testing.assert_allclose(xn[0:4], x[0:4] + TS * x[4:8], rtol=1e-13)
    np.testing.assert_allclose(xn[4:6], x[4:6] + TS * qdd, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(
        xn[6:8], x[6:8] + TS * np_motor_acceleration(ROBOT, x, TAU), rtol=1e-11
    )
    np.testing.assert_array_equal(model.h(x0, u), x0[2:4])
    # with bias states the accelerometer bias is removed before solving
    b = np.array([1e-4, 2e-4, 0.3, -0.4])
    mb = M.acceleration_input(ROBOT, TS, bias=True)
    ub = jnp.asarray(np.r_[TAU, y_acc + b[2:4]])
    xbn = mb.f(jnp.concatenate([x0, jnp.asarray(b)]), ub)
    np.testing.assert_allclose(xbn[:8], xn, rtol=1e-9, atol=1e-12)
    # noise: arm-acceleration error and motor torque into the velocities
    G = np.asarray(model.noise_map(x0))
    np.testing.assert_allclose(G[4:6, 0:2], TS * np.eye(2))
    np.testing.assert_allclose(
        G[6:8, 2:4], np.diag(TS / (np.asarray(ROBOT.eta) ** 2 * np.asarray(ROBOT.Jm)))
    )


# ---------------------------------------------------------------------------------------
# Model 4
# ---------------------------------------------------------------------------------------
def test_model4_continuous_matrices_are_the_linear_motor_equation():
    A, B = (np.asarray(m) for m in M.continuous_matrices(ROBOT))
    lin = ROBOT.replace(k3=jnp.zeros(2), fc=jnp.zeros(2))
    x0 = moving_state(lin)
    Jx = jac(lambda x: R.state_derivative(lin, x, jnp.asarray(TAU)), x0)
    Ju = jac(lambda u: R.state_derivative(lin, x0, u), jnp.asarray(TAU))
    # kinematic rows and the motor rows equal the flexible model's Jacobian
    np.testing.assert_allclose(A[0:4], Jx[0:4], rtol=1e-12)
    np.testing.assert_allclose(A[6:8], Jx[6:8], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(B[6:8, 2:4], Ju[6:8], rtol=1e-12)
    # the arm acceleration is the input
    np.testing.assert_array_equal(A[4:6], 0.0)
    np.testing.assert_array_equal(B[4:6], np.hstack([np.eye(2), np.zeros((2, 2))]))
    np.testing.assert_array_equal(B[0:4], 0.0)
    np.testing.assert_array_equal(B[6:8, 0:2], 0.0)
    # and the linear model reproduces the motor acceleration of the (linear) flexible model
    xdot = R.state_derivative(lin, x0, jnp.asarray(TAU))
    u = np.r_[np.asarray(xdot[4:6]), TAU]
    np.testing.assert_allclose(A @ np.asarray(x0) + B @ u, xdot, rtol=1e-9, atol=1e-9)


def test_model4_exact_and_euler_discretisation():
    A, B = (np.asarray(m) for m in M.continuous_matrices(ROBOT))
    F_ref = scipy.linalg.expm(A * TS)
    Gu_ref, _ = scipy.integrate.quad_vec(
        lambda s: scipy.linalg.expm(A * s) @ B, 0.0, TS, epsabs=1e-14, epsrel=1e-12
    )
    x0, u0 = moving_state(), jnp.asarray(np.r_[1.0, -2.0, TAU])
    model = M.linear_acceleration_input(ROBOT, TS)
    F, Gu = affine_parts(model, x0, u0)
    np.testing.assert_allclose(F, F_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Gu, Gu_ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(model.noise_map(x0), Gu_ref, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(model.f(x0, u0), F_ref @ x0 + Gu_ref @ u0, rtol=1e-10)
    np.testing.assert_array_equal(model.h(x0, u0), x0[2:4])
    me = M.linear_acceleration_input(ROBOT, TS, method="euler")
    Fe, Ge = affine_parts(me, x0, u0)
    np.testing.assert_allclose(Fe, np.eye(8) + TS * A, rtol=1e-14)
    np.testing.assert_allclose(Ge, TS * B, rtol=1e-14)
    # bias: b_qdd is subtracted from the acceleration input
    b = jnp.array([1e-4, -1e-4, 0.5, -0.3])
    mb = M.linear_acceleration_input(ROBOT, TS, bias=True)
    xb = mb.f(jnp.concatenate([x0, b]), u0)
    np.testing.assert_allclose(xb[:8], model.f(x0, u0.at[0:2].add(-b[2:4])), rtol=1e-12)


def test_acceleration_input_signal_recovers_the_arm_acceleration():
    """Model 4's input from rigid motion seen by ideal sensors (q_m^a = q_a)."""
    t = np.arange(400) * TS
    qa = QA + np.stack([0.3 * t**2 + t**3, -0.5 * t**2 + 2 * t**3], 1)
    qd = np.stack([0.6 * t + 3 * t**2, -1.0 * t + 6 * t**2], 1)
    qdd = np.stack([0.6 + 6 * t, -1.0 + 12 * t], 1)
    y_full = jax.jit(jax.vmap(lambda q, w, a: R.accelerometer(ROBOT, q, w, a)))(qa, qd, qdd)
    signal = jax.jit(lambda q, y: M.acceleration_input_signal(ROBOT, TS, q, y))
    got = np.asarray(signal(jnp.asarray(qa), y_full))
    np.testing.assert_allclose(got[1:], qdd[1:], rtol=0, atol=1e-3)
    with pytest.raises(ValueError, match="y_acc"):
        M.acceleration_input_signal(ROBOT, TS, jnp.asarray(qa), y_full[:-1])


# ---------------------------------------------------------------------------------------
# Discretisation: stability of Euler, RK4
# ---------------------------------------------------------------------------------------
STIFF = ROBOT.replace(k=ROBOT.k * 4, d=ROBOT.d * 0.5)


def _stable_eigs(robot, points=D.DEFAULT_POINTS):
    """Eigenvalues of the continuous-stable modes of the linearisations (own computation)."""
    jf = jax.jit(jax.jacfwd(lambda x: R.state_derivative(robot, x, jnp.zeros(2))))
    lams = []
    for q1, q2, w in points:
        x = np.asarray(R.static_state(robot, jnp.array([q1, q2]))).copy()
        x[4:8] = w
        lam = np.linalg.eigvals(np.asarray(jf(jnp.asarray(x))))
        lams.append(lam[lam.real < -1e-9])
    return np.concatenate(lams)


def _euler_limit(lam):
    """|1 + Ts lam| < 1  <=>  Ts < -2 Re(lam) / |lam|^2."""
    return float(np.min(-2 * lam.real / np.abs(lam) ** 2))


def _rk4_limit(lam, hi=0.05):
    lo = 0.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        z = mid * lam
        ok = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24).max() < 1
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def test_stability_margin_default_and_stiff():
    assert D.stability_margin(ROBOT, TS, "euler") < 1.0
    assert D.stability_margin(STIFF, TS, "euler") > 1.0
    assert D.stability_margin(STIFF, TS, "rk4") < 1.0
    assert D.stability_margin(STIFF, TS, "zoh") < 1.0
    with pytest.raises(ValueError, match="method"):
        D.stability_margin(ROBOT, TS, "midpoint")


def test_stability_limits_match_documented_values():
    """The docstring of models/nonlinear.py: Euler ≈ 1.19 ms, stiff ≈ 0.19 ms, RK4 ≈ 10 ms
    (computed here from our own eigenvalues, and once through ``stability_limit``)."""
    lam, lam_stiff = _stable_eigs(ROBOT), _stable_eigs(STIFF)
    assert _euler_limit(lam) == pytest.approx(1.19e-3, rel=0.02)
    assert _euler_limit(lam_stiff) == pytest.approx(0.19e-3, rel=0.03)
    assert _rk4_limit(lam) == pytest.approx(10e-3, rel=0.05)
    assert _euler_limit(lam_stiff) < TS < _rk4_limit(lam_stiff)
    # the library's bisection agrees with the closed form (one operating point: it is slow)
    pt = (D.DEFAULT_POINTS[0],)
    assert D.stability_limit(STIFF, "euler", points=pt) == pytest.approx(
        _euler_limit(_stable_eigs(STIFF, pt)), rel=1e-6
    )


def _iterate(model, x0, u, n):
    def step(x, _):
        x = model.f(x, u)
        return x, jnp.max(jnp.abs(x - x0))

    _, dev = jax.lax.scan(step, x0, None, length=n)
    return np.asarray(dev)


@pytest.mark.parametrize(
    "robot, method, diverges",
    [(ROBOT, "euler", False), (STIFF, "euler", True), (STIFF, "rk4", False)],
    ids=["default-euler", "stiff-euler", "stiff-rk4"],
)
def test_stability_in_an_actual_simulation(robot, method, diverges):
    """Model 1's own transition, iterated from a slightly perturbed equilibrium (arm hanging
    down, motors holding the static torque: physically stable), diverges only where the
    analysis says it does."""
    qa = jnp.array([-np.pi / 2, 0.0])
    x_eq = R.static_state(robot, qa)
    margin = D.stability_margin(robot, TS, method, points=((-np.pi / 2, 0.0, 0.0),))
    assert (margin > 1.0) == diverges
    tau = R.gravity(robot, qa)
    model = M.nonlinear(robot, TS, method=method)
    np.testing.assert_allclose(model.f(x_eq, tau), x_eq, atol=1e-12)  # an equilibrium
    x0 = x_eq.at[0:4].add(jnp.array([1e-6, -1e-6, 0.0, 2e-6]))
    dev = _iterate(model, x0, tau, 4000)  # 2 s
    early = dev[:200].max()  # the initial transient (velocities react to the perturbation)
    if diverges:
        assert not np.all(np.isfinite(dev)) or dev[-1] > 1e3 * early
    else:
        assert np.all(np.isfinite(dev)) and dev.max() <= early and dev[-1] < 0.1 * early


# ---------------------------------------------------------------------------------------
# TCP helpers and model_data
# ---------------------------------------------------------------------------------------
def test_tcp_from_states_and_motor_angle_tcp():
    rng = np.random.default_rng(1)
    xs = rng.normal(0, 1, (7, 12))
    p = np.asarray(M.tcp_from_states(ROBOT, jnp.asarray(xs)))
    assert p.shape == (7, 2)
    np.testing.assert_allclose(p, np_tcp(ROBOT, xs[:, 0:2]), rtol=1e-12, atol=1e-14)
    p1 = np.asarray(M.tcp_from_states(ROBOT, jnp.asarray(xs[3, :6])))
    assert p1.shape == (2,)
    np.testing.assert_allclose(p1, np_tcp(ROBOT, xs[3, 0:2]), rtol=1e-12)
    p3 = M.tcp_from_states(ROBOT, jnp.asarray(xs[:6].reshape(2, 3, 12)))
    assert p3.shape == (2, 3, 2)
    qm = rng.normal(0, 1, (5, 2))
    np.testing.assert_allclose(
        M.motor_angle_tcp(ROBOT, jnp.asarray(qm)), np_tcp(ROBOT, qm), rtol=1e-12, atol=1e-14
    )


def test_model_data(sim1):
    log = sim1.log
    N = log.t.shape[0]
    y, u = np.asarray(log.y), np.asarray(log.u)
    for name in M.MODEL_NAMES:
        ys, us = M.model_data(name, ROBOT, TS, log)
        _, ny, _, nu = SIZES[name]
        assert ys.shape == (N, ny) and us.shape == (N, nu), name
        model = M.BUILDERS[name](ROBOT, TS)
        assert jax.eval_shape(model.h, model.m0, us[0]).shape == (ny,)
    ys, us = M.model_data("nonlinear", ROBOT, TS, log)
    np.testing.assert_array_equal(ys, y)
    np.testing.assert_array_equal(us, u)
    ys, us = M.model_data("linear_dynamics", ROBOT, TS, log)
    np.testing.assert_array_equal(us, log.jerk_ref)
    ys, us = M.model_data("acceleration_input", ROBOT, TS, log)
    np.testing.assert_array_equal(ys, y[:, 0:2])
    np.testing.assert_array_equal(us, np.hstack([u, y[:, 2:4]]))
    ys, us = M.model_data("linear_acceleration_input", ROBOT, TS, log)
    # The torque input has the Coulomb friction compensated at the measured motor speed.
    qd = np.vstack([np.zeros((1, 2)), np.diff(np.asarray(log.y[:, 0:2]), axis=0) / TS])
    fc = np.asarray(ROBOT.fc) * np.tanh(qd / np.asarray(ROBOT.fc_eps))
    np.testing.assert_allclose(us[:, 2:4], np.asarray(u) - fc, rtol=1e-12, atol=1e-9)
    # model 4's acceleration input follows the true arm acceleration (noise ~0.03 rad/s^2)
    qdd = np.asarray(log.qdda)
    err = np.sqrt(np.mean((np.asarray(us[:, 0:2]) - qdd) ** 2))
    assert err < 0.1 * np.sqrt(np.mean(qdd**2))
    with pytest.raises(ValueError, match="name"):
        M.model_data("quadratic", ROBOT, TS, log)
    with pytest.raises(ValueError, match="jerk_ref"):
        M.model_data("linear_dynamics", ROBOT, TS, SimpleNamespace(u=u, y=y))
    with pytest.raises(ValueError, match="record.y"):
        M.model_data("nonlinear", ROBOT, TS, SimpleNamespace(u=u, y=y[:, :3]))
    with pytest.raises(ValueError, match="record.u"):
        M.model_data("nonlinear", ROBOT, TS, SimpleNamespace(u=u[:-1], y=y))


# ---------------------------------------------------------------------------------------
# Filtering with the models
# ---------------------------------------------------------------------------------------
def _rmse_mm(p, log):
    m = np.asarray(log.eval_mask)
    e = 1000 * np.linalg.norm(np.asarray(p) - np.asarray(log.tcp), axis=1)
    return float(np.sqrt(np.mean(e[m] ** 2)))


def _ekf_states(sim1, name, robot=None, dtype=None):
    log, r = sim1.log, sim1.sc.nominal
    robot = r if robot is None else robot
    model = M.BUILDERS[name](robot, TS, qa0=sim1.traj.qa[0])
    ys, us = M.model_data(name, r, TS, log)
    if dtype is not None:
        ys, us = np.asarray(ys).astype(dtype), np.asarray(us).astype(dtype)
    return ekf(model, ys, us).filtered_means


@pytest.fixture(scope="module")
def ekf_model1(sim1):
    return _ekf_states(sim1, "nonlinear")


@pytest.mark.parametrize("name", ["nonlinear", "linear_dynamics", "acceleration_input"])
def test_ekf_beats_motor_angle_baseline_on_sim1(sim1, ekf_model1, name):
    """The lead measured ~0.004 / 0.008 / 0.023 mm vs 4.7 mm on the default path."""
    log, r = sim1.log, sim1.sc.nominal
    base = _rmse_mm(M.motor_angle_tcp(r, log.y[:, 0:2]), log)
    assert base > 2.0  # the gearbox deflection is visible (~4.8 mm)
    xs = ekf_model1 if name == "nonlinear" else _ekf_states(sim1, name)
    assert np.all(np.isfinite(np.asarray(xs)))
    rmse = _rmse_mm(M.tcp_from_states(r, xs), log)
    assert rmse < 0.02 * base, (name, rmse, base)


@pytest.mark.slow  # compiling the reverse pass through the EKF scan takes ~15 s
def test_loglik_gradient_wrt_robot_parameter_matches_finite_differences(sim1):
    log = sim1.log
    k0, n = 150, 50
    ys, us = log.y[k0 : k0 + n], log.u[k0 : k0 + n]
    qa0 = log.x[k0, 0:2]

    def loglik(s):
        # relative change of the stiffness of gearbox 1, through the builder
        r = ROBOT.replace(k=ROBOT.k * jnp.array([1.0 + s, 1.0]))
        return ekf(M.nonlinear(r, TS, qa0=qa0), ys, us).log_likelihood

    g = float(jax.jit(jax.grad(loglik))(0.0))
    h = 1e-3  # the log-likelihood (~1300) has ~1e-9 of round-off noise: not a tiny step
    fd = (float(loglik(h)) - float(loglik(-h))) / (2 * h)
    assert np.isfinite(g) and abs(g) > 1.0
    assert g == pytest.approx(fd, rel=1e-5)


def test_float32_model_and_filter(sim1, ekf_model1):
    r = sim1.sc.nominal
    r32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), r)
    m32 = M.nonlinear(r32, TS, qa0=sim1.traj.qa[0])
    assert m32.m0.dtype == jnp.float32 and m32.P0.dtype == jnp.float32
    assert m32.f(m32.m0, jnp.zeros(2, jnp.float32)).dtype == jnp.float32
    x32 = _ekf_states(sim1, "nonlinear", robot=r32, dtype=np.float32)
    assert x32.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(x32)))
    p32 = np.asarray(M.tcp_from_states(r, np.asarray(x32, dtype=np.float64)))
    p64 = np.asarray(M.tcp_from_states(r, ekf_model1))
    diff = 1000 * np.abs(p32 - p64).max()
    assert diff < 0.05, diff  # mm, loosely (measured ~0.001 mm): float32 resolves ~1e-7 of 2 m
    assert _rmse_mm(p32, sim1.log) < 0.1


# ---------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", M.MODEL_NAMES)
def test_bad_sample_time(name):
    for Ts in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="Ts"):
            M.BUILDERS[name](ROBOT, Ts)


@pytest.mark.parametrize("name", M.MODEL_NAMES)
def test_bad_qa0(name):
    with pytest.raises(ValueError, match="qa0"):
        M.BUILDERS[name](ROBOT, TS, qa0=(0.1, 0.2, 0.3))


@pytest.mark.parametrize(
    "builder, kwargs, word",
    [
        (M.nonlinear, dict(method="midpoint"), "method"),
        (M.acceleration_input, dict(method="zoh"), "method"),
        (M.linear_acceleration_input, dict(method="rk4"), "method"),
        (M.nonlinear, dict(substeps=0), "substeps"),
        (M.acceleration_input, dict(substeps=0), "substeps"),
        (M.nonlinear, dict(torque_std=(1.0, 2.0)), "torque_std"),
        (M.nonlinear, dict(torque_std=np.ones((2, 2))), "torque_std"),
        (M.linear_dynamics, dict(jerk_std=(1.0, 2.0, 3.0)), "jerk_std"),
        (M.acceleration_input, dict(noise_std=(1.0,)), "noise_std"),
        (M.linear_acceleration_input, dict(noise_std=(1.0, 2.0)), "noise_std"),
    ],
)
def test_bad_arguments_name_themselves(builder, kwargs, word):
    with pytest.raises(ValueError, match=word):
        builder(ROBOT, TS, **kwargs)


def test_models_replace_covariances_with_tree_at():
    model = M.nonlinear(ROBOT, TS)
    Q = 2.0 * model.Q
    m2 = eqx.tree_at(lambda m: m.Q, model, Q)
    np.testing.assert_array_equal(m2.Q, Q)
    np.testing.assert_array_equal(m2.f(model.m0, jnp.zeros(2)), model.f(model.m0, jnp.zeros(2)))
