"""Validation and preparation of the filters' public inputs, shared by every filter module.

Each check raises ``ValueError`` naming the offending argument.  Value checks (NaN, signs,
definiteness) run only on concrete arrays; under ``jit``/``vmap``/``grad`` only shapes are
checked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import as_array, check_finite, check_positive, is_concrete
from ..ssm import NonlinearGaussianSSM

__all__ = ["check_model", "check_output_shapes", "prepare", "working_dtype"]


def working_dtype(model: NonlinearGaussianSSM):
    """Working floating dtype: that of the model's arrays (default float if they are ints)."""
    return jnp.result_type(float, model.m0, model.P0, model.Q, model.R)


def check_model(model) -> NonlinearGaussianSSM:
    """``model`` itself, after checking that it is a valid :class:`NonlinearGaussianSSM`."""
    if not isinstance(model, NonlinearGaussianSSM):
        raise ValueError(f"model must be a NonlinearGaussianSSM, got {type(model).__name__}")
    model.check()
    return model


def check_output_shapes(model: NonlinearGaussianSSM, x, u) -> None:
    """Trace-time check that ``f``, ``h`` and ``G`` return the shapes the model declares."""
    nx, ny, nv = model.nx, model.ny, model.nv
    fs = jax.eval_shape(model.f, x, u)
    if getattr(fs, "shape", None) != (nx,):
        raise ValueError(f"f must return shape ({nx},), got {getattr(fs, 'shape', fs)}")
    hs = jax.eval_shape(model.h, x, u)
    if getattr(hs, "shape", None) != (ny,):
        raise ValueError(
            f"h must return shape ({ny},) (ny = R.shape[0]), got {getattr(hs, 'shape', hs)}"
        )
    if model.G is not None:
        gs = jax.eval_shape(model.G, x)
        if getattr(gs, "shape", None) != (nx, nv):
            raise ValueError(f"G must return shape ({nx}, {nv}), got {getattr(gs, 'shape', gs)}")


def _check_Rs(Rs, N: int, ny: int):
    Rs = as_array("Rs", Rs, shape=(N, ny, ny))
    if not is_concrete(Rs) or Rs.size == 0:
        return Rs
    A = np.asarray(Rs, dtype=np.float64)
    if not np.all(np.isfinite(A)):
        raise ValueError("Rs must not contain NaN or inf")
    scale = np.maximum(np.abs(A).max(axis=(1, 2)), np.finfo(np.float64).tiny)
    tol = 1e-5 if Rs.dtype == jnp.float32 else 1e-8
    asym = np.abs(A - np.swapaxes(A, 1, 2)).max(axis=(1, 2))
    bad = np.flatnonzero(asym > tol * scale)
    if bad.size:
        raise ValueError(f"Rs[{bad[0]}] must be symmetric, shape ({ny}, {ny})")
    lam = np.linalg.eigvalsh(A).min(axis=1)
    bad = np.flatnonzero(lam <= 0)
    if bad.size:
        raise ValueError(
            f"Rs[{bad[0]}] must be positive definite (min eigenvalue {lam[bad[0]]:.3g})"
        )
    return Rs


def prepare(model, ys, us, q_scale=None, Rs=None, *, min_len: int = 1):
    """Validate the public inputs of a filter over a record before tracing; return
    ``(model, ys, us, q_scale, Rs)``, the arrays in the working dtype.

    Args:
        model: :class:`~jaxfusion.NonlinearGaussianSSM`.
        ys: measurements ``(N, ny)``, ``N >= min_len``; ``NaN`` marks missing, ``inf`` is an
            error.
        us: inputs ``(N, nu)`` or ``None``.
        q_scale: per-sample process-noise scale ``(N,)``, ``>= 0``, or ``None``.
        Rs: per-sample measurement covariances ``(N, ny, ny)`` or ``None``.
    """
    model = check_model(model)
    dtype = working_dtype(model)
    ny = model.ny
    ys = as_array("ys", ys, shape=(None, ny))
    N = ys.shape[0]
    if N < min_len:
        raise ValueError(f"ys must have at least {min_len} sample(s) (N >= {min_len}), got N={N}")
    if is_concrete(ys) and np.any(np.isinf(np.asarray(ys))):
        raise ValueError("ys must not contain inf (use NaN for missing measurements)")
    ys = ys.astype(dtype)
    if us is not None:
        us = as_array("us", us, ndim=2)
        if us.shape[0] != N:
            raise ValueError(f"us must have shape ({N}, nu) to match ys, got {tuple(us.shape)}")
        check_finite("us", us)
        if jnp.issubdtype(us.dtype, jnp.floating):
            us = us.astype(dtype)
    if q_scale is not None:
        q_scale = as_array("q_scale", q_scale, shape=(N,))
        check_positive("q_scale", q_scale, strict=False)
        q_scale = q_scale.astype(dtype)
    if Rs is not None:
        Rs = _check_Rs(Rs, N, ny).astype(dtype)
    return model, ys, us, q_scale, Rs
