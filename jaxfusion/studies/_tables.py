"""Markdown tables and text summaries of the studies' results (no computation here)."""

from __future__ import annotations

import numpy as np

SEED_COV_TABLE = {
    "SIM1": [0.0221, 0.0143, 0.0143, None, None],
    "SIM2": [1.0967, 1.0816, 1.0913, 1.1636, 1.2755],
    "SIM3": [0.3053, 0.2904, 0.2767, 0.1681, 0.1267],
}
"""The seed's COV table [mm] (DESIGN.md §6): rows SIM1–3, columns COV1–5."""


def simulation_summary(s) -> str:
    """Four lines on a :class:`~.simulation.SimulationSummary`."""
    return "\n".join(
        [
            f"{s.scenario}: {s.samples} samples, {s.duration_s:.3f} s at Ts = "
            f"{1000 * s.Ts_s:.2f} ms ({s.eval_samples} in the evaluation part)",
            f"  TCP tracking error  rms {s.tracking_rmse_mm:.3f} mm, max "
            f"{s.tracking_max_mm:.3f} mm",
            f"  TCP from motor angles (rigid kinematics) rms error "
            f"{s.motor_angle_tcp_rmse_mm:.3f} mm",
            f"  max TCP speed {s.max_tcp_speed_m_s:.2f} m/s, max gearbox deflection "
            f"{s.max_deflection_mrad:.2f} mrad",
        ]
    )


def observers_table(result) -> str:
    """Markdown table of an :class:`~.observers.ObserverStudyResult`."""
    lines = [
        f"TCP error on the evaluation part, {result.scenario} "
        f"({result.samples} samples, Ts = {1000 * result.Ts:.2f} ms)",
        "",
        "| observer | estimator | bias states | RMSE [mm] | max [mm] | µs/step | × real time |",
        "|---|---|---|---|---|---|---|",
        f"| baseline | motor angles + rigid kinematics | – | {result.baseline_rmse_mm:.3f} | "
        f"{result.baseline_max_mm:.3f} | – | – |",
    ]
    for r in result.rows:
        bias = "yes" if r.bias else "no"
        if r.rmse_mm is None:
            lines.append(f"| {r.observer} | {r.label} | {bias} | {r.note} | – | – | – |")
            continue
        if r.us_per_step is not None:
            us = f"{r.us_per_step:.1f}" + (f" ({r.note})" if r.note else "")
        else:
            us = "offline" if r.observer == "OBS2" else "–"
        rt = "–" if r.realtime_factor is None else f"{r.realtime_factor:.1f}"
        lines.append(
            f"| {r.observer} | {r.label} | {bias} | {r.rmse_mm:.3f} | {r.max_mm:.3f} | {us} "
            f"| {rt} |"
        )
    return "\n".join(lines)


def covariance_table(result) -> str:
    """The COV table of a :class:`~.covariance.CovarianceStudyResult` with the seed's beside
    it, markdown (the best entry of each row in bold)."""
    names = list(result.covs)
    head = "| data | " + " | ".join(names) + " |"
    sep = "|---" * (len(names) + 1) + "|"
    lines = ["TCP RMSE [mm] of the EKF (model 1) with the Q of each column (this toolkit)", "",
             head, sep]  # fmt: skip
    for s, row in result.table.items():
        best = min(row.values())
        cells = [f"**{row[c]:.4f}**" if row[c] == best else f"{row[c]:.4f}" for c in names]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    seed_title = "The seed's table (its own robot, paths and noise: compare the pattern)"
    lines += ["", seed_title, "", head, sep]
    for s, vals in SEED_COV_TABLE.items():
        lines.append(
            f"| {s} | " + " | ".join("—" if v is None else f"{v:.4f}" for v in vals) + " |"
        )
    return "\n".join(lines)


def em_table(result) -> str:
    """Markdown table of an :class:`~.em.EMStudyResult`: one row per method."""
    lines = [
        f"Q from {result.starts} starts spread over two decades (std of log10 Q_0 diagonal "
        f"{result.start_log10_spread:.2f}); SIM1, {result.samples} samples, EKF on model 1",
        "",
        "| method | TCP RMSE median [mm] | min – max [mm] | spread of final log10 Q | "
        "final log-lik (median) | spread of final log-lik | iterations |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, m in result.methods.items():
        it = "–" if m.iterations is None else f"{np.median(m.iterations):.0f}"
        ll = m.final_log_likelihood
        lines.append(
            f"| {name} | {np.median(m.rmse_mm):.4f} | {m.rmse_mm.min():.4f} – "
            f"{m.rmse_mm.max():.4f} | {m.log10_Q_spread:.3f} | {np.median(ll):.1f} "
            f"| {ll.max() - ll.min():.2f} | {it} |"
        )
    return "\n".join(lines)


def _f3(v, fmt="{:+.1f}") -> str:
    return "(" + ", ".join(fmt.format(float(x)) for x in v) + ")"


def calibration_table(result) -> str:
    """The tables of a :class:`~.calibration.CalibrationStudyResult` (markdown): orientation
    and position per mounting with the seed's numbers beside them, the Monte Carlo summary
    (when ``reps > 1``) and the payoff."""
    ms = result.mountings
    dev = "off the nominal by the seed's numbers" if result.mount_deviation == "seed" else "nominal"
    lines = [
        f"Accelerometer calibration, five mountings (size {result.size}, seed "
        f"{result.seed}, true mountings {dev})",
        "",
        "Orientation: angle between rotations (quaternion angle) [deg]",
        "",
        "| test | error vs truth | vs nominal | seed (vs nominal) | kappa |",
        "|---|---|---|---|---|",
    ]
    for m in ms:
        lines.append(
            f"| {m.test} | {m.angle_true_deg:.3f} | {m.angle_nominal_deg:.2f} | "
            f"{m.seed_angle_deg:.1f} | {m.kappa:.4f} |"
        )
    lines += [
        "",
        "Position in the flange frame [cm]: estimate, error vs truth, difference from the "
        "nominal l^M, std (residuals) and std_total (with the orientation uncertainty)",
        "",
        "| test | l̂ | l̂ − l_true | l̂ − l^M | std | std_total | seed l̂ | seed Δ = l̂ − l^M "
        "| seed std |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in ms:
        lines.append(
            f"| {m.test} | {_f3(m.l_cm)} | {_f3(m.err_cm, '{:+.2f}')} | "
            f"{_f3(m.delta_cm)} | {_f3(m.std_cm, '{:.2f}')} | "
            f"{_f3(m.std_total_cm, '{:.2f}')} | {_f3(m.seed_l_cm)} | {_f3(m.seed_delta_cm)} | "
            f"{_f3(m.seed_std_cm, '{:.1f}')} |"
        )
    mc = result.monte_carlo
    if mc is not None:
        lines += [
            "",
            f"Monte Carlo over {mc.reps} noise realisations (mean ± std; std of l̂ across "
            "repetitions beside the RMS of the reported std_total) [deg, cm]",
            "",
            "| test | orientation error | position error ‖l̂ − l_true‖ | empirical std of l̂ "
            "| RMS std_total | position error, static reference |",
            "|---|---|---|---|---|---|",
        ]
        for m in mc.mountings:
            lines.append(
                f"| {m.test} | {m.angle_true_deg_mean:.3f} ± {m.angle_true_deg_std:.3f}"
                f" | {m.err_norm_cm_mean:.2f} ± {m.err_norm_cm_std:.2f} | "
                f"{_f3(m.l_std_empirical_cm, '{:.2f}')} | "
                f"{_f3(m.std_total_rms_cm, '{:.2f}')} | "
                f"{m.static_ref_err_norm_cm_mean:.2f} ± {m.static_ref_err_norm_cm_std:.2f} |"
            )
    p = result.payoff
    lines += [
        "",
        f"Payoff: TCP RMSE [mm] of the EKF (model 1, no bias states) on SIM3-cal (mount error "
        f"{_f3(p.mount_dpos_mm)} mm along/normal to link 2, {p.mount_dangle_deg:.1f} deg), "
        "with the nominal, the calibrated (one per mounting) and the true mount",
        "",
        "| scenario | nominal | "
        + " | ".join(f"calibrated {c.test}" for c in p.calibrated)
        + " | true |",
        "|---" * (len(p.calibrated) + 3) + "|",
    ]
    for r in p.runs:
        lines.append(
            f"| {r.scenario} | {r.rmse_nominal_mm:.4f} | "
            + " | ".join(f"{v:.4f}" for v in r.rmse_calibrated_mm)
            + f" | {r.rmse_true_mm:.4f} |"
        )
    lines += [
        "",
        "Residual planar mount error after calibration (calibrated − true) [mm, deg]",
        "",
        "| mounting | " + " | ".join(str(c.test) for c in p.calibrated) + " |",
        "|---" * (len(p.calibrated) + 1) + "|",
        "| acc_pos | "
        + " | ".join(_f3(c.residual_dpos_mm, "{:+.2f}") for c in p.calibrated)
        + " |",
        "| acc_angle | " + " | ".join(f"{c.residual_dangle_deg:+.3f}" for c in p.calibrated) + " |",
    ]
    return "\n".join(lines)


def _fmt_value(v) -> str:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    return ", ".join(f"{x:.4g}" for x in a)


def _fmt_pm(v, s) -> str:
    a, b = np.atleast_1d(np.asarray(v, float)), np.atleast_1d(np.asarray(s, float))
    return ", ".join(f"{x:.4g} ± {y:.2g}" for x, y in zip(a, b, strict=True))


def identify_table(result) -> str:
    """Markdown tables of an :class:`~.identify.IdentifyResult`: parameters, TCP RMSE,
    sensitivity ranking and identifiability per case."""
    L = [
        f"Identification through the EKF (size `{result.size}`): fitted on one record, "
        "TCP RMSE on another (other path and noise).",
        "",
        "| case | parameter | true | nominal | identified ± std |",
        "|---|---|---|---|---|",
    ]
    for c in result.cases:
        for n in c.names:
            L.append(f"| {c.name} | {n} | {_fmt_value(c.true[n])} | {_fmt_value(c.nominal[n])} "
                     f"| {_fmt_pm(c.identified[n], c.std[n])} |")  # fmt: skip
    L += ["", "| case | TCP RMSE nominal [mm] | identified [mm] | true model [mm] | "
          "nominal / identified | fit [s] | samples | Newton steps |",
          "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in result.cases:
        gain = c.rmse_nominal / max(c.rmse_identified, 1e-12)
        L.append(f"| {c.name} | {c.rmse_nominal:.4f} | {c.rmse_identified:.4f} | "
                 f"{c.rmse_true:.4f} | {gain:.1f}× | {c.fit_s:.1f} | {c.samples} | "
                 f"{c.newton_steps} |")  # fmt: skip
    L += ["", "Sensitivity of the TCP error at the nominal model (relative change of the error "
          "per relative change of the parameter; payload per kg), largest first:", ""]  # fmt: skip
    for c in result.cases:
        top = ", ".join(f"{n} {c.sensitivities[n]:+.3g}" for n in c.ranking[:5])
        L.append(f"- {c.name}: {top or 'not computed at this size'}")
    L += ["", "Identifiability (data information, scaled: relative for log parameters):", ""]
    for c in result.cases:
        rep = c.identifiability
        txt = f"- {c.name}: condition number {rep.condition:.3g}"
        if rep.not_identifiable:
            txt += f"; not identifiable: {', '.join(rep.not_identifiable)}"
        txt += ("; unresolved: " + "; ".join(rep.unresolved)) if rep.unresolved else \
            "; every combination resolved"  # fmt: skip
        L.append(txt)
    return "\n".join(L)
