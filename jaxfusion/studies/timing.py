"""Latency of an online observer step, called from Python as a robot controller would."""

from __future__ import annotations

import time

import jax
import numpy as np


def time_online(step, state, ys: np.ndarray, us: np.ndarray | None, repeats: int = 200):
    """Median and 90th percentile wall time [µs] of ``state, *_ = step(state, y, u)``.

    ``ys``/``us`` are NumPy arrays (one row per call), fed one sample at a time; the output
    is blocked on and converted to NumPy each call, as in a 2 kHz control loop.  The first
    call (compilation) is excluded.
    """
    n = ys.shape[0]
    out = step(state, ys[0], None if us is None else us[0])
    jax.block_until_ready(out)
    state = out[0]
    times = []
    for i in range(repeats):
        k = (i + 1) % n
        t0 = time.perf_counter()
        out = step(state, ys[k], None if us is None else us[k])
        np.asarray(out[1])
        times.append(time.perf_counter() - t0)
        state = out[0]
    t = 1e6 * np.asarray(times)
    return float(np.median(t)), float(np.percentile(t, 90))
