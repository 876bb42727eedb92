"""Claims on a campaign's jobs, so that several processes (on one machine, or on machines that
share the campaign folder) can run the same command and split the work without a scheduler.

A job is claimed by creating ``<claims>/<job>.claim`` exclusively (``O_CREAT | O_EXCL``, atomic
on a local file system and on NFSv3+). The holder touches it every ``heartbeat_s`` while it
works and removes it when done. A claim whose file has not been touched for three heartbeats
belongs to a process that died (killed, its machine lost): the next process to look takes it
over by replacing the file and checking, after a pause, that its own name is still the one in
it (two processes taking over the same stale claim at once: the last writer wins, the other
sees a name not its own and leaves the job). What a finished job produced is the job's own
business (a run folder's ``summary.json``); a claim only says who is working on it now.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

DEFAULT_HEARTBEAT_S = 60.0
STALE_BEATS = 3  # heartbeats without a touch before a claim is taken for dead


def holder_name() -> str:
    """This process, as written into its claims."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _write_new(path: Path, text: str) -> bool:
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return True


def try_claim(path: Path, heartbeat_s: float = DEFAULT_HEARTBEAT_S,
              settle_s: float = 0.2) -> bool:
    """Claim the job of ``path`` for this process; False when another live process holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    me = holder_name()
    if _write_new(path, me):
        return True
    try:
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:  # released between our two looks: try once more
        return _write_new(path, me)
    if age < STALE_BEATS * heartbeat_s:
        return False
    # A dead holder's claim: take it over, then make sure no other process did at once.
    spare = path.with_name(f"{path.name}.{me.replace(':', '-')}")
    spare.write_text(me)
    os.replace(spare, path)
    time.sleep(settle_s)
    with contextlib.suppress(FileNotFoundError):
        return path.read_text() == me
    return False


def release(path: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        if path.read_text() == holder_name():
            path.unlink()


@contextlib.contextmanager
def heartbeat(path: Path, every_s: float = DEFAULT_HEARTBEAT_S) -> Iterator[None]:
    """Touch the claim ``path`` every ``every_s`` while the block runs; release it after."""
    done = threading.Event()

    def beat() -> None:
        while not done.wait(every_s):
            with contextlib.suppress(FileNotFoundError):
                os.utime(path)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        release(path)
