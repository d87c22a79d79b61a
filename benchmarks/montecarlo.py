"""Benchmark: 256 SIM1 Monte Carlo runs (closed-loop simulation + EKF on model 1) with
``jf.monte_carlo`` on 1 and on 2 host devices of this machine, in one process.

Each run draws its noise from its own PRNG key, simulates SIM1 along the short test path
(``observer_path("tiny")``, 3953 samples at 0.5 ms), runs the EKF on model 1 and returns the
TCP RMSE.  The script asks XLA for 2 host devices before JAX starts
(``XLA_FLAGS=--xla_force_host_platform_device_count=2``); one device is
``monte_carlo(..., devices=1)`` in the same process (the same thread pools), so the
configurations are timed in turn, round after round, and a load that comes and goes on the
machine falls on all of them alike.  Per configuration: compile first (the first call), then
the median of ``REPEATS`` rounds, each call ended by ``block_until_ready``; the CPU time of
the process over its calls (all threads) divided by their wall time says how many cores it
really kept busy.  Memory per chunk: XLA's buffer sizes of the compiled per-device program
(outputs, temporaries) and the process's peak RSS.

Rows: the plain ``jax.jit(jax.vmap(run))`` on one device (what a study did before), then
``monte_carlo`` on 1 and 2 devices (all 256 in one chunk, and in chunks of 64), and the form a
new user tries first, ``jax.jit(jax.vmap(run))`` with ``NamedSharding`` in/out shardings
over the 2 devices, on ``NAIVE_RUNS`` runs, once (it is slow; docs/performance.md says why).

    python benchmarks/montecarlo.py        # writes benchmarks/results/montecarlo.{json,md}
    MONTECARLO_QUICK=1 python benchmarks/montecarlo.py   # 8 runs: does the script work
"""

from __future__ import annotations

import os
import resource
import statistics
import sys
import time

os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
).strip()

RUNS = 256
CHUNK = 64
NAIVE_RUNS = 16
REPEATS = 7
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


def _once(call):
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(call())
    return out, time.perf_counter() - t0, time.process_time() - c0


def _memory(run, keys, mesh):
    """XLA's buffer sizes [MiB] of the per-device program for the chunk ``keys``."""
    from jaxfusion._monte_carlo import _mapped

    m = _mapped.lower(run, keys, mesh).compile().compiled.memory_analysis()
    if m is None:
        return {}
    return {"out_MiB": m.output_size_in_bytes / 2**20, "temp_MiB": m.temp_size_in_bytes / 2**20}


def measure() -> tuple[list[dict], float]:
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import jaxfusion as jf

    run, samples = _setup()
    assert jax.device_count() == 2, jax.devices()
    keys = jax.random.split(jax.random.PRNGKey(0), RUNS)
    plain = jax.jit(jax.vmap(run))
    configs = [({"config": "jit(vmap)", "devices": 1, "chunk": RUNS}, lambda: plain(keys))]
    for d in (1, 2):
        for chunk in (RUNS, CHUNK):
            call = lambda d=d, c=chunk: jf.monte_carlo(run, keys, devices=d, batch_size=c)
            configs.append(({"config": "monte_carlo", "devices": d, "chunk": chunk}, call))
    rows, values = [], []
    for row, call in configs:  # the first call compiles
        out, wall, _ = _once(call)
        rows.append({**row, "runs": RUNS, "samples": samples, "first_call_s": wall,
                     "walls": [], "cpus": []})  # fmt: skip
        values.append(np.asarray(out))
    for _ in range(REPEATS):
        for row, (_, call) in zip(rows, configs, strict=True):
            _, wall, cpu = _once(call)
            row["walls"].append(wall)
            row["cpus"].append(cpu)
    for row in rows:
        row["median_s"] = statistics.median(row["walls"])
        row["min_s"] = min(row["walls"])
        row["cores_busy"] = sum(row["cpus"]) / sum(row["walls"])
        if row["config"] == "monte_carlo":
            devs = jax.devices()[: row["devices"]]
            row.update(_memory(run, keys[: row["chunk"]], Mesh(np.array(devs), ("runs",))))
    agree = max(float(np.max(np.abs(v - values[0]))) for v in values)

    # the form a new user tries first: jit with NamedSharding in/out shardings
    nkeys = keys[:NAIVE_RUNS]
    sh = NamedSharding(Mesh(np.array(jax.devices()), ("runs",)), PartitionSpec("runs"))
    naive = jax.jit(jax.vmap(run), in_shardings=sh, out_shardings=sh)
    k = jax.device_put(nkeys, sh)
    hlo = naive.lower(k).compile().as_text()
    _, first, _ = _once(lambda: naive(k))
    _, wall, cpu = _once(lambda: naive(k))
    rows.append({"config": "jit + NamedSharding", "devices": 2, "chunk": NAIVE_RUNS,
                 "runs": NAIVE_RUNS, "samples": samples, "first_call_s": first, "median_s": wall,
                 "min_s": wall, "cores_busy": cpu / wall,
                 "all_reduces": hlo.count("all-reduce(")})  # fmt: skip
    rows[-2]["max_rss_MiB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    for row in rows:
        row["ms_per_run"] = 1e3 * row["median_s"] / row["runs"]
    return rows, agree


def _notes(rows: list[dict], agree: float) -> str:
    base = rows[0]
    one = next(r for r in rows if r["config"] == "monte_carlo" and r["devices"] == 1)
    two = next(r for r in rows if r["config"] == "monte_carlo" and r["devices"] == 2)
    u = max(one["cores_busy"], 1.0)  # a device given a core of its own keeps at least it busy

    def law(d, c):
        return min(d * u, c) / u

    return (
        f"{RUNS} SIM1 runs (simulate + EKF on model 1, {base['samples']} samples each), "
        f"float64, one process with 2 host devices.  *run*: median over {REPEATS} rounds in "
        "which every configuration runs once, after a first call that compiles; *cores*: CPU "
        "time of the process (all threads) / wall time over its calls; *speedup*: per run, "
        "against `jit(vmap)` on one device; *out*, *temp*: XLA's buffers of the per-device "
        "program for one chunk; peak RSS of the process.  The `jit + NamedSharding` row runs "
        f"{NAIVE_RUNS} runs once.\n\n"
        "2 devices against 1 (`monte_carlo`, one chunk): "
        f"**{one['median_s'] / two['median_s']:.2f}x**, {two['cores_busy']:.2f} cores busy "
        f"against {one['cores_busy']:.2f}; the runs' values agree across the `jit(vmap)` and "
        f"`monte_carlo` rows to {agree:.1e} m.\n\n"
        "Scaling: the runs are independent, so `D` devices on `C` cores give at most "
        f"`min(D u, C) / u`, with `u` = {u:.2f} the cores one device kept busy in this run "
        "(XLA:CPU runs a loop body's independent kernels concurrently; ~1.3 in issue 26): "
        f"{law(2, 2):.2f}x for 2 devices on 2 cores, {law(4, 4):.1f}x and {law(8, 8):.1f}x "
        "for 4 and 8 devices on 4 and 8 cores, less where the cores share memory bandwidth; "
        "on GPUs ~`D` while each device's share fills it.  docs/performance.md (*Monte Carlo "
        "over devices*) says why the `NamedSharding` form is slow and what limits the scaling."
    )


COLUMNS = [
    ("config", "form", "{}"),
    ("devices", "devices", "{}"),
    ("runs", "runs", "{}"),
    ("chunk", "chunk", "{}"),
    ("first_call_s", "first call [s]", "{:.1f}"),
    ("median_s", "run [s]", "{:.3f}"),
    ("min_s", "best [s]", "{:.3f}"),
    ("ms_per_run", "ms / run", "{:.2f}"),
    ("speedup", "speedup", "{:.2f}"),
    ("cores_busy", "cores", "{:.2f}"),
    ("all_reduces", "all-reduces", "{}"),
    ("out_MiB", "out [MiB]", "{:.3f}"),
    ("temp_MiB", "temp [MiB]", "{:.1f}"),
    ("max_rss_MiB", "peak RSS [MiB]", "{:.0f}"),
]


def main() -> None:
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _util import machine_info, write_results

    machine = machine_info()
    rows, agree = measure()
    base = rows[0]
    for r in rows:
        r["speedup"] = base["ms_per_run"] / r["ms_per_run"]
        line = f"{r['config']:>20} on {r['devices']} device(s), chunk {r['chunk']:>3}: "
        print(f"{line}{r['ms_per_run']:.2f} ms/run, {r['cores_busy']:.2f} cores", flush=True)
    js, md = write_results(
        "montecarlo",
        rows,
        title=f"Monte Carlo: {RUNS} SIM1 runs on 1 and 2 host devices",
        columns=COLUMNS,
        machine=machine,
        notes=_notes(rows, agree),
    )
    print(f"wrote {js} and {md}")


if __name__ == "__main__":
    main()
