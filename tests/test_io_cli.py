"""Log reading/writing (NPZ, CSV, MAT) and the command line, checked against the simulated
record the log came from, analytic derivatives, a hand-written Kalman update, and the files
the commands write."""

import contextlib
import io as _io
import os
import re
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion.models as M
from jaxfusion import io as jio
from jaxfusion.cli import main
from jaxfusion.filters import ekf
from jaxfusion.sim import get_scenario
from jaxfusion.studies._common import simulated_record
from jaxfusion.studies.estimate import estimate_from_file
from jaxfusion.studies.sizes import observer_path


# ---------------------------------------------------------------------------------------
# Fixtures
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_log():
    """A SIM1 record along the ``tiny`` path (three moves), noise seed 1: the program that
    ``simulate --size tiny`` (seed 0, ``cli_sim``) compiles, so it is compiled once."""
    return simulated_record("SIM1", observer_path("tiny"), 1)[2]


def run_cli(argv):
    """``main(argv)`` in-process: ``(exit code, stdout, stderr)``."""
    out, err = _io.StringIO(), _io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def cli_sim(tmp_path_factory):
    """``jaxfusion simulate --scenario SIM1 --size tiny``, run once."""
    d = str(tmp_path_factory.mktemp("simulate"))
    rc, out, err = run_cli(["simulate", "--scenario", "SIM1", "--size", "tiny", "--out", d])
    return SimpleNamespace(rc=rc, out=out, err=err, dir=d)


def cols_of(log):
    """Writable copies of a log's columns."""
    return {k: np.array(v) for k, v in jio.record_columns(log).items()}


def write_npz(path, cols):
    np.savez(path, **cols)
    return str(path)


def write_csv(path, cols, fmt="%.17g"):
    names = list(cols)
    data = np.stack([np.asarray(cols[k], dtype=float) for k in names], axis=1)
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt=fmt)
    return str(path)


def small_cols(n=40, Ts=5e-4):
    """A minimal valid log (required columns only)."""
    t = np.arange(n) * Ts
    return {
        "t": t,
        "tau1": np.sin(t),
        "tau2": np.cos(t),
        "qm1": 1.2 + t,
        "qm2": -1.5 - t,
        "acc_x": np.zeros(n),
        "acc_z": np.full(n, 9.81),
    }


@contextlib.contextmanager
def one_line_error(match=None):
    """``pytest.raises(ValueError, match=match)`` that also asserts a one-line message."""
    with pytest.raises(ValueError, match=match or None) as info:
        yield info
    assert "\n" not in str(info.value).strip(), str(info.value)


def assert_cli_error(rc, out, err, *words):
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("jaxfusion: error: "), err
    for w in words:
        assert w in lines[0], (w, err)


# ---------------------------------------------------------------------------------------
# Round trips
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", ["npz", "csv", "mat"])
def test_write_read_round_trip(short_log, tmp_path, ext):
    log = short_log
    path = jio.write_log(str(tmp_path / f"log.{ext}"), log)
    rec = jio.read_log(path)
    N = log.t.shape[0]
    np.testing.assert_array_equal(rec.t, log.t)
    np.testing.assert_array_equal(rec.u, log.u)
    np.testing.assert_array_equal(rec.y, log.y)
    np.testing.assert_array_equal(rec.tcp, log.tcp)
    np.testing.assert_array_equal(rec.qa_ref, log.qa_ref)
    np.testing.assert_array_equal(rec.eval_mask, np.asarray(log.eval_mask))
    assert rec.u.shape == (N, 2) and rec.y.shape == (N, 4) and rec.eval_mask.dtype == bool
    assert rec.Ts == pytest.approx(log.Ts, rel=1e-9)
    # the jerk recovered by finite differences of the reference matches the autodiff jerk
    # of the trajectory (interior points; O(Ts^2) except O(Ts) where a move starts or ends,
    # there the snap jumps)
    jr, jt = rec.jerk_ref[5:-5], np.asarray(log.jerk_ref)[5:-5]
    assert np.sqrt(np.mean((jr - jt) ** 2)) < 1e-3 * np.sqrt(np.mean(jt**2))
    assert np.abs(jr - jt).max() < 1e-2 * np.abs(jt).max()
    # and a Record writes back to the same columns
    path2 = jio.write_log(str(tmp_path / f"again.{ext}"), rec)
    rec2 = jio.read_log(path2)
    np.testing.assert_array_equal(rec2.y, rec.y)
    np.testing.assert_array_equal(rec2.eval_mask, rec.eval_mask)


def test_record_feeds_the_models(short_log, tmp_path):
    """``model_data`` takes a read Record like a SimLog (model 2 uses the jerk from qref)."""
    rec = jio.read_log(jio.write_log(str(tmp_path / "log.csv"), short_log))
    r = get_scenario("SIM1").nominal
    for name in ("nonlinear", "linear_dynamics", "acceleration_input"):
        ys, us = M.model_data(name, r, rec.Ts, rec)
        ys_s, us_s = M.model_data(name, r, rec.Ts, short_log)
        np.testing.assert_array_equal(ys, ys_s)
        if name != "linear_dynamics":  # (its jerk: finite differences vs autodiff, above)
            np.testing.assert_array_equal(us, us_s)


def test_jerk_from_reference_polynomial():
    Ts = 1e-3
    t = np.arange(300) * Ts
    q = np.stack([0.3 + 2 * t**3 - 1.5 * t**4, -1.0 + t**2 + 0.8 * t**5], axis=1)
    jerk = np.stack([12 - 36 * t, 48 * t**2], axis=1)
    got = jio.jerk_from_reference(q, Ts)
    assert got.shape == q.shape
    np.testing.assert_allclose(got[3:-3], jerk[3:-3], rtol=0, atol=1e-4)
    # a cubic's jerk is constant and exact in the interior
    np.testing.assert_allclose(jio.jerk_from_reference(t[:, None] ** 3, Ts)[3:-3], 6.0, rtol=1e-6)


def test_optional_columns_absent(tmp_path):
    rec = jio.read_log(write_csv(tmp_path / "min.csv", small_cols()))
    assert rec.qa_ref is None and rec.jerk_ref is None and rec.tcp is None
    assert rec.eval_mask.dtype == bool and rec.eval_mask.all()
    with pytest.raises(ValueError, match="jerk_ref"):
        M.model_data("linear_dynamics", get_scenario("SIM1").nominal, rec.Ts, rec)


# ---------------------------------------------------------------------------------------
# Malformed files
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("missing", jio.REQUIRED)
@pytest.mark.parametrize("ext", ["npz", "csv"])
def test_missing_column_is_named(tmp_path, missing, ext):
    cols = small_cols()
    del cols[missing]
    path = tmp_path / f"log.{ext}"
    path = write_npz(path, cols) if ext == "npz" else write_csv(path, cols)
    with one_line_error(f"missing column '{missing}'"):
        jio.read_log(path)


def test_half_of_an_optional_pair_is_named(tmp_path):
    cols = small_cols()
    cols["qref1"] = np.zeros(40)
    with one_line_error("'qref2'"):
        jio.read_log(write_npz(tmp_path / "log.npz", cols))


def _bad_t(kind):
    c = small_cols()
    t = c["t"].copy()
    if kind == "non-increasing":
        t[10] = t[9]
    elif kind == "decreasing":
        t = t[::-1].copy()
    elif kind == "non-uniform":
        t[10:] += 1e-4
    elif kind == "nan":
        t[5] = np.nan
    c["t"] = t
    return c


@pytest.mark.parametrize(
    "kind, match",
    [
        ("non-increasing", "'t' must be strictly increasing"),
        ("decreasing", "'t' must be strictly increasing"),
        ("non-uniform", "'t' must be uniformly sampled"),
        ("nan", "'t'"),
    ],
)
def test_bad_time_column(tmp_path, kind, match):
    with one_line_error(match):
        jio.read_log(write_csv(tmp_path / "log.csv", _bad_t(kind)))


@pytest.mark.parametrize("col", ["tau1", "tau2"])
def test_nan_or_inf_in_torque_is_an_error(tmp_path, col):
    for bad in (np.nan, np.inf):
        c = small_cols()
        c[col][7] = bad
        with one_line_error(f"'{col}' contains NaN"):
            jio.read_log(write_npz(tmp_path / "log.npz", c))


def test_malformed_csv(tmp_path):
    good = write_csv(tmp_path / "good.csv", small_cols())
    lines = open(good).read().splitlines()
    cases = {
        "nonnumeric": lines[:5] + [lines[5].replace(lines[5].split(",")[3], "abc", 1)] + lines[6:],
        "ragged": lines[:5] + [",".join(lines[5].split(",")[:-1])] + lines[6:],
        "header_only": lines[:1],
        "empty": [],
        "one_row": lines[:2],
        "extra_header": [lines[0] + ",extra"] + lines[1:],
    }
    for name, content in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text("\n".join(content) + ("\n" if content else ""))
        with one_line_error(""):
            jio.read_log(str(p))


def test_wrong_length_and_nonnumeric_columns(tmp_path):
    c = small_cols()
    c["qm2"] = c["qm2"][:-3]
    with one_line_error("'qm2' has 37 rows, expected 40"):
        jio.read_log(write_npz(tmp_path / "short.npz", c))
    c = small_cols()
    c["acc_x"] = np.array(["a"] * 40)
    with one_line_error("'acc_x' is not numeric"):
        jio.read_log(write_npz(tmp_path / "str.npz", c))
    from scipy.io import savemat

    c = small_cols()
    c["tau2"] = "forty"
    savemat(str(tmp_path / "str.mat"), c)
    with one_line_error("'tau2' is not numeric"):
        jio.read_log(str(tmp_path / "str.mat"))


def test_unknown_extension_and_missing_file(tmp_path):
    p = tmp_path / "log.txt"
    p.write_text("t\n0\n")
    with one_line_error(r"\.npz, \.csv or \.mat"):
        jio.read_log(str(p))
    with one_line_error("not found"):
        jio.read_log(str(tmp_path / "nope.csv"))
    with pytest.raises(ValueError, match="path"):
        jio.write_log(str(tmp_path / "log.txt"), SimpleNamespace(**_fake_log()))


def _fake_log():
    c = small_cols()
    return dict(t=c["t"], u=np.stack([c["tau1"], c["tau2"]], 1), y=np.zeros((40, 4)))


class _Marker:
    """Unpickling this object creates a file: proof that a loader ran ``pickle.load``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (_touch, (self.path,))


def _touch(path):
    open(path, "w").close()
    return 0.0


def test_npz_with_object_array_is_refused_without_unpickling(tmp_path):
    marker = str(tmp_path / "unpickled")
    c = small_cols()
    c["tau1"] = np.array([_Marker(marker)] * 40, dtype=object)
    path = write_npz(tmp_path / "obj.npz", c)
    with one_line_error(""):
        jio.read_log(path)
    assert not os.path.exists(marker)
    # a pickle renamed to .npz is refused too
    import pickle

    p = tmp_path / "pickle.npz"
    p.write_bytes(pickle.dumps({"t": _Marker(marker)}))
    with one_line_error(""):
        jio.read_log(str(p))
    assert not os.path.exists(marker)


def test_unreadable_files_raise_value_error(tmp_path):
    """Corrupt or unexpected files are input errors (``ValueError``), whatever the format
    library raises underneath — the CLI turns only ``ValueError`` into a one-line message."""
    good = write_npz(tmp_path / "good.npz", small_cols())
    data = open(good, "rb").read()
    cases = {
        "empty.npz": b"",
        "truncated.npz": data[: len(data) // 2],
        "empty.mat": b"",
        "garbage.mat": b"this is not a MATLAB file" * 10,
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    np.save(tmp_path / "array.npy", np.arange(5.0))
    os.replace(tmp_path / "array.npy", tmp_path / "array.npz")  # a .npy named .npz
    os.makedirs(tmp_path / "folder.csv")
    for name in list(cases) + ["array.npz", "folder.csv"]:
        with one_line_error(""):
            jio.read_log(str(tmp_path / name))


def test_csv_with_byte_order_mark(tmp_path):
    """Spreadsheet programs write a UTF-8 byte-order mark before the header."""
    plain = write_csv(tmp_path / "plain.csv", small_cols())
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + open(plain, "rb").read())
    np.testing.assert_array_equal(jio.read_log(str(p)).t, jio.read_log(plain).t)


# ---------------------------------------------------------------------------------------
# Missing measurements
# ---------------------------------------------------------------------------------------
def test_nan_measurements_are_missing_samples(short_log, tmp_path):
    cols = cols_of(short_log)
    cols["qm1"][300:311] = np.nan
    cols["acc_x"][500:506] = np.nan
    for c in ("qm1", "qm2", "acc_x", "acc_z"):
        cols[c][700] = np.nan
    path = write_csv(tmp_path / "gaps.csv", cols)
    rec = jio.read_log(path)
    assert np.isnan(rec.y[300:311, 0]).all() and np.isnan(rec.y[700]).all()
    assert np.isfinite(rec.y[299]).all()
    r = get_scenario("SIM1").nominal
    model = M.nonlinear(r, rec.Ts, qa0=rec.qa_ref[0])
    ys, us = M.model_data("nonlinear", r, rec.Ts, rec)
    fr = ekf(model, ys, us)
    assert np.all(np.isfinite(np.asarray(fr.filtered_means)))
    assert np.isfinite(float(fr.log_likelihood))
    # a fully missing row is a pure prediction ...
    np.testing.assert_array_equal(fr.filtered_means[700], fr.predicted_means[700])
    np.testing.assert_array_equal(fr.filtered_covs[700], fr.predicted_covs[700])
    # ... and a partly missing one a Kalman update with the observed rows only (numpy)
    k, obs = 305, np.array([1, 2, 3])
    m, P = np.asarray(fr.predicted_means[k]), np.asarray(fr.predicted_covs[k])
    h = jax.jit(lambda x: model.h(x, us[k]))
    H = np.asarray(jax.jit(jax.jacfwd(h))(jnp.asarray(m)))[obs]
    Rk = np.asarray(model.R)[np.ix_(obs, obs)]
    S = H @ P @ H.T + Rk
    K = np.linalg.solve(S, H @ P).T
    m_upd = m + K @ (np.asarray(ys[k])[obs] - np.asarray(h(jnp.asarray(m)))[obs])
    np.testing.assert_allclose(fr.filtered_means[k], m_upd, rtol=1e-7, atol=1e-12)
    # and the TCP estimate is as good as without the gaps
    s = estimate_from_file(path, "OBS1", str(tmp_path / "est"))
    assert s.rmse_mm < 0.05


def test_estimate_without_reference_and_a_missing_first_sample(short_log, tmp_path):
    """A real log: no ``qref`` columns, and the first motor-angle sample dropped out."""
    cols = cols_of(short_log)
    del cols["qref1"], cols["qref2"]
    cols["qm1"][0] = cols["qm2"][0] = np.nan
    cols["tcp_x"][40:45] = np.nan  # the tracker lost the target for a moment
    path = write_npz(tmp_path / "real.npz", cols)
    s = estimate_from_file(path, "OBS1", str(tmp_path / "est"))
    est = np.loadtxt(s.files[0], delimiter=",", skiprows=1)
    assert np.all(np.isfinite(est))
    assert np.isfinite(s.rmse_mm) and s.rmse_mm < 0.05


# ---------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------
def test_help_lists_the_commands(capsys):
    """In-process: ``python -m jaxfusion`` itself runs in tests/test_robustness.py's
    subprocesses."""
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for cmd in ("simulate", "estimate", "calibrate", "study", "demo"):
        assert cmd in out


def test_simulate_writes_log_figure_and_summary(cli_sim):
    assert cli_sim.rc == 0, cli_sim.err
    for name in ("log.npz", "log.csv", "path.png"):
        p = os.path.join(cli_sim.dir, name)
        assert os.path.getsize(p) > 0, name
        assert f"wrote {p}" in cli_sim.out
    assert open(os.path.join(cli_sim.dir, "path.png"), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    a = jio.read_log(os.path.join(cli_sim.dir, "log.npz"))
    b = jio.read_log(os.path.join(cli_sim.dir, "log.csv"))
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.tcp, b.tcp)
    # the summary's numbers are those of the written log
    m = re.search(
        r"SIM1: (\d+) samples, ([\d.]+) s at Ts = ([\d.]+) ms \((\d+) in the eval", cli_sim.out
    )
    assert m, cli_sim.out
    assert int(m.group(1)) == a.t.shape[0] > 1000
    assert float(m.group(2)) == pytest.approx(a.t[-1], abs=1e-3)
    assert float(m.group(3)) == pytest.approx(0.5)
    assert int(m.group(4)) == int(a.eval_mask.sum())
    r = get_scenario("SIM1").nominal
    base = 1000 * np.linalg.norm(np.asarray(M.motor_angle_tcp(r, a.y[:, 0:2])) - a.tcp, axis=1)
    base_rms = np.sqrt(np.mean(base[a.eval_mask] ** 2))
    mb = re.search(r"TCP from motor angles .* rms error ([\d.]+) mm", cli_sim.out)
    assert mb and float(mb.group(1)) == pytest.approx(base_rms, abs=1e-3)


def test_simulate_unknown_scenario():
    rc, out, err = run_cli(["simulate", "--scenario", "SIM9", "--out", "/nonexistent/never"])
    assert_cli_error(rc, out, err, "SIM9")
    assert out == ""


def test_estimate_obs1_on_the_simulated_csv(cli_sim, tmp_path):
    d = str(tmp_path / "est")
    data = os.path.join(cli_sim.dir, "log.csv")
    rc, out, err = run_cli(["estimate", "--data", data, "--observer", "OBS1", "--out", d])
    assert rc == 0, err
    csv, png = os.path.join(d, "tcp_estimate.csv"), os.path.join(d, "tcp_estimate.png")
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert open(csv).readline().strip() == "t,tcp_x,tcp_z"
    est = np.loadtxt(csv, delimiter=",", skiprows=1)
    rec = jio.read_log(data)
    assert est.shape == (rec.t.shape[0], 3)
    np.testing.assert_allclose(est[:, 0], rec.t, rtol=1e-9, atol=1e-12)
    m = re.search(r"OBS1 on (\d+) samples .*TCP error vs measured rms ([\d.]+) mm", out)
    assert m, out
    assert int(m.group(1)) == rec.t.shape[0]
    e = 1000 * np.linalg.norm(est[:, 1:3] - rec.tcp, axis=1)
    rms = np.sqrt(np.mean(e[rec.eval_mask] ** 2))
    assert float(m.group(2)) == pytest.approx(rms, abs=2e-3)
    assert rms < 0.05  # lead: ~0.004 mm (baseline ~4.7 mm)


def test_estimate_errors_exit_2_with_one_line(cli_sim, tmp_path):
    d = str(tmp_path / "est")
    data = os.path.join(cli_sim.dir, "log.csv")
    rc, out, err = run_cli(["estimate", "--data", data, "--observer", "OBS9", "--out", d])
    assert_cli_error(rc, out, err, "OBS9")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,tau1,tau2,qm1,qm2,acc_x\n0,1,2,3,4,5\n0.0005,1,2,3,4,5\n")
    rc, out, err = run_cli(["estimate", "--data", str(bad), "--out", d])
    assert_cli_error(rc, out, err, "acc_z")
    junk = tmp_path / "junk.csv"
    junk.write_text("t,tau1\n0,abc\n")
    rc, out, err = run_cli(["estimate", "--data", str(junk), "--out", d])
    assert_cli_error(rc, out, err, str(junk))
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(open(os.path.join(cli_sim.dir, "log.npz"), "rb").read()[:1000])
    rc, out, err = run_cli(["estimate", "--data", str(trunc), "--out", d])
    assert_cli_error(rc, out, err, str(trunc))
    rc, out, err = run_cli(["estimate", "--data", str(tmp_path / "none.npz"), "--out", d])
    assert_cli_error(rc, out, err, "not found")
    # model 2 needs the reference columns
    rec_cols = small_cols()
    noref = write_csv(tmp_path / "noref.csv", rec_cols)
    rc, out, err = run_cli(["estimate", "--data", noref, "--observer", "OBS3", "--out", d])
    assert_cli_error(rc, out, err, "qref1")
    assert not os.path.exists(os.path.join(d, "tcp_estimate.csv"))
