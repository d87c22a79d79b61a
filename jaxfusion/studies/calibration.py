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
2–3 with the wrist at zero (:math:`q_4 = q_5 = q_6 = 0`): planar joint 1 is axis 2, planar
joint 2 is axis 3, and planar link 2 is the rigid body from axis 3 through the wrist to the
TCP (here the flange origin, ``tool0``).  The correspondence of axes, all constant in flange
coordinates while the wrist is at zero (:func:`link2_axes`):

* the arm-plane normal :math:`n_p` — the joint-2 axis, signed so that a positive planar angle
  is a right-handed turn about it (it turns the outward horizontal toward +z); for the
  default robot :math:`n_p = -y_f` (= base :math:`-y`);
* the link axis :math:`u` — from axis 3 to the TCP, projected into the arm plane; for the
  default robot :math:`u = (-0.1319, 0, 0.9913)` in flange axes, i.e. flange :math:`z`
  tilted 7.6° by the elbow offset :math:`a_3 = 0.175` m;
* the link normal :math:`n = n_p\times u` (:math:`u` turned +90° toward +z), for the default
  robot :math:`(-0.9913, 0, -0.1319)\approx -x_f`.

A mounting error then maps onto the planar mount (``acc_pos`` = along link 2, along its
normal; ``acc_angle``) as

.. math::

    \Delta\,{\rm acc\_pos} = \big(u\cdot\Delta p,\; n\cdot\Delta p\big), \qquad
    \Delta\,{\rm acc\_angle} = n_p\cdot{\rm Log}\big(R\,R_0^T\big),

with :math:`\Delta p = p - p_0` the position change in flange coordinates and
:math:`R R_0^T` the rotation from the nominal to the actual sensor axes in flange axes
(:func:`planar_from_sixaxis`).  The out-of-plane offset :math:`n_p\cdot\Delta p` and the
tilts out of the plane have no planar counterpart and are dropped (first order for the
rotation).  The inverse, :func:`sixaxis_from_planar`, is :math:`p = p_0 + \Delta a\,u +
\Delta b\,n`, :math:`R = \exp([\Delta\varphi\,n_p]_\times) R_0` — an exact round trip for
in-plane errors.  Only *errors* are mapped: the planar robot's nominal mount (1.20 m along the
link, 5 cm off it) is not the seed's brackets, so absolute positions are not compared.

The payoff scenario ``SIM3-cal`` is SIM3's accelerometer-model error (mount 1 cm along the
link, −0.5 cm along its normal, 2° turned; :func:`jaxfusion.sim.sim3`).  Its first variant
leaves out SIM3's motor-angle and accelerometer biases (the estimator has no bias states, so a
bias adds the same uncompensated error to every run and blurs the comparison); the second
keeps them (small/full only).  For each seed mounting as the nominal one, the six-axis sensor
is mounted with the *same* in-plane error (:func:`sixaxis_from_planar`), calibrated as above,
and the *estimated* mount is mapped back to the planar ``acc_pos``/``acc_angle``.  The EKF
(model 1, no bias states, default Q and R, DESIGN.md §5 OBS1) then runs on one SIM3-cal
record with (a) the nominal mount, (b) each calibrated mount, (c) the true mount (the best
case); the table reports the TCP RMSE [mm] on the evaluation part.

**Implementation note.**  On a CPU with few cores jaxlib 0.10's batched LAPACK kernels can
deadlock when two of them run concurrently inside one executable (each waits on the intra-op
thread pool the other occupies); a ``vmap`` of :func:`~jaxfusion.calibration.fit_position`
(independent batched QR and SVD) hangs in about half the runs on a two-core machine.  The
study therefore ``vmap`` s the simulations and the orientation fit (one chain of LAPACK calls)
and fits the positions one experiment at a time.
"""

from __future__ import annotations

import json
import math
import os
import time
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .._checks import as_array
from .._types import Array, ArrayLike, Float
from ..calibration import (
    AccelerometerErrors,
    fit_orientation,
    fit_position,
    matrix_from_rotvec,
    rotation_angle,
    rotation_configs,
    rotvec_from_matrix,
    seed_mounts,
    simulate_rotation,
    simulate_static,
    static_poses,
)
from ..models import nonlinear
from ..robot.params import TwoLinkFlexible
from ..robot.sixaxis import SensorMount, SixAxisDH, dh_transform
from ..sim import Scenario, SensorNoise, make_trajectory, sim3, simulate_jit
from ..sim.trajectory import default_path
from . import _plot
from .covariance import tcp_rmse
from .sizes import check_size, short_path

__all__ = [
    "SEED_RESULTS",
    "LinkAxes",
    "calibration_settings",
    "link2_axes",
    "planar_from_sixaxis",
    "sixaxis_from_planar",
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


# ----------------------------------------------------------------------------- the mapping


class LinkAxes(NamedTuple):
    """Planar link-2 axes in flange coordinates (:func:`link2_axes`), each ``(3,)``.

    Fields: ``along`` (:math:`u`, axis 3 → TCP), ``normal`` (:math:`n = n_p\\times u`),
    ``plane_normal`` (:math:`n_p`, the positive planar rotation axis), all unit vectors;
    ``joint3`` the point on axis 3 in the arm plane [m] (flange coordinates)."""

    along: Array
    normal: Array
    plane_normal: Array
    joint3: Array


def _frames(robot: SixAxisDH, q):
    theta = q + robot.theta_offset
    T = jnp.eye(4, dtype=theta.dtype)
    out = []
    for i in range(6):
        T = T @ dh_transform(theta[i], robot.d[i], robot.a[i], robot.alpha[i])
        out.append(T)
    return out


@jax.jit
def _axes_geometry(robot, q6, tcp):
    """Joint-2 and joint-3 axes, the point ``o_2`` on axis 3, the flange pose and the TCP at
    ``q6``, and the sign test of the plane normal at ``q2 = q3 = 0`` (base frame)."""
    T = _frames(robot, q6)
    z1, z2, o2 = T[0][:3, 2], T[1][:3, 2], T[1][:3, 3]
    Rf, pf = T[5][:3, :3], T[5][:3, 3]
    t = pf + Rf @ tcp
    # planar +x is the forward horizontal, axis 1 -> TCP at q2 = q3 = 0
    Tz = _frames(robot, q6.at[1:3].set(0.0))
    r_out = (Tz[5][:3, 3] + Tz[5][:3, :3] @ tcp).at[2].set(0.0)
    ez = jnp.zeros(3, dtype=t.dtype).at[2].set(1.0)
    return z1, z2, o2, Rf, pf, t, jnp.dot(Tz[0][:3, 2], jnp.cross(r_out, ez))


def link2_axes(
    robot: SixAxisDH | None = None,
    tcp: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
    q: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
) -> LinkAxes:
    r"""The planar robot's link-2 axes seen from the six-axis flange (module docstring).

    With the wrist at zero the flange is rigid on the forearm (DH link 3), so in flange
    coordinates these are constants.  From the DH frames at :math:`q = (q_{1..3}, 0, 0, 0)`:
    joint 2 turns about :math:`z_1`, joint 3 about :math:`z_2` through :math:`o_2`;

    .. math::

        n_p = \pm R_f^T z_1 \ \text{(signed so that } n_p\times r_{out} \text{ points up)},
        \quad u = \frac{\Pi(t - o_2)}{|\Pi(t - o_2)|}, \quad n = n_p\times u,

    with :math:`t` the TCP, :math:`r_{out}` the horizontal direction from axis 1 to the TCP
    at :math:`q_2 = q_3 = 0` (the planar +x: "forward" at the robot's zero pose) and
    :math:`\Pi = I - n_pn_p^T`, all expressed in flange axes (:math:`R_f^T(\cdot - p_f)`).

    Args:
        robot: the DH table (default :class:`SixAxisDH`).  Axes 2 and 3 must be parallel.
        tcp: ``(3,)`` the planar TCP in flange coordinates [m] (default the flange origin).
        q: ``(3,)`` angles of axes 1–3 at which the axes are evaluated [rad]; the result does
            not depend on them (the tests check this).

    Returns:
        :class:`LinkAxes`.

    Raises:
        ValueError: wrong shapes, axes 2 and 3 not parallel (no arm plane), or the TCP on
            axis 1 at ``q2 = q3 = 0``.
    """
    robot = SixAxisDH() if robot is None else robot
    tcp = as_array("tcp", tcp, shape=(3,)).astype(robot.a.dtype)
    q3 = as_array("q", q, shape=(3,)).astype(robot.a.dtype)
    q6 = jnp.concatenate([q3, jnp.zeros(3, dtype=q3.dtype)])
    z1, z2, o2, Rf, pf, t, s = _axes_geometry(robot, q6, tcp)
    if float(jnp.linalg.norm(jnp.cross(z1, z2))) > 1e-9:
        raise ValueError("robot: axes 2 and 3 must be parallel for a planar arm (a, alpha)")
    if abs(float(s)) < 1e-9:
        raise ValueError("robot: the TCP lies on axis 1 at q2 = q3 = 0, so 'forward' is undefined")
    npl = math.copysign(1.0, float(s)) * z1
    d = t - o2
    d = d - jnp.dot(d, npl) * npl
    u = d / jnp.linalg.norm(d)
    n = jnp.cross(npl, u)
    to_f = lambda v: Rf.T @ v
    return LinkAxes(along=to_f(u), normal=to_f(n), plane_normal=to_f(npl), joint3=Rf.T @ (o2 - pf))


def planar_from_sixaxis(
    nominal: SensorMount, mount: SensorMount, robot: SixAxisDH | None = None, *, axes=None
) -> tuple[Float[Array, "2"], Float[Array, ""]]:
    r"""Map a six-axis mount's deviation from ``nominal`` onto the planar robot's mount.

    .. math::

        \Delta{\rm acc\_pos} = (u\cdot\Delta p,\ n\cdot\Delta p), \quad
        \Delta{\rm acc\_angle} = n_p\cdot{\rm Log}(R R_0^T), \qquad \Delta p = p - p_0,

    (:func:`link2_axes`; out-of-plane parts dropped).  Add the result to a planar robot's
    ``acc_pos`` and ``acc_angle``.

    Args:
        nominal: the nominal mount :math:`(R_0, p_0)` (flange frame).
        mount: the actual or estimated mount :math:`(R, p)`.
        robot: the DH table (default :class:`SixAxisDH`); ignored when ``axes`` is given.
        axes: precomputed :class:`LinkAxes`.

    Returns:
        ``(dpos, dangle)``: ``(2,)`` [m] (along link 2, along its normal) and ``()`` [rad].
    """
    ax = link2_axes(robot) if axes is None else axes
    dp = mount.p - nominal.p
    dpos = jnp.stack([jnp.dot(ax.along, dp), jnp.dot(ax.normal, dp)])
    dangle = jnp.dot(ax.plane_normal, rotvec_from_matrix(mount.R @ nominal.R.T))
    return dpos, dangle


def sixaxis_from_planar(
    nominal: SensorMount,
    dpos: Float[ArrayLike, "2"],
    dangle: float,
    robot: SixAxisDH | None = None,
    *,
    axes=None,
) -> SensorMount:
    r"""The six-axis mount that deviates from ``nominal`` by a planar mount error:
    :math:`p = p_0 + \Delta a\,u + \Delta b\,n`, :math:`R = \exp([\Delta\varphi\,n_p]_\times)
    R_0` (inverse of :func:`planar_from_sixaxis`).

    Args:
        nominal: the nominal mount.
        dpos: ``(2,)`` change of ``acc_pos`` [m] (along link 2, along its normal).
        dangle: change of ``acc_angle`` [rad].
        robot: the DH table (default :class:`SixAxisDH`); ignored when ``axes`` is given.
        axes: precomputed :class:`LinkAxes`.
    """
    ax = link2_axes(robot) if axes is None else axes
    dpos = as_array("dpos", dpos, shape=(2,)).astype(nominal.p.dtype)
    dangle = as_array("dangle", dangle, shape=()).astype(nominal.p.dtype)
    p = nominal.p + dpos[0] * ax.along + dpos[1] * ax.normal
    R = matrix_from_rotvec(dangle * ax.plane_normal) @ nominal.R
    return SensorMount(R=R, p=p)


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


def _vec(x, scale=1.0):
    return [float(v) * scale for v in np.asarray(x).reshape(-1)]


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
) -> dict:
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
        dict with ``size``, ``seed``, ``mount_deviation``, ``settings`` (plain numbers),
        ``mountings`` (five dicts, one calibration each — the seed's experiment: angles in
        degrees, positions in cm, ``err_cm = l̂ − l_true``, ``delta_cm = l̂ − l^M``, ``std_cm``,
        ``std_total_cm``, the nominal and true mounts and the seed's numbers under ``seed``),
        ``monte_carlo`` (``None`` at ``reps = 1``; else per mounting the mean and std over the
        repetitions of the orientation error [deg] and position-error norm [cm], the empirical
        std of :math:`\hat l` beside the RMS of ``std_total`` [cm], and the position error with
        the static reference), ``payoff`` (the mapped mount error and, per SIM3-cal variant,
        the TCP RMSE [mm] with the nominal, each calibrated, and the true mount), ``timing_s``
        and, with ``out``, ``files``.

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
    table_idx = list(range(len(true6)))
    n_fit = len(true6) * reps + len(pay6)
    with tqdm(total=n_fit, desc="position fits", disable=not progress, leave=False) as bar:
        fits, fits_ref = _position_fits(robot6, st, ro, orient, table_idx, reps, reps > 1, bar)
        pay_fits, _ = _position_fits(robot6, st, ro, orient, range(len(true6), M), 1, False, bar)
    timing["position_fits"] = time.perf_counter() - t0
    stages.update(1)

    mountings = []
    for i, (nom, tru) in enumerate(zip(nominal6, true6, strict=True)):
        o, p = _take(orient, i, 0), fits[i, 0]
        mountings.append(
            {
                "test": i + 1,
                "angle_true_deg": float(np.degrees(rotation_angle(tru.R, o.R))),
                "angle_nominal_deg": float(np.degrees(rotation_angle(nom.R, o.R))),
                "R": np.asarray(o.R).tolist(),
                "kappa": float(o.kappa),
                "l_cm": _vec(p.l, 100),
                "err_cm": _vec(p.l - tru.p, 100),
                "err_norm_cm": float(100 * jnp.linalg.norm(p.l - tru.p)),
                "delta_cm": _vec(p.l - nom.p, 100),
                "std_cm": _vec(p.std, 100),
                "std_total_cm": _vec(p.std_total, 100),
                "nominal": {"R": np.asarray(nom.R).tolist(), "p_cm": _vec(nom.p, 100)},
                "true": {"R": np.asarray(tru.R).tolist(), "p_cm": _vec(tru.p, 100)},
                "seed": {
                    k: (v[i] if k == "angle_deg" else list(v[i])) for k, v in SEED_RESULTS.items()
                },
            }
        )

    monte_carlo = None
    if reps > 1:
        monte_carlo = {"reps": reps, "mountings": []}
        for i, tru in enumerate(true6):
            Ri = orient.R[i]
            ang = np.degrees(np.asarray(rotation_angle(jnp.broadcast_to(tru.R, Ri.shape), Ri)))
            L = np.stack([np.asarray(fits[i, r].l) for r in range(reps)])
            S = np.stack([np.asarray(fits[i, r].std_total) for r in range(reps)])
            e = 100 * np.linalg.norm(L - np.asarray(tru.p), axis=1)
            Lr = np.stack([np.asarray(fits_ref[i, r].l) for r in range(reps)])
            er = 100 * np.linalg.norm(Lr - np.asarray(tru.p), axis=1)
            monte_carlo["mountings"].append(
                {
                    "test": i + 1,
                    "angle_true_deg_mean": float(ang.mean()),
                    "angle_true_deg_std": float(ang.std(ddof=1)),
                    "err_norm_cm_mean": float(e.mean()),
                    "err_norm_cm_std": float(e.std(ddof=1)),
                    "l_std_empirical_cm": _vec(L.std(0, ddof=1), 100),
                    "std_total_rms_cm": _vec(np.sqrt(np.mean(S**2, 0)), 100),
                    "static_ref_err_norm_cm_mean": float(er.mean()),
                    "static_ref_err_norm_cm_std": float(er.std(ddof=1)),
                }
            )

    # payoff: map each estimated mount back to the planar robot, run the EKF
    t0 = time.perf_counter()
    stages.set_postfix_str("payoff: SIM3-cal + EKF")
    calibrated = []
    for j, nom in enumerate(nominal6):
        i = len(true6) + j
        est = SensorMount(R=_take(orient, i, 0).R, p=pay_fits[i, 0].l)
        dpos, dangle = planar_from_sixaxis(nom, est, axes=axes)
        calibrated.append((dpos, dangle))
    traj = make_trajectory(nominal2, variants[0][2].Ts, cfg["path"])
    runs = []
    jobs = tqdm(
        total=len(variants) * (len(calibrated) + 2),
        desc="payoff EKF",
        disable=not progress,
        leave=False,
    )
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
            {
                "scenario": name,
                "biases": biased,
                "samples": int(log.t.shape[0]),
                "eval_samples": int(np.asarray(log.eval_mask).sum()),
                "rmse_mm": {"nominal": rmse_nominal, "calibrated": rmse_cal, "true": rmse_true},
            }
        )
    jobs.close()
    timing["payoff"] = time.perf_counter() - t0
    stages.update(1)
    stages.close()

    payoff = {
        "mount_error": {"dpos_mm": _vec(dpos3, 1000), "dangle_deg": float(np.degrees(dangle3))},
        "link_axes_flange": {k: _vec(v) for k, v in axes._asdict().items()},
        "calibrated": [
            {
                "test": j + 1,
                "dpos_mm": _vec(dp, 1000),
                "dangle_deg": float(np.degrees(da)),
                "residual_dpos_mm": _vec(dp - dpos3, 1000),
                "residual_dangle_deg": float(np.degrees(da - dangle3)),
            }
            for j, (dp, da) in enumerate(calibrated)
        ],
        "runs": runs,
    }
    settings = {k: v for k, v in cfg.items() if k != "path"}
    settings.update(
        path_points=np.asarray(cfg["path"].points).tolist(),
        errors={
            "scale": float(errors.scale),
            "bias": _vec(errors.bias),
            "noise_std": float(errors.noise_std),
        },
    )
    result = {
        "size": size,
        "seed": int(seed),
        "mount_deviation": mount_deviation,
        "settings": settings,
        "mountings": mountings,
        "monte_carlo": monte_carlo,
        "payoff": payoff,
        "timing_s": timing,
    }
    if out is not None:
        result["files"] = _write(result, out)
    return result


# ----------------------------------------------------------------------------- output


def _f3(v, fmt="{:+.1f}") -> str:
    return "(" + ", ".join(fmt.format(x) for x in v) + ")"


def format_table(result: dict) -> str:
    """The study's tables (markdown): orientation and position per mounting with the seed's
    numbers beside them, the Monte Carlo summary (when ``reps > 1``) and the payoff.

    Args:
        result: the dict returned by :func:`calibration_study`.
    """
    ms = result["mountings"]
    dev = (
        "off the nominal by the seed's numbers"
        if result["mount_deviation"] == "seed"
        else "nominal"
    )
    lines = [
        f"Accelerometer calibration, five mountings (size {result['size']}, seed "
        f"{result['seed']}, true mountings {dev})",
        "",
        "Orientation: angle between rotations (quaternion angle) [deg]",
        "",
        "| test | error vs truth | vs nominal | seed (vs nominal) | kappa |",
        "|---|---|---|---|---|",
    ]
    for m in ms:
        lines.append(
            f"| {m['test']} | {m['angle_true_deg']:.3f} | {m['angle_nominal_deg']:.2f} | "
            f"{m['seed']['angle_deg']:.1f} | {m['kappa']:.4f} |"
        )
    lines += [
        "",
        "Position in the flange frame [cm]: estimate, error vs truth, difference from the "
        "nominal l^M, std (residuals) and std_total (with the orientation uncertainty)",
        "",
        "| test | l̂ | l̂ − l_true | l̂ − l^M | std | std_total | seed l̂ | seed Δ = l̂ − l^M "
        "| seed std |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in ms:
        s = m["seed"]
        lines.append(
            f"| {m['test']} | {_f3(m['l_cm'])} | {_f3(m['err_cm'], '{:+.2f}')} | "
            f"{_f3(m['delta_cm'])} | {_f3(m['std_cm'], '{:.2f}')} | "
            f"{_f3(m['std_total_cm'], '{:.2f}')} | {_f3(s['l_cm'])} | {_f3(s['delta_cm'])} | "
            f"{_f3(s['std_cm'], '{:.1f}')} |"
        )
    mc = result["monte_carlo"]
    if mc is not None:
        lines += [
            "",
            f"Monte Carlo over {mc['reps']} noise realisations (mean ± std; std of l̂ across "
            "repetitions beside the RMS of the reported std_total) [deg, cm]",
            "",
            "| test | orientation error | position error ‖l̂ − l_true‖ | empirical std of l̂ "
            "| RMS std_total | position error, static reference |",
            "|---|---|---|---|---|---|",
        ]
        for m in mc["mountings"]:
            lines.append(
                f"| {m['test']} | {m['angle_true_deg_mean']:.3f} ± {m['angle_true_deg_std']:.3f}"
                f" | {m['err_norm_cm_mean']:.2f} ± {m['err_norm_cm_std']:.2f} | "
                f"{_f3(m['l_std_empirical_cm'], '{:.2f}')} | "
                f"{_f3(m['std_total_rms_cm'], '{:.2f}')} | "
                f"{m['static_ref_err_norm_cm_mean']:.2f} ± {m['static_ref_err_norm_cm_std']:.2f} |"
            )
    p = result["payoff"]
    me = p["mount_error"]
    lines += [
        "",
        f"Payoff: TCP RMSE [mm] of the EKF (model 1, no bias states) on SIM3-cal (mount error "
        f"{_f3(me['dpos_mm'])} mm along/normal to link 2, {me['dangle_deg']:.1f} deg), "
        "with the nominal, the calibrated (one per mounting) and the true mount",
        "",
        "| scenario | nominal | "
        + " | ".join(f"calibrated {c['test']}" for c in p["calibrated"])
        + " | true |",
        "|---" * (len(p["calibrated"]) + 3) + "|",
    ]
    for r in p["runs"]:
        x = r["rmse_mm"]
        lines.append(
            f"| {r['scenario']} | {x['nominal']:.4f} | "
            + " | ".join(f"{v:.4f}" for v in x["calibrated"])
            + f" | {x['true']:.4f} |"
        )
    lines += [
        "",
        "Residual planar mount error after calibration (calibrated − true) [mm, deg]",
        "",
        "| mounting | " + " | ".join(str(c["test"]) for c in p["calibrated"]) + " |",
        "|---" * (len(p["calibrated"]) + 1) + "|",
        "| acc_pos | "
        + " | ".join(_f3(c["residual_dpos_mm"], "{:+.2f}") for c in p["calibrated"])
        + " |",
        "| acc_angle | "
        + " | ".join(f"{c['residual_dangle_deg']:+.3f}" for c in p["calibrated"])
        + " |",
    ]
    return "\n".join(lines)


def _write(result: dict, out: str) -> list[str]:
    os.makedirs(out, exist_ok=True)
    files = []
    md = os.path.join(out, "calibration.md")
    with open(md, "w", encoding="utf-8") as fh:
        fh.write(format_table(result) + "\n")
    files.append(md)
    js = os.path.join(out, "calibration.json")
    with open(js, "w", encoding="utf-8") as fh:
        json.dump({k: v for k, v in result.items() if k != "files"}, fh, indent=2)
    files.append(js)

    ms, mc = result["mountings"], result["monte_carlo"]
    tests = np.array([m["test"] for m in ms])
    fig, (ax1, ax2) = _plot.subplots(1, 2, figsize=(11, 4))
    w = 0.27
    seed_ang = [m["seed"]["angle_deg"] for m in ms]
    ang_nom = [m["angle_nominal_deg"] for m in ms]
    std_norm = [float(np.linalg.norm(m["std_total_cm"])) for m in ms]
    if mc is not None:
        mm = mc["mountings"]
        ang, ang_e = [m["angle_true_deg_mean"] for m in mm], [m["angle_true_deg_std"] for m in mm]
        pos, pos_e = [m["err_norm_cm_mean"] for m in mm], [m["err_norm_cm_std"] for m in mm]
        lab = f"mean ± std of {mc['reps']} runs"
    else:
        ang, ang_e = [m["angle_true_deg"] for m in ms], None
        pos, pos_e = [m["err_norm_cm"] for m in ms], None
        lab = "one run"
    ax1.bar(tests - w, ang, w, yerr=ang_e, capsize=3, label=f"vs truth ({lab})")
    ax1.bar(tests, ang_nom, w, label="vs nominal (simulated)")
    ax1.bar(tests + w, seed_ang, w, label="seed, vs nominal")
    ax1.set_yscale("log")
    ax1.set_ylim(top=60 * max(max(seed_ang), max(ang_nom)))
    ax1.set_xlabel("mounting (test)")
    ax1.set_ylabel("orientation error [deg]")
    ax1.set_title("Orientation")
    ax1.legend(fontsize=8, loc="upper left", ncol=2)
    ax1.grid(True, which="both", axis="y", alpha=0.3)
    seed_d = [float(np.linalg.norm(m["seed"]["delta_cm"])) for m in ms]
    d_nom = [float(np.linalg.norm(m["delta_cm"])) for m in ms]
    ax2.bar(tests - w, pos, w, yerr=pos_e, capsize=3, label=f"|l̂ − l_true| ({lab})")
    ax2.plot(tests - w, std_norm, "k_", ms=14, mew=2, label="|std_total| (expected size)")
    ax2.bar(tests, d_nom, w, label="|l̂ − l^M| (simulated)")
    ax2.bar(tests + w, seed_d, w, label="seed |Δ| = |l̂ − l^M|")
    ax2.set_ylim(top=1.6 * max(max(seed_d), max(d_nom)))
    ax2.set_xlabel("mounting (test)")
    ax2.set_ylabel("position error [cm]")
    ax2.set_title("Position")
    ax2.legend(fontsize=8, loc="upper left", ncol=2)
    ax2.grid(True, axis="y", alpha=0.3)
    files.append(_plot.save(fig, os.path.join(out, "calibration_errors.png")))

    p = result["payoff"]
    runs = p["runs"]
    labels = ["nominal"] + [f"cal. {c['test']}" for c in p["calibrated"]] + ["true"]
    fig, ax = _plot.subplots(figsize=(7.5, 3.8))
    x = np.arange(len(labels))
    wb = 0.8 / len(runs)
    for k, r in enumerate(runs):
        v = [r["rmse_mm"]["nominal"], *r["rmse_mm"]["calibrated"], r["rmse_mm"]["true"]]
        ax.bar(x + (k - (len(runs) - 1) / 2) * wb, v, wb, label=r["scenario"])
    ax.set_xticks(x, labels)
    ax.set_yscale("log")
    ax.set_ylabel("TCP RMSE [mm]")
    ax.set_title("EKF (model 1) with the nominal, calibrated and true accelerometer mount")
    ax.grid(True, which="both", axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    files.append(_plot.save(fig, os.path.join(out, "calibration_payoff.png")))
    return files
