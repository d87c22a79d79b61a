"""Batched small linear algebra (filters/_batched.py) against NumPy, on both code paths
(entry by entry up to 4 x 4, library calls above)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion.filters import _batched as bl


@pytest.mark.parametrize("n", [1, 3, 4, 6])
def test_mm_and_cho_solve_match_numpy(n):
    rng = np.random.default_rng(n)
    B = 7
    A = rng.standard_normal((B, n, n + 1))
    C = rng.standard_normal((B, n + 1, 2))
    np.testing.assert_allclose(bl.mm(jnp.asarray(A), jnp.asarray(C)), A @ C, rtol=1e-12)
    # a plain matrix broadcasts over the stack, on either side
    np.testing.assert_allclose(bl.mm(jnp.asarray(A[0]), jnp.asarray(C)), A[0] @ C, rtol=1e-12)
    np.testing.assert_allclose(bl.mm(jnp.asarray(A), jnp.asarray(C[0])), A @ C[0], rtol=1e-12)
    W = rng.standard_normal((B, n, n))
    S = W @ np.swapaxes(W, 1, 2) + n * np.eye(n)
    rhs = rng.standard_normal((B, n, 3))
    X = bl.cho_solve(jnp.asarray(S), jnp.asarray(rhs))
    np.testing.assert_allclose(X, np.linalg.solve(S, rhs), rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(bl.mT(jnp.asarray(A)), np.swapaxes(A, 1, 2))


def test_mm_rejects_mismatched_inner_dimension():
    with pytest.raises(ValueError, match="inner dimensions"):
        bl.mm(jnp.ones((2, 3, 4)), jnp.ones((2, 3, 4)))


def test_batched_ops_are_differentiable():
    rng = np.random.default_rng(0)
    W = jnp.asarray(rng.standard_normal((3, 2, 2)))
    b = jnp.asarray(rng.standard_normal((3, 2, 1)))
    spd = lambda W: W @ jnp.swapaxes(W, 1, 2) + 2 * jnp.eye(2)  # symmetric by construction

    g = jax.grad(lambda W: jnp.sum(bl.cho_solve(spd(W), b) ** 2))(W)
    g_ref = jax.grad(lambda W: jnp.sum(jnp.linalg.solve(spd(W), b) ** 2))(W)
    np.testing.assert_allclose(g, g_ref, rtol=1e-9)
