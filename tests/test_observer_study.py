"""The observer study end to end on a short record (OBS1–OBS6 vs the baseline), float64.

One run per module on SIM1 (every observer, with and without bias states) and one on SIM2
(OBS1 only), at the ``tiny`` path the CLI and ``run_demo`` use (shared compiled programs).
"""

import json

import jax
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import models, sim
from jaxfusion.studies.observers import OBSERVERS, format_table, observer_study
from jaxfusion.studies.sizes import observer_path

OBS1 = [s for s in OBSERVERS if s.name == "OBS1"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("obs")
    r = observer_study(
        "SIM1", out=str(out), path=observer_path("tiny"), timing=False,
        progress=False,
    )  # fmt: skip
    return r, out


@pytest.fixture(scope="module")
def sim2():
    return observer_study("SIM2", path=observer_path("tiny"), observers=OBS1, biases=(False,),
                          timing=False, progress=False)  # fmt: skip


def _record(name):
    sc = sim.get_scenario(name)
    traj = sim.make_trajectory(sc.nominal, sc.Ts, observer_path("tiny"))
    return sc, traj, sim.simulate_jit(sc, traj, jax.random.PRNGKey(0))


def _rmse(p, log):
    e = 1000 * np.linalg.norm(np.asarray(p) - np.asarray(log.tcp), axis=1)
    m = np.asarray(log.eval_mask, dtype=bool)
    return float(np.sqrt(np.mean(e[m] ** 2)))


def test_baseline_and_obs1_against_a_direct_computation(result):
    """The baseline from the two-link kinematics written out in numpy, OBS1 from ``jf.ekf``
    on the same record: equal to rounding (1e-9 relative; the same float64 arithmetic)."""
    r, _ = result
    sc, traj, log = _record("SIM1")
    rb = sc.nominal
    l1, l2 = (float(v) for v in rb.l)
    q = np.asarray(log.y[:, 0:2])
    p_base = np.stack([l1 * np.cos(q[:, 0]) + l2 * np.cos(q[:, 0] + q[:, 1]),
                       l1 * np.sin(q[:, 0]) + l2 * np.sin(q[:, 0] + q[:, 1])], axis=1)  # fmt: skip
    assert r.baseline_rmse_mm == pytest.approx(_rmse(p_base, log), rel=1e-9)
    model = models.nonlinear(rb, sc.Ts, qa0=traj.qa[0])
    ys, us = models.model_data("nonlinear", rb, sc.Ts, log)
    p = models.tcp_from_states(rb, jf.ekf(model, ys, us).filtered_means)
    assert r.row("OBS1").rmse_mm == pytest.approx(_rmse(p, log), rel=1e-9)
    assert r.samples == log.t.shape[0] and r.Ts == sc.Ts


def test_every_observer_beats_the_baseline_on_sim1(result):
    r, _ = result
    base = r.baseline_rmse_mm
    assert base > 1.0  # the flexible gearbox makes the motor-angle TCP mm-wrong
    rows = {(x.observer, x.bias): x for x in r.rows}
    assert set(rows) == {(s.name, b) for s in OBSERVERS for b in (False, True)}
    for (name, bias), row in rows.items():
        if row.rmse_mm is None:  # a model where no observer gain exists
            assert (name, bias) == ("OBS6", True) and row.note == "not observable"
            continue
        assert row.us_per_step is None and row.realtime_factor is None  # timing=False
        assert 0 < row.rmse_mm <= row.max_mm
        if not bias:  # a wide margin: at least 4x better than the baseline
            assert row.rmse_mm < 0.25 * base, (name, row.rmse_mm, base)
        assert row.rmse_mm < base, (name, bias, row.rmse_mm, base)
    # Model 1 with no model error: the EKF is far better still, the smoother better than it.
    assert rows["OBS1", False].rmse_mm < 0.02 * base
    assert rows["OBS2", False].rmse_mm <= rows["OBS1", False].rmse_mm
    # Beyond the seed: at 0.5 ms the model is nearly linear over a step, so the UKF is the EKF
    # and the IEKS's relinearisation changes the EKS's estimate little.
    assert rows["UKF", False].rmse_mm == pytest.approx(rows["OBS1", False].rmse_mm, rel=0.05)
    assert rows["IEKS", False].rmse_mm <= 1.05 * rows["OBS2", False].rmse_mm


def test_bias_rows_against_the_baseline_and_the_rows_without(result):
    """SIM1 has no sensor biases, so bias states only add unknowns, which the 2 s tiny record
    cannot pin down: each bias row is worse than the same observer without them, yet still at
    most half the baseline's error (the bias states' prior std, 5e-4 rad on the motor angles
    (``models._common.BIAS_PRIOR_STD``), is worth up to ~1 mm at the TCP of the ~2 m arm; the
    gearbox deflection costs the baseline ~5 mm)."""
    r, _ = result
    for s in OBSERVERS:
        with_b, without = r.row(s.name, True), r.row(s.name, False)
        if with_b.rmse_mm is not None:
            assert without.rmse_mm < with_b.rmse_mm < 0.5 * r.baseline_rmse_mm, format_table(r)


def test_sim1_below_sim2(result, sim2):
    """SIM2's dynamic-model error dominates the EKF's error (the seed: 0.02 vs 1.1 mm); on the
    short tiny record a factor 5 is a wide margin."""
    r, _ = result
    assert sim2.scenario == "SIM2" and len(sim2.rows) == 1
    assert r.row("OBS1").rmse_mm < 0.2 * sim2.row("OBS1").rmse_mm


def test_table_json_and_figures(result):
    r, out = result
    names = {p.name for p in out.iterdir()}
    files = {"observers.md", "observers.json", "errors.png", "paths_bias0.png", "paths_bias1.png"}
    assert files <= names and {p.rsplit("/", 1)[-1] for p in r.files} == files
    table = (out / "observers.md").read_text()
    assert table == format_table(r) + "\n"
    cells = {}
    for line in table.splitlines():
        c = [x.strip() for x in line.strip("|").split("|")]
        if c[0] in {s.name for s in OBSERVERS}:
            cells[c[0], c[2] == "yes"] = c
        if line.startswith("| baseline"):
            assert float(c[3]) == pytest.approx(r.baseline_rmse_mm, abs=5e-4)
    for x in r.rows:
        if x.rmse_mm is not None:  # three decimals in the table
            assert float(cells[x.observer, x.bias][3]) == pytest.approx(x.rmse_mm, abs=5e-4)
            assert float(cells[x.observer, x.bias][4]) == pytest.approx(x.max_mm, abs=5e-4)
    data = json.loads((out / "observers.json").read_text())
    assert data["scenario"] == "SIM1" and len(data["rows"]) == len(r.rows)
    assert data["rows"][0]["rmse_mm"] == r.rows[0].rmse_mm
    # the traces the figures are drawn from
    p = r.traces.estimates["OBS1", False]
    assert p.shape == (r.samples, 2)
    np.testing.assert_allclose(r.traces.errors["OBS1", False],
                               1000 * np.linalg.norm(p - r.traces.tcp, axis=1))  # fmt: skip
