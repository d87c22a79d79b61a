r"""Simulated calibration experiments on a :class:`~jaxfusion.robot.sixaxis.SixAxisDH` robot.

Two experiments, as in the seed (DESIGN.md §6):

* **static** — the robot holds ``P`` poses (default: six, each turning one flange axis
  :math:`\pm` up); in each the sensor reads gravity ``samples_per_pose`` times.  The reference
  vectors are :math:`\rho_s = g\,R_f(q)^T e_z` (flange axes);
* **rotation** — in each of ``C`` configurations (default three) axis 1 turns at constant
  speed :math:`\omega` while axes 2–6 are held; the sensor is sampled at ``rate`` Hz.

Sensor model (:class:`AccelerometerErrors`), applied to the ideal reading
:math:`y^0 = R_s^T(\ddot p_s + g e_z)` of :func:`jaxfusion.robot.sixaxis.accelerometer`:

.. math::

    y = s \odot y^0 + b + \sigma\,\varepsilon, \qquad \varepsilon \sim \mathcal N(0, I_3),

with scale ``s`` (a scalar — the seed's model, :math:`\kappa = 1/s` — or per axis ``(3,)``,
which the seed's model cannot represent), bias ``b`` ``(3,)`` and noise level ``sigma``.  With a
scalar ``s`` the exact calibration is :math:`R = R_{f/s}`, :math:`\kappa = 1/s`,
:math:`\rho_0 = -\kappa R b`.

PRNG keys are explicit; every simulator is a pure function of its key, so
``jax.vmap(lambda k: simulate_static(robot, mount, k))(keys)`` runs Monte Carlo batches.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, check_positive
from .._types import Array, Float, PRNGKeyArray
from ..robot.sixaxis import G_DEFAULT, SensorMount, SixAxisDH, accelerometer, fk

__all__ = [
    "AccelerometerErrors",
    "StaticExperiment",
    "RotationExperiment",
    "static_poses",
    "rotation_configs",
    "seed_mounts",
    "simulate_static",
    "simulate_rotation",
    "true_calibration",
]


class AccelerometerErrors(eqx.Module):
    """Sensor errors ``y = scale * y0 + bias + noise_std * N(0, I)`` (module docstring).

    Fields: ``scale`` ``()`` or ``(3,)``, ``bias`` ``(3,)`` [m/s^2], ``noise_std`` ``()``
    [m/s^2] per sample and axis.  The default is an ideal sensor; :meth:`typical` gives
    plausible MEMS-grade values."""

    scale: Float[Array, "..."] = eqx.field(default=1.0, converter=jnp.asarray)
    bias: Float[Array, "3"] = eqx.field(default_factory=lambda: jnp.zeros(3), converter=jnp.asarray)
    noise_std: Float[Array, ""] = eqx.field(default=0.0, converter=jnp.asarray)

    def __check_init__(self):
        if self.scale.shape not in ((), (3,)):
            raise ValueError(f"scale must be a scalar or shape (3,), got {self.scale.shape}")
        if self.bias.shape != (3,):
            raise ValueError(f"bias must have shape (3,), got {tuple(self.bias.shape)}")
        if self.noise_std.shape != ():
            raise ValueError(f"noise_std must be a scalar, got shape {self.noise_std.shape}")
        check_positive("scale", self.scale)
        check_positive("noise_std", self.noise_std, strict=False)

    @classmethod
    def typical(cls) -> AccelerometerErrors:
        """Assumed MEMS-grade errors: 1.5 % scale error, biases of 0.03–0.08 m/s^2 (a few
        mg), white noise 0.02 m/s^2 per sample (~2 mg at ~100 Hz).  Not a data sheet."""
        return cls(scale=1.015, bias=jnp.array([0.05, -0.03, 0.08]), noise_std=0.02)


class StaticExperiment(NamedTuple):
    """Static experiment, ``n = P * samples_per_pose`` rows.

    Fields: ``pose`` ``(n,)`` int pose index; ``q`` ``(n, 6)`` joint angles [rad];
    ``rho_a`` ``(n, 3)`` readings in sensor axes [m/s^2]; ``rho_s`` ``(n, 3)`` gravity
    reaction :math:`g R_f^T e_z` in flange axes [m/s^2] (the reference for
    :func:`~jaxfusion.calibration.fit_orientation`)."""

    pose: Array
    q: Array
    rho_a: Array
    rho_s: Array


class RotationExperiment(NamedTuple):
    """Constant-speed axis-1 rotation, ``n = C * round(duration * rate)`` rows.

    Fields: ``config`` ``(n,)`` int configuration index; ``t`` ``(n,)`` time since the start
    of the configuration's run [s]; ``q`` ``(n, 6)`` joint angles [rad]; ``omega`` ``(n,)``
    axis-1 speed [rad/s]; ``acc`` ``(n, 3)`` readings in sensor axes [m/s^2]."""

    config: Array
    t: Array
    q: Array
    omega: Array
    acc: Array


def static_poses() -> Float[Array, "6 6"]:
    """The default six static poses ``(6, 6)`` [rad] for the default :class:`SixAxisDH`.

    Arm at ``q1..q3 = 0``; the wrist turns the flange so that "up" is, in flange axes and in
    the seed's order, ``+z, +y, -z, -y, -x, +x`` (so ``rho_s = g`` times those)."""
    h = math.pi / 2
    return jnp.array(
        [
            [0, 0, 0, 0, -h, 0],
            [0, 0, 0, 0, 0, h],
            [0, 0, 0, 0, h, 0],
            [0, 0, 0, 0, 0, -h],
            [0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 2 * h],
        ],
        dtype=float,
    )


def rotation_configs() -> Float[Array, "3 6"]:
    """The default three configurations ``(3, 6)`` [rad] for the axis-1 rotation (``q1`` is
    the start angle): "up" along flange ``+z``, ``+y`` and ``-x`` respectively, so the
    axis-1 direction seen from the flange differs in all three (as in the seed, gravity lies
    along one flange axis in each)."""
    return static_poses()[jnp.array([0, 1, 4])]


def seed_mounts() -> tuple[SensorMount, ...]:
    r"""The seed's five test mountings as :class:`SensorMount` s.

    Rotations: the nominal :math:`R^1_{a/s} \dots R^5_{a/s}` of the slides with
    :math:`a = b = c = d = \cos 45^\circ`; positions: the seed's measured positions
    :math:`l^M = \hat l - \Delta` (its table of estimates and errors), converted from cm to m:
    (35.0, 4.0, 16.5), (14.5, 7.0, 15.1), (38.0, 4.0, 23.0), (27.0, 0.0, 5.5),
    (35.5, -4.0, 15.5) cm.  Nominal values, not the (unknown) true mountings."""
    c = math.cos(math.pi / 4)
    Rs = [
        [[0, -1, 0], [0, 0, 1], [-1, 0, 0]],
        [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
        [[-c, -c, 0], [0, 0, 1], [-c, c, 0]],
        [[0, 0, 1], [-1, 0, 0], [0, -1, 0]],
        [[-c, c, 0], [0, 0, -1], [-c, -c, 0]],
    ]
    ps = [
        (35.0, 4.0, 16.5),
        (14.5, 7.0, 15.1),
        (38.0, 4.0, 23.0),
        (27.0, 0.0, 5.5),
        (35.5, -4.0, 15.5),
    ]
    return tuple(
        SensorMount(R=jnp.asarray(R, dtype=float), p=jnp.asarray(p, dtype=float) / 100.0)
        for R, p in zip(Rs, ps, strict=True)
    )


def true_calibration(mount: SensorMount, errors: AccelerometerErrors):
    r"""The exact ``(R, kappa, rho0)`` of the seed's model for a mount and *scalar*-scale
    errors: :math:`R = R_{f/s}`, :math:`\kappa = 1/s`, :math:`\rho_0 = -\kappa R b`."""
    if errors.scale.shape != ():
        raise ValueError("true_calibration: the seed's model has a scalar scale; got (3,)")
    kappa = 1.0 / errors.scale
    return mount.R, kappa, -kappa * mount.R @ errors.bias


def _apply_errors(y0, errors: AccelerometerErrors, key):
    noise = jax.random.normal(key, y0.shape, dtype=y0.dtype)
    return errors.scale * y0 + errors.bias + errors.noise_std * noise


def simulate_static(
    robot: SixAxisDH,
    mount: SensorMount,
    key: PRNGKeyArray,
    *,
    poses: Float[Array, "P 6"] | None = None,
    samples_per_pose: int = 1,
    errors: AccelerometerErrors | None = None,
    g: float = G_DEFAULT,
) -> StaticExperiment:
    r"""Simulate the static experiment (module docstring).

    Args:
        robot: the DH table.
        mount: the (true) sensor mount.
        key: PRNG key for the reading noise.
        poses: ``(P, 6)`` joint angles [rad]; default :func:`static_poses`.  Any poses with
            two independent "up" directions in flange axes work.
        samples_per_pose: readings per pose (rows are pose-major).
        errors: sensor errors, default ideal (:class:`AccelerometerErrors`).
        g: gravitational acceleration [m/s^2].

    Returns:
        :class:`StaticExperiment` with ``P * samples_per_pose`` rows.
    """
    poses = static_poses() if poses is None else as_array("poses", poses, shape=(None, 6))
    errors = AccelerometerErrors() if errors is None else errors
    if int(samples_per_pose) < 1:
        raise ValueError(f"samples_per_pose must be >= 1, got {samples_per_pose}")
    return _static(robot, mount, key, poses, int(samples_per_pose), errors, g)


@eqx.filter_jit
def _static(robot, mount, key, poses, samples_per_pose, errors, g):
    q = jnp.repeat(poses, samples_per_pose, axis=0)
    zeros = jnp.zeros_like(q)
    y0 = jax.vmap(lambda qk, z: accelerometer(robot, qk, z, z, mount, g))(q, zeros)
    up = jnp.zeros(3, dtype=q.dtype).at[2].set(g)
    rho_s = jax.vmap(lambda qk: fk(robot, qk)[0].T @ up)(q)
    pose = jnp.repeat(jnp.arange(poses.shape[0]), samples_per_pose)
    return StaticExperiment(pose=pose, q=q, rho_a=_apply_errors(y0, errors, key), rho_s=rho_s)


def simulate_rotation(
    robot: SixAxisDH,
    mount: SensorMount,
    key: PRNGKeyArray,
    *,
    configs: Float[Array, "C 6"] | None = None,
    omega: float | Float[Array, " C"] = 1.0,
    duration: float = 2.0,
    rate: float = 100.0,
    errors: AccelerometerErrors | None = None,
    g: float = G_DEFAULT,
) -> RotationExperiment:
    r"""Simulate constant-speed axis-1 rotations (module docstring).

    In configuration ``c`` the joints follow :math:`q(t) = q_c + \omega_c t\,e_1`,
    :math:`t = 0, 1/{\rm rate}, \dots`, and the ideal reading is
    :func:`~jaxfusion.robot.sixaxis.accelerometer` with :math:`\dot q = \omega_c e_1`,
    :math:`\ddot q = 0` (autodiff of the kinematics), then the sensor errors.

    Args:
        robot: the DH table.
        mount: the (true) sensor mount.
        key: PRNG key for the reading noise.
        configs: ``(C, 6)`` joint angles at ``t = 0`` [rad]; default :func:`rotation_configs`.
        omega: axis-1 speed [rad/s], scalar or ``(C,)``; default 1 rad/s (57°/s, well inside
            the ~175°/s of a large robot's axis 1).
        duration: seconds per configuration; rate: samples per second.
        errors: sensor errors, default ideal.
        g: gravitational acceleration [m/s^2].

    Returns:
        :class:`RotationExperiment` with ``C * round(duration * rate)`` rows.
    """
    configs = (
        rotation_configs() if configs is None else as_array("configs", configs, shape=(None, 6))
    )
    errors = AccelerometerErrors() if errors is None else errors
    check_positive("duration", duration)
    check_positive("rate", rate)
    C = configs.shape[0]
    omega = jnp.broadcast_to(jnp.asarray(omega, dtype=configs.dtype), (C,))
    nt = int(np.round(float(duration) * float(rate)))
    if nt < 1:
        raise ValueError(f"duration * rate must give at least one sample, got {nt}")
    return _rotation(robot, mount, key, configs, omega, nt, float(rate), errors, g)


@eqx.filter_jit
def _rotation(robot, mount, key, configs, omega, nt, rate, errors, g):
    C = configs.shape[0]
    t1 = jnp.arange(nt, dtype=configs.dtype) / rate
    e1 = jnp.zeros(6, dtype=configs.dtype).at[0].set(1.0)
    config = jnp.repeat(jnp.arange(C), nt)
    t = jnp.tile(t1, C)
    w = omega[config]
    q = configs[config] + (w * t)[:, None] * e1
    qd = w[:, None] * e1
    y0 = jax.vmap(lambda qk, qdk: accelerometer(robot, qk, qdk, jnp.zeros_like(qk), mount, g))(
        q, qd
    )
    return RotationExperiment(config=config, t=t, q=q, omega=w, acc=_apply_errors(y0, errors, key))
