r"""Rotation metrics and conversions: unit quaternions, rotation vectors, rotation angle.

Quaternions are scalar-first, :math:`q = (w, x, y, z) = (\cos\frac\vartheta2,
\sin\frac\vartheta2\,n)`, for the rotation by :math:`\vartheta` about the unit axis
:math:`n`; :math:`q` and :math:`-q` are the same rotation and the functions here return the
representative with :math:`w \ge 0`.  Rotation vectors are :math:`\omega = \vartheta n` with
:math:`R = \exp([\omega]_\times)`.

Every function takes a single rotation or a batch (leading dimensions broadcast, via
``jnp.vectorize``) and is jit/vmap-able.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._checks import as_array
from .._types import Array, ArrayLike, Float

__all__ = [
    "quaternion_from_matrix",
    "matrix_from_quaternion",
    "matrix_from_rotvec",
    "rotvec_from_matrix",
    "rotation_angle",
    "skew",
]


def _check_last(name, x, shape):
    x = as_array(name, x)
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape) :]) != shape:
        want = "(..., " + ", ".join(map(str, shape)) + ")"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(float)
    return x


def skew(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""Cross-product matrix :math:`[w]_\times` with :math:`[w]_\times v = w \times v`."""
    w = _check_last("w", w, (3,))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def _quat_from_matrix(R):
    # Shepperd (1978): of the four quantities 4w^2 = 1 + tr R, 4x^2 = 1 + R00 - R11 - R22, ...
    # take the square root of the largest (>= 1 for a rotation), then the other three
    # components from off-diagonal sums/differences divided by it.  Never divides by ~0.
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    diag = jnp.stack(
        [1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22]
    )
    i = jnp.argmax(diag)
    s = 2.0 * jnp.sqrt(jnp.maximum(diag[i], jnp.finfo(R.dtype).tiny))  # = 4 * |largest comp|
    d21, d02, d10 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    s01, s02, s12 = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    cands = jnp.stack(
        [
            jnp.stack([s * s / 4, d21, d02, d10]),
            jnp.stack([d21, s * s / 4, s01, s02]),
            jnp.stack([d02, s01, s * s / 4, s12]),
            jnp.stack([d10, s02, s12, s * s / 4]),
        ]
    )
    q = cands[i] / s
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def quaternion_from_matrix(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 4"]:
    r"""Unit quaternion ``(..., 4)`` = ``(w, x, y, z)``, :math:`w \ge 0`, of a rotation matrix
    ``(..., 3, 3)`` by Shepperd's method.

    With :math:`4w^2 = 1 + {\rm tr} R`, :math:`4x^2 = 1 + R_{00} - R_{11} - R_{22}`,
    :math:`4y^2 = 1 - R_{00} + R_{11} - R_{22}`, :math:`4z^2 = 1 - R_{00} - R_{11} + R_{22}`,
    the largest of the four is square-rooted (so it is at least 1/2) and the other components
    follow from :math:`4wx = R_{21} - R_{12}`, :math:`4wy = R_{02} - R_{20}`,
    :math:`4wz = R_{10} - R_{01}`, :math:`4xy = R_{01} + R_{10}`,
    :math:`4xz = R_{02} + R_{20}`, :math:`4yz = R_{12} + R_{21}`.  Accurate for every angle,
    including 180°.  The input is assumed orthogonal (not checked).
    """
    R = _check_last("R", R, (3, 3))
    return _quat_batch(R)


def _matrix_from_quat(q):
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def matrix_from_quaternion(q: Float[ArrayLike, "... 4"]) -> Float[Array, "... 3 3"]:
    r"""Rotation matrix ``(..., 3, 3)`` of a quaternion ``(..., 4)`` = ``(w, x, y, z)``
    (normalised first):

    .. math::

        R = \begin{pmatrix} 1-2(y^2+z^2) & 2(xy-wz) & 2(xz+wy)\\
        2(xy+wz) & 1-2(x^2+z^2) & 2(yz-wx)\\ 2(xz-wy) & 2(yz+wx) & 1-2(x^2+y^2)\end{pmatrix}.
    """
    q = _check_last("q", q, (4,))
    return _matrix_batch(q)


def _expm(w):
    # Rodrigues, R = I + A K + B K^2 with A = sin t / t, B = (1 - cos t) / t^2, t = |w|;
    # Taylor series near 0 so the value *and* derivatives at w = 0 are exact (double where).
    t2 = w @ w
    small = t2 < 1e-8
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    A = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)
    B = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / t2s)
    K = skew(w)
    return jnp.eye(3, dtype=w.dtype) + A * K + B * (K @ K)


def matrix_from_rotvec(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""Rotation matrix :math:`\exp([w]_\times)` ``(..., 3, 3)`` of a rotation vector
    ``(..., 3)`` (Rodrigues: :math:`I + \frac{\sin t}{t}[w]_\times +
    \frac{1-\cos t}{t^2}[w]_\times^2`, :math:`t = |w|`); differentiable at ``w = 0``."""
    w = _check_last("w", w, (3,))
    return _expm_batch(w)


def _rotvec(R):
    q = _quat_from_matrix(R)  # w >= 0
    w, v = q[0], q[1:]
    n2 = v @ v
    small = n2 < 1e-16
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    # angle / |v| = 2 atan2(|v|, w) / |v|  ->  2 / w  as |v| -> 0
    f = jnp.where(small, 2.0 / w, 2.0 * jnp.arctan2(n, w) / n)
    return f * v


def rotvec_from_matrix(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    r"""Rotation vector :math:`\omega = \vartheta n` ``(..., 3)``, :math:`\vartheta \in
    [0, \pi]`, with :math:`\exp([\omega]_\times) = R` (the matrix logarithm), computed from the
    Shepperd quaternion as :math:`\omega = 2\,{\rm atan2}(|v|, w)\,v/|v|`."""
    R = _check_last("R", R, (3, 3))
    return _rotvec_batch(R)


def _angle(R1, R2):
    q = _quat_from_matrix(R1.T @ R2)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[1:]), jnp.abs(q[0]))


def rotation_angle(R1: Float[ArrayLike, "... 3 3"], R2: Float[ArrayLike, "... 3 3"]) -> Array:
    r"""Angle [rad] in :math:`[0, \pi]` between two rotations, shape ``(...)``.

    The relative rotation :math:`R_1^T R_2` is converted to a unit quaternion
    :math:`(w, v)` (Shepperd's method) and
    :math:`\vartheta = 2\,{\rm atan2}(|v|, |w|)`.  Unlike
    :math:`\arccos(({\rm tr}(R_1^TR_2) - 1)/2)` this keeps full precision near 0° and 180°.
    The seed reports this angle (in degrees) between the nominal and the estimated sensor
    orientation.

    Args:
        R1, R2: rotation matrices ``(..., 3, 3)`` (leading dimensions broadcast).
    """
    R1 = _check_last("R1", R1, (3, 3))
    R2 = _check_last("R2", R2, (3, 3))
    return _angle_batch(R1, R2)


_quat_batch = jax.jit(jnp.vectorize(_quat_from_matrix, signature="(3,3)->(4)"))
_matrix_batch = jax.jit(jnp.vectorize(_matrix_from_quat, signature="(4)->(3,3)"))
_expm_batch = jax.jit(jnp.vectorize(_expm, signature="(3)->(3,3)"))
_rotvec_batch = jax.jit(jnp.vectorize(_rotvec, signature="(3,3)->(3)"))
_angle_batch = jax.jit(jnp.vectorize(_angle, signature="(3,3),(3,3)->()"))
