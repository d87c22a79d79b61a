r"""Pole placement for the linear observer (OBS6): an offline design step in NumPy (float64).

:func:`place_poles` works by duality: ``L^T`` is the state feedback that places
``eig(F^T - C^T L^T)``.  The algorithm is the eigenvector method of Kautsky, Nichols and Van
Dooren (1985, "method 0"): the closed-loop eigenvector of each pole is chosen in its admissible
subspace so that the eigenvector matrix is as well conditioned as possible, which makes the
placed poles insensitive to perturbations; complex-conjugate pairs are handled in their real
2-D invariant subspace.  Poles repeated more often than the number of (independent) outputs
cannot have independent eigenvectors; those are placed by Ackermann's formula on a random
single-output combination made cyclic by a random output injection (deterministic seed).

:func:`design_observer` turns the requested poles (default :func:`default_poles`) into the gain
of a :class:`~jaxfusion.filters.LinearObserver`; :func:`linear_observer_from_model` reads the
matrices off an affine :class:`~jaxfusion.NonlinearGaussianSSM` first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float
from ._linear_observer import FORMS, LinearObserver

__all__ = [
    "default_poles",
    "design_observer",
    "linear_observer_from_model",
    "observable_dimension",
    "place_poles",
]


def _concrete(name: str, x, ndim: int) -> np.ndarray:
    if isinstance(x, jax.core.Tracer):
        raise ValueError(f"{name} must be a concrete array (pole placement is an offline step)")
    try:
        a = np.asarray(x)
    except TypeError as e:  # pragma: no cover
        raise ValueError(f"{name} must be array-like, got {type(x).__name__}") from e
    if a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must not contain NaN or inf")
    return a


def observable_dimension(A, C, rtol: float = 1e-10) -> int:
    r"""Dimension of the observable subspace of ``(A, C)`` (the rank of the observability matrix).

    Computed with the orthogonal staircase algorithm on the dual pair ``(A^T, C^T)`` (SVD rank
    decisions with tolerance ``rtol * max(||A||_2, ||C||_2)``), which is reliable where the
    explicit observability matrix :math:`[C; CA; \dots; CA^{n-1}]` is not (its singular values
    spread like :math:`T_s^{n-1}` for a fast-sampled chain of integrators).

    Args:
        A: ``(nx, nx)``.
        C: ``(ny, nx)``.
        rtol: relative rank tolerance.

    Returns:
        the observable dimension, ``nx`` when ``(A, C)`` is observable.
    """
    A = np.asarray(A, dtype=float)
    C = np.asarray(C, dtype=float)
    n = A.shape[0]
    scale = max(np.linalg.norm(A, 2) if A.size else 0.0, np.linalg.norm(C, 2) if C.size else 0.0)
    tol = rtol * max(scale, np.finfo(float).tiny)
    Acur, Bcur = A.T.copy(), C.T.copy()
    dim = 0
    while dim < n and Bcur.size:
        U, s, _ = np.linalg.svd(Bcur, full_matrices=True)
        r = int(np.sum(s > tol))
        if r == 0:
            break
        dim += r
        if dim >= n:
            return n
        At = U.T @ Acur @ U
        Bcur = At[r:, :r]
        Acur = At[r:, r:]
    return dim


def _check_poles(poles, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``poles``; return ``(real poles, upper-half-plane complex poles)``."""
    if isinstance(poles, jax.core.Tracer):
        raise ValueError("poles must be a concrete array (pole placement is an offline step)")
    p = np.atleast_1d(np.asarray(poles)).astype(complex)
    if p.ndim != 1 or p.shape[0] != n:
        raise ValueError(f"poles must have shape ({n},) (one pole per state), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("poles must be finite")
    tol = 1e-10 * max(1.0, np.abs(p).max())
    is_real = np.abs(p.imag) <= tol
    real = np.sort(p[is_real].real)
    upper = p[~is_real & (p.imag > 0)]
    lower = p[~is_real & (p.imag < 0)]
    # match every upper pole with the nearest unmatched conjugate of a lower one
    partners = list(np.conj(lower))
    paired = len(upper) == len(partners)
    for a in upper if paired else ():
        j = int(np.argmin([abs(a - b) for b in partners]))
        if abs(a - partners[j]) > 1e-8 * max(1.0, abs(a)):
            paired = False
            break
        partners.pop(j)
    if not paired:
        raise ValueError(
            "poles must be real or come in complex-conjugate pairs (a system with real matrices "
            f"has a real characteristic polynomial), got {p}"
        )
    return real, np.asarray(upper, dtype=complex)


def _subspace(A: np.ndarray, Uperp: np.ndarray, lam) -> np.ndarray:
    """Orthonormal basis of ``{x : (A - lam I) x in range(B)}`` = null(Uperp^H (A - lam I))."""
    n = A.shape[0]
    if Uperp.shape[1] == 0:
        return np.eye(n, dtype=complex if np.iscomplexobj(lam) else float)
    M = Uperp.conj().T @ (A - lam * np.eye(n))
    _, s, Vh = np.linalg.svd(M, full_matrices=True)
    tol = max(M.shape) * np.finfo(float).eps * max(s[0] if s.size else 0.0, 1.0)
    rank = int(np.sum(s > tol))
    return Vh[rank:].conj().T


def _complement(Xr: np.ndarray, cols: list[int], k: int) -> np.ndarray:
    """Orthonormal ``(n, k)`` basis orthogonal to the columns of ``Xr`` other than ``cols``."""
    n = Xr.shape[0]
    others = np.delete(Xr, cols, axis=1)
    if others.shape[1] == 0:
        return np.eye(n)[:, :k]
    U, _, _ = np.linalg.svd(others, full_matrices=True)
    return U[:, n - k :]


def _place_knv(A, B1, real, upper, maxiter: int, rng):
    """KNV method 0 for ``A - B1 K`` (``B1`` orthonormal columns); ``None`` if impossible."""
    n, r = B1.shape
    U, _, _ = np.linalg.svd(B1, full_matrices=True)
    Uperp = U[:, r:]
    blocks = []  # (lam, basis, real column indices)
    col = 0
    seen: dict = {}
    for lam in list(real) + list(upper):
        S = _subspace(A, Uperp, float(lam.real) if np.isrealobj(lam) else lam)
        k = 1 if np.isrealobj(lam) else 2
        blocks.append((lam, S, list(range(col, col + k))))
        col += k
        # a pole repeated more often than dim(S) cannot get independent eigenvectors
        key = (round(float(np.real(lam)), 12), round(float(np.imag(lam)), 12))
        seen[key] = seen.get(key, 0) + 1
        if seen[key] > S.shape[1]:
            return None
    # initial eigenvectors: random combinations inside each subspace
    Xr = np.zeros((n, n))
    for _lam, S, cols in blocks:
        c = rng.standard_normal(S.shape[1])
        if len(cols) == 2:
            c = c + 1j * rng.standard_normal(S.shape[1])
        x = S @ c
        _set_cols(Xr, cols, x / np.linalg.norm(x))

    best, best_cond = Xr.copy(), np.linalg.cond(Xr)
    stale = 0
    for _ in range(maxiter):
        for _lam, S, cols in blocks:
            # the directions orthogonal to all other eigenvectors, and the admissible vector
            # closest to them (largest projection)
            Y = _complement(Xr, cols, len(cols))
            _, s, Vh = np.linalg.svd(Y.T @ S)
            if s.size == 0 or s[0] <= 1e-14:
                continue
            x = S @ Vh[0].conj()
            _set_cols(Xr, cols, x / np.linalg.norm(x))
        c = np.linalg.cond(Xr)
        if c < best_cond * (1 - 1e-8):
            best, best_cond, stale = Xr.copy(), c, 0
        else:
            stale += 1
            if stale >= 10:
                break
    if not np.isfinite(best_cond) or best_cond > 1e12:
        return None
    Xr = best
    # closed-loop matrix X Lambda X^{-1} in the real block representation
    Lam = np.zeros((n, n))
    for lam, _S, cols in blocks:
        if len(cols) == 1:
            Lam[cols[0], cols[0]] = float(np.real(lam))
        else:
            a, w = lam.real, lam.imag
            i, j = cols
            Lam[i, i] = Lam[j, j] = a
            Lam[i, j], Lam[j, i] = w, -w
    Acl = np.linalg.solve(Xr.T, (Xr @ Lam).T).T
    return B1.T @ (A - Acl)


def _set_cols(Xr: np.ndarray, cols: list[int], x: np.ndarray) -> None:
    if len(cols) == 1:
        Xr[:, cols[0]] = np.real(x)
        return
    # rotate the phase so that Re x and Im x are orthogonal (same real 2-D span)
    theta = -0.5 * np.angle(x @ x)
    x = x * np.exp(1j * theta)
    Xr[:, cols[0]] = x.real
    Xr[:, cols[1]] = x.imag


def _place_ackermann(A, B1, poles_all, rng):
    """Ackermann on a cyclic single-input combination ``A - B1 K0``, ``b = B1 r``."""
    n, m = B1.shape
    coeffs = np.real(np.poly(poles_all))
    scale = np.linalg.norm(A, 2) + 1.0
    for attempt in range(20):
        if m == 1 and attempt == 0:
            K0, rvec = np.zeros((1, n)), np.ones(1)
        else:
            K0 = 0.0 if attempt == 0 else rng.standard_normal((m, n)) * scale * 0.1
            K0 = np.zeros((m, n)) + K0
            rvec = rng.standard_normal(m)
            rvec /= np.linalg.norm(rvec)
        A1 = A - B1 @ K0
        b = B1 @ rvec
        Wc = np.empty((n, n))
        v = b
        for i in range(n):
            Wc[:, i] = v
            v = A1 @ v
        if np.linalg.cond(Wc) > 1e12:
            continue
        pA = np.zeros((n, n))
        for c in coeffs:  # Horner: p(A1)
            pA = pA @ A1 + c * np.eye(n)
        e = np.zeros(n)
        e[-1] = 1.0
        k = np.linalg.solve(Wc.T, e) @ pA
        return K0 + np.outer(rvec, k)
    raise ValueError(
        "poles: could not place these poles (repeated poles beyond the number of outputs on an "
        "ill-conditioned system); try distinct poles"
    )


def place_poles(
    A: Float[Array, "nx nx"],
    C: Float[Array, "ny nx"],
    poles,
    *,
    rtol: float = 1e-10,
    maxiter: int = 100,
) -> np.ndarray:
    r"""Observer gain ``L (nx, ny)`` with ``eig(A - L C) = poles`` (discrete or continuous time).

    By duality, :math:`K = L^\top` places :math:`\operatorname{eig}(A^\top - C^\top K)`.  With
    :math:`C^\top = U_r \Sigma_r V_r^\top` (redundant outputs dropped), each pole
    :math:`\lambda_j` has the admissible eigenvector subspace
    :math:`\mathcal S_j = \{x : U_\perp^H (A^\top - \lambda_j I) x = 0\}`; eigenvectors
    :math:`x_j \in \mathcal S_j` are chosen by KNV method 0 sweeps (each :math:`x_j` as
    orthogonal as possible to the others), and then
    :math:`K = V_r \Sigma_r^{-1} U_r^\top (A^\top - X \Lambda X^{-1})`, with :math:`X, \Lambda` in
    real block form for complex pairs.  Poles repeated more than ``rank(C)`` times fall back to
    Ackermann's formula on a cyclic single-output combination (see the module docstring).

    Args:
        A: system matrix ``(nx, nx)`` (``F`` of a discrete model).
        C: output matrix ``(ny, nx)``.
        poles: ``(nx,)`` requested eigenvalues of ``A - L C``; real, or complex in conjugate
            pairs.
        rtol: relative tolerance of the observability test (:func:`observable_dimension`).
        maxiter: maximum number of KNV sweeps.

    Returns:
        ``L`` as a float64 NumPy array ``(nx, ny)``.

    Raises:
        ValueError: naming the argument: wrong shapes of ``A``/``C``, ``poles`` not of length
            ``nx`` or not closed under conjugation, or ``(A, C)`` not observable.
    """
    A = _concrete("A", A, 2).astype(float)
    C = _concrete("C", C, 2).astype(float)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    if C.shape[1] != n:
        raise ValueError(f"C must have shape (ny, {n}), got {C.shape}")
    real, upper = _check_poles(poles, n)
    dim = observable_dimension(A, C, rtol)
    if dim < n:
        raise ValueError(
            f"the pair (A, C) is not observable: the observability matrix has rank {dim} < "
            f"nx = {n}, so not every pole can be placed"
        )
    rng = np.random.default_rng(0)
    # dual state-feedback problem A^T - C^T K with an orthonormal input basis
    Ad = A.T
    U, s, Vh = np.linalg.svd(C.T, full_matrices=False)
    r = int(np.sum(s > max(C.shape) * np.finfo(float).eps * s[0]))
    B1 = U[:, :r]
    K1 = _place_knv(Ad, B1, real, upper, maxiter, rng)
    if K1 is None:
        poles_all = np.concatenate([real, upper, np.conj(upper)])
        K1 = _place_ackermann(Ad, B1, poles_all, rng)
    K = Vh[:r].T @ (K1 / s[:r, None])  # C^T K = U_r S_r V_r^T V_r S_r^{-1} K1 = B1 K1
    return np.ascontiguousarray(K.T)


def default_poles(
    A: Float[Array, "nx nx"],
    Ts: float | None = None,
    *,
    speed: float = 3.0,
    min_damping: float = 0.7,
    min_frequency: float | None = None,
) -> np.ndarray:
    r"""A default choice of discrete observer poles: the plant's modes, faster and damped.

    Each eigenvalue :math:`z_i` of the discrete ``A`` is mapped to the continuous-time
    :math:`s_i = \log(z_i) / T_s` (``Ts = None``: per sample, ``Ts = 1``), with natural
    frequency :math:`\omega_i = |s_i|` and damping :math:`\zeta_i = -\mathrm{Re}\, s_i / \omega_i`.
    The observer pole has

    .. math::

        \omega_i' = \min\big(\max(\text{speed}\,\omega_i,\ \omega_{min}),\
                    \max(\omega_{max}, \omega_i)\big), \qquad
        \zeta_i' = \max(\zeta_i, \text{min\_damping}) \ \ (\text{real modes: } \zeta' = 1),

    :math:`s_i' = \omega_i'(-\zeta_i' \pm j\sqrt{1 - \zeta_i'^2})` and :math:`z_i' = e^{s_i' T_s}`.
    So lightly damped resonances become well-damped modes ``speed`` times faster, unstable
    modes are mirrored, and integrators (:math:`\omega_i = 0`) move to :math:`\omega_{min}`.
    :math:`\omega_{max} = \pi / (2 T_s)` (half the Nyquist frequency) caps the speed-up.
    Poles that would coincide are spread by 10 % in frequency each, so
    :func:`place_poles` can give them independent eigenvectors.

    Args:
        A: discrete system matrix ``(nx, nx)``.
        Ts: sample time [s], or ``None`` (frequencies per sample).
        speed: frequency factor, ``> 0`` (default 3).
        min_damping: damping floor in ``[0, 1]`` (default 0.7).
        min_frequency: :math:`\omega_{min}` [rad/s]; default ``speed`` times the smallest
            nonzero :math:`\omega_i`, or ``0.05 / Ts`` when every mode is an integrator.

    Returns:
        ``(nx,)`` poles (NumPy; complex with exact conjugate pairs if any are complex).
    """
    A = _concrete("A", A, 2).astype(float)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A must be square, got shape {A.shape}")
    T = 1.0 if Ts is None else float(Ts)
    if not (T > 0 and np.isfinite(T)):
        raise ValueError(f"Ts must be None or finite and > 0, got {Ts!r}")
    if not (speed > 0 and np.isfinite(speed)):
        raise ValueError(f"speed must be finite and > 0, got {speed!r}")
    if not (0.0 <= min_damping <= 1.0):
        raise ValueError(f"min_damping must be in [0, 1], got {min_damping!r}")
    z = np.linalg.eigvals(A)
    tiny = 1e-300
    scale = max(1.0, np.abs(z).max())
    z = np.where(np.abs(z.imag) <= 1e-10 * scale, z.real + 0j, z)
    modes = [zi for zi in z if zi.imag >= 0]  # one per conjugate pair, plus the real ones
    s = [np.log(max(abs(zi), tiny)) / T if zi.imag == 0 else np.log(zi) / T for zi in modes]
    w = np.array([abs(si) for si in s])
    if min_frequency is None:
        nz = w[w > 1e-9 / T]
        w_min = speed * nz.min() if nz.size else 0.05 / T
    else:
        w_min = float(min_frequency)
        if not (w_min >= 0 and np.isfinite(w_min)):
            raise ValueError(f"min_frequency must be finite and >= 0, got {min_frequency!r}")
    w_max = np.pi / (2 * T)
    out: list[complex] = []
    for zi, si, wi in zip(modes, s, w, strict=True):
        wn = min(max(speed * wi, w_min), max(w_max, wi))
        if zi.imag == 0:
            zeta = 1.0
        else:
            zeta = min(1.0, max(-si.real / wi, min_damping))
        # spread coincident poles
        k = 0
        while True:
            wk = wn * (1.0 + 0.1 * k)
            cand = wk * (-zeta + 1j * np.sqrt(max(0.0, 1.0 - zeta**2))) if zi.imag else -wk + 0j
            zc = np.exp(cand * T)
            if all(abs(zc - o) > 1e-6 * max(1.0, abs(o)) for o in out):
                break
            k += 1
        out.append(zc)
    poles = []
    for zc, zi in zip(out, modes, strict=True):
        if zi.imag == 0:
            poles.append(complex(zc.real, 0.0))
        else:
            poles.extend([zc, np.conj(zc)])
    p = np.asarray(poles, dtype=complex)
    return p.real.copy() if np.all(p.imag == 0) else p


def design_observer(
    F: Float[Array, "nx nx"],
    B: Float[Array, "nx nu"],
    C: Float[Array, "ny nx"],
    poles=None,
    *,
    form: str = "current",
    x0: Float[Array, " nx"] | None = None,
    D: Float[Array, "ny nu"] | None = None,
    Ts: float | None = None,
) -> LinearObserver:
    """Design a :class:`LinearObserver` whose estimation error has the given poles.

    ``"current"``: ``L = place_poles(F, C F, poles)``, so ``eig(F - F L C) = poles``;
    ``"predictor"``: ``L = place_poles(F, C, poles)``, ``eig(F - L C) = poles``.

    Args:
        F, B, C: the discrete model ``(nx, nx)``, ``(nx, nu)``, ``(ny, nx)``.
        poles: ``(nx,)`` requested discrete poles; ``None`` uses :func:`default_poles`
            ``(F, Ts)``.
        form: ``"current"`` or ``"predictor"``.
        x0, D: see :class:`LinearObserver`.
        Ts: sample time, only used for the default poles.

    Raises:
        ValueError: naming the argument (see :func:`place_poles`); for ``"current"`` also when
            ``F`` is singular (then ``(F, C F)`` is not observable; use ``"predictor"``).
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    Fn = _concrete("F", F, 2).astype(float)
    Cn = _concrete("C", C, 2).astype(float)
    if poles is None:
        poles = default_poles(Fn, Ts)
    if form == "current":
        if Cn.shape[1] != Fn.shape[0]:
            raise ValueError(f"C must have shape (ny, {Fn.shape[0]}), got {Cn.shape}")
        if observable_dimension(Fn, Cn) == Fn.shape[0] and (
            np.linalg.matrix_rank(Fn) < Fn.shape[0]
        ):
            raise ValueError(
                "F must be invertible for form='current' (the pair (F, C F) is not observable); "
                "use form='predictor'"
            )
        L = place_poles(Fn, Cn @ Fn, poles)
    else:
        L = place_poles(Fn, Cn, poles)
    # Designed in float64, used in the model's working precision.
    L = jnp.asarray(L, jnp.result_type(F, B, C))
    return LinearObserver(F, B, C, L, x0=x0, D=D, form=form)


def linear_observer_from_model(
    model, nu: int, poles=None, *, form: str = "current", Ts: float | None = None
) -> LinearObserver:
    r"""Pole-placement observer for an *affine* :class:`~jaxfusion.NonlinearGaussianSSM`.

    The matrices are read off the model by autodiff at ``(m0, 0)``:
    ``F = df/dx``, ``B = df/du``, ``C = dh/dx``, ``D = dh/du``; the model must be linear in
    ``(x, u)`` (``f(0, 0) = 0``, ``h(0, 0) = 0``, constant Jacobians — checked at a second,
    random point), as estimation model 4 is.  The observer starts at ``model.m0``.

    Args:
        model: the affine model; nu: input dimension; poles, form, Ts: see
            :func:`design_observer`.

    Raises:
        ValueError: ``model`` is not affine-linear, or see :func:`design_observer`.
    """
    x0 = jnp.asarray(model.m0)
    u0 = jnp.zeros((int(nu),), dtype=x0.dtype)
    jac = lambda fn, x, u: (jax.jacfwd(fn, 0)(x, u), jax.jacfwd(fn, 1)(x, u))
    F, B = jac(model.f, x0, u0)
    C, D = jac(model.h, x0, u0)
    x1 = x0 + 0.37 * (1.0 + jnp.abs(x0))
    u1 = u0 + 0.59
    tol = max(1e-9, 1e3 * float(jnp.finfo(x0.dtype).eps))  # rounding of the working dtype
    lin = np.allclose(model.f(x1, u1), F @ x1 + B @ u1, rtol=tol, atol=tol) and np.allclose(
        model.h(x1, u1), C @ x1 + D @ u1, rtol=tol, atol=tol
    )
    if not lin:
        raise ValueError("model must be linear in (x, u) for a linear observer (as model 4 is)")
    return design_observer(F, B, C, poles, form=form, x0=x0, D=D, Ts=Ts)
