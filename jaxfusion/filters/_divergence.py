"""Detecting a diverged run: the first sample whose mean or covariance is not finite.

The filters never stop or warn inside their scan (that would cost the one-kernel form and
does not work under ``jit``/``vmap``): a run that diverges — a wild input, a sample time
beyond the discretisation's stability limit, a bad prior — carries NaN or inf from some
sample on.  :func:`check_finite` is the check to run on a result before using it.
"""

from __future__ import annotations

import numpy as np

from .._checks import is_concrete

__all__ = ["DivergenceError", "check_finite", "first_nonfinite"]


class DivergenceError(ValueError):
    """A result holds a non-finite mean or covariance.

    Attributes:
        sample: the first sample ``k`` (index into the leading axis) that is not finite.
        field: the result's field where it was found first (``"filtered_means"``, ...).
    """

    def __init__(self, message: str, sample: int, field: str):
        super().__init__(message)
        self.sample = sample
        self.field = field


def _per_sample_fields(result):
    """``[(name, array)]``: the means and covariances of ``result``, samples first."""
    if hasattr(result, "_fields"):  # FilterResult, SmootherResult, ParticleFilterResult, ...
        return [
            (k, v)
            for k, v in zip(result._fields, result, strict=True)
            if (k.endswith("means") or k.endswith("covs")) and v is not None
        ]
    return [("means", result)]  # a plain (N, nx) array of estimates (the linear observer)


def first_nonfinite(result) -> tuple[int, str] | None:
    """``(k, field)`` of the first sample ``k`` whose mean or covariance holds NaN or inf
    (``None`` when every one is finite).

    Args:
        result: a :class:`~jaxfusion.FilterResult`, :class:`~jaxfusion.SmootherResult`,
            :class:`~jaxfusion.filters.ParticleFilterResult` (the fields whose names end in
            ``means`` or ``covs``, each ``(N, ...)``) or an ``(N, nx)`` array of estimates.
            Concrete arrays only (call it outside ``jit``).

    Raises:
        ValueError: ``result`` holds tracers.
    """
    best = None
    for name, a in _per_sample_fields(result):
        if not is_concrete(a):
            raise ValueError("result must hold concrete arrays: check it outside jit/vmap")
        a = np.asarray(a)
        if a.ndim == 0:
            continue
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            if best is None or k < best[0]:
                best = (k, name)
    return best


def check_finite(result, what: str = "the filter"):
    """Return ``result`` if every mean and covariance in it is finite, else raise.

    Args:
        result: as for :func:`first_nonfinite`.
        what: how the message names the run (``"OBS1 on log.csv"``).

    Returns:
        ``result``, unchanged.

    Raises:
        DivergenceError: a ``ValueError`` naming the first non-finite sample (``.sample``)
            and the field (``.field``).
    """
    found = first_nonfinite(result)
    if found is not None:
        k, name = found
        raise DivergenceError(
            f"{what} diverged: {name} is NaN or inf at sample {k} (the first such sample)",
            sample=k,
            field=name,
        )
    return result
