"""The seed's studies as functions returning data and writing tables and figures.

``STUDIES`` maps the CLI's ``jaxfusion study NAME`` to a runner ``fn(args) -> str`` (the text
it prints); each runner is a thin wrapper over a study function that returns data.
"""

from __future__ import annotations

import os


def _observers(args) -> str:
    from .observers import format_table, observer_study
    from .sizes import observer_path

    out = args.out or os.path.join("out", "observers", args.scenario.upper())
    r = observer_study(args.scenario, out=out, seed=args.seed, path=observer_path(args.size))
    return format_table(r) + "\n\nwrote " + ", ".join(r["files"])


def _covariance(args) -> str:
    from .covariance import covariance_study, format_table

    out = args.out or os.path.join("out", "covariance")
    r = covariance_study(args.size, out=out, seed=args.seed)
    return format_table(r) + "\n\nwrote " + ", ".join(r["files"])


def _em(args) -> str:
    from .em import em_study, format_table

    out = args.out or os.path.join("out", "em")
    r = em_study(args.size, out=out, seed=args.seed)
    return format_table(r) + "\n\nwrote " + ", ".join(r["files"])


def _calibration(args) -> str:
    from .calibration import calibration_study, format_table

    out = args.out or os.path.join("out", "calibration")
    r = calibration_study(args.size, out=out, seed=args.seed)
    return format_table(r) + "\n\nwrote " + ", ".join(r["files"])


STUDIES = {
    "observers": _observers,
    "covariance": _covariance,
    "em": _em,
    "calibration": _calibration,
}
