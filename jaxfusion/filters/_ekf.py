r"""Extended Kalman filter: a pure step, a ``lax.scan`` driver and the online API.

For ``k = 0 .. N-1`` (DESIGN §7), starting from the prior ``x_0 ~ N(m0, P0)``:

1. *update* the prior ``N(m_{k|k-1}, P_{k|k-1})`` of ``x_k`` with ``y_k = h(x_k, u_k) + e_k``
   (:func:`~jaxfusion.filters.measurement_update`), giving ``N(m_{k|k}, P_{k|k})`` and the
   log-likelihood term ``log p(y_k | y_0..y_{k-1})``;
2. *predict* ``x_{k+1} = f(x_k, u_k) + G(x_k) v_k``, ``v_k ~ N(0, s_k Q)``
   (:func:`~jaxfusion.filters.predict`):
   ``m_{k+1|k} = f(m_{k|k}, u_k)``,
   ``P_{k+1|k} = F_k P_{k|k} F_k^T + G(m_{k|k}) (s_k Q) G(m_{k|k})^T``,
   ``F_k = df/dx`` at ``m_{k|k}``.

The same :func:`_step` serves the offline scan (:func:`ekf`) and the online, one-sample-at-a-time
use: :func:`ekf_init` / :func:`ekf_step` (jitted, the model's arrays traced, so new values need
no recompilation) and :func:`ekf_online` (ahead-of-time compiled with the model frozen in, for
the lowest latency in a robot loop).

Precision: the working dtype is the model's (``m0, P0, Q, R``; a float32 model filters in
float32 even with x64 enabled); measurements and inputs are cast to it.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from .._xla import one_kernel
from ..ssm import FilterResult, NonlinearGaussianSSM
from ._core import _symmetrise, fused_functions, measurement_update, predict, process_cov
from ._inputs import check_output_shapes, prepare, working_dtype
from ._online import OnlineArgs, aot_compile
from ._square_root import check_square_root, factors, sqrt_forward_step, with_covariances

__all__ = ["EKFState", "OnlineEKF", "ekf", "ekf_init", "ekf_online", "ekf_step"]


class EKFState(NamedTuple):
    """Carry of the EKF between samples (online use and the scan).

    Attributes:
        mean: ``(nx,)``, prior mean of the *next* sample, ``E[x_k | y_0..y_{k-1}]``.
        cov: ``(nx, nx)``, its covariance.
        log_likelihood: ``()``, ``log p(y_0..y_{k-1})`` accumulated so far.
        step: ``()`` int32, number of samples processed (``k``).
    """

    mean: Float[Array, " nx"]
    cov: Float[Array, "nx nx"]
    log_likelihood: Float[Array, ""]
    step: Array


# ---------------------------------------------------------------------------------------
# The step
# ---------------------------------------------------------------------------------------
def _step(
    model: NonlinearGaussianSSM,
    state: EKFState,
    inputs,
    keep_F: bool = False,
    update=measurement_update,
):
    """One EKF step: update the prior of ``x_k`` with ``y_k``, then predict ``x_{k+1}``.

    Args:
        model: the model, its arrays already in the working dtype.
        state: :class:`EKFState` holding the prior of ``x_k``.
        inputs: ``(y_k (ny,), u_k (nu,) | None, q_scale_k () | None, R_k (ny, ny) | None)``.
        update: the measurement update, with the signature of
            :func:`~jaxfusion.filters.measurement_update` (the iterated EKF passes its own).

    Returns:
        ``(new_state, (m_{k|k}, P_{k|k}, m_{k|k-1}, P_{k|k-1}))``, and ``F_k = df/dx`` at
        ``m_{k|k}`` appended when ``keep_F`` (for the smoother).
    """
    y, u, q_scale, R = inputs
    dtype = state.mean.dtype
    if u is None:
        u = jnp.zeros((0,), dtype)
    R = model.R if R is None else R
    # P_f is symmetrised for the output only: the prediction symmetrises F P_f F^T + Qx, which
    # is the same as symmetrising P_f first (see measurement_update's ``symmetrise``).
    m_f, P_f, ll = update(state.mean, state.cov, y, model.h, u, R, symmetrise=False)
    Qx = process_cov(model.G, m_f, model.Q, 1.0 if q_scale is None else q_scale)  # G Q G^T at m_f
    m_p, P_p, F = predict(m_f, P_f, model.f, u, Qx)
    P_f = _symmetrise(P_f)
    new, outs = _advance(state, dtype, m_p, P_p, ll, m_f, P_f)
    return new, (outs + (F.astype(dtype),) if keep_F else outs)


def _advance(state: EKFState, dtype, m_p, P_p, ll, m_f, P_f):
    """The next carry (prior ``m_p, P_p`` of the next sample, ``ll`` added) and the step's
    outputs ``(m_{k|k}, P_{k|k}, m_{k|k-1}, P_{k|k-1})``, cast to the working dtype (a model
    function may compute in a wider one).  Shared with the sigma-point step."""
    new = EKFState(
        m_p.astype(dtype),
        P_p.astype(dtype),
        state.log_likelihood + ll.astype(dtype),
        state.step + 1,
    )
    return new, (m_f.astype(dtype), P_f.astype(dtype), state.mean, state.cov)


def _init(model: NonlinearGaussianSSM) -> EKFState:
    dtype = model.m0.dtype
    return EKFState(model.m0, model.P0, jnp.zeros((), dtype), jnp.zeros((), jnp.int32))


def _forward(
    model, ys, us, q_scale, Rs, keep_F: bool = False, square_root: bool = False, step_fn=None
):
    """Run the EKF scan (traced): the :class:`FilterResult`, and with ``keep_F`` also the
    Jacobians ``F_k (N, nx, nx)`` of the predictions -- in the square-root form
    (:mod:`._square_root`) the tuple ``(S_{k|k}, S_{k|k-1}, F_k)`` of stacks instead.
    ``step_fn`` replaces :func:`_step` (same signature; the sigma-point filter's step)."""
    model = fused_functions(model.astype(working_dtype(model)))
    N = ys.shape[0]
    u0 = jnp.zeros((0,), model.m0.dtype) if us is None else us[0]
    check_output_shapes(model, model.m0, u0)
    init = _init(model)

    step_fn = _step if step_fn is None else step_fn

    def step(state, inputs):
        return step_fn(model, state, inputs, keep_F)

    if square_root:
        LQ, LR, init, q_scale, Rs = factors(model, q_scale, Rs)  # sqrt(q_scale), chol(Rs)

        def step(state, inputs):
            return sqrt_forward_step(model, LQ, LR, state, inputs, keep_F)

    # One kernel on CPU (_xla.one_kernel): the step's ~60 small operations would otherwise
    # each be dispatched separately by XLA:CPU's runtime, which costs more than they compute.
    # The step is rematerialised in reverse mode: the gradient's forward pass stores only the
    # carry per sample (not every intermediate of the step), and its backward pass recomputes
    # the step -- far less memory traffic, and a memory bound of (N, nx, nx) for long records.
    step = jax.checkpoint(step, prevent_cse=False)
    scan = one_kernel(lambda init, xs: jax.lax.scan(step, init, xs, length=N))
    final, outs = scan(init, (ys, us, q_scale, Rs))
    if square_root:
        outs = with_covariances(outs)
    fr = FilterResult(*outs[:4], final.log_likelihood)
    return (fr, outs[4]) if keep_F else fr


@eqx.filter_jit
def _ekf_jit(model, ys, us, q_scale, Rs, square_root=False) -> FilterResult:
    return _forward(model, ys, us, q_scale, Rs, square_root=square_root)


# ---------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------
def ekf(
    model: NonlinearGaussianSSM,
    ys: Float[Array, "N ny"],
    us: Float[Array, "N nu"] | None = None,
    *,
    q_scale: Float[Array, " N"] | None = None,
    Rs: Float[Array, "N ny ny"] | None = None,
    square_root: bool = False,
) -> FilterResult:
    r"""Extended Kalman filter over ``N`` samples.

    For ``k = 0 .. N-1``: update the prior of ``x_k`` with ``y_k`` (measurement
    ``h(x_k, u_k)``), then predict ``x_{k+1} = f(x_k, u_k)`` with covariance
    ``F_k P_{k|k} F_k^T + G(m_{k|k}) (q_scale_k Q) G(m_{k|k})^T``.  ``m0, P0`` are the prior of
    ``x_0``.  The log-likelihood is the prediction-error decomposition
    :math:`\log p(y_{0:N-1}) = \sum_k \log \mathcal N(y_k; h(m_{k|k-1}), S_k)` (exact for a
    linear Gaussian model), over the observed components only.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= 1``; ``NaN`` entries are missing measurements
            (ignored component by component; a fully missing row is a pure prediction).
        us: inputs ``(N, nu)`` or ``None`` (then ``f`` and ``h`` get a ``(0,)`` array).
        q_scale: optional ``(N,)`` nonnegative factors, ``Q_k = q_scale_k Q``.
        Rs: optional ``(N, ny, ny)`` time-varying measurement covariances (replace ``R``).
        square_root: propagate Cholesky factors ``P = S S^T`` instead of covariances (the
            square-root form, :mod:`jaxfusion.filters._square_root`): covariances positive
            semidefinite and symmetric by construction; the same values in exact arithmetic
            (the covariances reported are ``S S^T``).  See ``docs/square-root.md``.

    Returns:
        :class:`~jaxfusion.FilterResult` with ``filtered_means (N, nx)``, ``filtered_covs
        (N, nx, nx)``, ``predicted_means (N, nx)`` / ``predicted_covs (N, nx, nx)`` (the prior
        of ``x_k``; ``m0, P0`` at ``k = 0``) and the scalar ``log_likelihood``.

    Raises:
        ValueError: naming the argument, for wrong shapes, NaN in ``us``, negative
            ``q_scale``, non-symmetric or non-positive-definite ``Q``, ``R``, ``P0``, ``Rs``.

    Jitted internally (``eqx.filter_jit``) and safe under ``jit``, ``vmap`` and ``grad``.
    Derivatives with respect to every array of the model (``Q``, ``R``, ``m0``, ``P0`` and the
    arrays inside ``f``, ``h``, ``G``) are plain JAX autodiff, in both modes; on a CPU the
    gradient's forward and backward passes and a JVP each run as one compiled kernel, like
    the filter, and reverse mode stores only the filter's state per sample (the step is
    recomputed backwards): figures in ``benchmarks/results/gradients.md``.
    A diverged run is not an error here: its means and covariances are NaN or inf from some
    sample on; :func:`~jaxfusion.filters.check_finite` finds the first such sample.
    """
    model, ys, us, q_scale, Rs = prepare(model, ys, us, q_scale, Rs)
    if check_square_root(square_root):
        return _ekf_jit(model, ys, us, q_scale, Rs, True)
    return _ekf_jit(model, ys, us, q_scale, Rs)


def ekf_init(model: NonlinearGaussianSSM) -> EKFState:
    """Initial online state: the prior ``N(m0, P0)`` of ``x_0``, zero log-likelihood, step 0.

    Validates the model (``ValueError`` naming ``Q``, ``R`` or ``P0``).  Arrays are in the
    model's working dtype.
    """
    if not isinstance(model, NonlinearGaussianSSM):
        raise ValueError(f"model must be a NonlinearGaussianSSM, got {type(model).__name__}")
    model.check()
    return _init(model.astype(working_dtype(model)))


def _ekf_step_impl(model, state, y, u, q_scale, R):
    model, state, y, u, q_scale, R = _step_args(model, state, y, u, q_scale, R)
    new, (m_f, P_f, _, _) = _step(model, state, (y, u, q_scale, R))
    return new, m_f, P_f


def _step_args(model, state, y, u, q_scale, R):
    """The arguments of an online step (:func:`ekf_step` and the sigma-point step), checked
    (``ValueError`` naming the argument) and cast to the model's working dtype; plain model
    functions rewritten for one kernel (:func:`~jaxfusion.filters._core.fused_functions`)."""
    model = fused_functions(model.astype(working_dtype(model)))
    dtype = model.m0.dtype
    ny = model.ny
    y = jnp.asarray(y)
    if y.shape != (ny,):
        raise ValueError(f"y must have shape ({ny},), got {tuple(y.shape)}")
    if u is not None:
        u = jnp.asarray(u)
        if u.ndim != 1:
            raise ValueError(f"u must have shape (nu,), got {tuple(u.shape)}")
        if jnp.issubdtype(u.dtype, jnp.floating):
            u = u.astype(dtype)
    if q_scale is not None:
        q_scale = jnp.asarray(q_scale, dtype)
        if q_scale.shape != ():
            raise ValueError(f"q_scale must be a scalar, got shape {tuple(q_scale.shape)}")
    if R is not None:
        R = jnp.asarray(R, dtype)
        if R.shape != (ny, ny):
            raise ValueError(f"R must have shape ({ny}, {ny}), got {tuple(R.shape)}")
    check_output_shapes(model, model.m0, jnp.zeros((0,), dtype) if u is None else u)
    state = EKFState(
        jnp.asarray(state.mean, dtype),
        jnp.asarray(state.cov, dtype),
        jnp.asarray(state.log_likelihood, dtype),
        jnp.asarray(state.step, jnp.int32),
    )
    return model, state, y.astype(dtype), u, q_scale, R


class _ArrayLeaf:
    """Placeholder for a traced array leaf in the static key of :func:`ekf_step`."""

    __slots__ = ()


_ARRAY = _ArrayLeaf()


@partial(jax.jit, static_argnums=0)
def _ekf_step_jit(static, arrays, state, y, u, q_scale, R):
    treedef, static_leaves = static
    it = iter(arrays)
    leaves = [next(it) if leaf is _ARRAY else leaf for leaf in static_leaves]
    model = jax.tree_util.tree_unflatten(treedef, leaves)
    return _ekf_step_impl(model, state, y, u, q_scale, R)


_ekf_step_filter_jit = eqx.filter_jit(_ekf_step_impl)


def ekf_step(
    model: NonlinearGaussianSSM,
    state: EKFState,
    y: Float[Array, " ny"],
    u: Float[Array, " nu"] | None = None,
    *,
    q_scale: Float[Array, ""] | None = None,
    R: Float[Array, "ny ny"] | None = None,
) -> tuple[EKFState, Float[Array, " nx"], Float[Array, "nx nx"]]:
    """One online EKF step (jitted; the same step function :func:`ekf` scans).

    Updates the prior in ``state`` with ``y`` (``NaN`` = missing component), then predicts the
    next sample.  Accepts NumPy or JAX arrays (outputs are JAX arrays; ``np.asarray`` them).
    Compiled once per model structure, dtypes and shapes, like ``eqx.filter_jit`` (array leaves
    of the model are traced, everything else is static), so repeated calls with new values
    (new ``y``, ``u``, ``state``, or new array values in the model) do not retrace.  The
    dispatch is a plain ``jax.jit`` keyed on the model's tree structure and non-array leaves,
    which does less Python work per call than a full ``eqx.filter_jit`` partition.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM` (not re-validated here; see
            :func:`ekf_init`).
        state: :class:`EKFState` from :func:`ekf_init` or the previous call.
        y: measurement ``(ny,)``.
        u: input ``(nu,)`` or ``None``.
        q_scale: optional scalar factor on ``Q`` for this step.
        R: optional ``(ny, ny)`` measurement covariance for this step.

    Returns:
        ``(new_state, filtered_mean (nx,), filtered_cov (nx, nx))``; ``new_state`` holds the
        prior of the next sample and the accumulated log-likelihood.
    """
    leaves, treedef = jax.tree_util.tree_flatten(model)
    arrays = [leaf for leaf in leaves if eqx.is_array(leaf)]
    static = (treedef, tuple(_ARRAY if eqx.is_array(leaf) else leaf for leaf in leaves))
    try:
        hash(static)
    except TypeError:  # an unhashable non-array leaf: let equinox handle it
        return _ekf_step_filter_jit(model, state, y, u, q_scale, R)
    return _ekf_step_jit(static, arrays, state, y, u, q_scale, R)


# ---------------------------------------------------------------------------------------
# Ahead-of-time compiled online stepper
# ---------------------------------------------------------------------------------------
class OnlineEKF(OnlineArgs):
    """An EKF for a real-time loop: the step compiled ahead of time with the model frozen in.

    Build it with :func:`ekf_online`.  :meth:`step` is pure; :meth:`update` keeps the state in
    the object.  Both run the same :func:`_step` as :func:`ekf` (so a loop over a record
    reproduces the scan), with ``q_scale = 1`` and the model's ``R``.

    Trade-off: the model's arrays (``Q``, ``R``, the robot parameters inside ``f``/``h``, ...)
    are *constants* of the compiled step — that is what makes a call cheap (only ``state, y, u``
    cross into the executable, and XLA folds the constants) — so changing a value (a new ``Q``
    after tuning, say) needs a new :func:`ekf_online` (one compilation).  Use
    :func:`ekf_step` where the model changes between calls, or for ``q_scale`` / a per-step
    ``R``.

    Latency: a call's cost is mostly JAX's dispatch, which grows with the number of arrays
    crossing into and out of the executable.  :meth:`update` therefore
    runs a second executable of the same step on one *packed* state vector
    ``[m_{k|k} | m_{k+1|k} | vec P_{k+1|k} | log-likelihood]`` and one ``[y | u]`` vector (one
    array in each way besides the state; the step counter is kept in Python), compiled as
    one kernel on CPU and called as a jitted function (JAX's C++ dispatch path), with
    ``[y | u]`` written into one reused NumPy buffer that the JAX array passed to the step
    shares (:func:`~._online.aliased_buffer`: no copy per call)
    (:meth:`~._online.OnlineArgs._packed_stepper`).
    :attr:`state` unpacks it into an :class:`EKFState` on access.

    Attributes:
        model: the model, cast to the working ``dtype``.
        dtype: working floating dtype.
        initial_state: :class:`EKFState` holding the prior ``N(m0, P0)`` of ``x_0``.
        state: the current state of :meth:`update` (starts at ``initial_state``; assigning an
            :class:`EKFState` sets it).
        nu: input size the step was compiled for (``None`` until the first call if not given).
    """

    def __init__(self, model: NonlinearGaussianSSM, dtype=None, nu: int | None = None):
        if not isinstance(model, NonlinearGaussianSSM):
            raise ValueError(f"model must be a NonlinearGaussianSSM, got {type(model).__name__}")
        model.check()
        self._setup(model, working_dtype(model) if dtype is None else dtype, _init, nu)

    @property
    def state(self) -> EKFState:
        return _unpack(self._packed_state, self.model.nx, self._step_count)

    @state.setter
    def state(self, state: EKFState) -> None:
        nx = self.model.nx
        mean, cov = jnp.asarray(state.mean, self.dtype), jnp.asarray(state.cov, self.dtype)
        if mean.shape != (nx,) or cov.shape != (nx, nx):
            raise ValueError(
                f"state must hold a mean ({nx},) and a cov ({nx}, {nx}), got "
                f"{tuple(mean.shape)} and {tuple(cov.shape)}"
            )
        ll = jnp.asarray(state.log_likelihood, self.dtype)
        self._packed_state = _pack(mean, EKFState(mean, cov, ll, None))
        self._step_count = int(state.step)

    def _compile(self, nu: int) -> None:
        if nu < 0:
            raise ValueError(f"nu must be >= 0, got {nu}")
        model, dtype, ny, nx = self.model, self.dtype, self.model.ny, self.model.nx
        check_output_shapes(model, model.m0, jnp.zeros((nu,), dtype))

        def step(state, y, u):
            return _ekf_online_step(model, state, y, u)

        def packed_step(s, yu):  # s as in the class docstring, yu = [y | u]
            new, m_f, _ = _ekf_online_step(model, _unpack(s, nx, 0), yu[:ny], yu[ny:])
            return _pack(m_f, new)

        self._compiled = aot_compile(one_kernel(step), self.initial_state, ny, nu, dtype)
        self._packed_call = self._packed_stepper(one_kernel(packed_step), nu)
        self.nu = nu

    def step(
        self, state: EKFState, y: Float[Array, " ny"], u: Float[Array, " nu"] | None = None
    ) -> tuple[EKFState, Float[Array, " nx"], Float[Array, "nx nx"]]:
        """One EKF step, pure: ``(new_state, filtered_mean (nx,), filtered_cov (nx, nx))``.

        Args:
            state: :class:`EKFState` (``initial_state`` or a previous result), working dtype.
            y: measurement ``(ny,)`` (NumPy or JAX; ``NaN`` = missing component).
            u: input ``(nu,)``, or ``None`` for a model without inputs.
        """
        y, u = self._args(y, u)
        return self._compiled(state, y, u)

    def update(self, y: Float[Array, " ny"], u: Float[Array, " nu"] | None = None) -> np.ndarray:
        """Advance :attr:`state` by one sample (the packed executable); return the filtered
        mean ``(nx,)`` as NumPy (read-only)."""
        yu = self._packed_input(y, u)
        self._packed_state = self._packed_call(self._packed_state, yu)
        self._step_count += 1
        return np.asarray(self._packed_state)[: self._nx]


def _pack(m_f, state: EKFState):
    """``[m_f | state.mean | vec state.cov | state.log_likelihood]`` (the step is not kept)."""
    return jnp.concatenate([m_f, state.mean, state.cov.reshape(-1), state.log_likelihood[None]])


def _unpack(s, nx: int, step) -> EKFState:
    """The :class:`EKFState` in a vector from :func:`_pack`, with the given ``step``."""
    cov = s[2 * nx : 2 * nx + nx * nx].reshape(nx, nx)
    return EKFState(s[nx : 2 * nx], cov, s[-1], jnp.asarray(step, jnp.int32))


def _ekf_online_step(model, state, y, u):
    new, (m_f, P_f, _, _) = _step(model, state, (y, u, None, None))
    return new, m_f, P_f


def ekf_online(model: NonlinearGaussianSSM, dtype=None, *, nu: int | None = None) -> OnlineEKF:
    """An :class:`OnlineEKF`: the EKF step compiled ahead of time (``jax.jit(...).lower(...)
    .compile()``) with the model's arrays closed over, for low-latency online use.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`; its values are frozen into the
            compiled step (rebuild to change ``Q``, ``R`` or the robot parameters).
        dtype: working dtype (default: the model's, as :func:`ekf`).
        nu: input size; compiles now if given, else on the first call (from ``u``'s shape).

    Returns:
        :class:`OnlineEKF` with ``step(state, y, u) -> (state, mean, cov)`` (pure) and
        ``update(y, u) -> mean`` (state kept inside, NumPy out).

    Example::

        filt = ekf_online(model, nu=2)
        for y, u in robot_loop():
            x_hat = filt.update(y, u)   # NumPy in, NumPy out
    """
    return OnlineEKF(model, dtype, nu)
