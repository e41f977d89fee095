"""What every script shares: one-line refusals, their exit statuses, output-path checks.

A script parses its arguments with `Parser`, then resolves and checks its whole config
before it makes a directory, writes a file or compiles anything; a bad value ends it
with one line on stderr (``script: what is wrong``) and `BAD_INPUT`. A fault met later
(a missing or corrupt input, a full or read-only disk) ends it with one line that says
what to do and `FAILED`. Nothing here knows of the teacher or the student.
"""

from __future__ import annotations

import argparse
import errno
import os
import platform
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

from pentapede import atomic_files, provenance, xla_cpu

BAD_INPUT = 2  # a bad argument or config value: nothing was written
FAILED = 1  # a fault on the way (missing or corrupt input, a disk that refuses writes)

# Errors of a disk that refuses writes: full, over quota, read-only, not ours, a file limit.
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG)
MIN_FREE_BYTES = 64 << 20  # an output directory with less free space is refused up front


def one_line(err: BaseException | str) -> str:
    """The message of ``err`` on one line (whitespace runs collapsed)."""
    return " ".join(str(err).split())


def refuse(prog: str, err: BaseException | str, status: int = BAD_INPUT) -> int:
    """Print ``prog: message`` as one line on stderr; return ``status`` for ``sys.exit``."""
    print(f"{prog}: {one_line(err)}", file=sys.stderr, flush=True)
    return status


class Parser(argparse.ArgumentParser):
    """``argparse`` whose errors are one line, ``prog: message (see --help)``, status 2.

    ``need(ok, message)`` refuses a parsed value the same way, ``need_output`` an output
    path that cannot be written. Made before JAX starts, it sets XLA's fast CPU option
    (``pentapede.xla_cpu``), reads once the code's commit that the command's figures will
    name (``pentapede.provenance.commit``), and it keeps JAX's warning about a
    compilation-cache entry it could not write (a full disk) off stderr: the cache only saves
    a later start's compile, and the script's own writes report such a disk in their one
    line (JAX then compiles anew).
    """

    def __init__(self, description: str | None = None, **kwargs):
        xla_cpu.use_fast_cpu_flags()
        provenance.commit()  # the code this command runs, before it runs (a git call, ms)
        warnings.filterwarnings(
            "ignore", "Error (reading|writing) persistent compilation cache entry"
        )
        kwargs.setdefault("formatter_class", argparse.RawTextHelpFormatter)
        super().__init__(description=description, **kwargs)

    def error(self, message: str):
        self.exit(BAD_INPUT, f"{self.prog}: {one_line(message)} (see --help)\n")

    def need(self, ok: bool, message: str) -> None:
        if not ok:
            self.error(message)

    def need_names(self, text: str, allowed: tuple[str, ...], flag: str) -> list[str]:
        """The names of a comma-separated ``text``, each refused unless one of ``allowed``."""
        names = text.split(",")
        for name in names:
            self.need(name in allowed, f"{flag}: {name!r} is none of {allowed}")
        return names

    def need_output(self, path, flag: str, directory: bool = False) -> None:
        """Refuse an output file (or directory) that cannot be written; None passes."""
        if path is not None:
            try:
                (check_output_dir if directory else check_output_file)(path, flag)
            except OutputError as e:
                self.error(str(e))


class OutputError(ValueError):
    """An output path that cannot be written (one line, saying what to do)."""


class InputFault(RuntimeError):
    """A missing or corrupt input (a checkpoint, a dataset): one line, and `FAILED`."""


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Refuse, before anything is written, an output directory that cannot be made or written:
    one that is a file, under a file, read-only, or on a disk with less than 64 MiB free.
    Only a probe file is made (and removed) in the nearest folder that exists."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{flag} {path} is a file, not a directory; choose another {flag}")
    parent = path.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{flag} {path}: {parent} is a file; choose another {flag}")
    if not _writable(parent):
        raise OutputError(
            f"{flag} {path}: {parent} is read-only (or not yours); choose another {flag}"
        )
    free = shutil.disk_usage(parent).free
    if free < MIN_FREE_BYTES:
        raise OutputError(
            f"{flag} {path}: the disk of {parent} is full ({free >> 20} MiB free); free some "
            f"space or choose another {flag}"
        )
    return path


def check_output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """`check_output_dir` for the folder a file will be written into."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{flag} {path} is a directory; give a file name")
    check_output_dir(path.absolute().parent, flag)
    return path


# What the project's commands leave in a folder, by the file that marks it.
MARKERS = {
    "checkpoint.msgpack": "a teacher run",
    "student.msgpack": "a student",
    "manifest.json": "an image dataset",
    "ranking.json": "a recipe screen",
}


def holds(path: str | os.PathLike) -> str | None:
    """What a folder already holds, in words ("a teacher run", "3 files"), or None when it is
    missing or empty."""
    path = Path(path)
    if not path.is_dir():
        return None
    for name, what in MARKERS.items():
        if (path / name).exists():
            return what
    entries = list(path.iterdir())
    return f"{len(entries)} files" if entries else None


def _aside(path: Path) -> Path:
    return path.with_name(path.name + ".old")


def refuse_occupied(
    path: str | os.PathLike, flag: str, instead: str, overwrite: bool = False
) -> None:
    """OutputError if the output folder ``path`` already holds something, whose files the
    command would overwrite; ``instead`` says what to do (e.g. "go on with --resume X").
    With ``overwrite`` (the user's explicit flag) it may, once `move_aside` has moved the old
    folder to ``PATH.old``: refused if that is taken."""
    path = Path(path)
    what = holds(path)
    if what is None:
        return
    if not overwrite:
        raise OutputError(f"{flag} {path} already holds {what}; {instead}")
    if _aside(path).exists():
        raise OutputError(
            f"{flag} {path}: its {what} would move to {_aside(path)}, which exists; remove or "
            "move that first"
        )


def move_aside(path: str | os.PathLike) -> Path | None:
    """Rename an output folder that `refuse_occupied` let a command replace to ``PATH.old``
    (nothing of it is deleted) and return that; None if it held nothing."""
    path = Path(path)
    if holds(path) is None:
        return None
    path.rename(_aside(path))
    return _aside(path)


def _writable(folder: Path) -> bool:
    """Whether a file can be made in ``folder`` (a probe, so root, ACLs, read-only mounts and
    immutable folders all answer truly)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".probe-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True


def write_printed_json(prog: str, path: str | os.PathLike, obj) -> int:
    """Write ``obj`` (the figures the script has printed) as JSON at ``path``, atomically;
    0, or a one-line refusal and `FAILED` when the disk refuses (the figures stay on stdout)."""
    try:
        atomic_files.write_json(path, obj)
    except OSError as e:
        return refuse(prog, f"cannot write {path}: {e.strerror or e}; the figures are printed "
                      "above", FAILED)  # fmt: skip
    return 0


def disk_fault(err: BaseException) -> bool:
    """Whether ``err`` is a disk refusing a write (full, read-only, a file-size limit)."""
    return isinstance(err, OSError) and err.errno in DISK_ERRNOS


def write_fault(directory: str | os.PathLike, err: OSError, then: str) -> str:
    """The one line for a disk that refused a write into ``directory`` mid-run: what happened
    and what to do (``then``: how to go on, e.g. the resume command)."""
    return (
        f"cannot write in {directory}: {err.strerror or err}; free some space (or make it "
        f"writable), then {then}"
    )


def cpu_name() -> str:
    """The CPU's model name (for the machine line of a measurement)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
