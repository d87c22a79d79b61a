r"""Linear observer by pole placement (OBS6): the observer, its pure step, scan driver and
online stepper.

Model (discrete time, e.g. model 4 discretised with :func:`~jaxfusion.ssm.zoh`):

.. math::

    x_{k+1} = F x_k + B u_k, \qquad y_k = C x_k + D u_k .

**Observer forms** (``form=`` of :class:`LinearObserver`; both give the estimation error
:math:`e = x - \hat x` the dynamics of the requested poles):

* ``"current"`` (default, the *current estimator*): with the prediction
  :math:`\hat x_{k|k-1}` (``x0`` at ``k = 0``),

  .. math::

      \hat x_{k|k} = \hat x_{k|k-1} + L\,(y_k - C \hat x_{k|k-1} - D u_k), \qquad
      \hat x_{k+1|k} = F \hat x_{k|k} + B u_k ,

  outputs the filtered :math:`\hat x_{k|k}` (like the EKF's ``filtered_means``);
  :math:`e_{k+1|k+1} = (I - L C) F\, e_{k|k}`, so ``L`` is placed with
  ``eig(F - L C F) = poles`` (:func:`place_poles` on the pair ``(F, C F)``; needs ``F``
  invertible, always true for a sampled continuous system).
* ``"predictor"``: :math:`\hat x_{k+1|k} = F \hat x_{k|k-1} + B u_k + L (y_k - C \hat x_{k|k-1}
  - D u_k)`, outputs :math:`\hat x_{k|k-1}` (based on ``y_0..y_{k-1}``);
  :math:`e_{k+1} = (F - L C) e_k`, ``eig(F - L C) = poles``.

``NaN`` entries of ``y_k`` are missing: their innovation components are set to zero (the gain
is not re-designed).  The same pure step runs in :func:`linear_observer` (``lax.scan``) and
online (:func:`observer_init` / :func:`observer_step`, or :func:`observer_online`: compiled
ahead of time with the matrices frozen in, for the lowest latency).

The gain is designed offline from the requested poles, in NumPy:
:mod:`~jaxfusion.filters._pole_placement` (:func:`design_observer`, :func:`place_poles`).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, is_concrete
from .._linalg import small_matmul as mm
from .._types import Array, Float
from .._xla import one_kernel
from ._online import OnlineArgs, aot_compile

__all__ = [
    "LinearObserver",
    "ObserverState",
    "OnlineObserver",
    "linear_observer",
    "observer_init",
    "observer_online",
    "observer_step",
]

FORMS = ("current", "predictor")


class LinearObserver(eqx.Module):
    """A linear observer ``x_{k+1} = F x_k + B u_k``, ``y_k = C x_k + D u_k`` with gain ``L``.

    Args:
        F: ``(nx, nx)`` discrete system matrix.
        B: ``(nx, nu)`` input matrix (``nu`` may be 0).
        C: ``(ny, nx)`` output matrix.
        L: ``(nx, ny)`` gain; its meaning depends on ``form`` (module docstring):
            ``"current"``: ``xhat_{k|k} = xhat_{k|k-1} + L (y_k - C xhat_{k|k-1} - D u_k)``;
            ``"predictor"``: ``xhat_{k+1|k} = F xhat_{k|k-1} + B u_k + L (y_k - ...)``.
        x0: ``(nx,)`` initial prediction ``xhat_{0|-1}`` (default zeros).
        D: ``(ny, nu)`` feedthrough (default zeros).
        form: ``"current"`` (default) or ``"predictor"`` (static).

    Build one from poles with :func:`design_observer`.  The arrays are pytree leaves.
    """

    F: Float[Array, "nx nx"]
    B: Float[Array, "nx nu"]
    C: Float[Array, "ny nx"]
    L: Float[Array, "nx ny"]
    x0: Float[Array, " nx"]
    D: Float[Array, "ny nu"]
    form: str = eqx.field(static=True)

    def __init__(self, F, B, C, L, x0=None, D=None, form: str = "current"):
        if form not in FORMS:
            raise ValueError(f"form must be one of {FORMS}, got {form!r}")
        F = as_array("F", F, ndim=2)
        nx = F.shape[0]
        F = as_array("F", F, shape=(nx, nx))
        B = as_array("B", B, shape=(nx, None))
        C = as_array("C", C, shape=(None, nx))
        ny, nu = C.shape[0], B.shape[1]
        L = as_array("L", L, shape=(nx, ny))
        dtype = jnp.result_type(float, F, B, C, L)
        x0 = jnp.zeros((nx,), dtype) if x0 is None else as_array("x0", x0, shape=(nx,))
        D = jnp.zeros((ny, nu), dtype) if D is None else as_array("D", D, shape=(ny, nu))
        self.F, self.B, self.C, self.L = (a.astype(dtype) for a in (F, B, C, L))
        self.x0, self.D = x0.astype(dtype), D.astype(dtype)
        self.form = form

    @property
    def nx(self) -> int:
        return self.F.shape[0]

    @property
    def ny(self) -> int:
        return self.C.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    def astype(self, dtype) -> LinearObserver:
        """The same observer with its arrays cast to ``dtype``."""
        return jax.tree_util.tree_map(lambda a: a.astype(dtype), self)

    def error_matrix(self) -> Float[Array, "nx nx"]:
        """``M`` with ``e_{k+1} = M e_k`` for the error of the output estimate (noise free).

        ``(I - L C) F = F - L C F`` for ``"current"`` (error of ``xhat_{k|k}``), ``F - L C``
        for ``"predictor"`` (error of ``xhat_{k|k-1}``); its eigenvalues are the placed poles.
        """
        if self.form == "current":
            return self.F - self.L @ (self.C @ self.F)
        return self.F - self.L @ self.C


class ObserverState(NamedTuple):
    """Carry of the linear observer.

    Attributes:
        mean: ``(nx,)``, the prediction ``xhat_{k|k-1}`` of the next sample.
        step: ``()`` int32, number of samples processed.
    """

    mean: Float[Array, " nx"]
    step: Array


def _step(obs: LinearObserver, state: ObserverState, y, u):
    """One observer step; returns ``(new_state, xhat_k)`` (``k|k`` or ``k|k-1`` by form).
    The products are :func:`~jaxfusion._linalg.small_matmul` (elementwise when small), so
    that the scan compiles to one kernel on CPU."""
    xp = state.mean
    observed = ~jnp.isnan(y)
    innov = jnp.where(observed, jnp.where(observed, y, 0) - mm(obs.C, xp) - mm(obs.D, u), 0)
    if obs.form == "current":
        xf = xp + mm(obs.L, innov)
        new = mm(obs.F, xf) + mm(obs.B, u)
        out = xf
    else:
        new = mm(obs.F, xp) + mm(obs.B, u) + mm(obs.L, innov)
        out = xp
    return ObserverState(new, state.step + 1), out


def _check_obs(obs) -> LinearObserver:
    if not isinstance(obs, LinearObserver):
        raise ValueError(f"obs must be a LinearObserver, got {type(obs).__name__}")
    return obs


@eqx.filter_jit
def _observer_jit(obs, ys, us):
    def step(state, inputs):
        return _step(obs, state, *inputs)

    scan = one_kernel(lambda init, xs: jax.lax.scan(step, init, xs))
    _, xs = scan(observer_init(obs), (ys, us))
    return xs


def linear_observer(
    obs: LinearObserver,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
) -> Float[Array, "N nx"]:
    """Run the observer over ``N`` samples (``lax.scan`` of the same step as online use).

    Args:
        obs: :class:`LinearObserver`.
        ys: measurements ``(N, ny)``; ``NaN`` entries are missing (zero innovation).
        us: inputs ``(N, nu)`` or ``None`` (zero input).

    Returns:
        ``(N, nx)`` estimates: ``xhat_{k|k}`` (``form="current"``) or ``xhat_{k|k-1}``
        (``form="predictor"``).  A diverged run is not an error here: its estimates are NaN
        or inf from some sample on; :func:`~jaxfusion.filters.check_finite` finds the first.
    """
    obs = _check_obs(obs)
    dtype = obs.F.dtype
    ys = as_array("ys", ys, shape=(None, obs.ny))
    N = ys.shape[0]
    if us is None:
        us = jnp.zeros((N, obs.nu), dtype)
    us = as_array("us", us, shape=(N, obs.nu))
    if is_concrete(us) and not np.all(np.isfinite(np.asarray(us))):
        raise ValueError("us must not contain NaN or inf")
    return _observer_jit(obs, ys.astype(dtype), us.astype(dtype))


def observer_init(obs: LinearObserver) -> ObserverState:
    """Initial state: the prediction ``x0`` of ``x_0``, step 0."""
    obs = _check_obs(obs)
    return ObserverState(obs.x0, jnp.zeros((), jnp.int32))


@eqx.filter_jit
def observer_step(
    obs: LinearObserver,
    state: ObserverState,
    y: Float[Array, " ny"],
    u: Float[Array, " nu"] | None = None,
) -> tuple[ObserverState, Float[Array, " nx"]]:
    """One online observer step (jitted; the step :func:`linear_observer` scans).

    Args:
        obs: :class:`LinearObserver`.
        state: :class:`ObserverState` from :func:`observer_init` or the previous call.
        y: measurement ``(ny,)`` (``NaN`` = missing).
        u: input ``(nu,)`` or ``None`` (zero).

    Returns:
        ``(new_state, xhat (nx,))`` with ``xhat`` as in :func:`linear_observer`.
    """
    dtype = obs.F.dtype
    y = jnp.asarray(y, dtype)
    if y.shape != (obs.ny,):
        raise ValueError(f"y must have shape ({obs.ny},), got {tuple(y.shape)}")
    u = jnp.zeros((obs.nu,), dtype) if u is None else jnp.asarray(u, dtype)
    if u.shape != (obs.nu,):
        raise ValueError(f"u must have shape ({obs.nu},), got {tuple(u.shape)}")
    state = ObserverState(jnp.asarray(state.mean, dtype), jnp.asarray(state.step, jnp.int32))
    return _step(obs, state, y, u)


# ---------------------------------------------------------------------------------------
# Ahead-of-time compiled online stepper
# ---------------------------------------------------------------------------------------
class OnlineObserver(OnlineArgs):
    """A linear observer for a real-time loop: :func:`_step` compiled ahead of time with the
    matrices frozen in.  Build it with :func:`observer_online`.

    :meth:`step` is pure (``(state, y, u) -> (state, xhat)``); ``update`` (inherited) keeps the
    state in the object.  Both run the step :func:`linear_observer` scans, so a loop over a record
    from ``initial_state`` reproduces it.  Changing ``F, B, C, L`` needs a new
    :func:`observer_online`.

    Attributes:
        obs: the :class:`LinearObserver`.
        initial_state: :class:`ObserverState` (``x0``, step 0).
        state: the current state of ``update``.
    """

    _none_u_is_zero = True  # as observer_step: no input means a zero input

    def __init__(self, obs: LinearObserver):
        obs = _check_obs(obs)
        self._setup(obs, obs.F.dtype, observer_init, obs.nu)

    @property
    def obs(self) -> LinearObserver:
        return self.model

    def _compile(self, nu: int) -> None:
        obs = self.model

        def step(state, y, u):
            return _step(obs, state, y, u)

        self._compiled = aot_compile(one_kernel(step), self.initial_state, obs.ny, nu, self.dtype)
        self._zero_u = np.zeros((nu,), self._np_dtype)
        self.nu = nu

    def step(
        self,
        state: ObserverState,
        y: Float[Array, " ny"],
        u: Float[Array, " nu"] | None = None,
    ) -> tuple[ObserverState, Float[Array, " nx"]]:
        """One observer step, pure: ``(new_state, xhat (nx,))`` as :func:`observer_step`.

        Args:
            state: :class:`ObserverState`.
            y: measurement ``(ny,)`` (NumPy or JAX; ``NaN`` = missing).
            u: input ``(nu,)`` or ``None`` (zero).
        """
        y, u = self._args(y, u)
        return self._compiled(state, y, u)


def observer_online(obs: LinearObserver) -> OnlineObserver:
    """An :class:`OnlineObserver`: the observer step compiled ahead of time
    (``jax.jit(...).lower(...).compile()``) with ``obs``'s matrices closed over.

    Returns:
        :class:`OnlineObserver` with ``step(state, y, u) -> (state, xhat)`` (pure) and
        ``update(y, u) -> xhat`` (state kept inside, NumPy out).

    Raises:
        ValueError: ``obs`` is not a :class:`LinearObserver`.
    """
    return OnlineObserver(obs)
