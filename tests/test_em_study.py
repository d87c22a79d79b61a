"""The EM study (DESIGN §6) end to end at size "tiny" (float64, conftest).

The study runs once per module (compile-bound: the EKS and the EKF likelihood on model 1 and
the closed-loop simulator).
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import models, sim
from jaxfusion.studies.em import METHODS, em_study
from jaxfusion.studies.sizes import em_settings

PNG = b"\x89PNG\r\n\x1a\n"
CFG = em_settings("tiny")


@pytest.fixture(scope="module")
def emr(tmp_path_factory):
    out = tmp_path_factory.mktemp("em")
    return em_study("tiny", out=str(out), progress=False), out


def test_em_study_files_and_table(emr):
    res, out = emr
    for name in ("em.md", "em.json", "em_convergence.png", "em_final_q.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "em_convergence.png").read_bytes()[:8] == PNG
    js = json.loads((out / "em.json").read_text())
    assert js["starts"] == res.starts == CFG["starts"] and js["samples"] == res.samples
    md = (out / "em.md").read_text()
    for name in METHODS:
        m = res.methods[name]
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} |"))
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[1]) == pytest.approx(np.median(m.rmse_mm), abs=5e-5)
        assert float(cells[3]) == pytest.approx(m.log10_Q_spread, abs=5e-4)
        s = js["summary"][name]
        assert s["rmse_mm_median"] == pytest.approx(float(np.median(m.rmse_mm)), rel=1e-12)
        assert s["final_ll_median"] == pytest.approx(np.median(m.final_log_likelihood))


def test_em_study_curves(emr):
    """EM's log-likelihood never decreases.  Model 1 is nonlinear (EKS linearisation), so
    EM's monotonicity is not guaranteed exactly: allowed slack 1e-7 |L| per step (about
    0.005 at |L| ~ 5e4; the steps seen are +1 to +8).  Every method starts from the same
    L_{Q_0} (one EKF likelihood underneath).  EM and Alt. 1 (gradient ascent on L) end at a
    higher training log-likelihood than they started from, from every start; Alt. 2 fits Q to
    the smoothed states' increments, a different criterion, so its L may fall (it does here)."""
    res, _ = emr
    c = res.methods["EM"].log_likelihoods
    assert c.shape == (CFG["starts"], CFG["iters"] + 1)
    for row in c:
        row = row[np.isfinite(row)]
        assert len(row) >= 2
        assert np.all(np.diff(row) >= -1e-7 * np.abs(row).max()), np.diff(row)
    for name in METHODS:
        m = res.methods[name]
        np.testing.assert_allclose(m.log_likelihoods[:, 0], c[:, 0], rtol=1e-9)
        if name != "Alt. 2 (smoothed states)":
            assert np.all(m.final_log_likelihood > m.log_likelihoods[:, 0]), name
        assert m.Q_diag.shape == (CFG["starts"], 4) and np.all(m.Q_diag > 0), name


def test_start_log_likelihood_and_rmse_against_the_ekf(emr):
    """The first point of each curve is the EKF log-likelihood with Q_0 on the training
    record, and the TCP RMSE of each final Q is the EKF's on the test record: both
    recomputed here with ``jf.ekf`` on fresh records of the study's seeds (1e-9 relative:
    the same float64 arithmetic, batched there, one at a time here)."""
    res, _ = emr
    sc = sim.get_scenario("SIM1")
    traj = sim.make_trajectory(sc.nominal, sc.Ts, CFG["path"])
    train = sim.simulate_jit(sc, traj, jax.random.PRNGKey(11))
    test = sim.simulate_jit(sc, traj, jax.random.PRNGKey(12))
    R = jf.tuning.estimate_R(sim.still_record(sc, jax.random.PRNGKey(13), duration=0.5).y)
    model = eqx.tree_at(lambda m: m.R, models.nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0]), R)
    ys, us = models.model_data("nonlinear", sc.nominal, sc.Ts, train)
    yt, ut = models.model_data("nonlinear", sc.nominal, sc.Ts, test)
    with_q = lambda d: eqx.tree_at(lambda m: m.Q, model, jnp.diag(jnp.asarray(d)))
    ll0 = jf.ekf(with_q(res.Q0_diag[0]), ys, us).log_likelihood
    assert res.methods["EM"].log_likelihoods[0, 0] == pytest.approx(float(ll0), rel=1e-9)
    mask = np.asarray(test.eval_mask)
    for name in METHODS:
        m = res.methods[name]
        p = models.tcp_from_states(sc.nominal, jf.ekf(with_q(m.Q_diag[0]), yt, ut).filtered_means)
        e = 1000 * np.linalg.norm(np.asarray(p - test.tcp), axis=1)[mask]
        assert m.rmse_mm[0] == pytest.approx(float(np.sqrt(np.mean(e**2))), rel=1e-9), name
