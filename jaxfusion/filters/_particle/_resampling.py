r"""Resampling: ancestor indices from log-weights, and how the particle filter calls it.

**The contract.**  A resampling scheme is a callable ``(key, log_weights, n) -> indices``:
``key`` a PRNG key, ``log_weights (N,)`` *log*-weights (unnormalised are fine; the filter
passes normalised ones, ``logsumexp == 0``), ``n`` the number of ancestors (a Python int) and
``indices`` ``(n,)`` integers in ``[0, N)``.  Log-weights, not weights, as everywhere in the
filter: they neither underflow nor need renormalising.  Pass any such callable as
``particle_filter(..., resampling=fn)`` (it runs under ``jit`` inside the filter's scan; a
function, not a lambda made anew per call, so that the compiled filter is reused); the
strings ``"systematic"``, ``"stratified"``, ``"multinomial"`` name the built-ins.

**The built-ins** draw ``n`` ancestor indices :math:`a_1..a_n` from the normalised weights
:math:`W_i = e^{\ell_i} / \sum_j e^{\ell_j}` of ``N`` particles so that every particle is
chosen, in expectation, :math:`n W_i` times (all three are unbiased):

* :func:`multinomial`: :math:`n` independent draws, :math:`a_j = F^{-1}(U_j)`,
  :math:`U_j \sim U[0,1)`;
* :func:`stratified`: one uniform per stratum, :math:`U_j = (j + V_j)/n`, :math:`V_j \sim U[0,1)`;
* :func:`systematic`: one uniform for all, :math:`U_j = (j + V)/n`, :math:`V \sim U[0,1)`;

where :math:`F^{-1}(u) = \min\{i : \sum_{l \le i} W_l > u\}` is found with a search on the
cumulative weights, :math:`O(n \log N)` (for the two sorted schemes, optionally from each
particle's count of points instead, :math:`O(N + n)`: :func:`ancestors_normalised`).
Particles of zero weight are never chosen.  Stratified and systematic resampling have lower
variance than multinomial (systematic the lowest in practice, so the filter defaults to it).
The filter recognises the built-ins (:func:`ancestors`) and runs their specialised forms on
the weights it has at hand: the search inside a one-kernel scan, the counts in XLA's ordinary
program; the same indices as calling them.

The weights are normalised in log space (``logsumexp``).  If every log-weight is ``-inf`` or
``NaN`` (all weights underflowed) the schemes fall back to uniform weights instead of
producing ``NaN``; ``NaN`` log-weights are treated as ``-inf``.

All functions are pure, take an explicit PRNG key, and work under ``jit`` and ``vmap``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..._types import Array, Float, PRNGKeyArray

__all__ = [
    "SCHEMES",
    "ancestors",
    "ancestors_normalised",
    "as_resampling",
    "multinomial",
    "normalise_log_weights",
    "stratified",
    "systematic",
]


def normalise_log_weights(
    log_weights: Float[Array, " N"],
) -> tuple[Float[Array, " N"], Float[Array, ""]]:
    r"""Normalised log-weights :math:`\ell_i - \log\sum_j e^{\ell_j}` and the normaliser.

    ``NaN`` entries count as ``-inf``.  When every entry is ``-inf`` the normaliser is ``-inf``
    and the returned log-weights are uniform, :math:`-\log N` (so downstream code stays finite;
    the caller decides what the ``-inf`` normaliser means).

    Args:
        log_weights: unnormalised log-weights ``(N,)``.

    Returns:
        ``(log_W (N,), log_sum ())`` with ``logsumexp(log_W) == 0``.
    """
    lw = jnp.where(jnp.isnan(log_weights), -jnp.inf, log_weights)
    top = jnp.max(lw)
    dead = ~jnp.isfinite(top)  # all -inf (top == -inf); +inf weights are not produced here
    top_safe = jnp.where(dead, 0.0, top)
    shifted = lw - top_safe  # <= 0, the largest is 0
    log_rest = jnp.log(jnp.sum(jnp.exp(shifted)))  # in [0, log N]
    n = lw.shape[0]
    uniform = jnp.full_like(lw, -jnp.log(jnp.asarray(n, dtype=lw.dtype)))
    # (lw - top) - log_rest, not lw - (top + log_rest): the latter loses log_rest to rounding
    # when |top| is huge (e.g. -1e60 after an outlier)
    log_W = jnp.where(dead, uniform, shifted - log_rest)
    return log_W, jnp.where(dead, -jnp.inf, top_safe + log_rest)


def _inverse_cdf(log_weights: Float[Array, " N"], u: Float[Array, " n"]) -> Array:
    """Indices ``min{i : cumsum(W)_i > u_j}`` for sorted or unsorted ``u`` in ``[0, 1)``."""
    log_W, _ = normalise_log_weights(log_weights)
    return _inverse_cdf_normalised(jnp.exp(log_W), u)


def _inverse_cdf_normalised(W: Float[Array, " N"], u: Float[Array, " n"]) -> Array:
    """:func:`_inverse_cdf` for weights ``W`` that already sum to one."""
    idx = jnp.searchsorted(_cdf(W), u, side="right")
    return jnp.minimum(idx, W.shape[0] - 1).astype(jnp.int32)


def _offsets(name: str, key: PRNGKeyArray, n: int, dtype) -> Array:
    """The uniform draws of scheme ``name``: ``V ()`` (systematic), ``V_j (n,)`` (stratified),
    the points ``U_j (n,)`` themselves (multinomial)."""
    return jax.random.uniform(key, () if name == "systematic" else (n,), dtype=dtype)


def _uniforms(name: str, key: PRNGKeyArray, n: int, dtype) -> Float[Array, " n"]:
    """The ``n`` points ``U_j`` of scheme ``name`` (module docstring)."""
    v = _offsets(name, key, n, dtype)
    return v if name == "multinomial" else (jnp.arange(n, dtype=dtype) + v) / n


def _cdf(W: Float[Array, " N"]) -> Float[Array, " N"]:
    """Cumulative weights, the last entry exactly 1 (for ``W`` summing to one)."""
    # A parallel prefix sum (pairwise, so also the more accurate), not ``jnp.cumsum``: that
    # lowers to a reduce-window, and the ``.at[-1].set`` below to a scatter, neither of which
    # compiles inside the particle filter's one-kernel scan (``jaxfusion._xla.one_kernel``).
    cdf = jax.lax.associative_scan(jnp.add, W)
    # Guard against rounding: the last entry is exactly 1, so every u < 1 finds an index.
    return jnp.where(jnp.arange(W.shape[0]) == W.shape[0] - 1, jnp.ones_like(cdf), cdf)


def _ancestors_by_counts(name: str, key: PRNGKeyArray, W: Float[Array, " N"], n: int) -> Array:
    r"""Systematic or stratified ancestors from the number of points below each cumulative
    weight, without a search.

    With the sorted points :math:`U_j = (j + V_j)/n` and cumulative weights :math:`c_i`, the
    count :math:`m_i = \#\{j : U_j < c_i\}` has a closed form: systematic (one
    :math:`V`) :math:`m_i = \lceil n c_i - V \rceil` clipped to :math:`[0, n]`; stratified,
    with :math:`f_i = \lfloor n c_i \rfloor`, :math:`m_i = f_i + [V_{f_i} < n c_i - f_i]`
    (:math:`n` where :math:`f_i = n`).  The ancestor of point :math:`j` is
    :math:`a_j = \#\{i : m_i \le j\}` (:math:`U_j` lies in :math:`[c_{a_j - 1}, c_{a_j})`),
    a histogram of the :math:`m_i` (a scatter-add) and its prefix sum: :math:`O(N + n)`.
    The same draws as the search (:func:`_inverse_cdf_normalised` on :func:`_uniforms`), up to
    the rounding of a point within an ulp of a cumulative weight.
    """
    N = W.shape[0]
    c = _cdf(W)
    v = _offsets(name, key, n, W.dtype)  # the search's draws (_uniforms)
    if name == "systematic":
        m = jnp.clip(jnp.ceil(n * c - v), 0, n).astype(jnp.int32)
    else:
        f = jnp.floor(n * c)
        fi = jnp.clip(f, 0, n - 1).astype(jnp.int32)
        m = jnp.where(f >= n, n, (f + (v[fi] < n * c - f)).astype(jnp.int32))
    m = jnp.where(jnp.arange(N) == N - 1, n, m)  # c_{N-1} = 1 lies above every point
    hist = jnp.zeros((n + 1,), jnp.int32).at[m].add(1)
    return jnp.cumsum(hist)[:n].astype(jnp.int32)


def ancestors_normalised(
    name: str, key: PRNGKeyArray, W: Float[Array, " N"], n: int, *, by_counts: bool = False
) -> Array:
    """Ancestor indices of scheme ``name`` for normalised weights ``W`` (``sum W = 1``).

    The same draws as ``SCHEMES[name](key, log(W), n)`` without normalising again (the particle
    filter has ``W`` at hand); no underflow guard, ``W`` must be valid.

    ``by_counts``: for ``systematic`` and ``stratified``, find the ancestors from each
    particle's count of points (:func:`_ancestors_by_counts`: a scatter-add and a prefix sum)
    instead of a binary search over the cumulative weights — the same indices, faster in
    XLA's ordinary program, but a scatter keeps a program from compiling as one kernel
    (``jaxfusion._xla.one_kernel``).  ``multinomial`` always searches (its points are not
    sorted).
    """
    n = _check_n(n)
    if by_counts and name in ("systematic", "stratified"):
        return _ancestors_by_counts(name, key, W, n)
    return _inverse_cdf_normalised(W, _uniforms(name, key, n, W.dtype))


def _check_n(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer (number of draws), got {n!r}")
    return n


def systematic(key: PRNGKeyArray, log_weights: Float[Array, " N"], n: int) -> Array:
    r"""Systematic resampling: :math:`U_j = (j + V)/n`, one :math:`V \sim U[0, 1)`.

    Args:
        key: PRNG key.
        log_weights: unnormalised log-weights ``(N,)``.
        n: number of ancestors to draw (static Python int).

    Returns:
        ancestor indices ``(n,)``, ``int32``, sorted ascending.
    """
    n = _check_n(n)
    dtype = jnp.result_type(log_weights, float)
    return _inverse_cdf(log_weights, _uniforms("systematic", key, n, dtype))


def stratified(key: PRNGKeyArray, log_weights: Float[Array, " N"], n: int) -> Array:
    r"""Stratified resampling: :math:`U_j = (j + V_j)/n`, independent :math:`V_j \sim U[0, 1)`.

    Args:
        key: PRNG key.
        log_weights: unnormalised log-weights ``(N,)``.
        n: number of ancestors to draw (static Python int).

    Returns:
        ancestor indices ``(n,)``, ``int32``, sorted ascending.
    """
    n = _check_n(n)
    dtype = jnp.result_type(log_weights, float)
    return _inverse_cdf(log_weights, _uniforms("stratified", key, n, dtype))


def multinomial(key: PRNGKeyArray, log_weights: Float[Array, " N"], n: int) -> Array:
    r"""Multinomial resampling: ``n`` independent draws :math:`a_j \sim \mathrm{Cat}(W)`.

    Args:
        key: PRNG key.
        log_weights: unnormalised log-weights ``(N,)``.
        n: number of ancestors to draw (static Python int).

    Returns:
        ancestor indices ``(n,)``, ``int32`` (in draw order, not sorted).
    """
    n = _check_n(n)
    dtype = jnp.result_type(log_weights, float)
    return _inverse_cdf(log_weights, _uniforms("multinomial", key, n, dtype))


SCHEMES: dict[str, Callable] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
}
"""The built-in schemes by name (the strings the ``resampling=`` argument accepts)."""


def as_resampling(resampling) -> Callable:
    """The resampling callable for the ``resampling=`` argument: a name of :data:`SCHEMES`
    or any callable ``(key, log_weights, n) -> indices``; ``ValueError`` otherwise."""
    if isinstance(resampling, str):
        if resampling in SCHEMES:
            return SCHEMES[resampling]
    elif callable(resampling):
        return resampling
    raise ValueError(
        "resampling must be a callable (key, log_weights, n) -> indices (n,) or one of "
        f"{tuple(SCHEMES)}, got {resampling!r}"
    )


def ancestors(
    resampling: Callable,
    key: PRNGKeyArray,
    W: Float[Array, " N"],
    log_W: Float[Array, " N"],
    n: int,
    *,
    by_counts: bool = False,
) -> Array:
    """``n`` ancestor indices ``(n,)`` int32 by ``resampling`` for the normalised weights ``W``
    (and their logarithms ``log_W``).

    A built-in runs :func:`ancestors_normalised` on ``W`` (``by_counts`` as there); any other
    callable is called as ``resampling(key, log_W, n)``, and its output checked at trace time.
    """
    name = next((nm for nm, fn in SCHEMES.items() if fn is resampling), None)
    if name is not None:
        return ancestors_normalised(name, key, W, n, by_counts=by_counts)
    idx = resampling(key, log_W, n)
    shape, dtype = jnp.shape(idx), getattr(idx, "dtype", None)
    if shape != (n,) or dtype is None or not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(
            f"resampling must return {n} integer ancestor indices, shape ({n},); "
            f"{getattr(resampling, '__name__', resampling)!r} returned shape {shape}, "
            f"dtype {dtype}"
        )
    return jnp.asarray(idx).astype(jnp.int32)
