"""The EM study (DESIGN.md §6): EM vs Alt. 1 (gradient) vs Alt. 2 for ``Q`` from many starts.

On a SIM1 record and the EKF/EKS on model 1, each method starts from ``B >= 32`` values
``Q_0 = diag(q_default^2 * 10^{u})``, ``u ~ U(-1, 1)`` per component (two decades), all starts
run in parallel with ``jax.vmap``.  Reported per method: the spread of the final ``Q``'s
(standard deviation of ``log10`` of each diagonal entry across starts), the log-likelihood
curves, the final log-likelihood, and the TCP RMSE of the EKF with the final ``Q`` on an
independent record.  The seed's finding to compare with: EM and Alt. 2 each converge to one
solution from all starts, and EM gives the lowest estimation error.
"""

from __future__ import annotations

import json
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from ..filters import ekf
from ..models import model_data, nonlinear, tcp_from_states
from ..sim import get_scenario, make_trajectory, simulate_jit, still_record
from ..tuning import em_batch, estimate_R, make_loss, run_optimiser, with_Q
from . import _plot
from .sizes import em_settings


def starting_values(Q_default, num: int, key) -> jnp.ndarray:
    """``num`` diagonal starts spread log-uniformly over two decades around ``Q_default``."""
    d = jnp.diag(Q_default)
    u = jax.random.uniform(key, (num, d.shape[0]), minval=-1.0, maxval=1.0, dtype=d.dtype)
    return jax.vmap(jnp.diag)(d[None, :] * 10.0**u)


def _alt1_batch(model, Q0s, ys, us, steps: int, lr: float):
    loss = make_loss(model, ys, us, objective="nll")

    def one(Q0):
        p = from_matrix_traced(Q0)
        best, best_l, hist, _, _ = run_optimiser(loss, p, optax.adam(lr), steps, steps, 0.0)
        return best.matrix(), hist

    return eqx.filter_jit(jax.vmap(one))(Q0s)


def from_matrix_traced(Q0):
    """Diagonal parameterisation of a (traced) diagonal ``Q0`` (no value checks)."""
    from ..tuning.parameterisation import CovarianceParam

    th = jnp.log(jnp.diag(Q0))
    return CovarianceParam(theta=th, trainable=jnp.ones(th.shape, bool), n=th.shape[0], kind="diag")


def em_study(size: str = "small", out: str | None = None, seed: int = 0, progress: bool = True):
    """Run EM, Alt. 1 and Alt. 2 from many starts on SIM1; returns curves, Q's and errors."""
    cfg = em_settings(size)
    sc = get_scenario("SIM1")
    traj = make_trajectory(sc.nominal, sc.Ts, cfg["path"])
    train = simulate_jit(sc, traj, jax.random.PRNGKey(seed + 11))
    test = simulate_jit(sc, traj, jax.random.PRNGKey(seed + 12))
    R = estimate_R(still_record(sc, jax.random.PRNGKey(seed + 13), duration=0.5).y)
    model = nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0])
    model = eqx.tree_at(lambda m: m.R, model, R)
    ys, us = model_data("nonlinear", sc.nominal, sc.Ts, train)
    yt, ut = model_data("nonlinear", sc.nominal, sc.Ts, test)
    Q0s = starting_values(model.Q, cfg["starts"], jax.random.PRNGKey(seed + 14))
    bar = tqdm(total=3, desc=f"EM study ({cfg['starts']} starts)", disable=not progress)
    kw = dict(max_iter=cfg["iters"], gamma=1e-2, diagonal=True)
    r_em = em_batch(model, Q0s, ys, us, method="em", **kw)
    bar.update()
    r_a2 = em_batch(model, Q0s, ys, us, method="alt2", **kw)
    bar.update()
    Q_a1, hist_a1 = _alt1_batch(model, Q0s, ys, us, cfg["steps"], 0.3)
    bar.update()
    bar.close()

    @eqx.filter_jit
    def rmse_all(Qs):
        def one(Q):
            p = tcp_from_states(sc.nominal, ekf(with_Q(model, Q), yt, ut).filtered_means)
            e2 = jnp.sum((p - test.tcp) ** 2, axis=1)
            w = test.eval_mask.astype(e2.dtype)
            return 1000 * jnp.sqrt(jnp.sum(w * e2) / jnp.sum(w))

        return jax.vmap(one)(Qs)

    methods = {
        "EM": (r_em.Q, np.asarray(r_em.log_likelihoods), np.asarray(r_em.num_iters)),
        "Alt. 1 (gradient)": (Q_a1, -np.asarray(hist_a1) * ys.shape[0], None),
        "Alt. 2 (smoothed states)": (r_a2.Q, np.asarray(r_a2.log_likelihoods),
                                     np.asarray(r_a2.num_iters)),
    }  # fmt: skip
    summary = {}
    for name, (Qs, curves, iters) in methods.items():
        diag = np.asarray(jax.vmap(jnp.diag)(Qs))
        rm = np.asarray(rmse_all(Qs))
        final_ll = np.array([c[np.isfinite(c)][-1] for c in curves])
        summary[name] = {
            "rmse_mm_median": float(np.median(rm)),
            "rmse_mm_min": float(rm.min()),
            "rmse_mm_max": float(rm.max()),
            "log10_Q_spread": float(np.max(np.std(np.log10(diag), axis=0))),
            "final_ll_median": float(np.median(final_ll)),
            "final_ll_range": float(final_ll.max() - final_ll.min()),
            "iterations_median": None if iters is None else float(np.median(iters)),
            "Q_diag_median": np.median(diag, axis=0).tolist(),
            "rmse_mm": rm.tolist(),
        }
    start_spread = float(np.max(np.std(np.log10(np.asarray(jax.vmap(jnp.diag)(Q0s))), axis=0)))
    result = {
        "size": size,
        "starts": cfg["starts"],
        "samples": int(ys.shape[0]),
        "start_log10_spread": start_spread,
        "summary": summary,
        "curves": {k: v[1] for k, v in methods.items()},
        "Q0_diag": np.asarray(jax.vmap(jnp.diag)(Q0s)),
        "Q_diag": {k: np.asarray(jax.vmap(jnp.diag)(v[0])) for k, v in methods.items()},
    }
    if out is not None:
        result["files"] = _write(result, out)
    return result


def format_table(result) -> str:
    lines = [
        f"Q from {result['starts']} starts spread over two decades (std of log10 Q_0 diagonal "
        f"{result['start_log10_spread']:.2f}); SIM1, {result['samples']} samples, EKF on model 1",
        "",
        "| method | TCP RMSE median [mm] | min – max [mm] | spread of final log10 Q | "
        "final log-lik (median) | spread of final log-lik | iterations |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in result["summary"].items():
        it = "–" if s["iterations_median"] is None else f"{s['iterations_median']:.0f}"
        lines.append(
            f"| {name} | {s['rmse_mm_median']:.4f} | {s['rmse_mm_min']:.4f} – "
            f"{s['rmse_mm_max']:.4f} | {s['log10_Q_spread']:.3f} | {s['final_ll_median']:.1f} "
            f"| {s['final_ll_range']:.2f} | {it} |"
        )
    return "\n".join(lines)


def _write(result, out):
    os.makedirs(out, exist_ok=True)
    files = []
    md = os.path.join(out, "em.md")
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(format_table(result) + "\n")
    files.append(md)
    js = os.path.join(out, "em.json")
    ser = {k: result[k] for k in ("size", "starts", "samples", "start_log10_spread", "summary")}
    with open(js, "w", encoding="utf-8") as fh:
        json.dump(ser, fh, indent=2)
    files.append(js)
    fig, axes = _plot.subplots(1, 3, figsize=(15, 4.2))
    for ax, (name, curves) in zip(axes, result["curves"].items(), strict=True):
        c = np.asarray(curves, dtype=float)
        best = np.nanmax(c)
        for row in c:
            ax.semilogy(np.maximum(best - row + 1.0, 1.0), lw=0.7, alpha=0.7)
        ax.set_title(name)
        ax.set_xlabel("iteration" if "gradient" not in name else "optimiser step")
        ax.set_ylabel("best log-lik − log-lik + 1")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle("Convergence from every start")
    files.append(_plot.save(fig, os.path.join(out, "em_convergence.png")))
    fig, ax = _plot.new_figure(7, 4.5)
    q0 = result["Q0_diag"]
    comp = q0.shape[1]
    for j in range(comp):
        ax.scatter(np.full(q0.shape[0], j - 0.3), q0[:, j], s=8, c="0.6",
                   label="Q_0" if j == 0 else None)  # fmt: skip
    for k, (name, qd) in enumerate(result["Q_diag"].items()):
        for j in range(comp):
            ax.scatter(np.full(qd.shape[0], j - 0.1 + 0.2 * k), qd[:, j], s=8,
                       color=f"C{k}", label=name if j == 0 else None)  # fmt: skip
    ax.set_yscale("log")
    ax.set_xticks(range(comp), [f"Q[{j},{j}]" for j in range(comp)])
    ax.set_ylabel("variance")
    ax.set_title("Starting values and final Q (diagonal)")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    files.append(_plot.save(fig, os.path.join(out, "em_final_q.png")))
    return files
