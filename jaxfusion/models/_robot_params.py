r"""The robot's physical parameters by name, for :func:`jaxfusion.tuning.fit`.

``robot_params(robot, ["k", "d"], Ts=...)`` returns the starting values ``{"k": robot.k, "d":
robot.d}`` and a :class:`RobotBuild` that turns such a dict into estimation model 1
(:func:`~jaxfusion.models.nonlinear`) of the robot with those fields replaced — the
``eqx.tree_at`` plumbing of the common case in one place.  The build is an ``eqx.Module`` (the
robot and the prior's ``q_a`` are leaves), so a fit on another record of the same length reuses
the compiled optimiser.

``"payload"`` is a point mass ``p`` [kg] at the TCP added to link 2 (start 0): the link's mass
becomes ``m_2 + p``, its centre of mass moves to ``(m_2 l_{c2} + p l_2) / (m_2 + p)`` and its
inertia about the new centre of mass follows from the parallel-axis theorem.  ``"Q"`` is the
diagonal ``(4,)`` of the torque-disturbance covariance (the process noise of model 1 without
its bias-state block), a nuisance parameter worth fitting with the physical ones on a real log,
where the noise level is not known.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._checks import as_array
from .._types import Array
from ..robot.params import TwoLinkFlexible
from ..ssm import NonlinearGaussianSSM
from . import _common as C
from ._nonlinear import nonlinear

#: Fields ``robot_params`` selects, and whether each is positive by nature (fitted in log space).
ROBOT_PARAMS = {
    "k": True, "k3": True, "d": True, "fv": True, "fc": True, "Jm": True, "m": True,
    "Ic": True, "acc_pos": False, "acc_angle": False, "acc_bias": False, "payload": False,
    "Q": True,
}  # fmt: skip


def with_payload(robot: TwoLinkFlexible, p) -> TwoLinkFlexible:
    """``robot`` with a point mass ``p`` [kg] at the TCP on link 2 (see the module doc)."""
    m2, lc2, Ic2, l2 = robot.m[1], robot.lc[1], robot.Ic[1], robot.l[1]
    m = m2 + p
    lc = (m2 * lc2 + p * l2) / m
    Ic = Ic2 + m2 * (lc2 - lc) ** 2 + p * (l2 - lc) ** 2
    return robot.replace(
        m=jnp.stack([robot.m[0], m]),
        lc=jnp.stack([robot.lc[0], lc]),
        Ic=jnp.stack([robot.Ic[0], Ic]),
    )


def robot_with(robot: TwoLinkFlexible, params: dict) -> TwoLinkFlexible:
    """``robot`` with the fields named in ``params`` replaced (``"payload"`` added last)."""
    fields = {k: v for k, v in params.items() if k != "payload"}
    out = robot.replace(**fields) if fields else robot
    if "payload" in params:
        out = with_payload(out, params["payload"])
    return out


class RobotBuild(eqx.Module):
    """``params -> model 1 of robot_with(robot, params)`` (a callable for ``fit``).

    Attributes:
        robot: the robot whose other fields stay fixed.
        qa0: arm angles of the prior mean ``(2,)``.
        Q, R: the model's noise covariances (``None``: the builder's defaults).
        names: the fitted names (static); ``positive`` those positive by nature.
    """

    robot: TwoLinkFlexible
    qa0: Array
    Q: Array | None
    R: Array | None
    names: tuple[str, ...] = eqx.field(static=True)
    Ts: float = eqx.field(static=True)
    bias: bool = eqx.field(static=True)
    options: tuple = eqx.field(static=True)

    @property
    def positive(self) -> tuple[str, ...]:
        """The fitted names that are positive by nature (for ``fit(positive=...)``)."""
        return tuple(n for n in self.names if ROBOT_PARAMS[n])

    def robot_of(self, params: dict) -> TwoLinkFlexible:
        """The robot with ``params`` in place (e.g. ``fit``'s result; ``"Q"`` is ignored)."""
        return robot_with(self.robot, {k: v for k, v in params.items() if k != "Q"})

    def __call__(self, params: dict) -> NonlinearGaussianSSM:
        model = nonlinear(self.robot_of(params), self.Ts, self.bias, qa0=self.qa0,
                          **dict(self.options))  # fmt: skip
        if self.Q is not None:
            model = eqx.tree_at(lambda m: m.Q, model, self.Q)
        if "Q" in params:  # the torque block; the bias-state block stays
            q = jnp.concatenate([params["Q"], jnp.diag(model.Q)[4:]])
            model = eqx.tree_at(lambda m: m.Q, model, jnp.diag(q))
        if self.R is not None:
            model = eqx.tree_at(lambda m: m.R, model, self.R)
        return model


def robot_params(
    robot: TwoLinkFlexible,
    names,
    *,
    Ts: float,
    bias: bool = False,
    qa0=(0.0, 0.0),
    method: str = "euler",
    substeps: int = 1,
    torque_std=(30.0, 10.0, 30.0, 10.0),
    qm_std: float = C.QM_STD,
    acc_std: float = C.ACC_STD,
    Q=None,
    R=None,
) -> tuple[dict, RobotBuild]:
    """Starting values and the matching build for fitting ``robot``'s fields ``names``.

    Args:
        robot: the (nominal) robot; its values of ``names`` are the start.
        names: a subset of ``k, k3, d, fv, fc, Jm, m, Ic, acc_pos, acc_angle, acc_bias,
            payload, Q`` (see :data:`ROBOT_PARAMS` and the module doc).
        Ts, bias, qa0, method, substeps, torque_std, qm_std, acc_std: as for
            :func:`~jaxfusion.models.nonlinear`.
        Q, R: optional noise covariances replacing the builder's.

    Returns:
        ``(params0, build)``: ``params0`` a dict of arrays (``payload`` starts at 0, ``Q`` at
        the model's torque-noise variances), and a
        :class:`RobotBuild` (``build.positive`` lists the names to fit in log space,
        ``build.robot_of(params)`` gives the robot).

    Raises:
        ValueError: an unknown or repeated name, an empty ``names``, or a bad model option.
    """
    names = (names,) if isinstance(names, str) else tuple(names)
    if not names:
        raise ValueError("names must name at least one parameter")
    for n in names:
        if n not in ROBOT_PARAMS:
            raise ValueError(f"names: unknown robot parameter {n!r}; one of {list(ROBOT_PARAMS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"names must not repeat a parameter, got {list(names)}")
    C.check_common(Ts, method, ("euler", "rk4"), substeps)
    dt = robot.l.dtype
    options = (("method", method), ("substeps", int(substeps)),
               ("torque_std", tuple(float(v) for v in as_array("torque_std", torque_std,
                                                                shape=(4,)).tolist())),
               ("qm_std", float(qm_std)), ("acc_std", float(acc_std)))  # fmt: skip
    qa0 = as_array("qa0", qa0, shape=(2,)).astype(dt)
    Q = None if Q is None else jnp.asarray(Q, dt)
    R = None if R is None else jnp.asarray(R, dt)
    build = RobotBuild(robot, qa0, Q, R, names, float(Ts), bool(bias), options)
    params0 = {}
    for n in names:
        if n == "payload":
            params0[n] = jnp.zeros((), dt)
        elif n == "Q":
            params0[n] = jnp.diag(build({}).Q)[:4]
        else:
            params0[n] = jnp.asarray(getattr(robot, n))
    return params0, build
