"""``make demo``: run the seed's studies at a modest size and write a markdown report.

The report's discussion is generated from the measured numbers (nothing in it is typed in by
hand), so it stays true when the models or filters change.
"""

from __future__ import annotations

import os
import time

import numpy as np

from ._common import write_text
from ._tables import (
    calibration_table,
    covariance_table,
    em_table,
    identify_table,
    observers_table,
    simulation_summary,
)
from .sizes import check_size, observer_path


def _rel(out, path):
    return os.path.relpath(path, out)


def _observer_discussion(results) -> list[str]:
    lines = []
    for r in results:
        rows = [x for x in r.rows if x.rmse_mm is not None]
        base = r.baseline_rmse_mm
        best = min(rows, key=lambda x: x.rmse_mm)
        lines.append(
            f"- **{r.scenario}**: the motor-angle baseline has {base:.3f} mm RMSE; the best "
            f"observer is {best.observer} ({best.label}, bias states "
            f"{'on' if best.bias else 'off'}) with {best.rmse_mm:.4f} mm "
            f"({base / max(best.rmse_mm, 1e-12):.0f}× lower)."
        )
        by = {}
        for x in rows:
            by.setdefault(x.observer, {})[x.bias] = x
        both = {o: d for o, d in by.items() if True in d and False in d}
        helped = [o for o, d in both.items() if d[True].rmse_mm < d[False].rmse_mm]
        hurt = [o for o, d in both.items() if d[True].rmse_mm >= d[False].rmse_mm]
        if helped or hurt:
            lines.append(
                f"  Bias states lower the error for {', '.join(helped) or 'no observer'} and "
                f"raise it for {', '.join(hurt) or 'no observer'}."
            )
        peaks = [(x.observer, x.bias, x.max_mm / max(x.rmse_mm, 1e-12)) for x in rows]
        o, b, ratio = max(peaks, key=lambda p: p[2])
        lines.append(
            f"  The largest max/RMSE ratio — the error concentrated in short peaks, typically "
            f"overshoot at the corners — is {ratio:.1f} for {o} (bias {'on' if b else 'off'})."
        )
        slow = [x for x in rows if x.realtime_factor is not None and x.realtime_factor < 1]
        if slow:
            lines.append(
                f"  Slower than real time at Ts = {1000 * r.Ts:.1f} ms: "
                + ", ".join(f"{x.observer} ({x.us_per_step:.0f} µs)" for x in slow)
                + "."
            )
        else:
            timed = [x for x in rows if x.us_per_step is not None]
            if timed:
                worst = max(timed, key=lambda x: x.us_per_step)
                lines.append(
                    f"  Every online observer runs faster than real time; the slowest step is "
                    f"{worst.observer} at {worst.us_per_step:.1f} µs "
                    f"({worst.realtime_factor:.1f}× real time)."
                )
    return lines


def _cov_discussion(result) -> list[str]:
    t = result.table
    lines = []
    for s, row in t.items():
        best = min(row, key=row.get)
        lines.append(f"- On {s} the lowest error is with {best} ({row[best]:.4f} mm).")
    if "SIM3" in t:
        r = t["SIM3"]
        lines.append(
            f"- SIM3 (accelerometer-model errors and biases): with bias states (COV5) "
            f"{r['COV5']:.4f} mm vs {r['COV3']:.4f} mm without (COV3) — bias compensation "
            f"{'pays off' if r['COV5'] < r['COV3'] else 'does not pay off'} here, as in the seed."
        )
    if "SIM2" in t and "SIM1" in t:
        lines.append(
            f"- Model errors in the dynamics (SIM2) dominate: its best error "
            f"{min(t['SIM2'].values()):.3f} mm is "
            f"{min(t['SIM2'].values()) / max(min(t['SIM1'].values()), 1e-12):.0f}× SIM1's — "
            "good estimates need a good dynamic model, a good Q and a well-known "
            "accelerometer mount, the seed's conclusion."
        )
    return lines


def _em_discussion(result) -> list[str]:
    ms = result.methods
    med = {k: float(np.median(m.rmse_mm)) for k, m in ms.items()}
    best = min(med, key=med.get)
    lines = [f"- Lowest median TCP error: {best} ({med[best]:.4f} mm)."]
    for k, m in ms.items():
        ll = m.final_log_likelihood
        lines.append(
            f"- {k}: final log10-Q spread {m.log10_Q_spread:.3f} (starts: "
            f"{result.start_log10_spread:.2f}), final log-likelihood spread "
            f"{ll.max() - ll.min():.2f}."
        )
    return lines


def _identify_discussion(result) -> list[str]:
    lines = []
    for c in result.cases:
        gain = c.rmse_nominal / max(c.rmse_identified, 1e-12)
        lines.append(
            f"- **{c.name}** (fit of {', '.join(c.names)} on {c.samples} samples, "
            f"{c.fit_s:.0f} s with compilation): TCP RMSE {c.rmse_identified:.4f} mm identified "
            f"vs {c.rmse_nominal:.4f} mm nominal ({gain:.1f}× lower) and {c.rmse_true:.4f} mm "
            "with the true model."
        )
        rel = []
        for n in c.names:
            x, s = np.atleast_1d(c.identified[n]), np.atleast_1d(c.std[n])
            for i in range(x.size):
                r = s[i] / max(abs(x[i]), 1e-12)
                rel.append((f"{n}[{i}]" if x.size > 1 else n, r))
        good = [f"{n} ({100 * r:.1f} %)" for n, r in rel if r < 0.05]
        poor = [f"{n} ({100 * r:.0f} %)" for n, r in rel if r >= 0.05]
        if good:
            lines.append(f"  Well identified by this path (relative std): {', '.join(good)}.")
        if poor:
            lines.append(f"  Poorly identified (relative std ≥ 5 %): {', '.join(poor)}.")
        off = []
        for n in c.names:
            x, s, t = (np.atleast_1d(v[n]) for v in (c.identified, c.std, c.true))
            off += [f"{n}[{i}]" if x.size > 1 else n for i in range(x.size)
                    if abs(x[i] - t[i]) > 3 * s[i]]  # fmt: skip
        if off:
            lines.append(
                f"  More than 3 standard errors from the truth: {', '.join(off)} — the "
                "standard errors measure the noise, not the unfitted model errors that bias "
                "these estimates."
            )
        rep = c.identifiability
        if rep.not_identifiable or rep.unresolved:
            lines.append(
                "  The path cannot resolve: "
                + "; ".join(list(rep.not_identifiable) + list(rep.unresolved))
                + "."
            )
        if c.history.size and c.newton_steps and c.history.size > c.newton_steps:
            adam = float(c.history[: c.history.size - c.newton_steps].min())
            lines.append(
                f"  Adam reached a loss {adam - float(c.history[-1]):.3g} nats above the "
                f"Newton finish ({c.newton_steps} steps)."
            )
    by = {c.name: c for c in result.cases}
    if "SIM2 (k, d)" in by and "SIM2 (prior)" in by:
        a, b = by["SIM2 (k, d)"], by["SIM2 (prior)"]

        def where(c):
            span = c.rmse_nominal - c.rmse_true
            return 100 * (c.rmse_nominal - c.rmse_identified) / span if span > 0 else 0.0

        lines.append(
            f"- SIM2, honestly: fitting k, d alone closes {where(a):.0f} % of the gap between "
            f"the nominal ({a.rmse_nominal:.3f} mm) and the true model ({a.rmse_true:.3f} mm); "
            f"the unfitted errors (friction, mass, accelerometer mount) bias k and d. The "
            f"larger set with a prior at datasheet tolerances closes {where(b):.0f} % "
            f"({b.rmse_nominal / max(b.rmse_identified, 1e-12):.1f}× below the nominal "
            f"model); the prior keeps the combinations the corner path leaves weak (condition "
            f"number {b.identifiability.condition:.3g} of the data information) near the "
            "nominal values instead of letting them trade off."
        )
    return lines


def _figures(out, files) -> list[str]:
    return [f"![{os.path.basename(f)}]({_rel(out, f)})\n" for f in files if f.endswith(".png")]


def run_demo(out: str, size: str = "small", *, timing: bool = True) -> str:
    """Run every study into ``out`` and write ``out/report.md`` last (so a report on disk
    means a finished run); returns the report's path.

    Args:
        out: output folder.
        size: ``"tiny"``, ``"small"`` or ``"full"``.
        timing: time the observers' online steps (the µs/step column).
    """
    check_size(size)
    from .calibration import calibration_study
    from .covariance import covariance_study
    from .em import em_study
    from .identify import identify_study
    from .observers import observer_study
    from .simulation import run_simulation

    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    S = ["# jaxfusion demo report", ""]
    S.append(f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} at size `{size}`. Every number "
             "below was measured by this run.\n")  # fmt: skip

    S.append("## 1. Simulation (SIM1–SIM3)\n")
    for name in ("SIM1", "SIM2", "SIM3"):
        d = os.path.join(out, "simulate", name)
        summary = run_simulation(name, seed=0, out=d, path=observer_path(size)).summary
        print(simulation_summary(summary), flush=True)
        S.append("```\n" + simulation_summary(summary) + "\n```\n")
    S.append(f"![SIM2 path]({_rel(out, os.path.join(out, 'simulate', 'SIM2', 'path.png'))})\n")

    S.append("## 2. Observers OBS1–OBS6\n")
    obs_results = []
    for name in ("SIM1", "SIM2", "SIM3"):
        d = os.path.join(out, "observers", name)
        r = observer_study(name, out=d, seed=0, path=observer_path(size), timing=timing)
        obs_results.append(r)
        print(observers_table(r), flush=True)
        S.append(observers_table(r) + "\n")
        S += [f"![{name} {os.path.basename(f)}]({_rel(out, f)})\n" for f in r.files
              if f.endswith(".png")]  # fmt: skip
    S.append("### What the measurements say\n")
    S += _observer_discussion(obs_results)
    S.append("")

    S.append("## 3. Covariances: the COV table\n")
    r = covariance_study(size, out=os.path.join(out, "covariance"))
    print(covariance_table(r), flush=True)
    S += [covariance_table(r) + "\n", *_figures(out, r.files), *_cov_discussion(r), ""]

    S.append("## 4. EM vs gradient optimisation vs Alt. 2\n")
    r = em_study(size, out=os.path.join(out, "em"))
    print(em_table(r), flush=True)
    S += [em_table(r) + "\n", *_figures(out, r.files), *_em_discussion(r), ""]

    S.append("## 5. Accelerometer calibration\n")
    r = calibration_study(size, out=os.path.join(out, "calibration"))
    print(calibration_table(r), flush=True)
    S += [calibration_table(r) + "\n", *_figures(out, r.files)]

    S.append("\n## 6. Identifying the robot model through the filter\n")
    r = identify_study(size, out=os.path.join(out, "identify"))
    print(identify_table(r), flush=True)
    S += [identify_table(r) + "\n", *_figures(out, r.files), *_identify_discussion(r), ""]

    S.append(f"\n---\nTotal run time {time.time() - t0:.0f} s.\n")
    return write_text(os.path.join(out, "report.md"), "\n".join(S))  # last: the run is complete
