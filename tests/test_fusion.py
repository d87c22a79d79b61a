"""``jaxfusion._fusion``: ``materialise`` and ``sincos`` are exact identities / ``sin, cos``
for values and derivatives (forward, reverse, second order, under ``vmap`` and ``jit``), and
under ``vmap`` on a CPU ``materialise`` really reaches the compiled program (a conditional
appears; without ``vmap`` it does not)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxfusion._fusion import materialise, sincos


def test_sincos_values_and_derivatives_equal_sin_cos():
    a = jnp.linspace(-4.0, 4.0, 17)

    def ours(a):
        s, c = sincos(a)
        return s * c + s**2 - 3 * c

    def ref(a):
        return jnp.sin(a) * jnp.cos(a) + jnp.sin(a) ** 2 - 3 * jnp.cos(a)

    np.testing.assert_allclose(sincos(a)[0], jnp.sin(a), rtol=0, atol=0)
    np.testing.assert_allclose(sincos(a)[1], jnp.cos(a), rtol=0, atol=0)
    for transform in (
        lambda f: jax.vmap(jax.grad(f)),
        lambda f: jax.vmap(jax.hessian(f)),
        lambda f: jax.jit(jax.vmap(jax.jacfwd(f))),
        lambda f: jax.jit(jax.vmap(jax.jacrev(jax.jacfwd(f)))),
    ):
        np.testing.assert_allclose(transform(ours)(a), transform(ref)(a), rtol=1e-13, atol=1e-13)


def test_materialise_is_the_identity_with_identity_derivative():
    x = jnp.arange(12.0).reshape(3, 4) / 7

    def f(x):
        return jnp.sum(materialise(jnp.exp(x)) ** 2)

    def g(x):
        return jnp.sum(jnp.exp(x) ** 2)

    np.testing.assert_array_equal(materialise(x), x)
    np.testing.assert_array_equal(jax.vmap(materialise)(x), x)
    np.testing.assert_array_equal(jax.vmap(jax.vmap(materialise))(x), x)
    np.testing.assert_allclose(jax.grad(f)(x), jax.grad(g)(x), rtol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.grad(f))(x), jax.vmap(jax.grad(g))(x), rtol=1e-15)
    np.testing.assert_allclose(
        jax.jit(jax.vmap(jax.jacfwd(lambda x: materialise(jnp.sin(x)))))(x),
        jax.vmap(jax.jacfwd(jnp.sin))(x),
        rtol=1e-15,
    )
    # integers, booleans and empty arrays pass unchanged (no conditional to route them)
    for v in (jnp.arange(6).reshape(2, 3), jnp.ones((2, 3), bool), jnp.zeros((2, 0))):
        out = jax.jit(jax.vmap(materialise))(v)
        assert out.dtype == v.dtype and out.shape == v.shape
        np.testing.assert_array_equal(out, v)
    # NaN first element: the other branch, the same values
    y = x.at[0, 0].set(jnp.nan)
    np.testing.assert_array_equal(jax.jit(jax.vmap(materialise))(y), y)


def test_materialise_reaches_the_compiled_program_only_when_batched():
    x = jnp.linspace(0.0, 1.0, 8)
    # compiled: XLA keeps the conditional (it would drop one with identical branches)
    batched = jax.jit(jax.vmap(lambda v: materialise(jnp.sin(v)) * 2)).lower(x).compile()
    single = jax.jit(lambda v: materialise(jnp.sin(v)) * 2).lower(x).compile()
    if jax.default_backend() == "cpu":
        assert " conditional(" in batched.as_text()
    assert " conditional(" not in single.as_text()
