"""The exceptions the CLI turns into a one-line message: UsageError (exit status 2) and
DiskFull (exit status 1)."""

from __future__ import annotations

import errno

# The errnos of a write that failed for want of space: the disk, or the user's quota.
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class UsageError(Exception):
    """Bad input from the user: a name, a value, a file. The message says what is allowed."""


class DiskFull(Exception):
    """A run stopped because a write found no space; the message says what was kept."""


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS
