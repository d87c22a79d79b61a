"""Every ``jaxfusion`` subcommand at size ``tiny``, in-process (float64, conftest).

``jaxfusion demo --size tiny`` runs first (module fixture) and compiles every study's programs
at the sizes of the study tests (the persistent compilation cache is shared with them); the
``simulate``, ``study`` and ``estimate`` runs after it use the same seeds and sizes, so they
must reproduce the demo's numbers exactly, and each is also checked against an independent
computation.
"""

import contextlib
import io as _io
import json
import os
import re

import numpy as np
import pytest

import jaxfusion.calibration as cal
from jaxfusion import io as jio
from jaxfusion.cli import main
from jaxfusion.robot.params import TwoLinkFlexible
from jaxfusion.studies._tables import observers_table

SECTIONS = (
    "## 1. Simulation (SIM1–SIM3)",
    "## 2. Observers OBS1–OBS6",
    "## 3. Covariances: the COV table",
    "## 4. EM vs gradient optimisation vs Alt. 2",
    "## 5. Accelerometer calibration",
    "## 6. Identifying the robot model through the filter",
)


def run_cli(argv):
    """``main(argv)`` in-process: ``(exit code, stdout, stderr)``."""
    out, err = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def assert_cli_error(rc, out, err, fragment):
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("jaxfusion: error:"), err
    assert fragment in lines[0] and "Traceback" not in err + out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    rc, out, err = run_cli(["demo", "--size", "tiny", "--no-timing", "--out", str(d)])
    assert rc == 0, err
    return d, out


def _rms(e, mask):
    return float(np.sqrt(np.mean(np.asarray(e)[np.asarray(mask, dtype=bool)] ** 2)))


def test_demo_report(demo):
    """The report has every section, every figure it links exists, it carries each study's
    table verbatim, and its discussion's numbers are those of the studies' JSON files."""
    d, out = demo
    report = (d / "report.md").read_text()
    assert f"report: {d / 'report.md'}" in out
    pos = [report.index(s) for s in SECTIONS]
    assert pos == sorted(pos)
    links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", report)
    assert len(links) == 1 + 3 * 3 + 2 + 2 + 2 + 2  # path, 3 per SIM, cov, em, calib., identify
    for link in links:
        assert (d / link).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", link
    for md in ("observers/SIM1/observers.md", "covariance/cov_table.md", "em/em.md",
               "calibration/calibration.md"):  # fmt: skip
        assert (d / md).read_text() in report, md
    for name in ("SIM1", "SIM2", "SIM3"):
        js = json.loads((d / "observers" / name / "observers.json").read_text())
        rows = [r for r in js["rows"] if r["rmse_mm"] is not None]
        best = min(rows, key=lambda r: r["rmse_mm"])
        assert f"the best observer is {best['observer']}" in report
        assert f"with {best['rmse_mm']:.4f} mm" in report
        assert all(r["us_per_step"] is None for r in js["rows"])  # --no-timing
    cov = json.loads((d / "covariance" / "cov_table.json").read_text())
    for s, row in cov["table"].items():
        best = min(row, key=row.get)
        assert f"On {s} the lowest error is with {best} ({row[best]:.4f} mm)" in report


def test_simulate(demo, tmp_path):
    """``simulate --size tiny`` reproduces the demo's SIM2 record, and its printed baseline
    error is the rigid two-link kinematics (numpy) of the logged motor angles."""
    d, _ = demo
    rc, out, err = run_cli(["simulate", "--scenario", "SIM2", "--size", "tiny", "--out",
                            str(tmp_path)])  # fmt: skip
    assert rc == 0, err
    for f in ("log.npz", "log.csv", "path.png"):
        assert f"wrote {tmp_path / f}" in out
    ours, theirs = np.load(tmp_path / "log.npz"), np.load(d / "simulate/SIM2/log.npz")
    for k in theirs.files:
        np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)
    rec = jio.read_log(str(tmp_path / "log.npz"))
    l1, l2 = (float(v) for v in TwoLinkFlexible().l)
    q = rec.y[:, 0:2]
    p = np.stack([l1 * np.cos(q[:, 0]) + l2 * np.cos(q[:, 0] + q[:, 1]),
                  l1 * np.sin(q[:, 0]) + l2 * np.sin(q[:, 0] + q[:, 1])], axis=1)  # fmt: skip
    e = 1000 * np.linalg.norm(p - rec.tcp, axis=1)
    m = re.search(r"rigid kinematics\) rms error ([\d.]+) mm", out)
    assert float(m.group(1)) == pytest.approx(_rms(e, rec.eval_mask), abs=5e-4)  # 3 decimals
    assert out.startswith(f"SIM2: {rec.t.shape[0]} samples")


def test_study_observers(demo, tmp_path):
    """``study observers`` gives the demo's errors to the last digit and prints its table."""
    d, _ = demo
    rc, out, err = run_cli(["study", "observers", "--scenario", "SIM1", "--size", "tiny",
                            "--no-timing", "--out", str(tmp_path)])  # fmt: skip
    assert rc == 0, err
    ours = json.loads((tmp_path / "observers.json").read_text())
    demo_rows = json.loads((d / "observers/SIM1/observers.json").read_text())["rows"]
    assert [r["rmse_mm"] for r in ours["rows"]] == [r["rmse_mm"] for r in demo_rows]
    assert (tmp_path / "observers.md").read_text() in out
    assert "| OBS2 | EKS, model 1 | no |" in out


def test_observer_timing(demo):
    """With timing on (the CLI's default), the real-time factor is Ts / (µs per step) and the
    offline smoother has no timing.  One observer per online stepper (EKF, particle filter,
    linear observer) and the smoother: each timed observer compiles its own online step, so
    all twelve rows would only repeat these; the errors are the demo's all the same."""
    from jaxfusion.studies import observers as obs
    from jaxfusion.studies.sizes import observer_path

    d, _ = demo
    specs = [s for s in obs.OBSERVERS if s.name in ("OBS1", "OBS2", "OBS4", "OBS6")]
    r = obs.observer_study("SIM1", seed=0, path=observer_path("tiny"), observers=specs,
                           biases=(False,), timing=True, progress=False)  # fmt: skip
    demo_rows = json.loads((d / "observers/SIM1/observers.json").read_text())["rows"]
    want = {x["observer"]: x["rmse_mm"] for x in demo_rows if not x["bias"]}
    assert [x.observer for x in r.rows] == ["OBS1", "OBS2", "OBS4", "OBS6"]
    for x in r.rows:
        assert x.rmse_mm == want[x.observer], x.observer
        if x.observer == "OBS2":
            assert x.us_per_step is None and x.realtime_factor is None
        else:
            assert x.us_per_step > 0
            assert x.realtime_factor == pytest.approx(1e6 * r.Ts / x.us_per_step)
    assert "| offline |" in observers_table(r)


@pytest.mark.parametrize(
    ("name", "md"),
    [("covariance", "cov_table.md"), ("em", "em.md"), ("calibration", "calibration.md")],
)
def test_study_reproduces_the_demo(demo, tmp_path, name, md):
    d, _ = demo
    rc, out, err = run_cli(["study", name, "--size", "tiny", "--out", str(tmp_path)])
    assert rc == 0, err
    table, wrote = out.rsplit("\n\nwrote ", 1)
    assert table + "\n" == (tmp_path / md).read_text() == (d / name / md).read_text()
    for f in wrote.strip().split(", "):
        assert os.path.getsize(f) > 0, f


@pytest.mark.parametrize("observer", ["OBS3", "OBS6"])
def test_estimate(demo, tmp_path, observer):
    """``estimate`` on the demo's SIM1 log: the CSV holds the estimate at the log's times and
    the printed error is that of the CSV against the logged TCP (numpy)."""
    d, _ = demo
    data = str(d / "simulate/SIM1/log.npz")
    rc, out, err = run_cli(["estimate", "--data", data, "--observer", observer, "--out",
                            str(tmp_path)])  # fmt: skip
    assert rc == 0, err
    est = np.loadtxt(tmp_path / "tcp_estimate.csv", delimiter=",", skiprows=1)
    rec = jio.read_log(data)
    np.testing.assert_allclose(est[:, 0], rec.t, rtol=1e-9)
    e = 1000 * np.linalg.norm(est[:, 1:3] - rec.tcp, axis=1)
    m = re.search(rf"{observer} on (\d+) samples .* rms ([\d.]+) mm, max ([\d.]+) mm", out)
    assert int(m.group(1)) == rec.t.shape[0]
    assert float(m.group(2)) == pytest.approx(_rms(e, rec.eval_mask), abs=2e-3)
    # the same record, robot and observer as in the demo's observer study (3 decimals printed)
    demo_obs = json.loads((d / "observers/SIM1/observers.json").read_text())
    row = next(r for r in demo_obs["rows"] if r["observer"] == observer and not r["bias"])
    assert float(m.group(2)) == pytest.approx(row["rmse_mm"], abs=5e-4)


def test_calibrate(tmp_path):
    """``calibrate`` on a noise-free example file recovers the mount it was written with."""
    path = tmp_path / "cal.csv"
    mount = cal.seed_mounts()[1]
    cal.write_calibration_example(path, mount=mount, errors=cal.AccelerometerErrors())
    rc, out, err = run_cli(["calibrate", "--data", str(path)])
    assert rc == 0, err
    m = re.search(r"l = \(([-+\d., ]+)\) cm", out)
    l_cm = np.array([float(v) for v in m.group(1).split(",")])
    np.testing.assert_allclose(l_cm, 100 * np.asarray(mount.p), atol=0.006)  # two decimals
    assert out == cal.format_calibration(cal.calibrate_from_file(path)) + "\n"


def test_errors_exit_2_with_one_line(tmp_path):
    rc, out, err = run_cli(["study", "observers", "--scenario", "SIM9", "--out", str(tmp_path)])
    assert_cli_error(rc, out, err, "scenario")
    rc, out, err = run_cli(["study", "nothing", "--out", str(tmp_path)])
    assert_cli_error(rc, out, err, "study must be one of")
    rc, out, err = run_cli(["estimate", "--data", str(tmp_path / "none.npz")])
    assert_cli_error(rc, out, err, "not found")
    rc, out, err = run_cli(["demo", "--size", "huge"])  # argparse's error, one line too
    assert_cli_error(rc, out, err, "--size: invalid choice: 'huge'")
