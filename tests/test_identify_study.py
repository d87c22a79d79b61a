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
    assert set(case.ranking) == {"k[0]", "k[1]", "d[0]", "d[1]"}


def test_files_and_table(result):
    names = {os.path.basename(f) for f in result.files}
    assert {"identify.md", "identify.json", "identify_loss.png", "identify_errors.png"} <= names
    table = identify_table(result)
    assert "| stiffness | k |" in table and "condition number" in table


def test_unknown_case_is_an_error():
    with pytest.raises(ValueError, match="cases: unknown case 'nope'"):
        identify_study("tiny", cases=["nope"])
