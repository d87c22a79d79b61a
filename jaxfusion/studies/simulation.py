"""The simulation study: one closed-loop run of a scenario, its log and the path figure."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from .. import io as jio
from ..robot.kinematics import tcp
from ..sim import get_scenario, make_trajectory, simulate_jit
from ..sim.trajectory import Path, default_path
from . import _plot


def run_simulation(
    scenario: str = "SIM1", seed: int = 0, path: Path | None = None, out: str | None = None
):
    """Simulate ``scenario`` along ``path`` and (if ``out``) write ``log.npz``, ``log.csv``
    and ``path.png``.  Returns ``(log, summary dict, written files)``."""
    sc = get_scenario(scenario)
    traj = make_trajectory(sc.nominal, sc.Ts, default_path() if path is None else path)
    log = simulate_jit(sc, traj, jax.random.PRNGKey(seed))
    err = 1000 * np.linalg.norm(np.asarray(log.tcp - log.tcp_ref), axis=1)
    m = np.asarray(log.eval_mask)
    qm_tcp = jax.vmap(lambda q: tcp(sc.nominal, q))(log.y[:, 0:2])
    base = 1000 * np.linalg.norm(np.asarray(qm_tcp - log.tcp), axis=1)
    defl = np.asarray(log.x[:, 0:2] - log.x[:, 2:4])
    speed = np.linalg.norm(np.diff(np.asarray(log.tcp), axis=0), axis=1) / sc.Ts
    summary = {
        "scenario": sc.name,
        "samples": int(log.t.shape[0]),
        "duration_s": float(log.t[-1]),
        "Ts_s": sc.Ts,
        "eval_samples": int(m.sum()),
        "tracking_rmse_mm": float(np.sqrt(np.mean(err[m] ** 2))),
        "tracking_max_mm": float(err.max()),
        "motor_angle_tcp_rmse_mm": float(np.sqrt(np.mean(base[m] ** 2))),
        "max_tcp_speed_m_s": float(np.max(speed)),
        "max_deflection_mrad": float(1000 * np.abs(defl).max()),
        "max_torque_Nm": [float(v) for v in np.abs(np.asarray(log.u)).max(axis=0)],
    }
    files = []
    if out is not None:
        os.makedirs(out, exist_ok=True)
        files.append(jio.write_log(os.path.join(out, "log.npz"), log))
        files.append(jio.write_log(os.path.join(out, "log.csv"), log))
        fig, ax = _plot.new_figure()
        _plot.path_axes(
            ax, log.tcp_ref, log.eval_mask, traj.start, home=tcp(sc.nominal, jnp.zeros(2))
        )
        ax.plot(
            1000 * np.asarray(log.tcp[:, 0]),
            1000 * np.asarray(log.tcp[:, 1]),
            "--",
            color="tab:orange",
            lw=1,
            label="true TCP",
        )
        ax.set_title(f"{sc.name}: TCP path (clockwise), {summary['duration_s']:.2f} s")
        ax.legend(loc="best", fontsize=8)
        files.append(_plot.save(fig, os.path.join(out, "path.png")))
    return log, summary, files


def format_summary(summary: dict) -> str:
    s = summary
    return "\n".join(
        [
            f"{s['scenario']}: {s['samples']} samples, {s['duration_s']:.3f} s at Ts = "
            f"{1000 * s['Ts_s']:.2f} ms ({s['eval_samples']} in the evaluation part)",
            f"  TCP tracking error  rms {s['tracking_rmse_mm']:.3f} mm, max "
            f"{s['tracking_max_mm']:.3f} mm",
            f"  TCP from motor angles (rigid kinematics) rms error "
            f"{s['motor_angle_tcp_rmse_mm']:.3f} mm",
            f"  max TCP speed {s['max_tcp_speed_m_s']:.2f} m/s, max gearbox deflection "
            f"{s['max_deflection_mrad']:.2f} mrad",
        ]
    )
