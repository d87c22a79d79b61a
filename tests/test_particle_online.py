"""Online steppers (``pf_online``, ``observer_online``) and the structure-aware EKF proposal.

* The ahead-of-time compiled steppers run the same step as the scans: a loop over a record
  reproduces ``particle_filter`` / ``linear_observer`` at the same key (to rounding).
* The EKF proposal in noise coordinates (information form for ``nw <= ny``, perturbation form
  for ``nw > ny``, one shared Jacobian for ``linearise_at="mean"``) is exact on a linear
  Gaussian model: every weight increment equals ``log p(y_k | x_{k-1}^i)`` whatever the
  sample, and the samples have the Kalman posterior's moments (fixed key, stated tolerances).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_particle import KF_LL, KF_MEANS, MODEL, YS, _kalman, _run_keys, _simulate

import jaxfusion as jf
from jaxfusion.filters import (
    OnlineObserver,
    OnlinePF,
    design_observer,
    linear_observer,
    observer_online,
    particle_filter,
    pf_online,
)
from jaxfusion.filters._particle import _policy
from jaxfusion.filters._particle._measurement import whitener
from jaxfusion.filters._particle._proposals import _shared_gaussian

# ---------------------------------------------------------------------------------------
# The proposal, one step, on a linear Gaussian model
# ---------------------------------------------------------------------------------------
NX, NY = 3, 2
A_MAT = np.array([[1.0, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 0.8]])
H_MAT = np.array([[1.0, 0.5, 0.0], [0.0, 0.3, 1.0]])
R_MAT = np.array([[0.02, 0.005], [0.005, 0.05]])


def _one_step_case(nv: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(NX, nv))
    Qv = np.diag(rng.uniform(0.2, 1.0, size=nv))
    Hj = jnp.asarray(H_MAT)
    model = jf.NonlinearGaussianSSM(
        lambda x, u: jnp.asarray(A_MAT) @ x,
        lambda x, u: Hj @ x,
        Qv,
        R_MAT,
        np.zeros(NX),
        np.eye(NX),
        G=lambda x: jnp.asarray(G),
    )
    B = jnp.asarray(G @ np.linalg.cholesky(Qv))
    a = jnp.asarray(rng.normal(size=(5, NX)))
    y = jnp.asarray(rng.normal(size=NY))
    return model, B, a, y


def _exact_log_alpha(B, a, y):
    """``log N(y; H a^i, H B B^T H^T + R)``, the optimal proposal's weight."""
    S = H_MAT @ np.asarray(B) @ np.asarray(B).T @ H_MAT.T + R_MAT
    r = np.asarray(y) - np.asarray(a) @ H_MAT.T
    quad = np.einsum("ni,ij,nj->n", r, np.linalg.inv(S), r)
    return -0.5 * (quad + np.log(np.linalg.det(2 * np.pi * S)))


@pytest.mark.parametrize("nv", [1, 2, 3], ids=["info nw<ny", "info nw=ny", "perturb nw>ny"])
@pytest.mark.parametrize("linearise_at", ["particles", "mean"])
def test_ekf_proposal_weights_are_optimal_on_linear_model(nv, linearise_at):
    model, B, a, y = _one_step_case(nv)
    model = model.astype(jnp.float64)
    log_w = jnp.log(jnp.asarray([0.1, 0.3, 0.2, 0.25, 0.15]))
    for k in range(3):  # any sample gives the same weight
        x, log_alpha = jf.filters.EKFProposal(linearise_at).propose(
            model, a, B, jax.random.key(k), y, jnp.zeros(0), model.R, log_w
        )
        np.testing.assert_allclose(log_alpha, _exact_log_alpha(B, a, y), rtol=0, atol=1e-10)
        assert x.shape == a.shape


@pytest.mark.parametrize("nv", [1, 3], ids=["information", "perturbation"])
def test_ekf_proposal_samples_the_kalman_posterior(nv):
    # Many draws for one particle: mean and covariance of x equal the Kalman update of
    # N(a, B B^T) with y, within 5 standard errors (n = 40000 at a fixed key).
    model, B, a, y = _one_step_case(nv, seed=1)
    n = 40000
    a_rep = jnp.broadcast_to(a[0], (n, NX))
    x, _ = jf.filters.EKFProposal().propose(
        model, a_rep, B, jax.random.key(7), y, jnp.zeros(0), model.R
    )
    P0 = np.asarray(B) @ np.asarray(B).T
    S = H_MAT @ P0 @ H_MAT.T + R_MAT
    K = P0 @ H_MAT.T @ np.linalg.inv(S)
    m_post = np.asarray(a[0]) + K @ (np.asarray(y) - H_MAT @ np.asarray(a[0]))
    P_post = P0 - K @ S @ K.T
    x = np.asarray(x)
    sd = np.sqrt(np.diag(P_post))
    np.testing.assert_array_less(np.abs(x.mean(0) - m_post), 5 * sd / np.sqrt(n) + 1e-12)
    np.testing.assert_allclose(np.cov(x.T), P_post, atol=5 * np.sqrt(2 / n) * sd.max() ** 2)


def test_missing_component_is_ignored_by_the_proposal():
    model, B, a, y = _one_step_case(3)
    y_miss = y.at[1].set(jnp.nan)
    _, la = jf.filters.EKFProposal().propose(
        model, a, B, jax.random.key(0), y_miss, jnp.zeros(0), model.R
    )
    # exact: only the first component observed
    S = (H_MAT @ np.asarray(B) @ np.asarray(B).T @ H_MAT.T + R_MAT)[:1, :1]
    r = float(y[0]) - np.asarray(a) @ H_MAT[0]
    exact = -0.5 * (r**2 / S[0, 0] + np.log(2 * np.pi * S[0, 0]))
    np.testing.assert_allclose(la, exact, atol=1e-10)


@pytest.mark.parametrize("proposal", ["ekf", "bootstrap"])
def test_mean_linearisation_log_likelihood_unbiased(proposal):
    r = _run_keys(MODEL, YS, 500, proposal, n_keys=16, linearise_at="mean")
    ratio = np.exp(np.asarray(r.log_likelihood) - KF_LL)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert abs(ratio.mean() - 1.0) < 4 * se + 1e-3, (ratio.mean(), se)
    err = np.sqrt(np.mean((np.asarray(r.means) - KF_MEANS) ** 2))
    assert err < {"ekf": 0.05, "bootstrap": 0.15}[proposal], err


def test_state_dependent_noise_map_with_mean_linearisation():
    # G(x^i) per particle, one Jacobian of h at the mean: still exact on the linear model.
    Gc = np.array([[0.0], [1.0]])
    Qv = np.array([[0.05]])
    model = jf.NonlinearGaussianSSM(
        lambda x, u: jnp.asarray([[1.0, 0.1], [-0.2, 0.9]]) @ x,
        lambda x, u: jnp.asarray([[1.0, 0.5]]) @ x,
        Qv,
        [[0.01]],
        np.zeros(2),
        np.eye(2),
        G=lambda x: jnp.asarray(Gc) + 0.0 * x[0],
    )
    GQG = Gc @ Qv @ Gc.T
    ys = _simulate(GQG, seed=3)
    _, _, ll_kf = _kalman(ys, GQG)
    r = _run_keys(model, ys, 400, "ekf", n_keys=16, linearise_at="mean")
    ratio = np.exp(np.asarray(r.log_likelihood) - ll_kf)
    se = ratio.std(ddof=1) / np.sqrt(len(ratio))
    assert abs(ratio.mean() - 1.0) < 4 * se + 1e-3, (ratio.mean(), se)


def test_bad_linearise_at_raises():
    with pytest.raises(ValueError, match="linearise_at"):
        particle_filter(MODEL, YS, None, jax.random.key(0), 10, linearise_at="middle")
    with pytest.raises(ValueError, match="linearise_at"):
        pf_online(MODEL, jax.random.key(0), 10, linearise_at=3)


# ---------------------------------------------------------------------------------------
# Online steppers reproduce the scans
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "proposal,linearise_at",
    [("ekf", "particles"), ("ekf", "mean"), ("bootstrap", "particles")],
)
def test_pf_online_reproduces_particle_filter(proposal, linearise_at):
    key = jax.random.key(11)
    r = particle_filter(MODEL, YS, None, key, 64, proposal=proposal, linearise_at=linearise_at)
    pf = pf_online(MODEL, key, 64, proposal=proposal, linearise_at=linearise_at)
    assert isinstance(pf, OnlinePF)
    means = np.array([pf.update(y) for y in YS])
    np.testing.assert_allclose(means, r.means, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pf.state.log_likelihood, r.log_likelihood, atol=1e-9)
    assert int(pf.state.step) == len(YS)
    # pure step: the same state twice gives the same result; update() did not touch it
    st = pf.initial_state
    a, b = pf.step(st, YS[0]), pf.step(st, YS[0])
    for u, v in [(a[0].particles, b[0].particles), (a[1], b[1]), (a[2], b[2])]:
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    np.testing.assert_array_equal(jax.random.key_data(a[0].key), jax.random.key_data(b[0].key))
    np.testing.assert_allclose(a[1], r.means[0], atol=1e-12)
    pf.reset()
    np.testing.assert_allclose(pf.update(YS[0]), r.means[0], atol=1e-12)


def _assert_same_state(a, b, atol=0.0):
    for name in ("particles", "log_weights", "predicted", "log_likelihood", "ess"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=atol)
    assert bool(a.resampled) == bool(b.resampled) and int(a.step) == int(b.step)
    words = lambda k: jax.random.key_data(k) if jnp.issubdtype(k.dtype, jax.dtypes.prng_key) else k
    np.testing.assert_array_equal(np.asarray(words(a.key)), np.asarray(words(b.key)))


@pytest.mark.parametrize(
    "key,dtype",
    [
        (jax.random.key(3), jnp.float64),
        (jax.random.PRNGKey(4), jnp.float64),  # a legacy uint32 key
        (jax.random.key(5), jnp.float32),  # key bytes exact in float32 too
        (jax.random.key(6, impl="rbg"), jnp.float64),  # four key words
    ],
)
def test_pf_online_packed_state_matches_pure_steps(key, dtype):
    """``update`` runs on one packed vector (mean, state, key bytes): after every sample its
    unpacked ``state`` is the pure ``step``'s state, key words included, and an assigned state
    continues exactly as the pure step does."""
    pf = pf_online(MODEL, key, 40, ess_threshold=0.9, dtype=dtype)
    st = pf.initial_state
    resampled = 0
    for y in YS[:12]:
        m = pf.update(y)
        st, m_ref, _ = pf.step(st, y)
        np.testing.assert_array_equal(m, np.asarray(m_ref))
        _assert_same_state(pf.state, st)
        resampled += int(st.resampled)
    assert resampled > 0  # the resampling branch (the key's third use) ran
    # assign a state from elsewhere: update continues from it
    other = pf_online(MODEL, key, 40, ess_threshold=0.9, dtype=dtype)
    s2 = other.initial_state
    for y in YS[:5]:
        s2, _, _ = other.step(s2, y)
    pf.state = s2
    _assert_same_state(pf.state, s2)
    m = pf.update(YS[5])
    s3, m_ref, _ = other.step(s2, YS[5])
    np.testing.assert_array_equal(m, np.asarray(m_ref))
    _assert_same_state(pf.state, s3)


def test_pf_online_state_assignment_errors():
    pf = pf_online(MODEL, jax.random.key(0), 16)
    st = pf.initial_state
    with pytest.raises(ValueError, match="particles"):
        pf.state = st._replace(particles=st.particles[:8])
    with pytest.raises(ValueError, match="key"):
        pf.state = st._replace(key=jax.random.PRNGKey(0))


def test_pf_online_with_inputs_and_shape_errors():
    Bu = jnp.asarray([[0.0], [0.1]])
    model = jf.NonlinearGaussianSSM(
        lambda x, u: jnp.asarray([[1.0, 0.1], [-0.2, 0.9]]) @ x + Bu @ u,
        lambda x, u: jnp.asarray([jnp.sin(x[0]) + 0.5 * x[1]]),
        0.05 * np.eye(2),
        [[0.01]],
        np.zeros(2),
        np.eye(2),
    )
    us = np.linspace(-1, 1, len(YS))[:, None]
    key = jax.random.PRNGKey(5)  # a legacy key
    r = particle_filter(model, YS, us, key, 50, linearise_at="mean")
    pf = pf_online(model, key, 50, linearise_at="mean", nu=1)
    means = np.array([pf.update(y, u) for y, u in zip(YS, us, strict=True)])
    np.testing.assert_allclose(means, r.means, atol=1e-12)
    with pytest.raises(ValueError, match="y must have shape"):
        pf.update(np.zeros(2), us[0])
    with pytest.raises(ValueError, match="u must have shape"):
        pf.update(YS[0], np.zeros(3))
    with pytest.raises(ValueError, match="num_particles"):
        pf_online(model, key, 0)
    with pytest.raises(ValueError, match="model"):
        pf_online("model", key, 4)


def test_pf_online_float32():
    pf = pf_online(MODEL, jax.random.key(0), 32, dtype=jnp.float32)
    m = pf.update(YS[0])
    assert m.dtype == np.float32 and np.all(np.isfinite(m))


@pytest.mark.parametrize("form", ["current", "predictor"])
def test_observer_online_reproduces_linear_observer(form):
    rng = np.random.default_rng(0)
    F = np.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 0.95]])
    B = rng.normal(size=(3, 2))
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    obs = design_observer(F, B, C, [0.5, 0.6, 0.7], form=form, x0=rng.normal(size=3))
    ys = rng.normal(size=(30, 2))
    ys[4, 1] = np.nan
    us = rng.normal(size=(30, 2))
    ref = linear_observer(obs, ys, us)
    online = observer_online(obs)
    assert isinstance(online, OnlineObserver)
    xs = np.array([online.update(y, u) for y, u in zip(ys, us, strict=True)])
    np.testing.assert_allclose(xs, ref, rtol=0, atol=1e-12)
    st, x0 = online.step(online.initial_state, ys[0], us[0])
    np.testing.assert_allclose(x0, ref[0], atol=1e-12)
    assert int(st.step) == 1 and int(online.state.step) == 30
    online.reset()
    np.testing.assert_allclose(online.update(ys[0], us[0]), ref[0], atol=1e-12)
    with pytest.raises(ValueError, match="u must have shape"):
        online.update(ys[0], np.zeros(3))
    with pytest.raises(ValueError, match="obs"):
        observer_online("obs")


# ---------------------------------------------------------------------------------------
# The one-Jacobian EKF proposal, unrolled; one kernel on CPU
# ---------------------------------------------------------------------------------------
def test_shared_gaussian_unrolled_equals_the_dense_formulas():
    """``_shared_gaussian`` (unrolled Cholesky for nw <= 8) against the proposal written with
    dense NumPy solves: ``Lambda = I + H~^T H~``, ``w = Lambda^{-1} H~^T W r + L^{-T} z``,
    ``corr = |z|^2/2 - |w|^2/2 - log det L``; one measurement missing."""
    rng = np.random.default_rng(3)
    ny, nw, n = 4, 3, 7
    A = rng.normal(size=(ny, ny))
    R = A @ A.T + ny * np.eye(ny)
    y = rng.normal(size=ny)
    y[2] = np.nan
    Hw = rng.normal(size=(ny, nw))
    Hw[2] = 0.0  # as _propose_ekf does for a missing row
    r = rng.normal(size=(n, ny))
    r[:, 2] = 0.0
    z = rng.normal(size=(n, nw))
    wh = whitener(jnp.asarray(y), jnp.asarray(R))
    w, corr = _shared_gaussian(jnp.asarray(Hw), jnp.asarray(r), jnp.asarray(z), wh)
    W = np.asarray(wh.W)
    Ht = W @ Hw
    Lam = np.eye(nw) + Ht.T @ Ht
    L = np.linalg.cholesky(Lam)
    w_ref = np.linalg.solve(Lam, Ht.T @ W @ r.T).T + np.linalg.solve(L.T, z.T).T
    corr_ref = 0.5 * (z**2).sum(1) - 0.5 * (w_ref**2).sum(1) - np.log(np.diag(L)).sum()
    np.testing.assert_allclose(w, w_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(corr, corr_ref, rtol=1e-12, atol=1e-12)


def _tagged_text(text: str) -> bool:
    return "xla_cpu_small_call" in text


@pytest.mark.fast_path
def test_particle_filter_on_model2_is_one_kernel_on_cpu_for_small_clouds():
    """Every proposal's scan compiles as one kernel up to ``_ONE_KERNEL_MAX_PARTICLES``
    particles (no LAPACK, dot, scatter or large reduction left in the step: a regression costs
    up to ~1.5x in speed, not correctness), not above; the online step at 1000 particles too."""
    if jax.default_backend() != "cpu":
        pytest.skip("an XLA:CPU-specific form")
    model = jf.models.linear_dynamics(jf.robot.TwoLinkFlexible(), 5e-4)
    ys, us = jnp.zeros((5, model.ny)), jnp.zeros((5, 2))

    def tagged(n, proposal, lin):
        def fn(y, u):
            return particle_filter(
                model, y, u, jax.random.key(0), n, proposal=proposal, linearise_at=lin
            ).means

        # our tag, in the lowered program (XLA tags small while loops of its own later)
        return _tagged_text(jax.jit(fn).lower(ys, us).as_text())

    for proposal, lin in (("bootstrap", "particles"), ("ekf", "particles"), ("ekf", "mean")):
        largest = _policy.ONE_KERNEL_MAX_PARTICLES
        assert tagged(largest, proposal, lin), (proposal, lin, largest)
        assert not tagged(largest + 1, proposal, lin), (proposal, lin, largest)

    def one_kernel_calls(monkeypatch_value):  # XLA's own small loops carry the tag too
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("JAXFUSION_ONE_KERNEL", monkeypatch_value)
            online = pf_online(model, jax.random.key(0), 1000, proposal="bootstrap", nu=2)
            text = online._packed_program().splitlines()
        return sum(" call(" in ln and "xla_cpu_small_call" in ln for ln in text)

    assert one_kernel_calls("1") > one_kernel_calls("0")
