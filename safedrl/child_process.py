"""A worker process that stops when its parent dies, rather than train on with no one to wait
for it: the kernel's parent-death signal on Linux, and a thread watching the parent's pid where
that is missing or came too late. The stop is a SIGINT, which training takes as a Ctrl-C
(it completes the run folder and returns)."""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def end_with_parent(parent: int) -> None:
    """Send this process a SIGINT when the process ``parent`` is gone."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGINT)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
