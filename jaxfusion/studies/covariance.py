"""The covariance study (DESIGN.md §6): R from still data, Q optimised on each SIM, the COV
table of cross-evaluated TCP RMSE.

COV1–COV5 are the process-noise covariances of the EKF on model 1 (OBS1) optimised for the
TCP error (the seed's criterion, gradients through the filter):

=====  ==========  ============
Q      trained on  bias states
=====  ==========  ============
COV1   SIM1        no
COV2   SIM2        no
COV3   SIM3        no
COV4   SIM2        yes
COV5   SIM3        yes
=====  ==========  ============

Each is evaluated on an independent record of every SIM (same path, other noise), COV1–3 with
the model without bias states and COV4–5 with them.  R comes from a still-robot record of the
same scenario (mean removed), as the seed estimated it from measurement data.
"""

from __future__ import annotations

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..filters import ekf
from ..models import TCPOutput, model_data, nonlinear, tcp_from_states
from ..sim import get_scenario, make_trajectory, simulate_jit, still_record
from ..tuning import estimate_R, optimise_Q
from . import _plot
from .sizes import covariance_settings

SEED_TABLE = {
    "SIM1": [0.0221, 0.0143, 0.0143, None, None],
    "SIM2": [1.0967, 1.0816, 1.0913, 1.1636, 1.2755],
    "SIM3": [0.3053, 0.2904, 0.2767, 0.1681, 0.1267],
}
COVS = (("COV1", "SIM1", False), ("COV2", "SIM2", False), ("COV3", "SIM3", False),
        ("COV4", "SIM2", True), ("COV5", "SIM3", True))  # fmt: skip


def _record(name, path, seed):
    sc = get_scenario(name)
    traj = make_trajectory(sc.nominal, sc.Ts, path)
    return sc, traj, simulate_jit(sc, traj, jax.random.PRNGKey(seed))


def _model(sc, traj, bias, R):
    m = nonlinear(sc.nominal, sc.Ts, bias=bias, qa0=traj.qa[0])
    return eqx.tree_at(lambda mm: mm.R, m, jnp.asarray(R, dtype=m.R.dtype))


def tcp_rmse(model, robot, record) -> float:
    """TCP RMSE [mm] of the EKF on ``record``'s evaluation part."""
    ys, us = model_data("nonlinear", robot, record.Ts, record)
    p = tcp_from_states(robot, ekf(model, ys, us).filtered_means)
    e = 1000 * np.linalg.norm(np.asarray(p - record.tcp), axis=1)
    m = np.asarray(record.eval_mask)
    return float(np.sqrt(np.mean(e[m] ** 2)))


def covariance_study(size: str = "small", out: str | None = None, seed: int = 0, progress=True):
    """Train COV1–COV5, evaluate each on every SIM; returns the table and the Q's."""
    cfg = covariance_settings(size)
    recs_train, recs_eval, Rs = {}, {}, {}
    for name in ("SIM1", "SIM2", "SIM3"):
        sc, traj, log = _record(name, cfg["path"], seed + 1)
        recs_train[name] = (sc, traj, log)
        recs_eval[name] = _record(name, cfg["path"], seed + 2)
        still = still_record(sc, jax.random.PRNGKey(seed + 3), duration=cfg["still_s"])
        Rs[name] = estimate_R(still.y)
    covs = {}
    it = tqdm(COVS, desc="covariance: training Q", disable=not progress)
    for cov, name, bias in it:
        sc, traj, log = recs_train[name]
        model = _model(sc, traj, bias, Rs[name])
        ys, us = model_data("nonlinear", sc.nominal, sc.Ts, log)
        res = optimise_Q(
            model, ys, us,
            objective="output",
            output=TCPOutput(sc.nominal),
            target=log.tcp,
            mask=log.eval_mask,
            steps=cfg["steps"],
            learning_rate=cfg["learning_rate"],
            patience=cfg["steps"],
        )  # fmt: skip
        covs[cov] = {
            "trained_on": name,
            "bias": bias,
            "Q": np.asarray(res.Q),
            "history_mm": (1000 * np.sqrt(np.maximum(np.asarray(res.history), 0))).tolist(),
        }
    table = {}
    jobs = [(s, c) for s in ("SIM1", "SIM2", "SIM3") for c, _, _ in COVS]
    for name, cov in tqdm(jobs, desc="covariance: evaluating", disable=not progress):
        sc, traj, log = recs_eval[name]
        model = _model(sc, traj, covs[cov]["bias"], Rs[name])
        model = eqx.tree_at(lambda m: m.Q, model, jnp.asarray(covs[cov]["Q"]))
        table.setdefault(name, {})[cov] = tcp_rmse(model, sc.nominal, log)
    result = {
        "size": size,
        "table": table,
        "covs": covs,
        "R": {k: np.asarray(v) for k, v in Rs.items()},
    }
    if out is not None:
        result["files"] = _write(result, out)
    return result


def format_table(result) -> str:
    """The COV table (ours) with the seed's beside it, markdown."""
    names = [c for c, _, _ in COVS]
    head = "| data | " + " | ".join(names) + " |"
    sep = "|---" * (len(names) + 1) + "|"
    lines = ["TCP RMSE [mm] of the EKF (model 1) with the Q of each column (this toolkit)", "",
             head, sep]  # fmt: skip
    for s, row in result["table"].items():
        best = min(row.values())
        cells = [f"**{row[c]:.4f}**" if row[c] == best else f"{row[c]:.4f}" for c in names]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    seed_title = "The seed's table (its own robot, paths and noise: compare the pattern)"
    lines += ["", seed_title, "", head, sep]
    for s, vals in SEED_TABLE.items():
        lines.append(
            f"| {s} | " + " | ".join("—" if v is None else f"{v:.4f}" for v in vals) + " |"
        )
    return "\n".join(lines)


def _write(result, out):
    os.makedirs(out, exist_ok=True)
    files = []
    md = os.path.join(out, "cov_table.md")
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(format_table(result) + "\n")
    files.append(md)
    js = os.path.join(out, "cov_table.json")
    ser = {
        "size": result["size"],
        "table": result["table"],
        "seed_table": SEED_TABLE,
        "covs": {k: {**v, "Q": np.asarray(v["Q"]).tolist()} for k, v in result["covs"].items()},
        "R": {k: np.asarray(v).tolist() for k, v in result["R"].items()},
    }
    with open(js, "w", encoding="utf-8") as fh:
        json.dump(ser, fh, indent=2)
    files.append(js)
    names = [c for c, _, _ in COVS]
    sims = list(result["table"])
    M = np.array([[result["table"][s][c] for c in names] for s in sims])
    fig, ax = _plot.subplots(figsize=(7, 3.6))
    im = ax.imshow(np.log10(M), cmap="viridis_r", aspect="auto")
    for i in range(len(sims)):
        for j in range(len(names)):
            dark = np.log10(M[i, j]) > np.log10(M).mean()
            ax.text(j, i, f"{M[i, j]:.3f}", ha="center", va="center", fontsize=9,
                    color="w" if dark else "k")  # fmt: skip
    ax.set_xticks(range(len(names)), names)
    ax.set_yticks(range(len(sims)), sims)
    ax.set_xlabel("Q used (trained on)")
    ax.set_ylabel("evaluated on")
    fig.colorbar(im, ax=ax, label="log10 TCP RMSE [mm]")
    ax.set_title("Cross-evaluation of the optimised Q")
    files.append(_plot.save(fig, os.path.join(out, "cov_heatmap.png")))
    fig, ax = _plot.new_figure()
    for c in names:
        ax.semilogy(
            result["covs"][c]["history_mm"], label=f"{c} ({result['covs'][c]['trained_on']})"
        )
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training TCP RMSE [mm]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    files.append(_plot.save(fig, os.path.join(out, "cov_training.png")))
    return files
