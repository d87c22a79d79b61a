"""Tests run in float64 (the library itself never flips this switch on import).

They also share one persistent compilation cache per run (a fresh temporary directory, removed
at the end): the pytest-xdist workers and the notebooks' kernels inherit it through the
environment, so a program that several processes compile (a scenario's simulator, a filter on
the same record) is compiled once.  Set ``JAX_COMPILATION_CACHE_DIR`` yourself to use another
directory (kept), or to an empty string to turn the cache off.

Scheduling over the pytest-xdist workers (``make test``: ``--dist loadgroup
--no-loadscope-reorder``): the tests of a module form one group, run by one worker (so a
module-scoped fixture is computed once), except the notebooks, one group each, and the study
modules, which join test_cli.py's group (``_WITH_THE_DEMO``); and the longest
groups are sent first, so that no long group starts last while the other worker has nothing
left to do (measured: with ``--dist loadfile`` the five notebooks, ~5-7 min together, ran
last on one worker).
"""

import atexit
import os
import shutil
import tempfile

import pytest

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the first process of the run creates it
    _cache = tempfile.mkdtemp(prefix="jaxfusion-tests-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# Compile faster: the tests are dominated by XLA compilation, most of it LLVM's optimisation
# of the generated code; the programs (HLO, after all of XLA's own passes) are the same, only
# their machine code is less optimised (measured: the observer-study module 107 -> 72 s).
# JAXFUSION_TEST_FULL_LLVM=1 keeps XLA's defaults.
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("JAXFUSION_TEST_FULL_LLVM") != "1" and _FAST_COMPILE not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FAST_COMPILE).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
if os.environ["JAX_COMPILATION_CACHE_DIR"]:  # also if a plugin imported JAX before us
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    secs = float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", secs)


# Longest first (one run on the 2-core VM, compilation included; the rest follow in collection
# order).  Matched against the test id.
_LONGEST_FIRST = (
    "test_cli.py",  # with the study modules (_WITH_THE_DEMO)
    "07_sigma_point_and_iterated.ipynb",
    "06_identification.ipynb",
    "03_particle_filter.ipynb",
    "02_observers.ipynb",
    "04_covariance_tuning.ipynb",
    "test_gradients.py",
    "test_particle_online.py",
    "test_particle.py",
    "test_fast_path.py",
    "test_iterated.py",
    "test_tuning.py",
    "05_calibration.ipynb",
    "01_robot_and_simulation.ipynb",
)


# The study modules that recompute a study of the demo at the same size join test_cli.py's
# group: run in the worker process right after its demo fixture, they reuse the programs it
# traced and compiled (in memory: JAX's caches), instead of compiling them once more beside it.
_WITH_THE_DEMO = (
    "test_calibration_study.py",
    "test_covariance_study.py",
    "test_em_study.py",
    "test_identify_study.py",
    "test_observer_study.py",
)


def _group(item) -> str:
    module = item.nodeid.split("::")[0]
    if module.endswith("test_notebooks.py"):
        return item.nodeid
    if module.endswith(_WITH_THE_DEMO):  # test_cli.py's id, as this run spells the path
        return module[: module.rindex("test_")] + "test_cli.py"
    return module


def _rank(item) -> tuple[int, int]:
    """Sort key: the group's place in ``_LONGEST_FIRST``, then test_cli.py's own tests first
    within its group (the demo fixture compiles what the others reuse)."""
    group = _group(item)
    rank = next((i for i, k in enumerate(_LONGEST_FIRST) if k in group), len(_LONGEST_FIRST))
    return rank, 0 if item.nodeid.split("::")[0].endswith("test_cli.py") else 1


def pytest_configure(config):
    # pytest-xdist registers the mark itself; this keeps runs without it (-p no:xdist) quiet
    config.addinivalue_line("markers", "xdist_group(name): tests one xdist worker runs")
    config.addinivalue_line(
        "markers", "fast_path: checks the one-kernel form itself (skipped where it is off)"
    )


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    from jaxfusion import _xla

    off = pytest.mark.skip(reason=f"one-kernel fast path {_xla.fast_path_status()}")
    for item in items:
        if item.get_closest_marker("fast_path") is not None and not _xla.fast_path_enabled():
            item.add_marker(off)
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(_group(item)))
    items.sort(key=_rank)  # stable: within a rank, collection order
