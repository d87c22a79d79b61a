"""Benchmark: the closed-loop simulator, 10 s of robot time at Ts = 0.5 ms (20 001 samples).

The default pentagon path run at 0.35 m/s, held still at the end so that it lasts exactly
10 s; SIM1 (RK4, 4 sub-steps per sample).  Each configuration (float64 / float32, all cores /
pinned to one core with ``os.sched_setaffinity``) runs in its own Python process, because
float64 and the CPU affinity must be set before JAX starts.  Reported: trace + compile time of
``jax.jit(simulate)``, the median of 7 runs after compilation (``block_until_ready``), the
real-time factor (10 s / run time), and the RMS TCP tracking error as a sanity check that the
float32 simulation is still right.  Target: faster than 20x real time on one core.

    python benchmarks/simulate.py            # writes benchmarks/results/simulate.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

DURATION = 10.0  # s of robot time
TS = 5e-4
SPEED = 0.35  # m/s; the default path then ends at 9.18 s and is held to 10 s
REPEATS = 7


def worker(dtype: str, pin: bool) -> dict:
    if pin:
        os.sched_setaffinity(0, {0})  # before JAX starts its thread pool
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _util import compile_timed, machine_info, time_runs

    from jaxfusion import robot, sim
    from jaxfusion.sim.trajectory import move_schedule

    rb = robot.TwoLinkFlexible()
    path = sim.default_path()._replace(speed=SPEED)
    starts, durs, _ = move_schedule(path)
    path = path._replace(t_after=DURATION - float(starts[-1] + durs[-1]))
    t0 = time.perf_counter()
    traj = sim.make_trajectory(rb, TS, path)
    jax.block_until_ready(traj)
    traj_s = time.perf_counter() - t0
    assert abs(float(traj.t[-1]) - DURATION) < 1e-3 and traj.qa.dtype == jnp.dtype(dtype)

    scenario = sim.sim1()
    key = jax.random.PRNGKey(0)
    compiled, compile_s = compile_timed(sim.simulate, scenario, traj, key)
    timing = {"compile_s": compile_s, **time_runs(compiled, scenario, traj, key, repeats=REPEATS)}
    log = compiled(scenario, traj, key)
    err = np.linalg.norm(np.asarray(log.tcp - log.tcp_ref, dtype=np.float64), axis=1)
    mask = np.asarray(log.eval_mask)
    n = int(traj.t.shape[0])
    return {
        "dtype": dtype,
        "cores": len(os.sched_getaffinity(0)),
        "samples": n,
        "trajectory_s": traj_s,
        **timing,
        "median_ms": 1e3 * timing["median_s"],
        "min_ms": 1e3 * timing["min_s"],
        "cpu_ms": 1e3 * timing["cpu_median_s"],
        "realtime_factor_cpu": DURATION / timing["cpu_median_s"],
        "realtime_factor": DURATION / timing["median_s"],
        "us_per_sample": 1e6 * timing["median_s"] / n,
        "rms_tcp_error_mm": 1e3 * float(np.sqrt(np.mean(err[mask] ** 2))),
        "finite": bool(np.all(np.isfinite(np.asarray(log.x)))),
        "machine": machine_info(),
    }


def main() -> None:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _util import write_results

    rows = []
    for dtype in ("float64", "float32"):
        for pin in (False, True):
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", dtype]
            cmd += ["--pin"] if pin else []
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            print(
                f"{dtype} {row['cores']:>2} core(s): compile {row['compile_s']:.2f} s, "
                f"run {row['median_s'] * 1e3:.1f} ms (x{row['realtime_factor']:.1f} real time)",
                flush=True,
            )
            rows.append(row)
    machine = rows[0].pop("machine")
    for r in rows[1:]:
        r.pop("machine")
    notes = (
        f"10 s of SIM1 at Ts = {TS * 1e3:g} ms ({rows[0]['samples']} samples, RK4 with 4 "
        f"sub-steps), default path at {SPEED} m/s.  *compile*: trace + lower + compile of "
        "`jax.jit(simulate)`; *run*: median of "
        f"{REPEATS} runs after a warm-up (*best*: the fastest); *x real time* = 10 s / run; "
        "*CPU*: median CPU time of the process per run (all threads), the better figure when "
        "other work shares the machine (see the load average below).  *trajectory*: "
        "`make_trajectory` including its own compilation.  One-core rows pinned with "
        "`os.sched_setaffinity(0, {0})` before JAX starts.  Target: > 20x real time on one core."
    )
    js, md = write_results(
        "simulate",
        rows,
        title="Closed-loop simulation, 10 s at Ts = 0.5 ms",
        columns=[
            ("dtype", "dtype", "{}"),
            ("cores", "cores", "{}"),
            ("compile_s", "compile [s]", "{:.2f}"),
            ("median_ms", "run [ms]", "{:.1f}"),
            ("min_ms", "best [ms]", "{:.1f}"),
            ("cpu_ms", "CPU [ms]", "{:.1f}"),
            ("realtime_factor", "x real time", "{:.0f}"),
            ("realtime_factor_cpu", "x real time (CPU)", "{:.0f}"),
            ("us_per_sample", "µs / sample", "{:.2f}"),
            ("trajectory_s", "trajectory [s]", "{:.2f}"),
            ("rms_tcp_error_mm", "RMS TCP error [mm]", "{:.4f}"),
        ],
        machine=machine,
        notes=notes,
    )
    print(f"wrote {js} and {md}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", choices=["float64", "float32"], help=argparse.SUPPRESS)
    ap.add_argument("--pin", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(a.worker, a.pin)))
    else:
        main()
