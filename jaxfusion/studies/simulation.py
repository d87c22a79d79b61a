"""The simulation study: one closed-loop run of a scenario, its log and the path figure."""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import numpy as np

from .. import io as jio
from ..robot.kinematics import tcp
from ..sim import SimLog
from ..sim.trajectory import Path, default_path
from ._common import simulated_record, tcp_errors
from ._figures import simulation_figure
from ._tables import simulation_summary

__all__ = ["SimulationSummary", "SimulationResult", "run_simulation", "format_summary"]


class SimulationSummary(NamedTuple):
    """Numbers of one simulated record: lengths, sample time ``Ts_s`` [s], the TCP tracking
    error (true TCP vs reference) and the error of the TCP computed from the measured motor
    angles with rigid kinematics, on the evaluation part [mm]; peak TCP speed, gearbox
    deflection and motor torque ``(2,)`` [N m]."""

    scenario: str
    samples: int
    duration_s: float
    Ts_s: float
    eval_samples: int
    tracking_rmse_mm: float
    tracking_max_mm: float
    motor_angle_tcp_rmse_mm: float
    max_tcp_speed_m_s: float
    max_deflection_mrad: float
    max_torque_Nm: tuple[float, float]


class SimulationResult(NamedTuple):
    """:func:`run_simulation`'s result: the log, its :class:`SimulationSummary` and the files
    written (unpacks as ``log, summary, files``)."""

    log: SimLog
    summary: SimulationSummary
    files: tuple[str, ...] = ()


def run_simulation(
    scenario: str = "SIM1", seed: int = 0, path: Path | None = None, out: str | None = None
) -> SimulationResult:
    """Simulate ``scenario`` along ``path`` (default the pentagon) with the noise of
    ``PRNGKey(seed)`` and (if ``out``) write ``log.npz``, ``log.csv`` and ``path.png``."""
    sc, traj, log = simulated_record(scenario, default_path() if path is None else path, seed)
    m = np.asarray(log.eval_mask, dtype=bool)
    err, track_rmse, _ = tcp_errors(log.tcp, log.tcp_ref, m)
    qm_tcp = jax.vmap(lambda q: tcp(sc.nominal, q))(log.y[:, 0:2])
    base_rmse = tcp_errors(qm_tcp, log.tcp, m)[1]
    defl = np.asarray(log.x[:, 0:2] - log.x[:, 2:4])
    speed = np.linalg.norm(np.diff(np.asarray(log.tcp), axis=0), axis=1) / sc.Ts
    summary = SimulationSummary(
        scenario=sc.name,
        samples=int(log.t.shape[0]),
        duration_s=float(log.t[-1]),
        Ts_s=float(sc.Ts),
        eval_samples=int(m.sum()),
        tracking_rmse_mm=track_rmse,
        tracking_max_mm=float(err.max()),
        motor_angle_tcp_rmse_mm=base_rmse,
        max_tcp_speed_m_s=float(np.max(speed)),
        max_deflection_mrad=float(1000 * np.abs(defl).max()),
        max_torque_Nm=tuple(float(v) for v in np.abs(np.asarray(log.u)).max(axis=0)),
    )
    files = ()
    if out is not None:
        os.makedirs(out, exist_ok=True)
        files = (
            jio.write_log(os.path.join(out, "log.npz"), log),
            jio.write_log(os.path.join(out, "log.csv"), log),
            simulation_figure(summary, log, traj, tcp(sc.nominal, np.zeros(2)), out),
        )
    return SimulationResult(log, summary, files)


format_summary = simulation_summary
