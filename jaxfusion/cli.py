"""The ``jaxfusion`` command line.

    jaxfusion simulate --scenario SIM2 [--size tiny|small|full] --out DIR
    jaxfusion study observers --scenario SIM1 [--size tiny|small|full] [--no-timing] --out DIR
    jaxfusion study covariance | em | calibration [--size tiny|small|full] --out DIR
    jaxfusion study em --devices 2      # the starts over 2 devices (CPU: 2 host devices)
    jaxfusion estimate --data FILE --observer OBS1 --out DIR
    jaxfusion calibrate --data FILE
    jaxfusion demo [--size tiny|small|full] [--no-timing] --out DIR

Errors in the input (a bad scenario name, a malformed data file, ...) print one line
``jaxfusion: error: ...`` and exit with status 2.  The CLI runs JAX in float64.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def _x64():
    import jax

    jax.config.update("jax_enable_x64", True)


def _positive_int(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return n


def _host_devices(n: int | None, argv) -> None:
    """Run again with ``n`` CPU devices when ``--devices n`` asks for more than JAX has on a
    CPU.  XLA's CPU backend makes ``--xla_force_host_platform_device_count`` devices, reading
    the flag when JAX starts, and importing jaxfusion has started it; so a command-line run
    replaces itself by a fresh process with the flag set.  A call of :func:`main` from Python
    (``argv`` given) is left alone: :func:`jaxfusion.monte_carlo` then reports the count."""
    if n is None or argv is not None:
        return
    import jax

    flag = "--xla_force_host_platform_device_count"
    flags = os.environ.get("XLA_FLAGS", "")
    if jax.device_count() >= n or jax.default_backend() != "cpu" or flag in flags:
        return
    env = dict(os.environ, XLA_FLAGS=f"{flags} {flag}={n}".strip())
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, "-m", "jaxfusion", *sys.argv[1:]], env)


def cmd_simulate(args) -> int:
    from .studies.simulation import format_summary, run_simulation
    from .studies.sizes import observer_path

    r = run_simulation(args.scenario, seed=args.seed, out=args.out, path=observer_path(args.size))
    print(format_summary(r.summary))
    for f in r.files:
        print(f"  wrote {f}")
    return 0


def cmd_estimate(args) -> int:
    from .studies.estimate import estimate_from_file

    r = estimate_from_file(args.data, args.observer, args.out, bias=args.bias)
    line = f"{r.observer} on {r.samples} samples (Ts = {1000 * r.Ts:.3f} ms)"
    if r.rmse_mm is not None:
        line += f": TCP error vs measured rms {r.rmse_mm:.3f} mm, max {r.max_mm:.3f} mm"
    print(line)
    for f in r.files:
        print(f"  wrote {f}")
    return 0


def cmd_calibrate(args) -> int:
    from .calibration import calibrate_from_file, format_calibration

    print(format_calibration(calibrate_from_file(args.data)))
    return 0


def cmd_study(args) -> int:
    from . import studies

    runner = studies.STUDIES.get(args.name)
    if runner is None:
        raise ValueError(f"study must be one of {sorted(studies.STUDIES)}, got {args.name!r}")
    print(runner(args))
    return 0


def cmd_demo(args) -> int:
    """Everything the README promises, at a modest size, into ``args.out``."""
    from .studies.report import run_demo

    t0 = time.time()
    report = run_demo(args.out, size=args.size, timing=args.timing)
    print(f"demo finished in {time.time() - t0:.0f} s; report: {report}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxfusion", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a scenario and write its log and figure")
    s.add_argument("--scenario", default="SIM1", help="SIM1, SIM2 or SIM3")
    s.add_argument("--out", default="out/simulate", help="output folder")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--size", choices=("tiny", "small", "full"), default="small",
                   help="path: a short one (tiny) or the pentagon (small, full)")  # fmt: skip
    s.set_defaults(fn=cmd_simulate)

    e = sub.add_parser("estimate", help="run an observer on a recorded log")
    e.add_argument("--data", required=True, help="log file (.npz, .csv or .mat)")
    e.add_argument("--observer", default="OBS1", help="OBS1 .. OBS6")
    e.add_argument("--bias", action="store_true", help="add bias states to the model")
    e.add_argument("--out", default="out/estimate")
    e.set_defaults(fn=cmd_estimate)

    c = sub.add_parser("calibrate", help="calibrate an accelerometer from a recorded experiment")
    c.add_argument("--data", required=True, help="experiment file (.csv, .npz or .mat)")
    c.set_defaults(fn=cmd_calibrate)

    st = sub.add_parser("study", help="run one of the seed's studies")
    st.add_argument("name", help="observers, covariance, em or calibration")
    st.add_argument("--scenario", default="SIM1", help="SIM1, SIM2 or SIM3 (observers study)")
    st.add_argument("--out", default=None, help="output folder (default out/<study>)")
    st.add_argument("--size", choices=("tiny", "small", "full"), default="small")
    st.add_argument("--seed", type=int, default=0)
    st.add_argument("--no-timing", dest="timing", action="store_false",
                    help="observers study: do not time the online steps")  # fmt: skip
    st.add_argument("--devices", type=_positive_int, default=None, metavar="N",
                    help="em study: run the starts on the first N JAX devices (default all; "
                         "on a CPU, N host devices)")  # fmt: skip
    st.set_defaults(fn=cmd_study)

    d = sub.add_parser("demo", help="run the seed's studies at a modest size, write a report")
    d.add_argument("--out", default="demo_out")
    d.add_argument("--size", choices=("tiny", "small", "full"), default="small")
    d.add_argument("--no-timing", dest="timing", action="store_false",
                   help="do not time the observers' online steps")  # fmt: skip
    d.set_defaults(fn=cmd_demo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _host_devices(getattr(args, "devices", None), argv)
    _x64()
    try:
        return int(args.fn(args) or 0)
    except ValueError as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"jaxfusion: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
