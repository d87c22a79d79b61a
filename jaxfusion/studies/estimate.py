"""Run an observer on a recorded log (``jaxfusion estimate``): estimated TCP as CSV + figure."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from .. import io as jio
from .._files import atomic_write
from ..models import tcp_from_states
from ..robot.params import TwoLinkFlexible
from ._common import observer_spec, run_observer
from ._figures import estimate_figure

__all__ = ["EstimateResult", "estimate_from_file"]


class EstimateResult(NamedTuple):
    """:func:`estimate_from_file`'s result: the estimated TCP ``(N, 2)`` [m] at the log's
    times ``t`` ``(N,)``; when the log has a measured TCP, the RMS and max of the error on its
    evaluation part [mm] (else ``None``); the files written."""

    observer: str
    samples: int
    Ts: float
    t: np.ndarray
    tcp: np.ndarray
    rmse_mm: float | None
    max_mm: float | None
    files: tuple[str, ...]


def estimate_from_file(
    data: str, observer: str = "OBS1", out: str = "out/estimate", bias: bool = False, robot=None
) -> EstimateResult:
    """Estimate the TCP from the log in ``data`` with ``observer`` (``OBS1`` .. ``OBS6``).

    Writes ``out/tcp_estimate.csv`` (columns ``t, tcp_x, tcp_z``) and ``out/tcp_estimate.png``;
    when the log has a measured TCP the figure and the result compare with it.

    Raises:
        ValueError: unknown ``observer``; the log lacks what the observer's model needs.
    """
    spec = observer_spec(observer)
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
    csv = os.path.join(out, "tcp_estimate.csv")
    with atomic_write(csv) as fh:
        np.savetxt(fh, np.column_stack([rec.t, p]), delimiter=",", header="t,tcp_x,tcp_z",
                   comments="", fmt="%.10g")  # fmt: skip
    rmse = emax = None
    if rec.tcp is not None:
        e = 1000 * np.linalg.norm(p - rec.tcp, axis=1)
        m = rec.eval_mask & np.isfinite(e)  # NaN in tcp_x/tcp_z: the tracker lost the target
        if m.any():
            rmse, emax = float(np.sqrt(np.mean(e[m] ** 2))), float(e[m].max())
    png = estimate_figure(spec.name, p, rec.tcp, os.path.join(out, "tcp_estimate.png"))
    t = np.asarray(rec.t)
    return EstimateResult(spec.name, int(t.shape[0]), float(Ts), t, p, rmse, emax, (csv, png))
