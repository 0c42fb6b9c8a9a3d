"""Free space in the data directory (issue 18 row 6): a job or upload is refused with 507 before it starts filling
the disk, and a job that fills it anyway fails saying so.

Before, a full data directory made jobs fail with ``internal error: OSError: ...``, uploads answer 500 and
submissions were still accepted. :func:`check_free_space` is what :class:`service.limits.RequestGate` asks before it
lets a request through that writes data; :func:`disk_full_message` is a job's error for ``ENOSPC``.

A job that fills the disk leaves no room for the database to record that it failed (SQLite answers "database or
disk is full" and the job would stay ``running``): the service keeps a *space reserve*, a file of
:data:`RESERVE_BYTES` in the data directory, deletes it when a job hits a full disk so the failure can be
committed, and makes it again once a request finds enough space.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import sqlite3
from pathlib import Path

DEFAULT_MIN_FREE_BYTES = 256 << 20
"""Free space a request that writes data must leave: a Z-sweep of 100 slices of a 5 MP 8-bit camera writes 500 MB
of raw data, so this is a floor that keeps the database and a job's records writable, not a guarantee for any job."""
_FULL = (errno.ENOSPC, errno.EDQUOT)
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")  # numpy's tofile on a full disk: an OSError without errno
RESERVE_NAME = ".space-reserve"
RESERVE_BYTES = 2 << 20
"""Room kept for the database to record a job's failure on a full disk (a few transactions and their WAL pages)."""


class NotEnoughSpace(Exception):
    """The data directory has less free space than a request needs; the message says how much of each."""


def _mib(n: int) -> str:
    return f"{n / (1 << 20):.1f} MiB"


def check_free_space(root: str | Path, *, min_free_bytes: int, incoming_bytes: int = 0) -> None:
    """:class:`NotEnoughSpace` unless the file system of ``root`` has ``incoming_bytes`` (an upload's declared size)
    plus ``min_free_bytes`` free."""
    if min_free_bytes < 0:
        raise ValueError(f"min_free_bytes: must be >= 0, got {min_free_bytes!r}")
    free = shutil.disk_usage(root).free
    needed = incoming_bytes + min_free_bytes
    if free < needed:
        what = f"{_mib(incoming_bytes)} for the upload and " if incoming_bytes else ""
        raise NotEnoughSpace(f"the data directory has {_mib(free)} free; {what}{_mib(min_free_bytes)} must remain "
                             f"free (omm3d serve --min-free-mb): delete old jobs or uploads, or enlarge the disk")
    make_reserve(root)  # released by a job that filled the disk; there is room for it again


def is_disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` or what it was raised from is the file system's "no space left" or "quota exceeded", a short
    write, or SQLite's "database or disk is full" (also wrapped, as SQLAlchemy does, in ``orig``)."""
    while exc is not None:
        if isinstance(exc, OSError) and (exc.errno in _FULL or exc.errno is None and _SHORT_WRITE.search(str(exc))):
            return True
        if isinstance(exc, sqlite3.OperationalError) and getattr(exc, "sqlite_errorcode", None) == sqlite3.SQLITE_FULL:
            return True
        exc = getattr(exc, "orig", None) or exc.__cause__ or exc.__context__
    return False


def make_reserve(root: str | Path) -> None:
    """Make the space reserve in ``root`` unless it is there; without room for it, nothing (the next try makes it)."""
    path = Path(root) / RESERVE_NAME
    if path.exists():
        return
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return
    try:
        os.posix_fallocate(fd, 0, RESERVE_BYTES)  # blocks really allocated: a sparse file would free nothing
    except OSError:
        os.close(fd)
        path.unlink(missing_ok=True)
        return
    os.close(fd)


def release_reserve(root: str | Path) -> None:
    """Delete the space reserve, so that what must be recorded on a full disk can be."""
    (Path(root) / RESERVE_NAME).unlink(missing_ok=True)


def disk_full_message(exc: BaseException) -> str:
    """A job's error for ``exc`` when :func:`is_disk_full`: says so first, then what failed."""
    return f"disk full: {exc}; free space in the data directory, then submit the job again"
