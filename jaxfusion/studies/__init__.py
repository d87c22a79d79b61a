"""The seed's studies as functions returning typed results, with tables and figures apart.

Each study module (``observers``, ``covariance``, ``em``, ``calibration``, ``identify``,
``simulation``, ``estimate``) computes and returns a NamedTuple; ``_tables`` renders the
results as markdown and ``_figures`` draws them; ``_common`` holds what the studies share
(the observers, the TCP error, simulated records, writing files).  No study imports another.

``STUDIES`` maps the CLI's ``jaxfusion study NAME`` to a runner ``fn(args) -> str`` (the text
it prints); each runner is a thin wrapper over a study function.
"""

from __future__ import annotations

import os


def _wrote(table: str, files) -> str:
    return table + "\n\nwrote " + ", ".join(files)


def _observers(args) -> str:
    from ._tables import observers_table
    from .observers import observer_study
    from .sizes import observer_path

    out = args.out or os.path.join("out", "observers", args.scenario.upper())
    r = observer_study(args.scenario, out=out, seed=args.seed, path=observer_path(args.size),
                       timing=args.timing)  # fmt: skip
    return _wrote(observers_table(r), r.files)


def _covariance(args) -> str:
    from ._tables import covariance_table
    from .covariance import covariance_study

    r = covariance_study(args.size, out=args.out or os.path.join("out", "covariance"),
                         seed=args.seed)  # fmt: skip
    return _wrote(covariance_table(r), r.files)


def _em(args) -> str:
    from ._tables import em_table
    from .em import em_study

    r = em_study(args.size, out=args.out or os.path.join("out", "em"), seed=args.seed,
                 devices=getattr(args, "devices", None))  # fmt: skip
    return _wrote(em_table(r), r.files)


def _calibration(args) -> str:
    from ._tables import calibration_table
    from .calibration import calibration_study

    r = calibration_study(args.size, out=args.out or os.path.join("out", "calibration"),
                          seed=args.seed)  # fmt: skip
    return _wrote(calibration_table(r), r.files)


def _identify(args) -> str:
    from ._tables import identify_table
    from .identify import identify_study

    r = identify_study(args.size, out=args.out or os.path.join("out", "identify"),
                       seed=args.seed)  # fmt: skip
    return _wrote(identify_table(r), r.files)


STUDIES = {
    "observers": _observers,
    "covariance": _covariance,
    "em": _em,
    "calibration": _calibration,
    "identify": _identify,
}
