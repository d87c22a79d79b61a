"""The EM study (DESIGN.md §6): EM vs Alt. 1 (gradient) vs Alt. 2 for ``Q`` from many starts.

On a SIM1 record and the EKF/EKS on model 1, each method starts from ``B >= 32`` values
``Q_0 = diag(q_default^2 * 10^{u})``, ``u ~ U(-1, 1)`` per component (two decades), all starts
run in parallel and spread over the devices (:func:`~jaxfusion.monte_carlo`).  Reported per
method: the spread of the final ``Q``'s (standard deviation of ``log10`` of each diagonal
entry across starts), the log-likelihood curves, the final log-likelihood, and the TCP RMSE
of the EKF with the final ``Q`` on an independent record.  The seed's finding to compare
with: EM and Alt. 2 each converge to one solution from all starts, and EM gives the lowest
estimation error.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .._monte_carlo import monte_carlo
from ..filters import ekf
from ..models import model_data, nonlinear, tcp_from_states
from ..sim import still_record
from ..tuning import em_batch, estimate_R, from_matrix, make_loss, run_optimiser, with_Q
from ..tuning.optimise import Loss
from ._common import simulated_record, write_study
from ._figures import em_figures
from ._tables import em_table
from .sizes import em_settings

__all__ = ["METHODS", "MethodResult", "EMStudyResult", "starting_values", "em_study",
           "format_table"]  # fmt: skip

METHODS = ("EM", "Alt. 1 (gradient)", "Alt. 2 (smoothed states)")


class MethodResult(NamedTuple):
    """One method run from ``B`` starts.

    ``log_likelihoods`` ``(B, T)``: the training log-likelihood per iteration (per optimiser
    step for Alt. 1; NaN after a lane stopped); ``Q_diag`` ``(B, nx)``: the final diagonal
    of ``Q``; ``rmse_mm`` ``(B,)``: the TCP RMSE [mm] of the EKF with the final ``Q`` on the
    independent test record; ``iterations`` ``(B,)`` (``None`` for Alt. 1, a fixed number
    of steps).
    """

    log_likelihoods: np.ndarray
    Q_diag: np.ndarray
    rmse_mm: np.ndarray
    iterations: np.ndarray | None

    @property
    def final_log_likelihood(self) -> np.ndarray:
        """``(B,)``: the last finite log-likelihood of each start."""
        return np.array([c[np.isfinite(c)][-1] for c in self.log_likelihoods])

    @property
    def log10_Q_spread(self) -> float:
        """The largest (over the diagonal entries) std across starts of ``log10 Q_ii``."""
        return float(np.max(np.std(np.log10(self.Q_diag), axis=0)))


class EMStudyResult(NamedTuple):
    """:func:`em_study`'s result: the starts ``Q0_diag`` ``(B, nx)`` and their spread
    (largest std of ``log10`` of a diagonal entry), the training record's length and one
    :class:`MethodResult` per name of :data:`METHODS`."""

    size: str
    starts: int
    samples: int
    Q0_diag: np.ndarray
    start_log10_spread: float
    methods: dict[str, MethodResult]
    files: tuple[str, ...] = ()


def starting_values(Q_default, num: int, key) -> jnp.ndarray:
    """``num`` diagonal starts spread log-uniformly over two decades around ``Q_default``:
    ``(num, nx, nx)``."""
    d = jnp.diag(Q_default)
    u = jax.random.uniform(key, (num, d.shape[0]), minval=-1.0, maxval=1.0, dtype=d.dtype)
    return jax.vmap(jnp.diag)(d[None, :] * 10.0**u)


class _Alt1FromStart(eqx.Module):
    """Adam on the negative log-likelihood per sample from one start ``Q0``: the best ``Q``
    and the loss history."""

    loss: Loss
    optimizer: optax.GradientTransformation = eqx.field(static=True)
    steps: int = eqx.field(static=True)

    def __call__(self, Q0):
        best, _, hist, _, _ = run_optimiser(
            self.loss, from_matrix(Q0), self.optimizer, self.steps, self.steps, 0.0
        )
        return best.matrix(), hist


def _alt1_batch(model, Q0s, ys, us, steps: int, lr: float, devices=None):
    """Alt. 1 from each start, the starts spread over ``devices``."""
    run = _Alt1FromStart(make_loss(model, ys, us, objective="nll"), optax.adam(lr), int(steps))
    return monte_carlo(run, Q0s, devices=devices)


def _tcp_rmse_mm(model, robot, ys, us, tcp, mask, Q):
    """TCP RMSE [mm] of the EKF with ``Q`` over the samples where ``mask`` is true."""
    p = tcp_from_states(robot, ekf(with_Q(model, Q), ys, us).filtered_means)
    e2 = jnp.sum((p - tcp) ** 2, axis=1)
    w = mask.astype(e2.dtype)
    return 1000 * jnp.sqrt(jnp.sum(w * e2) / jnp.sum(w))


def em_study(
    size: str = "small",
    out: str | None = None,
    seed: int = 0,
    progress: bool = True,
    devices=None,
) -> EMStudyResult:
    """Run EM, Alt. 1 and Alt. 2 from many starts on SIM1.

    Args:
        size: ``"tiny"``, ``"small"`` or ``"full"`` (:func:`~.sizes.em_settings`).
        out: folder for ``em.md``, ``em.json``, ``em_convergence.png`` and
            ``em_final_q.png``; ``None`` writes nothing.
        seed: seed of the records and the starting values.
        progress: show a tqdm progress bar.
        devices: where the starts run (:func:`~jaxfusion.monte_carlo`; default all devices).

    Returns:
        :class:`EMStudyResult`.
    """
    cfg = em_settings(size)
    sc, traj, train = simulated_record("SIM1", cfg["path"], seed + 11)
    _, _, test = simulated_record("SIM1", cfg["path"], seed + 12)
    R = estimate_R(still_record(sc, jax.random.PRNGKey(seed + 13), duration=0.5).y)
    model = nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0])
    model = eqx.tree_at(lambda m: m.R, model, R)
    ys, us = model_data("nonlinear", sc.nominal, sc.Ts, train)
    yt, ut = model_data("nonlinear", sc.nominal, sc.Ts, test)
    Q0s = starting_values(model.Q, cfg["starts"], jax.random.PRNGKey(seed + 14))
    bar = tqdm(total=3, desc=f"EM study ({cfg['starts']} starts)", disable=not progress)
    kw = dict(max_iter=cfg["iters"], gamma=1e-2, diagonal=True, devices=devices)
    r_em = em_batch(model, Q0s, ys, us, method="em", **kw)
    bar.update()
    r_a2 = em_batch(model, Q0s, ys, us, method="alt2", **kw)
    bar.update()
    Q_a1, hist_a1 = _alt1_batch(model, Q0s, ys, us, cfg["steps"], 0.3, devices)
    bar.update()
    bar.close()

    rmse = jax.tree_util.Partial(
        _tcp_rmse_mm, model, sc.nominal, yt, ut, test.tcp, jnp.asarray(test.eval_mask)
    )

    runs = {
        "EM": (r_em.Q, r_em.log_likelihoods, np.asarray(r_em.num_iters)),
        # the optimiser's loss is the negative log-likelihood per sample
        "Alt. 1 (gradient)": (Q_a1, -np.asarray(hist_a1) * ys.shape[0], None),
        "Alt. 2 (smoothed states)": (r_a2.Q, r_a2.log_likelihoods, np.asarray(r_a2.num_iters)),
    }
    methods = {
        name: MethodResult(
            log_likelihoods=np.asarray(curves, dtype=float),
            Q_diag=np.asarray(jax.vmap(jnp.diag)(Qs)),
            rmse_mm=np.asarray(monte_carlo(rmse, Qs, devices=devices)),
            iterations=iters,
        )
        for name, (Qs, curves, iters) in runs.items()
    }
    Q0_diag = np.asarray(jax.vmap(jnp.diag)(Q0s))
    spread = float(np.max(np.std(np.log10(Q0_diag), axis=0)))
    result = EMStudyResult(size, int(cfg["starts"]), int(ys.shape[0]), Q0_diag, spread, methods)
    if out is not None:
        result = result._replace(files=_write(result, out))
    return result


format_table = em_table


def _summary(m: MethodResult) -> dict:
    ll = m.final_log_likelihood
    return {
        "rmse_mm_median": float(np.median(m.rmse_mm)),
        "rmse_mm_min": float(m.rmse_mm.min()),
        "rmse_mm_max": float(m.rmse_mm.max()),
        "log10_Q_spread": m.log10_Q_spread,
        "final_ll_median": float(np.median(ll)),
        "final_ll_range": float(ll.max() - ll.min()),
        "iterations_median": None if m.iterations is None else float(np.median(m.iterations)),
        "Q_diag_median": np.median(m.Q_diag, axis=0),
        "rmse_mm": m.rmse_mm,
    }


def _write(result: EMStudyResult, out: str) -> tuple[str, ...]:
    data = {k: getattr(result, k) for k in ("size", "starts", "samples", "start_log10_spread")}
    data["summary"] = {name: _summary(m) for name, m in result.methods.items()}
    return write_study(out, ("em.md", format_table(result) + "\n"), ("em.json", data),
                       lambda: em_figures(result, out))  # fmt: skip
