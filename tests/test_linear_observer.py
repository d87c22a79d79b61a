"""Linear observer (OBS6): pole placement against the requested spectrum and scipy; runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxfusion.filters import (
    LinearObserver,
    default_poles,
    design_observer,
    linear_observer,
    observer_init,
    observer_step,
    place_poles,
)
from jaxfusion.filters._pole_placement import observable_dimension
from jaxfusion.ssm import zoh


def _random_case(rng, n, m, n_pairs):
    A = rng.normal(size=(n, n))
    C = rng.normal(size=(m, n))
    # distinct poles inside the unit disc, real parts well separated for a sorted compare
    re = rng.permutation(np.linspace(-0.85, 0.85, n))
    pairs = [re[i] + 1j * rng.uniform(0.1, 0.45) for i in range(n_pairs)]
    poles = np.array(
        pairs + [np.conj(p) for p in pairs] + list(re[n_pairs : n - n_pairs]), dtype=complex
    )
    return A, C, poles


def _assert_spectrum(M, poles, tol=1e-8):
    ev = np.sort_complex(np.linalg.eigvals(M))
    np.testing.assert_allclose(ev, np.sort_complex(np.asarray(poles, complex)), atol=tol)


@pytest.mark.parametrize("seed", range(6))
def test_place_poles_exact_multi_output_complex(seed):
    rng = np.random.default_rng(seed)
    n = 3 + seed % 4  # 3..6 states
    m = 2 + seed % 2  # 2..3 outputs
    A, C, poles = _random_case(rng, n, m, n_pairs=1 + seed % 2)
    L = place_poles(A, C, poles)
    assert L.shape == (n, m) and L.dtype == np.float64
    _assert_spectrum(A - L @ C, poles, 1e-8)
    # scipy (KNV0/YT on the dual) reaches the same spectrum; our eigenvector matrix is as
    # well conditioned (within a factor 10) -- the robustness the KNV choice is for.
    Ls = scipy.signal.place_poles(A.T, C.T, poles).gain_matrix.T
    _assert_spectrum(A - Ls @ C, poles, 1e-8)
    cond = np.linalg.cond(np.linalg.eig(A - L @ C)[1])
    cond_s = np.linalg.cond(np.linalg.eig(A - Ls @ C)[1])
    assert cond < 10 * cond_s, (cond, cond_s)


@pytest.mark.parametrize("seed", range(3))
def test_place_poles_single_output_equals_scipy(seed):
    # One output: the gain is unique, so it must equal scipy's.
    rng = np.random.default_rng(10 + seed)
    A, C, poles = _random_case(rng, 4, 1, n_pairs=1)
    L = place_poles(A, C, poles)
    Ls = scipy.signal.place_poles(A.T, C.T, poles).gain_matrix.T
    np.testing.assert_allclose(L, Ls, rtol=1e-8, atol=1e-10)
    _assert_spectrum(A - L @ C, poles)


def test_place_poles_repeated_and_redundant():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    C1 = rng.normal(size=(1, 4))
    # deadbeat on one output (multiplicity 4 > 1 output: Ackermann fallback); eigenvalues of
    # a Jordan block are ill-conditioned, so compare the characteristic polynomial.
    L = place_poles(A, C1, np.zeros(4))
    np.testing.assert_allclose(np.poly(A - L @ C1), [1, 0, 0, 0, 0], atol=1e-10)
    C2 = rng.normal(size=(2, 4))
    L = place_poles(A, C2, [0.5, 0.5, 0.2, 0.2])  # double poles with 2 outputs: KNV
    _assert_spectrum(A - L @ C2, [0.5, 0.5, 0.2, 0.2], 1e-8)
    L = place_poles(A, C2, [0.5, 0.5, 0.5, 0.2])  # triple pole, 2 outputs: fallback
    np.testing.assert_allclose(np.poly(A - L @ C2), np.poly([0.5, 0.5, 0.5, 0.2]), atol=1e-10)
    # a redundant (duplicated) output row changes nothing
    C3 = np.vstack([C2, C2[:1]])
    L = place_poles(A, C3, [0.1, -0.2, 0.3 + 0.2j, 0.3 - 0.2j])
    _assert_spectrum(A - L @ C3, [0.1, -0.2, 0.3 + 0.2j, 0.3 - 0.2j])


def test_fast_sampled_chain_is_observable():
    # Triple integrator at Ts = 0.5 ms: the explicit observability matrix has singular values
    # ~ Ts^2 relative, the staircase test still sees rank 3, and the poles are placed.
    T = 5e-4
    F = np.array([[1, T, T * T / 2], [0, 1, T], [0, 0, 1]])
    C = np.array([[1.0, 0, 0]])
    assert observable_dimension(F, C) == 3
    poles = [0.99, 0.98, 0.97]
    L = place_poles(F, C, poles)
    _assert_spectrum(F - L @ C, poles, 1e-8)


def test_place_poles_errors():
    A = np.diag([0.5, 0.7, 0.9])
    C = np.array([[1.0, 1.0, 0.0]])  # third state invisible
    with pytest.raises(ValueError, match="not observable"):
        place_poles(A, C, [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="not observable"):
        place_poles(np.eye(2), np.array([[1.0, 0.0]]), [0.1, 0.2])  # repeated mode, 1 output
    C = np.array([[1.0, 1.0, 1.0]])
    assert observable_dimension(A, C) == 3
    with pytest.raises(ValueError, match="poles"):
        place_poles(A, C, [0.1, 0.2])
    with pytest.raises(ValueError, match="poles"):
        place_poles(A, C, [0.1, 0.2 + 0.1j, 0.2 + 0.1j])  # not a conjugate pair
    with pytest.raises(ValueError, match="poles"):
        place_poles(A, C, [0.1, 0.2, np.nan])
    with pytest.raises(ValueError, match="C"):
        place_poles(A, np.ones((1, 2)), [0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="A"):
        place_poles(np.ones((3, 2)), C, [0.1, 0.2, 0.3])


def _flexible_plant(Ts=5e-4):
    """Two masses and a lightly damped spring (4 states), motor position measured."""
    k, d, Jm, Ja = 1e4, 2.0, 1.0, 2.0
    Ac = np.array(
        [
            [0, 0, 1, 0],
            [0, 0, 0, 1],
            [-k / Jm, k / Jm, -d / Jm, d / Jm],
            [k / Ja, -k / Ja, d / Ja, -d / Ja],
        ]
    )
    Bc = np.array([[0.0], [0.0], [1 / Jm], [0.0]])
    F, Bu = (np.asarray(a) for a in zoh(jnp.asarray(Ac), jnp.asarray(Bc), Ts))
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])  # motor angle and speed
    return F, Bu, C


def test_default_poles():
    Ts = 5e-4
    F, _, _ = _flexible_plant(Ts)
    z = np.linalg.eigvals(F)
    p = default_poles(F, Ts)
    assert p.shape == (4,)
    assert np.all(np.abs(p) < 1)  # stable, although the plant has a double integrator
    # conjugate pairs exact, poles distinct, faster than every plant mode
    np.testing.assert_array_equal(np.sort_complex(p), np.sort_complex(np.conj(p)))
    assert np.min(np.abs(p[:, None] - p[None, :]) + np.eye(4)) > 1e-6
    assert np.abs(p).max() <= np.abs(z).min() + 1e-12
    # the resonance gets damping >= 0.7
    s = np.log(p[np.abs(p.imag) > 0]) / Ts
    assert np.all(-s.real / np.abs(s) >= 0.7 - 1e-9)
    with pytest.raises(ValueError, match="speed"):
        default_poles(F, Ts, speed=0)
    with pytest.raises(ValueError, match="Ts"):
        default_poles(F, -1.0)


@pytest.mark.parametrize("form", ["current", "predictor"])
def test_observer_error_dynamics_and_online_equals_scan(form):
    F, Bu, C = _flexible_plant()
    poles = [0.9, 0.92, 0.95 + 0.03j, 0.95 - 0.03j]
    obs = design_observer(F, Bu, C, poles, form=form, x0=np.zeros(4))
    _assert_spectrum(np.asarray(obs.error_matrix()), poles, 1e-8)
    # noise-free plant from x0 != xhat0: the error follows e_{k+1} = M e_k exactly
    rng = np.random.default_rng(0)
    N = 60
    us = rng.normal(size=(N, 1))
    x = np.array([0.01, 0.02, -0.1, 0.3])
    xs, ys = [], []
    for k in range(N):
        xs.append(x)
        ys.append(C @ x)
        x = F @ x + Bu @ us[k]
    xs, ys = np.array(xs), np.array(ys)
    est = np.asarray(linear_observer(obs, ys, us))
    assert est.shape == (N, 4)
    M = np.asarray(obs.error_matrix())
    if form == "current":
        e = (np.eye(4) - np.asarray(obs.L) @ C) @ (xs[0] - 0)  # e_{0|0}
    else:
        e = xs[0].copy()  # e_{0|-1}
    for k in range(N):
        np.testing.assert_allclose(xs[k] - est[k], e, atol=1e-9)
        e = M @ e
    # online step = scan step
    st = observer_init(obs)
    for k in range(N):
        st, xh = observer_step(obs, st, ys[k], us[k])
        np.testing.assert_allclose(xh, est[k], atol=1e-12)
    assert int(st.step) == N


def test_observer_missing_data_jit_vmap():
    F, Bu, C = _flexible_plant()
    obs = design_observer(F, Bu, C, [0.9, 0.91, 0.92, 0.93])
    ys = np.random.default_rng(1).normal(size=(10, 2))
    us = np.zeros((10, 1))
    ys_nan = ys.copy()
    ys_nan[4, 1] = np.nan
    out = np.asarray(linear_observer(obs, ys_nan, us))
    assert np.all(np.isfinite(out))
    # the missing component is the same as a zero innovation in it
    st = observer_init(obs)
    for k in range(10):
        if k == 4:
            xp = np.asarray(st.mean)
            innov = ys[4] - C @ xp
            innov[1] = 0.0
            np.testing.assert_allclose(out[4], xp + np.asarray(obs.L) @ innov, atol=1e-12)
        st, _ = observer_step(obs, st, ys_nan[k], us[k])
    batch = jax.vmap(lambda y: linear_observer(obs, y, us))(jnp.stack([ys, ys_nan]))
    np.testing.assert_allclose(batch[1], out, atol=1e-12)
    jitted = jax.jit(lambda o, y: linear_observer(o, y, us))(obs, ys)
    np.testing.assert_allclose(jitted, linear_observer(obs, ys, us), atol=1e-12)
    # us=None is a zero input
    np.testing.assert_allclose(linear_observer(obs, ys), linear_observer(obs, ys, us))


def test_observer_bad_inputs():
    F, Bu, C = _flexible_plant()
    L = np.zeros((4, 2))
    with pytest.raises(ValueError, match="form"):
        LinearObserver(F, Bu, C, L, form="kalman")
    with pytest.raises(ValueError, match="L"):
        LinearObserver(F, Bu, C, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="B"):
        LinearObserver(F, np.zeros((3, 1)), C, L)
    obs = LinearObserver(F, Bu, C, L)
    with pytest.raises(ValueError, match="ys"):
        linear_observer(obs, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="us"):
        linear_observer(obs, np.zeros((5, 2)), np.zeros((4, 1)))
    with pytest.raises(ValueError, match="obs"):
        linear_observer("obs", np.zeros((5, 2)))
    with pytest.raises(ValueError, match="F must be invertible"):
        design_observer(np.diag([1.0, 0.0]), np.zeros((2, 0)), np.eye(2), [0.1, 0.2])
    # the predictor form copes with a singular F
    obs = design_observer(
        np.diag([1.0, 0.0]), np.zeros((2, 0)), np.eye(2), [0.1, 0.2], form="predictor"
    )
    _assert_spectrum(np.asarray(obs.error_matrix()), [0.1, 0.2])
