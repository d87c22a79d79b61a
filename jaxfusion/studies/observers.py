"""The observer study (DESIGN.md §5, §6): OBS1–OBS6 and the motor-angle baseline on a SIM.

For each observer and with/without bias states the study reports the TCP error
``e_k = |p_k - p̂_k|`` (mm) on the evaluation part — RMSE and max — and the measured time per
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
======  =========================  =====================================
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import jax
import numpy as np
from tqdm.auto import tqdm

from ..filters import ekf, ekf_online, eks
from ..models import BUILDERS, model_data, motor_angle_tcp, tcp_from_states
from ..sim import get_scenario, make_trajectory, simulate_jit
from ..sim.trajectory import default_path
from . import _plot
from .timing import time_online


@dataclass(frozen=True)
class ObserverSpec:
    """One of the seed's observers: an estimator applied to an estimation model."""

    name: str
    label: str
    model: str
    estimator: str  # "ekf" | "eks" | "pf" | "linear"


OBSERVERS = (
    ObserverSpec("OBS1", "EKF, model 1", "nonlinear", "ekf"),
    ObserverSpec("OBS2", "EKS, model 1", "nonlinear", "eks"),
    ObserverSpec("OBS3", "EKF, model 2", "linear_dynamics", "ekf"),
    ObserverSpec("OBS4", "PF (EKF proposal), model 2", "linear_dynamics", "pf"),
    ObserverSpec("OBS5", "EKF, model 3", "acceleration_input", "ekf"),
    ObserverSpec("OBS6", "linear observer, model 4", "linear_acceleration_input", "linear"),
)


def available_observers() -> tuple[ObserverSpec, ...]:
    """The observers whose estimator is installed in this version of the package."""
    out = []
    for s in OBSERVERS:
        if s.estimator == "pf" and not _has("particle_filter"):
            continue
        if s.estimator == "linear" and not _has("linear_observer"):
            continue
        out.append(s)
    return tuple(out)


def _has(name: str) -> bool:
    from .. import filters

    return hasattr(filters, name)


def build_model(spec: ObserverSpec, robot, Ts, bias: bool, qa0):
    return BUILDERS[spec.model](robot, Ts, bias=bias, qa0=qa0)


def run_observer(spec: ObserverSpec, robot, Ts, record, bias: bool, qa0, key=None, opts=None):
    """State estimates ``(N, nx)`` of observer ``spec`` on ``record`` (a log)."""
    opts = {} if opts is None else dict(opts)
    model = build_model(spec, robot, Ts, bias, qa0)
    ys, us = model_data(spec.model, robot, Ts, record)
    if spec.estimator == "ekf":
        return ekf(model, ys, us).filtered_means
    if spec.estimator == "eks":
        return eks(model, ys, us).smoothed_means
    if spec.estimator == "pf":
        from ..filters import EKFProposal, particle_filter

        key = jax.random.PRNGKey(0) if key is None else key
        n = int(opts.get("num_particles", 300))
        return particle_filter(model, ys, us, key, n, proposal=EKFProposal("mean")).means
    if spec.estimator == "linear":
        from ..filters import linear_observer, linear_observer_from_model

        obs = linear_observer_from_model(model, us.shape[1], Ts=Ts)
        return linear_observer(obs, ys, us)
    raise ValueError(f"unknown estimator {spec.estimator!r}")


def online_timing(spec: ObserverSpec, robot, Ts, record, bias, qa0, opts=None, repeats=200):
    """Median µs per online step of ``spec`` (``None`` for the offline smoother)."""
    opts = {} if opts is None else dict(opts)
    model = build_model(spec, robot, Ts, bias, qa0)
    ys, us = model_data(spec.model, robot, Ts, record)
    ys, us = np.asarray(ys), np.asarray(us)
    if spec.estimator == "ekf":
        # The AOT-compiled stepper a robot controller would use (model values frozen).
        online = ekf_online(model, nu=us.shape[1])
        state = None
        step = lambda s, y, u: (s, online.update(y, u))
    elif spec.estimator == "pf":
        from ..filters import EKFProposal, pf_online

        n = int(opts.get("num_particles", 300))
        online = pf_online(
            model, jax.random.PRNGKey(0), n, proposal=EKFProposal("mean"), nu=us.shape[1]
        )
        state = None
        step = lambda s, y, u: (s, online.update(y, u))
    elif spec.estimator == "linear":
        from ..filters import linear_observer_from_model, observer_online

        online = observer_online(linear_observer_from_model(model, us.shape[1], Ts=Ts))
        state = None
        step = lambda s, y, u: (s, online.update(y, u))
    else:
        return None
    med, _ = time_online(step, state, ys, us, repeats=repeats)
    return med


def _errors(p_hat, p_true, mask):
    e = 1000 * np.linalg.norm(np.asarray(p_hat) - np.asarray(p_true), axis=1)
    m = np.asarray(mask, dtype=bool)
    return e, float(np.sqrt(np.mean(e[m] ** 2))), float(e[m].max())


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
):
    """Run the observers on one simulated record of ``scenario``.

    Returns a dict with ``rows`` (one per observer and bias option: ``rmse_mm``,
    ``max_mm``, ``us_per_step``, ``realtime_factor``), the baseline, and the paths written.
    """
    sc = get_scenario(scenario)
    traj = make_trajectory(sc.nominal, sc.Ts, default_path() if path is None else path)
    log = simulate_jit(sc, traj, jax.random.PRNGKey(seed))
    qa0 = traj.qa[0]
    specs = available_observers() if observers is None else observers
    opts = {"num_particles": num_particles}
    base_p = motor_angle_tcp(sc.nominal, log.y[:, 0:2])
    base_e, base_rmse, base_max = _errors(base_p, log.tcp, log.eval_mask)
    rows, curves = [], {}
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
            rows.append(_row(spec, bias, None, None, None, sc.Ts, note="not observable"))
            continue
        p = tcp_from_states(sc.nominal, xs)
        e, rmse, emax = _errors(p, log.tcp, log.eval_mask)
        us = None
        if timing:
            us = online_timing(spec, sc.nominal, sc.Ts, log, bias, qa0, opts)
        rows.append(_row(spec, bias, rmse, emax, us, sc.Ts, finite=np.all(np.isfinite(xs))))
        curves[(spec.name, bias)] = (np.asarray(p), e)
    result = {
        "scenario": sc.name,
        "samples": int(log.t.shape[0]),
        "Ts": sc.Ts,
        "baseline": {"rmse_mm": base_rmse, "max_mm": base_max},
        "rows": rows,
        "files": [],
    }
    if out is not None:
        result["files"] = _write(result, out, log, traj, base_p, base_e, curves)
    return result


def _row(spec, bias, rmse, emax, us, Ts, finite=True, note=""):
    return {
        "observer": spec.name,
        "label": spec.label,
        "bias": bool(bias),
        "rmse_mm": rmse,
        "max_mm": emax,
        "us_per_step": us,
        "realtime_factor": None if us is None else 1e6 * Ts / us,
        "finite": bool(finite),
        "note": note,
    }


def format_table(result) -> str:
    """Markdown table of an :func:`observer_study` result."""
    lines = [
        f"TCP error on the evaluation part, {result['scenario']} "
        f"({result['samples']} samples, Ts = {1000 * result['Ts']:.2f} ms)",
        "",
        "| observer | estimator | bias states | RMSE [mm] | max [mm] | µs/step | × real time |",
        "|---|---|---|---|---|---|---|",
    ]
    b = result["baseline"]
    lines.append(
        f"| baseline | motor angles + rigid kinematics | – | {b['rmse_mm']:.3f} | "
        f"{b['max_mm']:.3f} | – | – |"
    )
    for r in result["rows"]:
        if r["rmse_mm"] is None:
            lines.append(
                f"| {r['observer']} | {r['label']} | {'yes' if r['bias'] else 'no'} | "
                f"{r['note']} | – | – | – |"
            )
            continue
        if r["us_per_step"] is not None:
            us = f"{r['us_per_step']:.1f}"
        else:
            us = "offline" if r["observer"] == "OBS2" else "–"
        rt = "–" if r["realtime_factor"] is None else f"{r['realtime_factor']:.1f}"
        lines.append(
            f"| {r['observer']} | {r['label']} | {'yes' if r['bias'] else 'no'} | "
            f"{r['rmse_mm']:.3f} | {r['max_mm']:.3f} | {us} | {rt} |"
        )
    return "\n".join(lines)


def _write(result, out, log, traj, base_p, base_e, curves):
    os.makedirs(out, exist_ok=True)
    files = []
    md = os.path.join(out, "observers.md")
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(format_table(result) + "\n")
    files.append(md)
    js = os.path.join(out, "observers.json")
    with open(js, "w", encoding="utf-8") as fh:
        json.dump({k: v for k, v in result.items() if k != "files"}, fh, indent=2)
    files.append(js)
    t = np.asarray(log.t)
    mask = np.asarray(log.eval_mask)
    true = np.asarray(log.tcp)
    # Paths: whole path and a zoom on the corner with the largest true acceleration.
    for bias in sorted({b for (_, b) in curves}):
        fig, axes = _plot.subplots(1, 2, figsize=(12, 5))
        _plot.path_axes(axes[0], log.tcp_ref, mask, traj.start, label="reference")
        # The sharpest corner: largest normal acceleration |v x a| / |v| on the evaluation part.
        v, a = np.asarray(traj.tcp_d), np.asarray(traj.tcp_dd)
        speed = np.linalg.norm(v, axis=1)
        normal = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(speed, 1e-3)
        kc = int(np.argmax(normal * mask))
        for ax in axes:
            ax.plot(1000 * true[:, 0], 1000 * true[:, 1], color="k", lw=1.5, label="true TCP")
            ax.plot(
                1000 * base_p[:, 0], 1000 * base_p[:, 1], color="0.5", ls=":", label="motor angles"
            )
            for (name, b), (p, _) in curves.items():
                if b == bias:
                    ax.plot(1000 * p[:, 0], 1000 * p[:, 1], lw=1, label=name)
        c = 1000 * true[kc]
        axes[1].set_xlim(c[0] - 15, c[0] + 15)
        axes[1].set_ylim(c[1] - 15, c[1] + 15)
        axes[1].set_aspect("equal")
        axes[1].grid(True, alpha=0.3)
        axes[1].set_title("zoom at the sharpest corner")
        axes[1].set_xlabel("x [mm]")
        axes[0].set_title(f"{result['scenario']}: estimated TCP paths (bias states: {bias})")
        axes[0].legend(fontsize=7, loc="best")
        files.append(_plot.save(fig, os.path.join(out, f"paths_bias{int(bias)}.png")))
    fig, axes = _plot.subplots(2, 1, figsize=(10, 7), sharex=True)
    for i, bias in enumerate((False, True)):
        ax = axes[i]
        ax.semilogy(t, np.maximum(base_e, 1e-4), color="0.5", ls=":", label="motor angles")
        for (name, b), (_, e) in curves.items():
            if b == bias:
                ax.semilogy(t, np.maximum(e, 1e-4), lw=0.8, label=name)
        ax.axvspan(t[mask][0], t[mask][-1], color="tab:green", alpha=0.06)
        ax.set_ylabel("TCP error [mm]")
        ax.set_title(f"bias states: {'yes' if bias else 'no'} (shaded: evaluation part)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, ncol=4)
    axes[-1].set_xlabel("t [s]")
    files.append(_plot.save(fig, os.path.join(out, "errors.png")))
    return files
