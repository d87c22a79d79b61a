"""The ahead-of-time compiled online EKF (``ekf_online``) and the structure-aware Jacobians of
model 1, each checked against something independent: the scan of :func:`ekf`, ``jax.jacfwd``
of the plain functions, and a plain matrix product under ``vmap``."""

from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
import jaxfusion.models as M
import jaxfusion.robot as R
from jaxfusion import _xla as jf_xla
from jaxfusion.filters import OnlineEKF, ekf, ekf_online
from jaxfusion.filters._core import _mm
from jaxfusion.robot._accelerometer import accelerometer_and_jacobians
from jaxfusion.robot.dynamics import arm_acceleration_and_jacobian, state_derivative_and_jacobian
from jaxfusion.sim import Path, get_scenario, make_trajectory, simulate_jit

TS = 5e-4
ROBOT = R.TwoLinkFlexible()


def _close(a, b, tol=1e-12):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)


def random_states(nx, n, seed=0):
    """Moving states near the static deflection of random arm angles (plus bias states)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        qa = rng.uniform(-1.5, 1.5, 2)
        x = np.zeros(nx)
        x[:8] = np.asarray(R.static_state(ROBOT, jnp.asarray(qa)))
        x[2:4] += rng.normal(0, 1e-3, 2)
        x[4:8] = rng.normal(0, 2.0, 4)
        x[8:] = rng.normal(0, 1e-2, nx - 8)
        out.append(jnp.asarray(x))
    return out, [jnp.asarray(rng.normal(0, 500.0, 2)) for _ in range(n)]


@pytest.fixture(scope="module")
def sim1():
    """A short SIM1 record (a small triangle, ~1 s), as in ``tests/test_models.py``."""
    sc = get_scenario("SIM1")
    c = np.array([1.6, 0.6])
    pts = c + np.array([[-0.10, 0.08], [0.08, 0.10], [0.10, -0.06]])
    path = Path(points=pts, speed=0.6, t_before=0.05, t_after=0.1)
    traj = make_trajectory(sc.nominal, sc.Ts, path)
    log = simulate_jit(sc, traj, jax.random.PRNGKey(0))
    return SimpleNamespace(sc=sc, traj=traj, log=log)


def pendulum():
    dt, g = 0.05, 9.81
    f = lambda x, u: jnp.array([x[0] + dt * x[1], x[1] - dt * g * jnp.sin(x[0]) + dt * u[0]])
    h = lambda x, u: jnp.array([jnp.sin(x[0]), x[1]])
    G = lambda x: jnp.array([[0.0], [dt]])
    model = jf.NonlinearGaussianSSM(
        f, h, np.array([[4.0]]), np.diag([0.01, 0.04]), np.array([0.8, 0.0]),
        np.diag([0.05, 0.1]), G=G,
    )  # fmt: skip
    rng = np.random.default_rng(3)
    t = np.arange(40) * dt
    ys = np.stack([np.sin(0.8 * np.cos(2 * t)), -1.6 * np.sin(2 * t)], 1)
    ys = ys + 0.05 * rng.standard_normal(ys.shape)
    ys[7, 1] = np.nan  # a missing component goes through the online step too
    return model, ys, 0.3 * np.sin(0.4 * np.arange(40))[:, None]


# ---------------------------------------------------------------------------------------
# The online stepper
# ---------------------------------------------------------------------------------------
def test_online_step_reproduces_the_scan():
    model, ys, us = pendulum()
    fr = ekf(model, ys, us)
    filt = ekf_online(model, nu=1)
    assert isinstance(filt, OnlineEKF) and filt.nu == 1
    state = filt.initial_state
    for k in range(len(ys)):
        _close(state.mean, fr.predicted_means[k])
        _close(state.cov, fr.predicted_covs[k])
        state, m, P = filt.step(state, ys[k], us[k])
        _close(m, fr.filtered_means[k])
        _close(P, fr.filtered_covs[k])
    _close(state.log_likelihood, fr.log_likelihood)
    assert int(state.step) == len(ys)


def test_online_update_keeps_state_numpy_in_and_out_and_compiles_lazily():
    model, ys, us = pendulum()
    fr = ekf(model, ys, us)
    filt = ekf_online(model)  # nu from the first call
    assert filt.nu is None
    means = []
    for k in range(len(ys)):
        m = filt.update(ys[k], us[k])
        assert isinstance(m, np.ndarray) and m.shape == (2,)
        means.append(m)
    assert filt.nu == 1
    _close(np.stack(means), fr.filtered_means)
    _close(filt.state.log_likelihood, fr.log_likelihood)
    compiled, packed = filt._compiled, filt._packed_call._cache_size()
    filt.reset()
    _close(filt.update(ys[0], us[0]), fr.filtered_means[0])
    filt.state = filt.initial_state._replace(mean=jnp.asarray(fr.predicted_means[3]))
    filt.update(ys[3], us[3])
    assert filt._compiled is compiled  # no recompilation
    assert filt._packed_call._cache_size() == packed  # nor of the packed step (warmed up)
    with pytest.raises(ValueError, match="y must have shape"):
        filt.update(ys[0, :1], us[0])
    with pytest.raises(ValueError, match="u must have shape"):
        filt.update(ys[0], np.zeros(3))


def test_online_state_assignment_and_the_packed_update_agree_with_the_pure_step():
    model, ys, us = pendulum()
    fr = ekf(model, ys, us)
    filt = ekf_online(model, nu=1)
    state = filt.initial_state
    for k in range(10):  # pure steps to the middle of the record
        state, _, _ = filt.step(state, ys[k], us[k])
    filt.state = state  # update() continues from an assigned state
    got = filt.state
    _close(got.mean, state.mean, 0)
    _close(got.cov, state.cov, 0)
    _close(got.log_likelihood, state.log_likelihood, 0)
    assert int(got.step) == 10
    for k in range(10, 20):
        m = filt.update(ys[k], us[k])
        _close(m, fr.filtered_means[k])
    st = filt.state
    _close(st.mean, fr.predicted_means[20])
    _close(st.cov, fr.predicted_covs[20])
    assert int(st.step) == 20 and st.step.dtype == jnp.int32
    if jax.default_backend() == "cpu":  # the packed step compiles to one kernel (jaxfusion._xla)
        on = jf_xla.fast_path_enabled()
        assert ('xla_cpu_small_call="true"' in filt._packed_program()) == on
        assert isinstance(filt._yu_arg, jax.Array)  # [y | u] passed without a copy
    filt.reset(state)  # reset to an explicit state, too
    with pytest.raises(ValueError, match="state must hold"):
        filt.state = state._replace(cov=state.cov[:1])
    _close(filt.update(ys[10], us[10]), fr.filtered_means[10])
    assert int(filt.state.step) == 11


def test_aliased_input_buffer_shares_memory_with_the_array_passed_to_the_step(monkeypatch):
    from jaxfusion.filters import _online

    for dtype in (np.float64, np.float32):
        buf, arg = _online.aliased_buffer(6, dtype)
        assert buf.shape == (6,) and buf.dtype == dtype and not buf.any()
        if jax.default_backend() != "cpu":
            assert arg is buf  # elsewhere the buffer itself
            continue
        assert isinstance(arg, jax.Array) and arg.unsafe_buffer_pointer() == buf.ctypes.data
        double = jax.jit(lambda v: 2 * v)
        buf[:] = np.arange(6)
        np.testing.assert_array_equal(np.asarray(double(arg)), 2 * np.arange(6))
        buf[2] = -1.0  # a write after a call is seen by the next one
        assert float(double(arg)[2]) == -2.0
    # an import that copies (so writes would not reach the array): the buffer itself
    monkeypatch.setattr(_online.jnp, "from_dlpack", lambda b: jnp.array(b, copy=True))
    buf, arg = _online.aliased_buffer(6, np.float64)
    assert arg is buf
    model, ys, us = pendulum()
    filt = ekf_online(model, nu=1)  # and the online step works with it, as before
    assert filt._yu_arg is filt._yu
    means = np.stack([filt.update(ys[k], us[k]) for k in range(5)])
    _close(means, ekf(model, ys, us).filtered_means[:5])


def test_online_model1_on_sim1_and_float32(sim1):
    log = sim1.log
    ys, us = np.asarray(log.y[:200]), np.asarray(log.u[:200])
    model = M.nonlinear(sim1.sc.nominal, TS, qa0=sim1.traj.qa[0])
    fr = ekf(model, ys, us)
    filt = ekf_online(model, nu=2)
    xs = np.stack([filt.update(ys[k], us[k]) for k in range(len(ys))])
    _close(xs, fr.filtered_means)
    f32 = ekf_online(model, dtype=jnp.float32, nu=2)
    assert f32.model.m0.dtype == jnp.float32
    x32 = np.stack([f32.update(ys[k], us[k]) for k in range(len(ys))])
    assert x32.dtype == np.float32
    assert np.abs(x32[:, :2] - xs[:, :2]).max() < 1e-4  # rad


def test_online_without_inputs_and_bad_arguments():
    f = lambda x, u: 0.9 * x
    h = lambda x, u: x[:1]
    model = jf.NonlinearGaussianSSM(f, h, np.eye(2), np.eye(1), np.zeros(2), np.eye(2))
    ys = np.random.default_rng(0).normal(size=(10, 1))
    fr = ekf(model, ys)
    filt = ekf_online(model)
    _close(np.stack([filt.update(y) for y in ys]), fr.filtered_means)
    with pytest.raises(ValueError, match="model"):
        ekf_online("not a model")
    with pytest.raises(ValueError, match="dtype"):
        ekf_online(model, dtype=jnp.int32)


# ---------------------------------------------------------------------------------------
# Structure-aware Jacobians of model 1
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"bias": True}, {"substeps": 3}, {"method": "rk4"}],
    ids=["euler", "bias", "substeps", "rk4"],
)
def test_model1_value_and_jacobian_equal_jacfwd(kwargs):
    model = M.nonlinear(ROBOT, TS, **kwargs)
    xs, us = random_states(model.nx, 8, seed=1)
    for fn, plain in ((model.f, model.f.model.f), (model.h, model.h.model.h)):
        fast = jax.jit(lambda x, u, fn=fn: fn.value_and_jacobian(x, u))
        ref = jax.jit(lambda x, u, p=plain: (p(x, u), jax.jacfwd(p)(x, u)))
        for x, u in zip(xs, us, strict=True):
            (v, J), (v0, J0) = fast(x, u), ref(x, u)
            assert J.shape == J0.shape == (v0.shape[0], model.nx)
            assert _rel(v, v0) < 1e-14
            assert _rel(J, J0) < 1e-12


def test_dynamics_pieces_equal_jacfwd():
    xs, us = random_states(8, 6, seed=2)
    for x, u in zip(xs, us, strict=True):
        qa, qm, qda, qdm = x[0:2], x[2:4], x[4:6], x[6:8]
        a, J = arm_acceleration_and_jacobian(ROBOT, qa, qm, qda, qdm)
        _close(a, R.arm_acceleration(ROBOT, qa, qm, qda, qdm), 0)  # the same arithmetic
        J0 = jax.jacfwd(lambda z: R.arm_acceleration(ROBOT, z[0:2], z[2:4], z[4:6], z[6:8]))(x)
        assert _rel(J, J0) < 1e-12
        xd, A = state_derivative_and_jacobian(ROBOT, x, u)
        _close(xd, R.state_derivative(ROBOT, x, u), 1e-14)
        assert _rel(A, jax.jacfwd(lambda z, u=u: R.state_derivative(ROBOT, z, u))(x)) < 1e-12
        qdda = R.arm_acceleration(ROBOT, qa, qm, qda, qdm)
        y, jacs = accelerometer_and_jacobians(ROBOT, qa, qda, qdda)
        _close(y, R.accelerometer(ROBOT, qa, qda, qdda), 1e-14)
        ref = jax.jacfwd(lambda *a: R.accelerometer(ROBOT, *a), argnums=(0, 1, 2))(qa, qda, qdda)
        for a_, b_ in zip(jacs, ref, strict=True):
            assert _rel(a_, b_) < 1e-12


def _acc_jacobians_by_autodiff(robot, qa, qda, qdda):
    return jax.jacfwd(lambda *a: R.accelerometer(robot, *a), argnums=(0, 1, 2))(qa, qda, qdda)


def _acc_jacobians_closed_form(robot, qa, qda, qdda):
    return accelerometer_and_jacobians(robot, qa, qda, qdda)[1]


def test_accelerometer_closed_form_jacobians_equal_jacfwd_for_any_mount():
    # The default mount has acc_angle = 0 (sin 0 = 0 would hide a sign error in its terms):
    # turned and offset mounts, and the gradient through the closed form w.r.t. the mount.
    rng = np.random.default_rng(7)
    for angle, pos in ((0.3, (1.1, -0.07)), (-2.0, (0.4, 0.2)), (np.pi / 2, (1.3, 0.0))):
        robot = eqx.tree_at(
            lambda r: (r.acc_angle, r.acc_pos), ROBOT, (jnp.asarray(angle), jnp.asarray(pos))
        )
        for _ in range(4):
            args = tuple(jnp.asarray(rng.normal(0, s, 2)) for s in (1.5, 2.0, 50.0))
            y, jacs = accelerometer_and_jacobians(robot, *args)
            _close(y, R.accelerometer(robot, *args), 1e-14)
            for a_, b_ in zip(jacs, _acc_jacobians_by_autodiff(robot, *args), strict=True):
                assert _rel(a_, b_) < 1e-12
        W = jnp.asarray(rng.normal(size=(3, 2, 2)))  # a norm would not see acc_angle
        grads = [
            jax.grad(lambda r, fn=fn, W=W, a=args: jnp.sum(W * jnp.stack(fn(r, *a))))(robot)
            for fn in (_acc_jacobians_closed_form, _acc_jacobians_by_autodiff)
        ]
        for leaf in ("acc_angle", "acc_pos", "l"):
            assert _rel(getattr(grads[0], leaf), getattr(grads[1], leaf)) < 1e-12


def test_ekf_with_structured_jacobians_equals_autodiff_jacobians(sim1):
    log = sim1.log
    ys, us = log.y[:300], log.u[:300]
    model = M.nonlinear(sim1.sc.nominal, TS, qa0=sim1.traj.qa[0])
    core = model.f.model
    plain = jf.NonlinearGaussianSSM(
        lambda x, u: core.f(x, u), lambda x, u: core.h(x, u),
        model.Q, model.R, model.m0, model.P0, G=model.G,
    )  # fmt: skip
    assert not hasattr(plain.f, "value_and_jacobian")
    a, b = ekf(model, ys, us), ekf(plain, ys, us)
    _close(a.filtered_means, b.filtered_means, 1e-9)
    np.testing.assert_allclose(a.log_likelihood, b.log_likelihood, rtol=1e-10)


# ---------------------------------------------------------------------------------------
# Small products: the batched path (custom_vmap) equals the plain product
# ---------------------------------------------------------------------------------------
def test_small_matmul_batched_path_equals_matmul():
    rng = np.random.default_rng(5)
    A, B, v = (jnp.asarray(rng.normal(size=s)) for s in ((4, 3, 8), (4, 8, 5), (4, 8)))
    hi = jax.lax.Precision.HIGHEST
    _close(jax.vmap(_mm)(A, B), jnp.matmul(A, B, precision=hi), 1e-13)
    _close(jax.vmap(_mm)(A, v), jnp.einsum("bmk,bk->bm", A, v, precision=hi), 1e-13)
    _close(jax.vmap(_mm, (0, None))(A, B[0]), jnp.matmul(A, B[0], precision=hi), 1e-13)
    _close(jax.vmap(_mm, (None, 0))(A[0], B), jnp.matmul(A[0], B, precision=hi), 1e-13)
    _close(jax.vmap(_mm, (None, 0))(A[0], v), jnp.einsum("mk,bk->bm", A[0], v, precision=hi))
    # one matrix times a batch of vectors (a transition for every particle) is written
    # elementwise: no dot, which would keep the particle filter's scan from being one kernel
    assert "dot_general" not in str(jax.make_jaxpr(jax.vmap(_mm, (None, 0)))(A[0], v))
    _close(jax.vmap(jax.vmap(_mm))(A[None], B[None])[0], jnp.matmul(A, B, precision=hi), 1e-13)
    g = jax.vmap(jax.grad(lambda a, b: jnp.sum(_mm(a, b) ** 2)))(A, B)
    g0 = jax.vmap(jax.grad(lambda a, b: jnp.sum(jnp.matmul(a, b, precision=hi) ** 2)))(A, B)
    _close(g, g0, 1e-12)
