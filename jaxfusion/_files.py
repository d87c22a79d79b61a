"""Writing output files so that a reader never sees half of one.

Every file the package writes (logs, estimates, tables, figures, reports) goes through
:func:`atomic_write`: the bytes go to a temporary file in the same directory, which is
flushed to disk and then renamed over the final name (``os.replace`` is atomic on POSIX and
Windows within one file system).  A process killed at any point leaves either the previous
file, the complete new one, or no file under the final name; at worst a temporary
``.NAME.*.part`` file is left beside it, which no reader takes for data (its suffix is not
``.npz``, ``.csv`` or ``.mat``).

:func:`check_output_dir` is what the command line runs before computing anything, so that a
folder it cannot write to is reported at once, not after the whole run.
"""

from __future__ import annotations

import contextlib
import os
import tempfile

PART_SUFFIX = ".part"
_UMASK = os.umask(0o022)  # read once (there is no other way to read it), restored at once
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", encoding: str | None = None):
    """Open a temporary file next to ``path``; on a clean exit fsync it and rename it to
    ``path``, on an exception delete it.  Creates the parent folders.

    Args:
        path: the final file name.
        mode: ``"wb"`` (binary) or ``"w"`` (text).
        encoding: the text encoding (``"w"`` only; default UTF-8).

    Yields:
        the open temporary file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=PART_SUFFIX,
                               dir=folder)  # fmt: skip
    try:
        kw = {"encoding": encoding or "utf-8"} if "b" not in mode else {}
        with os.fdopen(fd, mode, **kw) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes it 0600; give it a normal file's
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def check_output_dir(path: str | os.PathLike, what: str = "--out") -> None:
    """Raise ``ValueError`` unless files can be created in the folder ``path`` (which need
    not exist yet: then in the nearest existing folder above it, which is left unchanged).

    Args:
        path: the output folder.
        what: how the message names it.
    """
    path = os.fspath(path)
    if not path.strip():
        raise ValueError(f"{what} must name a folder, got an empty string")
    p = os.path.abspath(path)
    while not os.path.exists(p):
        parent = os.path.dirname(p)
        if parent == p:
            break
        p = parent
    if not os.path.isdir(p):
        where = "is a file" if p == os.path.abspath(path) else f"is under the file {p}"
        raise ValueError(f"{what} {path} {where}, not a folder")
    try:  # os.access alone is wrong for root and for some network file systems
        fd, probe = tempfile.mkstemp(prefix=".jaxfusion-write-test.", dir=p)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise ValueError(f"{what} {path}: cannot write in {p} ({e.strerror})") from None
