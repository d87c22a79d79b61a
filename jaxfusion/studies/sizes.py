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


def short_path(scale: float = 1.0, n_corners: int = 3, speed: float = 1.0) -> Path:
    """The first ``n_corners`` corners of the default pentagon scaled by ``scale`` about its
    centre, at peak speed ``speed`` [m/s] (a shorter record)."""
    p = default_path(scale)
    pts = p.points[: n_corners + 1]
    return Path(points=pts, speed=speed, blend=p.blend, t_before=0.1, t_after=0.2,
                eval_moves=(1, -1))  # fmt: skip


def covariance_settings(size: str) -> dict:
    """Record and optimiser sizes of the covariance study."""
    check_size(size)
    if size == "tiny":
        return {"path": short_path(0.4, 2), "steps": 3, "learning_rate": 0.5, "still_s": 0.2}
    if size == "small":
        return {"path": short_path(1.0, 3), "steps": 12, "learning_rate": 0.5, "still_s": 1.0}
    return {"path": default_path(), "steps": 60, "learning_rate": 0.3, "still_s": 2.0}


def em_settings(size: str) -> dict:
    """Record and iteration sizes of the EM study."""
    check_size(size)
    if size == "tiny":
        return {"path": short_path(0.4, 2), "starts": 4, "iters": 3, "steps": 3}
    if size == "small":
        return {"path": short_path(0.6, 2), "starts": 32, "iters": 15, "steps": 20}
    return {"path": short_path(1.0, 3), "starts": 64, "iters": 40, "steps": 60}


def identify_settings(size: str) -> dict:
    """Records, cases and optimiser sizes of the identification study: the identification
    path, another path for the evaluation, the parameters the sensitivity ranks (none at
    ``tiny``), the Adam steps before the Newton finish."""
    check_size(size)
    cases = ("stiffness", "payload", "SIM3", "SIM2 (k, d)", "SIM2 (prior)")
    ranked = ("k", "d", "fv", "fc", "acc_pos", "acc_angle", "Ic", "payload")
    if size == "tiny":  # the evaluation path: the same moved 7 cm (same length, one compile)
        p = short_path(0.4, 2)
        moved = p._replace(points=p.points + np.array([0.05, -0.05]))
        return {"path": p, "eval_path": moved, "cases": ("stiffness",), "candidates": (),
                "adam_steps": 0, "newton_steps": 6}  # fmt: skip
    if size == "small":
        return {"path": short_path(0.4, 2), "eval_path": short_path(0.5, 3),
                "cases": cases, "candidates": ranked, "adam_steps": 0,
                "newton_steps": 10}  # fmt: skip
    return {"path": default_path(), "eval_path": short_path(0.8, 3),
            "cases": cases, "candidates": ranked, "adam_steps": 100,
            "newton_steps": 15}  # fmt: skip
