# ruff: noqa: E402
"""Before/after timing of two checkouts of jaxfusion (the A/B behind the performance page's
"the reorganisation of issue 21 changed no speed").

    python benchmarks/_before_after.py OLD_CHECKOUT NEW_CHECKOUT [ROUNDS]

runs this file's measurement in a fresh process per checkout (``PYTHONPATH`` set to it),
alternately, ``ROUNDS`` times (default 2), each pinned to core 0, and prints one JSON line per
run: µs per step (best of 5; 3 for the particle filter) of the EKF and EKS on model 1 (SIM1
record), the particle filter on model 2 (2000 samples; bootstrap and EKF proposal at 100 and
1000 particles), the online EKF update (sync dispatch) and ``em_batch`` on model 1 (8 starts x
2 updates, 4000 samples, ms).  Without arguments (as ``make bench`` calls it) it does nothing.
Results of 2026-12-20: ``benchmarks/results/before_after_issue21.md``.
"""

import os
import subprocess
import sys

if __name__ == "__main__" and len(sys.argv) >= 3 and sys.argv[1] != "--measure":
    rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    for _ in range(rounds):
        for label, tree in (("before", sys.argv[1]), ("after", sys.argv[2])):
            env = {**os.environ, "PYTHONPATH": os.path.abspath(tree)}
            out = subprocess.run(
                [sys.executable, os.path.abspath(__file__), "--measure"],
                cwd=tree,
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            print(label, " ".join(out.stdout.split()))
    sys.exit(0)
if __name__ != "__main__" or sys.argv[1:2] != ["--measure"]:
    if __name__ == "__main__":
        print(__doc__)
    sys.exit(0)

import json  # noqa: E402
import time  # noqa: E402

os.sched_setaffinity(0, {0})
os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)
import jaxfusion as jf

sc = jf.sim.sim1()
traj = jf.sim.make_trajectory(sc.nominal, sc.Ts)
log = jf.sim.simulate(sc, traj, jax.random.PRNGKey(0))


def best(fn, n=5):
    jax.block_until_ready(fn())
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return min(ts)


out = {}
m1 = jf.models.nonlinear(sc.nominal, sc.Ts, qa0=traj.qa[0])
ys, us = jf.models.model_data("nonlinear", sc.nominal, sc.Ts, log)
N = ys.shape[0]
f = jax.jit(lambda y, u: jf.ekf(m1, y, u))
out["ekf model1"] = best(lambda: f(ys, us)) / N * 1e6
g = jax.jit(lambda y, u: jf.eks(m1, y, u))
out["eks model1"] = best(lambda: g(ys, us)) / N * 1e6
m2 = jf.models.linear_dynamics(sc.nominal, sc.Ts)
y2, u2 = jf.models.model_data("linear_dynamics", sc.nominal, sc.Ts, log)
y2, u2 = y2[:2000], u2[:2000]
key = jax.random.PRNGKey(1)
for prop in ("bootstrap", "ekf"):
    for n in (100, 1000):
        h = jax.jit(
            lambda y, u, n=n, prop=prop: jf.particle_filter(m2, y, u, key, n, proposal=prop)
        )
        out[f"pf {prop} {n}"] = best(lambda h=h: h(y2, u2), 3) / 2000 * 1e6
onl = jf.filters.ekf_online(m1, nu=2)
yn, un = np.asarray(ys[:2000]), np.asarray(us[:2000])
for k in range(50):
    onl.update(yn[k], un[k])
ts = []
for _ in range(5):
    t = time.perf_counter()
    for k in range(2000):
        onl.update(yn[k], un[k])
    ts.append((time.perf_counter() - t) / 2000 * 1e6)
out["online ekf update (sync)"] = min(ts)
print(json.dumps({k: round(v, 2) for k, v in out.items()}))
Q0s = jnp.stack([m1.Q * s for s in jnp.linspace(0.5, 2.0, 8)])
ys3, us3 = ys[:4000], us[:4000]


def eb():
    return jf.tuning.em_batch(m1, Q0s, ys3, us3, max_iter=2, gamma=0.0).Q


out2 = {"em_batch model1 8x2 (4000 samples) [ms]": best(eb, 3) * 1e3}
print(json.dumps({k: round(v, 2) for k, v in out2.items()}))
