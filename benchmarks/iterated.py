"""Iterated EKF and extended smoother per step, beside the EKF and EKS (STYLE.md §9).

On a SIM1 record of model 1 (``jf.models.nonlinear``, its structured Jacobians) and of the
plain model (``_model1_plain``: the same functions in plain JAX, Jacobians by autodiff), one
process pinned to one core: compile first, then the median of several runs, each ended by
``block_until_ready``.  ``iekf``/``ieks`` at ``num_iter = 3`` and ``10``; the per-pass column
divides the smoother's time by its passes (``num_iter``).  Results:
``benchmarks/results/iterated.{json,md}``.

    python benchmarks/iterated.py
"""

from __future__ import annotations

import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _util import compile_timed, machine_info, one_core, time_runs, write_results  # noqa: E402

TS = 5e-4
N = 4000
REPEATS = 5


def main() -> None:
    one_core()
    import jax

    jax.config.update("jax_enable_x64", True)
    import _model1_plain as P
    import jax.numpy as jnp
    import numpy as np

    import jaxfusion as jf
    from jaxfusion import models, robot, sim

    rb = robot.TwoLinkFlexible()
    traj = sim.make_trajectory(rb, TS, sim.default_path()._replace(speed=0.35))
    log = sim.simulate_jit(sim.sim1(), traj, jax.random.PRNGKey(0))
    ys, us = jnp.asarray(log.y[:N]), jnp.asarray(log.u[:N])
    m1 = models.nonlinear(rb, TS, qa0=traj.qa[0])
    G0 = m1.G(m1.m0)
    plain = jf.NonlinearGaussianSSM(P.f, P.h, G0 @ m1.Q @ G0.T, m1.R, m1.m0, m1.P0)

    def estimators(m):
        yield "ekf", 1, lambda ys, us: jf.ekf(m, ys, us).filtered_means
        yield "eks", 1, lambda ys, us: jf.eks(m, ys, us).smoothed_means
        for n in (3, 10):
            yield (
                f"iekf (num_iter={n})",
                n,
                lambda ys, us, n=n: jf.iekf(m, ys, us, num_iter=n).filtered_means,
            )
            yield (
                f"ieks (num_iter={n})",
                n,
                lambda ys, us, n=n: jf.ieks(m, ys, us, num_iter=n).smoothed_means,
            )

    rows = []
    for label, m in (("model 1", m1), ("plain model 1", plain)):
        for name, passes, fn in estimators(m):
            compiled, comp = compile_timed(fn, ys, us)
            t = time_runs(compiled, ys, us, repeats=REPEATS)
            us_step = 1e6 * t["median_s"] / N
            row = {"model": label, "estimator": name, "compile_s": comp, "us_per_step": us_step}
            if name.startswith("ieks"):
                row["us_per_step_per_pass"] = us_step / passes
            rows.append(row)
            print(f"{label:14s} {name:20s} {us_step:8.2f} us/step  (compile {comp:.1f} s)")
    # the iterated smoother converges on this record: its last two passes agree
    a = np.asarray(jf.ieks(m1, ys, us, num_iter=10).smoothed_means)
    b = np.asarray(jf.ieks(m1, ys, us, num_iter=11).smoothed_means)
    e = np.asarray(jf.eks(m1, ys, us).smoothed_means)
    notes = (
        f"SIM1 record, N = {N} samples at Ts = {TS} s; one core; median of {REPEATS} runs "
        "after compilation.  Per pass: the smoother's time over ``num_iter`` (pass 1 is the EKS, "
        "each later pass the filter and smoother of the model linearised around the previous "
        "pass).  On this record the IEKS moves the EKS trajectory by at most "
        f"{np.abs(a - e).max():.2e} (any state) and its passes 10 and 11 differ by "
        f"{np.abs(a - b).max():.2e}."
    )
    write_results(
        "iterated",
        rows,
        title="Iterated EKF and extended smoother: µs per step",
        columns=[
            ("model", "model", "{}"),
            ("estimator", "estimator", "{}"),
            ("us_per_step", "µs / step", "{:.2f}"),
            ("us_per_step_per_pass", "µs / step / pass", "{:.2f}"),
            ("compile_s", "compile [s]", "{:.1f}"),
        ],
        machine=machine_info(),
        notes=notes,
    )


if __name__ == "__main__":
    main()
