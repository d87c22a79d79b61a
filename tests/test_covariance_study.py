"""The covariance study (DESIGN §6) end to end at size "tiny" (float64, conftest).

The study runs once per module (compile-bound: the EKF gradient scan on model 1 and the
closed-loop simulator).
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import models, sim
from jaxfusion.studies.covariance import SEED_TABLE, covariance_study
from jaxfusion.studies.sizes import covariance_settings

SIMS = ("SIM1", "SIM2", "SIM3")
COVS = ("COV1", "COV2", "COV3", "COV4", "COV5")
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cov(tmp_path_factory):
    out = tmp_path_factory.mktemp("cov")
    return covariance_study("tiny", out=str(out), progress=False), out


def _spd(M):
    M = np.asarray(M, dtype=float)
    return np.allclose(M, M.T, rtol=1e-12, atol=0) and np.linalg.eigvalsh(M).min() > 0


def test_covariance_study_files(cov):
    res, out = cov
    names = ("cov_table.md", "cov_table.json", "cov_heatmap.png", "cov_training.png")
    for name in names:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "cov_heatmap.png").read_bytes()[:8] == PNG
    assert sorted(res.files) == sorted(str(out / n) for n in names)
    js = json.loads((out / "cov_table.json").read_text())
    assert js["size"] == "tiny"
    for s in SIMS:
        for c in COVS:
            assert js["table"][s][c] == pytest.approx(res.table[s][c], rel=1e-12)


def test_R_against_the_sensor_noise(cov):
    """R̂ from a still record.  On SIM1 (true robot = nominal) with the torque disturbance
    switched off nothing moves, and each diagonal entry lies within 4 standard errors of the
    simulator's noise variance σ² (a sample variance of N Gaussian samples has standard error
    σ² √(2/(N-1))).  (On SIM2/SIM3 the true robot differs from the nominal one the hold is
    computed for, so the arm settles during the record.)  The study's still records keep the
    disturbance, which shakes the arm against the controller and only adds variance: their R̂
    is at least σ² minus 4 standard errors on every SIM."""
    res, _ = cov
    n = res.still_samples
    for s in SIMS:
        R = res.R[s]
        assert _spd(R) and R.shape == (4, 4)
        sc = sim.get_scenario(s)
        var = np.concatenate([np.asarray(sc.noise.qm_std), np.asarray(sc.noise.acc_std)]) ** 2
        se = var * np.sqrt(2.0 / (n - 1))
        np.testing.assert_array_less(var - 4 * se, np.diag(R))
        if s != "SIM1":
            continue
        quiet = eqx.tree_at(lambda c: c.noise.torque_std, sc, jnp.zeros(2))
        still = sim.still_record(
            quiet, jax.random.PRNGKey(3), duration=covariance_settings("tiny")["still_s"]
        )
        assert still.y.shape[0] == n
        R0 = np.asarray(jf.tuning.estimate_R(still.y))
        np.testing.assert_array_less(np.abs(np.diag(R0) - var), 4 * se)


def test_training_lowered_the_loss(cov):
    """Each optimised Q's training TCP RMSE goes below the default Q's (the first entry of the
    history), and the trained Q's are valid covariances of the right size."""
    res, _ = cov
    steps = covariance_settings("tiny")["steps"]
    for c in COVS:
        q = res.covs[c]
        assert _spd(q.Q) and q.Q.shape == ((8, 8) if q.bias else (4, 4))
        h = np.asarray(q.history_mm)
        assert h.shape == (steps,)
        assert h[1:].min() < h[0], (c, h)


def test_cross_evaluation_values(cov):
    """SIM2's dynamic-model error dominates every column (the seed: 1.1 vs 0.02 mm; a factor 5
    is a wide margin on the tiny record), and one entry recomputed with ``jf.ekf`` directly
    on a fresh record of the same seed equals the table's to rounding."""
    res, _ = cov
    t = res.table
    assert set(t) == set(SIMS) and all(set(t[s]) == set(COVS) for s in SIMS)
    for c in COVS:
        assert 0 < t["SIM1"][c] < 0.2 * t["SIM2"][c], (c, t["SIM1"][c], t["SIM2"][c])
    sc = sim.get_scenario("SIM1")
    traj = sim.make_trajectory(sc.nominal, sc.Ts, covariance_settings("tiny")["path"])
    log = sim.simulate_jit(sc, traj, jax.random.PRNGKey(2))  # the study's evaluation seed
    model = models.nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0])
    model = eqx.tree_at(lambda m: (m.Q, m.R), model,
                        (jnp.asarray(res.covs["COV1"].Q), jnp.asarray(res.R["SIM1"])))  # fmt: skip
    ys, us = models.model_data("nonlinear", sc.nominal, sc.Ts, log)
    p = models.tcp_from_states(sc.nominal, jf.ekf(model, ys, us).filtered_means)
    e = 1000 * np.linalg.norm(np.asarray(p - log.tcp), axis=1)[np.asarray(log.eval_mask)]
    assert t["SIM1"]["COV1"] == pytest.approx(float(np.sqrt(np.mean(e**2))), rel=1e-9)


def test_covariance_markdown_has_both_tables(cov):
    res, out = cov
    md = (out / "cov_table.md").read_text()
    assert md.count("| data | COV1 | COV2 | COV3 | COV4 | COV5 |") == 2
    # the seed's table as in DESIGN.md §6
    assert "| SIM1 | 0.0221 | 0.0143 | 0.0143 | — | — |" in md
    assert "| SIM2 | 1.0967 | 1.0816 | 1.0913 | 1.1636 | 1.2755 |" in md
    assert "| SIM3 | 0.3053 | 0.2904 | 0.2767 | 0.1681 | 0.1267 |" in md
    assert SEED_TABLE["SIM3"] == [0.3053, 0.2904, 0.2767, 0.1681, 0.1267]
    # our rows: five numbers each (best in bold), equal to the table
    ours = md.split("The seed's table")[0]
    for s in SIMS:
        row = next(line for line in ours.splitlines() if line.startswith(f"| {s} |"))
        cells = [c.strip() for c in row.strip("|").split("|")[1:]]
        assert len(cells) == 5
        best = min(res.table[s], key=res.table[s].get)
        assert cells[COVS.index(best)].startswith("**")
        np.testing.assert_allclose([float(c.strip("*")) for c in cells],
                                   [res.table[s][c] for c in COVS], atol=5e-5)  # fmt: skip
