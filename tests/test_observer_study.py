"""The observer study end to end on a short SIM1 record (OBS1–OBS6 vs the baseline)."""

import json

import jax
import pytest

from jaxfusion.cli import main
from jaxfusion.studies.observers import OBSERVERS, format_table, observer_study
from jaxfusion.studies.sizes import observer_path


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("obs")
    r = observer_study(
        "SIM1", out=str(out), path=observer_path("tiny"), num_particles=100, timing=False,
        progress=False,
    )  # fmt: skip
    return r, out


def test_every_observer_beats_the_baseline_on_sim1(result):
    r, _ = result
    base = r["baseline"]["rmse_mm"]
    assert base > 1.0  # the flexible gearbox makes the motor-angle TCP mm-wrong
    rows = {(x["observer"], x["bias"]): x for x in r["rows"]}
    assert {s.name for s in OBSERVERS} == {o for o, _ in rows}
    for (name, bias), row in rows.items():
        if row["rmse_mm"] is None:  # a model where no observer gain exists
            assert (name, bias) == ("OBS6", True) and row["note"] == "not observable"
            continue
        assert row["finite"]
        if not bias:
            # A wide margin: at least 4x better than the baseline.
            assert row["rmse_mm"] < 0.25 * base, (name, row["rmse_mm"], base)
    # Model 1 with no model error: the EKF is far better still, the smoother better than it.
    assert rows[("OBS1", False)]["rmse_mm"] < 0.02 * base
    assert rows[("OBS2", False)]["rmse_mm"] <= rows[("OBS1", False)]["rmse_mm"]


def test_table_and_figures_are_written(result):
    r, out = result
    names = {p.name for p in out.iterdir()}
    assert {"observers.md", "observers.json", "errors.png", "paths_bias0.png"} <= names
    table = (out / "observers.md").read_text()
    assert "baseline" in table and "OBS1" in table and table == format_table(r) + "\n"
    data = json.loads((out / "observers.json").read_text())
    assert data["scenario"] == "SIM1" and len(data["rows"]) == len(r["rows"])


def test_online_timing_is_reported(tmp_path):
    jax.config.update("jax_enable_x64", True)
    from jaxfusion.studies.observers import ObserverSpec

    spec = [ObserverSpec("OBS1", "EKF, model 1", "nonlinear", "ekf")]
    r = observer_study("SIM1", path=observer_path("tiny"), observers=spec, biases=(False,),
                       progress=False)  # fmt: skip
    row = r["rows"][0]
    assert row["us_per_step"] > 0 and row["realtime_factor"] > 0


def test_cli_study_observers_and_bad_scenario(tmp_path, capsys):
    assert main(["study", "observers", "--scenario", "SIM9", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxfusion: error: scenario")
