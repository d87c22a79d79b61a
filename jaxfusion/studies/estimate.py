"""Run an observer on a recorded log (``jaxfusion estimate``): estimated TCP as CSV + figure."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from .. import io as jio
from .._files import atomic_write, check_output_dir
from ..filters import DivergenceError, first_nonfinite
from ..models import tcp_from_states
from ..models.discretisation import stability_limit
from ..robot.params import TwoLinkFlexible
from ._common import observer_result, observer_spec, state_estimates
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

    Writes ``out/tcp_estimate.csv`` (columns ``t, tcp_x, tcp_z``) and ``out/tcp_estimate.png``
    (only after the estimate is known to be good: nothing is written on an error); when the
    log has a measured TCP the figure and the result compare with it.  The error figures are
    over the evaluation part where the TCP was measured (NaN in ``tcp_x``/``tcp_z``: the
    tracker lost the target); a non-finite estimate is never left out of them, it is an
    error.

    Raises:
        ValueError: unknown ``observer``; ``out`` not a writable folder; the log lacks what
            the observer's model needs; its sample time is beyond the stability limit of
            model 1's Euler discretisation (OBS1, OBS2); the observer diverged
            (:class:`~jaxfusion.filters.DivergenceError`, naming the first bad sample).
    """
    spec = observer_spec(observer)
    check_output_dir(out, "out")
    rec = jio.read_log(data)
    if spec.model == "linear_dynamics" and rec.jerk_ref is None:
        raise ValueError(f"{data}: observer {spec.name} needs the columns 'qref1', 'qref2'")
    robot = TwoLinkFlexible() if robot is None else robot
    Ts = rec.Ts
    if spec.model == "nonlinear":  # Euler on the flexible model: unstable beyond the limit
        limit = stability_limit(robot, "euler")
        if Ts >= limit:
            raise ValueError(
                f"{data}: the sample time {1000 * Ts:.4g} ms (the step of column 't') is beyond "
                f"the {limit * 1000:.3f} ms stability limit of model 1's Euler discretisation "
                f"({spec.name}); is 't' in seconds?"
            )
    if rec.qa_ref is not None:
        qa0 = np.asarray(rec.qa_ref[0])
    else:  # the first sample where both motor angles were measured (NaN: missing)
        seen = np.flatnonzero(np.all(np.isfinite(rec.y[:, 0:2]), axis=1))
        if seen.size == 0:
            raise ValueError(f"{data}: the columns 'qm1', 'qm2' have no finite sample")
        qa0 = np.asarray(rec.y[seen[0], 0:2])
    result = observer_result(spec, robot, Ts, rec, bias, qa0)
    found = first_nonfinite(result)
    if found is not None:
        k, field = found
        raise DivergenceError(
            f"{data}: {spec.name} diverged: its {field.replace('_', ' ')} are NaN or inf first "
            f"at sample {k} (t = {rec.t[k]:.6g} s)",
            sample=k,
            field=field,
        )
    p = np.asarray(tcp_from_states(robot, state_estimates(spec, result)))
    rmse = emax = None
    if rec.tcp is not None:
        e = 1000 * np.linalg.norm(p - rec.tcp, axis=1)
        m = rec.eval_mask & np.all(np.isfinite(rec.tcp), axis=1)
        if m.any():
            rmse, emax = float(np.sqrt(np.mean(e[m] ** 2))), float(e[m].max())
    csv = os.path.join(out, "tcp_estimate.csv")
    with atomic_write(csv) as fh:
        np.savetxt(fh, np.column_stack([rec.t, p]), delimiter=",", header="t,tcp_x,tcp_z",
                   comments="", fmt="%.10g")  # fmt: skip
    png = estimate_figure(spec.name, p, rec.tcp, os.path.join(out, "tcp_estimate.png"))
    t = np.asarray(rec.t)
    return EstimateResult(spec.name, int(t.shape[0]), float(Ts), t, p, rmse, emax, (csv, png))
