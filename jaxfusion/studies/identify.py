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
* ``SIM2 (k, d)``: every SIM2 error, fitting only the stiffness and damping.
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
    CaseSpec("SIM2 (k, d)", "SIM2", ("k", "d"), True, None, False),
    CaseSpec("SIM2 (prior)", "SIM2", CANDIDATES, True, None, True),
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


def _rmse(robot, rec, opts):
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
    # Every case ranks the same candidates (one compiled program per model set-up); the
    # payload, zero in the nominal model, is normalised per kilogram.
    c0, cbuild = robot_params(nom, settings["candidates"], Ts=sc.Ts, qa0=tr.qa_ref[0], **opts)
    sens = sensitivity(
        cbuild,
        c0,
        tr.y,
        tr.u,
        output=TCPOutput(nom),
        target=tr.tcp,
        mask=tr.eval_mask,
        scale={"payload": 1.0} if "payload" in c0 else None,
    )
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
        errors[label], rmse[label] = _rmse(robot, ev, opts)
    if progress:
        print(
            f"  {spec.name}: fit {fit_s:.0f} s; TCP RMSE nominal {rmse['nominal']:.4f}, "
            f"identified {rmse['identified']:.4f}, true {rmse['true']:.4f} mm",
            flush=True,
        )
    d_err = np.asarray(sens.d_error)
    return IdentifyCase(
        spec.name, spec.scenario, spec.names, _values(true, spec.names),
        _values(nom, spec.names) if spec.scenario != "payload" else {"payload": np.asarray(0.0)},
        {k: np.asarray(v) for k, v in r.params.items()},
        {k: np.asarray(v) for k, v in r.std.items()},
        rmse["nominal"], rmse["identified"], rmse["true"], errors, np.asarray(ev.t),
        np.asarray(r.history), r.newton_steps, fit_s, int(tr.y.shape[0]), r.identifiability,
        sens.ranking, dict(zip(sens.labels, d_err.tolist(), strict=True)),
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
