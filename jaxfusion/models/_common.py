"""Pieces shared by the four estimation models: bias states, discretisation, defaults.

Bias states (random walks) sit *after* a model's own states, in this order when present:
``b_qm`` (2, motor-angle measurement bias, arm side [rad]) and ``b_acc`` (2, accelerometer
bias [m/s^2], or for the linear model 4 an arm-acceleration input bias [rad/s^2]).  Their
process noise is appended after the model's own noise components, with an identity noise map.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._checks import check_positive
from ..ssm import euler, rk4

N_BIAS = 4

# Random-walk std per sample of the bias states, and their prior std.
BIAS_WALK_STD = (1e-8, 1e-8, 1e-5, 1e-5)
BIAS_PRIOR_STD = (5e-4, 5e-4, 0.3, 0.3)

# Default measurement noise, matching the simulator's defaults (jaxfusion.sim.SensorNoise).
QM_STD = 2e-6
ACC_STD = 0.05


def check_common(Ts, method: str, methods: tuple[str, ...], substeps: int) -> None:
    """Validate the arguments every builder takes."""
    check_positive("Ts", Ts)
    if method not in methods:
        raise ValueError(f"method must be one of {methods}, got {method!r}")
    if int(substeps) < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps}")


def discretise(method: str, fc, x, u, Ts, substeps: int):
    """One sample of ``xdot = fc(x, u)`` with Euler forward or RK4 (zero-order-hold ``u``)."""
    if method == "euler":
        return euler(fc, x, u, Ts, substeps)
    return rk4(fc, x, u, Ts, substeps)


def split_bias(x, n_core: int, bias: bool):
    """``(b_qm, b_acc)`` from the state (zeros when the model has no bias states)."""
    if not bias:
        z = jnp.zeros(2, dtype=x.dtype)
        return z, z
    return x[n_core : n_core + 2], x[n_core + 2 : n_core + 4]


def with_bias_transition(x_core_next, x, n_core: int, bias: bool):
    """Append the (random-walk) bias states, unchanged by the deterministic part."""
    if not bias:
        return x_core_next
    return jnp.concatenate([x_core_next, x[n_core:]])


def augment_noise(G_core, Q_core, m0_core, P0_core, bias: bool):
    """Block-append bias states to ``G``, ``Q``, ``m0`` and ``P0`` (identity noise map).
    ``G_core=None`` (a model whose noise map is a method) gives ``G = None``."""
    if not bias:
        return G_core, Q_core, m0_core, P0_core
    dt = Q_core.dtype
    G = None if G_core is None else blockdiag(G_core, jnp.eye(N_BIAS, dtype=dt))
    Q = blockdiag(Q_core, jnp.diag(jnp.asarray(BIAS_WALK_STD, dtype=dt) ** 2))
    P0 = blockdiag(P0_core, jnp.diag(jnp.asarray(BIAS_PRIOR_STD, dtype=dt) ** 2))
    m0 = jnp.concatenate([m0_core, jnp.zeros(N_BIAS, dtype=dt)])
    return G, Q, m0, P0


def blockdiag(A, B):
    """``[[A, 0], [0, B]]`` for matrices of any shapes, by concatenation: no scatter, so that
    it can sit inside a :func:`~jaxfusion._xla.one_kernel` (and fuses)."""
    dt = jnp.result_type(A, B)
    top = jnp.concatenate([A, jnp.zeros((A.shape[0], B.shape[1]), dt)], axis=1)
    bottom = jnp.concatenate([jnp.zeros((B.shape[0], A.shape[1]), dt), B], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def velocity_noise_map(arm, motor):
    """Core noise map ``(8, 4)`` of the robot models: nothing into the angles, ``arm (2, 2)``
    into the arm velocities and ``motor (2, 2)`` into the motor velocities (no scatter)."""
    vel = blockdiag(arm, motor)
    return jnp.concatenate([jnp.zeros((4, 4), vel.dtype), vel], axis=0)


def sparse_congruence(G: list, Q, dtype):
    r"""``G Q G^T`` ``(n, n)`` for a noise map given by its entries, ``G[i][k]`` a scalar or
    ``None`` for a structural zero (``n`` rows of ``nv`` entries), and a dense ``Q (nv, nv)``.

    Only the products with non-zero entries are formed, :math:`W_{il} = \sum_k G_{ik} Q_{kl}`
    and :math:`B_{ij} = \sum_l W_{il} G_{jl}` for ``j >= i`` (mirrored: exactly symmetric), and
    the entries are stacked once: elementwise arithmetic that fuses into one kernel, where
    under ``vmap`` two batched products of small matrices, a transpose and a zero padding each
    cost a pass over the batch (measured: model 1's process covariance in a ``vmap``-ed EKF
    step).
    """
    n, nv = len(G), len(Q)

    def dot(a, b):  # sum of a[k] * b[k] over the k where both are given
        terms = [x * y for x, y in zip(a, b, strict=True) if x is not None and y is not None]
        return sum(terms[1:], terms[0]) if terms else None

    Qt = [[Q[l, k] for l in range(nv)] for k in range(nv)]  # columns of Q
    W = [[dot(G[i], Qt[l]) for l in range(nv)] for i in range(n)]
    zero = jnp.zeros((), dtype)
    B = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            B[i][j] = B[j][i] = dot(W[i], G[j])
    return jnp.stack([jnp.stack([zero if b is None else b.astype(dtype) for b in r]) for r in B])


def diag_sq(*std, dtype=None):
    """``diag(std^2)``."""
    return jnp.diag(jnp.asarray(std, dtype=dtype) ** 2)


class NoiseMap(eqx.Module):
    """``model.G`` of an estimation model as a callable ``x -> G(x) (nx, nv)`` that also offers
    the structure-aware ``process_cov(x, Qs) -> G(x) Qs G(x)^T`` the filters look for
    (:func:`jaxfusion.filters._core.process_cov`), from the model's ``G_process_cov`` method."""

    model: eqx.Module

    def __call__(self, x):
        return self.model.G(x)

    def process_cov(self, x, Qs):
        return self.model.G_process_cov(x, Qs)

    @property
    def __self__(self) -> eqx.Module:
        """The model the noise map belongs to (as for a bound method)."""
        return self.model


class WithJacobian(eqx.Module):
    """``model.f`` or ``model.h`` of an estimation model as a callable ``(x, u) -> value`` that
    also offers the structure-aware ``value_and_jacobian(x, u)`` the filters look for
    (:func:`jaxfusion.filters._core.value_and_jacobian`), from the model's ``<name>_and_jacobian``
    method."""

    model: eqx.Module
    name: str = eqx.field(static=True)

    def __call__(self, x, u):
        return getattr(self.model, self.name)(x, u)

    def value_and_jacobian(self, x, u):
        return getattr(self.model, f"{self.name}_and_jacobian")(x, u)

    @property
    def __self__(self) -> eqx.Module:
        """The model the function belongs to (as for a bound method)."""
        return self.model
