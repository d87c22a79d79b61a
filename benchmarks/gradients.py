"""Benchmark: derivatives through the EKF (issue 22), float64, one core.

Per step of a SIM1 record (N = 7 500 samples at Ts = 0.5 ms), on model 1 (structured
Jacobians) and on the same model written in plain JAX (``_model1_plain``, Jacobians by
``jax.jacfwd``):

* the forward log-likelihood, ``jax.grad`` with respect to ``Q`` and to the gearbox
  stiffnesses ``k``, ``jax.jvp`` along one direction of ``k``, ``jax.jacfwd`` with respect to
  ``k`` (2 tangents) and ``jax.hessian`` with respect to ``k`` (forward over reverse);
* the same with the fast path off (``JAXFUSION_ONE_KERNEL=0``: XLA's ordinary programs), in
  its own process;
* dynamax's ``jax.grad`` of its EKF log-likelihood with respect to ``Q`` on the plain model and
  the same data (in ``.venv-ref``, its own jax).

Also: the wall time of a 200-step ``optimise_Q`` on SIM1 at N = 20 000 (compilation included),
and, for long records, the gradient's compile time and peak memory at N = 10^3 and 10^6 (each in
its own process; peak resident memory of the process, ``ru_maxrss``).

Every jitted function is compiled first (its compile time reported), then run once, then timed
over several runs ending with ``block_until_ready`` (median and minimum; the minimum CPU time is
the headline, as in ``filters.py``: the machine is shared).

    python benchmarks/gradients.py     # writes benchmarks/results/gradients.{json,md}
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from filters import REF_PY, ROOT, TS, _per_step, _timing, make_data  # noqa: E402

N = 7_500
N_OPT = 20_000
OPT_STEPS = 200
LONG = (1_000, 1_000_000)
TARGETS = {"grad_x_forward": 4.0, "x_dynamax": 10.0, "jacfwd2_x_forward": 3.0, "compile_s": 5.0}


def _setup(data: str, n: int):
    """Model 1 and the plain model with their parameters ``{"Q", "k"}``, and ``ys, us``."""
    import _model1_plain as P
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxfusion as jf

    d = np.load(data)
    ys, us = jnp.asarray(d["y"][:n]), jnp.asarray(d["u"][:n])
    robot = jf.robot.TwoLinkFlexible()
    m1 = jf.models.nonlinear(robot, TS, qa0=d["qa0"])

    def model1(p):
        rb = eqx.tree_at(lambda r: r.k, robot, p["k"])
        return eqx.tree_at(lambda m: m.Q, jf.models.nonlinear(rb, TS, qa0=d["qa0"]), p["Q"])

    class Plain(eqx.Module):
        k: jax.Array

        def f(self, x, u):
            return P.f(x, u, self.k)

        def h(self, x, u):
            return P.h(x, u, self.k)

    def plain(p):
        pl = Plain(p["k"])
        return jf.NonlinearGaussianSSM(pl.f, pl.h, p["Q"], d["R"], d["m0"], d["P0"])

    k0 = jnp.asarray(P.K)
    problems = {
        "model1": (model1, {"Q": m1.Q, "k": k0}),
        "plain": (plain, {"Q": jnp.asarray(d["Qx"]), "k": k0}),
    }
    return problems, ys, us


def _flops(compiled) -> float | None:
    """XLA's count of floating-point operations of the program (its cost analysis; a loop body
    counted once, so per filter step here).  Read from the ordinary program (fast path off):
    the one-kernel call is opaque to it."""
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca["flops"])
    except Exception:  # noqa: BLE001 - an optional column
        return None


def worker_jaxfusion(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from _util import compile_split

    import jaxfusion as jf
    from jaxfusion import _xla

    problems, ys, us = _setup(data, N)
    rows = {}
    for label, (build, p0) in problems.items():
        ll = lambda p, build=build: jf.ekf(build(p), ys, us).log_likelihood  # noqa: E731
        of_Q = lambda Q, p0=p0, ll=ll: ll({**p0, "Q": Q})  # noqa: E731
        of_k = lambda k, p0=p0, ll=ll: ll({**p0, "k": k})  # noqa: E731
        dk = jnp.array([1.0, 0.0]) * p0["k"]
        cases = {
            "forward": (of_Q, p0["Q"]),
            "grad_Q": (jax.grad(of_Q), p0["Q"]),
            "grad_k": (jax.grad(of_k), p0["k"]),
            "jvp_k": (lambda k, of_k=of_k, dk=dk: jax.jvp(of_k, (k,), (dk,)), p0["k"]),
            "jacfwd_k": (jax.jacfwd(of_k), p0["k"]),
            "hessian_k": (jax.hessian(of_k), p0["k"]),
        }
        for name, (fn, arg) in cases.items():
            c, seconds = compile_split(fn, arg)
            rows[f"{label}_{name}"] = {
                **seconds,
                "flops_per_step": _flops(c),
                **_per_step(_timing(c, arg), N),
            }
        rows[f"{label}_grad_Q"]["value"] = [float(v) for v in jax.jit(jax.grad(of_Q))(p0["Q"])[0]]
    return {"rows": rows, "fast_path": _xla.fast_path_status(), "jax": jax.__version__}


def worker_dynamax(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import _model1_plain as P
    import jax.numpy as jnp
    import numpy as np
    from _util import compile_timed
    from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter

    d = np.load(data)
    ys, us = jnp.asarray(d["y"][:N]), jnp.asarray(d["u"][:N])
    us_dx = jnp.concatenate([us[:1], us[:-1]])  # dynamax predicts with inputs[t+1] (filters.py)
    a = {k: jnp.asarray(d[k]) for k in ("m0", "P0", "Qx", "R")}

    def ll(Q):
        p = ParamsNLGSSM(a["m0"], a["P0"], P.f, Q, P.h, a["R"])
        return extended_kalman_filter(p, ys, inputs=us_dx).marginal_loglik

    rows = {}
    for name, fn in (("forward", ll), ("grad_Q", jax.grad(ll))):
        c, comp = compile_timed(fn, a["Qx"])
        rows[f"plain_{name}"] = {"compile_s": comp, **_per_step(_timing(c, a["Qx"]), N)}
    rows["plain_grad_Q"]["value"] = [float(v) for v in jax.jit(jax.grad(ll))(a["Qx"])[0]]
    return {"rows": rows, "jax": jax.__version__}


def worker_optimise(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxfusion as jf

    d = np.load(data)
    ys, us = jnp.asarray(d["y"][:N_OPT]), jnp.asarray(d["u"][:N_OPT])
    model = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), TS, qa0=d["qa0"])
    t0 = time.perf_counter()
    res = jf.tuning.optimise_Q(model, ys, us, steps=OPT_STEPS, patience=OPT_STEPS, min_delta=0.0)
    jax.block_until_ready(res.Q)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "steps": int(len(res.history)), "N": N_OPT}


def worker_long(data: str, n: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxfusion as jf

    problems, ys, us = _setup(data, N)
    n = int(n)
    reps = -(-n // ys.shape[0])
    ys, us = jnp.tile(ys, (reps, 1))[:n], jnp.tile(us, (reps, 1))[:n]
    build, p0 = problems["model1"]
    fn = jax.grad(lambda Q: jf.ekf(build({**p0, "Q": Q}), ys, us).log_likelihood)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(p0["Q"]).compile()
    comp = time.perf_counter() - t0
    t0 = time.perf_counter()
    g = jax.block_until_ready(c(p0["Q"]))
    run = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    mem = c.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
    return {
        "N": n,
        "compile_s": comp,
        "run_s": run,
        "finite": bool(jnp.all(jnp.isfinite(g))),
        "peak_rss_gib": rss / 2**20,  # ru_maxrss is in KiB on Linux
        "rss_before_gib": rss0 / 2**20,
        "xla_temp_gib": None if temp is None else temp / 2**30,
        "input_gib": (ys.nbytes + us.nbytes) / 2**30,
    }


def _run(python: str, *args: str, env: dict | None = None) -> dict:
    cmd = [python, os.path.abspath(__file__), *args]
    out = subprocess.run(
        cmd, check=True, capture_output=True, text=True, cwd=ROOT, env={**os.environ, **(env or {})}
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    import numpy as np
    from _util import machine_info, write_results

    if not os.path.exists(REF_PY):
        sys.exit(f"dynamax's environment is missing: run `make -C {ROOT} .venv-ref/.installed`")
    t_start = time.perf_counter()
    machine = machine_info()
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "sim1.npz")
        make_data(data)
        py = sys.executable
        jfx = _run(py, "worker_jaxfusion", data)
        off = _run(py, "worker_jaxfusion", data, env={"JAXFUSION_ONE_KERNEL": "0"})
        dx = _run(REF_PY, "worker_dynamax", data)
        opt = _run(py, "worker_optimise", data)
        long = [_run(py, "worker_long", data, str(n)) for n in LONG]

    def us(r):
        return r["us_per_step_cpu_min"]

    rows = []
    names = {
        "forward": "forward log-likelihood",
        "grad_Q": "`grad` w.r.t. Q",
        "grad_k": "`grad` w.r.t. k",
        "jvp_k": "`jvp` along k (1 tangent)",
        "jacfwd_k": "`jacfwd` w.r.t. k (2 tangents)",
        "hessian_k": "`hessian` w.r.t. k (2 x 2)",
    }
    for label, model in (("model1", "model 1 (structured)"), ("plain", "plain f/h (jacfwd)")):
        fwd = us(jfx["rows"][f"{label}_forward"])
        for key, what in names.items():
            for impl, res in (("jaxfusion", jfx), ("jaxfusion, fast path off", off)):
                r = res["rows"][f"{label}_{key}"]
                row = {"model": model, "what": what, "impl": impl, "us": us(r)}
                row.update(x_forward=us(r) / fwd, compile_s=r["compile_s"])
                row.update(trace_s=r.get("trace_s"), xla_compile_s=r.get("xla_compile_s"))
                if impl != "jaxfusion":  # the ordinary program: XLA's operation count
                    f0 = res["rows"][f"{label}_forward"].get("flops_per_step")
                    f = r.get("flops_per_step")
                    row["flops_x_forward"] = f / f0 if f and f0 else None
                if label == "plain" and key == "grad_Q" and impl == "jaxfusion":
                    row["x_dynamax"] = us(dx["rows"]["plain_grad_Q"]) / us(r)
                rows.append(row)
            if label == "plain" and key in ("forward", "grad_Q"):
                r = dx["rows"][f"plain_{key}"]
                rows.append(
                    {
                        "model": model,
                        "what": what,
                        "impl": f"dynamax (jax {dx['jax']})",
                        "us": us(r),
                        "x_forward": us(r) / us(dx["rows"]["plain_forward"]),
                        "compile_s": r["compile_s"],
                    }
                )
    a = np.asarray(jfx["rows"]["plain_grad_Q"]["value"])
    b = np.asarray(dx["rows"]["plain_grad_Q"]["value"])
    agree = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    g = {r["what"] + "|" + r["model"]: r for r in rows if r["impl"] == "jaxfusion"}
    m1 = lambda w: g[names[w] + "|model 1 (structured)"]  # noqa: E731
    pl = lambda w: g[names[w] + "|plain f/h (jacfwd)"]  # noqa: E731
    checks = [
        ("grad w.r.t. Q <= 4x forward (model 1)", m1("grad_Q")["x_forward"] <= 4.0),
        ("grad w.r.t. Q >= 10x faster than dynamax (plain)", pl("grad_Q")["x_dynamax"] >= 10.0),
        ("jacfwd, 2 tangents <= 3x forward (model 1)", m1("jacfwd_k")["x_forward"] <= 3.0),
        ("first compile of a gradient <= 5 s (model 1, grad Q)", m1("grad_Q")["compile_s"] <= 5.0),
        (f"{OPT_STEPS}-step optimise_Q at N = {N_OPT} under a minute", opt["wall_s"] < 60.0),
        ("gradient at N = 10^6 within ~2 GiB", long[1]["peak_rss_gib"] <= 2.0),
        (
            "compile at N = 10^6 no longer than at N = 10^3 (+10 %)",
            long[1]["compile_s"] <= 1.1 * long[0]["compile_s"] + 0.5,
        ),
    ]
    long_lines = "\n".join(
        f"| {r['N']:,} | {r['compile_s']:.1f} | {r['run_s']:.2f} | {r['peak_rss_gib']:.2f} | "
        f"{r['input_gib']:.3f} | {r['finite']} |"
        for r in long
    )
    check_lines = "\n".join(f"| {c} | {'yes' if ok else 'no'} |" for c, ok in checks)
    fl = {
        r["what"]: r.get("flops_x_forward")
        for r in rows
        if r["impl"].endswith("path off") and r["model"].startswith("model 1")
    }
    fl = {k: fl.get(names[k]) for k in ("jvp_k", "jacfwd_k", "grad_Q")}
    bound = (
        "n/a (no cost analysis)"
        if None in fl.values()
        else f"in XLA's count the model-1 `jacfwd` with 2 tangents does {fl['jacfwd_k']:.2f}x the "
        f"forward's floating-point operations per step (the `jvp` {fl['jvp_k']:.2f}x, `grad` "
        f"{fl['grad_Q']:.2f}x): the 3x target is below the arithmetic itself (the tangent of a "
        "product of matrices is two products, of a Cholesky factor two triangular solves)"
    )
    notes = f"""One process per configuration, pinned to one core (`_util.one_core`).
SIM1 record (`filters.make_data`), N = {N} samples, float64.  *µs / step*: minimum CPU time of
the process over {7} runs after compilation and a warm-up, divided by N; *x forward*: against the
same implementation's forward log-likelihood; *compile*: trace + lower + compile of that one
function (one core, as the timings), *of which tracing* (JAX's Python work: the derivative's
jaxpr) and *XLA compile*; *flops x forward*: XLA's count of
floating-point operations per step (its cost analysis of the ordinary program, the *fast path
off* rows) against the forward's -- the arithmetic each derivative must do whatever its form.
Fast path: {jfx["fast_path"]} (the *fast path off* rows: `JAXFUSION_ONE_KERNEL=0`).
dynamax gets the plain `f`/`h` and the constant `Qx` (as in `filters.py`); its gradient with
respect to `Qx` differs from jaxfusion's plain-model gradient by {agree:.1e} (norm-wise,
relative, first row; the peers filter the first, ill-conditioned samples differently: filters.md).

**Targets**

| target | met |
|---|---|
{check_lines}

**Arithmetic bound of a JVP**: {bound}.

**`optimise_Q`**: {opt["steps"]} Adam steps on SIM1 at N = {opt["N"]:,} (model 1, diagonal Q),
compilation included: {opt["wall_s"]:.1f} s wall.

**Long records** (model 1, `grad` w.r.t. Q; the SIM1 record tiled; own process each):

| N | compile [s] | run [s] | peak RSS [GiB] | ys + us [GiB] | finite |
|---|---|---|---|---|---|
{long_lines}

Total benchmark time {time.perf_counter() - t_start:.0f} s; 1-minute load average
{os.getloadavg()[0]:.1f} at the end (other work on this 2-core machine inflates absolute times)."""
    write_results(
        "gradients",
        rows,
        title="Derivatives through the EKF: µs per step, model 1 and a plain model",
        columns=[
            ("model", "model", "{}"),
            ("what", "what", "{}"),
            ("impl", "implementation", "{}"),
            ("us", "µs / step (CPU, min)", "{:.2f}"),
            ("x_forward", "x forward", "{:.1f}"),
            ("x_dynamax", "x faster than dynamax", "{:.0f}"),
            ("compile_s", "compile [s]", "{:.1f}"),
            ("trace_s", "of which tracing [s]", "{:.1f}"),
            ("xla_compile_s", "XLA compile [s]", "{:.1f}"),
            ("flops_x_forward", "flops x forward", "{:.2f}"),
        ],
        machine=machine,
        notes=notes,
    )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1].startswith("worker_"):
        from _util import one_core

        one_core()  # before JAX starts
        print(json.dumps(globals()[sys.argv[1]](*sys.argv[2:])))
    else:
        main()
