"""Claims on a campaign's jobs, so that several processes (on one machine, or on machines that
share the campaign folder) can run the same command and split the work without a scheduler.

- **Claim.** ``<claims>/<job>.claim`` is created exclusively (``O_CREAT | O_EXCL``, atomic on a
  local file system and on NFSv3+), holding the holder's token (host, pid and a random part, so
  two containers with one hostname and pid differ) and its heartbeat interval.
- **Heartbeat.** The holder touches the file every interval while it works, and checks on each
  beat that the token in it is still its own; if not, it has lost the job (``Claim.lost``) and
  must stop. It removes the file when done.
- **Takeover.** A claim untouched for three of *its holder's* intervals belongs to a process
  that died (killed, its machine lost). The next process to look renames that file to a name of
  its own (of two processes renaming one file, one gets it) and checks that what it moved is the
  stale claim it saw; then it creates a claim of its own, exclusively as ever. Had it moved a
  fresh claim instead (someone took over first), it puts it back and leaves the job.
- **Clocks.** Staleness compares this machine's clock with the file's modification time, which
  on a network file system is the server's: the machines' clocks must agree to well within
  three intervals (NTP does).

What a finished job produced is the job's own business (a run folder's ``summary.json``); a
claim only says who is working on it now.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_HEARTBEAT_S = 60.0
STALE_BEATS = 3  # heartbeats without a touch before a claim is taken for dead
TOKEN = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"  # this process


def _write_new(path: Path, heartbeat_s: float) -> bool:
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    try:
        with os.fdopen(fd, "w") as f:
            f.write(f"{TOKEN} {heartbeat_s:g}")
    except OSError:  # a full disk: leave no empty claim behind
        path.unlink(missing_ok=True)
        raise
    return True


def _read(path: Path) -> tuple[str, float] | None:
    """(token, heartbeat seconds) of a claim file; None when it is gone or half written."""
    try:
        token, _, beat = path.read_text().partition(" ")
        return token, float(beat)
    except (FileNotFoundError, ValueError):
        return None


def try_claim(path: Path, heartbeat_s: float = DEFAULT_HEARTBEAT_S) -> bool:
    """Claim the job of ``path`` for this process; False when another live process holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if _write_new(path, heartbeat_s):
        return True
    seen = _read(path)
    try:
        touched = path.stat().st_mtime
    except FileNotFoundError:  # released between our two looks: try once more
        return _write_new(path, heartbeat_s)
    # An unreadable claim (cut short while written) is judged by our own interval.
    if time.time() - touched < STALE_BEATS * (heartbeat_s if seen is None else seen[1]):
        return False  # alive
    moved = path.with_name(f"{path.name}.{TOKEN.replace(':', '-')}")
    try:
        os.rename(path, moved)
    except FileNotFoundError:
        return False  # another process moved it first
    if _read(moved) != seen or moved.stat().st_mtime > touched:
        # A claim made, or touched by a late holder, since we looked: give it back, unless a
        # third process has claimed the job meanwhile (its claim stands; the one we moved
        # learns on its next beat that it lost the job).
        with contextlib.suppress(FileExistsError):
            os.link(moved, path)
        moved.unlink()
        return False
    moved.unlink()
    return _write_new(path, heartbeat_s)


def owns(path: Path) -> bool:
    found = _read(path)
    return found is not None and found[0] == TOKEN


def release(path: Path) -> None:
    if owns(path):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@dataclass
class Claim:
    """A held claim while its job runs: ``lost`` is set when another process took it over."""

    path: Path
    lost: threading.Event = field(default_factory=threading.Event)


@contextlib.contextmanager
def heartbeat(path: Path, every_s: float = DEFAULT_HEARTBEAT_S) -> Iterator[Claim]:
    """Touch the claim ``path`` every ``every_s`` while the block runs, checking it is still
    ours (``Claim.lost`` otherwise); release it after."""
    claim = Claim(path)
    done = threading.Event()

    def beat() -> None:
        while not done.wait(every_s):
            try:
                found = _read(path)
                if found is not None and found[0] != TOKEN:
                    claim.lost.set()
                    return
                os.utime(path)
            except OSError:  # gone for a moment, or a file system hiccup: beat again later
                continue

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        yield claim
    finally:
        done.set()
        thread.join()
        release(path)
