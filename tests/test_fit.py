"""jf.tuning.fit, jf.tuning.sensitivity and jf.models.robot_params.

The statistical checks use a scalar AR(1) model with a known truth, where the ML estimate and
its observed information are cheap: the reported standard errors are compared with the spread
of the estimates over 40 independent records, the MAP estimate with the precision-weighted
combination of the ML estimate and the prior, the Q fit with optimise_Q, sensitivities with
central finite differences in float64.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion.models import robot_params, robot_with, with_payload
from jaxfusion.tuning import fit, sensitivity

R_AR = 0.2
A_TRUE, Q_TRUE = 0.8, 0.5


class AR(eqx.Module):
    a: jax.Array

    def __call__(self, x, u):
        return self.a * x


def identity(x, u):
    return x


def build_ar(p):
    q = jnp.reshape(p["q"], (1, 1))
    return jf.NonlinearGaussianSSM(AR(p["a"]), identity, q, R_AR * jnp.eye(1), jnp.zeros(1),
                                   jnp.eye(1))  # fmt: skip


def build_ar_unused(p):
    """``b`` does not enter the model."""
    return build_ar({"a": p["a"], "q": p["q"]})


def simulate_ar(seed, N, a=A_TRUE, q=Q_TRUE):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    v = jax.random.normal(k1, (N,)) * jnp.sqrt(q)
    e = jax.random.normal(k2, (N,)) * jnp.sqrt(R_AR)
    _, (x, y) = jax.lax.scan(lambda x, ve: (a * x + ve[0], (x, x + ve[1])), 0.0, (v, e))
    return x[:, None], y[:, None]


START = {"a": 0.5, "q": 1.0}


def _nll(ys, a, q):
    return -float(jf.ekf(build_ar({"a": a, "q": q}), ys).log_likelihood)


def test_estimates_within_three_std_and_std_match_the_spread():
    est, std = [], []
    for seed in range(40):
        _, ys = simulate_ar(seed, 1000)
        r = fit(build_ar, START, ys, positive=("q",), steps=40, learning_rate=0.1)
        est.append([float(r.params["a"]), float(r.params["q"])])
        std.append([float(r.std["a"]), float(r.std["q"])])
        if seed < 5:
            assert abs(est[-1][0] - A_TRUE) < 3 * std[-1][0]
            assert abs(est[-1][1] - Q_TRUE) < 3 * std[-1][1]
            assert not r.identifiability.near_singular
    est, std = np.array(est), np.array(std)
    spread = est.std(axis=0, ddof=1)
    np.testing.assert_allclose(std.mean(axis=0), spread, rtol=0.3)
    for i, truth in enumerate((A_TRUE, Q_TRUE)):
        assert abs(est[:, i].mean() - truth) < 3 * spread[i] / np.sqrt(len(est))


def test_fd_hessian_equals_autodiff_and_newton_reaches_the_optimum():
    _, ys = simulate_ar(0, 300)
    r_fd = fit(build_ar, START, ys, positive=("q",), steps=0, newton_steps=20)
    r_ad = fit(build_ar, START, ys, positive=("q",), steps=0, newton_steps=20, exact_hessian=True)
    for k in START:
        np.testing.assert_allclose(r_fd.params[k], r_ad.params[k], rtol=1e-6)
        np.testing.assert_allclose(r_fd.std[k], r_ad.std[k], rtol=1e-5)
    np.testing.assert_allclose(r_fd.covariance, r_ad.covariance, rtol=1e-5)
    # The optimum: the gradient vanishes (central differences of the loss itself).
    nll = lambda a, q: _nll(ys, a, q)
    a, q, h = float(r_fd.params["a"]), float(r_fd.params["q"]), 1e-5
    assert abs(nll(a + h, q) - nll(a - h, q)) / (2 * h) < 1e-3
    assert abs(nll(a, q * (1 + h)) - nll(a, q * (1 - h))) / (2 * h) < 1e-3
    assert r_fd.loss == pytest.approx(nll(a, q), rel=1e-10)


def test_a_parameter_outside_the_measurements_is_flagged():
    _, ys = simulate_ar(1, 300)
    p0 = {**START, "b": jnp.array([1.0, 2.0])}
    with pytest.warns(UserWarning, match="not identifiable: b\\[0\\], b\\[1\\]"):
        r = fit(build_ar_unused, p0, ys, positive=("q",), steps=0, newton_steps=5)
    rep = r.identifiability
    assert rep.not_identifiable == ("b[0]", "b[1]") and rep.near_singular
    assert rep.condition == float("inf")
    assert any("b[" in u for u in rep.unresolved)
    assert not np.all(np.isfinite(np.asarray(r.std["b"])))
    assert np.isfinite(float(r.std["a"]))
    # With a prior, b's std is the prior's (b is decoupled from the data), and the report,
    # on the data's information alone, still flags it.
    with pytest.warns(UserWarning, match="not identifiable: b"):
        rp = fit(build_ar_unused, p0, ys, positive=("q",), prior={"b": (0.0, 0.5)}, steps=0,
                 newton_steps=5)  # fmt: skip
    np.testing.assert_allclose(rp.std["b"], [0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(rp.params["b"], [0.0, 0.0], atol=1e-6)
    assert rp.identifiability.not_identifiable == ("b[0]", "b[1]")
    np.testing.assert_allclose(rp.std["a"], r.std["a"], rtol=1e-3)


def test_positivity_and_the_prior():
    _, ys = simulate_ar(2, 400)
    ml = fit(build_ar, START, ys, positive=("q",), steps=0, newton_steps=20)
    # From a start far below, the log parameterisation keeps q positive at every step.
    low = fit(build_ar, {"a": 0.5, "q": 1e-3}, ys, positive=("q",), steps=150,
              learning_rate=0.2)  # fmt: skip
    assert float(low.params["q"]) > 0
    np.testing.assert_allclose(low.params["q"], ml.params["q"], rtol=1e-4)
    # MAP with a Gaussian prior on a: the gradient of the negative log-posterior vanishes
    # (central differences), and the posterior std is near the Laplace value from the summed
    # precisions.
    mu, sp = 0.6, 0.03
    mp = fit(build_ar, START, ys, positive=("q",), prior={"a": (mu, sp)}, steps=0,
             newton_steps=20)  # fmt: skip
    post = lambda a, q: _nll(ys, a, q) + 0.5 * ((a - mu) / sp) ** 2
    a, q, h = float(mp.params["a"]), float(mp.params["q"]), 1e-5
    assert abs(post(a + h, q) - post(a - h, q)) / (2 * h) < 1e-3
    assert abs(post(a, q + h) - post(a, q - h)) / (2 * h) < 1e-3
    assert abs(a - float(ml.params["a"])) > 2 * float(ml.std["a"])  # the prior mattered
    sa = float(ml.std["a"])
    np.testing.assert_allclose(float(mp.std["a"]), (sa**-2 + sp**-2) ** -0.5, rtol=0.1)


def test_output_objective_recovers_a():
    xs, ys = simulate_ar(3, 600)
    first = lambda states: states[:, :1]
    build = lambda p: build_ar({"a": p["a"], "q": jnp.asarray(Q_TRUE)})
    r = fit(build, {"a": 0.5}, ys, objective="output", output=first, target=xs,
            steps=0, newton_steps=20)  # fmt: skip
    assert abs(float(r.params["a"]) - A_TRUE) < 3 * float(r.std["a"])


def test_fit_of_Q_alone_agrees_with_optimise_Q():
    _, ys = simulate_ar(4, 400)
    model = build_ar({"a": jnp.asarray(A_TRUE), "q": jnp.asarray(1.0)})
    ref = jf.tuning.optimise_Q(model, ys, steps=400, learning_rate=0.05, patience=400,
                               min_delta=0.0)  # fmt: skip
    build = lambda p: jf.tuning.with_Q(model, jnp.diag(p["q"]))
    r = fit(build, {"q": jnp.ones(1)}, ys, positive=("q",), steps=0, newton_steps=20)
    np.testing.assert_allclose(r.params["q"], jnp.diag(ref.Q), rtol=1e-4)


def test_sensitivities_equal_finite_differences():
    xs, ys = simulate_ar(5, 300)
    first = lambda states: states[:, :1]
    p = {"a": jnp.asarray(0.7), "q": jnp.asarray(0.6)}
    s = sensitivity(build_ar, p, ys, output=first, target=xs)
    assert s.labels == ("a", "q")

    def ll(pp):
        return float(jf.ekf(build_ar(pp), ys).log_likelihood)

    def err(pp):
        xh = jf.ekf(build_ar(pp), ys).filtered_means
        return float(jnp.sqrt(jnp.mean((xh - xs) ** 2)))

    e0 = err(p)
    assert s.error == pytest.approx(e0, rel=1e-12)
    for i, k in enumerate(p):
        h = 1e-6
        up, dn = {**p, k: p[k] * (1 + h)}, {**p, k: p[k] * (1 - h)}
        np.testing.assert_allclose(s.d_log_likelihood[i], (ll(up) - ll(dn)) / (2 * h), rtol=1e-5)
        np.testing.assert_allclose(s.d_error[i], (err(up) - err(dn)) / (2 * h) / e0, rtol=1e-5)
    order = np.argsort(-np.abs(np.asarray(s.d_error)))
    assert s.ranking == tuple(s.labels[i] for i in order)


def test_bad_input_names_the_argument():
    _, ys = simulate_ar(6, 50)
    with pytest.raises(ValueError, match="names: unknown robot parameter 'kk'"):
        robot_params(jf.robot.TwoLinkFlexible(), ["k", "kk"], Ts=5e-4)
    with pytest.raises(ValueError, match=r"params0\['q'\] must be positive"):
        fit(build_ar, {"a": 0.5, "q": -1.0}, ys, positive=("q",))
    with pytest.raises(ValueError, match="positive: unknown parameter 'r'"):
        fit(build_ar, START, ys, positive=("r",))
    with pytest.raises(ValueError, match="ys: a record of 2 samples is too short"):
        fit(build_ar, START, ys[:2], positive=("q",))
    with pytest.raises(ValueError, match=r"prior\['a'\] mean must have shape"):
        fit(build_ar, START, ys, positive=("q",), prior={"a": (jnp.zeros(3), 1.0)})
    with pytest.raises(ValueError, match=r"prior: unknown parameter 'z'"):
        fit(build_ar, START, ys, positive=("q",), prior={"z": (0.0, 1.0)})
    with pytest.raises(ValueError, match=r"prior\['a'\] std must be positive"):
        fit(build_ar, START, ys, positive=("q",), prior={"a": (0.0, 0.0)})
    with pytest.raises(ValueError, match="objective must be"):
        fit(build_ar, START, ys, objective="mse")


def test_robot_params_build_and_payload():
    robot = jf.robot.TwoLinkFlexible()
    p0, build = robot_params(robot, ["k", "d", "acc_bias", "payload"], Ts=5e-4, qa0=(0.3, -0.4))
    assert set(p0) == {"k", "d", "acc_bias", "payload"} and float(p0["payload"]) == 0.0
    assert build.positive == ("k", "d")
    ref = jf.models.nonlinear(robot, 5e-4, qa0=(0.3, -0.4))
    got = build(p0)
    x = ref.m0 + 1e-3 * jnp.arange(8.0)
    u = jnp.array([10.0, -5.0])
    np.testing.assert_allclose(got.f(x, u), ref.f(x, u), rtol=1e-13)
    np.testing.assert_allclose(got.h(x, u), ref.h(x, u), rtol=1e-13)
    for leaf in ("Q", "R", "m0", "P0"):
        np.testing.assert_allclose(getattr(got, leaf), getattr(ref, leaf))
    r2 = build.robot_of({"k": 2 * robot.k, "d": robot.d})
    np.testing.assert_allclose(r2.k, 2 * robot.k)
    # Payload p at the TCP: mass, first and second moments about joint 2 add up.
    p = 12.0
    rp = with_payload(robot, p)
    m, lc, Ic, l2 = robot.m[1], robot.lc[1], robot.Ic[1], robot.l[1]
    np.testing.assert_allclose(rp.m[1], m + p)
    np.testing.assert_allclose(rp.m[1] * rp.lc[1], m * lc + p * l2)
    np.testing.assert_allclose(rp.Ic[1] + rp.m[1] * rp.lc[1] ** 2, Ic + m * lc**2 + p * l2**2)
    np.testing.assert_allclose(rp.m[0], robot.m[0])
    rw = robot_with(robot, {"payload": jnp.asarray(p)})
    np.testing.assert_allclose(rw.Ic, rp.Ic)
    # "Q": the torque block of the process noise; the bias-state block stays.
    q0, qb = robot_params(robot, ["Q"], Ts=5e-4, bias=True)
    ref = jf.models.nonlinear(robot, 5e-4, bias=True)
    np.testing.assert_allclose(q0["Q"], jnp.diag(ref.Q)[:4])
    got = qb({"Q": jnp.array([1.0, 2.0, 3.0, 4.0])}).Q
    np.testing.assert_allclose(jnp.diag(got), jnp.concatenate([jnp.arange(1.0, 5.0),
                                                               jnp.diag(ref.Q)[4:]]))  # fmt: skip
    assert qb.positive == ("Q",)
