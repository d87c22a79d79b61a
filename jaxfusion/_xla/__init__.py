"""Private and unstable: the compilation tricks that reach below JAX's public API.

Everything in jaxfusion that touches ``jax._src``, ``jaxlib.mlir`` or XLA-internal attributes
lives in this subpackage, and nothing outside it imports those.  The rest of the package uses
only :func:`one_kernel` (and the constant :data:`LARGE_REDUCTION`), which always works: where
the fast path is off it is a plain ``jax.jit`` with the same values; and :func:`fusible`,
which rewrites a plain ``jnp`` function's small products, solves and scatters so that it fits
inside such a kernel (the function itself where the fast path is off).

One place decides whether the fast path is on (:func:`fast_path_enabled`):

* the environment variable ``JAXFUSION_ONE_KERNEL=0`` turns it off (no warning: asked for);
* it is off, with one :class:`FastPathWarning`, when this jax lacks the private pieces it
  needs (an import or registration failed, or a lowering met an unexpected IR shape).

:func:`fast_path_status` says which, and why.  The test suite checks that on the jax versions
``pyproject.toml`` admits the fast path is on, by counting the kernels XLA executes per filter
step (``tests/test_fast_path.py``), and that with it off the values are the same.
"""

from ._one_kernel import LARGE_REDUCTION as LARGE_REDUCTION
from ._one_kernel import one_kernel as one_kernel
from ._small_ops import fusible as fusible
from ._switch import ENV_VAR as ENV_VAR
from ._switch import FastPathWarning as FastPathWarning
from ._switch import fast_path_enabled as fast_path_enabled
from ._switch import fast_path_status as fast_path_status
