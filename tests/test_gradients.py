"""Derivatives through the filters: gradients, JVPs and Hessians of the EKF/EKS outputs and of
the tuning losses, with respect to every kind of array leaf of a model.

Each is checked two independent ways, in float64:

* against central finite differences of the forward filter (directional derivatives along a
  random direction per leaf, step ``1e-6`` relative to the leaf; tolerance ``1e-5`` relative,
  the differencing error at that step on these records);
* against ordinary autodiff of the filter with the fast path off (``JAXFUSION_ONE_KERNEL=0``:
  the derivative programs are XLA's ordinary ones, not the tagged kernels), to ``1e-10``
  relative -- the two differ by rounding only.

Both a structured model (model 1 of the default robot, analytic Jacobians, the robot's
stiffness ``k`` as a parameter) and a plain user model (``f``, ``h`` written with ``jnp``,
Jacobians by autodiff, a parameter inside ``f``) are covered; the records have missing
measurements (a NaN component and a NaN row).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import _xla

N = 60  # samples per record: enough for every branch of the step, cheap to difference
FD_REL = 1e-5
AD_REL = 1e-10
# Model 1 is stiff (the 2e-6 rad encoder noise against a prior of ~0.1 rad makes the first
# updates ill-conditioned): the two compiled forms' rounding differs by ~1e-11 in the filter's
# values and by up to ~2e-10 in the gradient with respect to P0, which those updates amplify.
AD_REL_STIFF = 5e-10


# ---------------------------------------------------------------------------------------
# Problems: build(params) -> NonlinearGaussianSSM, params, ys, us
# ---------------------------------------------------------------------------------------
class Pendulum(eqx.Module):
    """A damped pendulum with torque input, written as a user would (plain ``jnp``)."""

    g: jax.Array  # gravity over length
    c: jax.Array  # damping
    dt: float = eqx.field(static=True, default=0.05)

    def f(self, x, u):
        return jnp.stack(
            [
                x[0] + self.dt * x[1],
                x[1] + self.dt * (-self.g * jnp.sin(x[0]) - self.c * x[1] + u[0]),
            ]
        )

    def h(self, x, u):
        return jnp.stack([jnp.sin(x[0]), x[1]])


def _noisy_record(f, h, x0, us, R, seed):
    rng = np.random.default_rng(seed)
    x, ys = np.asarray(x0), []
    for u in us:
        ys.append(np.asarray(h(x, u)) + rng.multivariate_normal(np.zeros(R.shape[0]), R))
        x = np.asarray(f(x, u)) + 1e-3 * rng.normal(size=x.shape) * np.abs(x).max()
    ys = np.array(ys)
    ys[7, 0] = np.nan  # one missing component
    ys[20] = np.nan  # one missing row
    return jnp.asarray(ys)


def pendulum_problem():
    us = jnp.asarray(0.5 * np.sin(0.3 * np.arange(N))[:, None])
    params = {
        "Q": jnp.diag(jnp.array([1e-4, 4e-3])),
        "R": jnp.array([[0.01, 0.002], [0.002, 0.04]]),
        "m0": jnp.array([0.8, 0.0]),
        "P0": jnp.diag(jnp.array([0.05, 0.1])),
        "g_c": jnp.array([9.81, 0.3]),
    }

    def build(p):
        pend = Pendulum(p["g_c"][0], p["g_c"][1])
        return jf.NonlinearGaussianSSM(pend.f, pend.h, p["Q"], p["R"], p["m0"], p["P0"])

    m = build(params)
    ys = _noisy_record(m.f, m.h, np.array([0.9, 0.1]), us, np.asarray(params["R"]), seed=3)
    return build, params, ys, us, "g_c", AD_REL


def model1_problem():
    robot = jf.robot.TwoLinkFlexible()
    Ts = 5e-4
    base = jf.models.nonlinear(robot, Ts)
    us = jnp.asarray(np.stack([20 * np.sin(0.2 * np.arange(N)), 5 * np.cos(0.1 * np.arange(N))], 1))
    params = {"Q": base.Q, "R": base.R, "m0": base.m0, "P0": base.P0, "k": robot.k}

    def build(p):
        rb = eqx.tree_at(lambda r: r.k, robot, p["k"])
        m = jf.models.nonlinear(rb, Ts)
        return eqx.tree_at(lambda m: (m.Q, m.R, m.m0, m.P0), m, (p["Q"], p["R"], p["m0"], p["P0"]))

    m = build(params)
    ys = _noisy_record(m.f, m.h, np.asarray(m.m0), us, np.asarray(m.R), seed=4)
    return build, params, ys, us, "k", AD_REL_STIFF


PROBLEMS = {"model 1": model1_problem, "plain pendulum": pendulum_problem}


@pytest.fixture(scope="module", params=list(PROBLEMS))
def problem(request):
    return PROBLEMS[request.param]()


def _loglik(build, ys, us):
    return lambda p: jf.ekf(build(p), ys, us).log_likelihood


def _directions(params, seed=0):
    """A random direction per leaf, scaled to the leaf: entrywise for vectors (the mean by the
    prior's standard deviations), by ``sqrt(S_ii S_jj)`` for covariances (symmetric, so a small
    step keeps them positive definite)."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, v in params.items():
        v = np.asarray(v)
        d = rng.normal(size=v.shape)
        if v.ndim == 2:
            s = np.sqrt(np.diag(v))
            d = (d + d.T) * np.outer(s, s)
        elif name == "m0":
            d = d * np.sqrt(np.diag(np.asarray(params["P0"])))
        else:
            d = d * np.abs(v)
        out[name] = jnp.asarray(d)
    return out


def _central_difference(fn, params, direction, rel=1e-6):
    plus = {k: v + rel * direction[k] for k, v in params.items()}
    minus = {k: v - rel * direction[k] for k, v in params.items()}
    return (fn(plus) - fn(minus)) / (2 * rel)


def _only(direction, name):
    return {k: (v if k == name else jnp.zeros_like(v)) for k, v in direction.items()}


def _rel(a, b):
    """Norm-wise relative difference ``|a - b| / |b|`` (Frobenius)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))


@pytest.fixture
def fast_path_off(monkeypatch):
    """Within the test, newly compiled programs use the ordinary (untagged) form."""
    if not _xla.fast_path_enabled():
        pytest.skip("the fast path is already off")

    def off():
        monkeypatch.setenv(_xla.ENV_VAR, "0")
        jax.clear_caches()

    yield off
    monkeypatch.undo()
    jax.clear_caches()


# ---------------------------------------------------------------------------------------
# EKF log-likelihood: grad, JVP, Hessian
# ---------------------------------------------------------------------------------------
def test_gradient_equals_finite_differences_and_plain_autodiff(problem, fast_path_off):
    build, params, ys, us, _, tol = problem
    ll = jax.jit(_loglik(build, ys, us))
    grad = jax.jit(jax.grad(_loglik(build, ys, us)))(params)
    direction = _directions(params)
    for name in params:  # every kind of leaf: Q, R, m0, P0 and a parameter inside f
        d = _only(direction, name)
        fd = float(_central_difference(ll, params, d))
        ad = sum(float(jnp.vdot(grad[k], d[k])) for k in params)
        assert abs(ad - fd) <= FD_REL * max(abs(fd), 1e-8), (name, ad, fd)
    fast_path_off()
    plain = jax.jit(jax.grad(_loglik(build, ys, us)))(params)
    for name in params:
        assert _rel(grad[name], plain[name]) <= tol, name


def test_jvp_equals_finite_differences_and_plain_autodiff(problem, fast_path_off):
    build, params, ys, us, _, tol = problem
    fn = _loglik(build, ys, us)
    direction = _directions(params, seed=1)
    value, tangent = jax.jit(lambda p, d: jax.jvp(fn, (p,), (d,)))(params, direction)
    fd = _central_difference(jax.jit(fn), params, direction)
    assert abs(float(tangent - fd)) <= FD_REL * abs(float(fd))
    # The filtered means' JVP too (a whole trajectory, not one scalar).
    means = lambda p: jf.ekf(build(p), ys, us).filtered_means  # noqa: E731
    _, dm = jax.jit(lambda p, d: jax.jvp(means, (p,), (d,)))(params, direction)
    fd_m = _central_difference(jax.jit(means), params, direction)
    assert _rel(dm, fd_m) <= 1e-4
    fast_path_off()
    value_off, tangent_off = jax.jit(lambda p, d: jax.jvp(fn, (p,), (d,)))(params, direction)
    assert _rel(value, value_off) <= tol and _rel(tangent, tangent_off) <= tol
    _, dm_off = jax.jit(lambda p, d: jax.jvp(means, (p,), (d,)))(params, direction)
    assert _rel(dm, dm_off) <= tol


def test_hessian_of_two_parameters_equals_differenced_gradients(problem, fast_path_off):
    build, params, ys, us, name, tol = problem  # name: the 2-vector parameter (k, or g and c)
    fn = lambda theta: _loglik(build, ys, us)({**params, name: theta})  # noqa: E731
    theta = params[name]
    H = jax.jit(jax.hessian(fn))(theta)
    grad = jax.jit(jax.grad(fn))
    for i in range(2):
        e = jnp.zeros(2).at[i].set(1e-6 * abs(float(theta[i])))
        fd = (grad(theta + e) - grad(theta - e)) / (2 * e[i])
        np.testing.assert_allclose(H[:, i], fd, rtol=1e-5, atol=1e-5 * float(jnp.abs(H).max()))
    np.testing.assert_allclose(H, H.T, rtol=1e-8)
    if tol == AD_REL_STIFF:
        # Model 1's ordinary forward-over-reverse program takes ~40 s to compile; its gradient
        # (above) and the plain model's Hessian are compared with the fast path off.
        return
    fast_path_off()
    assert _rel(H, jax.jit(jax.hessian(fn))(theta)) <= tol


# ---------------------------------------------------------------------------------------
# The smoother and the tuning losses
# ---------------------------------------------------------------------------------------
def test_smoother_and_loss_gradients_equal_finite_differences(fast_path_off):
    # The plain model only: model 1 runs the same kernels (its EKF gradient is checked above).
    build, params, ys, us, _, tol = pendulum_problem()

    def smoothed(p):  # a scalar of the whole smoothed trajectory and its covariances
        sr = jf.eks(build(p), ys, us)
        trace = jnp.sum(jnp.diagonal(sr.smoothed_covs, 0, 1, 2))
        return jnp.sum(sr.smoothed_means[:, 0] ** 2) + trace

    def output_error(p):  # the output-error loss of the tuning, against the filtered truth
        m = build(p)
        return jf.tuning.output_error(m, ys, us, lambda xs: xs[:, :2], target)

    target = jf.ekf(build(params), ys, us).filtered_means[:, :2] + 0.01
    nll = lambda p: jf.tuning.negative_log_likelihood(build(p), ys, us)  # noqa: E731
    direction = _directions(params, seed=2)
    results = {}
    for label, fn in [("eks", smoothed), ("output_error", output_error), ("nll", nll)]:
        g = jax.jit(jax.grad(fn))(params)
        ad = sum(float(jnp.vdot(g[k], direction[k])) for k in params)
        fd = float(_central_difference(jax.jit(fn), params, direction))
        assert abs(ad - fd) <= 1e-4 * max(abs(fd), 1e-10), (label, ad, fd)
        results[label] = g
    fast_path_off()
    for label, fn in [("eks", smoothed), ("output_error", output_error), ("nll", nll)]:
        g = jax.jit(jax.grad(fn))(params)
        for k in params:
            assert _rel(results[label][k], g[k]) <= tol, (label, k)


# ---------------------------------------------------------------------------------------
# vmap, float32
# ---------------------------------------------------------------------------------------
def test_gradient_under_vmap_equals_a_loop():
    build, params, ys, us, *_ = pendulum_problem()
    fn = _loglik(build, ys, us)
    Qs = jnp.stack([params["Q"] * s for s in (0.5, 1.0, 3.0)])
    batched = jax.jit(jax.vmap(jax.grad(lambda Q: fn({**params, "Q": Q}))))(Qs)
    single = jax.jit(jax.grad(lambda Q: fn({**params, "Q": Q})))
    for i in range(3):
        np.testing.assert_allclose(batched[i], single(Qs[i]), rtol=1e-9)


def test_float32_gradient_is_finite_and_close_to_float64():
    # Model 1: the stiff one, where float32 is hardest.
    build, params, ys, us, name, _ = model1_problem()
    fn = _loglik(build, ys, us)
    g64 = jax.jit(jax.grad(fn))(params)
    p32 = {k: v.astype(jnp.float32) for k, v in params.items()}
    g32 = jax.jit(jax.grad(fn))(p32)
    for k in params:
        assert g32[k].dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g32[k]))), k
    # The robot's noise ratios span ~1e10, so float32 keeps ~1e-2 of the largest entries.
    for k in ("Q", name):
        scale = float(jnp.abs(g64[k]).max())
        np.testing.assert_allclose(g32[k], g64[k], atol=5e-2 * scale)


_EAGER = """
import jax, jax.numpy as jnp, equinox as eqx
jax.config.update("jax_enable_x64", True)
import jaxfusion as jf
F = jnp.array([[1.0, 0.1], [0.0, 1.0]])
m = jf.NonlinearGaussianSSM(lambda x, u: F @ x, lambda x, u: x[:1], 0.01 * jnp.eye(2),
                            0.1 * jnp.eye(1), jnp.zeros(2), jnp.eye(2))
ys = jnp.ones((20, 1))
loss = lambda R: jnp.sum(jf.eks(eqx.tree_at(lambda a: a.R, m, R), ys).smoothed_means)
eager, traced = jax.grad(loss)(m.R), jax.jit(jax.grad(loss))(m.R)
assert jnp.allclose(eager, traced, rtol=1e-9, atol=0), (eager, traced)
print("ok")
"""


def test_eager_smoother_gradient_compiles_and_equals_the_jitted_one():
    # Outside jit, JAX compiles the gradient's halves as programs of their own, whose calls
    # receive integer residuals; tagging those made XLA abort the process (hence a subprocess).
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", _EAGER], capture_output=True, text=True)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]
