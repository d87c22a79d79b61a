r"""TCP paths with corners and their smooth, jerk-limited time law.

A path is a closed or open polygon ``P_0 -> P_1 -> ... -> P_n`` in the x–z plane, run
*clockwise* from the start point ``P_0``.  Its time law is a sum of overlapping point-to-point
moves, the way industrial controllers blend programmed corners ("zones"):

.. math::

    p(t) = P_0 + \sum_{i=0}^{n-1} (P_{i+1} - P_i)\, \sigma\!\left(\frac{t - t_i}{T_i}\right),
    \qquad \sigma(s) = 35 s^4 - 84 s^5 + 70 s^6 - 20 s^7 \ (0 \le s \le 1),

with ``sigma = 0`` before and ``1`` after its interval.  ``sigma`` has zero first, second and
third derivatives at both ends, so ``p`` has continuous velocity, acceleration and **jerk**
everywhere; its snap is bounded, which keeps the feedforward torque and the motor reference
(which needs the jerk) bounded.  Move ``i+1`` starts a fraction ``blend`` of move ``i``'s
duration before move ``i`` ends, which rounds the corner; ``blend = 0`` stops at each corner.
The peak speed of one move is ``35/16 L_i / T_i``, so ``T_i`` follows from the speed limit.

Arm references come from the analytic inverse kinematics, and their time derivatives up to
the jerk from forward-mode autodiff through ``t -> IK(p(t))``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, check_positive
from .._types import Array, Float
from ..robot.kinematics import inverse_kinematics
from ..robot.params import TwoLinkFlexible


class Path(NamedTuple):
    """A polygonal TCP path.

    Attributes:
        points: corner points ``(n+1, 2)`` [m], ``points[0]`` the start point.
        speed: peak TCP speed of each move [m/s].
        blend: overlap of consecutive moves, as a fraction of a move's duration, in [0, 1).
        t_before: still time before the first move [s].
        t_after: still time after the last move [s].
        eval_moves: ``(first, last)`` move indices (inclusive) that form the evaluation part.
    """

    points: np.ndarray
    speed: float = 1.0
    blend: float = 0.25
    t_before: float = 0.2
    t_after: float = 0.4
    eval_moves: tuple[int, int] = (1, -1)


def default_path(scale: float = 1.0) -> Path:
    """The default path: a pentagon with corners, ~0.5 m across, run clockwise.

    Centred at (1.6, 0.6) m, well inside the 2.4 m reach; clockwise as seen with x to the
    right and z up (start top-left, go right along the top).  The first move is a run-in and
    the evaluation part is every move after it, as in the seed's figure.  ``scale`` scales
    the polygon about its centre (and the speed with it).
    """
    c = np.array([1.6, 0.6])
    pts = np.array(
        [
            [-0.25, 0.20],  # start, top left
            [0.20, 0.25],  # top right
            [0.28, -0.10],  # right
            [0.00, -0.28],  # bottom
            [-0.30, -0.12],  # left
            [-0.25, 0.20],  # back to the start
        ]
    )
    return Path(points=c + scale * pts, speed=1.0 * scale)


def is_clockwise(points: np.ndarray) -> bool:
    """True when the polygon's signed area (x right, z up) is negative, i.e. clockwise."""
    x, z = points[:, 0], points[:, 1]
    return bool(0.5 * np.sum(x * np.roll(z, -1) - np.roll(x, -1) * z) < 0)


class Trajectory(eqx.Module):
    """Sampled reference trajectory, ``N`` samples at ``Ts``.

    Attributes:
        t: ``(N,)`` sample times [s].
        tcp: ``(N, 2)`` TCP reference [m];  ``tcp_d``, ``tcp_dd``: its velocity, acceleration.
        qa, qda, qdda, qddda: ``(N, 2)`` arm angle reference and derivatives to the jerk.
        eval_mask: ``(N,)`` bool, the evaluation part of the path.
        start: ``(2,)`` the start point.
        Ts: sample time [s].
    """

    t: Float[Array, " N"]
    tcp: Float[Array, "N 2"]
    tcp_d: Float[Array, "N 2"]
    tcp_dd: Float[Array, "N 2"]
    qa: Float[Array, "N 2"]
    qda: Float[Array, "N 2"]
    qdda: Float[Array, "N 2"]
    qddda: Float[Array, "N 2"]
    eval_mask: Array
    start: Float[Array, " 2"]
    Ts: float = eqx.field(static=True)


def _sigma(s):
    s = jnp.clip(s, 0.0, 1.0)
    return s**4 * (35 - 84 * s + 70 * s**2 - 20 * s**3)


def move_schedule(path: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """Start times ``t_i`` and durations ``T_i`` of the moves, and the total duration."""
    pts = np.asarray(path.points, dtype=float)
    L = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    T = 35.0 / 16.0 * L / path.speed
    starts = np.zeros_like(T)
    t = path.t_before
    for i, Ti in enumerate(T):
        starts[i] = t
        t = t + (1.0 - path.blend) * Ti
    t_end = starts[-1] + T[-1] + path.t_after
    return starts, T, float(t_end)


def _check_path(path: Path) -> None:
    pts = np.asarray(path.points)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ValueError(f"path.points must have shape (n+1, 2) with n >= 1, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("path.points must be finite")
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 0):
        raise ValueError("path.points must not repeat a point in consecutive rows")
    check_positive("path.speed", path.speed)
    if not 0.0 <= path.blend < 1.0:
        raise ValueError(f"path.blend must be in [0, 1), got {path.blend}")
    n = pts.shape[0] - 1
    first, last = path.eval_moves
    if not (-n <= first < n and -n <= last < n) or first % n > last % n:
        raise ValueError(
            f"path.eval_moves must be (first, last) move indices with first <= last for a path "
            f"of {n} move(s), got {tuple(path.eval_moves)}"
        )


@functools.partial(jax.jit, static_argnums=5)
def _sample(robot, pts, st, du, t, elbow_up: bool):
    """TCP, its two derivatives, the arm reference and three derivatives at times ``t``
    (compiled once per number of moves and samples)."""
    deltas = pts[1:] - pts[:-1]

    def p_of_t(t):
        return pts[0] + jnp.sum(deltas * _sigma((t - st) / du)[:, None], axis=0)

    def q_of_t(t):
        return inverse_kinematics(robot, p_of_t(t), elbow_up=elbow_up)

    d1 = jax.jacfwd(p_of_t)
    q1 = jax.jacfwd(q_of_t)
    q2 = jax.jacfwd(q1)
    q3 = jax.jacfwd(q2)
    return tuple(jax.vmap(fn)(t) for fn in (p_of_t, d1, jax.jacfwd(d1), q_of_t, q1, q2, q3))


def make_trajectory(
    robot: TwoLinkFlexible, Ts: float, path: Path | None = None, elbow_up: bool = True
) -> Trajectory:
    """Sample the path's time law at ``Ts`` and map it to arm references by IK.

    Args:
        robot: the robot whose kinematics define the arm references (the nominal one).
        Ts: sample time [s], ``> 0``.
        path: the TCP path (default :func:`default_path`).
        elbow_up: IK branch.

    Raises:
        ValueError: ``Ts <= 0``, a malformed path, or a path point outside the workspace
            (checked on the corners and on every sample of the path).
    """
    check_positive("Ts", Ts)
    path = default_path() if path is None else path
    _check_path(path)
    starts, durs, t_end = move_schedule(path)
    pts = jnp.asarray(path.points, dtype=float)
    # Corners first (cheap, before any compilation); every sample is checked below.
    try:
        inverse_kinematics(robot, pts, elbow_up=elbow_up)
    except ValueError as e:
        raise ValueError(f"path is not inside the workspace: {e}") from None
    st = jnp.asarray(starts, dtype=pts.dtype)
    du = jnp.asarray(durs, dtype=pts.dtype)
    N = int(round(t_end / Ts)) + 1
    t = jnp.arange(N, dtype=pts.dtype) * Ts
    tcp, tcp_d, tcp_dd, qa, qda, qdda, qddda = _sample(robot, pts, st, du, t, bool(elbow_up))
    # Reachability check on the concrete samples (raises a ValueError naming `path`).
    try:
        inverse_kinematics(robot, tcp, elbow_up=elbow_up)
    except ValueError as e:
        raise ValueError(f"path is not inside the workspace: {e}") from None
    first, last = path.eval_moves
    n_moves = len(durs)
    first, last = first % n_moves, last % n_moves
    t_eval0 = starts[first]
    t_eval1 = starts[last] + durs[last]
    eval_mask = (t >= t_eval0) & (t <= t_eval1)
    return Trajectory(
        t=t,
        tcp=tcp,
        tcp_d=tcp_d,
        tcp_dd=tcp_dd,
        qa=qa,
        qda=qda,
        qdda=qdda,
        qddda=qddda,
        eval_mask=eval_mask,
        start=pts[0],
        Ts=float(Ts),
    )


def hold_trajectory(robot: TwoLinkFlexible, Ts: float, qa, duration: float) -> Trajectory:
    """A still reference at arm angles ``qa`` ``(2,)`` for ``duration`` seconds."""
    check_positive("Ts", Ts)
    check_positive("duration", duration)
    qa = as_array("qa", qa, shape=(2,))
    from ..robot.kinematics import tcp as tcp_fn

    N = int(round(duration / Ts)) + 1
    t = jnp.arange(N, dtype=qa.dtype) * Ts
    z = jnp.zeros((N, 2), dtype=qa.dtype)
    p = jnp.broadcast_to(tcp_fn(robot, qa), (N, 2))
    return Trajectory(
        t=t,
        tcp=p,
        tcp_d=z,
        tcp_dd=z,
        qa=jnp.broadcast_to(qa, (N, 2)),
        qda=z,
        qdda=z,
        qddda=z,
        eval_mask=jnp.ones(N, dtype=bool),
        start=p[0],
        Ts=float(Ts),
    )
