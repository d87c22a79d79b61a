"""jaxfusion._platform: one computation in two forms, the platform's chosen."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxfusion._platform import _cpu_only, by_platform


def test_by_platform_traces_one_branch_where_the_cpu_is_the_only_platform():
    """Where the CPU is alone, only the CPU form is traced (and differentiated); elsewhere
    ``platform_dependent`` carries both, and the platform's is run."""
    fn = lambda x: by_platform(x, cpu=jnp.sin, default=jnp.cos)  # noqa: E731
    text = str(jax.make_jaxpr(jax.grad(fn))(0.5))
    if _cpu_only():
        assert "sin" in text and "cos" in text  # sin, and cos its derivative
        assert "platform_index" not in text and "cond" not in text
    else:
        assert "platform_index" in text
    want = np.sin(0.5) if jax.default_backend() == "cpu" else np.cos(0.5)
    np.testing.assert_allclose(jax.jit(fn)(0.5), want, rtol=1e-12)
