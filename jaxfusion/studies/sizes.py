"""Problem sizes of the studies: ``tiny`` (tests), ``small`` (``make demo``), ``full``."""

from __future__ import annotations

import numpy as np

from ..sim.trajectory import Path, default_path

SIZES = ("tiny", "small", "full")


def check_size(size: str) -> str:
    if size not in SIZES:
        raise ValueError(f"size must be one of {SIZES}, got {size!r}")
    return size


def observer_path(size: str) -> Path:
    """The default pentagon for ``small``/``full``; a short two-corner path for ``tiny``."""
    check_size(size)
    if size == "tiny":
        c = np.array([1.6, 0.6])
        pts = c + np.array([[-0.10, 0.08], [0.08, 0.10], [0.10, -0.06], [-0.10, 0.08]])
        return Path(points=pts, speed=0.6, t_before=0.05, t_after=0.1)
    return default_path()
