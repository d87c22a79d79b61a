r"""The accelerometer-calibration study (DESIGN.md §6) and its payoff for the TCP estimate.

**Calibration.**  The seed's five test mountings (:func:`~jaxfusion.calibration.seed_mounts`,
nominal rotations :math:`R^1_{a/s}\dots R^5_{a/s}` with :math:`a,b,c,d\approx\cos 45^\circ`
and the hand-measured positions :math:`l^M`) sit on the flange of the default
:class:`~jaxfusion.robot.sixaxis.SixAxisDH`.  The sensor has realistic errors
(:meth:`~jaxfusion.calibration.AccelerometerErrors.typical`: 1.5 % scale, a few mg bias,
0.02 m/s² white noise).  Per mounting:

1. *static experiment* — the seed's six poses (:func:`~jaxfusion.calibration.static_poses`),
   ``samples_per_pose`` readings each (one second at 100 Hz), fitted with
   :func:`~jaxfusion.calibration.fit_orientation`
   (:math:`\rho_s = \kappa R\rho_a + \rho_0`, ``R`` in SO(3));
2. *rotation experiment* — axis 1 at a constant 1 rad/s for two seconds in each of three
   configurations (:func:`~jaxfusion.calibration.rotation_configs`, 100 Hz), fitted with
   :func:`~jaxfusion.calibration.fit_position` (the stacked :math:`A l = b`), which reports
   ``std`` (from the residuals, given the orientation) and ``std_total`` (plus the propagated
   orientation uncertainty).

*Simulated truth.*  The seed could only compare its estimates with the nominal mounting, so its
errors (1.4°–6.0°, up to 2.3 cm) mix the real mounting's deviation from the nominal one with
the calibration's own error.  In simulation the truth is known and the two separate.  With
``mount_deviation="seed"`` (default) the true mounting of test ``i`` deviates from the nominal
one by the seed's numbers: its rotation is the nominal turned by the seed's angle
:math:`\vartheta_i` about a fixed random axis (:func:`true_mounts`), its position is the seed's
estimate :math:`\hat l_i = l^M_i + \Delta_i`.  The table reports the error *against the truth*
(the calibration's accuracy) and *against the nominal* (what the seed could measure; it should
come out near the seed's own numbers).  ``mount_deviation="none"`` mounts the sensor exactly
as nominal.

*Monte Carlo.*  ``reps`` independent noise realisations (``vmap`` over PRNG keys) give the mean
and spread of the errors; the empirical spread of :math:`\hat l` is set beside the reported
``std_total``.  They also evaluate a variant of the position fit that subtracts the static
reading of the same configuration (``static_acc``), which cancels the leak of the orientation
error into the centripetal signal.

**Payoff: the TCP estimate.**  The planar two-link robot stands for the six-axis robot's axes
2–3 with the wrist at zero; a six-axis mounting error maps onto the planar mount
(``acc_pos``, ``acc_angle``) through the link-2 axes in flange coordinates
(:mod:`jaxfusion.calibration.planar`: :func:`~jaxfusion.calibration.link2_axes`,
:func:`~jaxfusion.calibration.planar_from_sixaxis`,
:func:`~jaxfusion.calibration.sixaxis_from_planar`).

The payoff scenario ``SIM3-cal`` is SIM3's accelerometer-model error (mount 1 cm along the
link, −0.5 cm along its normal, 2° turned; :func:`jaxfusion.sim.sim3`).  Its first variant
leaves out SIM3's motor-angle and accelerometer biases (the estimator has no bias states, so a
bias adds the same uncompensated error to every run and blurs the comparison); the second
keeps them (small/full only).  For each seed mounting as the nominal one, the six-axis sensor
is mounted with the *same* in-plane error (:func:`~jaxfusion.calibration.sixaxis_from_planar`),
calibrated as above, and the *estimated* mount is mapped back to the planar
``acc_pos``/``acc_angle``.  The EKF
(model 1, no bias states, default Q and R, DESIGN.md §5 OBS1) then runs on one SIM3-cal
record with (a) the nominal mount, (b) each calibrated mount, (c) the true mount (the best
case); the table reports the TCP RMSE [mm] on the evaluation part.

**Implementation note.**  On a CPU with few cores jaxlib's batched LAPACK kernels can
deadlock when two of them run concurrently inside one executable (each waits on the intra-op
thread pool the other occupies), as a ``vmap`` of :func:`~jaxfusion.calibration.fit_position`
(independent batched QR and SVD) does.  The study therefore ``vmap`` s the simulations and the
orientation fit (one chain of LAPACK calls) and fits the positions one experiment at a time.
"""

from __future__ import annotations

import math
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..calibration import (
    AccelerometerErrors,
    LinkAxes,
    fit_orientation,
    fit_position,
    link2_axes,
    matrix_from_rotvec,
    planar_from_sixaxis,
    rotation_angle,
    rotation_configs,
    seed_mounts,
    simulate_rotation,
    simulate_static,
    sixaxis_from_planar,
    static_poses,
)
from ..models import nonlinear
from ..robot.params import TwoLinkFlexible
from ..robot.sixaxis import SensorMount, SixAxisDH
from ..sim import Scenario, SensorNoise, make_trajectory, sim3, simulate_jit
from ..sim.trajectory import default_path
from ._common import tcp_rmse, write_study
from ._figures import calibration_figures
from ._tables import calibration_table
from .sizes import check_size, short_path

__all__ = [
    "SEED_RESULTS",
    "MountingResult",
    "MonteCarloMounting",
    "MonteCarlo",
    "CalibratedMount",
    "PayoffRun",
    "Payoff",
    "CalibrationStudyResult",
    "calibration_settings",
    "true_mounts",
    "calibration_study",
    "format_table",
]

# The seed's results on the real robot (slides, "Skattad position" and the quaternion-angle
# table): orientation error against the nominal rotation [deg], estimated position l̂, its
# difference from the hand-measured position Δ = l̂ − l^M, and the standard deviation [cm].
SEED_RESULTS = {
    "angle_deg": (1.4, 1.8, 5.8, 2.4, 6.0),
    "l_cm": ((35.2, 6.3, 15.5), (14.2, 5.8, 16.9), (36.3, 6.3, 21.4), (29.2, 1.6, 5.9),
             (34.8, -3.9, 16.5)),
    "delta_cm": ((0.2, 2.3, -1.0), (-0.3, -1.2, 1.8), (-1.7, 2.3, -1.6), (2.2, 1.6, 0.4),
                 (-0.7, 0.1, 1.0)),
    "std_cm": ((0.4, 0.5, 0.5), (0.3, 0.3, 0.3), (0.5, 0.6, 0.6), (0.4, 0.4, 0.4),
               (0.5, 0.6, 0.6)),
}  # fmt: skip

_DEVIATIONS = ("seed", "none")
_AXIS_KEY = 20240611  # fixed: the (unknown) axes of the seed's mounting deviations


class MountingResult(NamedTuple):
    """One calibration (the seed's experiment) of mounting ``test`` (1..5).

    Angles [deg]: the estimated rotation against the true and the nominal one, and the
    reported standard deviation ``(3,)`` of the rotation-vector error; ``R`` ``(3, 3)`` and
    ``kappa`` the fitted orientation and scale.  Positions ``(3,)`` in flange coordinates
    [cm]: the estimate ``l_cm``, ``err_cm = l̂ − l_true`` (and its norm), ``delta_cm = l̂ − l^M``,
    the reported ``std_cm`` (residuals) and ``std_total_cm`` (with the orientation
    uncertainty).  The nominal and true mounts and the seed's numbers for this mounting.
    """

    test: int
    angle_true_deg: float
    angle_nominal_deg: float
    rotvec_std_deg: np.ndarray
    R: np.ndarray
    kappa: float
    l_cm: np.ndarray
    err_cm: np.ndarray
    err_norm_cm: float
    delta_cm: np.ndarray
    std_cm: np.ndarray
    std_total_cm: np.ndarray
    nominal_R: np.ndarray
    nominal_p_cm: np.ndarray
    true_R: np.ndarray
    true_p_cm: np.ndarray
    seed_angle_deg: float
    seed_l_cm: tuple
    seed_delta_cm: tuple
    seed_std_cm: tuple


class MonteCarloMounting(NamedTuple):
    r"""Mean and std over the repetitions of mounting ``test`` 's orientation error [deg] and
    position-error norm [cm], the empirical std of :math:`\hat l` ``(3,)`` beside the RMS of
    the reported ``std_total`` ``(3,)`` [cm], and the position error with the static
    reference (``fit_position(..., static_acc=...)``) [cm]."""

    test: int
    angle_true_deg_mean: float
    angle_true_deg_std: float
    err_norm_cm_mean: float
    err_norm_cm_std: float
    l_std_empirical_cm: np.ndarray
    std_total_rms_cm: np.ndarray
    static_ref_err_norm_cm_mean: float
    static_ref_err_norm_cm_std: float


class MonteCarlo(NamedTuple):
    """``reps`` noise realisations per mounting: one :class:`MonteCarloMounting` each."""

    reps: int
    mountings: tuple[MonteCarloMounting, ...]


class CalibratedMount(NamedTuple):
    """The calibrated six-axis mount of payoff mounting ``test``, mapped to the planar mount
    error (``dpos_mm`` ``(2,)`` along/normal to link 2, ``dangle_deg``) and its residual
    against the true planar mount error."""

    test: int
    dpos_mm: np.ndarray
    dangle_deg: float
    residual_dpos_mm: np.ndarray
    residual_dangle_deg: float


class PayoffRun(NamedTuple):
    """TCP RMSE [mm] of the EKF on one SIM3-cal record with the nominal mount, each
    calibrated mount (one per mounting) and the true mount."""

    scenario: str
    biases: bool
    samples: int
    eval_samples: int
    rmse_nominal_mm: float
    rmse_calibrated_mm: tuple[float, ...]
    rmse_true_mm: float


class Payoff(NamedTuple):
    """The payoff: the true planar mount error (``mount_dpos_mm`` ``(2,)``,
    ``mount_dangle_deg``), the link-2 axes in flange coordinates, one
    :class:`CalibratedMount` per mounting and one :class:`PayoffRun` per SIM3-cal variant."""

    mount_dpos_mm: np.ndarray
    mount_dangle_deg: float
    link_axes: LinkAxes
    calibrated: tuple[CalibratedMount, ...]
    runs: tuple[PayoffRun, ...]


class CalibrationStudyResult(NamedTuple):
    """:func:`calibration_study`'s result: the settings (plain numbers), one
    :class:`MountingResult` per mounting, the :class:`MonteCarlo` summary (``None`` at
    ``reps = 1``), the :class:`Payoff`, the wall time of each stage [s] and the files."""

    size: str
    seed: int
    mount_deviation: str
    settings: dict
    mountings: tuple[MountingResult, ...]
    monte_carlo: MonteCarlo | None
    payoff: Payoff
    timing_s: dict
    files: tuple[str, ...] = ()


def calibration_settings(size: str) -> dict:
    """Sizes of the calibration study.

    The calibration experiment is the same at every size (six poses × ``samples_per_pose``
    static readings; three configurations × ``rotation_s`` s at ``rate`` Hz and ``omega``
    rad/s); ``size`` sets the Monte Carlo repetitions ``reps``, the payoff's TCP path and
    whether the payoff also runs the SIM3-cal variant with biases.

    Args:
        size: ``"tiny"`` (tests), ``"small"`` (``make demo``) or ``"full"``.

    Raises:
        ValueError: unknown ``size``.
    """
    check_size(size)
    common = {"samples_per_pose": 100, "rotation_s": 2.0, "rate": 100.0, "omega": 1.0}
    if size == "tiny":
        return {**common, "reps": 1, "path": short_path(0.4, 2), "with_biases": False}
    if size == "small":
        return {**common, "reps": 20, "path": short_path(1.0, 3), "with_biases": True}
    return {**common, "reps": 200, "path": default_path(), "with_biases": True}


def true_mounts(mount_deviation: str = "seed") -> tuple[SensorMount, ...]:
    r"""The simulated true mountings of the seed's five tests.

    ``"seed"``: test ``i``'s nominal rotation turned by the seed's angle :math:`\vartheta_i`
    (1.4°, 1.8°, 5.8°, 2.4°, 6.0°) about a fixed random axis (flange axes,
    :math:`R = \exp([\vartheta_i a_i]_\times) R^i_0`) and the seed's estimated position
    :math:`\hat l_i` (= :math:`l^M_i + \Delta_i`); ``"none"``: the nominal mountings.

    Raises:
        ValueError: unknown ``mount_deviation``.
    """
    if mount_deviation not in _DEVIATIONS:
        raise ValueError(f"mount_deviation must be one of {_DEVIATIONS}, got {mount_deviation!r}")
    nominal = seed_mounts()
    if mount_deviation == "none":
        return nominal
    a = np.array(jax.random.normal(jax.random.PRNGKey(_AXIS_KEY), (5, 3)), dtype=np.float64)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    out = []
    for i, m in enumerate(nominal):
        w = math.radians(SEED_RESULTS["angle_deg"][i]) * a[i]
        R = matrix_from_rotvec(jnp.asarray(w, dtype=m.R.dtype)) @ m.R
        p = jnp.asarray(SEED_RESULTS["l_cm"][i], dtype=m.p.dtype) / 100.0
        out.append(SensorMount(R=R, p=p))
    return tuple(out)


# ----------------------------------------------------------------------------- calibration


def _stack(mounts):
    return jax.tree.map(lambda *a: jnp.stack(a), *mounts)


@partial(jax.jit, static_argnames=("samples_per_pose", "omega", "duration", "rate"))
def _experiments(robot, mounts, keys, errors, *, samples_per_pose, omega, duration, rate):
    """Simulate both experiments and fit the orientation, batched over (mount, rep):
    ``mounts`` stacked ``(M, ...)``, ``keys`` ``(M, reps)``."""

    def one(m, k):
        k1, k2 = jax.random.split(k)
        st = simulate_static(robot, m, k1, samples_per_pose=samples_per_pose, errors=errors)
        ro = simulate_rotation(
            robot, m, k2, omega=omega, duration=duration, rate=rate, errors=errors
        )
        return st, ro, fit_orientation(st.rho_a, st.rho_s)

    return jax.vmap(jax.vmap(one, in_axes=(None, 0)))(mounts, keys)


def _static_reference(static, rotation):
    """Per rotation sample, the mean static reading of the static pose with the same axes
    2–6 (gravity lies along axis 1, so the reading does not depend on ``q1``)."""
    poses = np.asarray(static_poses())
    configs = np.asarray(rotation_configs())
    match = []
    for c in configs:
        hit = np.flatnonzero(np.all(np.abs(poses[:, 1:] - c[1:]) < 1e-12, axis=1))
        if hit.size == 0:  # pragma: no cover - the defaults always match
            raise ValueError("a rotation configuration has no static pose with the same axes 2-6")
        match.append(hit[0])
    pose = np.asarray(static.pose)
    acc = np.asarray(static.rho_a)
    mean = np.stack([acc[pose == j].mean(0) for j in match])
    return jnp.asarray(mean[np.asarray(rotation.config)])


def _take(tree, i, r):
    return jax.tree.map(lambda x: x[i, r], tree)


def _position_fits(robot, st, ro, orient, mounts_idx, reps, static_ref, bar):
    fits, fits_ref = {}, {}
    for i in mounts_idx:
        for r in range(reps):
            ro_ir, o_ir = _take(ro, i, r), _take(orient, i, r)
            fits[i, r] = fit_position(robot, ro_ir.q, ro_ir.acc, ro_ir.omega, o_ir)
            if static_ref:
                ref = _static_reference(_take(st, i, r), ro_ir)
                fits_ref[i, r] = fit_position(
                    robot, ro_ir.q, ro_ir.acc, ro_ir.omega, o_ir, static_acc=ref
                )
            bar.update(1)
    return fits, fits_ref


def _np(x, scale=1.0) -> np.ndarray:
    return scale * np.asarray(x, dtype=np.float64)


def _mounting(i, nom, tru, o, p) -> MountingResult:
    return MountingResult(
        test=i + 1,
        angle_true_deg=float(np.degrees(rotation_angle(tru.R, o.R))),
        angle_nominal_deg=float(np.degrees(rotation_angle(nom.R, o.R))),
        rotvec_std_deg=np.degrees(_np(o.rotvec_std)),
        R=_np(o.R),
        kappa=float(o.kappa),
        l_cm=_np(p.l, 100),
        err_cm=_np(p.l - tru.p, 100),
        err_norm_cm=float(100 * jnp.linalg.norm(p.l - tru.p)),
        delta_cm=_np(p.l - nom.p, 100),
        std_cm=_np(p.std, 100),
        std_total_cm=_np(p.std_total, 100),
        nominal_R=_np(nom.R),
        nominal_p_cm=_np(nom.p, 100),
        true_R=_np(tru.R),
        true_p_cm=_np(tru.p, 100),
        seed_angle_deg=SEED_RESULTS["angle_deg"][i],
        seed_l_cm=SEED_RESULTS["l_cm"][i],
        seed_delta_cm=SEED_RESULTS["delta_cm"][i],
        seed_std_cm=SEED_RESULTS["std_cm"][i],
    )


def _monte_carlo(i, tru, orient, fits, fits_ref, reps) -> MonteCarloMounting:
    Ri = orient.R[i]
    ang = np.degrees(np.asarray(rotation_angle(jnp.broadcast_to(tru.R, Ri.shape), Ri)))
    L = np.stack([np.asarray(fits[i, r].l) for r in range(reps)])
    S = np.stack([np.asarray(fits[i, r].std_total) for r in range(reps)])
    e = 100 * np.linalg.norm(L - np.asarray(tru.p), axis=1)
    Lr = np.stack([np.asarray(fits_ref[i, r].l) for r in range(reps)])
    er = 100 * np.linalg.norm(Lr - np.asarray(tru.p), axis=1)
    return MonteCarloMounting(
        test=i + 1,
        angle_true_deg_mean=float(ang.mean()),
        angle_true_deg_std=float(ang.std(ddof=1)),
        err_norm_cm_mean=float(e.mean()),
        err_norm_cm_std=float(e.std(ddof=1)),
        l_std_empirical_cm=100 * L.std(0, ddof=1),
        std_total_rms_cm=100 * np.sqrt(np.mean(S**2, 0)),
        static_ref_err_norm_cm_mean=float(er.mean()),
        static_ref_err_norm_cm_std=float(er.std(ddof=1)),
    )


# ----------------------------------------------------------------------------- payoff


def _payoff_scenarios(with_biases: bool):
    s3 = sim3()
    nominal = s3.nominal
    dpos = s3.true.acc_pos - nominal.acc_pos
    dangle = s3.true.acc_angle - nominal.acc_angle
    clean_true = s3.true.replace(acc_bias=jnp.zeros(2))
    clean_noise = SensorNoise(
        qm_std=s3.noise.qm_std,
        acc_std=s3.noise.acc_std,
        torque_std=s3.noise.torque_std,
        qm_bias=jnp.zeros(2),
    )
    clean = Scenario(name="SIM3-cal", true=clean_true, nominal=nominal, noise=clean_noise)
    out = [("SIM3-cal", False, clean)]
    if with_biases:
        biased = Scenario(name="SIM3-cal", true=s3.true, nominal=nominal, noise=s3.noise)
        out.append(("SIM3-cal + biases", True, biased))
    return nominal, dpos, dangle, out


def _planar(base: TwoLinkFlexible, dpos, dangle) -> TwoLinkFlexible:
    return base.replace(acc_pos=base.acc_pos + dpos, acc_angle=base.acc_angle + dangle)


def _ekf_rmse(robot: TwoLinkFlexible, sc: Scenario, traj, log) -> float:
    model = nonlinear(robot, sc.Ts, bias=False, qa0=traj.qa[0])
    return tcp_rmse(model, robot, log)


# ----------------------------------------------------------------------------- the study


def calibration_study(
    size: str = "small",
    out: str | None = None,
    seed: int = 0,
    progress: bool = True,
    *,
    mount_deviation: str = "seed",
) -> CalibrationStudyResult:
    r"""Calibrate the seed's five mountings in simulation and measure the payoff (module
    docstring).

    Args:
        size: ``"tiny"``, ``"small"`` or ``"full"`` (:func:`calibration_settings`).
        out: folder for ``calibration.md``, ``calibration.json``, ``calibration_errors.png``
            and ``calibration_payoff.png``; ``None`` writes nothing.
        seed: integer seed of all PRNG keys (sensor noise of the calibration and the
            SIM3-cal record).
        progress: show tqdm progress bars.
        mount_deviation: ``"seed"`` (true mountings off the nominal by the seed's numbers) or
            ``"none"`` (:func:`true_mounts`).

    Returns:
        :class:`CalibrationStudyResult`.

    Raises:
        ValueError: unknown ``size`` or ``mount_deviation``.
    """
    cfg = calibration_settings(size)
    true6 = true_mounts(mount_deviation)
    nominal6 = seed_mounts()
    robot6 = SixAxisDH()
    axes = link2_axes(robot6)
    errors = AccelerometerErrors.typical()
    reps = int(cfg["reps"])
    timing = {}
    key_cal, key_sim = jax.random.split(jax.random.PRNGKey(int(seed)))

    # payoff mounts: each nominal mounting with SIM3's in-plane mount error
    nominal2, dpos3, dangle3, variants = _payoff_scenarios(cfg["with_biases"])
    pay6 = tuple(sixaxis_from_planar(m, dpos3, dangle3, axes=axes) for m in nominal6)
    mounts = _stack(true6 + pay6)
    M = len(true6) + len(pay6)
    keys = jax.random.split(key_cal, (M, reps))

    t0 = time.perf_counter()
    stages = tqdm(total=3, desc="calibration", disable=not progress)
    stages.set_postfix_str("simulate + fit orientation")
    st, ro, orient = _experiments(
        robot6,
        mounts,
        keys,
        errors,
        samples_per_pose=int(cfg["samples_per_pose"]),
        omega=float(cfg["omega"]),
        duration=float(cfg["rotation_s"]),
        rate=float(cfg["rate"]),
    )
    jax.block_until_ready(orient)
    timing["experiments_and_orientation"] = time.perf_counter() - t0
    stages.update(1)

    t0 = time.perf_counter()
    stages.set_postfix_str("fit positions")
    n_fit = len(true6) * reps + len(pay6)
    with tqdm(total=n_fit, desc="position fits", disable=not progress, leave=False) as bar:
        fits, fits_ref = _position_fits(
            robot6, st, ro, orient, range(len(true6)), reps, reps > 1, bar
        )
        pay_fits, _ = _position_fits(robot6, st, ro, orient, range(len(true6), M), 1, False, bar)
    timing["position_fits"] = time.perf_counter() - t0
    stages.update(1)

    mountings = tuple(
        _mounting(i, nom, tru, _take(orient, i, 0), fits[i, 0])
        for i, (nom, tru) in enumerate(zip(nominal6, true6, strict=True))
    )
    monte_carlo = None
    if reps > 1:
        monte_carlo = MonteCarlo(reps, tuple(
            _monte_carlo(i, tru, orient, fits, fits_ref, reps) for i, tru in enumerate(true6)
        ))  # fmt: skip

    # payoff: map each estimated mount back to the planar robot, run the EKF
    t0 = time.perf_counter()
    stages.set_postfix_str("payoff: SIM3-cal + EKF")
    calibrated = []
    for j, nom in enumerate(nominal6):
        i = len(true6) + j
        est = SensorMount(R=_take(orient, i, 0).R, p=pay_fits[i, 0].l)
        calibrated.append(planar_from_sixaxis(nom, est, axes=axes))
    traj = make_trajectory(nominal2, variants[0][2].Ts, cfg["path"])
    runs = []
    jobs = tqdm(total=len(variants) * (len(calibrated) + 2), desc="payoff EKF",
                disable=not progress, leave=False)  # fmt: skip
    for name, biased, sc in variants:
        log = simulate_jit(sc, traj, key_sim)
        rmse_nominal = _ekf_rmse(nominal2, sc, traj, log)
        jobs.update(1)
        rmse_cal = []
        for dpos, dangle in calibrated:
            rmse_cal.append(_ekf_rmse(_planar(nominal2, dpos, dangle), sc, traj, log))
            jobs.update(1)
        rmse_true = _ekf_rmse(_planar(nominal2, dpos3, dangle3), sc, traj, log)
        jobs.update(1)
        runs.append(
            PayoffRun(
                scenario=name,
                biases=biased,
                samples=int(log.t.shape[0]),
                eval_samples=int(np.asarray(log.eval_mask).sum()),
                rmse_nominal_mm=rmse_nominal,
                rmse_calibrated_mm=tuple(rmse_cal),
                rmse_true_mm=rmse_true,
            )
        )
    jobs.close()
    timing["payoff"] = time.perf_counter() - t0
    stages.update(1)
    stages.close()

    payoff = Payoff(
        mount_dpos_mm=_np(dpos3, 1000),
        mount_dangle_deg=float(np.degrees(dangle3)),
        link_axes=LinkAxes(*(_np(v) for v in axes)),
        calibrated=tuple(
            CalibratedMount(
                test=j + 1,
                dpos_mm=_np(dp, 1000),
                dangle_deg=float(np.degrees(da)),
                residual_dpos_mm=_np(dp - dpos3, 1000),
                residual_dangle_deg=float(np.degrees(da - dangle3)),
            )
            for j, (dp, da) in enumerate(calibrated)
        ),
        runs=tuple(runs),
    )
    settings = {k: v for k, v in cfg.items() if k != "path"}
    settings.update(
        path_points=np.asarray(cfg["path"].points).tolist(),
        errors={
            "scale": float(errors.scale),
            "bias": np.asarray(errors.bias).tolist(),
            "noise_std": float(errors.noise_std),
        },
    )
    result = CalibrationStudyResult(
        size, int(seed), mount_deviation, settings, mountings, monte_carlo, payoff, timing
    )
    if out is not None:
        result = result._replace(files=_write(result, out))
    return result


format_table = calibration_table


def _write(result: CalibrationStudyResult, out: str) -> tuple[str, ...]:
    data = {k: v for k, v in result._asdict().items() if k != "files"}
    table = ("calibration.md", format_table(result) + "\n")
    return write_study(
        out, table, ("calibration.json", data), lambda: calibration_figures(result, out)
    )
