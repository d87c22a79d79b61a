"""Benchmark: EM for Q (``jaxfusion.tuning``), float64, N = 20 000 samples.

1. *Model 1*: one EM iteration (extended RTS smoother + M-step) on a SIM1 record of 10 s at
   Ts = 0.5 ms (the default pentagon at 0.35 m/s, held still to 10 s: 20 001 samples, the
   first 20 000 used), measured two ways: the iteration alone (``eks`` then ``q_update``,
   one jitted function) and the public ``em`` loop with ``max_iter = K`` and no stopping
   rule, divided by K (that loop also runs one last smoother for the final likelihood, so
   it slightly over-counts).
2. *Linear model* (nx = 4, ny = 2, N = 20 000): the same two measurements against
   ``pykalman``'s ``KalmanFilter.em(ys, n_iter=1, em_vars=['transition_covariance'])`` on the
   same data (one filter + smoother + M-step); the first update is checked to agree.
   Target: >= 30x faster than pykalman.
3. *32 starts*: ``em_batch`` (one ``vmap``-ed while loop) against 32 calls of ``em`` one after
   another, both from the same 32 starting values with K updates each (no stopping rule, so
   both do the same work), on model 1 and on the linear model.

Every jitted function is compiled (and run once) before timing; every timed call ends with
``block_until_ready``; reported are medians.

Both jaxfusion and pykalman run in this one process, pinned to one core with single-threaded
XLA and BLAS (``_util.one_core``); ``--all-cores`` leaves the process unpinned and writes
``tuning_all_cores.{json,md}`` instead.

    python benchmarks/tuning.py          # writes benchmarks/results/tuning.{json,md}
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _util import compile_timed, machine_info, one_core, time_runs, write_results  # noqa: E402

ALL_CORES = "--all-cores" in sys.argv
if not ALL_CORES:
    one_core()  # both peers on one core (see _util.one_core); before JAX and NumPy start

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

import jaxfusion as jf  # noqa: E402
from jaxfusion import sim  # noqa: E402
from jaxfusion.filters import eks  # noqa: E402
from jaxfusion.models import model_data, nonlinear  # noqa: E402
from jaxfusion.sim.trajectory import move_schedule  # noqa: E402
from jaxfusion.tuning import em, em_batch, q_update, with_Q  # noqa: E402

N = 20_000
TS = 5e-4
K = 2  # EM updates per timed em() call
REPEATS = 5  # single-start timings
REPEATS_BATCH = {"linear": 3, "model1": 2}  # 32-start comparison (a sequential run = 32 EMs)
STARTS = 32


# ---------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------
def model1_problem():
    """SIM1, 10 s of the default path at 0.35 m/s: model 1, ys (N, 4), us (N, 2)."""
    sc = sim.sim1()
    path = sim.default_path()._replace(speed=0.35)
    starts, durs, _ = move_schedule(path)
    path = path._replace(t_after=10.0 - float(starts[-1] + durs[-1]))
    traj = sim.make_trajectory(sc.nominal, TS, path)
    log = sim.simulate_jit(sc, traj, jax.random.PRNGKey(0))
    ys, us = model_data("nonlinear", sc.nominal, TS, log)
    assert ys.shape[0] >= N, ys.shape
    model = nonlinear(sc.nominal, TS, qa0=traj.qa[0])
    return model, ys[:N], us[:N]


class Linear(eqx.Module):
    F: jax.Array
    H: jax.Array

    def f(self, x, u):
        return self.F @ x

    def h(self, x, u):
        return self.H @ x


def linear_problem(seed=0):
    """nx = 4, ny = 2: two damped oscillators observed in position; simulated data."""
    rng = np.random.default_rng(seed)
    dt = 0.05

    def osc(w, z):  # exact discretisation of a damped oscillator (stable)
        A = np.array([[0.0, 1.0], [-(w**2), -2 * z * w]])
        return scipy.linalg.expm(dt * A)

    F = np.zeros((4, 4))
    F[:2, :2], F[2:, 2:] = osc(2.0, 0.1), osc(5.0, 0.05)
    F[0, 2] = 0.02
    H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    Q = np.diag([1e-4, 1e-2, 1e-4, 4e-2])
    R = np.diag([1e-2, 4e-3])
    x = np.zeros(4)
    ys = np.empty((N, 2))
    w = rng.multivariate_normal(np.zeros(4), Q, size=N)
    e = rng.multivariate_normal(np.zeros(2), R, size=N)
    for k in range(N):
        ys[k] = H @ x + e[k]
        x = F @ x + w[k]
    assert np.all(np.isfinite(ys)) and np.abs(np.linalg.eigvals(F)).max() < 1
    lin = Linear(jnp.asarray(F), jnp.asarray(H))
    Q0 = 3.0 * Q + 1e-4 * np.eye(4)
    model = jf.NonlinearGaussianSSM(lin.f, lin.h, Q0, R, np.zeros(4), np.eye(4))
    return model, jnp.asarray(ys), None, (F, H, Q0, R)


def starting_values(Q, num, seed=1):
    """``num`` diagonal starts over two decades around ``diag(Q)``."""
    rng = np.random.default_rng(seed)
    d = np.diag(np.asarray(Q))
    return jnp.asarray(
        np.stack([np.diag(d * 10.0 ** rng.uniform(-1, 1, d.size)) for _ in range(num)])
    )


# ---------------------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------------------
def em_iteration_timings(name, model, ys, us):
    """One EM iteration alone, and the public em loop (K updates) / K."""

    def iteration(Q, ys, us):
        return q_update(model, eks(with_Q(model, Q), ys, us), us)

    compiled, c_s = compile_timed(iteration, model.Q, ys, us)
    t_it = time_runs(compiled, model.Q, ys, us, repeats=REPEATS)

    def loop(Q):
        return em(with_Q(model, Q), ys, us, max_iter=K, gamma=0.0)

    t0 = time.perf_counter()
    jax.block_until_ready(loop(model.Q))  # compiles em's while loop
    c_loop = time.perf_counter() - t0
    t_loop = time_runs(loop, model.Q, repeats=REPEATS)
    row = {
        "case": name,
        "what": "one EM iteration (eks + q_update, jitted)",
        "samples": int(ys.shape[0]),
        "compile_s": c_s,
        "median_s": t_it["median_s"],
        "per_iter_ms": 1e3 * t_it["median_s"],
        "us_per_sample": 1e6 * t_it["median_s"] / ys.shape[0],
        "runs_s": t_it["runs_s"],
    }
    row_loop = {
        "case": name,
        "what": f"em(max_iter={K}, gamma=0) / {K}",
        "samples": int(ys.shape[0]),
        "compile_s": c_loop,
        "median_s": t_loop["median_s"],
        "per_iter_ms": 1e3 * t_loop["median_s"] / K,
        "us_per_sample": 1e6 * t_loop["median_s"] / K / ys.shape[0],
        "runs_s": t_loop["runs_s"],
    }
    print(f"{name}: iteration {row['per_iter_ms']:.1f} ms, em loop {row_loop['per_iter_ms']:.1f}"
          f" ms/iter (compile {c_s:.1f} s / {c_loop:.1f} s)", flush=True)  # fmt: skip
    return [row, row_loop], compiled


def pykalman_timing(ys, mats, ours_Q1):
    import pykalman

    F, H, Q0, R = mats

    def run():
        kf = pykalman.KalmanFilter(
            transition_matrices=F, observation_matrices=H, transition_covariance=Q0,
            observation_covariance=R, initial_state_mean=np.zeros(4),
            initial_state_covariance=np.eye(4), em_vars=["transition_covariance"],
        )  # fmt: skip
        return kf.em(np.asarray(ys), n_iter=1).transition_covariance

    Q1 = run()  # warm-up, and the agreement check
    err = float(np.abs(Q1 - np.asarray(ours_Q1)).max() / np.abs(Q1).max())
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        run()
        runs.append(time.perf_counter() - t0)
    med = float(np.median(runs))
    print(f"pykalman: {1e3 * med:.0f} ms/iter (relative difference of Q_1: {err:.1e})", flush=True)
    return {
        "case": "linear nx=4 ny=2",
        "what": "pykalman KalmanFilter.em(n_iter=1)",
        "samples": int(ys.shape[0]),
        "median_s": med,
        "per_iter_ms": 1e3 * med,
        "us_per_sample": 1e6 * med / ys.shape[0],
        "runs_s": runs,
        "max_rel_diff_Q1": err,
    }


def _time_again(fn, repeats):
    """``repeats`` timed calls of an already warm ``fn`` (block_until_ready each)."""
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(runs)), "runs_s": runs}


def batch_timings(name, model, ys, us, repeats):
    Q0s = starting_values(model.Q, STARTS)
    kw = dict(max_iter=K, gamma=0.0)

    def batched():
        return em_batch(model, Q0s, ys, us, **kw)

    def sequential():
        return [em(with_Q(model, Q0), ys, us, **kw) for Q0 in Q0s]

    t0 = time.perf_counter()
    rb = jax.block_until_ready(batched())
    c_b = time.perf_counter() - t0
    jax.block_until_ready(batched())  # warm-up
    rs = jax.block_until_ready(sequential())  # warm-up (em is compiled), agreement check
    diff = max(float(jnp.abs(rb.Q[i] - r.Q).max() / jnp.abs(r.Q).max()) for i, r in enumerate(rs))
    tb = _time_again(batched, repeats)
    ts = _time_again(sequential, repeats)
    ratio = ts["median_s"] / tb["median_s"]
    print(
        f"{name}: {STARTS} starts, em_batch {tb['median_s']:.2f} s, one after another "
        f"{ts['median_s']:.2f} s: x{ratio:.1f} (max rel. diff of Q {diff:.1e})",
        flush=True,
    )
    base = {"case": name, "samples": int(ys.shape[0]), "starts": STARTS}
    return [
        {**base, "what": f"em_batch, {STARTS} starts x {K} updates", "compile_s": c_b,
         "median_s": tb["median_s"], "per_iter_ms": 1e3 * tb["median_s"] / (K * STARTS),
         "runs_s": tb["runs_s"], "speedup": ratio, "max_rel_diff_vs_sequential": diff},
        {**base, "what": f"em one after another, {STARTS} starts x {K} updates",
         "median_s": ts["median_s"], "per_iter_ms": 1e3 * ts["median_s"] / (K * STARTS),
         "runs_s": ts["runs_s"]},
    ]  # fmt: skip


def main() -> None:
    machine = machine_info()
    t_start = time.perf_counter()
    rows = []
    m1, y1, u1 = model1_problem()
    r, _ = em_iteration_timings("model 1 (SIM1)", m1, y1, u1)
    rows += r
    ml, yl, ul, mats = linear_problem()
    r, it = em_iteration_timings("linear nx=4 ny=2", ml, yl, ul)
    rows += r
    ours_Q1 = it(ml.Q, yl, ul)
    pk = pykalman_timing(yl, mats, ours_Q1)
    for row in r:
        row["speedup_vs_pykalman"] = pk["median_s"] / (row["per_iter_ms"] / 1e3)
    rows.append(pk)
    rows += batch_timings("linear nx=4 ny=2", ml, yl, ul, REPEATS_BATCH["linear"])
    rows += batch_timings("model 1 (SIM1)", m1, y1, u1, REPEATS_BATCH["model1"])
    total = time.perf_counter() - t_start
    sp = [row["speedup_vs_pykalman"] for row in r]
    notes = (
        f"float64, N = {N} samples per record.  *per iteration*: median over {REPEATS} runs "
        f"(pykalman: 3) after compilation and a warm-up; the `em` loop rows divide a "
        f"`max_iter={K}`, `gamma=0` run by {K} (it also runs one more forward filter for the "
        f"likelihood of the final Q, so it over-counts).  Model 1: SIM1 on the default path at "
        f"0.35 m/s held to 10 s.  Linear: nx = 4, ny = 2, identity noise map.  "
        f"pykalman {__import__('pykalman').__version__}: `em(ys, n_iter=1, "
        f"em_vars=['transition_covariance'])`; its Q_1 agrees with ours to "
        f"{pk['max_rel_diff_Q1']:.1e} (relative).  Speed-up over pykalman: "
        f"x{sp[0]:.0f} (iteration alone), x{sp[1]:.0f} (em loop); target x30.  "
        f"{STARTS} starts: medians of {REPEATS_BATCH['linear']} (linear) and "
        f"{REPEATS_BATCH['model1']} (model 1) runs after a warm-up, `em_batch` (vmap) against a "
        f"Python loop of `em` calls, each start doing {K} updates.  Total benchmark time "
        f"{total:.0f} s; 1-minute load average {os.getloadavg()[0]:.1f} at the end (other work "
        f"on the machine inflates absolute times; ratios compare runs made minutes apart)."
    )
    cores = "all cores (unpinned)" if ALL_CORES else "one core (pinned, single-threaded XLA/BLAS)"
    notes = f"Process: {cores}.  " + notes
    js, md = write_results(
        "tuning_all_cores" if ALL_CORES else "tuning",
        rows,
        title="EM for Q: time per iteration, N = 20 000 (float64)",
        columns=[
            ("case", "case", "{}"),
            ("what", "measured", "{}"),
            ("compile_s", "compile [s]", "{:.1f}"),
            ("median_s", "run [s]", "{:.3f}"),
            ("per_iter_ms", "per EM iteration [ms]", "{:.1f}"),
            ("us_per_sample", "µs / sample / iteration", "{:.2f}"),
            ("speedup_vs_pykalman", "x pykalman", "{:.0f}"),
            ("speedup", "x one after another", "{:.1f}"),
        ],
        machine=machine,
        notes=notes,
    )
    print(f"wrote {js} and {md} ({total:.0f} s)")


if __name__ == "__main__":
    main()
