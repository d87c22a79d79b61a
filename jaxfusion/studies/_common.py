"""Pieces the studies share: the seed's observers, the TCP error of an estimate, simulated
records, and writing results to disk.  No study imports another; they all import this."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import jax
import numpy as np

from .._files import atomic_write
from ..filters import (
    ekf,
    eks,
    ieks,
    linear_observer,
    linear_observer_from_model,
    particle_filter,
    ukf,
)
from ..models import BUILDERS, model_data, tcp_from_states
from ..sim import get_scenario, make_trajectory, simulate_jit


@dataclass(frozen=True)
class ObserverSpec:
    """One of the seed's observers: an estimator applied to an estimation model."""

    name: str
    label: str
    model: str
    estimator: str  # "ekf" | "eks" | "pf" | "linear" | "ukf" | "ieks"


OBSERVERS = (
    ObserverSpec("OBS1", "EKF, model 1", "nonlinear", "ekf"),
    ObserverSpec("OBS2", "EKS, model 1", "nonlinear", "eks"),
    ObserverSpec("OBS3", "EKF, model 2", "linear_dynamics", "ekf"),
    ObserverSpec("OBS4", "PF (EKF proposal), model 2", "linear_dynamics", "pf"),
    ObserverSpec("OBS5", "EKF, model 3", "acceleration_input", "ekf"),
    ObserverSpec("OBS6", "linear observer, model 4", "linear_acceleration_input", "linear"),
    # Beyond the seed: a sigma-point filter and the iterated smoother on model 1.
    ObserverSpec("UKF", "UKF (kappa = 0), model 1", "nonlinear", "ukf"),
    ObserverSpec("IEKS", "IEKS (5 passes), model 1", "nonlinear", "ieks"),
)

# kappa = 0: the default 3 - nx makes the unscented weights indefinite for model 1 (nx >= 8).
UKF_KAPPA = 0.0
IEKS_PASSES = 5


def observer_spec(name: str) -> ObserverSpec:
    """The :class:`ObserverSpec` called ``name`` (``OBS1`` .. ``OBS6``, ``UKF``, ``IEKS``, any
    case).

    Raises:
        ValueError: unknown ``name``.
    """
    specs = {s.name: s for s in OBSERVERS}
    if name.upper() not in specs:
        raise ValueError(f"observer must be one of {sorted(specs)}, got {name!r}")
    return specs[name.upper()]


def build_model(spec: ObserverSpec, robot, Ts, bias: bool, qa0):
    """The estimation model of ``spec`` for ``robot`` at sample time ``Ts``."""
    return BUILDERS[spec.model](robot, Ts, bias=bias, qa0=qa0)


def observer_result(spec: ObserverSpec, robot, Ts, record, bias: bool, qa0, key=None, opts=None):
    """The estimator's whole result on ``record`` (a log): a :class:`~jaxfusion.FilterResult`
    (EKF, UKF), :class:`~jaxfusion.SmootherResult` (EKS, IEKS), particle-filter result, or the
    linear observer's ``(N, nx)`` estimates."""
    opts = {} if opts is None else dict(opts)
    model = build_model(spec, robot, Ts, bias, qa0)
    ys, us = model_data(spec.model, robot, Ts, record)
    if spec.estimator == "ekf":
        return ekf(model, ys, us)
    if spec.estimator == "eks":
        return eks(model, ys, us)
    if spec.estimator == "ukf":
        return ukf(model, ys, us, kappa=UKF_KAPPA)
    if spec.estimator == "ieks":
        return ieks(model, ys, us, num_iter=IEKS_PASSES)
    if spec.estimator == "pf":
        key = jax.random.PRNGKey(0) if key is None else key
        n = int(opts.get("num_particles", 300))
        return particle_filter(model, ys, us, key, n, proposal="ekf", linearise_at="mean")
    if spec.estimator == "linear":
        obs = linear_observer_from_model(model, us.shape[1], Ts=Ts)
        return linear_observer(obs, ys, us)
    raise ValueError(f"unknown estimator {spec.estimator!r}")


_MEANS = {
    "ekf": "filtered_means",
    "ukf": "filtered_means",
    "eks": "smoothed_means",
    "ieks": "smoothed_means",
    "pf": "means",
}


def state_estimates(spec: ObserverSpec, result):
    """The state estimates ``(N, nx)`` in an :func:`observer_result`."""
    return result if spec.estimator == "linear" else getattr(result, _MEANS[spec.estimator])


def run_observer(spec: ObserverSpec, robot, Ts, record, bias: bool, qa0, key=None, opts=None):
    """State estimates ``(N, nx)`` of observer ``spec`` on ``record`` (a log)."""
    result = observer_result(spec, robot, Ts, record, bias, qa0, key, opts)
    return state_estimates(spec, result)


def tcp_errors(p_hat, p_true, mask) -> tuple[np.ndarray, float, float]:
    """``(e, rmse, max)``: the TCP error ``e_k = 1000 |p̂_k - p_k|`` [mm] ``(N,)`` and its RMS
    and maximum over the samples where ``mask`` ``(N,)`` is true."""
    e = 1000 * np.linalg.norm(np.asarray(p_hat) - np.asarray(p_true), axis=1)
    m = np.asarray(mask, dtype=bool)
    return e, float(np.sqrt(np.mean(e[m] ** 2))), float(e[m].max())


def tcp_rmse(model, robot, record) -> float:
    """TCP RMSE [mm] of the EKF with ``model`` on ``record``'s evaluation part."""
    ys, us = model_data("nonlinear", robot, record.Ts, record)
    p = tcp_from_states(robot, ekf(model, ys, us).filtered_means)
    return tcp_errors(p, record.tcp, record.eval_mask)[1]


def simulated_record(name: str, path, seed: int):
    """``(scenario, trajectory, log)``: one closed-loop run of scenario ``name`` along
    ``path`` with the noise of ``PRNGKey(seed)``."""
    sc = get_scenario(name)
    traj = make_trajectory(sc.nominal, sc.Ts, path)
    return sc, traj, simulate_jit(sc, traj, jax.random.PRNGKey(seed))


def jsonable(x):
    """``x`` with NamedTuples turned into dicts, arrays into lists and tuple keys into
    strings, ready for :func:`json.dump`."""
    if hasattr(x, "_asdict"):
        return {k: jsonable(v) for k, v in x._asdict().items()}
    if isinstance(x, dict):
        return {(k if isinstance(k, str) else str(k)): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return np.asarray(x).tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def write_text(path: str, text: str) -> str:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    with atomic_write(path, "w") as fh:
        fh.write(text)
    return path


def write_json(path: str, data) -> str:
    return write_text(path, json.dumps(jsonable(data), indent=2))


def write_study(out: str, table: tuple[str, str], data: tuple[str, object], figures):
    """Write a study's figures (``figures()`` returns their paths), then its JSON data, then
    its markdown table last, so that a table on disk means a complete set of files.

    Args:
        out: the folder; table: ``(file name, markdown)``; data: ``(file name, jsonable)``.

    Returns:
        the paths ``(table, data, *figures)``.
    """
    figs = list(figures())
    js = write_json(os.path.join(out, data[0]), data[1])
    md = write_text(os.path.join(out, table[0]), table[1])
    return (md, js, *figs)
