"""Benchmark: the particle filter under ``vmap`` over Monte Carlo keys, one core.

``jax.vmap(lambda k: jf.particle_filter(model2, ys, us, k, n, ...))(keys)`` on a CPU runs the
keys one at a time through the single-run program (``jaxfusion._batching.one_at_a_time``: a
``lax.map``).  The peer, in the same run: the batched program that plain ``vmap`` makes of
the same filter (what the library did before; obtained here by switching ``one_at_a_time``
off), and, as the reference, the single-run program called once per key from Python.

Method: model 2 (SIM1 record, default path, first ``SAMPLES`` samples), float64, ``KEYS``
keys, proposals bootstrap / EKF at the mean / EKF at every particle, 100 and 1000 particles;
one process pinned to one core, XLA single-threaded; every program compiled first, then timed
in ``ROUNDS`` interleaved rounds (each configuration once per round, in turn; each row keeps
its best round by CPU time: the machine's load comes in phases).  Reported: CPU time per
run-step (µs) = time of the batch / (keys x samples).  Checked: the vmapped runs equal the
single calls key by key.

    python benchmarks/pf_vmap.py        # writes benchmarks/results/pf_vmap.{json,md}
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _util import machine_info, one_core, time_runs, write_results  # noqa: E402

one_core()  # before NumPy and JAX start their thread pools

import argparse  # noqa: E402

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxfusion as jf  # noqa: E402
from jaxfusion.filters._particle import _policy  # noqa: E402

TS = 5e-4
PROPOSALS = {
    "bootstrap": {"proposal": "bootstrap"},
    "EKF proposal at the mean": {"proposal": "ekf", "linearise_at": "mean"},
    "EKF proposal at every particle": {"proposal": "ekf", "linearise_at": "particles"},
}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keys", type=int, default=16)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    machine = machine_info()

    robot = jf.robot.TwoLinkFlexible()
    traj = jf.sim.make_trajectory(robot, TS, jf.sim.default_path())
    log = jf.sim.simulate_jit(jf.sim.sim1(), traj, jax.random.PRNGKey(0))
    model = jf.models.linear_dynamics(robot, TS, qa0=traj.qa[0])
    ys = jnp.asarray(log.y[: args.samples])
    us = jnp.zeros((args.samples, 2))
    keys = jax.random.split(jax.random.key(0), args.keys)

    def filt(n, kw):
        return lambda k: jf.particle_filter(model, ys, us, k, n, **kw)

    def once_per_key(compiled):
        return lambda ks: [compiled(k) for k in ks]

    jobs = []  # (row, call of the keys)
    singles = {}  # (n, proposal) -> the single runs' means, key by key
    for n in args.sizes:
        for label, kw in PROPOSALS.items():
            base = {"proposal": label, "particles": n, "keys": args.keys}
            single = jax.jit(filt(n, kw)).lower(keys[0]).compile()
            mapped = jax.jit(jax.vmap(filt(n, kw))).lower(keys).compile()
            singles[n, label] = [np.asarray(single(k).means) for k in keys]
            got = np.asarray(mapped(keys).means)
            equal = all(np.array_equal(g, m) for g, m in zip(got, singles[n, label], strict=True))
            program = "vmap: one run at a time (library)"
            jobs.append(({**base, "program": program, "equals_single": equal}, mapped))
            program = "single run, once per key (reference)"
            jobs.append(({**base, "program": program}, once_per_key(single)))
    # the peer: plain vmap's batched program of the same filter (one_at_a_time switched off)
    original = _policy.one_at_a_time
    _policy.one_at_a_time = lambda fn: fn
    jax.clear_caches()
    try:
        for n in args.sizes:
            for label, kw in PROPOSALS.items():
                batched = jax.jit(jax.vmap(filt(n, kw))).lower(keys).compile()
                diff = np.max(np.abs(np.asarray(batched(keys).means) - singles[n, label]))
                row = {"proposal": label, "particles": n, "keys": args.keys}
                row.update(program="vmap: batched program (peer)", max_abs_diff_means=float(diff))
                jobs.append((row, batched))
    finally:
        _policy.one_at_a_time = original
        jax.clear_caches()

    best = [None] * len(jobs)
    for r in range(args.rounds):
        for i, (row, call) in enumerate(jobs):
            t = time_runs(call, keys, repeats=3)
            us_step = 1e6 * t["cpu_min_s"] / (args.keys * args.samples)
            best[i] = us_step if best[i] is None else min(best[i], us_step)
            print(
                f"round {r + 1}: {row['proposal']:32s} n={row['particles']:5d} "
                f"{row['program']:40s} {us_step:8.1f} µs per run-step"
            )
    rows = [{**row, "cpu_us_per_run_step": t} for (row, _), t in zip(jobs, best, strict=True)]
    peer = {
        (r["proposal"], r["particles"]): r["cpu_us_per_run_step"]
        for r in rows
        if r["program"].startswith("vmap: batched")
    }
    for row in rows:  # speed-up of the library's vmap over the batched program
        if row["program"].startswith("vmap: one"):
            batched_us = peer[row["proposal"], row["particles"]]
            row["speedup_vs_batched"] = batched_us / row["cpu_us_per_run_step"]
    rows.sort(key=lambda r: (r["particles"], list(PROPOSALS).index(r["proposal"]), r["program"]))

    notes = f"""
`jax.vmap` of `particle_filter` over {args.keys} keys on model 2 (SIM1 record, first
{args.samples} samples, float64), one core, XLA single-threaded; CPU time per run-step, each
row its best of {args.rounds} interleaved rounds (3 timed calls each, after compilation).
"one run at a time" is what the library does under `vmap` on a CPU
(`jaxfusion._batching.one_at_a_time`: a `lax.map` over the batch whose body is the single-run
program, one kernel at these sizes where the single run is); "batched program" is plain
`vmap`'s batched program of the same filter (the peer; the library's behaviour before);
"single run" calls the single-run program once per key from Python.  The vmapped runs equal
the single calls key by key (column "= single"); the batched program differs in rounding
("max |diff|" of the means, all keys).  On GPUs `vmap` still batches.
"""
    write_results(
        "pf_vmap",
        rows,
        title="Particle filter under vmap over keys: µs per run-step, one core",
        columns=[
            ("proposal", "proposal", "{}"),
            ("particles", "particles", "{}"),
            ("program", "program", "{}"),
            ("cpu_us_per_run_step", "CPU [µs / run-step]", "{:.1f}"),
            ("speedup_vs_batched", "× faster than batched", "{:.2f}"),
            ("equals_single", "= single", "{}"),
            ("max_abs_diff_means", "max |diff| vs single", "{:.1e}"),
        ],
        machine=machine,
        notes=notes,
    )


if __name__ == "__main__":
    main()
