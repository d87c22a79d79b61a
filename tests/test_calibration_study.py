"""The calibration study: the planar ↔ six-axis mount mapping
(:mod:`jaxfusion.calibration.planar`) against both robots' own kinematics and accelerometer
models, and the study end to end at size "tiny"."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion.calibration as cal
from jaxfusion.robot import accelerometer as planar_accelerometer
from jaxfusion.robot import sensor_point, tcp
from jaxfusion.robot import sixaxis as sx
from jaxfusion.robot.params import TwoLinkFlexible
from jaxfusion.studies import calibration as cs

RNG = np.random.default_rng(0)
PLANAR = TwoLinkFlexible()


def matched_sixaxis(robot2: TwoLinkFlexible) -> sx.SixAxisDH:
    """A six-axis DH table whose axes 2-3 are the planar arm: axis 2 at the base origin,
    upper arm ``l1``, no elbow offset, joint 3 -> flange = ``l2`` (forearm + wrist)."""
    l1, l2 = (float(v) for v in robot2.l)
    return sx.SixAxisDH(
        a=jnp.array([0.0, l1, 0.0, 0.0, 0.0, 0.0]),
        d=jnp.array([0.0, 0.0, 0.0, l2 - 0.1, 0.0, 0.1]),
    )


def planar_state(q2, q3, qd=(0.0, 0.0), qdd=(0.0, 0.0)):
    """Six-axis axes 2-3 -> planar arm angles.  Six-axis q = 0 is the upper arm up and the
    forearm forward, and positive q2, q3 turn about base +y (forward/down), the opposite
    sense to the planar angles (+x toward +z): qa = (pi/2 - q2, -pi/2 - q3)."""
    qa = jnp.array([np.pi / 2 - q2, -np.pi / 2 - q3])
    return qa, -jnp.asarray(qd), -jnp.asarray(qdd)


def aligned_mount(axes, along, normal, angle=0.0):
    """Six-axis mount of the planar sensor at ``acc_pos = (along, normal)``, ``acc_angle``:
    sensor x along the link, sensor z along its normal, sensor y = -n_p."""
    R0 = jnp.stack([axes.along, -axes.plane_normal, axes.normal], axis=1)
    p0 = axes.joint3 + along * axes.along + normal * axes.normal
    return cal.sixaxis_from_planar(sx.SensorMount(R=R0, p=p0), jnp.zeros(2), angle, axes=axes)


# ----------------------------------------------------------------------------- mapping


def test_link_axes_default_robot():
    ax = cal.link2_axes()
    # geometry of the default table (SixAxisDH docstring): at q = 0 joint 3 is at
    # (0.175, 0, 1.59), the flange at (1.4905, 0, 1.765), flange z = base +x, x = base -z
    d = np.array([1.4905 - 0.175, 0.0, 1.765 - 1.59])  # joint 3 -> flange, base frame
    to_flange = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=float)  # rows: x_f, y_f, z_f
    u = to_flange @ d / np.linalg.norm(d)
    np.testing.assert_allclose(ax.along, u, atol=1e-12)
    np.testing.assert_allclose(ax.plane_normal, [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ax.normal, np.cross([0.0, -1.0, 0.0], u), atol=1e-12)
    j3 = to_flange @ (np.array([0.175, 0, 1.59]) - [1.4905, 0, 1.765])
    np.testing.assert_allclose(ax.joint3, j3, atol=1e-12)
    assert float(np.degrees(np.arccos(ax.along[2]))) == pytest.approx(7.58, abs=0.01)
    # constant in flange coordinates while the wrist is at zero
    for q in RNG.uniform(-1.0, 1.0, (3, 3)):
        other = cal.link2_axes(q=q)
        for a, b in zip(ax, other, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_link_axes_rejects_non_planar_arm():
    robot = sx.SixAxisDH(alpha=jnp.array([-np.pi / 2, 0.3, -np.pi / 2, np.pi / 2, -np.pi / 2, 0]))
    with pytest.raises(ValueError, match="axes 2 and 3 must be parallel"):
        cal.link2_axes(robot)
    with pytest.raises(ValueError, match="tcp must have shape"):
        cal.link2_axes(tcp=(0.0, 0.0))


def test_matched_robot_same_tcp():
    robot6 = matched_sixaxis(PLANAR)
    for q2, q3 in RNG.uniform(-1.2, 1.2, (5, 2)):
        _, pf = sx.fk(robot6, jnp.array([0.0, q2, q3, 0, 0, 0]))
        qa, _, _ = planar_state(q2, q3)
        np.testing.assert_allclose(np.asarray(pf)[[0, 2]], tcp(PLANAR, qa), atol=1e-12)
        assert abs(float(pf[1])) < 1e-12


def test_mapping_agrees_with_planar_accelerometer_model():
    """A six-axis sensor at the planar mount reads, in its x and z axes, exactly what the
    planar accelerometer model predicts — moving arm, every mount offset and angle."""
    robot6 = matched_sixaxis(PLANAR)
    ax = cal.link2_axes(robot6)
    np.testing.assert_allclose(ax.plane_normal, [0.0, -1.0, 0.0], atol=1e-12)
    for _ in range(4):
        a, b = RNG.uniform(0.3, 1.3), RNG.uniform(-0.1, 0.1)
        angle = RNG.uniform(-0.5, 0.5)
        mount = aligned_mount(ax, a, b, angle)
        robot2 = PLANAR.replace(acc_pos=jnp.array([a, b]), acc_angle=angle)
        q2, q3 = RNG.uniform(-1.0, 1.0, 2)
        qd, qdd = RNG.uniform(-1.5, 1.5, 2), RNG.uniform(-3.0, 3.0, 2)
        q = jnp.array([0.0, q2, q3, 0, 0, 0])
        qd6 = jnp.array([0.0, *qd, 0, 0, 0])
        qdd6 = jnp.array([0.0, *qdd, 0, 0, 0])
        qa, qda, qdda = planar_state(q2, q3, qd, qdd)
        # the sensor point
        _, ps = sx.sensor_pose(robot6, q, mount)
        np.testing.assert_allclose(np.asarray(ps)[[0, 2]], sensor_point(robot2, qa), atol=1e-12)
        # the reading (proper acceleration in sensor axes; planar sensor x, z = 3-D x, z)
        y6 = sx.accelerometer(robot6, q, qd6, qdd6, mount)
        y2 = planar_accelerometer(robot2, qa, qda, qdda)
        np.testing.assert_allclose(np.asarray(y6)[[0, 2]], y2, atol=1e-10)
        assert abs(float(y6[1])) < 1e-10


def test_mapping_of_pure_in_plane_offset_and_rotation():
    ax = cal.link2_axes()
    nominal = cal.seed_mounts()[2]
    # 1 cm along the link axis and 5 mm along its normal
    moved = sx.SensorMount(R=nominal.R, p=nominal.p + 0.01 * ax.along + 0.005 * ax.normal)
    dpos, dangle = cal.planar_from_sixaxis(nominal, moved)
    np.testing.assert_allclose(dpos, [0.01, 0.005], atol=1e-14)
    assert abs(float(dangle)) < 1e-14
    # flange +z (the forearm direction) is 7.6 degrees off the link axis of the default robot
    dz = sx.SensorMount(R=nominal.R, p=nominal.p + jnp.array([0.0, 0.0, 0.01]))
    expected = 0.01 * np.array([ax.along[2], ax.normal[2]])
    np.testing.assert_allclose(cal.planar_from_sixaxis(nominal, dz)[0], expected, atol=1e-14)
    # out of the arm plane: no planar counterpart
    side = sx.SensorMount(R=nominal.R, p=nominal.p + 0.02 * ax.plane_normal)
    np.testing.assert_allclose(cal.planar_from_sixaxis(nominal, side)[0], 0.0, atol=1e-14)
    # 2 degrees about the plane normal (base -y): +2 degrees of acc_angle; a tilt about the
    # link axis changes nothing
    turn = cal.matrix_from_rotvec(np.radians(2.0) * ax.plane_normal)
    turned = sx.SensorMount(R=turn @ nominal.R, p=nominal.p)
    assert float(cal.planar_from_sixaxis(nominal, turned)[1]) == pytest.approx(np.radians(2.0))
    tilt = cal.matrix_from_rotvec(np.radians(3.0) * ax.along)
    tilted = sx.SensorMount(R=tilt @ nominal.R, p=nominal.p)
    assert abs(float(cal.planar_from_sixaxis(nominal, tilted)[1])) < 1e-14
    # the sign convention through the planar model: a positive acc_angle turns the sensor
    # axes toward +z, so a still sensor on a horizontal link reads gravity turned back
    robot6 = matched_sixaxis(PLANAR)
    ax6 = cal.link2_axes(robot6)
    q = jnp.array([0.0, 0.0, 0.0, 0, 0, 0])  # forearm horizontal
    y0 = sx.accelerometer(robot6, q, jnp.zeros(6), jnp.zeros(6), aligned_mount(ax6, 1.0, 0.0))
    y1 = sx.accelerometer(robot6, q, jnp.zeros(6), jnp.zeros(6), aligned_mount(ax6, 1.0, 0.0, 0.1))
    np.testing.assert_allclose(y0, [0.0, 0.0, 9.81], atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(y1)[[0, 2]], 9.81 * np.array([np.sin(0.1), np.cos(0.1)]), atol=1e-12
    )


def test_mapping_round_trips():
    ax = cal.link2_axes()
    for nominal in cal.seed_mounts():
        dpos = RNG.normal(scale=0.02, size=2)
        dangle = RNG.normal(scale=0.05)
        mount = cal.sixaxis_from_planar(nominal, dpos, dangle, axes=ax)
        back = cal.planar_from_sixaxis(nominal, mount, axes=ax)
        np.testing.assert_allclose(back[0], dpos, atol=1e-14)
        assert float(back[1]) == pytest.approx(dangle, abs=1e-14)
        again = cal.sixaxis_from_planar(nominal, *back, axes=ax)
        np.testing.assert_allclose(again.R, mount.R, atol=1e-14)
        np.testing.assert_allclose(again.p, mount.p, atol=1e-14)
        # the in-plane error keeps the mount a proper rotation and off the plane normal
        assert float(jnp.dot(mount.p - nominal.p, ax.plane_normal)) == pytest.approx(0, abs=1e-15)
        assert float(cal.rotation_angle(nominal.R, mount.R)) == pytest.approx(abs(dangle))


def test_true_mounts():
    nominal, true = cal.seed_mounts(), cs.true_mounts("seed")
    for i, (n, t) in enumerate(zip(nominal, true, strict=True)):
        ang = np.degrees(float(cal.rotation_angle(n.R, t.R)))
        assert ang == pytest.approx(cs.SEED_RESULTS["angle_deg"][i], abs=1e-10)
        np.testing.assert_allclose(100 * (t.p - n.p), cs.SEED_RESULTS["delta_cm"][i], atol=1e-10)
    for n, t in zip(nominal, cs.true_mounts("none"), strict=True):
        np.testing.assert_array_equal(n.R, t.R)


def test_bad_arguments():
    with pytest.raises(ValueError, match="size must be one of"):
        cs.calibration_study(size="huge", progress=False)
    with pytest.raises(ValueError, match="size must be one of"):
        cs.calibration_settings("medium")
    with pytest.raises(ValueError, match="mount_deviation must be one of"):
        cs.calibration_study(size="tiny", mount_deviation="random", progress=False)
    with pytest.raises(ValueError, match="dpos must have shape"):
        cal.sixaxis_from_planar(cal.seed_mounts()[0], jnp.zeros(3), 0.0)


# ----------------------------------------------------------------------------- the study


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration")
    return cs.calibration_study(size="tiny", out=str(out), seed=0, progress=False), out


def test_study_tiny_files_and_table(tiny):
    result, out = tiny
    names = {
        "calibration.md",
        "calibration.json",
        "calibration_errors.png",
        "calibration_payoff.png",
    }
    assert {p.name for p in out.iterdir()} >= names
    assert sorted(result.files) == sorted(str(out / n) for n in names)
    text = cs.format_table(result)
    assert (out / "calibration.md").read_text() == text + "\n"
    assert result.monte_carlo is None  # tiny: one run
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert len(rows) == 10  # five mountings in each of the two tables
    for m in result.mountings:
        orient = next(ln for ln in rows if ln.startswith(f"| {m.test} |"))
        assert float(orient.split("|")[2]) == pytest.approx(m.angle_true_deg, abs=5e-4)
    data = json.loads((out / "calibration.json").read_text())
    assert len(data["mountings"]) == 5
    run = result.payoff.runs[0]
    assert data["payoff"]["runs"][0]["rmse_nominal_mm"] == run.rmse_nominal_mm
    assert data["mountings"][0]["err_norm_cm"] == result.mountings[0].err_norm_cm


def test_study_tiny_calibration_accuracy(tiny):
    """Each component of the position error l̂ − l_true lies within 4 of its reported
    standard deviations ``std_total`` (15 components: a 4σ bound fails by chance with
    probability ~1e-3 for a Gaussian error with the reported std); the orientation error
    angle |δ| within 4 √(Σ σ_i²) of the reported rotation-vector stds σ_i (E|δ|² = Σ σ_i²);
    against the nominal the seed's mounting deviation shows up
    (to 0.1°: the estimate's own error); the scale is the sensor's 1/(1 + 1.5 %) to 1e-3."""
    result, _ = tiny
    ms = result.mountings
    assert len(ms) == 5
    for m in ms:
        i = m.test - 1
        assert 0.0 < m.angle_true_deg < 4 * float(np.linalg.norm(m.rotvec_std_deg))
        assert m.angle_nominal_deg == pytest.approx(cs.SEED_RESULTS["angle_deg"][i], abs=0.1)
        np.testing.assert_array_less(np.abs(m.err_cm), 4 * m.std_total_cm)
        assert m.err_norm_cm == pytest.approx(float(np.linalg.norm(m.err_cm)), rel=1e-12)
        np.testing.assert_allclose(m.delta_cm, m.l_cm - m.nominal_p_cm, atol=1e-12)
        assert np.all(m.std_total_cm >= m.std_cm) and np.all(m.std_cm > 0)
        assert m.kappa == pytest.approx(1 / 1.015, abs=1e-3)


def test_study_tiny_payoff(tiny):
    """SIM3's planar mount error is (10, -5) mm and 2°; the calibrated mounts bring the TCP
    error below half the nominal one's and to within a factor 2 of the true mount's."""
    result, _ = tiny
    p = result.payoff
    np.testing.assert_allclose(p.mount_dpos_mm, [10.0, -5.0], atol=1e-9)
    assert p.mount_dangle_deg == pytest.approx(2.0)
    run = p.runs[0]
    assert run.scenario == "SIM3-cal" and not run.biases and len(p.runs) == 1
    assert run.rmse_true_mm < run.rmse_nominal_mm
    assert len(run.rmse_calibrated_mm) == 5
    for v in run.rmse_calibrated_mm:
        assert v < 0.5 * run.rmse_nominal_mm
        assert v < 2.0 * run.rmse_true_mm
    for c in p.calibrated:
        assert abs(c.residual_dangle_deg) < 0.1
        assert np.all(np.abs(c.residual_dpos_mm) < 5.0)
        np.testing.assert_allclose(c.residual_dpos_mm, c.dpos_mm - p.mount_dpos_mm, atol=1e-9)
