"""The identification study at size tiny: the stiffness-only case (k 20 % low, d 30 % high)
identified from encoders, accelerometer and torques lowers the TCP RMSE on another record by
at least 10×, the estimates land within 3 standard errors of the truth, and the files exist."""

import os

import numpy as np
import pytest

from jaxfusion.studies._tables import identify_table
from jaxfusion.studies.identify import identify_study


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("identify")
    return identify_study("tiny", out=str(out), progress=False)


def test_stiffness_case_beats_the_nominal_model_tenfold(result):
    (case,) = result.cases
    assert case.name == "stiffness" and case.names == ("k", "d")
    assert case.rmse_nominal >= 10 * case.rmse_identified
    assert case.rmse_identified < 3 * case.rmse_true + 0.01
    for n in case.names:
        err = np.abs(case.identified[n] - case.true[n])
        assert np.all(err < 3 * case.std[n]), (n, case.identified[n], case.true[n], case.std[n])
    assert not case.identifiability.near_singular
    assert case.ranking == ()  # tiny ranks nothing (the sensitivities are test_fit's)


def test_files_and_table(result):
    names = {os.path.basename(f) for f in result.files}
    assert {"identify.md", "identify.json", "identify_loss.png", "identify_errors.png"} <= names
    table = identify_table(result)
    assert "| stiffness | k |" in table and "condition number" in table


def test_unknown_case_is_an_error():
    with pytest.raises(ValueError, match="cases: unknown case 'nope'"):
        identify_study("tiny", cases=["nope"])


def _zero_log(path, n):
    t = 5e-4 * np.arange(n)
    cols = np.column_stack([t] + [np.zeros(n)] * 6)
    np.savetxt(path, cols, delimiter=",", header="t,tau1,tau2,qm1,qm2,acc_x,acc_z", comments="")
    return str(path)


def test_robot_file_round_trip_and_errors(tmp_path):
    import json

    from jaxfusion.robot import TwoLinkFlexible
    from jaxfusion.studies.identify import read_robot, robot_to_json

    r = TwoLinkFlexible().replace(k=[9e5, 8e4], acc_angle=0.03)
    path = tmp_path / "robot.json"
    path.write_text(json.dumps(robot_to_json(r)))
    back = read_robot(str(path))
    np.testing.assert_array_equal(back.k, r.k)
    np.testing.assert_array_equal(back.acc_angle, r.acc_angle)
    np.testing.assert_array_equal(back.m, r.m)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "jaxfusion.robot/1", "fields": {"k": [1.0]}}))
    with pytest.raises(ValueError, match="field 'k' must be finite with shape"):
        read_robot(str(bad))
    bad.write_text(json.dumps({"format": "jaxfusion.robot/1", "fields": {"kk": [1.0]}}))
    with pytest.raises(ValueError, match="unknown robot field 'kk'"):
        read_robot(str(bad))


def test_cli_identify_and_estimate_bad_input(tmp_path, capsys):
    from jaxfusion.cli import main

    log = _zero_log(tmp_path / "log.csv", 50)
    out = str(tmp_path / "out")
    assert main(["identify", "--data", log, "--params", "k,bogus", "--out", out]) == 2
    assert "names: unknown robot parameter 'bogus'" in capsys.readouterr().err
    short = _zero_log(tmp_path / "short.csv", 3)
    assert main(["identify", "--data", short, "--params", "k,d", "--out", out]) == 2
    assert "too short to identify 4 parameters" in capsys.readouterr().err
    (tmp_path / "r.json").write_text("{}")
    robot = str(tmp_path / "r.json")
    assert main(["estimate", "--data", log, "--robot", robot, "--out", out]) == 2
    assert "not a robot file" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(out, "robot.json"))
