"""Named numeric columns from NPZ, CSV and MATLAB ``.mat`` files; data is never unpickled.

The one reader behind :func:`jaxfusion.io.read_log` and
:func:`jaxfusion.calibration.load_calibration_data`.  Every malformed input (a missing file,
a directory, an empty, truncated or foreign file, pickled data, a non-numeric cell, a row
with fewer or more fields than the header, a CSV file whose last line has no line end (cut
short), a duplicated column, a 2-D array where a column belongs) raises a one-line
``ValueError`` that names the file and, where there is one, the column, whatever the format
library raises underneath: the command line turns exactly ``ValueError`` into
``jaxfusion: error: ...``.

Files with *sections* (the calibration log) hold several tables.  In a CSV file a line
``[name]`` starts table ``name`` and is followed by its header; in NPZ and MAT files the
column ``c`` of table ``s`` is the array ``s_c``.  Either way the column's key is ``s_c``.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Collection

import numpy as np

SUFFIXES = (".npz", ".csv", ".mat")


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__


class Columns:
    """The columns of one file, as read by :func:`read_columns`.

    ``column(key)`` validates one column (present, numeric, 1-D, the expected length,
    finite if asked) and returns it as a float64 ``(n,)`` array; every complaint is a
    ``ValueError`` naming the file and the column.
    """

    def __init__(self, path: str, arrays: dict[str, np.ndarray], sections: Collection[str]):
        self.path = path
        self.arrays = arrays
        self.sections = tuple(sections)

    def __contains__(self, key: str) -> bool:
        return key in self.arrays

    def label(self, key: str) -> str:
        """``'acc_x'``, or ``'pose' of the static table`` for the key ``static_pose``."""
        for s in self.sections:
            if key.startswith(s + "_"):
                return f"'{key[len(s) + 1 :]}' of the {s} table"
        return f"'{key}'"

    def error(self, msg: str) -> ValueError:
        return ValueError(f"{self.path}: {msg}")

    def column(self, key: str, *, rows: int | None = None, finite: bool = False) -> np.ndarray:
        if key not in self.arrays:
            raise self.error(f"missing column {self.label(key)}")
        a = self.arrays[key]
        if a.dtype.kind not in "biuf":
            raise self.error(f"column {self.label(key)} is not numeric (dtype {a.dtype})")
        if a.ndim != 1:
            raise self.error(f"column {self.label(key)} must be 1-D, got shape {a.shape}")
        a = a.astype(np.float64)
        if rows is not None and a.shape[0] != rows:
            raise self.error(f"column {self.label(key)} has {a.shape[0]} rows, expected {rows}")
        if finite and not np.all(np.isfinite(a)):
            row = int(np.argmin(np.isfinite(a)))
            raise self.error(f"column {self.label(key)} contains NaN or inf (row {row})")
        return a


def read_columns(
    path: str | os.PathLike, keys: Collection[str], *, sections: Collection[str] = ()
) -> Columns:
    """Read the columns ``keys`` of a ``.npz``, ``.csv`` or ``.mat`` file (others are ignored).

    Args:
        path: the file; its suffix picks the format.
        keys: the column keys wanted (``s_c`` for column ``c`` of table ``s``).
        sections: the table names a sectioned file may hold (empty: one table, no sections).

    Returns:
        :class:`Columns` holding the wanted columns that the file has, unvalidated; missing
        columns are reported by :meth:`Columns.column`.

    Raises:
        ValueError: one line naming the file (and the column) for any malformed file.
        ImportError: a ``.mat`` file without scipy.
    """
    src = str(path)
    out = Columns(src, {}, sections)
    suffix = os.path.splitext(src)[1].lower()
    if suffix not in SUFFIXES:
        raise out.error(f"unsupported file type '{suffix}' (use .npz, .csv or .mat)")
    if not os.path.exists(src):
        raise out.error("file not found")
    if not os.path.isfile(src):
        raise out.error("not a regular file (a directory?)")
    keys = set(keys)
    if suffix == ".npz":
        out.arrays = _read_npz(out, keys)
    elif suffix == ".csv":
        out.arrays = _read_csv(out, keys)
    else:
        out.arrays = _read_mat(out, keys)
    return out


def _refuse_duplicates(out: Columns, names, where: str = "") -> None:
    seen = set()
    for k in names:
        if k in seen:
            raise out.error(f"{where}column {out.label(k)} appears twice")
        seen.add(k)


def _read_npz(out: Columns, keys: set[str]) -> dict[str, np.ndarray]:
    try:
        z = np.load(out.path, allow_pickle=False)
    except ValueError:  # numpy's only other guess is a pickle, which is never loaded
        raise out.error("not an NPZ archive of arrays (pickled data is never loaded)") from None
    except Exception as e:  # EOFError, BadZipFile, OSError, ...
        raise out.error(f"cannot read the NPZ file ({_first_line(e)})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise out.error("a single .npy array, not an NPZ archive of named columns")
    arrays = {}
    with z:
        _refuse_duplicates(out, z.files)
        for k in z.files:
            if k not in keys:
                continue
            try:
                arrays[k] = np.asarray(z[k])
            except ValueError:  # an object array: it would need unpickling
                raise out.error(
                    f"column {out.label(k)} holds Python objects (pickled data is never loaded)"
                ) from None
            except Exception as e:  # a damaged member: BadZipFile, zlib.error, EOFError, ...
                raise out.error(f"cannot read column {out.label(k)} ({_first_line(e)})") from None
    return arrays


def _read_mat(out: Columns, keys: set[str]) -> dict[str, np.ndarray]:
    try:
        import scipy.io
    except ImportError as e:
        raise ImportError(
            "reading .mat files needs scipy (pip install scipy); CSV and NPZ work without it"
        ) from e
    try:
        names = [v[0] for v in scipy.io.whosmat(out.path)]
    except Exception as e:  # MatReadError, OSError, IndexError, NotImplementedError (v7.3)...
        raise out.error(f"cannot read the MAT file ({_first_line(e)})") from None
    _refuse_duplicates(out, names)
    wanted = [k for k in names if k in keys]
    try:
        m = scipy.io.loadmat(out.path, variable_names=wanted) if wanted else {}
    except Exception as e:
        raise out.error(f"cannot read the MAT file ({_first_line(e)})") from None
    arrays = {}
    for k in wanted:
        v = np.asarray(m[k])
        arrays[k] = v.reshape(-1) if v.ndim == 2 and 1 in v.shape else v  # MATLAB vectors
    return arrays


def _read_csv(out: Columns, keys: set[str]) -> dict[str, np.ndarray]:
    try:
        _refuse_cut_end(out)
        with open(out.path, encoding="utf-8-sig") as fh:  # -sig: skip a byte-order mark
            if out.sections:
                tables = _sections(out, enumerate(fh.read().splitlines(), start=1))
            else:
                tables = [_one_table(out, fh)]
    except UnicodeDecodeError as e:
        raise out.error(f"not a UTF-8 text file ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise out.error(f"cannot read the CSV file ({_first_line(e)})") from None
    arrays = {}
    for names, hline, rows in tables:
        _refuse_duplicates(out, names, f"line {hline}: ")
        if any(k in keys for k in names):
            arrays.update(_table(out, names, hline, rows, keys))
    return arrays


def _refuse_cut_end(out: Columns) -> None:
    """Every writer ends a CSV file with a line end; without one, the last row may be cut
    inside a number (``1.2345`` -> ``1.2``), which no parser can tell from a complete row."""
    with open(out.path, "rb") as fh:
        if fh.seek(0, os.SEEK_END) == 0:
            return  # an empty file: reported as such below
        fh.seek(-1, os.SEEK_END)
        if fh.read(1) not in (b"\n", b"\r"):
            raise out.error(
                "the last line has no line end, so the file may be cut short (an interrupted "
                "write?); if its last row is complete, end it with a newline"
            )


def _strip(line: str) -> str:
    return line.split("#", 1)[0].strip()  # "#" starts a comment, as for np.loadtxt


def _one_table(out: Columns, fh):
    """The header of a file without sections; ``rows=None``: the rest of the file."""
    for lineno, raw in enumerate(fh, start=1):
        if line := _strip(raw):
            return [h.strip() for h in line.split(",")], lineno, None
    raise out.error("the CSV file has no header row")


def _sections(out: Columns, lines):
    """``(keys, header line, [(line number, row), ...])`` per ``[section]``."""
    tables, seen, section = [], set(), None
    for lineno, raw in lines:
        line = _strip(raw)
        if not line:
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1].strip().lower()
            if section not in out.sections:
                names = ", ".join(f"[{s}]" for s in out.sections)
                raise out.error(f"line {lineno}: unknown section [{section}] (expected {names})")
            if section in seen:
                raise out.error(f"line {lineno}: section [{section}] appears twice")
            seen.add(section)
        elif section is None:
            raise out.error(f"line {lineno}: expected a section header such as [{out.sections[0]}]")
        elif not tables or tables[-1][0] != section:
            tables.append(
                (section, [f"{section}_{h.strip()}" for h in line.split(",")], lineno, [])
            )
        else:
            tables[-1][3].append((lineno, line))
    if not tables:
        raise out.error("the CSV file has no table (a [section] line and a header)")
    return [t[1:] for t in tables]


def _table(out: Columns, names, hline, rows, keys) -> dict[str, np.ndarray]:
    """The wanted columns below one header: numpy's parser, and the slow way only when it
    fails, to name the row or the cell at fault (or when a column that is ignored is junk)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": reported below
            data = np.loadtxt(
                out.path if rows is None else [r for _, r in rows],
                delimiter=",",
                skiprows=hline if rows is None else 0,
                ndmin=2,
                encoding="utf-8-sig",
            )
        if data.shape[0] > 0 and data.shape[1] == len(names):
            return {k: data[:, i] for i, k in enumerate(names) if k in keys}
    except ValueError:
        pass
    if rows is None:
        with open(out.path, encoding="utf-8-sig") as fh:
            rows = list(enumerate(fh, start=1))[hline:]
    use = [i for i, k in enumerate(names) if k in keys]
    cells: dict[int, list[float]] = {i: [] for i in use}
    for lineno, raw in rows:
        line = _strip(raw)
        if not line:
            continue
        fields = line.split(",")
        if len(fields) != len(names):
            raise out.error(
                f"line {lineno} has {len(fields)} fields, the header (line {hline}) has "
                f"{len(names)}" + (" (a cut or ragged row)" if len(fields) < len(names) else "")
            )
        for i in use:
            try:
                cells[i].append(float(fields[i]))
            except ValueError:
                raise out.error(
                    f"column {out.label(names[i])} is not numeric: "
                    f"'{fields[i].strip()}' on line {lineno}"
                ) from None
    if not cells[use[0]]:
        raise out.error(f"the header on line {hline} has no data rows below it")
    return {names[i]: np.asarray(c, dtype=np.float64) for i, c in cells.items()}
