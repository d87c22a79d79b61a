"""float32 runs against float64 runs of the same problem.

The suite enables x64 (tests/conftest.py), so every float32 input here is built explicitly:
the model's (robot's, scenario's, observer's) arrays cast with ``jax.tree_util.tree_map``, the
data cast with ``astype``.  The working dtype is the model's, so each check asks (a) that the
outputs are float32 (nothing silently promoted to float64) and (b) that they agree with the
float64 run within a tolerance derived from float32's ``eps = 2**-23 ~ 1.2e-7`` and the
conditioning of the problem (stated at each check).  The tolerances leave a margin of about
ten over what these problems show, and are far below the size of a real float32 failure
(a cancelled covariance, a lost update: relative errors of 1e-3 to 1).

A float32 path that errors or returns float64 is marked ``xfail(strict=True)`` with the reason.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf

EPS32 = float(np.finfo(np.float32).eps)


def _f32(tree):
    """Every floating array leaf of ``tree`` cast to float32 (other leaves untouched)."""
    cast = lambda a: a.astype(jnp.float32) if eqx.is_inexact_array(a) else a  # noqa: E731
    return jax.tree_util.tree_map(cast, tree)


def _assert_float32(*arrays):
    for a in arrays:
        assert jnp.asarray(a).dtype == jnp.float32, jnp.asarray(a).dtype


def _close(x32, x64, atol=0.0, rtol=0.0):
    np.testing.assert_allclose(np.asarray(x32, np.float64), np.asarray(x64), atol=atol, rtol=rtol)


# ---------------------------------------------------------------------------------------
# A small linear model with an input (EM, optimise_Q, the linear observer)
# ---------------------------------------------------------------------------------------
A = np.array([[1.0, 0.1], [-0.2, 0.95]])
B = np.array([[0.0], [0.1]])
C = np.array([[1.0, 0.0]])
Q_TRUE = np.diag([0.01, 0.04])
R = np.array([[0.05]])
N = 200


class _Affine(eqx.Module):
    """``M x + K u`` with the matrices as leaves (so the cast reaches them)."""

    M: jax.Array
    K: jax.Array

    def __call__(self, x, u):
        return self.M @ x + self.K @ u


def _record(seed=0):
    rng = np.random.default_rng(seed)
    us = np.sin(0.05 * np.arange(N))[:, None]
    x, ys = np.zeros(2), []
    for k in range(N):
        ys.append(C @ x + np.sqrt(R[0, 0]) * rng.normal(size=1))
        x = A @ x + B @ us[k] + rng.multivariate_normal(np.zeros(2), Q_TRUE)
    return np.array(ys), us


YS, US = _record()
YS32, US32 = YS.astype(np.float32), US.astype(np.float32)
MODEL = jf.NonlinearGaussianSSM(
    _Affine(jnp.asarray(A), jnp.asarray(B)),
    _Affine(jnp.asarray(C), jnp.zeros((1, 1))),
    np.diag([0.05, 0.05]),  # the starting Q of the tuning methods
    R,
    np.zeros(2),
    np.eye(2),
)
MODEL32 = _f32(MODEL)


def test_the_cast_model_is_float32():
    _assert_float32(MODEL32.Q, MODEL32.R, MODEL32.m0, MODEL32.P0, MODEL32.f.M, MODEL32.h.K)


def test_em_float32():
    # A fixed number of iterations (gamma = 0 stops only on an exactly repeated likelihood),
    # so both runs make the same updates.  Each M-step averages N smoothed second moments; the
    # smoother's float32 moments carry relative errors ~ kappa * eps, kappa ~ 10-100 the ratio
    # of prior to posterior variances here, and EM contracts errors near its fixed point: Q
    # agrees to ~100 eps relative, 1e-4 allows ten times that.  The log-likelihood is a sum of
    # N terms of size ~1 with such errors: N * 50 eps ~ 1.2e-3 absolute.
    r64 = jf.tuning.em(MODEL, YS, US, max_iter=30, gamma=0.0)
    r32 = jf.tuning.em(MODEL32, YS32, US32, max_iter=30, gamma=0.0)
    _assert_float32(r32.Q, r32.log_likelihoods)
    assert int(r32.num_iters) == int(r64.num_iters) == 30
    _close(r32.Q, r64.Q, atol=1e-4 * np.abs(r64.Q).max())
    ll64 = np.asarray(r64.log_likelihoods)
    _close(r32.log_likelihoods, ll64, atol=N * 50 * EPS32)
    assert np.all(np.diff(ll64) > -1e-9)  # EM's monotonicity (float64): a sane run
    assert np.all(np.diff(np.asarray(r32.log_likelihoods)) > -N * 50 * EPS32)


def test_optimise_Q_float32():
    # Adam in the log-variances: its steps are normalised by the gradient's running RMS, so a
    # relative gradient error of ~kappa * eps moves each step by about that much; the loss
    # (per sample) has float32 errors ~50 eps.  Q within 1e-4 relative, the loss history
    # within 1e-5 (~100 eps of losses of size ~0.3-1), and early stopping at the same step.
    r64 = jf.tuning.optimise_Q(MODEL, YS, US, steps=60)
    r32 = jf.tuning.optimise_Q(MODEL32, YS32, US32, steps=60)
    _assert_float32(r32.Q, r32.loss, r32.history)
    assert int(r32.best_step) == int(r64.best_step)
    _close(r32.Q, r64.Q, atol=1e-4 * np.abs(r64.Q).max())
    _close(r32.history, r64.history, atol=1e-5)
    _close(r32.loss, r64.loss, atol=1e-5)


POLES = [0.8, 0.85]


def test_linear_observer_float32():
    # The estimation error recursion is stable with spectral radius 0.85, so rounding errors
    # of ~eps * |x| per step accumulate to at most ~1 / (1 - 0.85) ~ 7 times that: the
    # estimates agree to 50 eps * max|x| (about a seventh of it used).
    obs64 = jf.filters.design_observer(A, B, C, POLES)
    obs32 = _f32(obs64)
    _assert_float32(obs32.F, obs32.B, obs32.C, obs32.L, obs32.x0, obs32.D)
    x64 = jf.filters.linear_observer(obs64, YS, US)
    x32 = jf.filters.linear_observer(obs32, YS32, US32)
    _assert_float32(x32)
    _close(x32, x64, atol=50 * EPS32 * np.abs(x64).max())


def test_linear_observer_from_float32_model_is_float32():
    obs32 = jf.filters.linear_observer_from_model(MODEL32, 1, poles=POLES)
    _assert_float32(obs32.F, obs32.L)
    x32 = jf.filters.linear_observer(obs32, YS32, US32)
    _assert_float32(x32)
    x64 = jf.filters.linear_observer(jf.filters.linear_observer_from_model(MODEL, 1, POLES), YS, US)
    _close(x32, x64, atol=50 * EPS32 * np.abs(x64).max())


# ---------------------------------------------------------------------------------------
# Calibration: orientation and position
# ---------------------------------------------------------------------------------------
CAL = jf.calibration
SIXAXIS = jf.robot.sixaxis.SixAxisDH()
MOUNT = CAL.seed_mounts()[2]  # a 45-degree mounting
ERRORS = CAL.AccelerometerErrors(scale=1.015, bias=jnp.array([0.05, -0.03, 0.08]), noise_std=0.05)


@pytest.fixture(scope="module")
def orientation_fits():
    st = CAL.simulate_static(
        SIXAXIS, MOUNT, jax.random.PRNGKey(2), errors=ERRORS, samples_per_pose=4
    )
    fit64 = CAL.fit_orientation(st.rho_a, st.rho_s)
    fit32 = CAL.fit_orientation(np.float32(st.rho_a), np.float32(st.rho_s))
    return fit32, fit64


def test_fit_orientation_float32(orientation_fits):
    # Six poses with gravity along +-x, +-y, +-z: the closed-form fit (a 3x3 Procrustes problem
    # plus a linear solve) is perfectly conditioned, so its errors are a few ulps of the
    # readings (|rho| ~ g ~ 10 m/s^2, ulp ~ 1e-6).  R and kappa (dimensionless, ~1) within
    # 1e-5 = ~80 eps, rho0 and the residuals within 2e-5 m/s^2 (~20 ulps of a reading), the
    # covariance and the standard deviations (products of those) within 1e-4 relative.
    fit32, fit64 = orientation_fits
    _assert_float32(*fit32)
    _close(fit32.R, fit64.R, atol=1e-5)
    assert float(CAL.rotation_angle(np.asarray(fit32.R, np.float64), fit64.R)) < 1e-5
    _close(fit32.kappa, fit64.kappa, atol=1e-5)
    for name in ("rho0", "residuals", "sigma", "residual_rms"):
        _close(getattr(fit32, name), getattr(fit64, name), atol=2e-5)
    for name in ("cov", "rotvec_std", "kappa_std", "rho0_std"):
        a64 = np.asarray(getattr(fit64, name))
        _close(getattr(fit32, name), a64, atol=1e-4 * np.abs(a64).max())


def test_fit_position_float32(orientation_fits):
    # Both fits see the readings rounded to float32, ulp(acc) = eps * max|acc| ~ 1e-6 m/s^2
    # (|acc| ~ g); the float32 orientation (off by a few ulps, ~1e-7 rad) leaks g * delta into
    # the right-hand side b, so b is known to a few ulp(acc).  QR least squares moves l by
    # |db| / sigma_min(A) and the residuals b - A l by |db| (the smallest singular value
    # sigma_min(A) from the float64 system; cond(A) small, asserted): l and the residuals
    # within 20 ulp(acc) / sigma_min(A) and 20 ulp(acc).  The covariances scale with the
    # residual variance sigma^2: relative errors ~2 ulp(acc) / sigma, allowed 20 ulp(acc) /
    # sigma (sigma ~ 0.05 m/s^2, the noise).
    fit32, fit64 = orientation_fits
    ro = CAL.simulate_rotation(SIXAXIS, MOUNT, jax.random.PRNGKey(3), errors=ERRORS, duration=0.2)
    pos64 = CAL.fit_position(SIXAXIS, ro.q, ro.acc, ro.omega, fit64)
    pos32 = CAL.fit_position(
        _f32(SIXAXIS), np.float32(ro.q), np.float32(ro.acc), np.float32(ro.omega), fit32
    )
    _assert_float32(*pos32)
    Am, _ = CAL.position_system(SIXAXIS, ro.q, ro.acc, ro.omega, fit64)
    sv = np.linalg.svd(np.asarray(Am), compute_uv=False)
    assert sv[0] / sv[-1] < 100, sv  # a well-posed experiment (three configurations)
    ulp_acc = EPS32 * np.abs(np.asarray(ro.acc)).max()
    _close(pos32.l, pos64.l, atol=20 * ulp_acc / sv[-1])
    for name in ("residuals", "sigma", "residual_rms"):
        _close(getattr(pos32, name), getattr(pos64, name), atol=20 * ulp_acc)
    rel = 20 * ulp_acc / float(pos64.sigma)
    for name in ("cov", "std", "cov_total", "std_total"):
        a64 = np.asarray(getattr(pos64, name))
        _close(getattr(pos32, name), a64, atol=rel * np.abs(a64).max())


# ---------------------------------------------------------------------------------------
# The closed-loop simulator
# ---------------------------------------------------------------------------------------
def _scenario():
    """SIM1 without noise (float32 and float64 draw different normals from one key; with zero
    standard deviations both runs see none), one RK4 step per sample, on a short path."""
    s = jf.sim.sim1()
    zero = jnp.zeros(2)
    noise = jf.sim.SensorNoise(qm_std=zero, acc_std=zero, torque_std=zero)
    s = jf.sim.Scenario(
        name="SIM1", true=s.true, nominal=s.nominal, noise=noise, Ts=s.Ts, substeps=1
    )
    path = jf.sim.Path(
        points=np.array([[1.5, 0.6], [1.55, 0.6], [1.55, 0.57]]), t_before=0.01, t_after=0.02
    )
    return s, jf.sim.make_trajectory(s.nominal, s.Ts, path)


@pytest.fixture(scope="module")
def sim64():
    s, traj = _scenario()
    return jf.sim.simulate(s, traj, jax.random.PRNGKey(0))


def _assert_sim_close(log32, log64):
    _assert_float32(log32.t, log32.u, log32.y, log32.x, log32.qdda, log32.tcp)
    # The states are angles ~1 rad and their rates; RK4 with float32 adds ~eps of each per
    # step, a random walk of ~sqrt(N) eps ~ 2e-6 relative after the N ~ 360 steps, which the
    # stable closed loop does not amplify: angles (up to ~1.7 rad) and the TCP (m, links
    # ~1 m) within 1e-5.
    x32, x64 = np.asarray(log32.x, np.float64), np.asarray(log64.x)
    np.testing.assert_allclose(x32[:, :4], x64[:, :4], atol=1e-5)
    _close(log32.tcp, log64.tcp, atol=1e-5)
    # Rates and accelerations are derivatives: the stiff gear spring (its frequency w ~ 1e2
    # rad/s) multiplies angle errors by w for a rate and w^2 for an acceleration; the torque
    # is the controller's high-gain reaction to those errors.  Each within 1e-3 of its scale.
    for name, a32, a64 in (
        ("rates", x32[:, 4:], x64[:, 4:]),
        ("qdda", log32.qdda, log64.qdda),
        ("u", log32.u, log64.u),
        ("y_acc", np.asarray(log32.y)[:, 2:], np.asarray(log64.y)[:, 2:]),
    ):
        a32, a64 = np.asarray(a32, np.float64), np.asarray(a64)
        err = np.abs(a32 - a64).max() / np.abs(a64).max()
        assert err < 1e-3, (name, err)


def test_simulate_float32_default_gains(sim64):
    s, traj = _scenario()
    log32 = jf.sim.simulate(_f32(s), _f32(traj), jax.random.PRNGKey(0))
    _assert_sim_close(log32, sim64)


def test_simulate_float32_with_float32_gains(sim64):
    s, traj = _scenario()
    s32 = _f32(s)
    gains = _f32(jf.sim.default_gains(s32.nominal))
    log32 = jf.sim.simulate(s32, _f32(traj), jax.random.PRNGKey(0), gains=gains)
    _assert_sim_close(log32, sim64)
