"""Benchmark: 256 SIM1 Monte Carlo runs (closed-loop simulation + EKF on model 1) with
``jf.monte_carlo`` on 1 and on 2 host devices of this machine.

Each run draws its noise from its own PRNG key, simulates SIM1 along the short test path
(``observer_path("tiny")``, 3953 samples at 0.5 ms), runs the EKF on model 1 and returns the
TCP RMSE.  The device count is fixed when JAX starts (``XLA_FLAGS=
--xla_force_host_platform_device_count=N``), so each configuration runs in its own Python
process; this script starts them one after the other and writes one table.  Per
configuration: compile first (the first call), then the median of ``REPEATS`` calls, each
ended by ``block_until_ready``; the CPU time of the process over the same calls (all threads)
divided by the wall time says how many cores it really kept busy.  Memory per chunk: XLA's
buffer sizes of the compiled per-device program (arguments, outputs, temporaries).

Rows: the plain ``jax.jit(jax.vmap(run))`` on one device (what a study did before), then
``monte_carlo`` on 1 and 2 devices (all 256 in one chunk, and in chunks of 64), and the form a
new user tries first, ``jax.jit(jax.vmap(run))`` with ``NamedSharding`` in/out shardings
over the 2 devices, on ``NAIVE_RUNS`` runs only (it is slow; the results file says why).

    python benchmarks/montecarlo.py        # writes benchmarks/results/montecarlo.{json,md}
    MONTECARLO_QUICK=1 python benchmarks/montecarlo.py   # 8 runs: does the script work
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

RUNS = 256
CHUNK = 64
NAIVE_RUNS = 16
REPEATS = 5
if os.environ.get("MONTECARLO_QUICK") == "1":  # a check that the script runs, not a result
    RUNS, CHUNK, NAIVE_RUNS, REPEATS = 8, 4, 2, 1


def _setup():
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import jaxfusion as jf
    from jaxfusion import sim
    from jaxfusion.models import model_data, nonlinear, tcp_from_states
    from jaxfusion.studies.sizes import observer_path

    sc = sim.sim1()
    traj = sim.make_trajectory(sc.nominal, sc.Ts, observer_path("tiny"))
    model = nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0])

    def run(key):
        log = sim.simulate(sc, traj, key)
        ys, us = model_data("nonlinear", sc.nominal, sc.Ts, log)
        p = tcp_from_states(sc.nominal, jf.ekf(model, ys, us).filtered_means)
        return jnp.sqrt(jnp.mean(jnp.sum((p - log.tcp) ** 2, axis=1)))

    return run, int(traj.t.shape[0])


def _timed(call, repeats):
    import jax

    t0 = time.perf_counter()
    first = jax.block_until_ready(call())
    compile_s = time.perf_counter() - t0
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(call())
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return first, {
        "first_call_s": compile_s,
        "median_s": statistics.median(wall),
        "min_s": min(wall),
        "runs_s": wall,
        "cores_busy": sum(cpu) / sum(wall),
    }


def _memory(run, keys, mesh):
    """XLA's buffer sizes [MiB] of the per-device program for the chunk ``keys``."""
    from jaxfusion._monte_carlo import _mapped

    m = _mapped.lower(run, keys, mesh).compile().compiled.memory_analysis()
    if m is None:
        return {}
    mib = 1 / 2**20
    return {
        "arg_MiB": m.argument_size_in_bytes * mib,
        "out_MiB": m.output_size_in_bytes * mib,
        "temp_MiB": m.temp_size_in_bytes * mib,
    }


def worker(devices: int, mode: str) -> list[dict]:
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import jaxfusion as jf

    run, samples = _setup()
    assert jax.device_count() == devices, jax.devices()
    rows = []
    if mode == "naive":
        keys = jax.random.split(jax.random.PRNGKey(0), NAIVE_RUNS)
        mesh = Mesh(np.array(jax.devices()), ("runs",))
        sh = NamedSharding(mesh, PartitionSpec("runs"))
        f = jax.jit(jax.vmap(run), in_shardings=sh, out_shardings=sh)
        k = jax.device_put(keys, sh)
        hlo = f.lower(k).compile().as_text()
        _, t = _timed(lambda: f(k), 1)
        n = hlo.count("all-reduce(")
        rows.append({"config": "jit + NamedSharding", "devices": devices, "runs": NAIVE_RUNS,
                     "chunk": NAIVE_RUNS, "all_reduces": n, **t})  # fmt: skip
        return _per_run(rows, samples)
    keys = jax.random.split(jax.random.PRNGKey(0), RUNS)
    mesh = Mesh(np.array(jax.devices()), ("runs",))
    if devices == 1:
        f = jax.jit(jax.vmap(run))
        ref, t = _timed(lambda: f(keys), REPEATS)
        rows.append({"config": "jit(vmap)", "devices": 1, "runs": RUNS, "chunk": RUNS, **t})
    for chunk in (None, CHUNK):
        out, t = _timed(lambda c=chunk: jf.monte_carlo(run, keys, batch_size=c), REPEATS)
        size = RUNS if chunk is None else chunk
        rows.append({"config": "monte_carlo", "devices": devices, "runs": RUNS, "chunk": size,
                     **t, **_memory(run, keys[:size], mesh)})  # fmt: skip
    rows[-1]["max_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    # the values, to check across processes that every configuration computed the same
    rows[0]["rmse_mm"] = (1e3 * np.asarray(out)).tolist()
    return _per_run(rows, samples)


def _per_run(rows, samples):
    for r in rows:
        r["samples"] = samples
        r["ms_per_run"] = 1e3 * r["median_s"] / r["runs"]
    return rows


def main() -> None:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _util import machine_info, write_results

    rows = []
    for devices, mode in ((1, "mc"), (2, "mc"), (2, "naive")):
        env = dict(os.environ)
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
        ).strip()
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", str(devices), mode]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
        got = json.loads(out.strip().splitlines()[-1])
        for r in got:
            line = f"{r['config']:>20} on {r['devices']} device(s), chunk {r['chunk']:>3}: "
            print(f"{line}{r['ms_per_run']:.2f} ms/run, {r['cores_busy']:.2f} cores", flush=True)
        rows += got
    values = [r.pop("rmse_mm") for r in rows if "rmse_mm" in r]
    import numpy as np

    agree = max(float(np.max(np.abs(np.subtract(v, values[0])))) for v in values)
    base = next(r for r in rows if r["config"] == "jit(vmap)")
    for r in rows:
        r["speedup"] = base["ms_per_run"] / r["ms_per_run"]
    one = next(r for r in rows if r["config"] == "monte_carlo" and r["devices"] == 1)
    two = next(r for r in rows if r["config"] == "monte_carlo" and r["devices"] == 2)
    machine = machine_info()
    notes = (
        f"{RUNS} SIM1 runs (simulate + EKF on model 1, {base['samples']} samples each), "
        f"float64.  *run*: median of {REPEATS} calls after the first (which compiles); "
        "*cores*: CPU time of the process (all threads) / wall time over those calls; "
        "*speedup*: per run, against `jit(vmap)` on one device; memory: XLA's buffers of the "
        "per-device program for one chunk (*args*, *out*, *temp*), and the process's peak "
        f"RSS.  The `jit + NamedSharding` row runs {NAIVE_RUNS} runs once.\n\n"
        "2 devices against 1 (`monte_carlo`, one chunk): "
        f"**{one['median_s'] / two['median_s']:.2f}x**; the runs' values agree across all "
        f"rows to {agree:.1e} mm.\n\n"
        "See the section *Monte Carlo over devices* of docs/performance.md for why the "
        "`NamedSharding` form is slow and what 4 and 8 devices should give."
    )
    js, md = write_results(
        "montecarlo",
        rows,
        title=f"Monte Carlo: {RUNS} SIM1 runs on 1 and 2 host devices",
        columns=[
            ("config", "form", "{}"),
            ("devices", "devices", "{}"),
            ("runs", "runs", "{}"),
            ("chunk", "chunk", "{}"),
            ("first_call_s", "first call [s]", "{:.1f}"),
            ("median_s", "run [s]", "{:.3f}"),
            ("ms_per_run", "ms / run", "{:.2f}"),
            ("speedup", "speedup", "{:.2f}"),
            ("cores_busy", "cores", "{:.2f}"),
            ("all_reduces", "all-reduces", "{}"),
            ("arg_MiB", "args [MiB]", "{:.2f}"),
            ("out_MiB", "out [MiB]", "{:.3f}"),
            ("temp_MiB", "temp [MiB]", "{:.1f}"),
            ("max_rss_MiB", "peak RSS [MiB]", "{:.0f}"),
        ],
        machine=machine,
        notes=notes,
    )
    print(f"wrote {js} and {md}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(worker(int(a.worker[0]), a.worker[1])))
    else:
        main()
