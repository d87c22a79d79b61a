"""The ``jaxfusion`` command line.

    jaxfusion simulate --scenario SIM2 [--size tiny|small|full] --out DIR
    jaxfusion study observers --scenario SIM1 [--size tiny|small|full] [--no-timing] --out DIR
    jaxfusion study covariance | em | calibration [--size tiny|small|full] --out DIR
    jaxfusion study em --devices 2      # the starts over 2 devices (CPU: 2 host devices)
    jaxfusion study identify [--size tiny|small|full] --out DIR
    jaxfusion estimate --data FILE --observer OBS1 [--robot FILE] --out DIR
    jaxfusion identify --data FILE --params k,d,Q [--bias] --out DIR  # writes DIR/robot.json
    jaxfusion calibrate --data FILE
    jaxfusion demo [--size tiny|small|full] [--no-timing] --out DIR

Every error in the input — an unknown command, option or value (argparse's own errors too),
a malformed data file, an output folder that cannot be written (checked before computing),
a diverged filter, an ``OSError`` while writing — prints one line ``jaxfusion: error: ...``
on stderr and exits with status 2.  The CLI runs JAX in float64.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from ._files import check_output_dir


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

    robot = None
    if args.robot is not None:
        from .studies.identify import read_robot

        robot = read_robot(args.robot)
    r = estimate_from_file(args.data, args.observer, args.out, bias=args.bias, robot=robot)
    line = f"{r.observer} on {r.samples} samples (Ts = {1000 * r.Ts:.3f} ms)"
    if r.rmse_mm is not None:
        line += f": TCP error vs measured rms {r.rmse_mm:.3f} mm, max {r.max_mm:.3f} mm"
    print(line)
    for f in r.files:
        print(f"  wrote {f}")
    return 0


def cmd_identify(args) -> int:
    from .studies.identify import identify_from_file, read_robot

    robot = None if args.robot is None else read_robot(args.robot)
    r = identify_from_file(args.data, args.params, args.out, bias=args.bias, robot=robot)
    print(f"identified {', '.join(r.names)} on {r.samples} samples (Ts = {1000 * r.Ts:.3f} ms)")
    for n in r.names:
        v = ", ".join(f"{x:.5g}" for x in r.params[n].reshape(-1).tolist())
        s = ", ".join(f"{x:.2g}" for x in r.std[n].reshape(-1).tolist())
        print(f"  {n} = [{v}] ± [{s}]")
    rep = r.fit.identifiability
    print(f"  condition number {rep.condition:.3g}"
          + (f"; not identifiable: {', '.join(rep.not_identifiable)}" if rep.not_identifiable
             else ""))  # fmt: skip
    for u in rep.unresolved:
        print(f"  unresolved: {u}")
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


_DEFAULTS = " (default: %(default)s)"
_FORMATS = (
    "The log format (columns t, tau1, tau2, qm1, qm2, acc_x, acc_z; optional qref1, qref2,\n"
    "tcp_x, tcp_z, eval) is documented in docs/formats.md and in help(jaxfusion.io)."
)
_SIZES = ("tiny", "small", "full")
SEED_MAX = 2**31 - 1


class _UsageError(Exception):
    """An argparse error, to be reported as the one-line ``jaxfusion: error: ...``."""


class _Parser(argparse.ArgumentParser):
    """``argparse`` whose errors are the one line every other error is (status 2), not
    ``usage: ...`` and a second line; ``--help`` shows each option's default."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        raise _UsageError(f"{message} (see '{self.prog} --help')")


def _seed(text: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if not 0 <= seed <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be an integer from 0 to {SEED_MAX}, got {text!r}")
    return seed


def _observers_epilog() -> str:
    from .studies._common import OBSERVERS

    rows = [f"  {s.name}  {s.label} ({s.model.replace('_', ' ')})" for s in OBSERVERS]
    return "observers:\n" + "\n".join(rows) + "\n\n" + _FORMATS


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="jaxfusion",
        description=__doc__.split("\n")[0],
        epilog="Errors: one line 'jaxfusion: error: ...' on stderr, exit status 2.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser(
        "simulate", help="simulate a scenario and write its log and figure", epilog=_FORMATS
    )
    s.add_argument("--scenario", default="SIM1", help="SIM1, SIM2 or SIM3" + _DEFAULTS)
    s.add_argument("--out", default="out/simulate", help="output folder" + _DEFAULTS)
    s.add_argument("--seed", type=_seed, default=0, help="noise seed" + _DEFAULTS)
    s.add_argument(
        "--size",
        choices=_SIZES,
        default="small",
        help="path: a short one (tiny) or the pentagon (small, full)" + _DEFAULTS,
    )
    s.set_defaults(fn=cmd_simulate)

    e = sub.add_parser(
        "estimate", help="run an observer on a recorded log", epilog=_observers_epilog()
    )
    e.add_argument("--data", required=True, help="log file (.npz, .csv or .mat)")
    e.add_argument("--observer", default="OBS1", help="OBS1 .. OBS6 (below)" + _DEFAULTS)
    e.add_argument("--bias", action="store_true", help="add bias states to the model")
    e.add_argument("--robot", default=None, metavar="FILE",
                   help="robot parameters (robot.json from 'jaxfusion identify'; default: the "
                   "default robot)")  # fmt: skip
    e.add_argument("--out", default="out/estimate", help="output folder" + _DEFAULTS)
    e.set_defaults(fn=cmd_estimate)

    i = sub.add_parser(
        "identify",
        help="identify robot parameters from a recorded log (maximum likelihood through the EKF)",
        epilog="Parameters: k, k3, d, fv, fc, Jm, m, Ic, acc_pos, acc_angle, acc_bias, payload,"
        " Q."
        "\n\n" + _FORMATS,
    )
    i.add_argument("--data", required=True, help="log file (.npz, .csv or .mat)")
    i.add_argument("--params", default="k,d,Q",
                   help="comma-separated parameters; Q: the torque-noise variances, fitted "
                   "with the physical ones" + _DEFAULTS)  # fmt: skip
    i.add_argument("--bias", action="store_true", help="add bias states to the model")
    i.add_argument("--robot", default=None, metavar="FILE",
                   help="starting robot (robot.json; default: the default robot)")  # fmt: skip
    i.add_argument("--out", default="out/identify", help="output folder" + _DEFAULTS)
    i.set_defaults(fn=cmd_identify)

    c = sub.add_parser(
        "calibrate",
        help="calibrate an accelerometer from a recorded experiment",
        epilog="The experiment format is documented in docs/formats.md and in "
        "help(jaxfusion.calibration.io).",
    )
    c.add_argument("--data", required=True, help="experiment file (.csv, .npz or .mat)")
    c.set_defaults(fn=cmd_calibrate)

    st = sub.add_parser("study", help="run one of the seed's studies", epilog=_observers_epilog())
    st.add_argument("name", help="observers, covariance, em, calibration or identify")
    st.add_argument(
        "--scenario", default="SIM1", help="SIM1, SIM2 or SIM3 (observers study)" + _DEFAULTS
    )
    st.add_argument("--out", default=None, help="output folder (default: out/<study>)")
    st.add_argument("--size", choices=_SIZES, default="small", help="problem size" + _DEFAULTS)
    st.add_argument("--seed", type=_seed, default=0, help="noise seed" + _DEFAULTS)
    st.add_argument(
        "--no-timing",
        dest="timing",
        action="store_false",
        help="observers study: do not time the online steps",
    )
    st.add_argument(
        "--devices",
        type=_positive_int,
        default=None,
        metavar="N",
        help="em study: run the starts on the first N JAX devices (default all; on a CPU, "
        "N host devices)",
    )
    st.set_defaults(fn=cmd_study)

    d = sub.add_parser("demo", help="run the seed's studies at a modest size, write a report")
    d.add_argument("--out", default="demo_out", help="output folder" + _DEFAULTS)
    d.add_argument("--size", choices=_SIZES, default="small", help="problem size" + _DEFAULTS)
    d.add_argument(
        "--no-timing",
        dest="timing",
        action="store_false",
        help="do not time the observers' online steps",
    )
    d.set_defaults(fn=cmd_demo)
    return p


def _one_line(e: BaseException) -> str:
    """The first line of an error's message (an ``OSError`` with its file name)."""
    if isinstance(e, OSError) and e.strerror:
        msg = f"{e.filename}: {e.strerror}" if e.filename else e.strerror
    else:
        msg = str(e).strip()
    return msg.splitlines()[0] if msg else type(e).__name__


def _fail(msg: str) -> int:
    print(f"jaxfusion: error: {msg}", file=sys.stderr)
    return 2


def _check_out(args) -> None:
    """A folder that cannot be written is an error before anything is computed."""
    if hasattr(args, "out"):
        check_output_dir("out" if args.out is None else args.out)


def main(argv=None) -> int:
    """Run the command line on ``argv`` (default ``sys.argv[1:]``); returns the exit status:
    0, or 2 after printing one line ``jaxfusion: error: ...`` to stderr for bad input."""
    try:
        args = build_parser().parse_args(argv)
    except _UsageError as e:
        return _fail(str(e))
    _host_devices(getattr(args, "devices", None), argv)
    _x64()
    try:
        _check_out(args)
        return int(args.fn(args) or 0)
    except (ValueError, OSError, ImportError) as e:
        return _fail(_one_line(e))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
