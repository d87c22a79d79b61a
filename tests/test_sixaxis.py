"""Six-axis DH robot: forward kinematics and the ideal accelerometer, against independent
computations (a NumPy DH product, finite differences, the analytic centripetal term)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.robot import sixaxis as sx

G = 9.81


def np_dh_fk(a, alpha, d, off, q):
    """Independent reference: product of 4x4 homogeneous DH matrices, written out in NumPy."""
    T = np.eye(4)
    for i in range(6):
        th = q[i] + off[i]
        Rz = np.array(
            [
                [np.cos(th), -np.sin(th), 0, 0],
                [np.sin(th), np.cos(th), 0, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
            ]
        )
        Tz = np.eye(4)
        Tz[2, 3] = d[i]
        Tx = np.eye(4)
        Tx[0, 3] = a[i]
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        Rx = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        T = T @ Rz @ Tz @ Tx @ Rx
    return T


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def robot_table(robot):
    return [np.asarray(getattr(robot, f)) for f in ("a", "alpha", "d", "theta_offset")]


@pytest.mark.parametrize("custom", [False, True])
def test_fk_matches_numpy_dh_product(custom):
    rng = np.random.default_rng(0)
    if custom:  # a user's own (arbitrary) DH table
        robot = sx.SixAxisDH(
            a=rng.uniform(-0.5, 1.0, 6),
            alpha=rng.uniform(-np.pi, np.pi, 6),
            d=rng.uniform(-0.5, 1.0, 6),
            theta_offset=rng.uniform(-np.pi, np.pi, 6),
        )
    else:
        robot = sx.SixAxisDH()
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 6)
        R, p = sx.fk(robot, q)
        T = np_dh_fk(*robot_table(robot), q)
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(p, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_default_robot_home_pose_and_reach():
    robot = sx.SixAxisDH()
    R, p = sx.fk(robot, jnp.zeros(6))
    np.testing.assert_allclose(p, [1.4905, 0.0, 1.765], atol=1e-12)
    # flange z along base +x, flange x pointing down (ABB tool0 convention)
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)
    # reach of the wrist centre: arm stretched (q3 turns the forearm in line with the upper arm)
    a, _, d, _ = robot_table(robot)
    reach = a[0] + a[1] + np.hypot(a[2], d[3])
    assert 2.4 < reach < 2.6


def test_sensor_pose_composes_mount():
    rng = np.random.default_rng(1)
    robot = sx.SixAxisDH()
    mount = sx.SensorMount(R=random_rotation(rng), p=rng.normal(size=3) * 0.2)
    q = rng.uniform(-2, 2, 6)
    Rf, pf = sx.fk(robot, q)
    Rs, ps = sx.sensor_pose(robot, q, mount)
    np.testing.assert_allclose(Rs, np.asarray(Rf) @ np.asarray(mount.R), atol=1e-14)
    np.testing.assert_allclose(ps, np.asarray(pf) + np.asarray(Rf) @ np.asarray(mount.p))


def test_accelerometer_at_rest_reads_g_up():
    rng = np.random.default_rng(2)
    robot = sx.SixAxisDH()
    for _ in range(5):
        mount = sx.SensorMount(R=random_rotation(rng), p=rng.normal(size=3) * 0.3)
        q = rng.uniform(-np.pi, np.pi, 6)
        y = sx.accelerometer(robot, q, jnp.zeros(6), jnp.zeros(6), mount)
        Rs, _ = sx.sensor_pose(robot, q, mount)
        assert float(jnp.linalg.norm(y)) == pytest.approx(G, rel=1e-13)
        np.testing.assert_allclose(y, np.asarray(Rs).T @ [0, 0, G], atol=1e-12)


def _fd_reading(robot, mount, q_of_t, h=1e-4):
    """Proper acceleration in sensor axes by a central second difference of the position."""
    p = lambda t: np.asarray(sx.sensor_pose(robot, q_of_t(t), mount)[1])
    acc = (p(h) - 2 * p(0.0) + p(-h)) / h**2
    Rs = np.asarray(sx.sensor_pose(robot, q_of_t(0.0), mount)[0])
    return Rs.T @ (acc + [0, 0, G])


def test_accelerometer_constant_speed_axis1_equals_finite_difference():
    rng = np.random.default_rng(3)
    robot = sx.SixAxisDH()
    mount = sx.SensorMount(R=random_rotation(rng), p=np.array([0.35, 0.04, 0.165]))
    q0 = rng.uniform(-1.5, 1.5, 6)
    omega = 1.3
    e1 = np.eye(6)[0]
    y = sx.accelerometer(robot, q0, omega * e1, np.zeros(6), mount)
    y_fd = _fd_reading(robot, mount, lambda t: q0 + omega * t * e1)
    np.testing.assert_allclose(y, y_fd, atol=1e-6)
    # and the analytic centripetal acceleration -omega^2 diag(1, 1, 0) p_s
    Rs, ps = sx.sensor_pose(robot, q0, mount)
    acc = -(omega**2) * np.asarray(ps) * [1, 1, 0]
    np.testing.assert_allclose(y, np.asarray(Rs).T @ (acc + [0, 0, G]), atol=1e-12)
    # a reading with motion differs from the static one by much more than the FD error
    y_static = sx.accelerometer(robot, q0, np.zeros(6), np.zeros(6), mount)
    assert float(jnp.linalg.norm(y - y_static)) > 0.1


def test_accelerometer_general_motion_equals_finite_difference():
    rng = np.random.default_rng(4)
    robot = sx.SixAxisDH()
    mount = sx.SensorMount(R=random_rotation(rng), p=rng.normal(size=3) * 0.2)
    q0, qd, qdd = rng.uniform(-1.5, 1.5, 6), rng.normal(size=6), rng.normal(size=6)
    y = sx.accelerometer(robot, q0, qd, qdd, mount)
    y_fd = _fd_reading(robot, mount, lambda t: q0 + qd * t + 0.5 * qdd * t**2)
    np.testing.assert_allclose(y, y_fd, atol=1e-5)


def test_transforms_jit_vmap_grad():
    robot = sx.SixAxisDH()
    mount = sx.SensorMount(p=jnp.array([0.1, 0.0, 0.2]))
    qs = jnp.asarray(np.random.default_rng(5).uniform(-2, 2, (7, 6)))
    Rv, pv = jax.vmap(lambda q: sx.fk(robot, q))(qs)
    Rj, pj = jax.jit(sx.fk)(robot, qs[3])
    np.testing.assert_allclose(Rv[3], Rj, atol=1e-14)
    np.testing.assert_allclose(pv[3], pj, atol=1e-14)
    # gradient w.r.t. a DH parameter: d p_x / d a_2 at q = 0 equals dp/da from the FD
    f = lambda a: sx.fk(sx.SixAxisDH(a=a), jnp.zeros(6))[1]
    J = jax.jacfwd(f)(robot.a)
    h = 1e-6
    e = jnp.zeros(6).at[1].set(h)
    np.testing.assert_allclose(J[:, 1], (f(robot.a + e) - f(robot.a - e)) / (2 * h), atol=1e-8)
    y = jax.jit(sx.accelerometer)(robot, qs[0], jnp.ones(6), jnp.zeros(6), mount)
    assert y.shape == (3,)


def test_shape_and_value_errors():
    robot = sx.SixAxisDH()
    with pytest.raises(ValueError, match="q must have shape"):
        sx.fk(robot, jnp.zeros(5))
    with pytest.raises(ValueError, match="qd must have shape"):
        sx.accelerometer(robot, jnp.zeros(6), jnp.zeros(3), jnp.zeros(6), sx.SensorMount())
    with pytest.raises(ValueError, match="a must have shape"):
        sx.SixAxisDH(a=[1.0, 2.0])
    with pytest.raises(ValueError, match="proper rotation"):
        sx.SensorMount(R=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="rotation matrix"):
        sx.SensorMount(R=2 * np.eye(3))
    with pytest.raises(ValueError, match="p must have shape"):
        sx.SensorMount(p=np.zeros(2))
