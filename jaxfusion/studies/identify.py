r"""The identification study (``jaxfusion study identify``): learn the robot model through the
filter on one record, evaluate it on another.

Each case simulates an identification record (the first path of the size, noise seed ``seed``)
and an evaluation record (another path, noise seed ``seed + 1``) of a scenario whose true
robot differs from the nominal one, fits the parameters named by the case with
:func:`jaxfusion.tuning.fit` (EKF negative log-likelihood of encoders, accelerometer and
torques only: no TCP truth) and compares the EKF's TCP RMSE on the evaluation record with the
nominal, the identified and the true robot.  The cases:

* ``stiffness``: the nominal gearbox stiffness 20 % low and damping 30 % high; fit ``k, d``.
* ``payload``: 20 kg at the tool the nominal model does not know; fit ``payload``.
* ``SIM3``: the accelerometer mount and angle off (plus biases); fit ``acc_pos, acc_angle``
  with bias states in the model.
* ``SIM2 (k, d)``: every SIM2 error, fitting only the stiffness and damping (no bias states:
  on SIM2 they absorb the dynamic model's errors and make the nominal filter worse).
* ``SIM2 (prior)``: the larger set ``k, d, fv, fc, acc_pos, acc_angle`` with a prior of the
  nominal values at datasheet-like tolerances (20 % on the dynamics, 2 cm and 3° on the mount).

The estimator is model 1 with RK4 (Euler forward's numerical damping would be learnt as
gearbox damping).  The stiffness and payload cases use the process noise of the simulator's
torque disturbance (it is the only noise of those true systems); the SIM cases the builder's
larger default, which also covers the model errors no fitted parameter absorbs.  Before each
fit, :func:`jaxfusion.tuning.sensitivity` ranks the candidate parameters by the normalised
derivative of the TCP error on the identification record at the nominal model.
"""

from __future__ import annotations

import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..models import TCPOutput, nonlinear, robot_params, robot_with, with_payload
from ..robot.params import TwoLinkFlexible
from ..sim import Scenario, SensorNoise, get_scenario, make_trajectory, simulate_jit
from ..tuning import Identifiability, fit, sensitivity
from ._common import tcp_errors, write_study
from .sizes import check_size, identify_settings

__all__ = ["IdentifyCase", "IdentifyResult", "CASES", "identify_study", "case_scenario"]

#: Process-noise std of the simulator's disturbance (motor side; a little on the arm side).
SIM_TORQUE_STD = (1.0, 1.0, 20.0, 5.0)
PAYLOAD_KG = 20.0
CANDIDATES = ("k", "d", "fv", "fc", "acc_pos", "acc_angle")
#: What the sensitivity ranking covers.
RANKED = (*CANDIDATES, "Ic", "payload")


class CaseSpec(NamedTuple):
    """What one case fits: ``names`` of ``scenario``, with bias states or not, with the
    default process noise (``torque_std=None``) or the given one, with a prior or not."""

    name: str
    scenario: str
    names: tuple[str, ...]
    bias: bool
    torque_std: tuple | None
    prior: bool


CASES = (
    CaseSpec("stiffness", "stiffness", ("k", "d"), False, SIM_TORQUE_STD, False),
    CaseSpec("payload", "payload", ("payload",), False, SIM_TORQUE_STD, False),
    CaseSpec("SIM3", "SIM3", ("acc_pos", "acc_angle"), True, None, False),
    CaseSpec("SIM2 (k, d)", "SIM2", ("k", "d"), False, None, False),
    CaseSpec("SIM2 (prior)", "SIM2", CANDIDATES, False, None, True),
)


class IdentifyCase(NamedTuple):
    """One case's result (values as numpy arrays, per fitted name).

    Attributes:
        name, scenario, names: the case.
        true, nominal, identified, std: parameter values (``identified ± std``).
        rmse_nominal, rmse_identified, rmse_true: EKF TCP RMSE on the evaluation record [mm].
        errors: ``{"nominal", "identified", "true"}`` -> TCP error over time ``(N,)`` [mm].
        t: evaluation record times ``(N,)`` [s].
        history: the fit's loss history.
        newton_steps: accepted Newton steps.
        fit_s: the fit's wall time [s] (compilation included); samples: its record length.
        identifiability: the fit's report.
        ranking: candidate parameters by the TCP error's normalised sensitivity (largest
            first), with the sensitivities in ``sensitivities``.
    """

    name: str
    scenario: str
    names: tuple[str, ...]
    true: dict
    nominal: dict
    identified: dict
    std: dict
    rmse_nominal: float
    rmse_identified: float
    rmse_true: float
    errors: dict
    t: np.ndarray
    history: np.ndarray
    newton_steps: int
    fit_s: float
    samples: int
    identifiability: Identifiability
    ranking: tuple[str, ...]
    sensitivities: dict


class IdentifyResult(NamedTuple):
    """:func:`identify_study`'s result: the size, the cases and the files written."""

    size: str
    cases: tuple[IdentifyCase, ...]
    files: tuple[str, ...]


def case_scenario(name: str) -> Scenario:
    """The simulation scenario of a case: ``stiffness``, ``payload`` or a SIM name."""
    robot = TwoLinkFlexible()
    if name == "stiffness":
        nominal = robot.replace(k=0.8 * robot.k, d=1.3 * robot.d)
        return Scenario(name="stiffness", true=robot, nominal=nominal, noise=SensorNoise())
    if name == "payload":
        true = with_payload(robot, PAYLOAD_KG)
        return Scenario(name="payload", true=true, nominal=robot, noise=SensorNoise())
    return get_scenario(name)


def _values(robot, names) -> dict:
    out = {}
    for n in names:
        if n == "payload":
            # the true payload from the mass it added to link 2
            out[n] = np.asarray(robot.m[1] - TwoLinkFlexible().m[1])
        else:
            out[n] = np.asarray(getattr(robot, n))
    return out


def _prior(nominal, names) -> dict:
    """Nominal ± datasheet-like tolerance: 20 % on the dynamics, 2 cm and 3° on the mount."""
    out = {}
    for n in names:
        v = jnp.asarray(getattr(nominal, n))
        if n == "acc_pos":
            out[n] = (v, 0.02)
        elif n == "acc_angle":
            out[n] = (v, float(np.deg2rad(3.0)))
        else:
            out[n] = (v, 0.2 * jnp.abs(v))
    return out


def _model_options(spec: CaseSpec) -> dict:
    opts = {"method": "rk4", "bias": spec.bias}
    if spec.torque_std is not None:
        opts["torque_std"] = spec.torque_std
    return opts


def evaluate(robot, rec, opts):
    """``(e, rmse)``: the EKF TCP error over time [mm] ``(N,)`` and its RMS on the
    evaluation part, of model 1 of ``robot`` with the model options ``opts`` on ``rec``."""
    from ..filters import ekf
    from ..models import tcp_from_states

    model = nonlinear(robot, rec.Ts, qa0=rec.qa_ref[0], **opts)
    p = tcp_from_states(robot, ekf(model, rec.y, rec.u).filtered_means)
    e, rmse, _ = tcp_errors(p, rec.tcp, rec.eval_mask)
    return e, rmse


def run_case(spec: CaseSpec, settings: dict, seed: int = 0, progress: bool = False):
    """Simulate, rank, fit and evaluate one case (see the module doc)."""
    sc = case_scenario(spec.scenario)
    nom, true = sc.nominal, sc.true
    recs = []
    for i, path in enumerate((settings["path"], settings["eval_path"])):
        traj = make_trajectory(nom, sc.Ts, path)
        recs.append(simulate_jit(sc, traj, jax.random.PRNGKey(seed + i)))
    tr, ev = recs
    opts = _model_options(spec)
    ranking, sens = (), {}
    if settings["candidates"]:
        # Every case ranks the same candidates (one compiled program per model set-up); the
        # payload, zero in the nominal model, is normalised per kilogram.
        c0, cb = robot_params(nom, settings["candidates"], Ts=sc.Ts, qa0=tr.qa_ref[0], **opts)
        scale = {"payload": 1.0} if "payload" in c0 else None
        s = sensitivity(cb, c0, tr.y, tr.u, output=TCPOutput(nom), target=tr.tcp,
                        mask=tr.eval_mask, scale=scale)  # fmt: skip
        ranking = s.ranking
        sens = dict(zip(s.labels, np.asarray(s.d_error).tolist(), strict=True))
    p0, build = robot_params(nom, spec.names, Ts=sc.Ts, qa0=tr.qa_ref[0], **opts)
    prior = _prior(nom, spec.names) if spec.prior else None
    scale = {"payload": 10.0} if "payload" in spec.names else None
    t0 = time.perf_counter()
    r = fit(
        build,
        p0,
        tr.y,
        tr.u,
        positive=build.positive,
        prior=prior,
        scale=scale,
        steps=settings["adam_steps"],
        newton_steps=settings["newton_steps"],
        warn=False,
    )
    jax.block_until_ready(r.params)
    fit_s = time.perf_counter() - t0
    ident = robot_with(nom, r.params)
    errors, rmse = {}, {}
    for label, robot in (("nominal", nom), ("identified", ident), ("true", true)):
        errors[label], rmse[label] = evaluate(robot, ev, opts)
    if progress:
        print(
            f"  {spec.name}: fit {fit_s:.0f} s; TCP RMSE nominal {rmse['nominal']:.4f}, "
            f"identified {rmse['identified']:.4f}, true {rmse['true']:.4f} mm",
            flush=True,
        )
    return IdentifyCase(
        spec.name, spec.scenario, spec.names, _values(true, spec.names),
        _values(nom, spec.names) if spec.scenario != "payload" else {"payload": np.asarray(0.0)},
        {k: np.asarray(v) for k, v in r.params.items()},
        {k: np.asarray(v) for k, v in r.std.items()},
        rmse["nominal"], rmse["identified"], rmse["true"], errors, np.asarray(ev.t),
        np.asarray(r.history), r.newton_steps, fit_s, int(tr.y.shape[0]), r.identifiability,
        ranking, sens,
    )  # fmt: skip


def identify_study(
    size: str = "small", out: str | None = None, seed: int = 0, cases=None, progress=True
) -> IdentifyResult:
    """Run the identification cases (:data:`CASES`, or those named in ``cases``) at ``size``
    and write ``identify.md``, ``identify.json`` and the figures into ``out``.

    Raises:
        ValueError: bad ``size`` or an unknown case name.
    """
    from ._figures import identify_figures
    from ._tables import identify_table

    check_size(size)
    settings = identify_settings(size)
    specs = {s.name: s for s in CASES}
    names = settings["cases"] if cases is None else tuple(cases)
    for n in names:
        if n not in specs:
            raise ValueError(f"cases: unknown case {n!r}; one of {list(specs)}")
    results = tuple(run_case(specs[n], settings, seed, progress) for n in names)
    res = IdentifyResult(size, results, ())
    if out is None:
        return res
    os.makedirs(out, exist_ok=True)
    data = {c.name: {k: v for k, v in c._asdict().items() if k not in ("errors", "t")}
            for c in results}  # fmt: skip
    files = write_study(out, ("identify.md", identify_table(res)), ("identify.json", data),
                        lambda: identify_figures(res, out))  # fmt: skip
    return res._replace(files=files)


# -- real logs: ``jaxfusion identify`` and the robot file ``jaxfusion estimate --robot`` reads --

ROBOT_FORMAT = "jaxfusion.robot/1"


def robot_to_json(robot: TwoLinkFlexible) -> dict:
    """Every field of ``robot`` as lists, under ``{"format": ROBOT_FORMAT, "fields": ...}``."""
    import dataclasses

    fields = {f.name: np.asarray(getattr(robot, f.name)).tolist()
              for f in dataclasses.fields(robot)}  # fmt: skip
    return {"format": ROBOT_FORMAT, "fields": fields}


def read_robot(path: str) -> TwoLinkFlexible:
    """The robot in a JSON file written by :func:`identify_from_file`: the default robot with
    the file's fields in place (a file may give only some).

    Raises:
        ValueError: not such a file, an unknown field or one of the wrong shape (naming the
            file and the field).
    """
    import json

    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not a JSON file ({e.msg}, line {e.lineno})") from None
    if not isinstance(data, dict) or data.get("format") != ROBOT_FORMAT:
        raise ValueError(f'{path}: not a robot file (needs "format": "{ROBOT_FORMAT}")')
    fields = data.get("fields")
    if not isinstance(fields, dict):
        raise ValueError(f"{path}: 'fields' must be an object")
    base = TwoLinkFlexible()
    changes = {}
    for name, value in fields.items():
        if not hasattr(base, name) or name in ("reach", "motor_inertia"):
            raise ValueError(f"{path}: unknown robot field {name!r}")
        want = np.shape(getattr(base, name))
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: field {name!r} must be numbers") from None
        if a.shape != want or not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: field {name!r} must be finite with shape {want}, "
                             f"got {a.shape}")  # fmt: skip
        changes[name] = a
    return base.replace(**changes)


class IdentifyFileResult(NamedTuple):
    """:func:`identify_from_file`'s result: the fitted names, estimates, standard errors,
    the identified robot, the fit and the files written."""

    names: tuple[str, ...]
    params: dict
    std: dict
    robot: TwoLinkFlexible
    fit: object
    samples: int
    Ts: float
    files: tuple[str, ...]


def identify_from_file(
    data: str,
    names,
    out: str = "out/identify",
    *,
    bias: bool = False,
    robot: TwoLinkFlexible | None = None,
    method: str = "rk4",
    newton_steps: int = 15,
) -> IdentifyFileResult:
    """Identify ``names`` (see :func:`jaxfusion.models.robot_params`; include ``"Q"`` unless
    the torque-noise level is known: with the builder's default noise the likelihood of a
    real log can favour a wrong stiffness) of ``robot`` (default the default robot) from the
    log in ``data`` (the ``estimate`` formats) by maximum likelihood through the EKF of
    model 1; write ``out/robot.json`` (the identified robot,
    read by ``jaxfusion estimate --robot``) and ``out/identify.md`` (estimates ± standard
    errors and the identifiability report).

    Raises:
        ValueError: an unknown parameter name, ``out`` not a writable folder, a malformed
            log, a log too short for the parameters.
    """
    from .. import io as jio
    from .._files import check_output_dir
    from ._common import write_json, write_text

    names = tuple(n.strip() for n in names.split(",")) if isinstance(names, str) else tuple(names)
    robot = TwoLinkFlexible() if robot is None else robot
    check_output_dir(out, "out")
    rec = jio.read_log(data)
    if rec.qa_ref is not None:
        qa0 = np.asarray(rec.qa_ref[0])
    else:  # the first sample where both motor angles were measured
        seen = np.flatnonzero(np.all(np.isfinite(rec.y[:, 0:2]), axis=1))
        if seen.size == 0:
            raise ValueError(f"{data}: the columns 'qm1', 'qm2' have no finite sample")
        qa0 = np.asarray(rec.y[seen[0], 0:2])
    p0, build = robot_params(robot, names, Ts=rec.Ts, qa0=qa0, bias=bias, method=method)
    scale = {"payload": 10.0} if "payload" in names else None
    r = fit(build, p0, rec.y, rec.u, positive=build.positive, scale=scale, steps=0,
            newton_steps=newton_steps, warn=False)  # fmt: skip
    ident = build.robot_of(r.params)
    os.makedirs(out, exist_ok=True)
    rj = write_json(os.path.join(out, "robot.json"), robot_to_json(ident))
    lines = [f"Identified from {data} ({rec.y.shape[0]} samples, Ts = {1000 * rec.Ts:.3f} ms)",
             "", "| parameter | start | identified ± std |", "|---|---|---|"]  # fmt: skip
    for n in names:
        start = ", ".join(f"{v:.4g}" for v in np.atleast_1d(np.asarray(p0[n])))
        est = ", ".join(f"{v:.4g} ± {s:.2g}" for v, s in zip(np.atleast_1d(np.asarray(r.params[n])),
                        np.atleast_1d(np.asarray(r.std[n])), strict=True))  # fmt: skip
        lines.append(f"| {n} | {start} | {est} |")
    rep = r.identifiability
    lines += ["", f"Condition number of the scaled information: {rep.condition:.3g}."]
    if rep.not_identifiable:
        lines.append(f"Not identifiable from this log: {', '.join(rep.not_identifiable)}.")
    for u in rep.unresolved:
        lines.append(f"Unresolved combination: {u}.")
    md = write_text(os.path.join(out, "identify.md"), "\n".join(lines) + "\n")
    return IdentifyFileResult(names, r.params, r.std, ident, r, int(rec.y.shape[0]),
                              float(rec.Ts), (rj, md))  # fmt: skip
