"""No silent failures (issue 24): a diverged filter is an error, never a finite error figure;
outputs are written atomically (a SIGKILL leaves each file complete or absent); every
command-line error is one line ``jaxfusion: error: ...`` with exit status 2 and leaves no
file behind; the model's constructor refuses what would give NaN or a crash later.

Argument and message checks call ``jaxfusion.cli.main`` in-process; a few subprocesses prove
the exit status and the one stderr line end to end, and the kill test needs its own."""

import errno
import os
import signal
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
import jaxfusion.robot as R
from jaxfusion import _files
from jaxfusion import io as jio
from jaxfusion.cli import main
from jaxfusion.filters import DivergenceError, check_finite, first_nonfinite
from jaxfusion.models import discretisation
from jaxfusion.robot.params import TwoLinkFlexible
from jaxfusion.ssm import FilterResult
from jaxfusion.studies.estimate import estimate_from_file

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N, TS = 400, 5e-4
SPIKE = 200  # the row of the spoilt torque sample


def run_cli(capsys, argv):
    """``main(argv)`` in-process: ``(exit code, stdout, stderr)``."""
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc, out, err, *fragments):
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("jaxfusion: error: "), err
    assert "Traceback" not in err + out and out == "", out
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def static_log(**spoil):
    """A 400-sample log of the default robot held still at ``q_a = (1.2, -1.5)`` by gravity
    torques, with its TCP; ``spoil`` maps a name to a function editing the columns."""
    robot = TwoLinkFlexible()
    qa = np.tile([1.2, -1.5], (N, 1))
    g = np.asarray(R.gravity(robot, jnp.asarray(qa[0])))
    cols = SimpleNamespace(
        t=np.arange(N) * TS,
        u=np.tile(g, (N, 1)),
        y=np.column_stack([qa, np.zeros(N), np.full(N, 9.81)]),
        qa_ref=qa.copy(),
        tcp=np.tile(np.asarray(R.tcp(robot, jnp.asarray(qa[0]))), (N, 1)),
        eval_mask=np.ones(N, bool),
    )
    for edit in spoil.values():
        edit(cols)
    return cols


def _spike(c):
    c.u[SPIKE, 0] = 1e300


def _milliseconds(c):
    c.t = 1000 * c.t


def _nan_reference(c):
    c.qa_ref[0, 0] = np.nan


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    make = {"good": {}, "spike": {"s": _spike}, "ms": {"s": _milliseconds},
            "nanref": {"s": _nan_reference}}  # fmt: skip
    return {k: jio.write_log(str(d / f"{k}.csv"), static_log(**v)) for k, v in make.items()}


# ---------------------------------------------------------------------------------------
# Divergence
# ---------------------------------------------------------------------------------------
def test_check_finite_finds_the_first_bad_sample():
    """On hand-made results, against the index written in by hand."""
    m, P = np.zeros((6, 2)), np.tile(np.eye(2), (6, 1, 1))
    ok = FilterResult(m, P, m, P, np.float64(0.0))
    assert first_nonfinite(ok) is None and check_finite(ok) is ok
    P_bad = P.copy()
    P_bad[4, 1, 0] = np.inf
    m_bad = m.copy()
    m_bad[5, 0] = np.nan
    bad = FilterResult(m_bad, P, m, P_bad, np.float64(np.nan))
    assert first_nonfinite(bad) == (4, "predicted_covs")
    with pytest.raises(DivergenceError, match="predicted_covs is NaN or inf at sample 4") as e:
        check_finite(bad, "the EKF")
    assert isinstance(e.value, ValueError) and (e.value.sample, e.value.field) == (
        4,
        "predicted_covs",
    )
    assert first_nonfinite(m_bad) == (5, "means")  # a plain array of estimates


def test_check_finite_on_a_diverging_ekf():
    """``x' = 2 x`` without measurements from ``m_0 = 1e300``: the EKF's prediction is
    ``m_k = 2^k m_0``, which overflows (numpy, by brute force) long before the covariance
    ``4^k P_0`` with ``P_0 = 1e-300``; that sample is the one ``check_finite`` names."""
    model = jf.NonlinearGaussianSSM(
        lambda x, u: 2.0 * x, lambda x, u: x, 1e-300 * jnp.eye(1), jnp.eye(1),
        jnp.full(1, 1e300), 1e-300 * jnp.eye(1),
    )  # fmt: skip
    ys = np.full((40, 1), np.nan)
    m, k_bad = 1e300, 0
    with np.errstate(over="ignore"):
        while np.isfinite(m):
            m, k_bad = 2.0 * m, k_bad + 1
    assert 0 < k_bad < 40
    fr = jf.ekf(model, ys)
    assert first_nonfinite(fr) == (k_bad, "filtered_means")
    with pytest.raises(ValueError, match=f"sample {k_bad} "):
        check_finite(fr)


def test_estimate_refuses_a_diverged_run_and_writes_nothing(logs, tmp_path, capsys):
    """One torque sample of 1e300 (issue 24's case): exit 2 and the first non-finite sample,
    never a finite error figure; the good log beside it gives a finite one."""
    out = tmp_path / "est"
    rc, o, err = run_cli(capsys, ["estimate", "--data", logs["spike"], "--out", str(out)])
    assert_one_line_error(rc, o, err, logs["spike"], "OBS1 diverged")
    k = int(err.split("at sample ")[1].split()[0])
    assert SPIKE <= k <= SPIKE + 1  # the spike enters h at k = SPIKE and f at k = SPIKE + 1
    assert "rms" not in o + err and not out.exists()
    with pytest.raises(DivergenceError) as e:
        estimate_from_file(logs["spike"], "OBS1", str(out))
    assert e.value.sample == k
    good = estimate_from_file(logs["good"], "OBS1", str(out))
    assert np.isfinite(good.rmse_mm) and np.isfinite(good.max_mm)


def test_sample_time_beyond_the_euler_stability_limit(logs, tmp_path, capsys):
    """``t`` in milliseconds: Ts = 0.5 s, refused with the limit, which is where the Euler
    step's largest eigenvalue modulus crosses 1 (checked on both sides)."""
    limit = discretisation.stability_limit(TwoLinkFlexible(), "euler")
    assert discretisation.stability_margin(TwoLinkFlexible(), 0.999 * limit) < 1.0
    assert discretisation.stability_margin(TwoLinkFlexible(), 1.001 * limit) > 1.0
    rc, o, err = run_cli(capsys, ["estimate", "--data", logs["ms"], "--out", str(tmp_path)])
    assert_one_line_error(rc, o, err, "500 ms", f"{1000 * limit:.3f} ms", "stability limit")
    assert os.listdir(tmp_path) == []


def test_nan_in_the_first_reference_sample(logs, tmp_path, capsys):
    rc, o, err = run_cli(capsys, ["estimate", "--data", logs["nanref"], "--out", str(tmp_path)])
    assert_one_line_error(rc, o, err, "'qref1'", "row 0")


# ---------------------------------------------------------------------------------------
# Command-line errors (in-process)
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["nosuchcommand"], "invalid choice: 'nosuchcommand'"),
        ([], "required: COMMAND"),
        (["study", "observers", "--size", "huge"], "--size: invalid choice: 'huge'"),
        (["simulate", "--seed", "abc"], "--seed: must be an integer"),
        (["simulate", "--seed", "99999999999999999999"], "--seed: must be an integer"),
        (["simulate", "--seed", "-1"], "--seed: must be an integer"),
        (["estimate"], "--data"),
        (["demo", "--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_argument_errors_are_one_line(capsys, argv, fragment):
    assert_one_line_error(*run_cli(capsys, argv), fragment)


def test_bad_output_folders_are_refused_before_computing(tmp_path, capsys, monkeypatch):
    """``--out`` an existing file, under a file, empty, or unwritable: one line, and the
    simulation never starts (it would raise here)."""
    import jaxfusion.studies.simulation as sim

    def never(*a, **k):
        raise AssertionError("computed before checking --out")

    monkeypatch.setattr(sim, "run_simulation", never)
    afile = tmp_path / "afile"
    afile.write_text("x\n")
    for out, fragment in [(afile, "is a file"), (afile / "sub", "is under the file"),
                          ("", "empty")]:  # fmt: skip
        rc, o, err = run_cli(capsys, ["simulate", "--size", "tiny", "--out", str(out)])
        assert_one_line_error(rc, o, err, fragment)

    def denied(*args, **kwargs):
        raise OSError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(_files.tempfile, "mkstemp", denied)
    rc, o, err = run_cli(capsys, ["simulate", "--out", str(tmp_path / "new" / "dir")])
    assert_one_line_error(rc, o, err, "cannot write in", "Permission denied")
    assert sorted(os.listdir(tmp_path)) == ["afile"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert_one_line_error(*run_cli(capsys, ["simulate", "--out", str(ro)]), "cannot write")
    finally:
        ro.chmod(0o700)


def test_an_os_error_while_writing_is_one_line_and_leaves_no_file(logs, tmp_path, capsys,
                                                                  monkeypatch):  # fmt: skip
    """A full disk at the moment of writing: one line, and not even a temporary file."""

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_files.os, "fsync", full)
    out = tmp_path / "est"
    rc, o, err = run_cli(capsys, ["estimate", "--data", logs["good"], "--out", str(out)])
    assert rc == 2 and err.strip().splitlines() == ["jaxfusion: error: No space left on device"]
    assert not out.exists() or os.listdir(out) == []


def test_help_shows_defaults_observers_and_the_format(capsys):
    for cmd, wanted in [
        ("estimate", ["(default: OBS1)", "(default: out/estimate)", "docs/formats.md",
                      *(f"OBS{i}" for i in range(1, 7)), "EKS, model 1"]),
        ("simulate", ["(default: SIM1)", "(default: 0)", "(default: small)", "docs/formats.md"]),
        ("study", ["(default: small)", "OBS6  linear observer"]),
        ("calibrate", ["docs/formats.md"]),
    ]:  # fmt: skip
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        for w in wanted:
            assert w in text, (cmd, w)


# ---------------------------------------------------------------------------------------
# The same contract end to end (subprocesses)
# ---------------------------------------------------------------------------------------
def _jaxfusion(*args, timeout=300, **kw):
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, **kw)  # fmt: skip


@pytest.mark.parametrize("case", ["argparse", "diverged"])
def test_cli_error_contract_in_a_subprocess(logs, tmp_path, case):
    out = tmp_path / "out"
    argv = {"argparse": ["study", "observers", "--size", "huge", "--out", str(out)],
            "diverged": ["estimate", "--data", logs["spike"], "--out", str(out)]}[case]  # fmt: skip
    r = _jaxfusion("-m", "jaxfusion", *argv)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxfusion: error: "), r.stderr
    assert r.stdout == "" and not out.exists()


# ---------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------
def test_atomic_write_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "sub" / "f.txt"
    with _files.atomic_write(p, "w") as fh:
        fh.write("old\n")
    with pytest.raises(RuntimeError), _files.atomic_write(p, "w") as fh:
        fh.write("half")
        raise RuntimeError
    assert p.read_text() == "old\n" and os.listdir(p.parent) == ["f.txt"]
    mask = os.umask(0o022)
    os.umask(mask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~mask  # a normal file, not mkstemp's 0600


def test_every_point_of_a_write_leaves_complete_files(tmp_path, monkeypatch):
    """What a kill leaves is the folder as it is at that instant: taken at every fsync and
    rename of writing a log (NPZ, CSV, MAT) and a figure over older versions, each file
    under its final name is then byte for byte the old or the new version."""
    from jaxfusion.studies import _plot

    def write_all(log, d, tag):
        for ext in ("npz", "csv", "mat"):
            jio.write_log(str(d / f"log.{ext}"), log)
        fig, ax = _plot.new_figure()
        ax.set_title(tag)
        _plot.save(fig, str(d / "fig.png"))

    def contents(d):
        return {f: (d / f).read_bytes() for f in os.listdir(d) if not f.endswith(".part")}

    d = tmp_path / "out"
    old = static_log()
    write_all(old, d, "old")
    before = contents(d)
    new = static_log(s=_spike)
    snapshots = []
    for name in ("fsync", "replace"):
        real = getattr(os, name)

        def spy(*args, real=real):
            snapshots.append(contents(d))
            return real(*args)

        monkeypatch.setattr(_files.os, name, spy)
    write_all(new, d, "new")
    monkeypatch.undo()
    after = contents(d)  # each file is renamed into place once, so this is its new version
    for ext in ("npz", "csv", "mat"):
        np.testing.assert_array_equal(jio.read_log(str(d / f"log.{ext}")).u, new.u)
    assert after["fig.png"] != before["fig.png"]
    assert len(snapshots) == 8  # 4 files: an fsync and a rename each
    for snap in snapshots:
        for f, data in snap.items():
            assert data in (before[f], after[f]), f
    assert [f for f in os.listdir(d) if f.endswith(".part")] == []


def test_a_study_writes_its_table_last(tmp_path):
    """A table on disk means the figures and the data beside it are complete."""
    from jaxfusion.studies._common import write_study

    def figures():
        assert os.listdir(tmp_path) == []  # figures first
        return [_files_write(tmp_path / "a.png", b"png")]

    files = write_study(str(tmp_path), ("t.md", "| x |\n"), ("t.json", {"x": 1}), figures)
    assert [os.path.basename(f) for f in files] == ["t.md", "t.json", "a.png"]
    order = sorted(files, key=lambda f: os.stat(f).st_mtime_ns)
    assert os.path.basename(order[-1]) == "t.md"


def _files_write(path, data):
    with _files.atomic_write(path) as fh:
        fh.write(data)
    return str(path)


# The child runs ``jaxfusion simulate`` and SIGKILLs itself at the n-th fsync of an output,
# i.e. with that file's bytes all written to its temporary file but not yet renamed.
_KILLER = textwrap.dedent(
    """
    import os, signal, sys
    import jaxfusion._files as F
    n, calls = int(sys.argv[1]), [0]
    real = os.fsync
    def fsync(fd):
        calls[0] += 1
        if calls[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        real(fd)
    F.os.fsync = fsync
    from jaxfusion.cli import main
    sys.exit(main(["simulate", "--size", "tiny", "--out", sys.argv[2]]))
    """
)


@pytest.mark.parametrize("n", [2, 3])
def test_sigkill_during_simulate_leaves_every_file_complete_or_absent(tmp_path, n):
    """``jaxfusion simulate`` killed while writing ``log.csv`` (its 2nd file) or ``path.png``
    (3rd): the files written before are complete and agree, the one being written is absent
    (at most its ``.part`` temporary is left, which no reader takes for a log)."""
    names = ["log.npz", "log.csv", "path.png"]
    d = tmp_path / "sim"
    r = _jaxfusion("-c", _KILLER, str(n), str(d), timeout=600)
    assert r.returncode == -signal.SIGKILL, r.stderr
    present = sorted(f for f in os.listdir(d) if not f.endswith(_files.PART_SUFFIX))
    assert present == sorted(names[: n - 1]), present
    for f in os.listdir(d):
        if f.endswith(_files.PART_SUFFIX):
            assert f.startswith(".") and f[1:].split(".")[:2] == names[n - 1].split("."), f
            with pytest.raises(ValueError, match="unsupported file type"):
                jio.read_log(str(d / f))
    a = jio.read_log(str(d / "log.npz"))  # a cut zip archive would not read
    assert a.t.shape[0] > 1000
    if n == 3:
        np.testing.assert_array_equal(jio.read_log(str(d / "log.csv")).y, a.y)


# ---------------------------------------------------------------------------------------
# The model's constructor
# ---------------------------------------------------------------------------------------
def _ssm(**kw):
    args = dict(f=lambda x, u: x, h=lambda x, u: x, Q=np.eye(2), R=np.eye(2), m0=np.zeros(2),
                P0=np.eye(2))  # fmt: skip
    args.update(kw)
    return jf.NonlinearGaussianSSM(**args)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_m0_is_refused(bad):
    with pytest.raises(ValueError, match="m0 must not contain NaN or inf"):
        _ssm(m0=np.array([0.0, bad]))
    swapped = eqx.tree_at(lambda m: m.m0, _ssm(), jnp.array([bad, 0.0]))  # no constructor
    with pytest.raises(ValueError, match="m0"):
        jf.ekf(swapped, np.zeros((3, 2)))


def test_integer_arrays_become_float_and_give_the_float_result():
    ints = _ssm(Q=np.eye(2, dtype=int), P0=2 * np.eye(2, dtype=int), m0=np.array([1, -1]))
    floats = _ssm(Q=np.eye(2), P0=2 * np.eye(2), m0=np.array([1.0, -1.0]))
    assert all(jnp.issubdtype(a.dtype, jnp.floating) for a in (ints.Q, ints.P0, ints.m0))
    ys = np.array([[0.5, 0.2], [0.1, -0.3], [np.nan, 1.0]])
    a, b = jf.ekf(ints, ys), jf.ekf(floats, ys)
    np.testing.assert_array_equal(a.filtered_means, b.filtered_means)
    # and against the Kalman update by hand at k = 0: P0 = 2 I, R = I -> gain 2/3
    np.testing.assert_allclose(a.filtered_means[0], [1 + 2 / 3 * (0.5 - 1), -1 + 2 / 3 * 1.2])


@pytest.mark.parametrize("name", ["Q", "R", "m0", "P0", "ys"])
def test_complex_arrays_are_refused(name):
    with pytest.raises(ValueError, match=f"{name} must be real, got dtype complex"):
        if name == "ys":
            jf.ekf(_ssm(), np.zeros((3, 2)) + 1j)
        else:
            default = {"Q": np.eye(2), "R": np.eye(2), "m0": np.zeros(2), "P0": np.eye(2)}
            _ssm(**{name: default[name] + 0j})


# ---------------------------------------------------------------------------------------
# Calibration logs: an absurd value is named, not diagnosed as something else
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "match"),
    [
        ("static_acc_z", "column 'acc_z' of the static table: 1e\\+300 m/s\\^2 in row 3"),
        ("rotation_acc_y", "column 'acc_y' of the rotation table: 1e\\+300 m/s\\^2 in row 3"),
        ("rotation_q2", "column 'q2' of the rotation table: 1e\\+300 rad in row 3"),
    ],
)
def test_calibration_reading_of_1e300_is_named(tmp_path, key, match):
    """Before: "the gravity directions are collinear" (static) or a position of 1e300 cm
    printed with exit 0 (rotation)."""
    import jaxfusion.calibration as cal

    cal.write_calibration_example(tmp_path / "good.npz", duration=0.3)
    cols = dict(np.load(tmp_path / "good.npz"))
    cols[key] = cols[key].copy()
    cols[key][3] = 1e300
    np.savez(tmp_path / "bad.npz", **cols)
    with pytest.raises(ValueError, match=match):
        cal.load_calibration_data(tmp_path / "bad.npz")


@pytest.mark.parametrize("bad", [1.7, 0, -2, True, "3"])
def test_em_iteration_counts_must_be_whole_numbers(bad):
    model = jf.NonlinearGaussianSSM(
        lambda x, u: 0.9 * x, lambda x, u: x, jnp.eye(1), jnp.eye(1), jnp.zeros(1), jnp.eye(1)
    )
    ys = jnp.ones((5, 1))
    with pytest.raises(ValueError, match="max_iter must be an integer >= 1"):
        jf.tuning.em(model, ys, max_iter=bad)
    with pytest.raises(ValueError, match="m must be an integer >= 1"):
        jf.tuning.em(model, ys, m=bad)
    assert jf.tuning.em(model, ys, max_iter=2.0).log_likelihoods.shape == (3,)
