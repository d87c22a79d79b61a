"""The seed's simulation scenarios SIM1–SIM3 (DESIGN.md §6) as values.

Each :class:`Scenario` holds the *true* robot the simulator integrates, the *nominal* robot an
estimator would use, and the sensor and disturbance noise levels.  The model errors below are
assumptions of the size one meets on a real robot after a reasonable identification:

* ``SIM1``: no model error (true = nominal).
* ``SIM2``: errors in the dynamics (stiffness −10 %, damping +30 %, friction ±20 %, link-2
  mass +5 % and inertia +10 %) *and* in the accelerometer model (mount 1 cm / −0.5 cm off, 2°
  turned), plus a motor-angle bias and an accelerometer bias.
* ``SIM3``: errors in the accelerometer model only (as SIM2), plus the biases.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float
from ..robot.params import TwoLinkFlexible


class SensorNoise(eqx.Module):
    """Noise and bias of the simulated measurements (arm-side units).

    Attributes:
        qm_std: motor-angle measurement noise std, arm side [rad] ``(2,)``.  A 20-bit encoder
            behind a 100–200 ratio resolves ~4e-8 rad; 2e-6 rad also covers the encoder's
            interpolation errors and torsion in the motor shaft.
        acc_std: accelerometer noise std [m/s^2] ``(2,)`` (MEMS sensor at 2 kHz).
        torque_std: std of the white torque disturbance added to the applied torque (arm side,
            per sample) [N m] ``(2,)`` — the process noise of the true system.
        qm_bias: constant motor-angle measurement bias [rad] ``(2,)``.
    """

    qm_std: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.array([2e-6, 2e-6]))
    acc_std: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.array([0.05, 0.05]))
    torque_std: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.array([20.0, 5.0]))
    qm_bias: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.zeros(2))


class Scenario(eqx.Module):
    """A simulation scenario: ``true`` robot, ``nominal`` robot, ``noise``, sample time."""

    name: str = eqx.field(static=True)
    true: TwoLinkFlexible
    nominal: TwoLinkFlexible
    noise: SensorNoise
    Ts: float = eqx.field(static=True, default=5e-4)
    substeps: int = eqx.field(static=True, default=4)


_BIAS_QM = jnp.array([2e-4, -1.5e-4])  # rad, arm side (encoder zero offset)
_BIAS_ACC = jnp.array([0.15, -0.10])  # m/s^2


def _acc_errors(r: TwoLinkFlexible) -> TwoLinkFlexible:
    return r.replace(
        acc_pos=r.acc_pos + jnp.array([0.010, -0.005]),
        acc_angle=r.acc_angle + jnp.deg2rad(2.0),
        acc_bias=_BIAS_ACC,
    )


def _dyn_errors(r: TwoLinkFlexible) -> TwoLinkFlexible:
    return r.replace(
        k=r.k * 0.9,
        k3=r.k3 * 0.9,
        d=r.d * 1.3,
        fv=r.fv * 1.2,
        fc=r.fc * 0.8,
        m=r.m * jnp.array([1.0, 1.05]),
        Ic=r.Ic * jnp.array([1.0, 1.1]),
    )


def sim1(nominal: TwoLinkFlexible | None = None) -> Scenario:
    """SIM1: no model error."""
    nominal = TwoLinkFlexible() if nominal is None else nominal
    return Scenario(name="SIM1", true=nominal, nominal=nominal, noise=SensorNoise())


def sim2(nominal: TwoLinkFlexible | None = None) -> Scenario:
    """SIM2: errors in the dynamics and the accelerometer model, plus biases."""
    nominal = TwoLinkFlexible() if nominal is None else nominal
    true = _dyn_errors(_acc_errors(nominal))
    return Scenario(name="SIM2", true=true, nominal=nominal, noise=SensorNoise(qm_bias=_BIAS_QM))


def sim3(nominal: TwoLinkFlexible | None = None) -> Scenario:
    """SIM3: errors in the accelerometer model only, plus biases."""
    nominal = TwoLinkFlexible() if nominal is None else nominal
    return Scenario(
        name="SIM3", true=_acc_errors(nominal), nominal=nominal, noise=SensorNoise(qm_bias=_BIAS_QM)
    )


SCENARIOS = {"SIM1": sim1, "SIM2": sim2, "SIM3": sim3}


def get_scenario(name: str) -> Scenario:
    """Scenario by name (``"SIM1"``, ``"SIM2"``, ``"SIM3"``, case-insensitive)."""
    key = str(name).upper()
    if key not in SCENARIOS:
        raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {name!r}")
    return SCENARIOS[key]()
