"""Shared helpers of the benchmark scripts (STYLE.md §9): compile first, time with
``block_until_ready``, take the median of several runs, write ``benchmarks/results/NAME.json``
and ``NAME.md`` with the machine they ran on.

Usage from a script in ``benchmarks/``::

    from _util import machine_info, time_jitted, write_results

    t = time_jitted(fn, *args, repeats=7)  # compile_s, median_s, min_s, runs_s, cpu_*_s
    # or, to keep the compiled function: compiled, s = compile_timed(fn, *args);
    # t = time_runs(compiled, *args)
    write_results("name", rows, title="...", columns=[("key", "header", "{:.3f}"), ...])
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def one_core(core: int = 0) -> None:
    """Run this process on one core, with single-threaded XLA, NumPy and BLAS.

    Call before JAX (and NumPy) start: the threads they create later inherit the affinity,
    and XLA:CPU sizes its thread pool from the cores it may use.  Why the benchmarks do this:
    XLA:CPU's runtime executes independent kernels of a loop body concurrently on that pool;
    for the microsecond kernels of a filter step the hand-off costs more than it gains
    (measured on 2 cores: model 1's EKF scan 2-3x the CPU time, 1.5x the wall time, of the
    same scan on one core).  Pinning both peers to one core compares the work each does.
    """
    os.sched_setaffinity(0, {core})
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[v] = "1"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """CPU count (total and usable by this process), CPU model, Python, JAX version and
    backend, whether float64 is on, the 1-minute load average (other work on the machine
    skews the timings) and the date (UTC)."""
    import jax

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    return {
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "x64": bool(jax.config.jax_enable_x64),
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }


def compile_split(fn: Callable, *args) -> tuple[Callable, dict]:
    """``jax.jit(fn)`` traced, lowered and compiled for ``args``; returns it and the seconds:
    ``compile_s`` (all three), of which ``trace_s`` (JAX's Python work, e.g. a derivative's
    jaxpr) and ``xla_compile_s``."""
    import jax

    t0 = time.perf_counter()
    traced = jax.jit(fn).trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    return compiled, {"compile_s": t3 - t0, "trace_s": t1 - t0, "xla_compile_s": t3 - t2}


def compile_timed(fn: Callable, *args) -> tuple[Callable, float]:
    """``jax.jit(fn)`` traced, lowered and compiled for ``args``; returns it and the seconds."""
    compiled, seconds = compile_split(fn, *args)
    return compiled, seconds["compile_s"]


def time_runs(compiled: Callable, *args, repeats: int = 7) -> dict:
    """One warm-up call, then ``repeats`` timed calls, each ended by ``block_until_ready`` on
    the whole output.  Returns ``median_s``, ``min_s`` and ``runs_s`` (wall clock) and
    ``cpu_median_s`` / ``cpu_min_s`` (CPU time of this process, all threads: on a machine
    shared with other work, and pinned to one core, it is the better estimate of the
    uncontended run time)."""
    import jax

    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    jax.block_until_ready(compiled(*args))  # warm-up (allocations, first-call paths)
    runs, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "median_s": statistics.median(runs),
        "min_s": min(runs),
        "runs_s": runs,
        "cpu_median_s": statistics.median(cpu),
        "cpu_min_s": min(cpu),
    }


def time_jitted(fn: Callable, *args, repeats: int = 7) -> dict:
    """:func:`compile_timed` then :func:`time_runs`: ``compile_s`` (trace + lower + compile),
    ``median_s``, ``min_s``, ``runs_s``."""
    compiled, compile_s = compile_timed(fn, *args)
    return {"compile_s": compile_s, **time_runs(compiled, *args, repeats=repeats)}


def write_results(
    name: str,
    rows: Sequence[dict],
    *,
    title: str,
    columns: Sequence[tuple[str, str, str]],
    machine: dict | None = None,
    notes: str = "",
) -> tuple[Path, Path]:
    """Write ``results/NAME.json`` (rows + machine) and ``results/NAME.md`` (a table).

    Args:
        name: file stem.
        rows: one dict per measured configuration.
        title: heading of the markdown file.
        columns: ``(key, header, format)`` per table column, e.g. ``("median_s", "run [s]",
            "{:.3f}")``; a missing key prints as ``—``.
        machine: :func:`machine_info` of the run (default: of this process).
        notes: markdown appended under the table.
    """
    machine = machine_info() if machine is None else machine
    RESULTS.mkdir(parents=True, exist_ok=True)
    js = RESULTS / f"{name}.json"
    md = RESULTS / f"{name}.md"
    js.write_text(json.dumps({"name": name, "machine": machine, "rows": list(rows)}, indent=2))

    def cell(row, key, fmt):
        return fmt.format(row[key]) if row.get(key) is not None else "—"

    lines = [f"# {title}", ""]
    lines.append("| " + " | ".join(h for _, h, _ in columns) + " |")
    lines.append("|" + "|".join("---" for _ in columns) + "|")
    for row in rows:
        lines.append("| " + " | ".join(cell(row, k, f) for k, _, f in columns) + " |")
    lines += ["", notes.strip(), ""] if notes.strip() else [""]
    lines.append(
        f"Machine: {machine['cpu_count']} CPUs ({machine['cpu_model']}), {machine['platform']}; "
        f"Python {machine['python']}, jax {machine['jax']} ({machine['backend']}); "
        f"load average {machine.get('loadavg_1min') or 0:.1f} at the start; {machine['date']}."
    )
    md.write_text("\n".join(lines) + "\n")
    return js, md
