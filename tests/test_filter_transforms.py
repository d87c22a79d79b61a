"""jit, vmap and grad on the public EKF/EKS, and no silent retracing of the online step."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxfusion as jf
from jaxfusion.filters import ekf, ekf_init, ekf_step, eks

DT, GRAV = 0.05, 9.81


def _close(a, b, tol=1e-10):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


def pendulum(counter=None):
    """Pendulum model; ``counter['h']`` counts how often ``h`` is traced (called in Python)."""

    def f(x, u):
        return jnp.array([x[0] + DT * x[1], x[1] - DT * GRAV * jnp.sin(x[0]) + DT * u[0]])

    def h(x, u):
        if counter is not None:
            counter["h"] += 1
        return jnp.array([jnp.sin(x[0]), x[1]])

    def G(x):
        return jnp.array([[0.0], [DT]])

    return jf.NonlinearGaussianSSM(
        f,
        h,
        np.array([[4.0]]),
        np.diag([0.01, 0.04]),
        np.array([0.8, 0.0]),
        np.diag([0.05, 0.1]),
        G=G,
    )


def data(batch=None, N=30, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(N) * DT
    ys = np.stack([np.sin(0.8 * np.cos(2 * t)), -1.6 * np.sin(2 * t)], 1)
    us = 0.3 * np.sin(0.4 * np.arange(N))[:, None]
    if batch is None:
        return ys + 0.05 * rng.standard_normal(ys.shape), us
    return ys + 0.05 * rng.standard_normal((batch, *ys.shape)), us


def test_jit_ekf_and_eks():
    model = pendulum()
    ys, us = data()
    fr, sr = ekf(model, ys, us), eks(model, ys, us)
    fr_j = jax.jit(lambda ys, us: ekf(model, ys, us))(ys, us)
    sr_j = jax.jit(lambda ys, us: eks(model, ys, us))(ys, us)
    for a, b in zip(fr_j, fr, strict=True):
        _close(a, b)
    _close(sr_j.smoothed_means, sr.smoothed_means)
    _close(sr_j.smoothed_cross_covs, sr.smoothed_cross_covs)
    # the whole model as a jit argument (arrays traced, callables static)
    ll = eqx.filter_jit(lambda m, ys, us: ekf(m, ys, us).log_likelihood)(model, ys, us)
    _close(ll, fr.log_likelihood)


def test_vmap_over_measurement_batch():
    model = pendulum()
    ys_b, us = data(batch=4)
    ys_b[1, 3, 0] = np.nan  # missing data inside a batch
    fr_b = jax.vmap(lambda ys: ekf(model, ys, us))(ys_b)
    sr_b = jax.vmap(lambda ys: eks(model, ys, us))(ys_b)
    assert fr_b.filtered_means.shape == (4, 30, 2)
    assert fr_b.log_likelihood.shape == (4,)
    assert sr_b.smoothed_cross_covs.shape == (4, 29, 2, 2)
    for i in range(4):
        fr, sr = ekf(model, ys_b[i], us), eks(model, ys_b[i], us)
        _close(fr_b.filtered_means[i], fr.filtered_means)
        _close(fr_b.log_likelihood[i], fr.log_likelihood)
        _close(sr_b.smoothed_means[i], sr.smoothed_means)
        _close(sr_b.smoothed_covs[i], sr.smoothed_covs)


def test_vmap_over_model_parameters():
    model = pendulum()
    ys, us = data()
    qs = jnp.array([0.5, 1.0, 4.0])
    models = eqx.filter_vmap(lambda q: eqx.tree_at(lambda m: m.Q, model, q * model.Q))(qs)
    ll = eqx.filter_vmap(lambda m: ekf(m, ys, us).log_likelihood)(models)
    for i, q in enumerate(qs):
        ref = ekf(eqx.tree_at(lambda m: m.Q, model, q * model.Q), ys, us).log_likelihood
        _close(ll[i], ref)


def test_grad_through_eks_matches_finite_differences():
    model = pendulum()
    ys, us = data()
    w = np.random.default_rng(1).standard_normal((30, 2))

    def loss(logq, logr):
        m = eqx.tree_at(
            lambda m: (m.Q, m.R), model, (jnp.exp(logq) * model.Q, jnp.exp(logr) * model.R)
        )
        sr = eks(m, ys, us)
        return jnp.sum(w * sr.smoothed_means) + jnp.sum(sr.smoothed_cross_covs)

    g = jax.grad(loss, argnums=(0, 1))(0.0, 0.0)
    eps = 1e-6
    fd_q = (loss(eps, 0.0) - loss(-eps, 0.0)) / (2 * eps)
    fd_r = (loss(0.0, eps) - loss(0.0, -eps)) / (2 * eps)
    _close(g[0], fd_q, 1e-6)
    _close(g[1], fd_r, 1e-6)
    assert abs(float(g[0])) > 1e-6  # non-trivial


def test_grad_under_jit_and_vmap_compose():
    model = pendulum()
    ys_b, us = data(batch=3)

    def ll(logq, ys):
        m = eqx.tree_at(lambda m: m.Q, model, jnp.exp(logq) * model.Q)
        return ekf(m, ys, us).log_likelihood

    g_b = jax.jit(jax.vmap(jax.grad(ll), in_axes=(None, 0)))(0.1, ys_b)
    for i in range(3):
        _close(g_b[i], jax.grad(ll)(0.1, ys_b[i]))


def test_ekf_step_does_not_retrace():
    counter = {"h": 0}
    model = pendulum(counter)
    ys, us = data(seed=2)
    state = ekf_init(model)
    state, _, _ = ekf_step(model, state, ys[0], us[0])
    traced = counter["h"]
    assert traced >= 1
    for k in range(1, 10):  # new values, numpy in
        state, m, P = ekf_step(model, state, ys[k], us[k])
    # new values of the model's arrays (same structure) do not retrace either
    model2 = eqx.tree_at(lambda m: m.R, model, 2.0 * model.R)
    state, m, P = ekf_step(model2, state, jnp.asarray(ys[10]), jnp.asarray(us[10]))
    assert counter["h"] == traced
    assert np.asarray(m).shape == (2,) and np.asarray(P).shape == (2, 2)
    # and a jitted ekf called again with new data of the same shape does not retrace
    ekf(model, ys, us)
    traced = counter["h"]
    ekf(model, ys + 0.01, us)
    ekf(model2, ys, us)
    assert counter["h"] == traced


def test_ekf_step_with_module_callable_traces_its_arrays():
    class Counter:  # hashable by identity, so the static part of the model is hashable
        n = 0

    class Decay(eqx.Module):
        a: jax.Array
        traces: Counter = eqx.field(static=True)

        def __call__(self, x, u):
            self.traces.n += 1
            return self.a * x + u

    traces = Counter()
    h = lambda x, u: x[:1]
    model = jf.NonlinearGaussianSSM(
        Decay(jnp.array([0.9, 0.5]), traces), h, 0.1 * np.eye(2), np.eye(1), np.zeros(2), np.eye(2)
    )
    state = ekf_init(model)
    _, m1, _ = ekf_step(model, state, np.array([1.0]), np.zeros(2))
    n = traces.n
    model2 = eqx.tree_at(lambda m: m.f.a, model, jnp.array([0.1, 0.2]))
    s2, m2, _ = ekf_step(model2, state, np.array([1.0]), np.zeros(2))
    assert traces.n == n  # new parameter values, no retrace
    _close(m1, m2)  # the filtered mean does not depend on f yet ...
    _close(s2.mean, jnp.array([0.1, 0.2]) * m2)  # ... but the prediction uses the new a
