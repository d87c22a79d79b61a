r"""Maximum-likelihood / MAP identification of model parameters through the EKF.

:func:`fit` minimises the negative log-posterior of named parameters ``x`` (a dict of arrays
that ``build(x)`` turns into a :class:`~jaxfusion.NonlinearGaussianSSM`),

.. math::

    L(x) = -\log p(y_{0:N-1} \mid x) + \tfrac12 \sum_i \big((x_i - \mu_i) / \sigma_i\big)^2,

the first term from the EKF's prediction-error decomposition (no ground truth needed), the
second an optional Gaussian prior ``N(mu_i, sigma_i^2)`` per entry in the parameters' own units.
With ``objective="output"`` the first term is the concentrated Gaussian likelihood of an output
error (e.g. the TCP against a laser tracker), ``(M d / 2) log(mse)`` over the ``M`` masked
samples of a ``d``-dimensional output, which assumes white residuals.

The optimiser works in unconstrained coordinates ``z``: ``z = log x`` for the entries named in
``positive`` (so every step keeps them positive), ``z = x`` for the others, and sees
``theta = (z - z0) / s`` with ``s = 1`` for log entries and a scale ``s`` (given, else
``|x0|``, else 1) for the others, so that one step size suits parameters of any unit.  Adam (any
optax transformation) runs in :func:`~jaxfusion.tuning.run_optimiser`'s compiled loop with early
stopping; a damped Newton (Levenberg–Marquardt) finish on the observed information follows.

Standard errors come from the observed information, the Hessian ``H_z`` of ``L`` at the
optimum: ``Cov(z) = H_z^{-1}``, and by the delta method ``std(x_i) = x_i std(z_i)`` for log
entries (``std(z_i)`` for the others); the correlation is the same in both coordinates.  The
Hessian is by default central differences of the exact reverse-mode gradient (``2n`` gradient
calls that reuse one compiled program, accurate to about ``fd_step^2`` relative in float64);
``exact_hessian=True`` uses ``jax.hessian`` (forward over reverse), whose compiled program
through a robot model is many times larger.

Identifiability is judged on the data's information alone (the prior's Hessian subtracted),
scaled to the optimiser's coordinates ``theta`` (relative change for log entries): its
eigenvalues ``lambda_i`` and eigenvectors ``v_i`` say that the combination ``v_i^T theta`` is
known to a standard error ``1 / sqrt(lambda_i)``; combinations with a standard error above one
(relative, or one scale unit) or an eigenvalue below ``rcond`` times the largest are reported
as unresolved, with a warning.  A parameter whose information is nil (it does not enter the
measurements) is named in ``not_identifiable``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._checks import as_array, check_positive
from .._types import Array, Float
from ..ssm import NonlinearGaussianSSM
from .likelihood import check_target, negative_log_likelihood, output_error
from .optimise import _default_optimizer, _run_optimiser_jit

__all__ = ["FitResult", "Identifiability", "fit", "identifiability", "labels_of"]


class Identifiability(NamedTuple):
    """What the data can resolve (:func:`fit`'s ``identifiability``).

    Attributes:
        labels: one name per scalar parameter, ``"k[0]"`` for entry 0 of ``k``, ``"log k[0]"``
            when it is fitted in log space.
        information: the data's information matrix ``(n, n)`` in the scaled coordinates.
        eigenvalues: its eigenvalues ``(n,)``, ascending.
        eigenvectors: the matching unit eigenvectors as columns ``(n, n)``.
        condition: ``lambda_max / lambda_min`` (``inf`` when singular).
        unresolved: the combinations the data cannot resolve, as text
            (``"0.71 log k[0] - 0.70 log d[0] (std 3.2)"``), least resolved first.
        not_identifiable: labels of the parameters that do not enter the measurements.
        near_singular: whether anything is unresolved.
    """

    labels: tuple[str, ...]
    information: Float[Array, "n n"]
    eigenvalues: Float[Array, " n"]
    eigenvectors: Float[Array, "n n"]
    condition: float
    unresolved: tuple[str, ...]
    not_identifiable: tuple[str, ...]
    near_singular: bool


class FitResult(NamedTuple):
    """Result of :func:`fit`.

    Attributes:
        params: the estimate, a dict like ``params0``.
        std: standard errors, a dict like ``params0``, in the parameters' own units.
        correlation: correlation matrix of the estimates ``(n, n)``, ordered as ``labels``.
        covariance: covariance of the unconstrained coordinates ``z`` ``(n, n)`` (``log x``
            for the ``positive`` entries).
        labels: one name per scalar parameter (see :class:`Identifiability`).
        loss: the negative log-posterior at the estimate (scalar).
        history: the loss before each Adam step, then after each accepted Newton step.
        best_step: the Adam step of the best iterate.
        stopped_at: the Adam step at which early stopping froze the parameters.
        newton_steps: accepted Newton steps.
        identifiability: :class:`Identifiability`.
    """

    params: dict
    std: dict
    correlation: Float[Array, "n n"]
    covariance: Float[Array, "n n"]
    labels: tuple[str, ...]
    loss: float
    history: Float[Array, " steps"]
    best_step: int
    stopped_at: int
    newton_steps: int
    identifiability: Identifiability


class _Theta(eqx.Module):
    """The optimiser's vector (``run_optimiser`` reads ``.theta``)."""

    theta: Array


class _Spec(eqx.Module):
    """How the flat vector ``theta`` maps to the named parameters (all static but arrays)."""

    names: tuple[str, ...] = eqx.field(static=True)
    shapes: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    log: tuple[bool, ...] = eqx.field(static=True)
    z0: Array
    s: Array

    def z(self, theta):
        return self.z0 + self.s * theta

    def split(self, flat) -> dict:
        """A flat vector ``(n,)`` as a dict of the parameters' shapes."""
        out, i = {}, 0
        for name, shape in zip(self.names, self.shapes, strict=True):
            n = int(np.prod(shape, dtype=int))
            out[name] = flat[i : i + n].reshape(shape)
            i += n
        return out

    def log_mask(self) -> np.ndarray:
        """``(n,)`` bool: which scalars are fitted in log space."""
        sizes = [int(np.prod(sh, dtype=int)) for sh in self.shapes]
        return np.concatenate([np.full(k, lg) for k, lg in zip(sizes, self.log, strict=True)])

    def params(self, theta) -> dict:
        z = self.split(self.z(theta))
        pairs = zip(self.names, self.log, strict=True)
        return {n: jnp.exp(z[n]) if lg else z[n] for n, lg in pairs}


class _FitLoss(eqx.Module):
    """``theta -> L``: the objective of ``build(params(theta))`` plus the prior penalty;
    arrays (record, prior, the build's own) are leaves, so refits reuse the compiled loop."""

    build: Callable
    spec: _Spec
    ys: Array
    us: Array | None
    target: Array | None
    mask: Array | None
    output: Callable | None
    prior_mean: Array
    prior_prec: Array  # 1/sigma^2 per scalar, 0 where no prior
    objective: str = eqx.field(static=True)
    with_data: bool = eqx.field(static=True, default=True)

    def penalty(self, theta):
        x = _flat(self.spec.params(theta), self.spec.names)
        return 0.5 * jnp.sum(self.prior_prec * (x - self.prior_mean) ** 2)

    def __call__(self, p: _Theta) -> Array:
        theta = p.theta
        pen = self.penalty(theta)
        if not self.with_data:
            return pen
        model = self.build(self.spec.params(theta))
        if self.objective == "nll":
            return negative_log_likelihood(model, self.ys, self.us) + pen
        mse = output_error(model, self.ys, self.us, self.output, self.target, self.mask)
        count = jnp.sum(self.mask.astype(mse.dtype)) * self.target.shape[1]
        return 0.5 * count * jnp.log(mse) + pen


def _flat(params: dict, names) -> Array:
    return jnp.concatenate([jnp.ravel(params[n]) for n in names])


def labels_of(params0: dict, positive=()) -> tuple[str, ...]:
    """One label per scalar entry of ``params0`` in :func:`fit`'s order: ``"k[0]"``,
    ``"acc_angle"``; prefixed ``"log "`` for the ``positive`` entries."""
    out = []
    for name, v in params0.items():
        shape = np.shape(v)
        pre = "log " if name in positive else ""
        if shape == ():
            out.append(pre + name)
        else:
            out += [pre + name + str(list(i)).replace(" ", "") for i in np.ndindex(*shape)]
    return tuple(out)


@eqx.filter_jit
def _value_and_grad(loss, theta):
    return jax.value_and_grad(lambda t: loss(_Theta(t)))(theta)


@eqx.filter_jit
def _exact_hessian(loss, theta):
    return jax.hessian(lambda t: loss(_Theta(t)))(theta)


def _hessian(loss, theta, exact: bool, h: float):
    """Hessian of ``loss`` at ``theta``: ``jax.hessian``, or central differences of the exact
    gradient (symmetrised)."""
    if exact:
        return np.asarray(_exact_hessian(loss, theta))
    n = theta.shape[0]
    rows = []
    for i in range(n):
        e = jnp.zeros(n, theta.dtype).at[i].set(h)
        gp = _value_and_grad(loss, theta + e)[1]
        gm = _value_and_grad(loss, theta - e)[1]
        rows.append(np.asarray(gp - gm) / (2 * h))
    H = np.stack(rows)
    return 0.5 * (H + H.T)


def _newton(loss, theta, steps: int, exact: bool, h: float):
    """Levenberg–Marquardt on the observed information: ``(H + lam D) d = -g`` with ``D`` the
    diagonal of ``H`` (floored), a step kept only when it lowers the loss; ``lam`` shrinks after
    a success and grows after a failure.  Returns ``(theta, loss, accepted losses, H)`` with
    ``H`` the Hessian at ``theta`` when it is already known (else ``None``)."""
    l, g = _value_and_grad(loss, theta)
    l, g = float(l), np.asarray(g)
    lam, losses = 1e-3, []
    H = None
    tries = 0
    while len(losses) < steps and tries < 4 * steps and np.all(np.isfinite(g)):
        tries += 1
        if H is None:
            H = _hessian(loss, theta, exact, h)
        D = np.maximum(np.abs(np.diag(H)), 1e-12 * max(np.abs(np.diag(H)).max(), 1e-300))
        try:
            d = -np.linalg.solve(H + lam * np.diag(D), g)
        except np.linalg.LinAlgError:
            lam *= 10
            continue
        cand = theta + jnp.asarray(d, theta.dtype)
        lc, gc = _value_and_grad(loss, cand)
        lc = float(lc)
        if np.isfinite(lc) and lc < l:
            small = l - lc <= 1e-10 * max(abs(l), 1.0)
            theta, l, g, H = cand, lc, np.asarray(gc), None
            losses.append(lc)
            lam = max(lam / 3, 1e-9)
            if small:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    return theta, l, losses, H


def _combination(v, labels, cut: float = 0.1) -> str:
    idx = np.argsort(-np.abs(v))
    idx = [i for i in idx if abs(v[i]) >= cut] or [int(idx[0])]
    sign = 1.0 if v[idx[0]] >= 0 else -1.0
    parts = []
    for j, i in enumerate(idx):
        c = sign * v[i]
        op = ("- " if c < 0 else "") if j == 0 else ("- " if c < 0 else "+ ")
        parts.append(f"{op}{abs(c):.2f} {labels[i]}")
    return " ".join(parts)


def identifiability(
    information, labels, *, rcond: float = 1e-10, resolution: float = 1.0
) -> Identifiability:
    """Identifiability report of a (scaled) information matrix ``(n, n)``.

    Args:
        information: the data's information in scaled coordinates (Hessian of the negative
            log-likelihood).
        labels: ``n`` names.
        rcond: eigenvalues below ``rcond * lambda_max`` count as zero; a parameter whose
            diagonal entry is below ``rcond`` times the largest does not enter the data.
        resolution: a combination whose standard error ``1 / sqrt(lambda)`` exceeds this is
            unresolved.
    """
    F = np.asarray(information, dtype=float)
    F = 0.5 * (F + F.T)
    w, V = np.linalg.eigh(F)
    top = max(float(w[-1]), 0.0)
    cond = float(top / w[0]) if w[0] > 0 else float("inf")
    diag = np.diag(F)
    dead = tuple(labels[i] for i in range(len(labels)) if diag[i] <= rcond * max(diag.max(), 0))
    unresolved = []
    for i in range(len(w)):
        weak = w[i] <= rcond * top or w[i] < 1.0 / resolution**2
        if weak:
            se = 1.0 / np.sqrt(w[i]) if w[i] > 0 else float("inf")
            unresolved.append(f"{_combination(V[:, i], labels)} (std {se:.3g})")
    return Identifiability(tuple(labels), F, w, V, cond, tuple(unresolved), dead,
                           bool(unresolved))  # fmt: skip


def _check_params0(params0) -> dict:
    if not isinstance(params0, dict) or not params0:
        raise ValueError("params0 must be a non-empty dict of arrays")
    out = {}
    for name, v in params0.items():
        a = jnp.asarray(v)
        if not jnp.issubdtype(a.dtype, jnp.floating):
            a = a.astype(float)
        if not bool(jnp.all(jnp.isfinite(a))):
            raise ValueError(f"params0[{name!r}] must be finite")
        out[name] = a
    return out


def _check_prior(prior, params0: dict):
    """``(mean, precision)`` flat arrays from ``{name: (mean, std)}``."""
    names = list(params0)
    mean = [jnp.ravel(params0[n]) for n in names]
    prec = [jnp.zeros(params0[n].size, params0[n].dtype) for n in names]
    for name, value in (prior or {}).items():
        if name not in params0:
            raise ValueError(f"prior: unknown parameter {name!r} (params0 has {names})")
        try:
            mu, sd = value
        except (TypeError, ValueError):
            raise ValueError(f"prior[{name!r}] must be a pair (mean, std)") from None
        shape = params0[name].shape
        i = names.index(name)
        arrs = []
        for what, a in (("mean", mu), ("std", sd)):
            a = jnp.asarray(a, params0[name].dtype)
            if a.shape not in ((), shape):
                raise ValueError(
                    f"prior[{name!r}] {what} must have shape () or {shape}, got {a.shape}"
                )
            arrs.append(jnp.broadcast_to(a, shape))
        mu, sd = arrs
        if not bool(jnp.all(jnp.isfinite(mu))):
            raise ValueError(f"prior[{name!r}] mean must be finite")
        if not bool(jnp.all((sd > 0) & jnp.isfinite(sd))):
            raise ValueError(f"prior[{name!r}] std must be positive and finite")
        mean[i], prec[i] = jnp.ravel(mu), jnp.ravel(1.0 / sd**2)
    return jnp.concatenate(mean), jnp.concatenate(prec)


def _make_spec(params0, positive, scale) -> _Spec:
    names = tuple(params0)
    for name in positive:
        if name not in params0:
            raise ValueError(f"positive: unknown parameter {name!r} (params0 has {list(names)})")
        if not bool(jnp.all(params0[name] > 0)):
            raise ValueError(
                f"params0[{name!r}] must be positive to be fitted in log space (positive=)"
            )
    for name in scale or {}:
        if name not in params0:
            raise ValueError(f"scale: unknown parameter {name!r} (params0 has {list(names)})")
    z0, s = [], []
    for name in names:
        x0 = params0[name]
        lg = name in positive
        z0.append(jnp.ravel(jnp.log(x0) if lg else x0))
        if lg:
            si = jnp.ones(x0.shape, x0.dtype)
        elif scale and name in scale:
            si = jnp.broadcast_to(jnp.asarray(scale[name], x0.dtype), x0.shape)
            if not bool(jnp.all(si > 0)):
                raise ValueError(f"scale[{name!r}] must be positive")
        else:
            si = jnp.where(jnp.abs(x0) > 0, jnp.abs(x0), 1.0)
        s.append(jnp.ravel(si))
    shapes = tuple(tuple(params0[n].shape) for n in names)
    log = tuple(n in positive for n in names)
    return _Spec(names, shapes, log, jnp.concatenate(z0), jnp.concatenate(s))


def fit(
    build: Callable[[dict], NonlinearGaussianSSM],
    params0: dict,
    ys,
    us=None,
    *,
    positive=(),
    prior: dict | None = None,
    objective: str = "nll",
    output: Callable | None = None,
    target=None,
    mask=None,
    steps: int = 200,
    learning_rate: float = 0.05,
    optimizer: optax.GradientTransformation | None = None,
    patience: int = 30,
    min_delta: float = 1e-7,
    newton_steps: int = 10,
    scale: dict | None = None,
    exact_hessian: bool = False,
    fd_step: float = 1e-4,
    rcond: float = 1e-10,
    warn: bool = True,
) -> FitResult:
    r"""Fit the parameters ``params0`` of ``build(params)`` to a record by maximum likelihood
    (MAP with ``prior``) through the EKF, with standard errors and an identifiability report.

    Args:
        build: ``params (dict of arrays) -> NonlinearGaussianSSM``.  Its callables should be
            ``eqx.Module``\ s holding the parameters as leaves (as
            :func:`jaxfusion.models.robot_params`'s build does), not closures over them; an
            ``eqx.Module`` build (or a module-level function) also lets a refit reuse the
            compiled loop.
        params0: starting values ``{name: array}``; any subset of a model's parameters.
        ys, us: the record ``(N, ny)``, ``(N, nu)`` (as for :func:`jaxfusion.filters.ekf`).
        positive: names fitted in log space (their start must be positive).
        prior: optional ``{name: (mean, std)}``, a Gaussian prior per entry in the
            parameter's own units (shape ``()`` or the parameter's), for MAP estimation.
        objective: ``"nll"`` (EKF negative log-likelihood) or ``"output"`` (concentrated
            likelihood of ``output(filtered states)`` against ``target`` on ``mask``).
        output, target, mask: for ``objective="output"`` (see
            :func:`~jaxfusion.tuning.output_error`).
        steps, learning_rate, optimizer, patience, min_delta: the first-order stage (Adam at
            ``learning_rate`` in the scaled coordinates unless ``optimizer`` is given; early
            stopping as in :func:`~jaxfusion.tuning.optimise_Q`); ``steps=0`` skips it.
        newton_steps: accepted Levenberg–Marquardt steps at most (0: none).
        scale: optional ``{name: scale}`` for entries not in ``positive`` (default ``|x0|``,
            else 1): the unit of the optimiser's coordinates and of the identifiability
            report.
        exact_hessian: ``jax.hessian`` instead of central differences of the gradient.
        fd_step: the central-difference step in the scaled coordinates.
        rcond: see :func:`identifiability`.
        warn: ``warnings.warn`` when the information matrix is near-singular.

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: an empty or non-finite ``params0``; an unknown name in ``positive``,
            ``prior`` or ``scale``; a non-positive start of a ``positive`` entry; a prior of
            the wrong shape or a non-positive prior std; a record with no more samples than
            scalar parameters; bad ``objective``, ``steps`` or ``newton_steps``.
    """
    params0 = _check_params0(params0)
    positive = tuple(positive)
    mean, prec = _check_prior(prior, params0)
    spec = _make_spec(params0, positive, scale)
    n = int(spec.z0.shape[0])
    ys = as_array("ys", ys, ndim=2)
    if ys.shape[0] <= n:
        raise ValueError(
            f"ys: a record of {ys.shape[0]} samples is too short to identify {n} parameters"
        )
    us = None if us is None else jnp.asarray(us)
    if int(steps) < 0 or int(newton_steps) < 0:
        raise ValueError(f"steps and newton_steps must be >= 0, got {steps}, {newton_steps}")
    check_positive("learning_rate", learning_rate)
    check_positive("fd_step", fd_step)
    if objective == "nll":
        target = mask = output = None
    elif objective == "output":
        if output is None or target is None:
            raise ValueError("objective='output' needs output= and target=")
        target, mask = check_target(target, ys.shape[0], mask)
    else:
        raise ValueError(f"objective must be 'nll' or 'output', got {objective!r}")
    model0 = build(spec.params(jnp.zeros(n, spec.z0.dtype)))
    if not isinstance(model0, NonlinearGaussianSSM):
        raise ValueError(f"build must return a NonlinearGaussianSSM, got {type(model0).__name__}")
    loss = _FitLoss(build, spec, ys, us, target, mask, output, mean, prec, objective)

    theta = jnp.zeros(n, spec.z0.dtype)
    history = np.zeros(0)
    best_k = stopped = 0
    if int(steps) > 0:
        opt = _default_optimizer(float(learning_rate)) if optimizer is None else optimizer
        best, _, hist, best_k, stopped = _run_optimiser_jit(
            loss, _Theta(theta), opt, int(steps),
            jnp.asarray(int(patience), jnp.int32), jnp.asarray(float(min_delta), theta.dtype),
        )  # fmt: skip
        theta, history = best.theta, np.asarray(hist)
        best_k, stopped = int(best_k), int(stopped)
    theta, final, newton, H = _newton(loss, theta, int(newton_steps), exact_hessian, fd_step)
    history = np.concatenate([history, np.asarray(newton, dtype=float)])

    if H is None:
        H = _hessian(loss, theta, exact_hessian, fd_step)
    prior_loss = _FitLoss(build, spec, ys, us, target, mask, output, mean, prec, objective, False)
    Hp = np.asarray(_exact_hessian(prior_loss, theta)) if float(jnp.sum(prec)) > 0 else 0.0
    s = np.asarray(spec.s)
    Hz = H / np.outer(s, s)
    cov = _inverse(Hz, rcond)
    var = np.diag(cov)
    sd_z = np.sqrt(np.where(np.isfinite(var) & (var > 0), var, np.inf))
    with np.errstate(invalid="ignore"):
        corr = cov / np.outer(sd_z, sd_z)
    x_flat = np.asarray(_flat(spec.params(theta), spec.names))
    log_flat = spec.log_mask()
    sd_x = np.where(log_flat, np.abs(x_flat) * sd_z, sd_z)
    labels = labels_of(params0, positive)
    report = identifiability(H - Hp, labels, rcond=rcond)
    if warn and (report.near_singular or report.not_identifiable):
        msg = "fit: the information matrix is near-singular"
        if report.not_identifiable:
            msg += f"; not identifiable: {', '.join(report.not_identifiable)}"
        if report.unresolved:
            msg += f"; unresolved: {'; '.join(report.unresolved)}"
        warnings.warn(msg, stacklevel=2)
    params = spec.params(theta)
    std = spec.split(jnp.asarray(sd_x))
    return FitResult(params, std, jnp.asarray(corr), jnp.asarray(cov), labels, float(final),
                     jnp.asarray(history), best_k, stopped, len(newton), report)  # fmt: skip


def _inverse(H, rcond: float) -> np.ndarray:
    """``H^{-1}`` through the eigen-decomposition, for the directions whose eigenvalue exceeds
    ``rcond`` times the largest; a parameter with a component along any other direction gets
    an infinite variance (and NaN covariances)."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    good = w > rcond * max(float(w[-1]), 0.0)
    C = (V[:, good] / w[good]) @ V[:, good].T
    touched = np.any(np.abs(V[:, ~good]) > 1e-8, axis=1)
    C[touched, :] = np.nan
    C[:, touched] = np.nan
    C[touched, touched] = np.inf
    return C
