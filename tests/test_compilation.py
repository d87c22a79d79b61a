"""``jaxfusion._vectorised``, ``jaxfusion._batching``, ``jaxfusion._xla``: ``materialise``
and ``sincos`` are exact identities / ``sin, cos``
for values and derivatives (forward, reverse, second order, under ``vmap`` and ``jit``), and
under ``vmap`` on a CPU ``materialise`` really reaches the compiled program (a conditional
appears; without ``vmap`` it does not); ``one_kernel`` equals its function (values, derivatives,
``vmap``) and tags only what the legacy emitter compiles (that the filters' scans really run
as one kernel: ``tests/test_fast_path.py``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfusion import _vectorised as F
from jaxfusion import _xla
from jaxfusion._batching import batch_specialised, one_at_a_time
from jaxfusion._vectorised import materialise, sincos
from jaxfusion._xla import one_kernel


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


def test_batched_sincos_evaluates_each_sine_and_cosine_once_on_cpu():
    """Routing through the conditional keyed on the angles: XLA computes the sines and cosines
    once (a predicate read from the result itself made it compute them twice)."""
    if jax.default_backend() != "cpu":
        pytest.skip("an XLA:CPU-specific form")

    def fn(a):
        s, c = sincos(a)
        return jnp.stack([s[0] * c[1], c[0] / (1 + s[1] ** 2)])

    text = jax.jit(jax.vmap(fn)).lower(jnp.ones((1000, 2))).compile().as_text()
    assert text.count(" conditional(") == 1
    assert text.count(" sine(") == 1 and text.count(" cosine(") == 1


def test_log_many_within_one_ulp_of_numpy_and_falls_back():
    """``log_many``'s vectorised float64 path (CPU, >= 64 numbers) against NumPy's ``log``:
    uniform draws on (0, 1] as Box-Muller uses them (``1 - u``), the whole normal range, the
    neighbours of 1 (where ``log x ~ x - 1``) and of the ``sqrt 2`` split, the extremes; the
    path is taken (the program splits the bits: a shift); zero, negatives, subnormals,
    infinities or NaN anywhere send the array to the library (same values as ``jnp.log``);
    its derivative is ``1 / x``; small arrays and float32 use ``jnp.log`` itself."""
    if jax.default_backend() != "cpu":
        pytest.skip("an XLA:CPU-specific form")
    rng = np.random.default_rng(1)
    x = np.concatenate(
        [
            1.0 - rng.integers(0, 2**52, 50000) * 2.0**-52,
            np.exp(rng.uniform(-708.0, 709.0, 50000)),
            1.0 + np.arange(-2000, 2000) * 2.0**-52,
            np.sqrt(2.0) * (1.0 + np.arange(-50, 50) * 2.0**-52),
            [2.0**-1022, np.finfo(np.float64).max, 0.5, 2.0, 4.0],
        ]
    )
    fn = jax.jit(F.log_many)
    assert "shift-right-logical" in fn.lower(x).compile().as_text()
    ours, ref = np.asarray(fn(x)), np.log(x)
    ulps = np.abs(ours - ref) / np.spacing(np.maximum(np.abs(ref), np.finfo(np.float64).tiny))
    assert ulps.max() <= 1.0, ulps.max()
    assert np.all(ours[x == 1.0] == 0.0)
    for bad in (0.0, -1.0, 1e-310, np.inf, np.nan):
        y = np.concatenate([x[:100], [bad]])
        np.testing.assert_array_equal(fn(y), jnp.log(y))
    g = jax.jit(jax.vmap(jax.grad(F.log_many)))(x[:200])
    np.testing.assert_allclose(g, 1.0 / x[:200], rtol=1e-15)
    small = x[:10]
    np.testing.assert_array_equal(fn(small), jnp.log(small))
    x32 = x[:100].astype(np.float32)
    np.testing.assert_array_equal(fn(x32), jnp.log(x32))


def test_sincos_polynomial_within_two_ulp_of_numpy():
    """The vectorised float64 path (many angles, CPU): against NumPy's ``sin``/``cos`` on a
    dense grid, random angles up to the limit, multiples of pi/2 and pi (where the reduced
    argument is tiny) and their neighbours; the path is taken (the compiled program rounds
    ``a 2/pi``); NaN, infinities and angles beyond the limit fall back to the library."""
    if jax.default_backend() != "cpu":
        pytest.skip("an XLA:CPU-specific form")
    rng = np.random.default_rng(0)
    k = np.arange(-20000, 20000)
    a = np.concatenate(
        [
            np.linspace(-20.0, 20.0, 100001),
            rng.uniform(-F._POLY_LIMIT, F._POLY_LIMIT, 50000),
            k * (np.pi / 2),
            np.nextafter(k * np.pi, np.inf),
            [0.0, -0.0, 1e-300, 5e-324],
        ]
    )
    fn = jax.jit(jax.vmap(sincos))
    assert "round-nearest-even(" in fn.lower(a).compile().as_text()
    s, c = (np.asarray(v) for v in fn(a))
    for ours, ref in ((s, np.sin(a)), (c, np.cos(a))):
        ulps = np.abs(ours - ref) / np.spacing(np.abs(ref))
        assert ulps.max() <= 2.0, ulps.max()
    # explicit arrays of >= 64 angles take the same path, unbatched
    np.testing.assert_array_equal(jax.jit(sincos)(a)[0], s)
    # the three parts of pi/2: 33, 33 and 53 significant bits, summing to pi/2 to ~1e-37
    from decimal import Decimal, getcontext

    getcontext().prec = 60
    pi = Decimal("3.14159265358979323846264338327950288419716939937510582097494459")
    assert abs(sum(Decimal(p) for p in F._PIO2_PARTS) - pi / 2) < Decimal("1e-36")
    for part in F._PIO2_PARTS[:2]:
        m, _ = np.frexp(part)
        assert float(m * 2.0**33).is_integer()
    # outside the polynomial's domain: the library values, NaN and infinities included
    b = np.concatenate([[2e5, -1e7, np.nan, np.inf, -np.inf], np.linspace(-1, 1, 100)])
    sb, cb = fn(b)
    np.testing.assert_array_equal(np.asarray(sb), np.asarray(jnp.sin(b)))
    np.testing.assert_array_equal(np.asarray(cb), np.asarray(jnp.cos(b)))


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


# ---------------------------------------------------------------------------------------
# one_kernel
# ---------------------------------------------------------------------------------------
_ON = jax.default_backend() == "cpu" and _xla.fast_path_enabled()


def _tagged(fn, *args) -> bool:
    """Whether ``fn``'s compiled program carries the one-kernel tag (ours, or the one XLA puts
    on its own small loops); whether it really runs as one kernel: tests/test_fast_path.py."""
    text = jax.jit(fn).lower(*args).compile().as_text()
    return 'xla_cpu_small_call="true"' in text


def _elementwise_scan(x0, xs, scale):
    """A recursion of elementwise operations only (what the legacy emitter compiles)."""

    def step(c, x):
        c = jnp.tanh(c * scale + x) + 0.1 * jnp.sin(c)
        return c, c**2

    return jax.lax.scan(step, x0, xs)


def test_one_kernel_equals_the_function_and_is_one_call_on_cpu():
    x0, xs, scale = jnp.ones(3) * 0.3, jnp.linspace(-1, 1, 30).reshape(10, 3), jnp.array(0.7)
    fused = one_kernel(_elementwise_scan)
    got, ref = jax.jit(fused)(x0, xs, scale), jax.jit(_elementwise_scan)(x0, xs, scale)
    for g, r in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref), strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-14, atol=1e-15)
    if _ON:  # (off, XLA may tag such a small loop itself: the grep cannot tell)
        assert _tagged(fused, x0, xs, scale)


def test_one_kernel_leaves_what_the_legacy_emitter_cannot_compile_an_ordinary_call():
    """Matrix products, LAPACK, sorts, scatters, rank-3 reductions and unused inputs (which
    would abort the process inside XLA if tagged) compile, untagged, to the same values."""
    A = jnp.arange(16.0).reshape(4, 4) / 10 + 4 * jnp.eye(4)
    cases = [
        (lambda a: a @ a, (A,)),
        (lambda a: jnp.linalg.cholesky(a @ a.T), (A,)),
        (lambda a: jnp.sort(a.ravel()), (A,)),
        (lambda a: jnp.zeros(5).at[jnp.array([1, 1, 3])].add(a[0, :3]), (A,)),
        (lambda a: jnp.broadcast_to(a, (3, 4, 4)).sum((1, 2)), (A,)),
    ]
    for fn, args in cases:
        np.testing.assert_allclose(jax.jit(one_kernel(fn))(*args), jax.jit(fn)(*args), rtol=1e-13)
        assert not _tagged(one_kernel(fn), *args)
    # An unused input is dropped before the call (tagged, and no abort).
    unused = one_kernel(lambda x, y: jax.lax.scan(lambda c, r: (c + r, c), x[0], x))
    np.testing.assert_allclose(jax.jit(unused)(A, A[0])[0], A[0] + A.sum(0), rtol=1e-14)
    if _ON:
        assert _tagged(unused, A, A[0])


def _weighted_row_sums(x, w):
    """A scan whose step reduces an ``(n, 6)`` array over its rows (a particle filter's mean)."""

    def step(c, s):
        m = jnp.sum(jnp.exp(w * s)[:, None] * x, axis=0)
        return c + m, m

    return jax.lax.scan(step, jnp.zeros(x.shape[1]), jnp.linspace(0, 1, 5))


def test_one_kernel_leaves_large_reductions_to_xla():
    """A reduction of >= 4096 entries, which XLA:CPU gives to a YNNPACK fusion that the legacy
    emitter cannot compile (tagged, the call failed: "Fusion kind not implemented on CPU"),
    stays an ordinary call with the same values; a small one is tagged."""
    for n, tagged in ((100, True), (1000, False)):
        x, w = jnp.linspace(0, 1, n * 6).reshape(n, 6), jnp.linspace(-1, 1, n)
        fused = one_kernel(_weighted_row_sums)
        got, ref = jax.jit(fused)(x, w), jax.jit(_weighted_row_sums)(x, w)
        np.testing.assert_allclose(got[1], ref[1], rtol=1e-13)
        if _ON:
            assert _tagged(fused, x, w) == tagged


def test_one_kernel_under_grad_vmap_and_with_closed_over_tracers():
    xs = jnp.linspace(-1, 1, 30).reshape(10, 3)

    def loss(scale, x0, fn):
        # ``scale`` reaches the body through a closure (a tracer of the outer transformation)
        inner = lambda x0, xs: fn(x0, xs, scale)
        final, ys = inner(x0, xs)
        return jnp.sum(final) + jnp.sum(ys)

    fused = one_kernel(lambda x0, xs, s: _elementwise_scan(x0, xs, s))
    x0, scale = jnp.ones(3) * 0.3, jnp.array(0.7)
    for transform in (jax.grad, lambda f: jax.jacfwd(f, argnums=(0, 1))):
        got = jax.jit(transform(lambda s, x: loss(s, x, fused)))(scale, x0)
        ref = jax.jit(transform(lambda s, x: loss(s, x, _elementwise_scan)))(scale, x0)
        for g, r in zip(
            jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref), strict=True
        ):
            np.testing.assert_allclose(g, r, rtol=1e-12, atol=1e-14)
    scales = jnp.linspace(0.1, 0.9, 5)
    got = jax.jit(jax.vmap(lambda s: loss(s, x0, fused)))(scales)
    ref = jax.vmap(lambda s: loss(s, x0, _elementwise_scan))(scales)
    np.testing.assert_allclose(got, ref, rtol=1e-13)


def test_batch_specialised_runs_each_implementation_where_it_should():
    # Two deliberately different implementations reveal which one ran.
    fn = batch_specialised(lambda x, a: (x * a + 1.0,), lambda x, a: (x * a + 2.0,))
    x, a = jnp.arange(3.0), jnp.asarray(2.0)
    np.testing.assert_allclose(fn(x, a)[0], x * 2 + 1)
    np.testing.assert_allclose(jax.jit(fn)(x, a)[0], x * 2 + 1)
    np.testing.assert_allclose(jax.vmap(fn, (0, None))(jnp.stack([x, x]), a)[0][1], x * 2 + 2)
    np.testing.assert_allclose(jax.vmap(fn, (None, 0))(x, jnp.ones(2))[0][0], x + 2)
    # derivatives are the batched implementation's (equal here: the offsets are constants)
    np.testing.assert_allclose(jax.grad(lambda a: fn(x, a)[0].sum())(a), x.sum())
    np.testing.assert_allclose(jax.jacfwd(lambda x: fn(x, a)[0])(x), 2 * np.eye(3))


def test_one_at_a_time_loops_over_the_batch_with_the_same_values():
    def fn(tree, a):  # pytrees in and out, a closed-over constant
        x, extra = tree["x"], tree["extra"]
        return {"y": jnp.sin(x) * a + jnp.sum(extra), "z": (x * a).sum()}

    wrapped = one_at_a_time(fn)
    xs = jnp.linspace(-1.0, 2.0, 12).reshape(3, 4)
    extra = jnp.arange(2.0)
    a = jnp.asarray(1.5)
    tree = {"x": xs, "extra": extra}
    want = jax.vmap(fn, in_axes=({"x": 0, "extra": None}, None))(tree, a)
    got = jax.vmap(wrapped, in_axes=({"x": 0, "extra": None}, None))(tree, a)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-14)
    # one instance: fn itself; a batched scalar argument; nested vmap
    np.testing.assert_allclose(wrapped({"x": xs[0], "extra": extra}, a)["z"], want["z"][0])
    got = jax.vmap(wrapped, in_axes=(None, 0))({"x": xs[0], "extra": extra}, jnp.arange(3.0))
    np.testing.assert_allclose(got["z"], xs[0].sum() * jnp.arange(3.0), rtol=1e-14)
    nested = jax.vmap(jax.vmap(wrapped, in_axes=({"x": 0, "extra": None}, None)), in_axes=(0, None))
    tree2 = {"x": jnp.stack([xs, 2 * xs]), "extra": jnp.stack([extra, extra])}
    got = nested(tree2, a)
    np.testing.assert_allclose(got["y"][1], jnp.sin(2 * xs) * a + 1.0, rtol=1e-14)
    # derivatives (forward and reverse, also under vmap) are fn's
    g = jax.grad(lambda a: wrapped({"x": xs[0], "extra": extra}, a)["z"])(a)
    np.testing.assert_allclose(g, xs[0].sum(), rtol=1e-14)
    gb = jax.vmap(jax.grad(lambda x: wrapped({"x": x, "extra": extra}, a)["y"].sum()))(xs)
    np.testing.assert_allclose(gb, jnp.cos(xs) * a, rtol=1e-14)
    # on CPU the batch is a loop (lax.map) over the unbatched program; plain vmap has none
    text = jax.jit(jax.vmap(wrapped, in_axes=({"x": 0, "extra": None}, None))).lower(tree, a)
    plain = jax.jit(jax.vmap(fn, in_axes=({"x": 0, "extra": None}, None))).lower(tree, a)
    if jax.default_backend() == "cpu":
        assert "stablehlo.while" in text.as_text()
    assert "stablehlo.while" not in plain.as_text()


# ---------------------------------------------------------------------------------------
# jaxfusion._linalg: the elementwise forms against NumPy
# ---------------------------------------------------------------------------------------
def test_small_matmul_forms_equal_numpy_and_the_tall_form_stays_elementwise():
    from jaxfusion._linalg import small_matmul

    rng = np.random.default_rng(0)
    A, B, v = rng.normal(size=(300, 6)), rng.normal(size=(6, 4)), rng.normal(size=6)
    for max_size in (512, None):
        np.testing.assert_allclose(small_matmul(A[:8], B, max_size=max_size), A[:8] @ B, 1e-14)
    np.testing.assert_allclose(small_matmul(A, B, max_size=None), A @ B, rtol=1e-13)
    np.testing.assert_allclose(small_matmul(A[:4], v), A[:4] @ v, rtol=1e-13)
    # the tall form: no dot, also under vmap (the particle filter's one-kernel scan)
    As = jnp.asarray(np.stack([A, 2 * A]))
    fn = jax.vmap(lambda A: small_matmul(A, jnp.asarray(B), max_size=None))
    assert "dot_general" not in str(jax.make_jaxpr(fn)(As))
    np.testing.assert_allclose(fn(As)[1], 2 * A @ B, rtol=1e-13)
    # the default form above its bound is a plain product
    assert "dot_general" in str(jax.make_jaxpr(small_matmul)(jnp.asarray(A), jnp.asarray(B)))


def test_unrolled_cholesky_on_entry_lists_and_solve2_equal_numpy():
    from jaxfusion._linalg import backward_rows, cholesky_entries, forward_rows, solve2

    rng = np.random.default_rng(1)
    n, batch = 5, 7
    M = rng.normal(size=(batch, n, n))
    S = M @ np.swapaxes(M, 1, 2) + n * np.eye(n)
    b = rng.normal(size=(batch, n))
    entries = [[jnp.asarray(S[:, i, j]) for j in range(n)] for i in range(n)]  # batch-last
    L, inv_d, log_d = cholesky_entries(entries)
    x = backward_rows(L, inv_d, forward_rows(L, inv_d, [jnp.asarray(b[:, i]) for i in range(n)]))
    np.testing.assert_allclose(np.stack(x, -1), np.linalg.solve(S, b[..., None])[..., 0], 1e-12)
    Lref = np.linalg.cholesky(S)
    for i in range(n):
        for j in range(i + 1):
            np.testing.assert_allclose(L[i][j], Lref[:, i, j], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(sum(log_d), np.linalg.slogdet(S)[1], rtol=1e-12)
    M2, b2 = rng.normal(size=(2, 2)), rng.normal(size=2)
    np.testing.assert_allclose(solve2(jnp.asarray(M2), jnp.asarray(b2)), np.linalg.solve(M2, b2))
