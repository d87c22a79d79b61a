"""Parameters of the flexible two-link robot: the one place where default values live.

The defaults are *assumptions*, chosen to be plausible for axes 2 and 3 of a large industrial
robot (an ABB IRB4600-class arm, ~2.4 m reach, 20–60 kg payload class) in the vertical plane.
They are not measurements of any real robot.  Each value carries its reasoning; the derived
figures quoted in comments (resonances, inertias) are checked in ``tests/test_robot.py``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._types import Array, Float


def _f(*v) -> Array:
    return jnp.asarray(v, dtype=float)


class TwoLinkFlexible(eqx.Module):
    """A 2-DOF elastic-joint arm in the vertical x–z plane (DESIGN.md §2, §3, §7).

    All fields are arrays (pytree leaves), so ``jax.grad`` and ``vmap`` see every parameter.
    Arm-side units throughout: motor quantities are referred to the arm through the gear ratio
    (``q_m^a = q_m / eta``, ``tau_m^a = eta tau_m``, motor inertia ``eta^2 Jm``).

    Fields (shape ``(2,)`` unless noted; index 0 = link/joint 1, 1 = link/joint 2):
        l: link lengths [m].  ``l[1]`` runs from joint 2 to the TCP.
        m: link masses [kg] (link 2 includes wrist and payload).
        lc: centre-of-mass distance along each link from its proximal joint [m].
        Ic: link inertia about its centre of mass, about the axis normal to the plane [kg m^2].
        eta: gear ratios (motor turns per arm turn), dimensionless.
        Jm: motor (+ input gear) inertia on the *motor* side [kg m^2].
        k: linear gearbox stiffness, arm side [N m / rad].
        k3: cubic gearbox stiffness, ``T(d) = k d + k3 d^3`` [N m / rad^3].
        d: gearbox damping, arm side [N m s / rad].
        fv: motor viscous friction, arm side [N m s / rad].
        fc: motor Coulomb friction level, arm side [N m]; smoothed with ``tanh(w / fc_eps)``.
        fc_eps: velocity scale of the smooth Coulomb friction, arm side [rad/s].
        g: gravitational acceleration [m/s^2], scalar.
        acc_pos: accelerometer mount ``(distance along link 2 from joint 2, offset along the
            link's normal)`` [m].
        acc_angle: sensor axes turned from the link-2 axes [rad], scalar.
        acc_bias: accelerometer bias in sensor axes [m/s^2].
    """

    # Geometry: upper arm 1.10 m + forearm/wrist to TCP 1.30 m -> reach 2.40 m.
    l: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(1.10, 1.30))
    # Masses of a large arm including a mid-size payload on link 2.
    m: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(80.0, 60.0))
    lc: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(0.50, 0.60))
    # Roughly a slender bar, m l^2 / 12 (80*1.1^2/12 = 8.1, 60*1.3^2/12 = 8.5), rounded up.
    Ic: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(8.0, 9.0))
    # Gear ratios 100–200 are typical for axes 2–3 of large robots.
    eta: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(160.0, 120.0))
    # ~5e-3 kg m^2 servo motors; arm side eta^2 Jm = 128 and 72 kg m^2.
    Jm: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(5.0e-3, 5.0e-3))
    # Stiffness chosen so the lowest mechanical resonance (motors free) is ~11 Hz and the
    # second ~22 Hz at mid-workspace (q_a = (1.2, -1.5)); with the motors held the first drops
    # to ~8.5 Hz.  (Arm stretched out, q_a = 0: 12 and 31 Hz free, 7.2 Hz held.)
    k: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(1.0e6, 1.0e5))
    # Hardening gearbox: at 2 mrad deflection the cubic term adds ~10 % stiffness.
    k3: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(2.5e10, 2.5e9))
    # A few per cent modal damping of the resonances (lightly damped, as real gearboxes).
    d: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(1500.0, 150.0))
    # Motor friction seen from the arm: ~1e-2 N m s/rad on the motor * eta^2, ~2 N m Coulomb * eta.
    fv: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(250.0, 150.0))
    fc: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(300.0, 200.0))
    fc_eps: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(0.01, 0.01))
    g: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(9.81, dtype=float))
    # Sensor close to the tool: 1.20 m along link 2, 5 cm off the link axis.
    acc_pos: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(1.20, 0.05))
    acc_angle: Float[Array, ""] = eqx.field(default_factory=lambda: jnp.asarray(0.0, dtype=float))
    acc_bias: Float[Array, "2"] = eqx.field(default_factory=lambda: _f(0.0, 0.0))

    @property
    def reach(self) -> Array:
        """Maximum TCP distance from joint 1, ``l1 + l2`` [m]."""
        return self.l[0] + self.l[1]

    @property
    def motor_inertia(self) -> Float[Array, "2"]:
        """Arm-side motor inertia ``eta^2 Jm`` (the diagonal of ``M_m``) [kg m^2]."""
        return self.eta**2 * self.Jm

    def replace(self, **changes) -> TwoLinkFlexible:
        """Copy with some fields replaced (values converted to arrays)."""
        import dataclasses

        new = {k: jnp.asarray(v, dtype=float) for k, v in changes.items()}
        return dataclasses.replace(self, **new)
