"""``jf.monte_carlo``: the runs over several devices equal a Python loop of single calls;
chunks with a remainder; pytrees in and out; two processes (``jax.distributed`` on
127.0.0.1) equal one; bad input.

The test process has one device (JAX is already running, the device count is fixed at its
start), so the multi-device checks run in a subprocess started with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxfusion as jf

# the subprocesses import the jaxfusion this process imports (a source tree or an install)
PACKAGE_PARENT = os.path.dirname(os.path.dirname(os.path.abspath(jf.__file__)))
TIMEOUT_S = 240

# The run every subprocess check maps: a random-walk record drawn from the key, filtered by
# the EKF of a constant-velocity model; a pytree out.  Written once, executed both here and in
# the subprocesses.
RUN = """
import jax, jax.numpy as jnp, numpy as np
import jaxfusion as jf

jax.config.update("jax_enable_x64", True)


def f(x, u):
    return jnp.array([[1.0, 0.1], [0.0, 1.0]]) @ x


def h(x, u):
    return x[:1]


def run(inputs):
    key, scale = inputs["key"], inputs["scale"]
    model = jf.NonlinearGaussianSSM(f, h, 0.01 * jnp.eye(2), 0.1 * jnp.eye(1), jnp.zeros(2),
                                    jnp.eye(2))
    ys = scale * jnp.cumsum(jax.random.normal(key, (40, 1)), axis=0)
    fr = jf.ekf(model, ys)
    return {"ll": fr.log_likelihood, "last": (fr.filtered_means[-1], fr.filtered_covs[-1])}


def batch(n):
    return {"key": jax.random.split(jax.random.PRNGKey(3), n),
            "scale": jnp.linspace(0.05, 0.2, n)}


def as_lists(out):
    return {"ll": np.asarray(out["ll"]).tolist(),
            "mean": np.asarray(out["last"][0]).tolist(),
            "cov": np.asarray(out["last"][1]).tolist()}
"""
_ns: dict = {}
exec(compile(RUN, "<run>", "exec"), _ns)  # noqa: S102 - the shared test function above

TWO_DEVICES = """
import json
from jax.sharding import Mesh
from jaxfusion._monte_carlo import _mapped
assert jax.device_count() == 2, jax.devices()

# a Python loop of single calls, the unbatched program
b = batch(7)
loop = [jax.jit(run)(jax.tree.map(lambda x: x[i], b)) for i in range(7)]
loop = jax.tree.map(lambda *xs: jnp.stack(xs), *loop)
whole = jf.monte_carlo(run, b)  # 7 runs on 2 devices: one padded
chunks = jf.monte_carlo(run, b, batch_size=3)  # chunks of 4 (3 rounded up): 4 + 3 (padded)

# the same programs: 4 runs per device on 2 devices against vmap of 4 on one
b8 = batch(8)
sharded = jf.monte_carlo(run, b8)
halves = [jax.jit(jax.vmap(run))(jax.tree.map(lambda x: x[s], b8)) for s in (slice(0, 4),
                                                                           slice(4, 8))]
halves = jax.tree.map(lambda *xs: jnp.concatenate(xs), *halves)
same = all(bool(jnp.array_equal(a, c)) for a, c in zip(jax.tree.leaves(sharded),
                                                       jax.tree.leaves(halves)))
mesh = Mesh(np.array(jax.devices()), ("runs",))
hlo = _mapped.lower(run, b8, mesh).compile().compiled.as_text()
collectives = sum(hlo.count(op) for op in ("all-reduce(", "all-gather(", "all-to-all(",
                                           "collective-permute("))
print(json.dumps({"loop": as_lists(loop), "whole": as_lists(whole), "chunks": as_lists(chunks),
                  "same_program_identical": same, "collectives": collectives}))
"""

# jax.distributed.initialize must run before anything starts JAX's backend, importing
# jaxfusion included (its modules hold array constants).
DISTRIBUTED = """
import sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
port, pid = sys.argv[1], int(sys.argv[2])
jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                           initialization_timeout=60)
"""

TWO_PROCESSES = """
import json
assert jax.process_count() == 2 and jax.device_count() == 2, jax.devices()
out = jf.monte_carlo(run, batch(5), batch_size=2)  # 3 chunks of 2, the last padded
print(json.dumps({"process": jax.process_index(), "out": as_lists(out)}))
jax.distributed.shutdown()
"""


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    ).strip()
    env["PYTHONPATH"] = PACKAGE_PARENT + os.pathsep + env.get("PYTHONPATH", "")
    env["JAX_PLATFORMS"] = "cpu"  # the forced host devices, also on a machine with a GPU
    return env


def _script(tmp_path, name, body, preamble=""):
    path = tmp_path / name
    path.write_text(preamble + RUN + textwrap.dedent(body))
    return str(path)


def _last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def _close(a, b, rtol=1e-10):
    for k in ("ll", "mean", "cov"):
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=rtol, atol=1e-12)


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    path = _script(tmp_path_factory.mktemp("mc"), "two_devices.py", TWO_DEVICES)
    p = subprocess.run(
        [sys.executable, path], env=_env(2), capture_output=True, text=True, timeout=TIMEOUT_S
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return _last_json(p.stdout)


def test_two_devices_equal_a_loop_of_single_calls(two_devices):
    """7 runs over 2 devices (one padded), whole and in chunks of 4 with a remainder of 3,
    against a Python loop of single jitted calls (the unbatched program)."""
    _close(two_devices["whole"], two_devices["loop"])
    _close(two_devices["chunks"], two_devices["loop"])
    assert np.shape(two_devices["whole"]["cov"]) == (7, 2, 2)


def test_two_devices_run_the_one_device_program_without_collectives(two_devices):
    """Each device runs vmap's program on its share: bit-identical to vmap over that share on
    one device, and the compiled program has no cross-device collective."""
    assert two_devices["same_program_identical"]
    assert two_devices["collectives"] == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one(tmp_path):
    """``jax.distributed`` with 2 CPU processes on 127.0.0.1 (one device each, one global
    mesh): every process gets all 5 results, equal to this one-process run."""
    path = _script(tmp_path, "two_processes.py", TWO_PROCESSES, DISTRIBUTED)
    port = str(_free_port())
    procs = [
        subprocess.Popen(
            [sys.executable, path, port, str(i)],
            env=_env(1),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=TIMEOUT_S)
            assert p.returncode == 0, err[-3000:]
            results.append(_last_json(out))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    expected = _ns["as_lists"](jf.monte_carlo(_ns["run"], _ns["batch"](5)))
    assert sorted(r["process"] for r in results) == [0, 1]
    for r in results:
        _close(r["out"], expected)


def test_one_device_pytrees_and_a_python_loop():
    """In this process (one device): a pytree of several leaves in, a tuple and a dict out, in
    chunks of 2 with a remainder; against a loop of single calls."""

    def fn(x):
        return (jnp.sum(x["a"] ** 2), {"b": x["b"] * x["c"], "n": x["n"] + 1})

    b = {"a": np.arange(15.0).reshape(5, 3), "b": np.linspace(0, 1, 5), "c": 2.0 + np.arange(5),
         "n": np.arange(5)}  # fmt: skip
    out = jf.monte_carlo(fn, b, batch_size=2)
    loop = [fn(jax.tree.map(lambda x, i=i: x[i], b)) for i in range(5)]
    loop = jax.tree.map(lambda *xs: np.stack(xs), *loop)
    assert jax.tree.structure(out) == jax.tree.structure(loop)
    for a, c in zip(jax.tree.leaves(out), jax.tree.leaves(loop), strict=True):
        assert a.shape[0] == 5
        np.testing.assert_allclose(a, c, rtol=1e-14)
    assert out[1]["n"].dtype == jnp.asarray(b["n"]).dtype


def test_typed_keys_and_no_recompilation():
    """New PRNG keys (typed) and new array values of a ``Partial`` reuse one compilation; the
    draws equal ``jax.random.normal`` per key."""
    traces = [0]

    def draw(scale, key):
        traces[0] += 1
        return scale * jax.random.normal(key, (3,))

    for seed in (0, 1):
        keys = jax.random.split(jax.random.key(seed), 4)
        scale = jnp.asarray(1.0 + seed)
        out = jf.monte_carlo(jax.tree_util.Partial(draw, scale), keys)
        want = np.stack([scale * jax.random.normal(k, (3,)) for k in keys])
        np.testing.assert_allclose(out, want, rtol=1e-14)
    assert traces[0] == 1  # the second call reused the first one's compilation


def test_bad_input():
    fn = lambda x: x
    with pytest.raises(ValueError, match="batch_size"):
        jf.monte_carlo(fn, np.ones(3), batch_size=0)
    with pytest.raises(ValueError, match="batch_size"):
        jf.monte_carlo(fn, np.ones(3), batch_size=-2)
    with pytest.raises(ValueError, match="batch_size"):
        jf.monte_carlo(fn, np.ones(3), batch_size=1.5)
    with pytest.raises(ValueError, match="batch"):
        jf.monte_carlo(fn, np.ones((0, 2)))
    with pytest.raises(ValueError, match="batch"):
        jf.monte_carlo(fn, {})
    with pytest.raises(ValueError, match="batch"):
        jf.monte_carlo(fn, {"a": np.ones(3), "b": np.ones(4)})
    with pytest.raises(ValueError, match="batch"):
        jf.monte_carlo(fn, {"a": np.ones(3), "b": 1.0})
    with pytest.raises(ValueError, match="devices"):
        jf.monte_carlo(fn, np.ones(3), devices=["cpu:0"])
    with pytest.raises(ValueError, match="devices"):
        jf.monte_carlo(fn, np.ones(3), devices=[])
    with pytest.raises(ValueError, match="devices"):
        jf.monte_carlo(fn, np.ones(3), devices=jax.device_count() + 1)
    with pytest.raises(ValueError, match="devices"):
        jf.monte_carlo(fn, np.ones(3), devices=jax.devices() * 2)
    with pytest.raises(ValueError, match="fn"):
        jf.monte_carlo("run", np.ones(3))
    with pytest.raises(ValueError, match="batch is being traced"):
        jax.jit(lambda b: jf.monte_carlo(fn, b))(np.ones(3))


def test_cli_devices_option(capsys):
    """``jaxfusion study em --devices N``: a positive count reaches the study's arguments; 0
    is refused with the command line's one-line error (exit status 2)."""
    from jaxfusion.cli import build_parser, main

    assert build_parser().parse_args(["study", "em", "--devices", "2"]).devices == 2
    assert build_parser().parse_args(["study", "em"]).devices is None
    assert main(["study", "em", "--devices", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxfusion: error: argument --devices"), err
