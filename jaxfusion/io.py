"""Reading and writing robot logs (NPZ, CSV, MATLAB ``.mat``); data files are never unpickled.

Columns (one row per sample, SI units, arm-side motor quantities; names are case-sensitive):

============  =========  ==========================================================
column        required   meaning
============  =========  ==========================================================
``t``         yes        time [s], uniformly sampled (the sample time is its step)
``tau1, tau2``  yes      motor torques referred to the arm side, ``tau_m^a`` [N m]
``qm1, qm2``  yes        motor angles referred to the arm side, ``q_m^a`` [rad]
``acc_x``     yes        accelerometer reading along sensor x [m/s^2]
``acc_z``     yes        accelerometer reading along sensor z [m/s^2]
``qref1, qref2``  no     arm angle reference [rad] (model 2 needs it: its jerk is the input)
``tcp_x, tcp_z``  no     measured TCP, e.g. from a laser tracker [m]
``eval``      no         1 on the evaluation part of the path, else 0
============  =========  ==========================================================

CSV: a header row with these names, comma separated.  NPZ: one 1-D array per column name
(loaded with ``allow_pickle=False``).  MAT: one variable per column name (needs scipy).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

REQUIRED = ("t", "tau1", "tau2", "qm1", "qm2", "acc_x", "acc_z")
OPTIONAL = ("qref1", "qref2", "tcp_x", "tcp_z", "eval")


@dataclass
class Record:
    """A robot log in the arrays the models use (see :func:`jaxfusion.models.model_data`).

    Attributes:
        t: ``(N,)``; u: ``(N, 2)`` torques; y: ``(N, 4)`` ``(q_m^a, acc)``;
        qa_ref, jerk_ref: ``(N, 2)`` or None; tcp: ``(N, 2)`` measured TCP or None;
        eval_mask: ``(N,)`` bool (all True when the log has no ``eval`` column).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    qa_ref: np.ndarray | None = None
    jerk_ref: np.ndarray | None = None
    tcp: np.ndarray | None = None
    eval_mask: np.ndarray | None = None

    @property
    def Ts(self) -> float:
        return float(np.median(np.diff(self.t)))


def _columns_from_file(path: str) -> dict[str, np.ndarray]:
    if not os.path.exists(path):
        raise ValueError(f"data file not found: {path}")
    if not os.path.isfile(path):
        raise ValueError(f"data file is not a regular file: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".npz", ".csv", ".mat"):
        raise ValueError(f"data file must be .npz, .csv or .mat, got {path!r}")
    try:
        return _read_columns(path, ext)
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    except ValueError:
        raise
    except Exception as e:  # corrupt or foreign files: BadZipFile, EOFError, MatReadError, ...
        msg = (str(e).strip().splitlines() or [""])[0]
        raise ValueError(
            f"{path}: cannot read the {ext[1:].upper()} file ({type(e).__name__}: {msg})"
        ) from None


def _read_columns(path: str, ext: str) -> dict[str, np.ndarray]:
    if ext == ".npz":
        try:
            z = np.load(path, allow_pickle=False)
        except ValueError:
            raise ValueError(f"{path}: not an NPZ file (pickled data is never loaded)") from None
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not an NPZ archive of columns (a single .npy array?)")
        with z:
            cols = {}
            for k in z.files:
                try:
                    cols[k] = np.asarray(z[k])
                except ValueError as e:  # e.g. an object array: never unpickled
                    msg = (str(e).strip().splitlines() or [""])[0]
                    raise ValueError(f"{path}: cannot load column {k!r} ({msg})") from None
            return cols
    if ext == ".csv":
        with open(path, encoding="utf-8-sig") as fh:  # -sig: skip a byte-order mark
            header = fh.readline().strip()
        names = [h.strip() for h in header.split(",")]
        if not names or names == [""]:
            raise ValueError(f"{path}: the CSV file has no header row")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as e:
            raise ValueError(f"{path}: malformed CSV data ({e})") from None
        if data.shape[0] == 0:
            raise ValueError(f"{path}: the CSV file has a header but no data rows")
        if data.shape[1] != len(names):
            raise ValueError(
                f"{path}: header has {len(names)} columns but the rows have {data.shape[1]}"
            )
        return {n: data[:, i] for i, n in enumerate(names)}
    try:
        from scipy.io import loadmat
    except ImportError:  # pragma: no cover
        raise ValueError("reading .mat files needs scipy (pip install scipy)") from None
    try:
        m = loadmat(path)
    except ValueError as e:  # e.g. "Unknown mat file type"
        msg = (str(e).strip().splitlines() or [""])[0]
        raise ValueError(f"{path}: cannot read the MAT file ({msg})") from None
    return {k: np.asarray(v) for k, v in m.items() if not k.startswith("__")}


def _column(cols: dict, name: str, n: int | None, path: str) -> np.ndarray:
    if name not in cols:
        raise ValueError(f"{path}: missing column {name!r}")
    a = np.asarray(cols[name])
    if a.dtype.kind not in "fiub":
        raise ValueError(f"{path}: column {name!r} is not numeric")
    a = a.astype(float).reshape(-1)
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{path}: column {name!r} has {a.shape[0]} rows, expected {n}")
    if not np.all(np.isfinite(a)) and name in ("t", "tau1", "tau2"):
        raise ValueError(f"{path}: column {name!r} contains NaN or inf")
    return a


def read_log(path: str) -> Record:
    """Read a log (``.npz``, ``.csv`` or ``.mat``) into a :class:`Record`.

    NaN in the measurement columns marks a missing sample (the filters skip it); NaN in
    ``t`` or the torques is an error.  Raises ``ValueError`` naming a missing or malformed
    column.
    """
    cols = _columns_from_file(path)
    t = _column(cols, "t", None, path)
    n = t.shape[0]
    if n < 2:
        raise ValueError(f"{path}: column 't' needs at least 2 rows")
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise ValueError(f"{path}: column 't' must be strictly increasing")
    if np.max(np.abs(dt - np.median(dt))) > 1e-6 * max(np.median(dt), 1e-12) + 1e-9:
        raise ValueError(f"{path}: column 't' must be uniformly sampled")
    g = {k: _column(cols, k, n, path) for k in REQUIRED}
    u = np.stack([g["tau1"], g["tau2"]], axis=1)
    y = np.stack([g["qm1"], g["qm2"], g["acc_x"], g["acc_z"]], axis=1)
    rec = Record(t=t, u=u, y=y)
    if "qref1" in cols or "qref2" in cols:
        qr = np.stack([_column(cols, "qref1", n, path), _column(cols, "qref2", n, path)], axis=1)
        rec.qa_ref = qr
        rec.jerk_ref = jerk_from_reference(qr, float(np.median(dt)))
    if "tcp_x" in cols or "tcp_z" in cols:
        rec.tcp = np.stack(
            [_column(cols, "tcp_x", n, path), _column(cols, "tcp_z", n, path)], axis=1
        )
    if "eval" in cols:
        rec.eval_mask = _column(cols, "eval", n, path) > 0.5
    else:
        rec.eval_mask = np.ones(n, dtype=bool)
    return rec


def jerk_from_reference(qa_ref: np.ndarray, Ts: float) -> np.ndarray:
    """Third derivative of a (smooth) reference by repeated central differences, ``(N, 2)``."""
    q = np.asarray(qa_ref, dtype=float)
    d = q
    for _ in range(3):
        d = np.gradient(d, Ts, axis=0)
    return d


def record_columns(log) -> dict[str, np.ndarray]:
    """The column dictionary of a :class:`Record` or :class:`jaxfusion.sim.SimLog`."""
    u, y = np.asarray(log.u), np.asarray(log.y)
    cols = {
        "t": np.asarray(log.t),
        "tau1": u[:, 0],
        "tau2": u[:, 1],
        "qm1": y[:, 0],
        "qm2": y[:, 1],
        "acc_x": y[:, 2],
        "acc_z": y[:, 3],
    }
    qr = getattr(log, "qa_ref", None)
    if qr is not None:
        qr = np.asarray(qr)
        cols["qref1"], cols["qref2"] = qr[:, 0], qr[:, 1]
    p = getattr(log, "tcp", None)
    if p is not None:
        p = np.asarray(p)
        cols["tcp_x"], cols["tcp_z"] = p[:, 0], p[:, 1]
    m = getattr(log, "eval_mask", None)
    if m is not None:
        cols["eval"] = np.asarray(m).astype(float)
    return cols


def write_log(path: str, log) -> str:
    """Write a log in the format chosen by the extension (``.npz``, ``.csv``, ``.mat``)."""
    cols = record_columns(log)
    ext = os.path.splitext(path)[1].lower()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if ext == ".npz":
        np.savez(path, **cols)
    elif ext == ".csv":
        names = list(cols)
        data = np.stack([cols[k] for k in names], axis=1)
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
    elif ext == ".mat":
        from scipy.io import savemat

        savemat(path, cols)
    else:
        raise ValueError(f"path must end in .npz, .csv or .mat, got {path!r}")
    return path
