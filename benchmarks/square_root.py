"""Benchmark: the standard and the square-root EKF/EKS on model 1 in float32 over a long record
(issue 25, item 3): accuracy against the float64 run, positive semidefiniteness and symmetry
of the covariances, the log-likelihood, and the time per step of both forms.

Data: a SIM1 record of 20 s at ``Ts = 0.5 ms`` (2 kHz, N = 40 000 samples): the default
pentagon at 0.35 m/s, then still to the end (as ``benchmarks/filters.py``, twice as long),
noise seed 0.  Model: ``jaxfusion.models.nonlinear(robot, Ts,
qa0=...)`` (8 states, 4 measurements, the state-dependent noise map ``G(x)``), and a variant
with motor encoders 10x more precise (``qm_std / 10``): the Kalman gain of those channels
near one, where a covariance update loses the most digits; and one with the process noise
100x smaller (``torque_std / 100``: a filter that trusts its model, small covariances).

For each case the reference is the standard form in float64 (the square-root form in float64
equals it to ~1e-12).  Rows: form x dtype; errors of the filtered (EKF) and smoothed (EKS)
means -- the four angles [µrad], the four rates [mrad/s] and the TCP of the arm angles [µm] --
max and RMS over the record; the largest relative Frobenius error of a covariance; how many of
the N filtered / predicted / smoothed covariances have a negative eigenvalue (computed in
float64 from the float32 matrix) or are not exactly symmetric; the log-likelihood's difference.

Timing: one core (``_util.one_core``), each program compiled first, minimum CPU time of
``REPEATS`` runs after a warm-up, per step.

    python benchmarks/square_root.py    # writes benchmarks/results/square_root.{json,md}
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _util import compile_timed, machine_info, one_core, time_runs, write_results  # noqa: E402

REPEATS = 5
TS = 5e-4
DURATION_S = 20.0  # 40 000 samples


def main() -> None:
    one_core()
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxfusion as jf
    from jaxfusion.models._common import QM_STD
    from jaxfusion.sim.trajectory import move_schedule
    from jaxfusion.studies._common import tcp_from_states

    machine = machine_info()
    sc = jf.sim.sim1()
    assert abs(sc.Ts - TS) < 1e-12
    # The default pentagon at 0.35 m/s, held still at the end to DURATION_S (as filters.py)
    p = jf.sim.default_path()._replace(speed=0.35)
    starts, durs, _ = move_schedule(p)
    p = p._replace(t_after=DURATION_S - float(starts[-1] + durs[-1]))
    traj = jf.sim.make_trajectory(sc.nominal, TS, p)
    log = jf.sim.simulate_jit(sc, traj, jax.random.PRNGKey(0))
    ys64, us64 = np.asarray(log.y), np.asarray(log.u)
    N = ys64.shape[0]
    rb = sc.nominal
    print(f"record: N = {N} samples ({N * TS:.1f} s at {1 / TS:.0f} Hz)", flush=True)

    def run(model, square_root, dtype):
        m = model.astype(dtype)
        ys, us = jnp.asarray(ys64, dtype), jnp.asarray(us64, dtype)
        fn = jax.jit(lambda m, y, u: jf.eks(m, y, u, square_root=square_root))
        compiled, _ = compile_timed(fn, m, ys, us)
        res = jax.block_until_ready(compiled(m, ys, us))
        fwd = jax.jit(lambda m, y, u: jf.ekf(m, y, u, square_root=square_root))
        cf, _ = compile_timed(fwd, m, ys, us)
        t_ekf = time_runs(cf, m, ys, us, repeats=REPEATS)["cpu_min_s"] / N * 1e6
        t_eks = time_runs(compiled, m, ys, us, repeats=REPEATS)["cpu_min_s"] / N * 1e6
        return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), res), t_ekf, t_eks

    def err_stats(a, b, scale):
        e = np.abs(a - b) * scale
        return float(e.max()), float(np.sqrt(np.mean(e**2)))

    def cov_stats(P, P_ref):
        lam = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, 1, 2))).min(axis=1)
        asym = np.any(P != np.swapaxes(P, 1, 2), axis=(1, 2))
        rel = np.linalg.norm(P - P_ref, axis=(1, 2)) / np.linalg.norm(P_ref, axis=(1, 2))
        return int(np.sum(lam < 0)), int(np.sum(asym)), float(rel.max())

    cases = {
        "model 1": jf.models.nonlinear(rb, TS, qa0=traj.qa[0]),
        "model 1, qm_std / 10": jf.models.nonlinear(rb, TS, qa0=traj.qa[0], qm_std=QM_STD / 10),
        "model 1, torque_std / 100": jf.models.nonlinear(
            rb, TS, qa0=traj.qa[0], torque_std=(0.3, 0.1, 0.3, 0.1)
        ),
    }
    rows = []
    for case, model in cases.items():
        ref, _, _ = run(model, False, jnp.float64)
        tcp_ref = {
            "EKF": np.asarray(tcp_from_states(rb, ref.filter.filtered_means)),
            "EKS": np.asarray(tcp_from_states(rb, ref.smoothed_means)),
        }
        for square_root in (False, True):
            for dtype in (jnp.float64, jnp.float32):
                res, t_ekf, t_eks = run(model, square_root, dtype)
                row = {
                    "case": case,
                    "form": "square-root" if square_root else "standard",
                    "dtype": jnp.dtype(dtype).name,
                    "ekf_us": t_ekf,
                    "eks_us": t_eks,
                    "loglik": float(ref.log_likelihood),
                    "loglik_diff": float(res.log_likelihood - ref.log_likelihood),
                }
                for name, m, m_ref in (
                    ("EKF", res.filter.filtered_means, ref.filter.filtered_means),
                    ("EKS", res.smoothed_means, ref.smoothed_means),
                ):
                    k = name.lower()
                    row[f"{k}_angle_max"], row[f"{k}_angle_rms"] = err_stats(
                        m[:, :4], m_ref[:, :4], 1e6
                    )
                    row[f"{k}_rate_max"], row[f"{k}_rate_rms"] = err_stats(
                        m[:, 4:8], m_ref[:, 4:8], 1e3
                    )
                    tcp = np.asarray(tcp_from_states(rb, m))
                    e = 1e6 * np.linalg.norm(tcp - tcp_ref[name], axis=1)
                    row[f"{k}_tcp_max"] = float(e.max())
                    row[f"{k}_tcp_rms"] = float(np.sqrt(np.mean(e**2)))
                for k, P, P_ref in (
                    ("filt", res.filter.filtered_covs, ref.filter.filtered_covs),
                    ("pred", res.filter.predicted_covs, ref.filter.predicted_covs),
                    ("smooth", res.smoothed_covs, ref.smoothed_covs),
                ):
                    row[f"{k}_nonpsd"], row[f"{k}_asym"], row[f"{k}_cov_rel"] = cov_stats(P, P_ref)
                rows.append(row)
                print(row, flush=True)

    def pair(row, a, b, fmt):
        return f"{fmt.format(row[a])} / {fmt.format(row[b])}"

    for r in rows:
        for k in ("ekf_angle", "ekf_rate", "ekf_tcp", "eks_angle", "eks_tcp"):
            r[k] = pair(r, f"{k}_max", f"{k}_rms", "{:.3g}")
        r["cov_rel"] = pair(r, "filt_cov_rel", "smooth_cov_rel", "{:.2g}")
        r["nonpsd"] = f"{r['filt_nonpsd']} / {r['pred_nonpsd']} / {r['smooth_nonpsd']}"
        r["asym"] = f"{r['filt_asym']} / {r['pred_asym']} / {r['smooth_asym']}"
    columns = [
        ("case", "case", "{}"),
        ("form", "form", "{}"),
        ("dtype", "dtype", "{}"),
        ("ekf_angle", "EKF angles max / RMS [µrad]", "{}"),
        ("ekf_rate", "EKF rates max / RMS [mrad/s]", "{}"),
        ("ekf_tcp", "EKF TCP max / RMS [µm]", "{}"),
        ("eks_angle", "EKS angles max / RMS [µrad]", "{}"),
        ("eks_tcp", "EKS TCP max / RMS [µm]", "{}"),
        ("cov_rel", "max rel. cov error filt / smooth", "{}"),
        ("nonpsd", "non-PSD filt / pred / smooth", "{}"),
        ("asym", "asymmetric filt / pred / smooth", "{}"),
        ("loglik_diff", "Δ log-lik", "{:.3g}"),
        ("loglik", "log-lik (float64)", "{:.7g}"),
        ("ekf_us", "EKF [µs/step]", "{:.2f}"),
        ("eks_us", "EKS [µs/step]", "{:.2f}"),
    ]
    notes = f"""
Record: SIM1, the default path at 0.35 m/s then still, N = {N} samples at 2 kHz
({N * TS:.1f} s).  Errors against the standard form in float64 on the same model and
record; "non-PSD": covariances (of N) with a negative smallest eigenvalue; "asymmetric":
not exactly symmetric.  Time: one core, minimum CPU time of {REPEATS} runs, per step
(EKS = forward and backward pass).
"""
    write_results(
        "square_root",
        rows,
        title="Square-root vs standard EKF/EKS on model 1, float32 and float64",
        columns=columns,
        machine=machine,
        notes=notes,
    )


if __name__ == "__main__":
    main()
