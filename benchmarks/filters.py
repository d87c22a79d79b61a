"""Benchmark: EKF and EKF+EKS on estimation model 1 against dynamax, the online step's latency
and ``vmap`` throughput (issue 3).

Data: a SIM1 record of N = 20 000 samples (10 s at Ts = 0.5 ms; the default path at 0.35 m/s),
float64.  Model: ``jaxfusion.models.nonlinear(robot, 5e-4)`` (8 states, 4 measurements).

Rows, each timed after compilation (``block_until_ready``, median of ``REPEATS`` runs):

- *jaxfusion, model 1*: the library's model 1, with its structure-aware Jacobians and the
  state-dependent noise map ``G(x)``;
- *jaxfusion, plain f/h* and *dynamax*: the same plain-JAX ``f``/``h``
  (``benchmarks/_model1_plain.py``, checked here against model 1) with Jacobians by
  ``jax.jacfwd``, and the constant process covariance ``Qx = G(m0) Q G(m0)^T`` (dynamax has no
  state-dependent noise map).  dynamax runs in its own virtual environment (``.venv-ref``,
  it pins its own jax) in a subprocess that returns JSON;
- *online*: ``ekf_online(model).update(y, u)`` called from Python, NumPy in and out, per call
  (min over blocks of 200 calls); with JAX's default asynchronous CPU dispatch and with
  ``jax_cpu_enable_async_dispatch = False`` (a per-process setting, made before JAX starts);
  and with the default dispatch in a worker left free to use both cores (``--unpinned``: the
  latency a robot-loop process with a spare core sees, judged on wall time);
- *vmap*: ``jax.vmap`` of ``ekf`` over 1000 Monte Carlo noise realisations of a 200-sample
  stretch, per run-step.

Every worker process (both peers) is pinned to one core with single-threaded XLA and BLAS
(``_util.one_core``: XLA:CPU's concurrent execution of a loop body's tiny kernels costs more
than it gains); ``--all-cores`` leaves them unpinned and writes ``filters_all_cores.*``.
The machine is shared (see the load average): the minimum CPU times are the headline
figures, and every worker runs ``ROUNDS`` times, the workers in turn, each row keeping its
best round (``_best_of``), so that both peers see the same phases of the machine's load.

    python benchmarks/filters.py        # writes benchmarks/results/filters.{json,md}
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
REF_PY = os.path.join(ROOT, ".venv-ref", "bin", "python")
TS = 5e-4
N = 20_000
REPEATS = 7
ROUNDS = 3  # alternating rounds of all workers (see _best_of)
VMAP_RUNS, VMAP_N = 1000, 200
ONLINE_CALLS, ONLINE_BLOCKS = 200, 25
TARGETS = {"speedup": 3.0, "online_us": 30.0, "vmap_us": 1.0}


# ---------------------------------------------------------------------------------------
# Data (main process): the SIM1 record and the model's matrices, shared through an .npz
# ---------------------------------------------------------------------------------------
def make_data(path: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxfusion import models, robot, sim
    from jaxfusion.sim.trajectory import move_schedule

    rb = robot.TwoLinkFlexible()
    p = sim.default_path()._replace(speed=0.35)
    starts, durs, _ = move_schedule(p)
    p = p._replace(t_after=10.0 - float(starts[-1] + durs[-1]))
    traj = sim.make_trajectory(rb, TS, p)
    log = sim.simulate_jit(sim.sim1(), traj, jax.random.PRNGKey(0))
    m1 = models.nonlinear(rb, TS, qa0=traj.qa[0])
    G0 = m1.G(m1.m0)
    rng = np.random.default_rng(1)
    ys = np.asarray(log.y[:N])
    e = rng.standard_normal((VMAP_RUNS, VMAP_N, 4)) * np.sqrt(np.diag(np.asarray(m1.R)))
    np.savez(
        path,
        y=ys,
        u=np.asarray(log.u[:N]),
        x=np.asarray(log.x[:N]),
        qa0=np.asarray(traj.qa[0]),
        m0=np.asarray(m1.m0),
        P0=np.asarray(m1.P0),
        Q=np.asarray(m1.Q),
        R=np.asarray(m1.R),
        Qx=np.asarray(G0 @ m1.Q @ G0.T),
        ys_mc=ys[None, :VMAP_N] + e,  # Monte Carlo: new measurement noise on one stretch
    )


def _timing(compiled, *args) -> dict:
    """``_util.time_runs`` (median wall and CPU time of ``REPEATS`` runs after a warm-up) plus
    the minimum CPU time: on a loaded machine the least disturbed run, the headline figure."""
    import jax

    sys.path.insert(0, HERE)
    from _util import time_runs

    t = time_runs(compiled, *args, repeats=REPEATS)
    cpu = []
    for _ in range(REPEATS):
        c0 = time.process_time()
        jax.block_until_ready(compiled(*args))
        cpu.append(time.process_time() - c0)
    return {**t, "cpu_min_s": min(cpu)}


def _per_step(t: dict, n: int) -> dict:
    return {
        "us_per_step": 1e6 * t["median_s"] / n,
        "us_per_step_min": 1e6 * t["min_s"] / n,
        "us_per_step_cpu": 1e6 * t["cpu_median_s"] / n,
        "us_per_step_cpu_min": 1e6 * t["cpu_min_s"] / n,
    }


# ---------------------------------------------------------------------------------------
# Workers (each its own process)
# ---------------------------------------------------------------------------------------
def worker_dynamax(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from dynamax.nonlinear_gaussian_ssm import (
        ParamsNLGSSM,
        extended_kalman_filter,
        extended_kalman_smoother,
    )

    sys.path.insert(0, HERE)
    import _model1_plain as P
    from _util import compile_timed

    d = np.load(data)
    a = {k: jnp.asarray(d[k]) for k in ("m0", "P0", "Qx", "R")}
    p = ParamsNLGSSM(a["m0"], a["P0"], P.f, a["Qx"], P.h, a["R"])
    ys, us = jnp.asarray(d["y"]), jnp.asarray(d["u"])
    # dynamax predicts x_{t+1} with inputs[t+1]; jaxfusion (DESIGN §7) with u_t: shift by one
    # (h ignores u), so both filter the same model.
    us_dx = jnp.concatenate([us[:1], us[:-1]])
    ekf_fn = lambda ys, us: extended_kalman_filter(p, ys, inputs=us).filtered_means
    eks_fn = lambda ys, us: extended_kalman_smoother(p, ys, inputs=us).smoothed_means
    rows = {}
    for name, fn in (("ekf", ekf_fn), ("eks", eks_fn)):
        c, comp = compile_timed(fn, ys, us_dx)
        rows[name] = {"compile_s": comp, **_per_step(_timing(c, ys, us_dx), N)}
    ys_mc = jnp.asarray(d["ys_mc"])
    us_mc = us_dx[:VMAP_N]
    c, comp = compile_timed(jax.vmap(lambda y: ekf_fn(y, us_mc)), ys_mc)
    t = _timing(c, ys_mc)
    rows["vmap"] = {"compile_s": comp, **_per_step(t, VMAP_RUNS * VMAP_N)}
    means = np.asarray(jax.jit(ekf_fn)(ys, us_dx))
    return {"rows": rows, "filtered_means": means.tolist(), "jax": jax.__version__}


def worker_jaxfusion(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, HERE)
    import _model1_plain as P
    from _util import compile_timed, machine_info

    import jaxfusion as jf

    d = np.load(data)
    ys, us = jnp.asarray(d["y"]), jnp.asarray(d["u"])
    m1 = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), TS, qa0=d["qa0"])
    plain = jf.NonlinearGaussianSSM(P.f, P.h, d["Qx"], d["R"], d["m0"], d["P0"])

    # The plain model is model 1: compare values and Jacobians at the record's states.
    core = m1.f.model
    check = jax.jit(
        jax.vmap(
            lambda x, u: (
                (core.f(x, u), P.f(x, u)),
                (core.h(x, u), P.h(x, u)),
                (jax.jacfwd(core.f)(x, u), jax.jacfwd(P.f)(x, u)),
                (jax.jacfwd(core.h)(x, u), jax.jacfwd(P.h)(x, u)),
                (m1.f.value_and_jacobian(x, u)[1], jax.jacfwd(core.f)(x, u)),
                (m1.h.value_and_jacobian(x, u)[1], jax.jacfwd(core.h)(x, u)),
            )
        )
    )
    fr = jf.ekf(m1, ys, us)
    xs = fr.filtered_means[::50]
    rel = [float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))) for a, b in check(xs, us[::50])]
    checks = {
        "plain_vs_model1_f": rel[0],
        "plain_vs_model1_h": rel[1],
        "plain_vs_model1_F": rel[2],
        "plain_vs_model1_H": rel[3],
        "structured_vs_jacfwd_F": rel[4],
        "structured_vs_jacfwd_H": rel[5],
    }

    rows = {}
    for label, model in (("model1", m1), ("plain", plain)):
        for name, fn in (
            ("ekf", lambda ys, us, m=model: jf.ekf(m, ys, us).filtered_means),
            ("eks", lambda ys, us, m=model: jf.eks(m, ys, us).smoothed_means),
        ):
            c, comp = compile_timed(fn, ys, us)
            rows[f"{label}_{name}"] = {"compile_s": comp, **_per_step(_timing(c, ys, us), N)}
    plain_means = np.asarray(jax.jit(lambda ys, us: jf.ekf(plain, ys, us).filtered_means)(ys, us))

    ys_mc = jnp.asarray(d["ys_mc"])
    us_mc = us[:VMAP_N]
    means = {}
    for label, model, dt in (
        ("model1", m1, jnp.float64),
        ("plain", plain, jnp.float64),
        ("model1_f32", m1.astype(jnp.float32), jnp.float32),  # the model's dtype: float32
    ):
        y_mc, u_mc = ys_mc.astype(dt), us_mc.astype(dt)
        fn = jax.vmap(lambda y, m=model, u=u_mc: jf.ekf(m, y, u).filtered_means)
        c, comp = compile_timed(fn, y_mc)
        rows[f"{label}_vmap"] = {
            "compile_s": comp,
            **_per_step(_timing(c, y_mc), VMAP_RUNS * VMAP_N),
        }
        means[label] = np.asarray(c(y_mc), np.float64)
    # float32 against float64: RMS difference of the filtered means over the runs, per state,
    # as a fraction of float64's RMS error against the true states (the largest over states)
    x_mc = np.asarray(d["x"][:VMAP_N])
    err = np.sqrt(np.mean((means["model1"] - x_mc) ** 2, axis=(0, 1)))
    diff = np.sqrt(np.mean((means["model1_f32"] - means["model1"]) ** 2, axis=(0, 1)))
    checks["vmap_float32_vs_float64_rms_diff_over_error"] = float(np.max(diff / err))
    return {
        "rows": rows,
        "checks": checks,
        "plain_filtered_means": plain_means.tolist(),
        "machine": machine_info(),
    }


def worker_online(data: str, sync: bool) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    if sync:
        jax.config.update("jax_cpu_enable_async_dispatch", False)  # before the backend starts
    import numpy as np

    import jaxfusion as jf

    d = np.load(data)
    n = ONLINE_CALLS * ONLINE_BLOCKS
    ys, us = np.array(d["y"][:n]), np.array(d["u"][:n])
    m1 = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), TS, qa0=d["qa0"])
    t0 = time.perf_counter()
    filt = jf.filters.ekf_online(m1, nu=2)
    compile_s = time.perf_counter() - t0
    ref = np.asarray(jf.ekf(m1, ys, us).filtered_means)
    xs = np.stack([filt.update(ys[k], us[k]) for k in range(n)])  # also the warm-up
    err = float(np.abs(xs - ref).max())
    wall, cpu = [], []
    for _rep in range(2):
        filt.reset()
        for b in range(ONLINE_BLOCKS):
            k0 = b * ONLINE_CALLS
            t, c = time.perf_counter(), time.process_time()
            for k in range(k0, k0 + ONLINE_CALLS):
                filt.update(ys[k], us[k])
            wall.append((time.perf_counter() - t) / ONLINE_CALLS)
            cpu.append((time.process_time() - c) / ONLINE_CALLS)
    return {
        "compile_s": compile_s,
        "us_per_call": 1e6 * float(np.median(wall)),
        "us_per_call_min": 1e6 * min(wall),
        "us_per_call_cpu": 1e6 * float(np.median(cpu)),
        "us_per_call_cpu_min": 1e6 * min(cpu),
        "us_per_step_cpu_min": 1e6 * min(cpu),
        "max_abs_diff_vs_ekf": err,
    }


# ---------------------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------------------
ALL_CORES = "--all-cores" in sys.argv


def _run(python: str, *args: str) -> dict:
    cmd = [python, os.path.abspath(__file__), *args] + (["--all-cores"] if ALL_CORES else [])
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


def _best_of(results: list[dict], key=None) -> dict:
    """Merge one worker's results over the alternating rounds: each timed row (a dict with
    ``us_per_step_cpu_min`` or ``us_per_call_cpu_min``, at the top or under ``rows``) is the
    round where its minimum CPU time (or ``key(row)``) was least; everything else is the first
    round's.  Every worker runs once per round, in turn, so peers see the same phases of a
    shared machine."""
    if key is None:
        key = lambda r: r.get("us_per_step_cpu_min", r.get("us_per_call_cpu_min"))  # noqa: E731
    out = dict(results[0])
    if "rows" in out:
        out["rows"] = {
            name: min((res["rows"][name] for res in results), key=key) for name in out["rows"]
        }
    elif key(out) is not None:
        out = min(results, key=key)
    return out


def main() -> None:
    sys.path.insert(0, HERE)
    import numpy as np
    from _util import write_results

    if not os.path.exists(REF_PY):
        sys.exit(f"dynamax's environment is missing: run `make -C {ROOT} .venv-ref/.installed`")
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "sim1.npz")
        make_data(data)
        x_true = np.load(data)["x"]
        print("data ready", flush=True)
        runs = {"jx": [], "dx": [], "on_async": [], "on_sync": [], "on_free": []}
        for r in range(ROUNDS):
            runs["jx"].append(_run(sys.executable, "--worker", "jaxfusion", "--data", data))
            runs["dx"].append(_run(REF_PY, "--worker", "dynamax", "--data", data))
            runs["on_async"].append(_run(sys.executable, "--worker", "online", "--data", data))
            runs["on_sync"].append(
                _run(sys.executable, "--worker", "online", "--sync", "--data", data)
            )
            runs["on_free"].append(
                _run(sys.executable, "--worker", "online", "--unpinned", "--data", data)
            )
            print(f"round {r + 1}/{ROUNDS} done", flush=True)
        jx, dx = _best_of(runs["jx"]), _best_of(runs["dx"])
        on_async, on_sync = _best_of(runs["on_async"]), _best_of(runs["on_sync"])
        on_free = _best_of(runs["on_free"], key=lambda r: r["us_per_call"])  # wall median

    a, b = np.asarray(jx.pop("plain_filtered_means")), np.asarray(dx.pop("filtered_means"))
    agree = float(np.abs(a - b)[100:].max())  # after the first, ill-conditioned updates
    agree_all = float(np.abs(a - b).max())
    rms = lambda m: float(np.sqrt(np.mean((m[:, 4:8] - x_true[:, 4:8]) ** 2)))
    J, D = jx["rows"], dx["rows"]
    key = "us_per_step_cpu_min"
    rows = []

    def add(what, impl, r, ref=None, target=None, **extra):
        row = {"what": what, "implementation": impl, **r, **extra}
        if ref is not None:
            row["speedup_vs_dynamax"] = ref[key] / r[key]
        if target is not None:
            row["target"], row["met"] = target
        rows.append(row)

    sp = TARGETS["speedup"]
    for name, label in (("ekf", "EKF"), ("eks", "EKF + EKS")):
        add(label, "dynamax 1.0.3 (plain f/h, jacfwd)", D[name])
        r1, rp = J[f"model1_{name}"], J[f"plain_{name}"]
        s1, spl = D[name][key] / r1[key], D[name][key] / rp[key]
        add(label, "jaxfusion, plain f/h (jacfwd)", rp, D[name],
            (f">= {sp:g}x dynamax", "yes" if spl >= sp else "no"))  # fmt: skip
        add(label, "jaxfusion, model 1 (structured)", r1, D[name],
            (f">= {sp:g}x dynamax", "yes" if s1 >= sp else "no"))  # fmt: skip

    def online_row(label, r, judged_on, target):
        rows.append({
            "what": "online step, NumPy in/out", "implementation": f"ekf_online, {label}",
            "us_per_step": r["us_per_call"], "us_per_step_min": r["us_per_call_min"],
            "us_per_step_cpu": r["us_per_call_cpu"], "compile_s": r["compile_s"],
            "us_per_step_cpu_min": r["us_per_call_cpu_min"], "target": target,
            "met": "yes" if r[judged_on] <= TARGETS["online_us"] else "no",
        })  # fmt: skip

    ot = TARGETS["online_us"]
    for label, r in (("async dispatch (default)", on_async), ("sync dispatch", on_sync)):
        online_row(label, r, "us_per_call_cpu_min", f"<= {ot:g} µs")
    # unpinned: latency = wall time (its CPU time also counts XLA's worker thread)
    online_row("async dispatch (default), unpinned: 2 cores (wall)", on_free, "us_per_call",
               f"<= {ot:g} µs (wall median)")  # fmt: skip
    vt = TARGETS["vmap_us"]
    add("vmap, 1000 runs x 200", "dynamax (plain f/h)", D["vmap"])
    for lab, impl in (
        ("plain", "jaxfusion, plain f/h"),
        ("model1", "jaxfusion, model 1"),
        ("model1_f32", "jaxfusion, model 1, float32"),
    ):
        r = J[f"{lab}_vmap"]
        add("vmap, 1000 runs x 200", impl, r, D["vmap"],
            (f"<= {vt:g} µs/run-step", "yes" if r[key] <= vt else "no"))  # fmt: skip

    for r in rows:
        print(
            f"{r['what']:28s} {r['implementation']:40s} {r[key]:8.3f} µs CPU min "
            f"({r['us_per_step_cpu']:.3f} CPU median, {r['us_per_step']:.3f} wall)"
            + (f"  x{r['speedup_vs_dynamax']:.2f}" if "speedup_vs_dynamax" in r else "")
        )
    checks = {**jx["checks"], "max_abs_filtered_mean_diff_jaxfusion_vs_dynamax_k>=100": agree,
              "max_abs_filtered_mean_diff_jaxfusion_vs_dynamax_all": agree_all,
              "rms_velocity_error_vs_truth_jaxfusion_plain": rms(a),
              "rms_velocity_error_vs_truth_dynamax": rms(b),
              "online_max_abs_diff_vs_ekf": on_sync["max_abs_diff_vs_ekf"]}  # fmt: skip
    print(json.dumps(checks, indent=1))
    cores_txt = (
        "all cores (unpinned)"
        if ALL_CORES
        else "each pinned to one core, single-threaded XLA and BLAS (`_util.one_core`; "
        "`--all-cores` to unpin)"
    )
    notes = f"""
Workers: {cores_txt}.
SIM1 record, N = {N} samples at Ts = {TS * 1e3:g} ms, float64, one CPU device.  *wall*:
median of {REPEATS} runs after compilation (*best*: the fastest); *CPU*: CPU time of the
process (all threads) per run, median and minimum of {REPEATS} runs.  The machine is shared
(2 cores, other work running: see the load average), so the *minimum CPU time* is the
headline figure; the ratios and targets use it.  Each worker (jaxfusion, dynamax, online)
ran {ROUNDS} times, in turn, and each row is its best round: the load on this machine comes
in phases of minutes, which a single run per peer turned into ratio swings of ~1.5x.
dynamax runs in `.venv-ref` (jax {dx["jax"]}) in a subprocess; both it and *plain f/h* get the
same plain-JAX `f`/`h` (`benchmarks/_model1_plain.py`) with `jax.jacfwd` Jacobians and the
constant `Qx = G(m0) Q G(m0)^T`; *model 1* is `jaxfusion.models.nonlinear` (structure-aware
Jacobians, state-dependent `G(x)`).  dynamax's input convention is shifted by one sample to
filter the same model.  Filtered means, jaxfusion vs dynamax: max difference {agree:.1e} from
sample 100 on ({agree_all:.1e} over the first, ill-conditioned updates — P0 is large against the
2e-6 rad encoder noise, and dynamax's `P - K S K^T` update loses more there than the Joseph
form); RMS velocity error against the true states
{checks["rms_velocity_error_vs_truth_jaxfusion_plain"]:.2e} (jaxfusion) vs
{checks["rms_velocity_error_vs_truth_dynamax"]:.2e} (dynamax).

Checks: plain f/h vs model 1 (max relative difference) f {checks["plain_vs_model1_f"]:.1e},
h {checks["plain_vs_model1_h"]:.1e}, F {checks["plain_vs_model1_F"]:.1e},
H {checks["plain_vs_model1_H"]:.1e}; structured Jacobians vs `jax.jacfwd`
F {checks["structured_vs_jacfwd_F"]:.1e}, H {checks["structured_vs_jacfwd_H"]:.1e};
online step vs `ekf` {checks["online_max_abs_diff_vs_ekf"]:.1e}.

*Online*: `ekf_online(model, nu=2).update(y, u)` with NumPy `y`, `u` and a NumPy mean out,
per call, over {ONLINE_BLOCKS} x 2 blocks of {ONLINE_CALLS} calls (min and median).
*async*: JAX's default
CPU dispatch (the step runs on a worker thread and the result is waited for); *sync*:
`jax.config.update("jax_cpu_enable_async_dispatch", False)` set before JAX starts (a setting
for the robot-loop process; the library does not change it); *unpinned*: the async worker
alone not pinned to one core (the process may use both cores and XLA's default thread pool),
as a robot-loop process with a core to spare runs it: the step runs on XLA's worker thread on
the other core while the caller waits, so that no thread gives up its core (on one core each
call costs two context switches, measured: ~1 voluntary and ~1 involuntary per call); both
threads are busy, so the CPU time is about twice the wall time, and the latency — the
*wall* time — is what the target is judged on (wall median).
*vmap*: `jax.vmap(ekf)` over
{VMAP_RUNS} noise realisations of a {VMAP_N}-sample stretch, per run-step (float64; also model 1 in
float32 — `model.astype(jnp.float32)`, data cast — whose filtered means differ from
float64's by at most {checks["vmap_float32_vs_float64_rms_diff_over_error"]:.1%} of float64's
RMS error against the true states, per state, RMS over the runs; the issue's target is read
on the float64 row).

Targets (issue 3): EKF and EKS >= {sp:g}x dynamax per step; online step
<= {TARGETS["online_us"]:g} µs; vmap <= {vt:g} µs per run-step.
"""
    js, md = write_results(
        "filters_all_cores" if ALL_CORES else "filters",
        rows,
        title="EKF / EKS on model 1 vs dynamax; online latency; vmap throughput",
        columns=[
            ("what", "what", "{}"),
            ("implementation", "implementation", "{}"),
            ("us_per_step_cpu_min", "µs / step (CPU, min)", "{:.2f}"),
            ("us_per_step_cpu", "CPU median", "{:.2f}"),
            ("us_per_step", "wall median", "{:.2f}"),
            ("us_per_step_min", "wall best", "{:.2f}"),
            ("speedup_vs_dynamax", "x dynamax (CPU)", "{:.2f}"),
            ("compile_s", "compile [s]", "{:.1f}"),
            ("target", "target", "{}"),
            ("met", "met", "{}"),
        ],
        machine=jx["machine"],
        notes=notes,
    )
    # the checks go into the JSON too
    blob = json.loads(js.read_text())
    blob["checks"] = checks
    js.write_text(json.dumps(blob, indent=2))
    print(f"wrote {js} and {md}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", choices=["jaxfusion", "dynamax", "online"], help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    ap.add_argument("--sync", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--unpinned", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--all-cores", action="store_true", help="do not pin the workers to one core")
    a = ap.parse_args()
    if a.worker and not a.all_cores and not a.unpinned:
        sys.path.insert(0, HERE)
        from _util import one_core

        one_core()  # before JAX starts: every worker (both peers) on one core, see _util
    if a.worker == "jaxfusion":
        print(json.dumps(worker_jaxfusion(a.data)))
    elif a.worker == "dynamax":
        print(json.dumps(worker_dynamax(a.data)))
    elif a.worker == "online":
        print(json.dumps(worker_online(a.data, a.sync)))
    else:
        main()
