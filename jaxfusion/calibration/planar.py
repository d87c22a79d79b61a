r"""The planar two-link robot seen from the six-axis robot: link-2 axes and mount mapping.

The planar robot (:class:`~jaxfusion.robot.params.TwoLinkFlexible`) stands for the six-axis
robot's (:class:`~jaxfusion.robot.sixaxis.SixAxisDH`) axes 2–3 with the wrist at zero
(:math:`q_4 = q_5 = q_6 = 0`): planar joint 1 is axis 2, planar joint 2 is axis 3, and planar
link 2 is the rigid body from axis 3 through the wrist to the TCP.  While the wrist is at zero
the flange is rigid on the forearm, so the planar link-2 axes are constants in flange
coordinates (:func:`link2_axes`):

* the arm-plane normal :math:`n_p` — the joint-2 axis, signed so that a positive planar angle
  is a right-handed turn about it (it turns the outward horizontal toward +z); for the default
  robot :math:`n_p = -y_f` (= base :math:`-y`);
* the link axis :math:`u` — from axis 3 to the TCP, projected into the arm plane; for the
  default robot :math:`u = (-0.1319, 0, 0.9913)` in flange axes (flange :math:`z` tilted
  7.6° by the elbow offset :math:`a_3 = 0.175` m);
* the link normal :math:`n = n_p\times u` (:math:`u` turned +90° toward +z).

A six-axis mounting error maps onto the planar mount (``acc_pos`` = along link 2, along its
normal; ``acc_angle``) as (:func:`planar_from_sixaxis`)

.. math::

    \Delta\,{\rm acc\_pos} = \big(u\cdot\Delta p,\; n\cdot\Delta p\big), \qquad
    \Delta\,{\rm acc\_angle} = n_p\cdot{\rm Log}\big(R\,R_0^T\big),

with :math:`\Delta p = p - p_0` the position change in flange coordinates and :math:`R R_0^T`
the rotation from the nominal to the actual sensor axes in flange axes.  The out-of-plane
offset :math:`n_p\cdot\Delta p` and the tilts out of the plane have no planar counterpart and
are dropped (first order for the rotation).  The inverse (:func:`sixaxis_from_planar`) is
:math:`p = p_0 + \Delta a\,u + \Delta b\,n`, :math:`R = \exp([\Delta\varphi\,n_p]_\times) R_0`,
an exact round trip for in-plane errors.  Only *errors* are mapped: absolute positions of the
two robots' mounts are not comparable.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._checks import as_array
from .._types import Array, ArrayLike, Float
from ..robot.sixaxis import SensorMount, SixAxisDH, dh_transform
from .rotations import matrix_from_rotvec, rotvec_from_matrix

__all__ = ["LinkAxes", "link2_axes", "planar_from_sixaxis", "sixaxis_from_planar"]


class LinkAxes(NamedTuple):
    r"""Planar link-2 axes in flange coordinates (:func:`link2_axes`).

    Fields, each ``(3,)``: ``along`` (:math:`u`, axis 3 → TCP), ``normal``
    (:math:`n = n_p\times u`), ``plane_normal`` (:math:`n_p`, the positive planar rotation
    axis), all unit vectors; ``joint3`` the point on axis 3 in the arm plane [m].
    """

    along: Float[Array, "3"]
    normal: Float[Array, "3"]
    plane_normal: Float[Array, "3"]
    joint3: Float[Array, "3"]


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

    From the DH frames at :math:`q = (q_{1..3}, 0, 0, 0)`: joint 2 turns about :math:`z_1`,
    joint 3 about :math:`z_2` through :math:`o_2`;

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
            not depend on them.

    Returns:
        :class:`LinkAxes`, each field ``(3,)``.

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
    return LinkAxes(
        along=Rf.T @ u, normal=Rf.T @ n, plane_normal=Rf.T @ npl, joint3=Rf.T @ (o2 - pf)
    )


def planar_from_sixaxis(
    nominal: SensorMount,
    mount: SensorMount,
    robot: SixAxisDH | None = None,
    *,
    axes: LinkAxes | None = None,
) -> tuple[Float[Array, "2"], Float[Array, ""]]:
    r"""Map a six-axis mount's deviation from ``nominal`` onto the planar robot's mount.

    .. math::

        \Delta{\rm acc\_pos} = (u\cdot\Delta p,\ n\cdot\Delta p), \quad
        \Delta{\rm acc\_angle} = n_p\cdot{\rm Log}(R R_0^T), \qquad \Delta p = p - p_0,

    (:func:`link2_axes`; out-of-plane parts dropped).  Add the result to a planar robot's
    ``acc_pos`` and ``acc_angle``.

    Args:
        nominal: the nominal mount :math:`(R_0, p_0)` (flange frame; ``R`` ``(3, 3)``,
            ``p`` ``(3,)``).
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
    dangle: Float[ArrayLike, ""],
    robot: SixAxisDH | None = None,
    *,
    axes: LinkAxes | None = None,
) -> SensorMount:
    r"""The six-axis mount that deviates from ``nominal`` by a planar mount error (inverse of
    :func:`planar_from_sixaxis`):

    .. math::

        p = p_0 + \Delta a\,u + \Delta b\,n, \qquad R = \exp([\Delta\varphi\,n_p]_\times) R_0.

    Args:
        nominal: the nominal mount :math:`(R_0, p_0)`.
        dpos: ``(2,)`` change :math:`(\Delta a, \Delta b)` of ``acc_pos`` [m] (along link 2,
            along its normal).
        dangle: ``()`` change :math:`\Delta\varphi` of ``acc_angle`` [rad].
        robot: the DH table (default :class:`SixAxisDH`); ignored when ``axes`` is given.
        axes: precomputed :class:`LinkAxes`.

    Returns:
        :class:`~jaxfusion.robot.sixaxis.SensorMount` ``(R (3, 3), p (3,))``.

    Raises:
        ValueError: ``dpos`` not ``(2,)`` or ``dangle`` not a scalar.
    """
    ax = link2_axes(robot) if axes is None else axes
    dpos = as_array("dpos", dpos, shape=(2,)).astype(nominal.p.dtype)
    dangle = as_array("dangle", dangle, shape=()).astype(nominal.p.dtype)
    p = nominal.p + dpos[0] * ax.along + dpos[1] * ax.normal
    R = matrix_from_rotvec(dangle * ax.plane_normal) @ nominal.R
    return SensorMount(R=R, p=p)
