"""Sigma-point rules, statistical linearisation, and the sigma-point filter and smoother.

References are independent of the code under test: closed-form Gaussian moments (Isserlis,
double factorials), the Kalman filter / RTS smoother written here in NumPy, a NumPy
sigma-point filter and smoother written here from the textbook equations (Särkkä, *Bayesian
Filtering and Smoothing*, algorithms 5.x / 9.x), and central finite differences in float64.
"""

import itertools
import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.filters._sigma_rules import (
    Cubature,
    GaussHermite,
    Unscented,
    sigma_points,
    statistical_linearisation,
)

# ---------------------------------------------------------------------------------------
# Rules
# ---------------------------------------------------------------------------------------
RULES = {
    "unscented": (Unscented(), 3),
    "unscented scaled": (Unscented(alpha=0.5, beta=2.0, kappa=1.0), 3),
    "cubature": (Cubature(), 3),
    "gauss-hermite 2": (GaussHermite(2), 3),
    "gauss-hermite 3": (GaussHermite(3), 5),
    "gauss-hermite 4": (GaussHermite(4), 7),
}


def _unit_moment(k):
    """E[z_1^k_1 ... z_n^k_n] for z ~ N(0, I): product of (k_j - 1)!! (0 for an odd k_j)."""
    return math.prod(0 if kj % 2 else math.prod(range(kj - 1, 0, -2)) for kj in k)


def _exact(rule, k) -> bool:
    """Whether the rule is exact for the monomial of exponents ``k``."""
    _, degree = RULES[rule]
    if isinstance(RULES[rule][0], GaussHermite):
        return max(k) <= degree  # tensor product: exponent by exponent
    return sum(k) <= degree


@pytest.mark.parametrize("rule", list(RULES))
def test_rules_integrate_polynomials_up_to_their_degree(rule):
    r, degree = RULES[rule]
    n = 3
    xi, wm, _ = r.unit_points(n)
    exact_seen = inexact_seen = 0
    for k in itertools.product(range(degree + 2), repeat=n):
        if sum(k) > degree + 1 and not isinstance(r, GaussHermite):
            continue
        est = float(wm @ np.prod(xi ** np.array(k)[None, :], axis=1))
        if _exact(rule, k):
            np.testing.assert_allclose(est, _unit_moment(k), atol=1e-10, err_msg=str(k))
            exact_seen += 1
        elif abs(est - _unit_moment(k)) > 1e-6:
            inexact_seen += 1
    # The degree is sharp: some monomial one degree higher is not integrated exactly.
    assert exact_seen > 10 and inexact_seen > 0


@pytest.mark.parametrize("rule", list(RULES))
def test_sigma_points_give_the_third_moments_of_a_general_gaussian(rule):
    r, _ = RULES[rule]
    rng = np.random.default_rng(0)
    n = 3
    m = rng.normal(size=n)
    B = rng.normal(size=(n, n))
    P = B @ B.T + 0.5 * np.eye(n)
    X, wm, wc = (np.asarray(a) for a in sigma_points(r, jnp.asarray(m), jnp.asarray(P)))
    assert X.dtype == wm.dtype == wc.dtype == np.float64
    np.testing.assert_allclose(wm @ X, m, atol=1e-12)
    np.testing.assert_allclose(((X - m) * wc[:, None]).T @ (X - m), P, atol=1e-12)
    # Isserlis: E[x_i x_j x_k] = m_i m_j m_k + m_i P_jk + m_j P_ik + m_k P_ij.
    third = np.einsum("p,pi,pj,pk->ijk", wm, X, X, X)
    ref = (
        np.einsum("i,j,k->ijk", m, m, m)
        + np.einsum("i,jk->ijk", m, P)
        + np.einsum("j,ik->ijk", m, P)
        + np.einsum("k,ij->ijk", m, P)
    )
    np.testing.assert_allclose(third, ref, atol=1e-10)


def test_statistical_linearisation_of_an_affine_map_is_exact_and_of_a_quadratic_closed_form():
    rng = np.random.default_rng(1)
    n = 3
    m = rng.normal(size=n)
    B = rng.normal(size=(n, n))
    P = B @ B.T + 0.5 * np.eye(n)
    A0 = rng.normal(size=(2, n))
    b0 = rng.normal(size=2)
    for rule in (Unscented(), Cubature(), GaussHermite(3)):
        A, b, Om = statistical_linearisation(lambda x, u: A0 @ x + b0, m, P, rule)
        np.testing.assert_allclose(A, A0, atol=1e-12)
        np.testing.assert_allclose(b, b0, atol=1e-12)
        np.testing.assert_allclose(Om, 0, atol=1e-12)
    # y = x_0^2 under N(m, P): Cov(x, y) = 2 m_0 P[:, 0], so A = 2 m_0 e_0^T; Var y = 4 m_0^2
    # P_00 + 2 P_00^2, so Omega = 2 P_00^2; b = E[y] - A m = P_00 + m_0^2 - 2 m_0^2.  Every
    # rule here is exact to degree 3 (Cov(x, y) and E[y]); the variance needs degree 4,
    # which Gauss-Hermite of order 3 integrates.
    A, b, Om = statistical_linearisation(lambda x, u: x[:1] ** 2, m, P, GaussHermite(3))
    np.testing.assert_allclose(A, 2 * m[0] * np.eye(n)[:1], atol=1e-12)
    np.testing.assert_allclose(b, [P[0, 0] - m[0] ** 2], atol=1e-12)
    np.testing.assert_allclose(Om, [[2 * P[0, 0] ** 2]], atol=1e-12)


@pytest.mark.parametrize(
    ("make", "arg"),
    [
        (lambda: Unscented(alpha=0.0), "alpha"),
        (lambda: Unscented(alpha=-1.0), "alpha"),
        (lambda: Unscented(alpha="big"), "alpha"),
        (lambda: GaussHermite(0), "order"),
        (lambda: GaussHermite(2.5), "order"),
        (lambda: GaussHermite(True), "order"),
    ],
)
def test_bad_rule_arguments_raise(make, arg):
    with pytest.raises(ValueError, match=arg):
        make()


def test_rules_whose_weights_give_an_indefinite_covariance_raise():
    m, P = jnp.zeros(4), jnp.eye(4)
    # kappa = 3 - n < 0 with beta = 0: negative central weights, and the estimate of the
    # variance of |x|^2 from these points is negative.
    xi, wm, wc = Unscented().unit_points(4)
    y = (xi**2).sum(axis=1)
    assert wc @ (y - wm @ y) ** 2 < 0
    with pytest.raises(ValueError, match="kappa"):
        sigma_points(Unscented(), m, P)
    with pytest.raises(ValueError, match="kappa"):
        sigma_points(Unscented(kappa=-4.0), m, P)  # n + kappa = 0: no points
    sigma_points(Unscented(beta=2.0), m, P)  # the same kappa with beta = 2 is valid
    sigma_points(Unscented(), m[:3], P[:3, :3])  # and kappa = 3 - n = 0 for n = 3
    with pytest.raises(ValueError, match="rule"):
        sigma_points(GaussHermite(1), m, P)  # the mean alone: no covariance
    with pytest.raises(ValueError, match="rule"):
        sigma_points("unscented", m, P)
