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
``qref1, qref2``  no     arm angle reference [rad] (model 2 needs it: its jerk is the input;
                         the observers start from its first row)
``tcp_x, tcp_z``  no     measured TCP, e.g. from a laser tracker [m]
``eval``      no         1 on the evaluation part of the path, else 0
============  =========  ==========================================================

CSV: a header row with these names, comma separated, every line ended (a file whose last line
has no line end is refused as cut short).  NPZ: one 1-D array per column name
(never unpickled).  MAT: one variable per column name, a row or column vector (needs scipy).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ._columns import read_columns
from ._files import atomic_write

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


def read_log(path: str) -> Record:
    """Read a log (``.npz``, ``.csv`` or ``.mat``) into a :class:`Record`.

    NaN in the measurement columns marks a missing sample (the filters skip it); NaN or inf
    in ``t``, the torques or the reference is an error.  Raises a one-line ``ValueError``
    naming the file (and the column) for a missing or malformed file or column (see
    :mod:`jaxfusion._columns`); columns other than those listed in the module docstring are
    ignored.
    """
    cols = read_columns(path, REQUIRED + OPTIONAL)
    t = cols.column("t", finite=True)
    n = t.shape[0]
    if n < 2:
        raise cols.error("column 't' needs at least 2 rows")
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise cols.error("column 't' must be strictly increasing")
    if np.max(np.abs(dt - np.median(dt))) > 1e-6 * max(np.median(dt), 1e-12) + 1e-9:
        raise cols.error("column 't' must be uniformly sampled")
    g = {k: cols.column(k, rows=n, finite=k in ("tau1", "tau2")) for k in REQUIRED}
    u = np.stack([g["tau1"], g["tau2"]], axis=1)
    y = np.stack([g["qm1"], g["qm2"], g["acc_x"], g["acc_z"]], axis=1)
    rec = Record(t=t, u=u, y=y)

    def pair(a, b, finite=False):
        return np.stack([cols.column(k, rows=n, finite=finite) for k in (a, b)], axis=1)

    if "qref1" in cols or "qref2" in cols:  # a reference is computed, never missing
        rec.qa_ref = pair("qref1", "qref2", finite=True)
        rec.jerk_ref = jerk_from_reference(rec.qa_ref, float(np.median(dt)))
    if "tcp_x" in cols or "tcp_z" in cols:
        rec.tcp = pair("tcp_x", "tcp_z")
    if "eval" in cols:
        rec.eval_mask = cols.column("eval", rows=n) > 0.5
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
    """Write a log in the format chosen by the extension (``.npz``, ``.csv``, ``.mat``).

    The file appears under ``path`` only once it is complete (written to a temporary file
    and renamed, :func:`jaxfusion._files.atomic_write`).
    """
    cols = record_columns(log)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".npz", ".csv", ".mat"):
        raise ValueError(f"path must end in .npz, .csv or .mat, got {path!r}")
    if ext == ".mat":
        from scipy.io import savemat
    with atomic_write(path) as fh:
        if ext == ".npz":
            np.savez(fh, **cols)
        elif ext == ".csv":
            names = list(cols)
            data = np.stack([cols[k] for k in names], axis=1)
            np.savetxt(fh, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")
        else:
            savemat(fh, cols)
    return path
