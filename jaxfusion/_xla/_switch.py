"""The one switch for the fast path: asked for (environment) and possible (this jax)."""

from __future__ import annotations

import os
import re
import warnings

import jaxlib

ENV_VAR = "JAXFUSION_ONE_KERNEL"

# The oldest jaxlib whose XLA:CPU honours the one-kernel attributes (the lowest jax that
# pyproject.toml admits; older XLA accepts the tagged program but ignores the tag).
OLDEST_JAXLIB = (0, 6, 2)


class FastPathWarning(RuntimeWarning):
    """The one-kernel fast path is off on a jax where it should be on (same values, slower)."""


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(p) for p in re.findall(r"\d+", text)[:3])


_unavailable: str | None = None  # why this jax cannot run the fast path (None: it can)
if _version(jaxlib.__version__) < OLDEST_JAXLIB:
    _unavailable = (
        f"jaxlib {jaxlib.__version__} is older than "
        f"{'.'.join(map(str, OLDEST_JAXLIB))}, whose XLA:CPU first compiles the tagged calls"
    )
_warned = False


def requested() -> bool:
    """Whether the user left the fast path on (``JAXFUSION_ONE_KERNEL`` unset or not ``0``)."""
    return os.environ.get(ENV_VAR, "1") != "0"


def possible() -> bool:
    """Whether this jax can run the fast path (nothing it needs has failed so far)."""
    return _unavailable is None


def fast_path_enabled() -> bool:
    """Whether :func:`~jaxfusion._xla.one_kernel` compiles functions as one kernel on a CPU.

    Read at each lowering, so setting ``JAXFUSION_ONE_KERNEL`` affects programs compiled
    afterwards (not those already in JAX's caches)."""
    return requested() and _unavailable is None


def fast_path_status() -> str:
    """One line: ``"on"``, or ``"off: <why>"``."""
    if not requested():
        return f"off: {ENV_VAR}=0"
    return "on" if _unavailable is None else f"off: {_unavailable}"


def mark_unavailable(reason: str) -> None:
    """Turn the fast path off for this process because this jax cannot run it."""
    global _unavailable
    if _unavailable is None:
        _unavailable = reason


def warn_if_off() -> None:
    """Warn once per process if the fast path was asked for but this jax cannot run it."""
    global _warned
    if _warned or _unavailable is None or not requested():
        return
    _warned = True
    warnings.warn(
        f"jaxfusion: the one-kernel fast path for XLA:CPU is off ({_unavailable}); results "
        f"are the same, filters on a CPU run slower.  Set {ENV_VAR}=0 to silence this.",
        FastPathWarning,
        stacklevel=3,
    )
