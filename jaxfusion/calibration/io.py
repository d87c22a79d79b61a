r"""Reading and writing accelerometer-calibration logs, and calibrating from them.

A log holds two tables (SI units; one row per sample) and, optionally, the robot's DH table.

**static** (required) — the robot holds a pose, the sensor reads gravity:

==========  =====================================================================
``pose``    integer pose index (several rows may share a pose)
``acc_x``   raw accelerometer reading along sensor x [m/s^2]
``acc_y``   ... sensor y [m/s^2]
``acc_z``   ... sensor z [m/s^2]
``gx``      x component, in the reference (flange) frame, of the *up* direction in this
            pose — the direction an ideal aligned sensor would read, i.e. the gravity
            reaction :math:`R_f^T e_z`; the seed's first pose is ``(0, 0, 1)``.  Any length
            (unit vector or m/s^2): it is normalised and multiplied by ``g``
``gy``      ... y component
``gz``      ... z component
==========  =====================================================================

**rotation** (optional; needed for the position) — axis 1 turns at constant speed in
several configurations (axes 2–6 held):

==========  =====================================================================
``config``  integer configuration index
``time``    sample time [s] (any origin; the speed is the slope of ``q1`` over ``time``
            per configuration, :func:`~jaxfusion.calibration.axis1_speed`)
``q1..q6``  joint angles [rad] at the sample, same convention as the DH table
``acc_x``   raw accelerometer reading along sensor x [m/s^2]
``acc_y``   ... sensor y [m/s^2]
``acc_z``   ... sensor z [m/s^2]
==========  =====================================================================

**dh** (optional; six rows, joint 1 first) — ``a`` [m], ``alpha`` [rad], ``d`` [m],
``theta_offset`` [rad], standard DH (:class:`~jaxfusion.robot.sixaxis.SixAxisDH`).  Without
it the default robot is used unless one is passed in.

File types, chosen by suffix:

* ``.csv`` — sections introduced by a line ``[static]``, ``[rotation]`` or ``[dh]``, each
  followed by a comma-separated header line of column names (any order; extra columns are
  ignored) and the data rows.  Blank lines and ``#`` comments are skipped.
* ``.npz`` — one 1-D array per column, named ``<table>_<column>``: ``static_pose``,
  ``static_acc_x``, ..., ``rotation_q3``, ..., ``dh_theta_offset``.  Never unpickled.
* ``.mat`` — the same variable names (MATLAB row or column vectors); needs scipy.

A missing or malformed column raises a one-line ``ValueError`` naming the file, the table
and the column.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._columns import Columns, read_columns
from .._files import atomic_write
from ..robot.sixaxis import G_DEFAULT, SensorMount, SixAxisDH
from .orientation import OrientationFit, fit_orientation
from .position import PositionFit, axis1_speed, fit_position
from .rotations import rotvec_from_matrix

__all__ = [
    "STATIC_COLUMNS",
    "ROTATION_COLUMNS",
    "DH_COLUMNS",
    "CalibrationData",
    "CalibrationResult",
    "load_calibration_data",
    "save_calibration_data",
    "write_calibration_example",
    "calibrate",
    "calibrate_from_file",
    "format_calibration",
]

STATIC_COLUMNS = ("pose", "acc_x", "acc_y", "acc_z", "gx", "gy", "gz")
ROTATION_COLUMNS = ("config", "time", "q1", "q2", "q3", "q4", "q5", "q6", "acc_x", "acc_y", "acc_z")
DH_COLUMNS = ("a", "alpha", "d", "theta_offset")
_TABLES = {"static": STATIC_COLUMNS, "rotation": ROTATION_COLUMNS, "dh": DH_COLUMNS}
_INTEGER = {("static", "pose"), ("rotation", "config")}


class CalibrationData(NamedTuple):
    """A calibration log in memory (NumPy arrays, float64; see the module docstring).

    Fields: ``static_pose`` ``(n,)`` int; ``static_acc`` ``(n, 3)`` [m/s^2];
    ``static_up`` ``(n, 3)`` unit up directions in the reference frame; ``rotation_config``
    ``(m,)`` int, ``rotation_time`` ``(m,)`` [s], ``rotation_q`` ``(m, 6)`` [rad],
    ``rotation_acc`` ``(m, 3)`` [m/s^2] (all four ``None`` without a rotation table);
    ``robot`` a :class:`SixAxisDH` from the dh table, or ``None``."""

    static_pose: np.ndarray
    static_acc: np.ndarray
    static_up: np.ndarray
    rotation_config: np.ndarray | None = None
    rotation_time: np.ndarray | None = None
    rotation_q: np.ndarray | None = None
    rotation_acc: np.ndarray | None = None
    robot: SixAxisDH | None = None


class CalibrationResult(NamedTuple):
    """Result of :func:`calibrate` / :func:`calibrate_from_file`.

    Fields: ``orientation`` (:class:`OrientationFit`); ``position`` (:class:`PositionFit`, or
    ``None`` without rotation data); ``configs`` ``(C,)`` configuration indices and
    ``omega`` ``(C,)`` their estimated axis-1 speeds [rad/s] (empty without rotation data);
    ``n_static``, ``n_poses``, ``n_rotation`` counts; ``source`` the file name or ``""``."""

    orientation: OrientationFit
    position: PositionFit | None
    configs: np.ndarray
    omega: np.ndarray
    n_static: int
    n_poses: int
    n_rotation: int
    source: str = ""


# ----------------------------------------------------------------------------- reading


def _scipy_io():
    try:
        import scipy.io
    except ImportError as e:
        raise ImportError(
            "reading or writing .mat calibration logs needs scipy (pip install scipy); "
            "CSV and NPZ work without it"
        ) from e
    return scipy.io


_KEYS = tuple(f"{t}_{c}" for t, cols in _TABLES.items() for c in cols)


def _table(cols: Columns, table: str) -> dict[str, np.ndarray]:
    """The table's columns, all finite and as long as its first; indices integer."""
    first = cols.column(f"{table}_{_TABLES[table][0]}", finite=True)
    if len(first) == 0:
        raise cols.error(f"the {table} table has no rows")
    out = {c: cols.column(f"{table}_{c}", rows=len(first), finite=True) for c in _TABLES[table]}
    for c in _TABLES[table]:
        if (table, c) in _INTEGER and not np.all(out[c] == np.round(out[c])):
            raise cols.error(f"column {cols.label(f'{table}_{c}')} must hold integer indices")
    return out


OUTLIER_FACTOR = 100.0  # a reading this many times the median one is a corrupt sample
MAX_ANGLE = 1000.0  # [rad]; about 160 turns: beyond it a joint angle is no reading


def _refuse_outliers(cols: Columns, table: str, acc: np.ndarray, q: np.ndarray | None = None):
    """A finite but absurd value (``1e300``) would otherwise surface as a wrong diagnosis
    deep in the fit ("collinear gravity directions") or as a result of inf."""
    size = np.abs(acc).max(axis=1)  # not the norm: squaring 1e300 overflows
    med = float(np.median(size))
    k, j = np.unravel_index(int(np.argmax(np.abs(acc))), acc.shape)
    if size[k] > OUTLIER_FACTOR * max(med, np.finfo(float).tiny):
        raise cols.error(
            f"column 'acc_{'xyz'[j]}' of the {table} table: {acc[k, j]:.3g} m/s^2 in row {k} "
            f"is over {OUTLIER_FACTOR:g} times the median reading ({med:.3g}; a corrupt sample?)"
        )
    if q is not None and np.any(np.abs(q) > MAX_ANGLE):
        k, j = np.unravel_index(int(np.argmax(np.abs(q))), q.shape)
        raise cols.error(
            f"column 'q{j + 1}' of the {table} table: {q[k, j]:.3g} rad in row {k} is beyond "
            f"{MAX_ANGLE:g} rad (not a joint angle)"
        )


def _has(cols: Columns, table: str) -> bool:
    return any(k.startswith(table + "_") for k in cols.arrays)


def _assemble(cols: Columns) -> CalibrationData:
    if not _has(cols, "static"):
        raise cols.error("no static table (a [static] section or static_* arrays) found")
    st = _table(cols, "static")
    acc = np.stack([st["acc_x"], st["acc_y"], st["acc_z"]], axis=1)
    _refuse_outliers(cols, "static", acc)
    up = np.stack([st["gx"], st["gy"], st["gz"]], axis=1)
    norm = np.linalg.norm(up, axis=1)
    if np.any(norm == 0):
        raise cols.error(
            f"column 'gx' of the static table: the direction (gx, gy, gz) is zero in row "
            f"{int(np.argmin(norm))}"
        )
    data = dict(
        static_pose=st["pose"].astype(np.int64), static_acc=acc, static_up=up / norm[:, None]
    )
    if _has(cols, "rotation"):
        ro = _table(cols, "rotation")
        ro_q = np.stack([ro[f"q{i}"] for i in range(1, 7)], axis=1)
        ro_acc = np.stack([ro["acc_x"], ro["acc_y"], ro["acc_z"]], axis=1)
        _refuse_outliers(cols, "rotation", ro_acc, ro_q)
        data.update(
            rotation_config=ro["config"].astype(np.int64),
            rotation_time=ro["time"],
            rotation_q=ro_q,
            rotation_acc=ro_acc,
        )
    if _has(cols, "dh"):
        dh = _table(cols, "dh")
        if len(dh["a"]) != 6:
            raise cols.error(
                f"column 'a' of the dh table has {len(dh['a'])} rows, expected 6 (one per joint)"
            )
        data["robot"] = SixAxisDH(**{c: jnp.asarray(dh[c]) for c in DH_COLUMNS})
    return CalibrationData(**data)


def load_calibration_data(path: str | os.PathLike) -> CalibrationData:
    """Load a calibration log (``.csv``, ``.npz`` or ``.mat``; format in the module docstring).

    Args:
        path: the file.

    Returns:
        :class:`CalibrationData` (NumPy float64 arrays; up directions normalised).

    Raises:
        ValueError: one line naming the file (and the table and column) for a missing or
            malformed file or column (see :mod:`jaxfusion._columns`: unreadable, pickled,
            non-numeric, 2-D, duplicated, non-finite, wrong length, non-integer index), an
            accelerometer reading over ``OUTLIER_FACTOR`` times the median one or a joint
            angle beyond ``MAX_ANGLE`` (a corrupt sample), or an unsupported suffix.
        ImportError: for ``.mat`` without scipy.
    """
    return _assemble(read_columns(path, _KEYS, sections=tuple(_TABLES)))


# ----------------------------------------------------------------------------- writing


def _columns_of(data: CalibrationData) -> dict[str, dict[str, np.ndarray]]:
    acc, up = np.asarray(data.static_acc), np.asarray(data.static_up)
    tables = {
        "static": {
            "pose": np.asarray(data.static_pose),
            "acc_x": acc[:, 0],
            "acc_y": acc[:, 1],
            "acc_z": acc[:, 2],
            "gx": up[:, 0],
            "gy": up[:, 1],
            "gz": up[:, 2],
        }
    }
    if data.rotation_q is not None:
        q, ra = np.asarray(data.rotation_q), np.asarray(data.rotation_acc)
        ro = {"config": np.asarray(data.rotation_config), "time": np.asarray(data.rotation_time)}
        ro.update({f"q{i + 1}": q[:, i] for i in range(6)})
        ro.update({"acc_x": ra[:, 0], "acc_y": ra[:, 1], "acc_z": ra[:, 2]})
        tables["rotation"] = ro
    if data.robot is not None:
        tables["dh"] = {c: np.asarray(getattr(data.robot, c)) for c in DH_COLUMNS}
    return tables


def _fmt(table: str, col: str, x) -> str:
    return str(int(x)) if (table, col) in _INTEGER else repr(float(x))


def save_calibration_data(path: str | os.PathLike, data: CalibrationData) -> None:
    """Write ``data`` as ``.csv``, ``.npz`` or ``.mat`` (by suffix) in the documented format.

    Floats are written with full precision (``repr``), so a round trip is exact."""
    path = Path(path)
    tables = _columns_of(data)
    suffix = path.suffix.lower()
    if suffix == ".csv":
        lines = ["# jaxfusion accelerometer calibration log (format: jaxfusion.calibration.io)"]
        for t, cols in tables.items():
            names = list(_TABLES[t])
            lines += ["", f"[{t}]", ",".join(names)]
            n = len(cols[names[0]])
            lines += [",".join(_fmt(t, c, cols[c][k]) for c in names) for k in range(n)]
        with atomic_write(path, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    elif suffix in (".npz", ".mat"):
        flat = {
            f"{t}_{c}": np.asarray(v, dtype=np.int64 if (t, c) in _INTEGER else np.float64)
            for t, cols in tables.items()
            for c, v in cols.items()
        }
        with atomic_write(path) as fh:
            if suffix == ".npz":
                np.savez(fh, **flat)
            else:
                _scipy_io().savemat(fh, flat)
    else:
        raise ValueError(f"{path.name}: unsupported file type '{suffix}' (use .csv, .npz, .mat)")


def write_calibration_example(
    path: str | os.PathLike,
    robot: SixAxisDH | None = None,
    mount: SensorMount | None = None,
    *,
    errors=None,
    seed: int = 0,
    samples_per_pose: int = 1,
    omega: float = 1.0,
    duration: float = 2.0,
    rate: float = 100.0,
    include_dh: bool = True,
) -> CalibrationData:
    """Simulate both experiments and write them in the log format (suffix picks the type).

    Args:
        path: output ``.csv``, ``.npz`` or ``.mat``.
        robot: the DH table (default :class:`SixAxisDH`); written as the dh table when
            ``include_dh``.
        mount: the true sensor mount (default: the seed's first mounting,
            :func:`~jaxfusion.calibration.seed_mounts`).
        errors: :class:`~jaxfusion.calibration.AccelerometerErrors`; default
            ``AccelerometerErrors.typical()``.
        seed: integer seed of the PRNG key (split between the two experiments).
        samples_per_pose, omega, duration, rate: see
            :func:`~jaxfusion.calibration.simulate_static` / ``simulate_rotation``
            (default poses and configurations).

    Returns:
        The :class:`CalibrationData` that was written.
    """
    from .simulate import AccelerometerErrors, seed_mounts, simulate_rotation, simulate_static

    robot = SixAxisDH() if robot is None else robot
    mount = seed_mounts()[0] if mount is None else mount
    errors = AccelerometerErrors.typical() if errors is None else errors
    k_static, k_rot = jax.random.split(jax.random.PRNGKey(seed))
    st = simulate_static(robot, mount, k_static, samples_per_pose=samples_per_pose, errors=errors)
    ro = simulate_rotation(
        robot, mount, k_rot, omega=omega, duration=duration, rate=rate, errors=errors
    )
    up = np.asarray(st.rho_s, dtype=np.float64)
    data = CalibrationData(
        static_pose=np.asarray(st.pose, dtype=np.int64),
        static_acc=np.asarray(st.rho_a, dtype=np.float64),
        static_up=up / np.linalg.norm(up, axis=1, keepdims=True),
        rotation_config=np.asarray(ro.config, dtype=np.int64),
        rotation_time=np.asarray(ro.t, dtype=np.float64),
        rotation_q=np.asarray(ro.q, dtype=np.float64),
        rotation_acc=np.asarray(ro.acc, dtype=np.float64),
        robot=robot if include_dh else None,
    )
    save_calibration_data(path, data)
    return data


# ----------------------------------------------------------------------------- calibrating


def calibrate(
    data: CalibrationData,
    robot: SixAxisDH | None = None,
    *,
    g: float = G_DEFAULT,
    source: str = "",
) -> CalibrationResult:
    r"""Orientation/scale from the static table, then position from the rotation table.

    ``rho_s = g * static_up``; :func:`fit_orientation` gives ``(R, kappa, rho0)``; per
    configuration the axis-1 speed is the slope of ``q1`` over ``time``
    (:func:`axis1_speed`), and :func:`fit_position` solves the stacked system with the
    calibrated orientation.

    Args:
        data: a loaded log.
        robot: DH table; default the log's dh table, else :class:`SixAxisDH`.
        g: gravitational acceleration [m/s^2].
        source: a label for :func:`format_calibration`.
    """
    robot = data.robot if robot is None else robot
    robot = SixAxisDH() if robot is None else robot
    rho_a = jnp.asarray(data.static_acc)
    rho_s = g * jnp.asarray(data.static_up)
    orient = fit_orientation(rho_a, rho_s)
    configs = np.zeros(0, dtype=np.int64)
    omegas = np.zeros(0)
    position = None
    n_rot = 0
    if data.rotation_q is not None:
        cfg = np.asarray(data.rotation_config)
        configs = np.unique(cfg)
        omega_k = np.zeros(len(cfg))
        omegas = np.zeros(len(configs))
        for i, c in enumerate(configs):
            sel = cfg == c
            try:
                w = float(axis1_speed(data.rotation_time[sel], data.rotation_q[sel, 0]))
            except ValueError as e:
                raise ValueError(f"rotation config {int(c)}: {e}") from None
            omegas[i], omega_k[sel] = w, w
        position = fit_position(
            robot,
            jnp.asarray(data.rotation_q),
            jnp.asarray(data.rotation_acc),
            jnp.asarray(omega_k),
            orient,
        )
        n_rot = len(cfg)
    return CalibrationResult(
        orientation=orient,
        position=position,
        configs=configs,
        omega=omegas,
        n_static=len(data.static_pose),
        n_poses=len(np.unique(data.static_pose)),
        n_rotation=n_rot,
        source=source,
    )


def calibrate_from_file(
    path: str | os.PathLike, robot: SixAxisDH | None = None, *, g: float = G_DEFAULT
) -> CalibrationResult:
    """:func:`load_calibration_data` then :func:`calibrate` (the ``jaxfusion calibrate`` CLI).

    Args:
        path: ``.csv``, ``.npz`` or ``.mat`` log.
        robot: DH table overriding the file's; default the file's, else :class:`SixAxisDH`.
        g: gravitational acceleration [m/s^2].
    """
    return calibrate(load_calibration_data(path), robot, g=g, source=Path(path).name)


def format_calibration(result: CalibrationResult) -> str:
    """A human-readable report of a :class:`CalibrationResult` (angles in degrees, position
    in cm, one-sigma standard deviations after ``±``)."""
    o = result.orientation
    deg = 180.0 / np.pi
    R = np.asarray(o.R)
    rv = np.asarray(rotvec_from_matrix(o.R)) * deg
    v3 = lambda v, f="{:+.4f}": "(" + ", ".join(f.format(x) for x in np.asarray(v)) + ")"
    title = "Accelerometer calibration" + (f" — {result.source}" if result.source else "")
    lines = [
        title,
        f"Orientation and scale: {result.n_poses} poses, {result.n_static} static readings",
        f"  R (sensor axes -> flange axes), det = {float(np.linalg.det(R)):+.6f}:",
        *("    [" + "  ".join(f"{x:+.5f}" for x in row) + "]" for row in R),
        f"  rotation vector {v3(rv, '{:+.3f}')} deg,"
        f" std {v3(np.asarray(o.rotvec_std) * deg, '{:.3f}')} deg",
        f"  kappa = {float(o.kappa):.6f} ± {float(o.kappa_std):.6f}",
        f"  rho0  = {v3(o.rho0)} ± {v3(o.rho0_std, '{:.4f}')} m/s^2",
        f"  residual RMS {float(o.residual_rms):.4g} m/s^2",
    ]
    p = result.position
    if p is None:
        lines.append("Position: no rotation data")
    else:
        speeds = ", ".join(f"{w:.4f}" for w in result.omega)
        lines += [
            f"Position: {len(result.configs)} configurations, {result.n_rotation} samples, "
            f"axis-1 speed {speeds} rad/s",
            f"  l = {v3(np.asarray(p.l) * 100, '{:+.2f}')} cm  (flange frame)",
            f"  std {v3(np.asarray(p.std) * 100, '{:.2f}')} cm from the residuals,"
            f" {v3(np.asarray(p.std_total) * 100, '{:.2f}')} cm with the orientation"
            " uncertainty",
            f"  residual RMS {float(p.residual_rms):.4g} m/s^2",
        ]
    return "\n".join(lines)
