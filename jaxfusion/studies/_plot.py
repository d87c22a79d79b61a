"""Matplotlib helpers shared by the studies.

Figures are plain :class:`matplotlib.figure.Figure` objects drawn without ``pyplot``, so the
studies work headless and never switch the backend of the caller (a notebook keeps its
inline backend; ``plt.show()`` there is unaffected).
"""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from .._files import atomic_write


def subplots(nrows: int = 1, ncols: int = 1, figsize=(6.4, 4.8), **kw):
    """``(fig, axes)`` like ``plt.subplots``, but a free-standing figure."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def new_figure(w: float = 6.4, h: float = 4.8):
    return subplots(figsize=(w, h))


def save(fig, path: str) -> str:
    """Save ``fig`` to ``path`` (format from the suffix) atomically; returns ``path``."""
    fig.tight_layout()
    with atomic_write(path) as fh:
        fig.savefig(fh, dpi=120, format=os.path.splitext(path)[1][1:] or "png")
    return path


def path_axes(ax, tcp_ref, eval_mask, start, home=None, label="reference"):
    """Draw a TCP path like the seed's figure: whole path thin, evaluation part bold,
    the start point and (optionally) the TCP at ``q_a = 0`` marked.  Units: mm."""
    p = 1000 * np.asarray(tcp_ref)
    m = np.asarray(eval_mask, dtype=bool)
    ax.plot(p[:, 0], p[:, 1], color="0.6", lw=1.0, label=f"{label} (whole)")
    pe = np.where(m[:, None], p, np.nan)
    ax.plot(pe[:, 0], pe[:, 1], color="k", lw=2.2, label="evaluation part")
    s = 1000 * np.asarray(start)
    ax.plot(s[0], s[1], "o", ms=8, mfc="none", mec="tab:red", mew=2, label="start point")
    if home is not None:
        h = 1000 * np.asarray(home)
        ax.plot(h[0], h[1], "x", ms=9, color="tab:blue", mew=2, label="TCP at $q_a=0$")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
