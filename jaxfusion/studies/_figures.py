"""The studies' figures, drawn from their results (no computation here).

Each ``*_figure(s)`` function saves PNG files into ``out`` and returns their paths.
"""

from __future__ import annotations

import os

import numpy as np

from . import _plot


def simulation_figure(summary, log, traj, home, out: str) -> str:
    """``path.png``: the reference TCP path, its evaluation part, the start, the TCP at
    ``q_a = 0`` (``home``) and the true TCP of one simulated record."""
    fig, ax = _plot.new_figure()
    _plot.path_axes(ax, log.tcp_ref, log.eval_mask, traj.start, home=home)
    p = 1000 * np.asarray(log.tcp)
    ax.plot(p[:, 0], p[:, 1], "--", color="tab:orange", lw=1, label="true TCP")
    ax.set_title(f"{summary.scenario}: TCP path (clockwise), {summary.duration_s:.2f} s")
    ax.legend(loc="best", fontsize=8)
    return _plot.save(fig, os.path.join(out, "path.png"))


def estimate_figure(name: str, p, measured, path: str) -> str:
    """The estimated TCP path ``p`` ``(N, 2)`` [m] of observer ``name`` and (when not
    ``None``) the measured one."""
    fig, ax = _plot.new_figure()
    ax.plot(1000 * p[:, 0], 1000 * p[:, 1], lw=1.2, label=f"{name} estimate")
    if measured is not None:
        ax.plot(1000 * measured[:, 0], 1000 * measured[:, 1], "k--", lw=1, label="measured TCP")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _plot.save(fig, path)


def observer_figures(result, out: str) -> list[str]:
    """``paths_bias{0,1}.png`` (whole path and a zoom on the sharpest corner) and
    ``errors.png`` (TCP error over time) of an :class:`~.observers.ObserverStudyResult`."""
    tr = result.traces
    files = []
    mask, true, base_p = tr.eval_mask, tr.tcp, tr.baseline_tcp
    # The sharpest corner: largest normal acceleration |v x a| / |v| on the evaluation part.
    v, a = tr.tcp_d, tr.tcp_dd
    speed = np.linalg.norm(v, axis=1)
    normal = np.abs(v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / np.maximum(speed, 1e-3)
    kc = int(np.argmax(normal * mask))
    biases = sorted({b for (_, b) in tr.estimates})
    for bias in biases:
        fig, axes = _plot.subplots(1, 2, figsize=(12, 5))
        _plot.path_axes(axes[0], tr.tcp_ref, mask, tr.start, label="reference")
        for ax in axes:
            ax.plot(1000 * true[:, 0], 1000 * true[:, 1], color="k", lw=1.5, label="true TCP")
            ax.plot(1000 * base_p[:, 0], 1000 * base_p[:, 1], color="0.5", ls=":",
                    label="motor angles")  # fmt: skip
            for (name, b), p in tr.estimates.items():
                if b == bias:
                    ax.plot(1000 * p[:, 0], 1000 * p[:, 1], lw=1, label=name)
        c = 1000 * true[kc]
        axes[1].set_xlim(c[0] - 15, c[0] + 15)
        axes[1].set_ylim(c[1] - 15, c[1] + 15)
        axes[1].set_aspect("equal")
        axes[1].grid(True, alpha=0.3)
        axes[1].set_title("zoom at the sharpest corner")
        axes[1].set_xlabel("x [mm]")
        axes[0].set_title(f"{result.scenario}: estimated TCP paths (bias states: {bias})")
        axes[0].legend(fontsize=7, loc="best")
        files.append(_plot.save(fig, os.path.join(out, f"paths_bias{int(bias)}.png")))
    t = tr.t
    fig, axes = _plot.subplots(2, 1, figsize=(10, 7), sharex=True)
    for ax, bias in zip(axes, (False, True), strict=True):
        ax.semilogy(t, np.maximum(tr.baseline_errors, 1e-4), color="0.5", ls=":",
                    label="motor angles")  # fmt: skip
        for (name, b), e in tr.errors.items():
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


def covariance_figures(result, out: str) -> list[str]:
    """``cov_heatmap.png`` (the COV table, log colour scale) and ``cov_training.png``
    (training curves) of a :class:`~.covariance.CovarianceStudyResult`."""
    files = []
    names = list(result.covs)
    sims = list(result.table)
    M = np.array([[result.table[s][c] for c in names] for s in sims])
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
    for c, q in result.covs.items():
        ax.semilogy(q.history_mm, label=f"{c} ({q.trained_on})")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training TCP RMSE [mm]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    files.append(_plot.save(fig, os.path.join(out, "cov_training.png")))
    return files


def em_figures(result, out: str) -> list[str]:
    """``em_convergence.png`` (log-likelihood gap per start) and ``em_final_q.png`` (starting
    and final diagonals) of an :class:`~.em.EMStudyResult`."""
    files = []
    fig, axes = _plot.subplots(1, 3, figsize=(15, 4.2))
    for ax, (name, m) in zip(axes, result.methods.items(), strict=True):
        c = m.log_likelihoods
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
    q0 = result.Q0_diag
    comp = q0.shape[1]
    for j in range(comp):
        ax.scatter(np.full(q0.shape[0], j - 0.3), q0[:, j], s=8, c="0.6",
                   label="Q_0" if j == 0 else None)  # fmt: skip
    for k, (name, m) in enumerate(result.methods.items()):
        qd = m.Q_diag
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


def calibration_figures(result, out: str) -> list[str]:
    """``calibration_errors.png`` (orientation and position errors per mounting beside the
    seed's) and ``calibration_payoff.png`` (TCP RMSE with each mount) of a
    :class:`~.calibration.CalibrationStudyResult`."""
    files = []
    ms, mc = result.mountings, result.monte_carlo
    tests = np.array([m.test for m in ms])
    fig, (ax1, ax2) = _plot.subplots(1, 2, figsize=(11, 4))
    w = 0.27
    seed_ang = [m.seed_angle_deg for m in ms]
    ang_nom = [m.angle_nominal_deg for m in ms]
    std_norm = [float(np.linalg.norm(m.std_total_cm)) for m in ms]
    if mc is not None:
        mm = mc.mountings
        ang, ang_e = [m.angle_true_deg_mean for m in mm], [m.angle_true_deg_std for m in mm]
        pos, pos_e = [m.err_norm_cm_mean for m in mm], [m.err_norm_cm_std for m in mm]
        lab = f"mean ± std of {mc.reps} runs"
    else:
        ang, ang_e = [m.angle_true_deg for m in ms], None
        pos, pos_e = [m.err_norm_cm for m in ms], None
        lab = "one run"
    ax1.bar(tests - w, ang, w, yerr=ang_e, capsize=3, label=f"vs truth ({lab})")
    ax1.bar(tests, ang_nom, w, label="vs nominal (simulated)")
    ax1.bar(tests + w, seed_ang, w, label="seed, vs nominal")
    ax1.set_yscale("log")
    ax1.set_ylim(top=60 * max(max(seed_ang), max(ang_nom)))
    ax1.set_xlabel("mounting (test)")
    ax1.set_ylabel("orientation error [deg]")
    ax1.set_title("Orientation")
    ax1.legend(fontsize=8, loc="upper left", ncol=2)
    ax1.grid(True, which="both", axis="y", alpha=0.3)
    seed_d = [float(np.linalg.norm(m.seed_delta_cm)) for m in ms]
    d_nom = [float(np.linalg.norm(m.delta_cm)) for m in ms]
    ax2.bar(tests - w, pos, w, yerr=pos_e, capsize=3, label=f"|l̂ − l_true| ({lab})")
    ax2.plot(tests - w, std_norm, "k_", ms=14, mew=2, label="|std_total| (expected size)")
    ax2.bar(tests, d_nom, w, label="|l̂ − l^M| (simulated)")
    ax2.bar(tests + w, seed_d, w, label="seed |Δ| = |l̂ − l^M|")
    ax2.set_ylim(top=1.6 * max(max(seed_d), max(d_nom)))
    ax2.set_xlabel("mounting (test)")
    ax2.set_ylabel("position error [cm]")
    ax2.set_title("Position")
    ax2.legend(fontsize=8, loc="upper left", ncol=2)
    ax2.grid(True, axis="y", alpha=0.3)
    files.append(_plot.save(fig, os.path.join(out, "calibration_errors.png")))

    p = result.payoff
    labels = ["nominal"] + [f"cal. {c.test}" for c in p.calibrated] + ["true"]
    fig, ax = _plot.subplots(figsize=(7.5, 3.8))
    x = np.arange(len(labels))
    wb = 0.8 / len(p.runs)
    for k, r in enumerate(p.runs):
        v = [r.rmse_nominal_mm, *r.rmse_calibrated_mm, r.rmse_true_mm]
        ax.bar(x + (k - (len(p.runs) - 1) / 2) * wb, v, wb, label=r.scenario)
    ax.set_xticks(x, labels)
    ax.set_yscale("log")
    ax.set_ylabel("TCP RMSE [mm]")
    ax.set_title("EKF (model 1) with the nominal, calibrated and true accelerometer mount")
    ax.grid(True, which="both", axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    files.append(_plot.save(fig, os.path.join(out, "calibration_payoff.png")))
    return files


def identify_figures(result, out: str) -> list[str]:
    """``identify_loss.png`` (each fit's loss above its final value over the iterations) and
    ``identify_errors.png`` (TCP error over time on the evaluation record, nominal, identified
    and true model, one panel per case) of an :class:`~.identify.IdentifyResult`."""
    cases = result.cases
    fig, ax = _plot.new_figure()
    for c in cases:
        h = np.asarray(c.history, dtype=float)
        if h.size:
            ax.semilogy(np.arange(h.size), h - h.min() + 1e-3, marker=".", label=c.name)
    ax.set_xlabel("iteration (Adam steps, then accepted Newton steps)")
    ax.set_ylabel("loss − final loss [nats] (+1e-3)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    files = [_plot.save(fig, os.path.join(out, "identify_loss.png"))]
    fig, axes = _plot.subplots(len(cases), 1, figsize=(8, 2.2 * len(cases) + 0.6), squeeze=False)
    for ax, c in zip(axes[:, 0], cases, strict=True):
        for label, style in (("nominal", "-"), ("identified", "-"), ("true", "--")):
            ax.semilogy(c.t, np.maximum(c.errors[label], 1e-5), style, lw=0.9, label=label)
        ax.set_title(c.name, fontsize=9)
        ax.set_ylabel("TCP error [mm]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    files.append(_plot.save(fig, os.path.join(out, "identify_errors.png")))
    return files
