"""Input validation shared by the whole package.

Every public function validates what it is given *before* tracing starts, so a user sees
``ValueError: Q must be symmetric positive definite, shape (4, 4)`` instead of a NaN three
layers deep.  Value checks (symmetry, definiteness, finiteness) are only run on concrete
arrays: inside ``jit``/``grad`` the inputs are tracers and only shapes are checked.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds actual values (not a tracer inside a transform)."""
    return not isinstance(x, jax.core.Tracer)


def as_array(name: str, x, ndim: int | None = None, shape: tuple | None = None):
    """Convert ``x`` to a JAX array and check its rank and (partial) shape.

    ``shape`` may contain ``None`` for free dimensions.  Raises ``ValueError`` naming
    ``name`` and the expected shape, or naming ``name`` for a complex array (every array in
    the package is real).
    """
    if x is None:
        raise ValueError(f"{name} must be an array, got None")
    try:
        a = jnp.asarray(x)
    except TypeError as e:  # pragma: no cover - exotic inputs
        raise ValueError(f"{name} must be array-like, got {type(x).__name__}") from e
    if jnp.issubdtype(a.dtype, jnp.complexfloating):  # a cast would drop the imaginary part
        raise ValueError(f"{name} must be real, got dtype {a.dtype}")
    if shape is not None:
        ndim = len(shape)
    if ndim is not None and a.ndim != ndim:
        want = _fmt(shape) if shape is not None else f"{ndim} dimensions"
        raise ValueError(f"{name} must have shape {want}, got {tuple(a.shape)}")
    if shape is not None:
        for got, want in zip(a.shape, shape, strict=True):
            if want is not None and got != want:
                raise ValueError(f"{name} must have shape {_fmt(shape)}, got {tuple(a.shape)}")
    return a


def as_float_array(name: str, x, ndim: int | None = None, shape: tuple | None = None):
    """:func:`as_array`, with integer and boolean arrays converted to the default float dtype
    (JAX's differentiation and the filters' matrix algebra need floating point)."""
    a = as_array(name, x, ndim=ndim, shape=shape)
    if not jnp.issubdtype(a.dtype, jnp.inexact):
        a = a.astype(jnp.result_type(float))
    return a


def _fmt(shape) -> str:
    return "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"


def check_positive(name: str, value, strict: bool = True) -> None:
    """Raise ``ValueError`` unless ``value`` (a concrete scalar or array) is > 0 (>= 0)."""
    if not is_concrete(value):
        return
    v = np.asarray(value)
    ok = np.all(v > 0) if strict else np.all(v >= 0)
    if not ok or not np.all(np.isfinite(v)):
        rel = "> 0" if strict else ">= 0"
        raise ValueError(f"{name} must be finite and {rel}, got {value}")


def check_count(name: str, value, minimum: int = 1) -> int:
    """``value`` as an ``int`` >= ``minimum``; a non-integral number (``1.7``) or a bool is
    refused rather than truncated."""
    ok = isinstance(value, int | np.integer) and not isinstance(value, bool)
    if not ok and isinstance(value, float | np.floating) and float(value).is_integer():
        ok = True
    if not ok or int(value) < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` if a concrete array contains NaN or inf."""
    if x is None or not is_concrete(x):
        return
    if not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"{name} must not contain NaN or inf")


def check_spd(name: str, M, n: int | None = None, semi: bool = False) -> None:
    """Raise ``ValueError`` unless ``M`` is a symmetric positive (semi)definite ``(n, n)``.

    Symmetry is checked to a relative tolerance of ``1e-8`` (``1e-5`` in float32); definiteness
    by the smallest eigenvalue (``>= 0`` for ``semi``).
    """
    M = as_array(name, M, shape=(n, n) if n is not None else None, ndim=2)
    if M.shape[0] != M.shape[1]:
        raise ValueError(f"{name} must be square, got shape {tuple(M.shape)}")
    if not is_concrete(M):
        return
    A = np.asarray(M, dtype=np.float64)
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name} must not contain NaN or inf")
    tol = 1e-5 if M.dtype == jnp.float32 else 1e-8
    scale = max(np.abs(A).max(), np.finfo(np.float64).tiny)
    if np.abs(A - A.T).max() > tol * scale:
        raise ValueError(f"{name} must be symmetric, shape {tuple(M.shape)}")
    if A.size == 0:
        return
    lam = np.linalg.eigvalsh(A).min()
    if semi and lam < -tol * scale:
        raise ValueError(f"{name} must be positive semidefinite (min eigenvalue {lam:.3g})")
    if not semi and lam <= 0:
        raise ValueError(f"{name} must be positive definite (min eigenvalue {lam:.3g})")
