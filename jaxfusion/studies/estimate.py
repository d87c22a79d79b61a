"""Run an observer on a recorded log (``jaxfusion estimate``): estimated TCP as CSV + figure."""

from __future__ import annotations

import os

import numpy as np

from .. import io as jio
from ..models import tcp_from_states
from ..robot.params import TwoLinkFlexible
from . import _plot
from .observers import OBSERVERS, available_observers, run_observer


def estimate_from_file(
    data: str, observer: str = "OBS1", out: str = "out/estimate", bias: bool = False, robot=None
):
    """Estimate the TCP from the log in ``data`` with ``observer`` (``OBS1`` .. ``OBS6``).

    Writes ``out/tcp_estimate.csv`` (columns ``t, tcp_x, tcp_z``) and ``out/tcp_estimate.png``;
    when the log has a measured TCP the figure and the returned summary compare with it.
    """
    specs = {s.name: s for s in OBSERVERS}
    if observer.upper() not in specs:
        raise ValueError(f"observer must be one of {sorted(specs)}, got {observer!r}")
    spec = specs[observer.upper()]
    if spec not in available_observers():
        raise ValueError(f"observer {spec.name} ({spec.label}) is not available in this version")
    rec = jio.read_log(data)
    if spec.model == "linear_dynamics" and rec.jerk_ref is None:
        raise ValueError(f"{data}: observer {spec.name} needs the columns 'qref1', 'qref2'")
    robot = TwoLinkFlexible() if robot is None else robot
    Ts = rec.Ts
    if rec.qa_ref is not None:
        qa0 = np.asarray(rec.qa_ref[0])
    else:  # the first sample where both motor angles were measured (NaN: missing)
        seen = np.flatnonzero(np.all(np.isfinite(rec.y[:, 0:2]), axis=1))
        if seen.size == 0:
            raise ValueError(f"{data}: the columns 'qm1', 'qm2' have no finite sample")
        qa0 = np.asarray(rec.y[seen[0], 0:2])
    xs = run_observer(spec, robot, Ts, rec, bias, qa0)
    p = np.asarray(tcp_from_states(robot, xs))
    os.makedirs(out, exist_ok=True)
    csv = os.path.join(out, "tcp_estimate.csv")
    np.savetxt(
        csv,
        np.column_stack([rec.t, p]),
        delimiter=",",
        header="t,tcp_x,tcp_z",
        comments="",
        fmt="%.10g",
    )
    summary = {"observer": spec.name, "samples": int(rec.t.shape[0]), "Ts": Ts}
    fig, ax = _plot.new_figure()
    ax.plot(1000 * p[:, 0], 1000 * p[:, 1], lw=1.2, label=f"{spec.name} estimate")
    if rec.tcp is not None:
        e = 1000 * np.linalg.norm(p - rec.tcp, axis=1)
        m = rec.eval_mask & np.isfinite(e)  # NaN in tcp_x/tcp_z: the tracker lost the target
        if m.any():
            summary.update(rmse_mm=float(np.sqrt(np.mean(e[m] ** 2))), max_mm=float(e[m].max()))
        ax.plot(1000 * rec.tcp[:, 0], 1000 * rec.tcp[:, 1], "k--", lw=1, label="measured TCP")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    png = _plot.save(fig, os.path.join(out, "tcp_estimate.png"))
    summary["files"] = [csv, png]
    return summary
