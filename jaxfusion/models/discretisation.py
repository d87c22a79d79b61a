r"""Stability and accuracy of the transition discretisations (Euler, RK4, exact ZOH).

Euler forward maps a continuous eigenvalue ``lambda`` to ``1 + Ts lambda``; for a lightly
damped mode ``lambda = -zeta w ± i w sqrt(1-zeta^2)`` it is stable only while ``w Ts < 2 zeta``
— stiff gearboxes with little damping make it *unstable* at a sample time where the physics
is stable.  :func:`stability_margin` measures this on the linearisation of the flexible model
at a set of operating points: the largest modulus of the discrete eigenvalues that belong to
continuous-time *stable* modes (the open-loop gravity instability is physics, not
discretisation, and is excluded).  :func:`stability_limit` bisects for the largest stable
``Ts``; :func:`one_step_error` compares a step with a fine RK4 reference.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..robot.dynamics import state_derivative, static_state
from ..robot.params import TwoLinkFlexible
from ..ssm import euler, rk4

DEFAULT_POINTS = ((1.2, -1.5, 0.0), (0.9, -1.9, 0.3), (1.5, -1.2, -0.3), (0.3, -0.5, 0.1))


@eqx.filter_jit
def _linearisations(robot, points):
    """``d xdot / dx`` at each operating point of ``points`` ``(P, 3)``: ``(P, 8, 8)``, in
    one compiled call (the command line checks a log's sample time with it)."""

    def one(point):
        x = static_state(robot, point[:2]).at[4:8].set(point[2])
        return jax.jacfwd(lambda z: state_derivative(robot, z, jnp.zeros(2, z.dtype)))(x)

    return jax.vmap(one)(points)


def _stable_eigenvalues(robot, points):
    points = DEFAULT_POINTS if points is None else points
    jac = np.asarray(_linearisations(robot, jnp.asarray(points, dtype=float)))
    lams = [np.linalg.eigvals(a) for a in jac]
    return np.concatenate([lam[lam.real < -1e-9] for lam in lams])


def _margin(lam, Ts, method):
    z = Ts * lam
    if method == "euler":
        mu = 1 + z
    elif method == "rk4":
        mu = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    elif method == "zoh":
        mu = np.exp(z)
    else:
        raise ValueError(f"method must be 'euler', 'rk4' or 'zoh', got {method!r}")
    return float(np.abs(mu).max())


def stability_margin(robot: TwoLinkFlexible, Ts: float, method: str = "euler", points=None):
    """Largest ``|mu|`` over discrete eigenvalues ``mu`` of continuous-stable modes (< 1: stable).

    ``method``: ``"euler"`` (``mu = 1 + Ts lambda``), ``"rk4"`` (the RK4 stability polynomial)
    or ``"zoh"`` (``mu = exp(Ts lambda)``, always < 1).  ``points``: operating points
    ``(q_a1, q_a2, speed)``; the speed sets the friction's linearisation.
    """
    return _margin(_stable_eigenvalues(robot, points), Ts, method)


def stability_limit(robot: TwoLinkFlexible, method: str = "euler", points=None, hi=0.05):
    """Largest sample time [s] at which :func:`stability_margin` stays below 1 (bisection on
    the eigenvalues of the linearisations, computed once)."""
    lam = _stable_eigenvalues(robot, points)
    _margin(lam, 1e-3, method)  # validates ``method``
    lo = 0.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if _margin(lam, mid, method) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def one_step_error(robot: TwoLinkFlexible, Ts: float, method: str, x, tau) -> float:
    """Max abs error of one ``method`` step from ``x`` against RK4 with 64 sub-steps."""
    fc = lambda z, u: state_derivative(robot, z, u)
    ref = rk4(fc, x, tau, Ts, 64)
    step = euler(fc, x, tau, Ts) if method == "euler" else rk4(fc, x, tau, Ts)
    return float(jnp.max(jnp.abs(step - ref)))
