"""What the campaign scripts share: a training run that is kept when finished, goes on from its
``resume.pt`` when stopped after an evaluation (``safedrl train --resume``), and starts again
otherwise; and a child process that a stop request ends."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol


class StopSignal(Protocol):
    """What asks a child to stop: ``wait(timeout)`` is True once it is set (threading.Event)."""

    def wait(self, timeout: float) -> bool: ...


TERMINAL = ("finished", "diverged")  # a result: a diverged run is counted, never trained again
STOPPED = -15  # run_child's code for a child never started because the stop was set


def status(folder: Path) -> str | None:
    """The run's ``summary.json`` status (finished, diverged, interrupted …), None without one."""
    summary = folder / "summary.json"
    if not summary.is_file():
        return None
    try:
        return json.loads(summary.read_text()).get("status")
    except json.JSONDecodeError:  # cut short while written: as if there were none
        return None


def finished(folder: Path) -> bool:
    return status(folder) == "finished"


def run_child(cmd: Sequence[str], log: Path, stop: StopSignal | None = None) -> int:
    """Run ``cmd`` with its output appended to ``log``; its exit code. When ``stop`` is set the
    child is asked to stop (SIGTERM: ``safedrl train`` then keeps a resume point) and waited
    for."""
    if stop is not None and stop.wait(0.0):
        return STOPPED
    with open(log, "a") as out:
        child = subprocess.Popen(list(cmd), stdout=out, stderr=subprocess.STDOUT)
        try:
            if stop is None:
                return child.wait()
            while child.poll() is None:
                if stop.wait(0.5):
                    child.terminate()
                    break
            return _wait_or_kill(child)
        finally:
            if child.poll() is None:  # this thread itself was interrupted
                child.terminate()
                _wait_or_kill(child)


def _wait_or_kill(child: subprocess.Popen, grace_s: float = 60.0) -> int:
    """The child's exit code, killed if it has not ended ``grace_s`` after it was asked to."""
    try:
        return child.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        child.kill()
        return child.wait()


def train_resumably(folder: Path, train_args: list[str], log: Path,
                    stop: StopSignal | None = None) -> tuple[int, float]:
    """Run ``safedrl train TRAIN_ARGS --out FOLDER`` (or resume it), its output appended to
    ``log`` (a resumed run keeps the log of its start); (exit code, wall seconds). The caller
    checks :func:`finished` first. ``stop``: as :func:`run_child`."""
    start = time.perf_counter()
    if (folder / "resume.pt").is_file():  # stopped after an evaluation: go on from there
        cmd = [sys.executable, "-m", "safedrl.cli", "train", "--resume", str(folder)]
    else:
        if folder.exists():
            shutil.rmtree(folder)  # stopped before its first evaluation: start again
        folder.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "safedrl.cli", "train", *train_args, "--out", str(folder)]
    code = run_child(cmd, log, stop)
    return code, time.perf_counter() - start
