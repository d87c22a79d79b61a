"""Accelerometer calibration: rotations, orientation/scale, position, simulation and log files.

Independent references: scipy.spatial.transform.Rotation and the trace formula for rotation
angles, scipy.optimize for the SO(3) least-squares optimum, exact noise-free recovery, and
Monte Carlo spreads (vmap over PRNG keys) for the reported standard deviations.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import jaxfusion.calibration as cal
from jaxfusion.calibration.orientation import _gauss_newton
from jaxfusion.robot import sixaxis as sx

G = 9.81
DUR = 0.2  # seconds per rotation configuration (one shape -> fewer compilations)
ROBOT = sx.SixAxisDH()
MOUNT = cal.seed_mounts()[2]  # the seed's test 3: a 45-degree mounting
ERR = cal.AccelerometerErrors(scale=1.015, bias=jnp.array([0.05, -0.03, 0.08]))
NOISY = cal.AccelerometerErrors(scale=1.015, bias=jnp.array([0.05, -0.03, 0.08]), noise_std=0.05)


def random_rotations(n, seed):
    return Rotation.random(n, random_state=seed).as_matrix()


# ----------------------------------------------------------------------------- rotations


def test_quaternion_round_trip_and_scipy():
    R = random_rotations(50, 0)
    q = np.asarray(cal.quaternion_from_matrix(R))
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    q_sp = Rotation.from_matrix(R).as_quat()  # scalar last
    q_sp = np.sign(q_sp[:, 3:]) * q_sp
    np.testing.assert_allclose(q, np.concatenate([q_sp[:, 3:], q_sp[:, :3]], 1), atol=1e-12)
    np.testing.assert_allclose(cal.matrix_from_quaternion(q), R, atol=1e-12)
    # Shepperd's branches: 180 degrees about x, y, z and a generic axis (w = 0)
    for axis in np.eye(3).tolist() + [[1.0, 2.0, -2.0]]:
        Rpi = Rotation.from_rotvec(np.pi * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
        np.testing.assert_allclose(
            cal.matrix_from_quaternion(cal.quaternion_from_matrix(Rpi)), Rpi, atol=1e-13
        )


def test_rotvec_conversions_and_derivative_at_zero():
    w = Rotation.random(30, random_state=1).as_rotvec()
    np.testing.assert_allclose(
        cal.matrix_from_rotvec(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-13
    )
    np.testing.assert_allclose(
        cal.rotvec_from_matrix(Rotation.from_rotvec(w).as_matrix()), w, atol=1e-12
    )
    tiny = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(
        cal.rotvec_from_matrix(cal.matrix_from_rotvec(tiny)), tiny, rtol=1e-6
    )
    J = jax.jacfwd(cal.matrix_from_rotvec)(jnp.zeros(3))  # d exp([w]x) / dw at 0 = generators
    for i in range(3):
        np.testing.assert_allclose(J[..., i], cal.skew(jnp.eye(3)[i]), atol=1e-15)


def test_rotation_angle_against_scipy_and_trace_formula():
    R1, R2 = random_rotations(200, 2), random_rotations(200, 3)
    ang = np.asarray(cal.rotation_angle(R1, R2))
    rel = np.einsum("nji,njk->nik", R1, R2)
    np.testing.assert_allclose(ang, Rotation.from_matrix(rel).magnitude(), atol=1e-12)
    tr = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    mid = np.abs(tr) < 0.99
    np.testing.assert_allclose(ang[mid], np.arccos(tr[mid]), atol=1e-12)
    # near 180 degrees and near 0, where the trace formula loses digits
    axes = Rotation.random(20, random_state=4).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    for target in [np.pi, np.pi - 1e-7, np.pi - 1e-4, 1e-8, 1e-5]:
        Rd = Rotation.from_rotvec(target * axes).as_matrix()
        Rb = random_rotations(20, 5)
        got = np.asarray(cal.rotation_angle(Rb, np.einsum("nij,njk->nik", Rb, Rd)))
        np.testing.assert_allclose(got, target, atol=1e-12, rtol=1e-6)
    assert float(cal.rotation_angle(np.eye(3), np.eye(3))) == 0.0


def test_rotation_shape_errors():
    with pytest.raises(ValueError, match="R1 must have shape"):
        cal.rotation_angle(np.eye(2), np.eye(3))
    with pytest.raises(ValueError, match="q must have shape"):
        cal.matrix_from_quaternion(np.ones(3))


# ----------------------------------------------------------------------------- orientation


@pytest.mark.parametrize("mount_index", range(5))
def test_orientation_noise_free_exact(mount_index):
    mount = cal.seed_mounts()[mount_index]
    st = cal.simulate_static(ROBOT, mount, jax.random.PRNGKey(0), errors=ERR)
    np.testing.assert_allclose(
        st.rho_s / G,
        [[0, 0, 1], [0, 1, 0], [0, 0, -1], [0, -1, 0], [-1, 0, 0], [1, 0, 0]],
        atol=1e-12,
    )  # the seed's six reference vectors, in its order
    fit = cal.fit_orientation(st.rho_a, st.rho_s)
    R, kappa, rho0 = cal.true_calibration(mount, ERR)
    np.testing.assert_allclose(fit.R, R, atol=1e-12)
    assert float(fit.kappa) == pytest.approx(float(kappa), abs=1e-12)
    np.testing.assert_allclose(fit.rho0, rho0, atol=1e-12)
    assert float(fit.residual_rms) < 1e-12
    assert float(cal.rotation_angle(fit.R, R)) < 1e-9


def test_orientation_more_poses_and_noise_free_random():
    rng = np.random.default_rng(6)
    poses = jnp.asarray(rng.uniform(-2, 2, (9, 6)))
    mount = sx.SensorMount(R=random_rotations(1, 7)[0], p=jnp.array([0.1, 0.2, 0.3]))
    st = cal.simulate_static(ROBOT, mount, jax.random.PRNGKey(1), poses=poses, errors=ERR)
    fit = cal.fit_orientation(st.rho_a, st.rho_s)
    R, kappa, rho0 = cal.true_calibration(mount, ERR)
    np.testing.assert_allclose(fit.R, R, atol=1e-11)
    assert float(fit.kappa) == pytest.approx(float(kappa), abs=1e-11)
    np.testing.assert_allclose(fit.rho0, rho0, atol=1e-11)


def _objective(rho_a, rho_s, R, kappa, rho0):
    e = cal.orientation_residuals(rho_a, rho_s, R, kappa, rho0)
    return float(jnp.sum(e * e))


def test_orientation_proper_rotation_when_data_suggest_a_reflection():
    rng = np.random.default_rng(8)
    R0 = random_rotations(1, 9)[0]
    rho_s = G * np.concatenate([np.eye(3), -np.eye(3)]) + rng.normal(size=(6, 3)) * 0.01
    # readings that are a *mirror image* of the reference: rho_a = F R0^T rho_s, det F = -1
    F = np.diag([1.0, 1.0, -1.0])
    rho_a = rho_s @ R0 @ F.T
    # plain Kabsch (no determinant correction) would return a reflection here
    A, S = rho_a - rho_a.mean(0), rho_s - rho_s.mean(0)
    U, _, Vt = np.linalg.svd(S.T @ A)
    assert np.linalg.det(U @ Vt) < 0
    fit = cal.fit_orientation(rho_a, rho_s)
    R = np.asarray(fit.R)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    best = _objective(rho_a, rho_s, fit.R, fit.kappa, fit.rho0)

    assert float(fit.kappa) > 0

    # independent optimum over SO(3) x (kappa > 0) x R^3: scipy from many random starts.
    # (With kappa < 0 allowed, kappa = -1 and the rotation -R0 F would fit a mirror image
    # exactly; the scale is a positive factor by definition.)
    def f(p):
        Rp = Rotation.from_rotvec(p[:3]).as_matrix()
        e = rho_s - np.exp(p[3]) * rho_a @ Rp.T - p[4:]
        return np.sum(e * e)

    starts = Rotation.random(30, random_state=10).as_rotvec()
    sp = min(minimize(f, np.concatenate([w, [0.0], np.zeros(3)])).fun for w in starts)
    assert best <= sp * (1 + 1e-8)
    assert best > 100.0  # a mirror image cannot be fitted by a rotation


def test_orientation_gauss_newton_refinement():
    st = cal.simulate_static(ROBOT, MOUNT, jax.random.PRNGKey(2), errors=NOISY)
    fit = cal.fit_orientation(st.rho_a, st.rho_s)
    refined = cal.fit_orientation(st.rho_a, st.rho_s, refine_steps=3)
    np.testing.assert_allclose(refined.R, fit.R, atol=1e-12)  # closed form is the optimum
    # from a start 10 degrees off, Gauss-Newton on so(3) converges to the closed form
    R0 = cal.matrix_from_rotvec(jnp.array([0.1, -0.12, 0.05])) @ fit.R
    R, kappa, rho0 = _gauss_newton(st.rho_a, st.rho_s, R0, fit.kappa * 1.1, fit.rho0 + 0.3, 8)
    np.testing.assert_allclose(R, fit.R, atol=1e-10)
    assert float(kappa) == pytest.approx(float(fit.kappa), abs=1e-10)
    np.testing.assert_allclose(rho0, fit.rho0, atol=1e-10)


def _orientation_run(key, samples_per_pose=1):
    st = cal.simulate_static(ROBOT, MOUNT, key, errors=NOISY, samples_per_pose=samples_per_pose)
    fit = cal.fit_orientation(st.rho_a, st.rho_s)
    R, _, _ = cal.true_calibration(MOUNT, NOISY)
    return fit, cal.rotvec_from_matrix(fit.R @ R.T)  # error in reference axes


def test_orientation_errors_shrink_with_samples():
    keys = jax.random.split(jax.random.PRNGKey(3), 40)
    errs = []
    for spp in (1, 16):  # a plain loop: the jitted cores compile once per shape
        d = [_orientation_run(k, spp)[1] for k in keys]
        errs.append(float(np.mean(np.linalg.norm(np.asarray(d), axis=1))))
    # expected 1/sqrt(samples): ratio 0.25 for 16 times the samples
    assert 0.15 < errs[1] / errs[0] < 0.35


def test_orientation_std_matches_monte_carlo():
    keys = jax.random.split(jax.random.PRNGKey(4), 500)
    fit, d = jax.jit(jax.vmap(_orientation_run))(keys)
    rms = lambda s: np.sqrt(np.mean(np.asarray(s) ** 2, axis=0))
    np.testing.assert_allclose(np.std(d, axis=0) / rms(fit.rotvec_std), 1.0, atol=0.2)
    assert np.std(fit.kappa) / rms(fit.kappa_std) == pytest.approx(1.0, abs=0.2)
    np.testing.assert_allclose(np.std(fit.rho0, axis=0) / rms(fit.rho0_std), 1.0, atol=0.2)
    # unbiased to well within the spread
    assert np.all(np.abs(np.mean(d, axis=0)) < 0.2 * np.std(d, axis=0))


def test_orientation_errors():
    rho = G * np.concatenate([np.eye(3), -np.eye(3)])
    with pytest.raises(ValueError, match="at least 3 static poses"):
        cal.fit_orientation(rho[:2], rho[:2])
    line = G * np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0]])
    with pytest.raises(ValueError, match="rho_s: the gravity directions are collinear"):
        cal.fit_orientation(line @ random_rotations(1, 11)[0], line)
    with pytest.raises(ValueError, match="rho_a: the gravity directions are collinear"):
        cal.fit_orientation(line, rho[:4])
    with pytest.raises(ValueError, match="rho_a must have shape"):
        cal.fit_orientation(rho[:, :2], rho)
    with pytest.raises(ValueError, match="rho_s must have shape"):
        cal.fit_orientation(rho, np.ones((6, 4)))
    with pytest.raises(ValueError, match="same number of rows"):
        cal.fit_orientation(rho, rho[:5])
    bad = rho.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="rho_a must not contain NaN"):
        cal.fit_orientation(bad, rho)


def test_orientation_jit_matches_eager():
    st = cal.simulate_static(ROBOT, MOUNT, jax.random.PRNGKey(5), errors=NOISY)
    a = cal.fit_orientation(st.rho_a, st.rho_s)
    b = jax.jit(cal.fit_orientation)(st.rho_a, st.rho_s)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-12)


# ----------------------------------------------------------------------------- position


def _rotation(key, errors=ERR, **kw):
    return cal.simulate_rotation(ROBOT, MOUNT, key, errors=errors, **kw)


def test_position_noise_free_exact():
    st = cal.simulate_static(ROBOT, MOUNT, jax.random.PRNGKey(0), errors=ERR)
    fit = cal.fit_orientation(st.rho_a, st.rho_s)
    ro = _rotation(jax.random.PRNGKey(1), duration=DUR)
    pos = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, fit)
    np.testing.assert_allclose(pos.l, MOUNT.p, atol=1e-10)
    assert float(pos.residual_rms) < 1e-10
    # the stacked system holds exactly at the true position
    A, b = cal.position_system(ROBOT, ro.q, ro.acc, ro.omega, cal.true_calibration(MOUNT, ERR))
    assert A.shape == (2 * ro.q.shape[0], 3)
    np.testing.assert_allclose(A @ MOUNT.p, b, atol=1e-12)


@pytest.mark.parametrize("mount_index", [0, 3])
def test_position_noise_free_other_mounts_and_speeds(mount_index):
    mount = cal.seed_mounts()[mount_index]
    ro = cal.simulate_rotation(
        ROBOT,
        mount,
        jax.random.PRNGKey(2),
        omega=jnp.array([0.5, -1.0, 2.0]),
        duration=DUR,
        errors=ERR,
    )
    pos = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, cal.true_calibration(mount, ERR))
    np.testing.assert_allclose(pos.l, mount.p, atol=1e-10)


def test_position_static_reading_cancels_bias_and_gravity_leak():
    ro = _rotation(jax.random.PRNGKey(3), duration=DUR)
    R, kappa, _ = cal.true_calibration(MOUNT, ERR)
    # static reading of each sample's configuration: same joints with axis 1 at rest
    zeros = jnp.zeros_like(ro.q)
    y0 = jax.vmap(lambda q, z: sx.accelerometer(ROBOT, q, z, z, MOUNT))(ro.q, zeros)
    static = ERR.scale * y0 + ERR.bias
    # offset unknown (rho0 = 0): exact with the static reading, biased without
    pos = cal.fit_position(
        ROBOT, ro.q, ro.acc, ro.omega, (R, kappa, jnp.zeros(3)), static_acc=static
    )
    np.testing.assert_allclose(pos.l, MOUNT.p, atol=1e-10)
    off = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, (R, kappa, jnp.zeros(3)))
    assert float(jnp.linalg.norm(off.l - MOUNT.p)) > 0.01
    # a 0.5-degree orientation error: the g-leak dominates without the static reading
    Rw = cal.matrix_from_rotvec(jnp.array([0.0, 0.5, 0.0]) * np.pi / 180) @ R
    _, _, rho0 = cal.true_calibration(MOUNT, ERR)
    with_static = cal.fit_position(
        ROBOT, ro.q, ro.acc, ro.omega, (Rw, kappa, rho0), static_acc=static
    )
    without = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, (Rw, kappa, rho0))
    e_with = float(jnp.linalg.norm(with_static.l - MOUNT.p))
    e_without = float(jnp.linalg.norm(without.l - MOUNT.p))
    assert e_with < 0.2 * e_without


def _position_run(key, duration=DUR):
    k1, k2 = jax.random.split(key)
    ro = _rotation(k2, errors=NOISY, duration=duration)
    cond = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, cal.true_calibration(MOUNT, NOISY))
    st = cal.simulate_static(ROBOT, MOUNT, k1, errors=NOISY)
    full = cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, cal.fit_orientation(st.rho_a, st.rho_s))
    return cond, full


def test_position_errors_shrink_with_samples():
    keys = jax.random.split(jax.random.PRNGKey(6), 40)
    errs = []
    R = cal.true_calibration(MOUNT, NOISY)
    for duration in (DUR, 16 * DUR):
        l = []
        for k in keys:
            ro = _rotation(k, errors=NOISY, duration=duration)
            l.append(cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, R).l)
        errs.append(float(np.mean(np.linalg.norm(np.asarray(l) - MOUNT.p, axis=1))))
    # expected 1/sqrt(samples): ratio 0.25 for 16 times the samples
    assert 0.15 < errs[1] / errs[0] < 0.35


def test_position_std_matches_monte_carlo():
    keys = jax.random.split(jax.random.PRNGKey(7), 500)
    cond, full = jax.jit(jax.vmap(_position_run))(keys)
    rms = lambda s: np.sqrt(np.mean(np.asarray(s) ** 2, axis=0))
    # given the orientation: sigma^2 (A^T A)^-1
    np.testing.assert_allclose(np.std(cond.l, axis=0) / rms(cond.std), 1.0, atol=0.2)
    # with a noisy static calibration: the propagated orientation uncertainty (std_total)
    np.testing.assert_allclose(np.std(full.l, axis=0) / rms(full.std_total), 1.0, atol=0.2)
    # ... which here dominates the residual-only std
    assert np.all(rms(full.std_total) > 2 * rms(full.std))
    for res in (cond, full):
        assert np.all(np.abs(np.mean(res.l, 0) - MOUNT.p) < 0.2 * np.std(res.l, 0))


def test_position_errors():
    ro = _rotation(jax.random.PRNGKey(8), duration=DUR)
    cal_ = cal.true_calibration(MOUNT, ERR)
    with pytest.raises(ValueError, match="omega must be nonzero"):
        cal.fit_position(ROBOT, ro.q, ro.acc, 0.0, cal_)
    with pytest.raises(ValueError, match="omega must be nonzero"):
        cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega.at[3].set(0.0), cal_)
    one = ro.config == 0
    with pytest.raises(ValueError, match="do not determine the sensor position"):
        cal.fit_position(ROBOT, ro.q[one], ro.acc[one], ro.omega[one], cal_)
    with pytest.raises(ValueError, match="q must have shape"):
        cal.fit_position(ROBOT, ro.q[:, :5], ro.acc, ro.omega, cal_)
    with pytest.raises(ValueError, match="acc must have shape"):
        cal.fit_position(ROBOT, ro.q, ro.acc[:-1], ro.omega, cal_)
    with pytest.raises(ValueError, match="omega must have shape"):
        cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega[:-1], cal_)
    with pytest.raises(ValueError, match="orientation R must have shape"):
        cal.fit_position(ROBOT, ro.q, ro.acc, ro.omega, (np.eye(2), 1.0, np.zeros(3)))
    with pytest.raises(ValueError, match="at least 2 samples"):
        cal.fit_position(ROBOT, ro.q[:1], ro.acc[:1], ro.omega[:1], cal_)


def test_axis1_speed():
    t = jnp.linspace(0.0, 2.0, 21)
    assert float(cal.axis1_speed(t, 0.3 - 0.7 * t)) == pytest.approx(-0.7, abs=1e-12)
    with pytest.raises(ValueError, match="two distinct sample times"):
        cal.axis1_speed(jnp.ones(3), jnp.arange(3.0))


# ----------------------------------------------------------------------------- log files


@pytest.mark.parametrize("suffix", [".csv", ".npz", ".mat"])
def test_io_round_trip(tmp_path, suffix):
    path = tmp_path / f"log{suffix}"
    errors = cal.AccelerometerErrors(scale=0.99, bias=jnp.array([0.02, 0.01, -0.04]))
    written = cal.write_calibration_example(path, mount=MOUNT, errors=errors, duration=DUR)
    data = cal.load_calibration_data(path)
    for name in (
        "static_pose",
        "static_acc",
        "static_up",
        "rotation_config",
        "rotation_time",
        "rotation_q",
        "rotation_acc",
    ):
        np.testing.assert_array_equal(getattr(data, name), getattr(written, name), err_msg=name)
    for f in ("a", "alpha", "d", "theta_offset"):
        np.testing.assert_array_equal(getattr(data.robot, f), getattr(ROBOT, f))
    # noise-free log: calibrating from the file recovers the mount exactly
    res = cal.calibrate_from_file(path)
    R, kappa, rho0 = cal.true_calibration(MOUNT, errors)
    np.testing.assert_allclose(res.orientation.R, R, atol=1e-11)
    assert float(res.orientation.kappa) == pytest.approx(float(kappa), abs=1e-11)
    np.testing.assert_allclose(res.position.l, MOUNT.p, atol=1e-9)
    np.testing.assert_allclose(res.omega, 1.0, atol=1e-12)
    assert (res.n_poses, res.n_static, res.n_rotation) == (6, 6, 3 * round(100 * DUR))
    text = cal.format_calibration(res)
    assert "kappa" in text and "cm" in text and path.name in text


def test_io_custom_robot_and_no_rotation(tmp_path):
    robot = sx.SixAxisDH(a=jnp.array([0.2, 0.9, 0.1, 0.0, 0.0, 0.0]))
    path = tmp_path / "log.npz"
    cal.write_calibration_example(path, robot=robot, errors=cal.AccelerometerErrors(), duration=DUR)
    assert np.allclose(cal.load_calibration_data(path).robot.a, robot.a)
    np.testing.assert_allclose(
        cal.calibrate_from_file(path).position.l, cal.seed_mounts()[0].p, atol=1e-9
    )
    data = cal.load_calibration_data(path)._replace(
        rotation_config=None, rotation_time=None, rotation_q=None, rotation_acc=None, robot=None
    )
    cal.save_calibration_data(tmp_path / "static.csv", data)
    res = cal.calibrate_from_file(tmp_path / "static.csv")
    assert res.position is None
    assert "no rotation data" in cal.format_calibration(res)


def _csv(tmp_path):
    path = tmp_path / "log.csv"
    cal.write_calibration_example(path, duration=DUR)
    return path, path.read_text().splitlines()


def _one_line_error(path, match):
    with pytest.raises(ValueError, match=match) as info:
        cal.load_calibration_data(path)
    assert "\n" not in str(info.value)


def test_io_csv_missing_and_malformed_columns(tmp_path):
    path, lines = _csv(tmp_path)
    hs = lines.index("[static]") + 1
    # drop column gy (header and rows)
    cols = lines[hs].split(",")
    j = cols.index("gy")
    cut = [
        ",".join(f for i, f in enumerate(ln.split(",")) if i != j) if hs <= k < hs + 7 else ln
        for k, ln in enumerate(lines)
    ]
    path.write_text("\n".join(cut) + "\n")
    _one_line_error(path, "missing column 'gy' of the static table")
    # a non-number in acc_x
    bad = list(lines)
    fields = bad[hs + 2].split(",")
    fields[cols.index("acc_x")] = "abc"
    bad[hs + 2] = ",".join(fields)
    path.write_text("\n".join(bad) + "\n")
    _one_line_error(path, "column 'acc_x' of the static table is not numeric: 'abc' on line")
    # a missing rotation column
    hr = lines.index("[rotation]") + 1
    bad = list(lines)
    bad[hr] = bad[hr].replace("q3", "q7")
    path.write_text("\n".join(bad) + "\n")
    _one_line_error(path, "missing column 'q3' of the rotation table")
    # non-integer pose index, non-finite value, ragged row
    bad = list(lines)
    bad[hs + 1] = "0.5" + bad[hs + 1][1:]
    path.write_text("\n".join(bad) + "\n")
    _one_line_error(path, "column 'pose' of the static table must hold integer indices")
    bad = list(lines)
    fields = bad[hr + 1].split(",")
    fields[1] = "nan"
    bad[hr + 1] = ",".join(fields)
    path.write_text("\n".join(bad) + "\n")
    _one_line_error(path, "column 'time' of the rotation table contains NaN or inf")
    bad = list(lines)
    bad[hs + 1] += ",1.0"
    path.write_text("\n".join(bad) + "\n")
    _one_line_error(path, "fields")


def test_io_npz_and_mat_errors(tmp_path, monkeypatch):
    path = tmp_path / "log.npz"
    cal.write_calibration_example(path, duration=DUR)
    arrays = dict(np.load(path))
    for drop, match in [
        ("rotation_q3", "missing column 'q3' of the rotation table"),
        ("static_acc_z", "missing column 'acc_z' of the static table"),
    ]:
        np.savez(path, **{k: v for k, v in arrays.items() if k != drop})
        _one_line_error(path, match)
    short = dict(arrays, static_gx=arrays["static_gx"][:-1])
    np.savez(path, **short)
    _one_line_error(path, "column 'gx' of the static table has 5 rows, expected 6")
    np.savez(path, **dict(arrays, static_gz=arrays["static_gz"].astype(str)))
    _one_line_error(path, "column 'gz' of the static table is not numeric")
    np.savez(path, **dict(arrays, static_gy=np.array([None] * 6, dtype=object)))
    _one_line_error(path, "column 'gy' of the static table holds Python objects")
    np.savez(path, **{k: v for k, v in arrays.items() if not k.startswith("static")})
    _one_line_error(path, "no static table")
    with pytest.raises(ValueError, match="unsupported file type '.txt'"):
        cal.load_calibration_data(tmp_path / "log.txt")
    # .mat without scipy: a clear ImportError
    mat = tmp_path / "log.mat"
    cal.write_calibration_example(mat, duration=DUR)
    monkeypatch.setitem(sys.modules, "scipy.io", None)
    with pytest.raises(ImportError, match="needs scipy"):
        cal.load_calibration_data(mat)


def test_calibrate_zero_speed_in_log_raises():
    st = cal.simulate_static(ROBOT, MOUNT, jax.random.PRNGKey(0), errors=ERR)
    ro = _rotation(jax.random.PRNGKey(1), duration=DUR)
    q = np.asarray(ro.q).copy()
    q[np.asarray(ro.config) == 1, 0] = 0.2  # configuration 1 does not turn
    data = cal.CalibrationData(
        static_pose=np.asarray(st.pose),
        static_acc=np.asarray(st.rho_a),
        static_up=np.asarray(st.rho_s) / G,
        rotation_config=np.asarray(ro.config),
        rotation_time=np.asarray(ro.t),
        rotation_q=q,
        rotation_acc=np.asarray(ro.acc),
    )
    with pytest.raises(ValueError, match="omega must be nonzero"):
        cal.calibrate(data)
