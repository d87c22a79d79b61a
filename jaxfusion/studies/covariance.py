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

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..models import TCPOutput, model_data, nonlinear
from ..sim import still_record
from ..tuning import estimate_R, optimise_Q
from ._common import simulated_record, tcp_rmse, write_study
from ._figures import covariance_figures
from ._tables import SEED_COV_TABLE, covariance_table
from .sizes import covariance_settings

__all__ = ["SEED_TABLE", "COVS", "TrainedQ", "CovarianceStudyResult", "covariance_study",
           "format_table"]  # fmt: skip

SEED_TABLE = SEED_COV_TABLE
COVS = (("COV1", "SIM1", False), ("COV2", "SIM2", False), ("COV3", "SIM3", False),
        ("COV4", "SIM2", True), ("COV5", "SIM3", True))  # fmt: skip


class TrainedQ(NamedTuple):
    """One optimised process-noise covariance: ``Q`` ``(nx, nx)`` (4 or, with bias states,
    8), the scenario it was trained on, and the training TCP RMSE per optimiser step [mm]."""

    trained_on: str
    bias: bool
    Q: np.ndarray
    history_mm: np.ndarray


class CovarianceStudyResult(NamedTuple):
    """:func:`covariance_study`'s result.

    ``table[sim][cov]``: TCP RMSE [mm] of the EKF with ``cov`` 's Q on an independent record
    of ``sim``; ``covs[cov]``: :class:`TrainedQ`; ``R[sim]``: the ``(4, 4)`` measurement
    covariance estimated from ``sim`` 's still record; ``still_samples``: its length.
    """

    size: str
    table: dict[str, dict[str, float]]
    covs: dict[str, TrainedQ]
    R: dict[str, np.ndarray]
    still_samples: int
    files: tuple[str, ...] = ()


def _model(sc, traj, bias, R):
    m = nonlinear(sc.nominal, sc.Ts, bias=bias, qa0=traj.qa[0])
    return eqx.tree_at(lambda mm: mm.R, m, jnp.asarray(R, dtype=m.R.dtype))


def covariance_study(
    size: str = "small", out: str | None = None, seed: int = 0, progress: bool = True
) -> CovarianceStudyResult:
    """Train COV1–COV5, evaluate each on every SIM.

    Args:
        size: ``"tiny"``, ``"small"`` or ``"full"`` (:func:`~.sizes.covariance_settings`).
        out: folder for ``cov_table.md``, ``cov_table.json``, ``cov_heatmap.png`` and
            ``cov_training.png``; ``None`` writes nothing.
        seed: seed of the records (training ``seed + 1``, evaluation ``seed + 2``, still
            ``seed + 3``).
        progress: show tqdm progress bars.

    Returns:
        :class:`CovarianceStudyResult`.
    """
    cfg = covariance_settings(size)
    recs_train, recs_eval, Rs = {}, {}, {}
    still_n = 0
    for name in ("SIM1", "SIM2", "SIM3"):
        recs_train[name] = sc, _, _ = simulated_record(name, cfg["path"], seed + 1)
        recs_eval[name] = simulated_record(name, cfg["path"], seed + 2)
        still = still_record(sc, jax.random.PRNGKey(seed + 3), duration=cfg["still_s"])
        Rs[name] = np.asarray(estimate_R(still.y))
        still_n = int(still.y.shape[0])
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
        history = 1000 * np.sqrt(np.maximum(np.asarray(res.history), 0))
        covs[cov] = TrainedQ(name, bias, np.asarray(res.Q), history)
    table = {}
    jobs = [(s, c) for s in ("SIM1", "SIM2", "SIM3") for c, _, _ in COVS]
    for name, cov in tqdm(jobs, desc="covariance: evaluating", disable=not progress):
        sc, traj, log = recs_eval[name]
        model = _model(sc, traj, covs[cov].bias, Rs[name])
        model = eqx.tree_at(lambda m: m.Q, model, jnp.asarray(covs[cov].Q))
        table.setdefault(name, {})[cov] = tcp_rmse(model, sc.nominal, log)
    result = CovarianceStudyResult(size, table, covs, Rs, still_n)
    if out is not None:
        result = result._replace(files=_write(result, out))
    return result


format_table = covariance_table


def _write(result: CovarianceStudyResult, out: str) -> tuple[str, ...]:
    data = {k: v for k, v in result._asdict().items() if k != "files"}
    data["seed_table"] = SEED_TABLE
    return write_study(out, ("cov_table.md", format_table(result) + "\n"), ("cov_table.json", data),
                       lambda: covariance_figures(result, out))  # fmt: skip
