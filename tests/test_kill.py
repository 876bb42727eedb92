"""What needs a real process: kill -9 and a double Ctrl-C during a run, and a standard output
that is full or closed (issue 11)."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "safedrl.cli"]
# A long run that evaluates (and so flushes and checkpoints) every 1,000 steps: the kill lands
# long before its end.
LONG_RUN = ["train", "ppo", "cartpole", "--steps", "100000", "--set", "n_steps=256",
            "--eval-every", "1000", "--eval-episodes", "1", "--quiet", "--no-tensorboard"]


def _start(run: Path) -> subprocess.Popen:
    return subprocess.Popen([*CLI, *LONG_RUN, "--out", str(run)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _wait_for_an_evaluation(proc: subprocess.Popen, run: Path, timeout: float = 60.0) -> None:
    metrics = run / "metrics.csv"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        # An evaluation writes its metrics row, then its checkpoint: wait for both.
        if (metrics.is_file() and len(metrics.read_text().splitlines()) >= 2
                and (run / "checkpoint.pt").is_file()):
            return
        if proc.poll() is not None:
            pytest.fail(f"the run ended early: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail("no evaluation within the timeout")


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_kill_9_loses_no_row_before_the_last_evaluation(tmp_path):
    run = tmp_path / "run"
    proc = _start(run)
    try:
        _wait_for_an_evaluation(proc, run)
    finally:
        proc.kill()  # SIGKILL: no handler runs, nothing is flushed on the way out
        proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    evaluated = int(_rows(run / "metrics.csv")[0]["step"])
    episodes = _rows(run / "episodes.csv")
    diagnostics = _rows(run / "diagnostics.csv")
    # Every episode and diagnostic up to the evaluation made it to the disk.
    assert episodes and int(episodes[-1]["step"]) <= evaluated
    assert sum(int(r["length"]) for r in episodes) > evaluated - 500  # none missing
    assert diagnostics and {int(r["step"]) for r in diagnostics} >= {evaluated}
    from safedrl.checkpoint import load_checkpoint

    assert load_checkpoint(run / "checkpoint.pt")["steps"] >= evaluated


def test_a_second_ctrl_c_does_not_cut_the_run_folder_short(tmp_path):
    run = tmp_path / "run"
    proc = _start(run)
    try:
        _wait_for_an_evaluation(proc, run)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.1)  # while the last checkpoint, summary.json and the plot are written
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert (run / "learning_curve.png").stat().st_size > 0
    assert "interrupted:" in out


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
@pytest.mark.parametrize("argv", [["list"],
                                  ["eval", "rule", "cartpole", "--episodes", "1", "--json"]])
def test_a_full_standard_output_is_one_line_and_exit_2(tmp_path, argv):
    with open("/dev/full", "w") as full:
        proc = subprocess.run([*CLI, *argv], stdout=full, stderr=subprocess.PIPE, text=True,
                              cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "safedrl: error: cannot write to standard output: No space left on device"]


def test_a_reader_that_left_is_no_error(tmp_path):
    # `safedrl list | head`: the pipe's reader is gone before the command writes.
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([*CLI, "list"], stdout=write, stderr=subprocess.PIPE, text=True,
                              cwd=tmp_path)
    finally:
        os.close(write)
    assert proc.returncode == 0 and proc.stderr == ""


def test_a_closed_standard_output_is_no_error(tmp_path):
    # `safedrl list >&-`: Python starts with sys.stdout None; what would print goes nowhere.
    proc = subprocess.run([*CLI, "list"], stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                          preexec_fn=lambda: os.close(1))
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr


def _small_disk_run(tmp_path: Path, size: str) -> subprocess.CompletedProcess | None:
    """Train on a tmpfs of ``size`` in a private mount namespace; None where that is not
    allowed (not root, no unshare)."""
    disk = tmp_path / "small"
    disk.mkdir()
    train = " ".join([*CLI, "train", "dqn", "cartpole", "--steps", "400", "--quiet",
                      "--no-tensorboard", "--out", str(disk / "run")])
    probe = subprocess.run(["unshare", "-m", "sh", "-c", f"mount -t tmpfs tmpfs {disk}"],
                           capture_output=True)
    if probe.returncode != 0:
        return None
    return subprocess.run(["unshare", "-m", "sh", "-c",
                           f"mount -t tmpfs -o size={size} tmpfs {disk} && {train}; "
                           f"rc=$?; ls {disk}/run; exit $rc"],
                          capture_output=True, text=True, timeout=300)


def test_a_really_full_disk_is_one_line_and_exit_1(tmp_path):
    # A real full disk, not a mocked one: torch.save hides ENOSPC in a RuntimeError unless the
    # checkpoint is serialised before it is written.
    proc = _small_disk_run(tmp_path, "300k")
    if proc is None:
        pytest.skip("needs root and unshare to mount a small tmpfs")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("safedrl: error: disk full"), \
        proc.stderr


def _spawned_children(parent: int) -> list[int]:
    children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
    return [int(c) for c in children
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


def _has_loaded(pid: int, library: str) -> bool:
    try:
        return library in Path(f"/proc/{pid}/maps").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False


def _compare_with_seed_processes_importing(tmp_path: Path) -> tuple[subprocess.Popen,
                                                                    list[int]]:
    """A compare with two seed processes, returned once both are inside their imports (numpy
    loaded, torch not yet done); it runs in its own process group, which a Ctrl-C then reaches
    alone."""
    proc = subprocess.Popen(
        [*CLI, "compare", "cartpole", "--deciders", "dqn", "--train-steps", "20000",
         "--seeds", "2", "--workers", "2", "--episodes", "2", "--out", str(tmp_path / "c"),
         "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    deadline = time.monotonic() + 120
    children: list[int] = []
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        children = _spawned_children(proc.pid)
        if len(children) == 2 and all(_has_loaded(c, "numpy") for c in children):
            break
        time.sleep(0.01)
    assert len(children) == 2, children
    return proc, children


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_ctrl_c_that_ends_a_seed_process_first_is_a_stop_not_a_crash(tmp_path):
    """The terminal's Ctrl-C reaches the parent and its seed processes together; under load
    a seed process can end of it (exit 130) before the parent heeds its own, and the pool
    then reports itself broken. Sent to one seed process alone, that order is certain: the
    run still ends with its one line and 130, without a BrokenProcessPool traceback."""
    proc, children = _compare_with_seed_processes_importing(tmp_path)
    os.kill(children[0], signal.SIGINT)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "BrokenProcessPool" not in err, err
    assert "interrupted" in err, err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm", "sigkill"])
def test_a_stop_while_the_seed_processes_start_is_quiet(tmp_path, stop):
    """A stop that comes while compare's training processes still import torch: a Ctrl-C at
    the terminal reaches them too, a SIGTERM only the parent. Either way the run ends with its
    one line and 130, and no process prints a traceback from inside its imports. After a
    SIGKILL of the parent they end by themselves, once their imports are done."""
    proc, children = _compare_with_seed_processes_importing(tmp_path)
    if stop == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGKILL if stop == "sigkill" else signal.SIGTERM)
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == (-signal.SIGKILL if stop == "sigkill" else 130), err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    deadline = time.monotonic() + 60
    while any(Path(f"/proc/{c}").exists() for c in children) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(Path(f"/proc/{c}").exists() for c in children), "a seed process outlived it"
