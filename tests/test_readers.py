"""The one column reader behind both log formats: every malformed file is a one-line
``ValueError`` naming the file (and the column) for the robot log
(:func:`jaxfusion.io.read_log`) and the calibration log
(:func:`jaxfusion.calibration.load_calibration_data`) alike, and the command line turns it
into ``jaxfusion: error: ...`` with exit status 2."""

import io
import os
import pickle
import subprocess
import sys
import warnings
import zipfile

import numpy as np
import pytest
from scipy.io import savemat

import jaxfusion.calibration as cal
from jaxfusion import io as jio

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _log_columns():
    t = np.arange(40) * 5e-4
    return {
        "t": t,
        "tau1": np.sin(t),
        "tau2": np.cos(t),
        "qm1": 1.2 + t,
        "qm2": -1.5 - t,
        "acc_x": np.zeros(40),
        "acc_z": np.full(40, 9.81),
    }


def _calibration_columns():
    up = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1], [-1, 0, 0], [0, -1, 0.0]])
    acc = 9.81 * up + 0.01
    cols = {"static_pose": np.arange(6.0)}
    cols.update({f"static_acc_{a}": acc[:, i] for i, a in enumerate("xyz")})
    cols.update({f"static_g{a}": up[:, i] for i, a in enumerate("xyz")})
    return cols


# reader, its valid columns, the key spoilt below and how the message names it, CSV section
READERS = {
    "log": (jio.read_log, _log_columns, "acc_x", "'acc_x'", None),
    "calibration": (
        cal.load_calibration_data,
        _calibration_columns,
        "static_acc_x",
        "'acc_x' of the static table",
        "static",
    ),
}


def _csv_lines(cols, section):
    names = list(cols)
    header = [n[len(section) + 1 :] for n in names] if section else names
    rows = [",".join(repr(float(cols[n][k])) for n in names) for k in range(len(cols[names[0]]))]
    return ([f"[{section}]"] if section else []) + [",".join(header)] + rows


def _write_csv(path, cols, section, edit=lambda lines: lines, end="\n"):
    path.write_text("\n".join(edit(_csv_lines(cols, section))) + end)


def _npz_bytes(cols):
    buf = io.BytesIO()
    np.savez(buf, **cols)
    return buf.getvalue()


def _mat_bytes(cols):
    buf = io.BytesIO()
    savemat(buf, cols)
    return buf.getvalue()


class _Marker:
    """Unpickling this object creates a file: proof that a loader ran ``pickle.load``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (_touch, (self.path,))


def _touch(path):
    open(path, "w").close()
    return 0.0


def _duplicated_npz(path, cols, key):
    with zipfile.ZipFile(path, "w") as zf, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate name
        for k, v in list(cols.items()) + [(key, cols[key])]:
            buf = io.BytesIO()
            np.save(buf, v)
            zf.writestr(k + ".npy", buf.getvalue())


def _make(case, tmp, cols, key, section):
    """Write the bad file for ``case``; returns (path, whether the message names the key)."""
    n = len(cols[key])
    if case == "missing file":
        return tmp / "nope.npz", False
    if case == "directory":
        os.makedirs(tmp / "folder.csv")
        return tmp / "folder.csv", False
    if case == "empty npz":
        (tmp / "log.npz").write_bytes(b"")
    elif case == "truncated npz":
        data = _npz_bytes(cols)
        (tmp / "log.npz").write_bytes(data[: len(data) // 2])
    elif case == "npy saved as npz":
        np.save(tmp / "a.npy", np.arange(5.0))
        os.replace(tmp / "a.npy", tmp / "log.npz")
    elif case == "pickled npz":
        (tmp / "log.npz").write_bytes(pickle.dumps({key: _Marker(str(tmp / "unpickled"))}))
    elif case == "object column":
        np.savez(tmp / "log.npz", **dict(cols, **{key: np.array([_Marker("x")] * n)}))
        return tmp / "log.npz", True
    elif case == "2-D column":
        np.savez(tmp / "log.npz", **dict(cols, **{key: np.ones((n, 2))}))
        return tmp / "log.npz", True
    elif case == "duplicated npz column":
        _duplicated_npz(tmp / "log.npz", cols, key)
        return tmp / "log.npz", True
    elif case == "empty mat":
        (tmp / "log.mat").write_bytes(b"")
    elif case == "truncated mat":
        data = _mat_bytes(cols)
        (tmp / "log.mat").write_bytes(data[: len(data) // 2])
    elif case == "text saved as mat":
        _write_csv(tmp / "log.mat", cols, section)
    else:
        path = tmp / "log.csv"
        i = list(cols).index(key)
        if case == "non-numeric cell":

            def edit(lines):
                fields = lines[-3].split(",")
                fields[i] = "abc"
                return lines[:-3] + [",".join(fields)] + lines[-2:]

        elif case == "cut last row":
            edit = lambda lines: lines[:-1] + [lines[-1][: len(lines[-1]) // 2]]
        elif case == "cut inside the last number":  # no line end: a write cut short
            _write_csv(path, cols, section, lambda lines: lines[:-1] + [lines[-1][:-3]], end="")
            return path, False
        elif case == "duplicated csv column":  # the column again at the end of each line
            h = 1 if section else 0  # the header line
            edit = lambda lines: lines[:h] + [ln + "," + ln.split(",")[i] for ln in lines[h:]]

        _write_csv(path, cols, section, edit)
        return path, case != "cut last row"
    return next(p for p in tmp.iterdir() if p.name.startswith("log.")), False


CASES = [
    "missing file",
    "directory",
    "empty npz",
    "truncated npz",
    "npy saved as npz",
    "pickled npz",
    "object column",
    "2-D column",
    "duplicated npz column",
    "empty mat",
    "truncated mat",
    "text saved as mat",
    "non-numeric cell",
    "cut last row",
    "cut inside the last number",
    "duplicated csv column",
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("reader", list(READERS))
def test_every_malformed_file_is_one_value_error(tmp_path, reader, case):
    read, columns, key, label, section = READERS[reader]
    cols = columns()
    path, names_column = _make(case, tmp_path, cols, key, section)
    with pytest.raises(Exception) as info:
        read(path)
    assert type(info.value) is ValueError, repr(info.value)
    msg = str(info.value)
    assert "\n" not in msg.strip(), msg
    assert msg.startswith(f"{path}: "), msg
    if names_column:
        assert label in msg, msg
    assert "allow_pickle" not in msg, msg
    assert not (tmp_path / "unpickled").exists()


@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("ext", ["npz", "csv", "mat"])
def test_the_valid_files_behind_the_cases_read(tmp_path, reader, ext):
    """The bad files above are spoilt copies of these, which read to the columns written."""
    read, columns, key, _, section = READERS[reader]
    cols = columns()
    path = tmp_path / f"log.{ext}"
    if ext == "csv":
        _write_csv(path, cols, section)
    else:
        path.write_bytes(_npz_bytes(cols) if ext == "npz" else _mat_bytes(cols))
    got = read(path)
    if reader == "log":
        np.testing.assert_array_equal(got.y[:, 2], cols["acc_x"])
        np.testing.assert_array_equal(got.t, cols["t"])
    else:
        np.testing.assert_array_equal(got.static_acc[:, 0], cols["static_acc_x"])
        np.testing.assert_array_equal(got.static_pose, cols["static_pose"])


@pytest.mark.parametrize(
    "case", ["missing file", "pickled npz", "cut last row", "cut inside the last number"]
)
def test_calibrate_command_exits_2_with_one_line(tmp_path, capsys, case):
    """In-process (``jaxfusion.cli.main``); the subprocess below proves the same end to end."""
    from jaxfusion.cli import main

    _, columns, key, _, section = READERS["calibration"]
    path, _ = _make(case, tmp_path, columns(), key, section)
    rc = main(["calibrate", "--data", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"jaxfusion: error: {path}: "), err
    assert out == ""


def test_calibrate_command_exits_2_with_one_line_in_a_subprocess(tmp_path):
    _, columns, key, _, section = READERS["calibration"]
    path, _ = _make("truncated npz", tmp_path, columns(), key, section)
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(
        [sys.executable, "-m", "jaxfusion", "calibrate", "--data", str(path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"jaxfusion: error: {path}: "), r.stderr
    assert r.stdout == ""
