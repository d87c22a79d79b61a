"""Benchmark: the sigma-point filters on estimation model 1 against dynamax's UKF (issue 25).

Data: the SIM1 record of ``benchmarks/filters.py`` (``make_data``), its first ``N`` samples,
float64.  Rows, each timed after compilation (``block_until_ready``, ``REPEATS`` runs, the
minimum CPU time per step the headline figure, best of ``ROUNDS`` alternating rounds of the
two workers, as in ``benchmarks/filters.py``):

- *jaxfusion, model 1*: ``jaxfusion.models.nonlinear`` (state-dependent noise map ``G(x)``)
  with ``ukf``, ``sigma_point_filter(..., Cubature())``, ``ukf(..., square_root=True)``,
  ``uks``, and the EKF for scale;
- *jaxfusion, plain f/h* and *dynamax*: the same plain-JAX ``f``/``h``
  (``benchmarks/_model1_plain.py``) and the constant ``Qx = G(m0) Q G(m0)^T`` (dynamax has no
  state-dependent noise map); dynamax's ``unscented_kalman_filter`` runs in its own virtual
  environment in a subprocess.

Both peers use dynamax's default unscented parameters (``alpha = sqrt 3, beta = 2,
kappa = 1``; jaxfusion's default ``kappa = 3 - n`` fails its covariance criterion for
``n = 8``), so the filtered means can be compared.  Workers are pinned to one core
(``_util.one_core``).

    JAXFUSION_REF_PY=/path/to/.venv-ref/bin/python python benchmarks/sigma_points.py
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from filters import REF_PY, ROOT, TS, _best_of, _per_step, _timing, make_data  # noqa: E402

REF_PY = os.environ.get("JAXFUSION_REF_PY", REF_PY)
N = 4000
REPEATS = 5
ROUNDS = 2
ALPHA, BETA, KAPPA = math.sqrt(3.0), 2.0, 1.0
TARGET = 5.0  # x dynamax per step


def worker_dynamax(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import _model1_plain as P
    import jax.numpy as jnp
    import numpy as np
    from _util import compile_timed
    from dynamax.nonlinear_gaussian_ssm import (
        ParamsNLGSSM,
        UKFHyperParams,
        unscented_kalman_filter,
    )

    d = np.load(data)
    a = {k: jnp.asarray(d[k]) for k in ("m0", "P0", "Qx", "R")}
    p = ParamsNLGSSM(a["m0"], a["P0"], P.f, a["Qx"], P.h, a["R"])
    hp = UKFHyperParams(alpha=ALPHA, beta=BETA, kappa=KAPPA)
    ys, us = jnp.asarray(d["y"][:N]), jnp.asarray(d["u"][:N])
    # dynamax predicts x_{t+1} with inputs[t+1]; jaxfusion with u_t: shift by one (h ignores u)
    us_dx = jnp.concatenate([us[:1], us[:-1]])

    def fn(ys, us):
        return unscented_kalman_filter(p, ys, hp, inputs=us).filtered_means

    c, comp = compile_timed(fn, ys, us_dx)
    rows = {"ukf": {"compile_s": comp, **_per_step(_timing(c, ys, us_dx), N)}}
    return {
        "rows": rows,
        "filtered_means": np.asarray(c(ys, us_dx)).tolist(),
        "jax": jax.__version__,
    }


def worker_jaxfusion(data: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import _model1_plain as P
    import jax.numpy as jnp
    import numpy as np
    from _util import compile_timed, machine_info

    import jaxfusion as jf

    d = np.load(data)
    ys, us = jnp.asarray(d["y"][:N]), jnp.asarray(d["u"][:N])
    m1 = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), TS, qa0=d["qa0"])
    plain = jf.NonlinearGaussianSSM(P.f, P.h, d["Qx"], d["R"], d["m0"], d["P0"])
    ut = jf.filters.Unscented(ALPHA, BETA, KAPPA)
    kw = dict(alpha=ALPHA, beta=BETA, kappa=KAPPA)
    fns = {
        "model1_ekf": lambda y, u: jf.ekf(m1, y, u).filtered_means,
        "model1_ukf": lambda y, u: jf.ukf(m1, y, u, **kw).filtered_means,
        "model1_cubature": lambda y, u: (
            jf.sigma_point_filter(m1, y, u, jf.filters.Cubature()).filtered_means
        ),
        "model1_ukf_sqrt": lambda y, u: jf.ukf(m1, y, u, square_root=True, **kw).filtered_means,
        "model1_uks": lambda y, u: jf.uks(m1, y, u, **kw).smoothed_means,
        "plain_ukf": lambda y, u: jf.sigma_point_filter(plain, y, u, ut).filtered_means,
    }
    rows, means = {}, {}
    for name, fn in fns.items():
        c, comp = compile_timed(fn, ys, us)
        rows[name] = {"compile_s": comp, **_per_step(_timing(c, ys, us), N)}
        means[name] = np.asarray(c(ys, us))
    checks = {
        "sqrt_vs_standard_ukf_max_abs_mean_diff": float(
            np.abs(means["model1_ukf_sqrt"] - means["model1_ukf"]).max()
        ),
        "float32": _float32_accuracy(jf, m1, ys, us, np.asarray(d["x"][:N]), kw),
    }
    return {
        "rows": rows,
        "checks": checks,
        "plain_filtered_means": means["plain_ukf"].tolist(),
        "machine": machine_info(),
    }


def _float32_accuracy(jf, m1, ys, us, x_true, kw) -> dict:
    """Each filter in float32 against itself in float64 on the record: the largest relative
    error of a filtered variance, the smallest eigenvalue of a filtered covariance, and the
    RMS difference of the filtered means as a fraction of float64's RMS error against the
    true states (largest over the states)."""
    import jax.numpy as jnp
    import numpy as np

    m32 = m1.astype(jnp.float32)
    y32, u32 = ys.astype(jnp.float32), us.astype(jnp.float32)
    runs = {
        "ekf": lambda m, y, u: jf.ekf(m, y, u),
        "ukf": lambda m, y, u: jf.ukf(m, y, u, **kw),
        "ukf_sqrt": lambda m, y, u: jf.ukf(m, y, u, square_root=True, **kw),
    }
    out = {}
    for name, run in runs.items():
        a, b = run(m1, ys, us), run(m32, y32, u32)
        v64 = np.diagonal(np.asarray(a.filtered_covs), axis1=1, axis2=2)
        v32 = np.diagonal(np.asarray(b.filtered_covs, np.float64), axis1=1, axis2=2)
        err = np.sqrt(np.mean((np.asarray(a.filtered_means) - x_true) ** 2, axis=0))
        diff = np.sqrt(
            np.mean(
                (np.asarray(b.filtered_means, np.float64) - np.asarray(a.filtered_means)) ** 2,
                axis=0,
            )
        )
        out[name] = {
            "max_rel_var_err": float(np.max(np.abs(v32 - v64) / v64)),
            "min_eig": float(np.linalg.eigvalsh(np.asarray(b.filtered_covs, np.float64)).min()),
            "rms_mean_diff_over_error": float(np.max(diff / err)),
        }
    return out


def _run(python: str, *args: str) -> dict:
    import subprocess

    cmd = [python, os.path.abspath(__file__), *args]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    import numpy as np
    from _util import write_results

    if not os.path.exists(REF_PY):
        sys.exit(f"dynamax's environment is missing ({REF_PY}): set JAXFUSION_REF_PY")
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "sim1.npz")
        make_data(data)
        print("data ready", flush=True)
        jx, dx = [], []
        for _ in range(ROUNDS):
            jx.append(_run(sys.executable, "--worker", "jaxfusion", "--data", data))
            dx.append(_run(REF_PY, "--worker", "dynamax", "--data", data))
        J, D = _best_of(jx), _best_of(dx)
    key = "us_per_step_cpu_min"
    ref = D["rows"]["ukf"]
    agree = float(
        np.abs(np.asarray(J["plain_filtered_means"]) - np.asarray(D["filtered_means"])).max()
    )
    labels = {
        "model1_ekf": ("EKF (for scale)", "jaxfusion, model 1"),
        "model1_ukf": ("UKF", "jaxfusion, model 1"),
        "model1_cubature": ("cubature filter", "jaxfusion, model 1"),
        "model1_ukf_sqrt": ("square-root UKF", "jaxfusion, model 1"),
        "model1_uks": ("unscented RTS smoother", "jaxfusion, model 1"),
        "plain_ukf": ("UKF", "jaxfusion, plain f/h"),
    }
    rows = [{"what": "UKF", "impl": f"dynamax {D['jax']} jax (plain f/h)", **ref}]
    for name, (what, impl) in labels.items():
        r = J["rows"][name]
        row = {"what": what, "impl": impl, **r, "speedup_vs_dynamax_ukf": ref[key] / r[key]}
        rows.append(row)
    s = J["rows"]["model1_ukf"][key]
    f32 = "; ".join(
        f"{k}: {v['max_rel_var_err']:.1e} / {v['min_eig']:.1e} / "
        f"{v['rms_mean_diff_over_error']:.1e}"
        for k, v in J["checks"]["float32"].items()
    )
    notes = f"""
Per step = run time / {N} samples of SIM1 (float64), minimum CPU time over {REPEATS} runs, best
of {ROUNDS} alternating rounds (`benchmarks/filters.py`'s method; workers pinned to one core).
Unscented parameters alpha = sqrt 3, beta = 2, kappa = 1 (dynamax's defaults) on both sides.
jaxfusion's UKF vs dynamax's UKF on the same plain f/h and data: filtered means agree to
{agree:.1e} (max abs over the record; `filters.md` finds the same order for the EKFs, from the
first, ill-conditioned updates).  Square-root vs standard UKF on model 1: filtered means agree to
{J["checks"]["sqrt_vs_standard_ukf_max_abs_mean_diff"]:.1e}.

float32 on this record ({N} samples; the model's dtype decides), each filter against itself
in float64 — largest relative error of a filtered variance / smallest eigenvalue of a filtered
covariance / RMS difference of the filtered means as a fraction of float64's RMS error against
the true states: {f32}.  In float32 the sigma-point filters lose model 1's precise
directions, and the square-root form does not recover them: what it avoids (refactorising an
ill-conditioned covariance at every step) is not where the loss is.  Consistent with the loss
being in the points themselves: they are ``m + c L_j``, and along the encoder's directions
(standard deviation ~1e-6 rad) the offset is a few float32 ulps of the angles, so the points
and the spring deflections ``f`` computes from them carry large relative errors; the EKF works
with Jacobians applied to the deviations and stays close to float64.  Use float64 for the
sigma-point filters on this model.

Target (issue 25): the UKF >= {TARGET:g}x faster per step than dynamax's UKF on model 1:
{ref[key] / s:.1f}x, {"met" if ref[key] / s >= TARGET else "not met"}.  The standard forms run
as one XLA kernel per scan on a CPU (`tests/test_sigma_point.py` counts them); the square-root
form's QR factorisations (`_linalg.tria`) are library calls, which is its cost here.
"""
    js, md = write_results(
        "sigma_points",
        rows,
        title="Sigma-point filters on model 1 vs dynamax's UKF",
        columns=[
            ("what", "filter", "{}"),
            ("impl", "implementation", "{}"),
            ("us_per_step_cpu_min", "µs/step (CPU, min)", "{:.2f}"),
            ("us_per_step", "µs/step (wall, median)", "{:.2f}"),
            ("compile_s", "compile [s]", "{:.1f}"),
            ("speedup_vs_dynamax_ukf", "x dynamax UKF", "{:.1f}"),
        ],
        machine=J["machine"],
        notes=notes,
    )
    print(md.read_text())
    print(f"wrote {js} and {md}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", choices=["jaxfusion", "dynamax"], help=argparse.SUPPRESS)
    ap.add_argument("--data", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        from _util import one_core

        one_core()  # before JAX starts
    if a.worker == "jaxfusion":
        print(json.dumps(worker_jaxfusion(a.data)))
    elif a.worker == "dynamax":
        print(json.dumps(worker_dynamax(a.data)))
    else:
        main()
