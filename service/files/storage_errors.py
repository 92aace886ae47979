"""Storage failures as clear answers: a full disk is 507, a data directory that cannot be written is 503.

Both come from the OS (OSError with an errno) or from SQLite (sqlite3.OperationalError with a
message), in the service process or, pickled, from a parser or solver process. `classify`
names the case; problems.install turns it into a problem response, the runner into a job error.
Nothing is half-written either way: files are written to a temp name and renamed (atomic.py),
and every store change is one transaction.
"""
from __future__ import annotations

import errno
import sqlite3
from dataclasses import dataclass

FULL_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
UNWRITABLE_ERRNOS = {errno.EROFS, errno.EACCES, errno.EPERM}
SQLITE_FULL = ("database or disk is full", "disk quota")
SQLITE_UNWRITABLE = ("readonly database", "unable to open database", "disk i/o error")


@dataclass(frozen=True)
class StorageFailure:
    status: int
    """507 (no space) or 503 (cannot write)."""
    title: str
    detail: str
    code: str
    """The job error code: storage_full or storage_unwritable."""


def classify(exc: BaseException) -> StorageFailure | None:
    """The storage failure `exc` stands for, or None when it is something else."""
    full = unwritable = False
    if isinstance(exc, sqlite3.OperationalError):
        text = str(exc).lower()
        full = any(s in text for s in SQLITE_FULL)
        unwritable = any(s in text for s in SQLITE_UNWRITABLE)
    elif isinstance(exc, OSError):
        full = exc.errno in FULL_ERRNOS
        unwritable = exc.errno in UNWRITABLE_ERRNOS
    if full:
        return StorageFailure(507, "Insufficient storage", "the service's data directory is out of space; "
                              "nothing was stored; retry later", "storage_full")
    if unwritable:
        return StorageFailure(503, "Storage unavailable", "the service cannot write to its data directory; "
                              "nothing was stored; retry later", "storage_unwritable")
    return None
