"""The particle filter for a real-time loop: :class:`OnlinePF` and :func:`pf_online`."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from ..._types import Array, Float, PRNGKeyArray
from ..._xla import one_kernel
from ...ssm import NonlinearGaussianSSM
from .._inputs import check_model, check_output_shapes, working_dtype
from .._online import OnlineArgs, aot_compile
from ._noise import factors
from ._options import check_key, check_num_particles, check_options
from ._packing import Packing
from ._proposals import Bootstrap, EKFProposal
from ._state import ParticleFilterState
from ._step import init, step

__all__ = ["OnlinePF", "pf_online"]


class OnlinePF(OnlineArgs):
    """A particle filter for a real-time loop: the particle-filter step compiled ahead of time
    with the model frozen in.  Build it with :func:`pf_online`.

    :meth:`step` is pure (``(state, y, u) -> (state, mean, cov)``, the state holds the PRNG
    key); :meth:`update` keeps the state in the object.  Both run the same step as
    :func:`particle_filter`, so a loop over a record from ``initial_state`` reproduces the scan
    at the same key.

    Trade-off (as :class:`~jaxfusion.filters.OnlineEKF`): the model's arrays and the options are
    constants of the executable, so only ``state, y, u`` cross into it per call; changing a
    value needs a new :func:`pf_online`.

    Latency: :meth:`update` runs a second executable of the same step on one packed vector
    (:class:`~._packing.Packing`: the mean, the state's arrays and the key's bytes) and one
    ``[y | u]`` vector, instead of the ten arrays of :meth:`step` (JAX's dispatch pays per
    array), called as a jitted function (JAX's C++ dispatch path;
    :meth:`~jaxfusion.filters._online.OnlineArgs._packed_stepper`).  :attr:`state`
    unpacks it on access and is assignable (shapes and kind of key checked).

    Attributes:
        model: the model, cast to the working ``dtype``.
        dtype: working floating dtype.
        num_particles: ``n``.
        initial_state: :class:`ParticleFilterState` before the first sample.
        state: the current state of :meth:`update` (starts at ``initial_state``; assigning a
            :class:`ParticleFilterState` sets it).
        nu: input size the step was compiled for (``None`` until the first call if not given).
    """

    def __init__(
        self,
        model: NonlinearGaussianSSM,
        key: PRNGKeyArray,
        num_particles: int,
        *,
        proposal: Bootstrap | EKFProposal | str = "ekf",
        resampling: Callable | str = "systematic",
        ess_threshold: float = 0.5,
        linearise_at: str | None = None,
        dtype=None,
        nu: int | None = None,
    ):
        n = check_num_particles(num_particles)
        self._options = check_options(proposal, resampling, ess_threshold, linearise_at)
        key = check_key(key)
        model = check_model(model)
        self.num_particles = n
        dt = working_dtype(model) if dtype is None else dtype
        self._setup(model, dt, lambda m: init(m, key, n), nu)

    @property
    def state(self) -> ParticleFilterState:
        return self._packing.unpack(self._packed_state, self._step_count)

    @state.setter
    def state(self, state: ParticleFilterState) -> None:
        if "_packing" not in self.__dict__:  # the first assignment: initial_state, by _setup
            self._packing = Packing(state, self.dtype)
        self._packing.check(state)
        self._packed_state = self._packing.pack(jnp.zeros((self.model.nx,), self.dtype), state)
        self._step_count = int(state.step)

    def _compile(self, nu: int) -> None:
        if nu < 0:
            raise ValueError(f"nu must be >= 0, got {nu}")
        model, dtype, ny = self.model, self.dtype, self.model.ny
        check_output_shapes(model, model.m0, jnp.zeros((nu,), dtype))
        consts = factors(model)  # concrete (computed here, once): constants of the step
        options = self._options
        packing = self._packing

        def one(state, y, u):
            new, (mean, cov, _, _) = step(model, consts, state, y, u, *options)
            return new, mean, cov

        def packed_step(s, yu):  # s: the Packing's vector, yu = [y | u]
            new, mean, _ = one(packing.unpack(s, packing.started(s)), yu[:ny], yu[ny:])
            return packing.pack(mean, new)

        # one kernel on CPU where XLA can compile it so (as the particle_filter scan)
        self._compiled = aot_compile(one_kernel(one), self.initial_state, ny, nu, dtype)
        self._packed_call = self._packed_stepper(one_kernel(packed_step), nu)
        self.nu = nu

    def update(self, y: Float[Array, " ny"], u: Float[Array, " nu"] | None = None) -> np.ndarray:
        """Advance :attr:`state` by one sample (the packed executable); return the weighted
        mean ``(nx,)`` of ``p(x_k | y_0..y_k)`` as NumPy."""
        yu = self._packed_input(y, u)
        self._packed_state = self._packed_call(self._packed_state, yu)
        self._step_count += 1
        # a NumPy view, then a copy of the mean: indexing the JAX array would cost a dispatch
        return np.asarray(self._packed_state)[: self._nx].copy()

    def step(
        self,
        state: ParticleFilterState,
        y: Float[Array, " ny"],
        u: Float[Array, " nu"] | None = None,
    ) -> tuple[ParticleFilterState, Float[Array, " nx"], Float[Array, "nx nx"]]:
        """One particle-filter step, pure: ``(new_state, mean (nx,), cov (nx, nx))`` of
        ``p(x_k | y_0..y_k)``.

        Args:
            state: :class:`ParticleFilterState` (``initial_state`` or a previous result).
            y: measurement ``(ny,)`` (NumPy or JAX; ``NaN`` = missing component).
            u: input ``(nu,)``, or ``None`` for a model without inputs.
        """
        y, u = self._args(y, u)
        return self._compiled(state, y, u)


def pf_online(
    model: NonlinearGaussianSSM,
    key: PRNGKeyArray,
    num_particles: int,
    *,
    proposal: Bootstrap | EKFProposal | str = "ekf",
    resampling: Callable | str = "systematic",
    ess_threshold: float = 0.5,
    linearise_at: str | None = None,
    dtype=None,
    nu: int | None = None,
) -> OnlinePF:
    """An :class:`OnlinePF`: the particle-filter step compiled ahead of time
    (``jax.jit(...).lower(...).compile()``) with the model's arrays closed over.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`; its values are frozen in.
        key: PRNG key of the filter (held in the state; same key, same result as
            :func:`particle_filter`).
        num_particles: ``n >= 1``.
        proposal, resampling, ess_threshold, linearise_at: as in :func:`particle_filter`.
        dtype: working dtype (default: the model's).
        nu: input size; compiles now if given, else on the first call.

    Returns:
        :class:`OnlinePF` with ``step(state, y, u) -> (state, mean, cov)`` (pure) and
        ``update(y, u) -> mean`` (state kept inside, NumPy out).

    Raises:
        ValueError: as :func:`particle_filter` for the options, key and model.

    Example::

        pf = pf_online(model, jax.random.key(0), 1000, linearise_at="mean", nu=2)
        for y, u in robot_loop():
            x_hat = pf.update(y, u)
    """
    return OnlinePF(
        model,
        key,
        num_particles,
        proposal=proposal,
        resampling=resampling,
        ess_threshold=ess_threshold,
        linearise_at=linearise_at,
        dtype=dtype,
        nu=nu,
    )
