"""The observer study (DESIGN.md §5, §6): OBS1–OBS6 and the motor-angle baseline on a SIM.

For each observer and with/without bias states the study reports the TCP error
``e_k = |p_k - p̂_k|`` (mm) on the evaluation part — RMSE and max — and the wall time per
sample of the observer's online step with its real-time factor ``Ts / t_step``.

======  =========================  =====================================
name    estimator                  model (DESIGN.md §4)
======  =========================  =====================================
OBS1    EKF                        1: nonlinear
OBS2    EKS (extended RTS)         1: nonlinear (offline)
OBS3    EKF                        2: linear dynamics, jerk input
OBS4    particle filter, EKF prop  2: linear dynamics, jerk input
OBS5    EKF                        3: nonlinear, acceleration input
OBS6    linear observer (poles)    4: linear, acceleration input
UKF     unscented KF (kappa = 0)   1: nonlinear (beyond the seed)
IEKS    iterated EKS (5 passes)    1: nonlinear (offline, beyond the seed)
======  =========================  =====================================

The UKF and the IEKS are timed offline (the whole record, per sample), noted in the row.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from .._types import Array, Float
from ..filters import ekf_online, linear_observer_from_model, observer_online, pf_online
from ..models import model_data, motor_angle_tcp, tcp_from_states
from ..sim.trajectory import default_path
from ._common import (
    OBSERVERS,
    ObserverSpec,
    build_model,
    observer_result,
    run_observer,
    simulated_record,
    tcp_errors,
    write_study,
)
from ._figures import observer_figures
from ._tables import observers_table
from .timing import time_online

__all__ = [
    "OBSERVERS",
    "ObserverSpec",
    "ObserverRow",
    "ObserverTraces",
    "ObserverStudyResult",
    "run_observer",
    "online_timing",
    "observer_study",
    "format_table",
]


class ObserverRow(NamedTuple):
    """One observer with or without bias states.

    ``rmse_mm``/``max_mm``: TCP error on the evaluation part [mm] (``None`` when the model has
    no observer gain, see ``note``); ``us_per_step``: median wall time of one online step
    [µs] (``None``: not timed, or the offline smoother; the UKF and IEKS: the whole record's
    time per sample, ``note`` says so); ``realtime_factor``: ``Ts / t_step``.
    """

    observer: str
    label: str
    bias: bool
    rmse_mm: float | None
    max_mm: float | None
    us_per_step: float | None = None
    realtime_factor: float | None = None
    note: str = ""


class ObserverTraces(NamedTuple):
    """The curves behind the study's figures (``N`` samples, positions in m).

    ``estimates`` maps ``(observer, bias)`` to the estimated TCP ``(N, 2)`` and ``errors``
    to its error ``(N,)`` [mm]; ``baseline_tcp`` is the TCP of the motor angles through the
    rigid kinematics, ``start`` the path's start point ``(2,)``, ``tcp_d``/``tcp_dd`` the
    reference TCP velocity and acceleration ``(N, 2)``.
    """

    t: Float[Array, " N"]
    tcp: Float[Array, "N 2"]
    tcp_ref: Float[Array, "N 2"]
    eval_mask: np.ndarray
    start: Float[Array, "2"]
    tcp_d: Float[Array, "N 2"]
    tcp_dd: Float[Array, "N 2"]
    baseline_tcp: Float[Array, "N 2"]
    baseline_errors: Float[Array, " N"]
    estimates: dict
    errors: dict


class ObserverStudyResult(NamedTuple):
    """:func:`observer_study`'s result: the baseline's TCP RMSE and max [mm], one
    :class:`ObserverRow` per observer and bias option, the curves and the files written."""

    scenario: str
    samples: int
    Ts: float
    baseline_rmse_mm: float
    baseline_max_mm: float
    rows: tuple[ObserverRow, ...]
    traces: ObserverTraces
    files: tuple[str, ...] = ()

    def row(self, observer: str, bias: bool = False) -> ObserverRow:
        """The row of ``observer`` (e.g. ``"OBS1"``) with or without bias states."""
        for r in self.rows:
            if r.observer == observer and r.bias == bool(bias):
                return r
        raise KeyError((observer, bias))


def offline_timing(spec: ObserverSpec, robot, Ts, record, bias, qa0, repeats=5) -> float:
    """Best µs per sample of ``spec``'s whole-record run (compiled first)."""
    run = lambda: jax.block_until_ready(observer_result(spec, robot, Ts, record, bias, qa0))  # noqa: E731
    run()
    best = min(_seconds(run) for _ in range(repeats))
    return 1e6 * best / int(record.t.shape[0])


def _seconds(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


OFFLINE_TIMED = ("ukf", "ieks")


def online_timing(spec: ObserverSpec, robot, Ts, record, bias, qa0, opts=None, repeats=200):
    """Median µs per online step of ``spec`` (``None`` for the offline smoother; the UKF and
    IEKS: :func:`offline_timing`)."""
    opts = {} if opts is None else dict(opts)
    if spec.estimator in OFFLINE_TIMED:
        return offline_timing(spec, robot, Ts, record, bias, qa0)
    model = build_model(spec, robot, Ts, bias, qa0)
    ys, us = model_data(spec.model, robot, Ts, record)
    ys, us = np.asarray(ys), np.asarray(us)
    if spec.estimator == "ekf":
        # The AOT-compiled stepper a robot controller would use (model values frozen).
        online = ekf_online(model, nu=us.shape[1])
    elif spec.estimator == "pf":
        n = int(opts.get("num_particles", 300))
        online = pf_online(model, jax.random.PRNGKey(0), n, linearise_at="mean", nu=us.shape[1])
    elif spec.estimator == "linear":
        online = observer_online(linear_observer_from_model(model, us.shape[1], Ts=Ts))
    else:
        return None
    med, _ = time_online(lambda s, y, u: (s, online.update(y, u)), None, ys, us, repeats=repeats)
    return med


def observer_study(
    scenario: str = "SIM1",
    out: str | None = None,
    seed: int = 0,
    path=None,
    observers=None,
    biases=(False, True),
    num_particles: int = 300,
    timing: bool = True,
    progress: bool = True,
) -> ObserverStudyResult:
    """Run the observers on one simulated record of ``scenario``.

    Args:
        scenario: ``"SIM1"``, ``"SIM2"`` or ``"SIM3"``.
        out: folder for ``observers.md``, ``observers.json``, ``paths_bias*.png`` and
            ``errors.png``; ``None`` writes nothing.
        seed: seed of the record's noise and of the particle filter.
        path: the TCP path (default :func:`~jaxfusion.sim.trajectory.default_path`).
        observers: the :class:`ObserverSpec` s to run (default all of :data:`OBSERVERS`).
        biases: run each observer with these bias-state options.
        num_particles: particles of OBS4.
        timing: time each online step (:func:`online_timing`).
        progress: show a tqdm progress bar.

    Returns:
        :class:`ObserverStudyResult`.
    """
    sc, traj, log = simulated_record(scenario, default_path() if path is None else path, seed)
    qa0 = traj.qa[0]
    specs = OBSERVERS if observers is None else tuple(observers)
    opts = {"num_particles": num_particles}
    base_p = np.asarray(motor_angle_tcp(sc.nominal, log.y[:, 0:2]))
    base_e, base_rmse, base_max = tcp_errors(base_p, log.tcp, log.eval_mask)
    rows, estimates, errors = [], {}, {}
    jobs = [(s, b) for s in specs for b in biases]
    it = tqdm(jobs, desc=f"observers {sc.name}", disable=not progress)
    for spec, bias in it:
        it.set_postfix_str(f"{spec.name} bias={bias}")
        try:
            xs = run_observer(
                spec, sc.nominal, sc.Ts, log, bias, qa0, jax.random.PRNGKey(seed), opts
            )
        except ValueError as e:
            if "not observable" not in str(e):
                raise
            # e.g. OBS6 with bias states: a constant motor-angle bias cannot be told apart
            # from a shift of both angles in the linear model 4 (no gravity term), so no
            # observer gain exists; reported, not hidden.
            rows.append(ObserverRow(spec.name, spec.label, bool(bias), None, None,
                                    note="not observable"))  # fmt: skip
            continue
        p = np.asarray(tcp_from_states(sc.nominal, xs))
        e, rmse, emax = tcp_errors(p, log.tcp, log.eval_mask)
        us = online_timing(spec, sc.nominal, sc.Ts, log, bias, qa0, opts) if timing else None
        rt = None if us is None else 1e6 * sc.Ts / us
        note = "timed offline" if timing and spec.estimator in OFFLINE_TIMED else ""
        rows.append(ObserverRow(spec.name, spec.label, bool(bias), rmse, emax, us, rt, note))
        estimates[spec.name, bool(bias)], errors[spec.name, bool(bias)] = p, e
    traces = ObserverTraces(
        t=np.asarray(log.t),
        tcp=np.asarray(log.tcp),
        tcp_ref=np.asarray(log.tcp_ref),
        eval_mask=np.asarray(log.eval_mask, dtype=bool),
        start=np.asarray(traj.start),
        tcp_d=np.asarray(traj.tcp_d),
        tcp_dd=np.asarray(traj.tcp_dd),
        baseline_tcp=base_p,
        baseline_errors=base_e,
        estimates=estimates,
        errors=errors,
    )
    result = ObserverStudyResult(
        sc.name, int(log.t.shape[0]), float(sc.Ts), base_rmse, base_max, tuple(rows), traces
    )
    if out is not None:
        result = result._replace(files=_write(result, out))
    return result


format_table = observers_table


def _write(result: ObserverStudyResult, out: str) -> tuple[str, ...]:
    data = {k: v for k, v in result._asdict().items() if k not in ("traces", "files")}
    return write_study(out, ("observers.md", format_table(result) + "\n"), ("observers.json", data),
                       lambda: observer_figures(result, out))  # fmt: skip
