"""The XLA:CPU fast path (``jaxfusion._xla``) is really on where it should be, and off gives
the same values.

The structural check counts what XLA:CPU executes: under ``jax.profiler`` every executed thunk
(fusion, copy, dot, ...) is one trace event, so a filter scan compiled as one kernel leaves a
few events for the whole record, while the ordinary program leaves dozens per step.  This
fails if the tagging is silently dropped (a jax release moved a private name), if XLA ignores
the attributes, or if a model stops qualifying -- none of which changes a value.
"""

import gzip
import json
import os
import pathlib
import re
import subprocess
import sys
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_small_ops import _arm_problem

import jaxfusion as jf
from jaxfusion import _xla

N = 200  # steps: the ordinary programs execute > 10 events per step, one kernel < 1


def _thunks_executed(run, hlo: str) -> int:
    """Work units XLA:CPU executes while ``run()`` runs (after a warm-up): trace events named
    after an instruction of the compiled program ``hlo`` (its optimised HLO text) -- one per
    executed thunk -- plus ``ThunkExecutor::Execute`` events, one per executed sequence of
    thunks (a loop body's iteration included), which older jaxlibs record instead."""
    names = set(re.findall(r"^\s*(?:ROOT )?%?([\w.\-]+) = ", hlo, re.M)) | {
        "ThunkExecutor::Execute"
    }
    jax.block_until_ready(run())
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(run())
        (trace,) = pathlib.Path(d).rglob("perfetto_trace.json.gz")
        events = json.loads(gzip.decompress(trace.read_bytes()))
    events = events["traceEvents"] if isinstance(events, dict) else events
    return sum(1 for e in events if e.get("ph") == "X" and e.get("name") in names)


def _events_executed(fn, *args) -> int:
    """Thunks executed by the jitted ``fn(*args)``."""
    return _thunks_executed(lambda: fn(*args), fn.lower(*args).compile().as_text())


def _per_thunk_events() -> bool:
    """Whether this jaxlib's profiler records each thunk (not only each thunk sequence): a
    scan with a matrix product (never one kernel; over XLA's own 1 KiB small-loop limit)
    executes several thunks per step."""
    A = jnp.eye(64) * 0.5
    fn = jax.jit(lambda xs: jax.lax.scan(lambda c, x: (jnp.sin(A @ c) + x, c), xs[0], xs)[1])
    return _events_executed(fn, jnp.ones((N, 64))) > 3 * N


def _programs():
    rb = jf.robot.TwoLinkFlexible()
    m1 = jf.models.nonlinear(rb, 5e-4)
    m2 = jf.models.linear_dynamics(rb, 5e-4)
    m3 = jf.models.acceleration_input(rb, 5e-4)
    m4 = jf.models.linear_acceleration_input(rb, 5e-4)
    obs = jf.filters.linear_observer_from_model(m4, 4, Ts=5e-4)
    key = jax.random.key(0)
    z = lambda m, nu: (jnp.zeros((N, m.ny)), jnp.zeros((N, nu)))  # noqa: E731
    ys1, us1 = 1e-3 * jnp.ones((N, m1.ny)), jnp.ones((N, 2))

    def loglik(m):
        return lambda Q: jf.ekf(eqx.tree_at(lambda m: m.Q, m, Q), ys1, us1).log_likelihood

    # A model written in plain jnp (solve, inv, @, .at[].set): _xla.fusible rewrites it.
    arm, k, Q, _, _ = _arm_problem()
    ys_arm, us_arm = 1e-2 * jnp.ones((N, 4)), jnp.ones((N, 2))
    arm_loglik = lambda k: jf.ekf(arm(k, Q), ys_arm, us_arm).log_likelihood  # noqa: E731

    return {
        "model 1 EKF": (jax.jit(lambda y, u: jf.ekf(m1, y, u).filtered_means), *z(m1, 2)),
        "model 1 EKS": (jax.jit(lambda y, u: jf.eks(m1, y, u).smoothed_covs), *z(m1, 2)),
        "model 2 EKF": (jax.jit(lambda y, u: jf.ekf(m2, y, u).filtered_means), *z(m2, 2)),
        "model 3 EKF": (jax.jit(lambda y, u: jf.ekf(m3, y, u).filtered_means), *z(m3, 4)),
        "linear observer": (jax.jit(lambda y, u: jf.filters.linear_observer(obs, y, u)), *z(m4, 4)),
        # Derivatives run as kernels too: the gradient's forward and backward passes, the JVP.
        "model 1 EKF gradient": (jax.jit(jax.grad(loglik(m1))), m1.Q),
        "model 1 EKF JVP": (jax.jit(lambda Q: jax.jvp(loglik(m1), (Q,), (Q,))), m1.Q),
        "plain model EKF": (jax.jit(arm_loglik), k),
        "plain model EKF gradient": (jax.jit(jax.grad(arm_loglik)), k),
        "particle filter": (
            jax.jit(lambda y, u: jf.particle_filter(m2, y, u, key, 64, proposal="bootstrap").means),
            *z(m2, 2),
        ),
    }


@pytest.fixture(scope="module")
def cpu():
    if jax.default_backend() != "cpu":
        pytest.skip("the fast path is an XLA:CPU one")


def test_fast_path_is_on_unless_switched_off():
    if os.environ.get(_xla.ENV_VAR) == "0":
        assert _xla.fast_path_status() == f"off: {_xla.ENV_VAR}=0"
        assert not _xla.fast_path_enabled()
    else:  # every jax that pyproject.toml admits must run it
        assert _xla.fast_path_status() == "on", _xla.fast_path_status()


@pytest.mark.parametrize("name", list(_programs()))
def test_scans_run_as_one_kernel_on_cpu(cpu, name):
    fn, *args = _programs()[name]
    events = _events_executed(fn, *args)
    if _xla.fast_path_enabled():
        assert events < N // 2, f"{name}: {events} thunks executed over {N} steps"
    else:  # the measurement tells the two forms apart (at least one sequence per step)
        assert events >= N, f"{name}: {events} thunks executed over {N} steps"


def _model1_record(seed):
    """Model 1 of the default robot and a small noise record for it, with the fast path on."""
    if not _xla.fast_path_enabled():
        pytest.skip("already off")
    model = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), 5e-4)
    return model, 1e-3 * jax.random.normal(jax.random.key(seed), (N, model.ny)), jnp.ones((N, 2))


def _equal_up_to_rounding(a, b):
    # Rounding only: the two programs may contract or order a few operations differently,
    # and the stiff model amplifies that to ~1e-11 of an array's scale.
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-9 * float(np.abs(b).max()))


def test_switching_the_fast_path_off_gives_the_same_values(cpu, monkeypatch):
    model, ys, us = _model1_record(1)
    on = jf.eks(model, ys, us)
    monkeypatch.setenv(_xla.ENV_VAR, "0")
    assert not _xla.fast_path_enabled()
    fn = jax.jit(lambda y, u: jf.eks(model, y, u))
    off = fn(ys, us)
    for a, b in zip(jax.tree_util.tree_leaves(on), jax.tree_util.tree_leaves(off), strict=True):
        _equal_up_to_rounding(a, b)
    assert _events_executed(jax.jit(lambda y, u: fn(y, u).smoothed_means), ys, us) >= N


def test_switching_the_fast_path_off_gives_the_same_gradient(cpu, monkeypatch):
    model, ys, us = _model1_record(2)

    def loglik(Q):
        return jf.ekf(eqx.tree_at(lambda m: m.Q, model, Q), ys, us).log_likelihood

    on = jax.jit(jax.grad(loglik))(model.Q)
    monkeypatch.setenv(_xla.ENV_VAR, "0")
    off = jax.jit(jax.grad(lambda Q: loglik(Q)))(model.Q)
    _equal_up_to_rounding(on, off)


def test_the_pinned_jax_records_every_thunk(cpu):
    pinned = (pathlib.Path(__file__).parent.parent / "constraints" / "pinned.txt").read_text()
    if f"jax=={jax.__version__}\n" not in pinned:
        pytest.skip(f"jax {jax.__version__} is not the pinned one")
    assert _per_thunk_events()


def test_online_steps_run_as_one_kernel_on_cpu(cpu):
    if not _per_thunk_events():  # one step is one sequence of thunks either way
        pytest.skip(f"jaxlib {jax.__version__}'s profiler records thunk sequences only")
    model = jf.models.nonlinear(jf.robot.TwoLinkFlexible(), 5e-4)
    m2 = jf.models.linear_dynamics(jf.robot.TwoLinkFlexible(), 5e-4)
    calls = 20
    for filt, y, u in (
        (jf.filters.ekf_online(model), np.zeros(model.ny), np.zeros(2)),
        (jf.filters.pf_online(m2, jax.random.key(0), 64), np.zeros(m2.ny), np.zeros(2)),
    ):
        filt.update(y, u)

        def run(filt=filt, y=y, u=u):
            for _ in range(calls):
                filt.update(y, u)

        events = _thunks_executed(run, filt._packed_program())
        if _xla.fast_path_enabled():
            assert events <= 5 * calls, f"{type(filt).__name__}: {events} thunks in {calls} calls"
        else:
            assert events > 10 * calls, f"{type(filt).__name__}: {events} thunks in {calls} calls"


_WITHOUT_INTERNALS = """
import sys, warnings
import jax, jax.numpy as jnp
{sabotage}
jax.config.update("jax_enable_x64", True)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import jaxfusion as jf
    from jaxfusion import _xla
    rb = jf.robot.TwoLinkFlexible()
    tcp = jf.robot.tcp(rb, jnp.array([0.3, -0.2]))          # the physics imports and runs
    model = jf.models.nonlinear(rb, 5e-4)
    ys = 1e-3 * jax.random.normal(jax.random.key(1), (50, model.ny))
    a = jf.ekf(model, ys, jnp.ones((50, 2))).filtered_means
    b = jf.eks(model, ys, jnp.ones((50, 2))).smoothed_means
print(_xla.fast_path_status())
print(sum(issubclass(w.category, _xla.FastPathWarning) for w in caught))
print(repr(float(tcp[0])), repr(float(a.sum())), repr(float(b.sum())))
"""


# As if a jax release had moved or changed what the fast path uses.  (jax itself calls
# dce_jaxpr, so the renaming is shown only to jaxfusion's import.)
_RENAMED = """
import types, jax._src.interpreters as i, jax._src.interpreters.partial_eval as pe
fake = types.ModuleType(pe.__name__)
fake.__dict__.update({k: v for k, v in vars(pe).items() if k != "dce_jaxpr"})
i.partial_eval = sys.modules[pe.__name__] = fake
import jaxfusion
i.partial_eval = sys.modules[pe.__name__] = pe
"""
_SABOTAGE = {
    "dce_jaxpr renamed": (_RENAMED, "cannot import"),
    "lowering registry changed": (
        "import equinox, optax, jax.interpreters.mlir as m; keep = m.register_lowering; "
        "m.register_lowering = None; import jaxfusion; m.register_lowering = keep",
        "cannot register",
    ),
    "unexpected lowered program": (
        "import jaxfusion._xla._one_kernel as k; k._callee = None",
        "unexpected lowered program",
    ),
}


@pytest.mark.parametrize("case", list(_SABOTAGE))
def test_without_jax_internals_the_package_imports_warns_once_and_gives_the_same_values(case):
    sabotage, reason = _SABOTAGE[case]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env.pop(_xla.ENV_VAR, None)
    out = subprocess.run(
        [sys.executable, "-c", _WITHOUT_INTERNALS.format(sabotage=sabotage)],
        capture_output=True, text=True, env=env, timeout=600, check=True,
    ).stdout.splitlines()  # fmt: skip
    assert out[0].startswith("off: ") and reason in out[0], out[0]
    assert out[1] == "1"  # one warning for two filters
    rb = jf.robot.TwoLinkFlexible()
    model = jf.models.nonlinear(rb, 5e-4)
    ys = 1e-3 * jax.random.normal(jax.random.key(1), (50, model.ny))
    a = jf.ekf(model, ys, jnp.ones((50, 2))).filtered_means
    b = jf.eks(model, ys, jnp.ones((50, 2))).smoothed_means
    tcp, sa, sb = (float(v) for v in out[2].split())
    np.testing.assert_allclose(tcp, jf.robot.tcp(rb, jnp.array([0.3, -0.2]))[0], rtol=1e-15)
    np.testing.assert_allclose(sa, a.sum(), rtol=1e-10)
    np.testing.assert_allclose(sb, b.sum(), rtol=1e-10)
