"""The two-link flexible robot against independent references (float64, see conftest).

* ``mass_matrix``, ``coriolis``, ``gravity`` and the energy functions against a Lagrangian
  built here by autodiff from the links' centre-of-mass positions (random robots, so a mixed-up
  ``l``/``lc`` or a missing inertia term cannot hide behind the default numbers);
* the flexible model against an energy balance: ``dE/dt`` equals the power of the torque minus
  the damping and friction losses, energy is conserved without losses (integrated with RK4) and
  never increases with them;
* Jacobians and point accelerations against central finite differences;
* inverse kinematics by round trip; the accelerometer against gravity at rest, rotated axes,
  bias and a finite-difference acceleration; the default parameters against the derived figures
  quoted in ``params.py``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

from jaxfusion import robot as R
from jaxfusion.robot.kinematics import point_acceleration
from jaxfusion.ssm import rk4

DEFAULT = R.TwoLinkFlexible()


def random_robot(rng) -> R.TwoLinkFlexible:
    """A robot with random (physically valid) link geometry, masses and inertias."""
    l = rng.uniform(0.5, 1.5, 2)
    return DEFAULT.replace(
        l=l,
        m=rng.uniform(10.0, 100.0, 2),
        lc=rng.uniform(0.2, 0.8, 2) * l,
        Ic=rng.uniform(1.0, 10.0, 2),
        acc_pos=np.array([rng.uniform(0.3, 1.0) * l[1], rng.uniform(-0.1, 0.1)]),
    )


def random_q(rng, n=None):
    return jnp.asarray(rng.uniform(-np.pi, np.pi, (2,) if n is None else (n, 2)))


def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


# ---------------------------------------------------------------------------------------
# An independent Lagrangian of the rigid arm
# ---------------------------------------------------------------------------------------
def com_positions(r, q):
    """Centre of mass of link 1 and link 2 in the base x-z plane (written out here)."""
    u1 = jnp.stack([jnp.cos(q[0]), jnp.sin(q[0])])
    u12 = jnp.stack([jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])])
    return r.lc[0] * u1, r.l[0] * u1 + r.lc[1] * u12


def lagrangian_T(r, q, qd):
    """Kinetic energy: translation of each COM (velocity by jvp) + rotation about the COM."""
    _, (v1, v2) = jax.jvp(lambda q: com_positions(r, q), (q,), (qd,))
    w1, w2 = qd[0], qd[0] + qd[1]
    return 0.5 * (r.m[0] * v1 @ v1 + r.m[1] * v2 @ v2 + r.Ic[0] * w1**2 + r.Ic[1] * w2**2)


def lagrangian_V(r, q):
    p1, p2 = com_positions(r, q)
    return r.g * (r.m[0] * p1[1] + r.m[1] * p2[1])


def lagrangian_terms(r, q, qd):
    """M = d2T/dqd2, C = (d/dq dT/dqd) qd - dT/dq, G = dV/dq."""
    M = jax.hessian(lagrangian_T, argnums=2)(r, q, qd)
    dT_dqd = lambda q: jax.grad(lagrangian_T, argnums=2)(r, q, qd)
    C = jax.jacfwd(dT_dqd)(q) @ qd - jax.grad(lagrangian_T, argnums=1)(r, q, qd)
    G = jax.grad(lagrangian_V, argnums=1)(r, q)
    return M, C, G


def total_energy(r, x):
    return R.kinetic_energy(r, x) + R.potential_energy(r, x)


# ---------------------------------------------------------------------------------------
# Rigid-arm dynamics
# ---------------------------------------------------------------------------------------
def test_mass_matrix_symmetric_positive_definite():
    rng = np.random.default_rng(0)
    for _ in range(5):
        r = random_robot(rng)
        for q in random_q(rng, 20):
            M = np.asarray(R.mass_matrix(r, q))
            np.testing.assert_array_equal(M, M.T)
            assert np.linalg.eigvalsh(M).min() > 0


@jax.jit
@jax.vmap
def _library_and_reference(r, q, qd, qm, qdm):
    """(library, reference) pairs of M, C, G and the kinetic and potential energy."""
    M, C, G = lagrangian_terms(r, q, qd)
    x = jnp.concatenate([q, qm, qd, qdm])
    delta = q - qm
    T = lagrangian_T(r, q, qd) + 0.5 * jnp.sum(r.eta**2 * r.Jm * qdm**2)
    V = lagrangian_V(r, q) + jnp.sum(0.5 * r.k * delta**2 + 0.25 * r.k3 * delta**4)
    lib = (
        R.mass_matrix(r, q),
        R.coriolis(r, q, qd),
        R.gravity(r, q),
        R.kinetic_energy(r, x),
        R.potential_energy(r, x),
    )
    return lib, (M, C, G, T, V)


def test_dynamics_equal_autodiff_lagrangian():
    """M, C, G (and the energy functions used below) equal the Lagrangian of this file, for
    50 random robots at random states."""
    rng = np.random.default_rng(1)
    n = 50
    robots = jax.tree.map(lambda *a: jnp.stack(a), *[random_robot(rng) for _ in range(n)])
    q, qd = random_q(rng, n), jnp.asarray(rng.normal(0.0, 2.0, (n, 2)))
    qm, qdm = q + rng.normal(0, 1e-3, (n, 2)), jnp.asarray(rng.normal(0, 2.0, (n, 2)))
    lib, ref = _library_and_reference(robots, q, qd, qm, qdm)
    names = ["mass_matrix", "coriolis", "gravity", "kinetic_energy", "potential_energy"]
    for name, a, b in zip(names, lib, ref, strict=True):
        scale = np.max(np.abs(b))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * scale, err_msg=name)


def test_rigid_inverse_dynamics_inverts_the_arm_equation():
    """With the spring transmitting ``M qdd + C + G``, ``arm_acceleration`` returns ``qdd``."""
    rng = np.random.default_rng(2)
    r = random_robot(rng)
    for _ in range(10):
        q, qd, qdd = (jnp.asarray(rng.normal(0, 1.0, 2)) for _ in range(3))
        tau_a = R.rigid_inverse_dynamics(r, q, qd, qdd)
        qm = q + R.spring_inverse(r, tau_a)  # T(q - qm) = -tau_a
        np.testing.assert_allclose(R.arm_acceleration(r, q, qm, qd, qd), qdd, atol=1e-8)


def test_spring_inverse():
    delta = jnp.linspace(-5e-3, 5e-3, 41)[:, None] * jnp.ones(2)  # 2.5x the working range
    torque = jax.vmap(lambda d: R.spring(DEFAULT, d))(delta)
    back = jax.vmap(lambda t: R.spring_inverse(DEFAULT, t))(torque)
    np.testing.assert_allclose(back, delta, rtol=1e-12, atol=1e-15)
    # 5x the working range, where the cubic term is 2.5x the linear one: still ~1e-11
    # (the six Newton steps used before left 3e-7 here)
    delta = jnp.linspace(-1e-2, 1e-2, 41)[:, None] * jnp.ones(2)
    torque = jax.vmap(lambda d: R.spring(DEFAULT, d))(delta)
    back = jax.vmap(lambda t: R.spring_inverse(DEFAULT, t))(torque)
    np.testing.assert_allclose(back, delta, rtol=1e-10, atol=1e-15)


# ---------------------------------------------------------------------------------------
# The flexible model: energy balance
# ---------------------------------------------------------------------------------------
@jax.jit
@jax.vmap
def _energy_rate_and_power(r, x, tau):
    xdot = R.state_derivative(r, x, tau)
    dE = jax.grad(lambda x: total_energy(r, x))(x) @ xdot
    qda, qdm = x[4:6], x[6:8]
    loss = (qda - qdm) @ R.damping(r, qda - qdm) + R.friction(r, qdm) @ qdm
    return dE, tau @ qdm - loss, jnp.abs(tau @ qdm) + jnp.abs(loss)


def test_energy_rate_equals_power_balance():
    """``dE/dt = tau . qd_m - d (qd_a - qd_m)^2 - F(qd_m) . qd_m`` at random states of random
    robots (all terms on, random torques)."""
    rng = np.random.default_rng(3)
    n = 50
    robots = jax.tree.map(lambda *a: jnp.stack(a), *[random_robot(rng) for _ in range(n)])
    q = random_q(rng, n)
    x = jnp.concatenate([q, q + rng.normal(0, 2e-3, (n, 2)), rng.normal(0, 1.0, (n, 4))], axis=1)
    tau = jnp.asarray(rng.normal(0, 500.0, (n, 2)))
    dE, power, scale = _energy_rate_and_power(robots, x, tau)
    np.testing.assert_array_less(np.abs(dE - power), 1e-10 * (scale + 1.0))


def _energy_history(r, x0, h=1e-4, duration=0.5):
    """Total energy along an RK4 integration with zero torque, step ``h``."""

    @jax.jit
    def run(r, x0):
        def step(x, _):
            x = rk4(lambda x, u: R.state_derivative(r, x, u), x, jnp.zeros(2), h)
            return x, total_energy(r, x)

        return jax.lax.scan(step, x0, None, length=int(round(duration / h)))[1]

    return np.asarray(run(r, x0))


# A moving, deflected start (the arm then also falls under gravity): every term of the model
# exchanges energy -- arm and motor kinetic energy, gravity, linear and cubic spring.
X0 = jnp.array([0.6, -1.1, 0.6 + 1e-3, -1.1 - 2e-3, 0.5, -0.8, 0.3, 0.2])


def test_energy_conserved_without_losses():
    """No damping, friction or torque: the relative drift ``|E(t) - E(0)| / T(0)`` over 0.5 s
    of RK4 at h = 0.1 ms stays below 1e-8 (measured ~5e-10)."""
    r = DEFAULT.replace(d=0.0, fv=0.0, fc=0.0)
    E = _energy_history(r, X0)
    E0, T0 = float(total_energy(r, X0)), float(R.kinetic_energy(r, X0))
    drift = np.max(np.abs(E - E0)) / T0
    assert drift < 1e-8, drift


def test_energy_never_increases_with_losses():
    """Damping and friction on, no torque: E is non-increasing (to 1e-9 of T(0) per step) and
    the losses are substantial."""
    E = np.concatenate([[float(total_energy(DEFAULT, X0))], _energy_history(DEFAULT, X0)])
    T0 = float(R.kinetic_energy(DEFAULT, X0))
    assert np.max(np.diff(E)) < 1e-9 * T0
    assert E[0] - E[-1] > T0


# ---------------------------------------------------------------------------------------
# Kinematics
# ---------------------------------------------------------------------------------------
def _fd_jacobian(fn, q, h=1e-6):
    cols = [(fn(q + h * e) - fn(q - h * e)) / (2 * h) for e in jnp.eye(2)]
    return jnp.stack(cols, axis=1)


@pytest.mark.parametrize(
    "point, jac, jac_dot",
    [
        (R.tcp, R.tcp_jacobian, R.tcp_jacobian_dot),
        (R.sensor_point, R.sensor_jacobian, R.sensor_jacobian_dot),
    ],
    ids=["tcp", "sensor"],
)
def test_jacobians_equal_finite_differences(point, jac, jac_dot):
    rng = np.random.default_rng(4)
    r = random_robot(rng)
    for _ in range(10):
        q, qd = random_q(rng), jnp.asarray(rng.normal(0, 1.0, 2))
        J = jac(r, q)
        np.testing.assert_allclose(J, _fd_jacobian(lambda p: point(r, p), q), atol=1e-8)
        h = 1e-6  # d/dt J(q(t)) along q(t) = q + t qd
        Jd_fd = (jac(r, q + h * qd) - jac(r, q - h * qd)) / (2 * h)
        np.testing.assert_allclose(jac_dot(r, q, qd), Jd_fd, atol=1e-8)


def _smooth_q(t):
    """A smooth joint path and its first two time derivatives (written out by hand)."""
    a, w, c = jnp.array([0.7, -0.5]), jnp.array([3.0, 5.0]), jnp.array([0.3, -1.2])
    q = c + a * jnp.sin(w * t) + 0.2 * t**2
    qd = a * w * jnp.cos(w * t) + 0.4 * t
    qdd = -a * w**2 * jnp.sin(w * t) + 0.4
    return q, qd, qdd


def _second_derivative(f, t, h=1e-3):
    """Central second difference, Richardson-extrapolated: error ~h^4 |f^(6)| / 360 and
    round-off ~eps |f| / h^2, both ~1e-9 here."""
    d2 = lambda h: (f(t + h) - 2 * f(t) + f(t - h)) / h**2
    return (4 * d2(h / 2) - d2(h)) / 3


@pytest.mark.parametrize("point", [R.tcp, R.sensor_point], ids=["tcp", "sensor"])
def test_point_acceleration_equals_second_difference(point):
    r = random_robot(np.random.default_rng(5))
    for t in np.linspace(0.0, 2.0, 7):
        q, qd, qdd = _smooth_q(t)
        fd = _second_derivative(lambda t: point(r, _smooth_q(t)[0]), t)
        np.testing.assert_allclose(point_acceleration(point, r, q, qd, qdd), fd, atol=1e-7)


def test_forward_kinematics_conventions():
    r = DEFAULT
    np.testing.assert_allclose(R.tcp(r, jnp.zeros(2)), [2.4, 0.0], atol=1e-15)
    np.testing.assert_allclose(R.tcp(r, jnp.array([np.pi / 2, 0.0])), [0.0, 2.4], atol=1e-15)
    np.testing.assert_allclose(R.tcp(r, jnp.array([0.0, np.pi / 2])), [1.1, 1.3], atol=1e-15)
    np.testing.assert_allclose(R.sensor_point(r, jnp.zeros(2)), [1.1 + 1.2, 0.05], atol=1e-15)


@pytest.mark.parametrize("elbow_up", [True, False])
def test_inverse_kinematics_round_trip(elbow_up):
    rng = np.random.default_rng(6)
    r = random_robot(rng)
    l1, l2 = float(r.l[0]), float(r.l[1])
    rad = rng.uniform(abs(l1 - l2) + 1e-3, l1 + l2 - 1e-3, 200)
    ang = rng.uniform(-np.pi, np.pi, 200)
    p = jnp.asarray(np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1))
    q = R.inverse_kinematics(r, p, elbow_up=elbow_up)
    assert q.shape == (200, 2)
    np.testing.assert_allclose(jax.vmap(lambda q: R.tcp(r, q))(q), p, atol=1e-10)
    # elbow_up: q2 < 0, the elbow lies counter-clockwise of the line joint 1 -> TCP.
    e = jax.vmap(lambda q: R.elbow(r, q))(q)
    cross = p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]
    assert np.all(np.sign(q[:, 1]) == (-1 if elbow_up else 1))
    assert np.all((cross > 0) == elbow_up)
    # A single point works too.
    np.testing.assert_allclose(R.tcp(r, R.inverse_kinematics(r, p[0], elbow_up)), p[0])


def test_inverse_kinematics_bad_input():
    r = DEFAULT
    for p in ([3.0, 0.0], [0.05, 0.05], [[1.5, 0.5], [2.5, 0.1]]):
        with pytest.raises(ValueError, match=r"^p is unreachable"):
            R.inverse_kinematics(r, jnp.asarray(p))
    with pytest.raises(ValueError, match=r"^p must have shape"):
        R.inverse_kinematics(r, jnp.zeros(3))
    with pytest.raises(ValueError, match=r"^p must have shape"):
        R.inverse_kinematics(r, jnp.asarray(1.0))
    # Under jit the cosine is clipped instead: the arm stretches toward the point.
    q = jax.jit(lambda p: R.inverse_kinematics(r, p))(jnp.array([0.0, 3.0]))
    np.testing.assert_allclose(q, [np.pi / 2, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------------
# Accelerometer
# ---------------------------------------------------------------------------------------
def test_accelerometer_at_rest_reads_gravity_up():
    z = jnp.zeros(2)
    np.testing.assert_allclose(R.accelerometer(DEFAULT, z, z, z), [0.0, 9.81], atol=1e-14)
    rng = np.random.default_rng(7)
    r = random_robot(rng)
    for q in random_q(rng, 10):
        y = R.accelerometer(r, q, z, z)
        Rbs = _rot(float(q[0] + q[1])).T  # base components -> sensor (link-2) axes
        np.testing.assert_allclose(y, Rbs @ np.array([0.0, 9.81]), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(y), 9.81, rtol=1e-14)
        np.testing.assert_allclose(R.sensor_rotation(r, q), Rbs, atol=1e-15)


def test_accelerometer_equals_finite_difference_acceleration():
    """Moving: ``y = R_bs (d2/dt2 rho_b + (0, g)) + b`` with the acceleration by differences."""
    r = random_robot(np.random.default_rng(8)).replace(acc_angle=0.3, acc_bias=[0.1, -0.2])
    for t in np.linspace(0.0, 2.0, 5):
        q, qd, qdd = _smooth_q(t)
        acc = _second_derivative(lambda t: R.sensor_point(r, _smooth_q(t)[0]), t)
        want = _rot(float(q[0] + q[1]) + 0.3).T @ (acc + np.array([0.0, 9.81]))
        want = want + np.array([0.1, -0.2])
        np.testing.assert_allclose(R.accelerometer(r, q, qd, qdd), want, atol=1e-7)


def test_accelerometer_equals_autodiff_point_acceleration():
    """The closed form in sensor axes against the nested ``jvp``s of the sensor point's
    position, rotated into sensor axes (random robots, mounts, angles and states)."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        r = random_robot(rng).replace(
            acc_angle=rng.uniform(-np.pi, np.pi), acc_bias=rng.normal(size=2)
        )
        q, qd, qdd = random_q(rng), rng.normal(size=2) * 3, rng.normal(size=2) * 30
        rhodd = point_acceleration(R.sensor_point, r, q, qd, qdd)
        want = R.sensor_rotation(r, q) @ (rhodd + jnp.array([0.0, r.g])) + r.acc_bias
        np.testing.assert_allclose(R.accelerometer(r, q, qd, qdd), want, rtol=1e-13, atol=1e-12)


def test_arm_trig_equals_sines_and_cosines():
    from jaxfusion.robot.kinematics import arm_trig

    q = random_q(np.random.default_rng(3), 7)
    got = jax.vmap(arm_trig)(q)
    q12 = q[:, 0] + q[:, 1]
    want = (np.sin(q[:, 0]), np.cos(q[:, 0]), np.sin(q[:, 1]), np.cos(q[:, 1]))
    want = want + (np.sin(q12), np.cos(q12))
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-15)
    # derivatives as of the plain functions (forward and reverse, through the custom rule)
    J = jax.jacfwd(lambda q: jnp.stack(arm_trig(q)))(q[0])
    Jr = jax.jacrev(lambda q: jnp.stack(arm_trig(q)))(q[0])
    ref = jax.jacfwd(
        lambda q: jnp.stack(
            [jnp.sin(q[0]), jnp.cos(q[0]), jnp.sin(q[1]), jnp.cos(q[1]),
             jnp.sin(q[0] + q[1]), jnp.cos(q[0] + q[1])]
        )
    )(q[0])  # fmt: skip
    np.testing.assert_allclose(J, ref, atol=1e-15)
    np.testing.assert_allclose(Jr, ref, atol=1e-15)


def test_spring_inverse_derivatives_equal_finite_differences():
    """The implicit-function derivative of the spring inverse (``custom_jvp``) against central
    differences in ``torque``, ``k`` and ``k3``, forward and reverse mode."""
    r = DEFAULT
    torque = jnp.array([3.0e3, -1.5e3])  # deflections of ~2-4 mrad: the cubic term matters

    def fn(torque, k, k3):
        return R.spring_inverse(r.replace(k=k, k3=k3), torque)

    args = (torque, r.k, r.k3)
    for i, a in enumerate(args):
        J = jax.jacfwd(fn, argnums=i)(*args)
        Jr = jax.jacrev(fn, argnums=i)(*args)
        fd = np.zeros((2, 2))
        for j in range(2):
            e = np.zeros(2)
            e[j] = 1e-6 * max(abs(float(a[j])), 1.0)
            plus = [jnp.asarray(b) for b in args]
            minus = list(plus)
            plus[i], minus[i] = a + e, a - e
            fd[:, j] = (fn(*plus) - fn(*minus)) / (2 * e[j])
        np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-12 * np.abs(fd).max())
        np.testing.assert_allclose(Jr, J, rtol=1e-14, atol=0)
    # second order: d2 delta / d torque2 = -6 k3 delta / (k + 3 k3 delta^2)^3
    d = R.spring_inverse(r, torque)
    want = -6 * r.k3 * d / (r.k + 3 * r.k3 * d**2) ** 3
    got = jax.vmap(jax.hessian(lambda t, i: R.spring_inverse(r, t)[i]), (None, 0))(
        torque, jnp.arange(2)
    )
    np.testing.assert_allclose(jnp.diagonal(jnp.diagonal(got, axis1=1, axis2=2)), want, rtol=1e-10)


def test_accelerometer_angle_rotates_and_bias_adds():
    rng = np.random.default_rng(9)
    r0 = random_robot(rng)
    for _ in range(5):
        q, qd, qdd = (
            random_q(rng),
            jnp.asarray(rng.normal(0, 1, 2)),
            jnp.asarray(rng.normal(0, 5, 2)),
        )
        y0 = R.accelerometer(r0, q, qd, qdd)
        a = rng.uniform(-np.pi, np.pi)
        ya = R.accelerometer(r0.replace(acc_angle=a), q, qd, qdd)
        np.testing.assert_allclose(ya, _rot(a).T @ np.asarray(y0), atol=1e-12)
        b = rng.normal(0, 0.5, 2)
        yb = R.accelerometer(r0.replace(acc_bias=b), q, qd, qdd)
        np.testing.assert_allclose(yb - y0, b, atol=1e-13)
    # Turned by +90 deg (sensor x toward +z) at rest at q = 0: "up" lies along sensor +x.
    z = jnp.zeros(2)
    y = R.accelerometer(DEFAULT.replace(acc_angle=np.pi / 2), z, z, z)
    np.testing.assert_allclose(y, [9.81, 0.0], atol=1e-14)
    y = R.accelerometer(DEFAULT.replace(acc_angle=-np.pi / 2), z, z, z)
    np.testing.assert_allclose(y, [-9.81, 0.0], atol=1e-14)


# ---------------------------------------------------------------------------------------
# The default parameters against the figures quoted in params.py (and DESIGN.md §2)
# ---------------------------------------------------------------------------------------
def _resonances(r, q):
    """Linearised (spring only) natural frequencies [Hz]: motors free, and motors held."""
    Ma = np.asarray(R.mass_matrix(r, q))
    Mm, K = np.diag(np.asarray(r.motor_inertia)), np.diag(np.asarray(r.k))
    w2_free = sla.eigh(np.block([[K, -K], [-K, K]]), sla.block_diag(Ma, Mm), eigvals_only=True)
    w2_held = sla.eigh(K, Ma, eigvals_only=True)
    hz = lambda w2: np.sqrt(np.clip(np.sort(w2), 0, None)) / (2 * np.pi)
    return hz(w2_free)[2:], hz(w2_held)  # drop the two rigid-body modes


def test_default_parameters_match_quoted_figures():
    r = DEFAULT
    np.testing.assert_allclose(r.reach, 2.4)
    np.testing.assert_allclose(r.motor_inertia, [128.0, 72.0])
    np.testing.assert_allclose(r.Ic, r.m * r.l**2 / 12, rtol=0.1)  # slender bars
    np.testing.assert_allclose(r.k3 * 2e-3**2 / r.k, 0.1)  # cubic term at 2 mrad
    free, held = _resonances(r, jnp.array([1.2, -1.5]))  # mid-workspace
    np.testing.assert_allclose(free, [11.0, 22.0], rtol=0.05)
    np.testing.assert_allclose(held[0], 8.5, rtol=0.05)
    free0, held0 = _resonances(r, jnp.zeros(2))  # stretched out
    np.testing.assert_allclose(free0, [12.0, 31.0], rtol=0.05)
    np.testing.assert_allclose(held0[0], 7.2, rtol=0.05)
    assert 10.0 <= free[0] <= 20.0  # DESIGN.md §2: lowest resonances 10-20 Hz
    assert np.all((100 <= r.eta) & (r.eta <= 200))


def test_mass_matrix_inverse():
    rng = np.random.default_rng(10)
    r = random_robot(rng)
    for q in random_q(rng, 10):
        np.testing.assert_allclose(
            R.mass_matrix_inverse(r, q) @ R.mass_matrix(r, q), np.eye(2), atol=1e-12
        )


def test_arm_acceleration_from_accelerometer_inverts_the_sensor_model():
    rng = np.random.default_rng(11)
    r = random_robot(rng).replace(acc_angle=0.2, acc_bias=[0.1, -0.3])
    for _ in range(10):
        q, qd, qdd = (
            random_q(rng),
            jnp.asarray(rng.normal(0, 1, 2)),
            jnp.asarray(rng.normal(0, 5, 2)),
        )
        if np.linalg.cond(np.asarray(R.sensor_jacobian(r, q))) > 1e3:
            continue  # the sensor point near the line through joint 1: J_acc singular
        y = R.accelerometer(r, q, qd, qdd)
        np.testing.assert_allclose(
            R.arm_acceleration_from_accelerometer(r, q, qd, y), qdd, rtol=1e-9, atol=1e-9
        )
