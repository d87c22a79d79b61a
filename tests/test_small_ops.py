"""``_xla.fusible``: a plain ``jnp`` function's small products, solves and constant scatters
rewritten elementwise give the original's values and derivatives, and a plain model's filter
with them matches the filter with the fast path off (its one-kernel form is counted in
``tests/test_fast_path.py``)."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf
from jaxfusion import _xla
from jaxfusion._xla import _small_ops

REWRITTEN = {"dot_general", "custom_linear_solve", "lu", "scatter", "scatter-add"}


def _primitives(jaxpr, found=None) -> set:
    found = set() if found is None else found
    for eqn in jaxpr.eqns:
        found.add(eqn.primitive.name)
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else [p]:
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    _primitives(sub, found)
    return found


A3 = np.array([[0.0, 2.0, 1.0], [1.0, 0.0, 3.0], [4.0, 1.0, 0.5]])  # a zero pivot: needs a swap
B3 = np.array([1.0, -2.0, 0.5])

CASES = {
    "solve (pivoting)": lambda A, b: jnp.linalg.solve(A, b),
    "solve, matrix right-hand side": lambda A, b: jnp.linalg.solve(A, jnp.outer(b, b[:2])),
    "inv": lambda A, b: jnp.linalg.inv(A),
    "matrix @ matrix": lambda A, b: A @ A.T,
    "matrix @ vector": lambda A, b: A @ b,
    "vector @ matrix": lambda A, b: b @ A,
    "vector . vector": lambda A, b: jnp.dot(b, b),
    "transposed operands": lambda A, b: jnp.einsum("ji,jk->ik", A, A),
    "at[slices].set / add": lambda A, b: jnp.zeros((5, 4)).at[1:4, 0:3].set(A).at[0, 1:4].add(b),
    "at[int].set": lambda A, b: jnp.zeros((4, 3)).at[2].set(b),
    "rows built from entries": lambda A, b: jnp.array([[b[0], b[1]], [b[2], A[0, 1]]]) @ b[:2],
    "nested jit": lambda A, b: jax.jit(lambda M: jnp.linalg.solve(M, b) @ M)(A),
}


@pytest.mark.parametrize("name", list(CASES))
def test_rewritten_function_equals_the_original_with_its_derivatives(name):
    fn = CASES[name]
    fused = _xla.fusible(fn)
    assert not REWRITTEN & _primitives(jax.make_jaxpr(fused)(A3, B3).jaxpr)
    np.testing.assert_allclose(jax.jit(fused)(A3, B3), fn(A3, B3), rtol=1e-13, atol=1e-13)
    w = np.random.default_rng(0).normal(size=np.shape(fn(A3, B3)))
    loss = lambda g: lambda A, b: jnp.sum(w * g(A, b))  # noqa: E731
    for got, want in zip(
        jax.jit(jax.grad(loss(fused), argnums=(0, 1)))(A3, B3),
        jax.grad(loss(fn), argnums=(0, 1))(A3, B3),
        strict=True,
    ):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # Forward over the rewrite, as the filters' Jacobians do.
    np.testing.assert_allclose(
        jax.jacfwd(fused, argnums=1)(A3, B3), jax.jacfwd(fn, argnums=1)(A3, B3), atol=1e-12
    )


def test_what_is_beyond_the_bounds_is_left_as_written():
    big = np.eye(20) + 0.01 * np.arange(400.0).reshape(20, 20)

    def fn(M, i):
        x = jnp.linalg.solve(M, M[:, 0])  # 20 unknowns: over MAX_UNKNOWNS
        return (M @ x).at[i].set(1.0)  # a scatter at a traced index

    fused = _xla.fusible(fn)
    prims = _primitives(jax.make_jaxpr(fused)(big, 3).jaxpr)
    assert {"dot_general", "custom_linear_solve", "scatter"} <= prims
    np.testing.assert_allclose(jax.jit(fused)(big, 3), fn(big, 3), rtol=1e-12)


def test_with_the_fast_path_off_the_function_is_the_original(monkeypatch):
    monkeypatch.setenv(_xla.ENV_VAR, "0")
    assert "dot_general" in _primitives(jax.make_jaxpr(_xla.fusible(CASES["inv"]))(A3, B3).jaxpr)


def test_a_failed_rewrite_warns_once_and_runs_the_original(monkeypatch):
    def broken(*args):
        raise NotImplementedError("an equation this jax spells differently")

    monkeypatch.setattr(_small_ops, "_eval", broken)
    monkeypatch.setattr(_small_ops, "_warned", False)
    with pytest.warns(_xla.FastPathWarning, match="runs as written"):
        out = _xla.fusible(CASES["inv"])(A3, B3)
    np.testing.assert_allclose(out, np.linalg.inv(A3), rtol=1e-12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _xla.fusible(CASES["inv"])(A3, B3)  # once per process


# ---------------------------------------------------------------------------------------
# A plain two-link arm: mass-matrix solve, rotation product, noise map by .at[].set(inv)
# ---------------------------------------------------------------------------------------
class PlainArm(eqx.Module):
    """Written as a user would: ``jnp.array`` matrices, ``solve``, ``inv``, ``@``, ``.at``."""

    k: jax.Array  # joint stiffnesses (2,)
    dt: float = eqx.field(static=True, default=0.01)

    def mass(self, q):
        c = jnp.cos(q[1])
        return jnp.array([[3.0 + 2.0 * c, 1.0 + c], [1.0 + c, 1.0]])

    def f(self, x, u):
        q, qd = x[:2], x[2:]
        qdd = jnp.linalg.solve(self.mass(q), u - self.k * q - 0.5 * qd)
        return x + self.dt * jnp.concatenate([qd, qdd])

    def h(self, x, u):
        c, s = jnp.cos(x[0] + x[1]), jnp.sin(x[0] + x[1])
        return jnp.concatenate([x[:2], jnp.array([[c, -s], [s, c]]) @ x[2:]])

    def G(self, x):
        return jnp.zeros((4, 2)).at[2:4, :].set(self.dt * jnp.linalg.inv(self.mass(x[:2])))


def _arm_problem():
    def build(k, Q):
        arm = PlainArm(k)
        return jf.NonlinearGaussianSSM(
            arm.f, arm.h, Q, 1e-4 * jnp.eye(4), jnp.array([0.1, -0.2, 0.0, 0.0]),
            1e-2 * jnp.eye(4), G=arm.G,
        )  # fmt: skip

    N = 60
    t = np.arange(N) * 0.01
    us = jnp.asarray(np.stack([np.sin(3 * t), np.cos(2 * t)], axis=1))
    ys = 0.05 * jnp.asarray(np.random.default_rng(1).normal(size=(N, 4)))
    ys = ys.at[5, 2].set(jnp.nan)
    return build, jnp.array([4.0, 2.0]), 0.1 * jnp.eye(2), ys, us


def test_plain_model_filter_and_its_gradient_equal_the_fast_path_off(monkeypatch):
    build, k, Q, ys, us = _arm_problem()

    def loglik(k, Q):
        return jf.ekf(build(k, Q), ys, us).log_likelihood

    def run():
        sr = jax.jit(lambda k, Q: jf.eks(build(k, Q), ys, us))(k, Q)
        return sr, jax.jit(jax.grad(loglik, argnums=(0, 1)))(k, Q)

    on = run()
    monkeypatch.setenv(_xla.ENV_VAR, "0")
    off = run()
    for a, b in zip(jax.tree_util.tree_leaves(on), jax.tree_util.tree_leaves(off), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * float(np.abs(b).max()))
