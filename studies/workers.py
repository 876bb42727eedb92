"""How a study's trials are shared between processes and machines.

- Before any worker starts, the study's missing trials are put in Optuna's queue: one per grid
  point not yet finished, or as many empty ones as a TPE or random study still needs (the
  sampler fills them in when a worker takes one). Running the same command again resumes: it
  queues only what is neither finished nor queued nor running.
- A worker takes queued trials until none is left and none is running elsewhere. ``--workers W``
  starts W worker processes; another machine with the same RDB URL (PostgreSQL) runs its own.
- Each running trial sends a heartbeat. A worker that dies (SIGKILL, a lost machine) stops
  beating; after the grace period another worker marks its trial failed, and Optuna's retry
  callback queues the same parameters again, so the study still completes and a finished trial
  is never lost (it is in the storage the moment it finishes).
- A worker stops as at Ctrl-C on the first SIGINT or SIGTERM, or when its parent dies: its
  trial is marked failed (the same command runs it again) and its run folder completed.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing
import os
import signal
import socket
import sys
import time
import zlib
from datetime import datetime
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from safedrl.child_process import end_with_parent
from safedrl.errors import DiskFull, UsageError, is_disk_full
from safedrl.seeding import single_thread_torch
from studies.definition import StudyDef, study_name
from studies.objective import make_objective, skipped, study_pruner, study_sampler
from studies.presentation import DONE, trial_line
from studies.storage import artifact_dir, open_storage

LIVE = (TrialState.WAITING, TrialState.RUNNING)  # queued or taken: a resume does not queue it


def sampler_seed(study: optuna.Study, worker: int | None) -> int:
    """Reproducible for one worker on one machine (the trials so far); apart from every other
    process for several (their host, pid and index)."""
    n = len(study.get_trials(deepcopy=False))
    if worker is None:
        return n
    return zlib.crc32(f"{socket.gethostname()}:{os.getpid()}:{worker}:{n}".encode())


def _grid_points(defn: StudyDef) -> list[dict[str, Any]]:
    return [dict(zip(defn.grid, combo, strict=True))
            for combo in itertools.product(*defn.grid.values())]


def _queued_params(trial: optuna.trial.FrozenTrial) -> dict[str, Any]:
    return trial.params or trial.system_attrs.get("fixed_params", {})


def _log(message: str) -> None:
    with contextlib.suppress(OSError):  # a worker outliving the terminal it printed to
        print(message, file=sys.stderr, flush=True)


class _NoInterruptTracebacks(logging.Filter):
    """Optuna logs a trial stopped by Ctrl-C or SIGTERM as a failure, with the traceback of
    the KeyboardInterrupt, then its value; the stop has its own line (see ``work``)."""

    def __init__(self) -> None:
        super().__init__()
        self._follows: str | None = None  # the start of the record that comes after one dropped

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if self._follows is not None and message.startswith(self._follows):
            self._follows = None
            return False
        if record.exc_info and isinstance(record.exc_info[1], KeyboardInterrupt):
            self._follows = message.split(" failed with parameters")[0] + " failed with value"
            return False
        return True


def quiet_optuna() -> None:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    for handler in logging.getLogger("optuna").handlers:
        if not any(isinstance(f, _NoInterruptTracebacks) for f in handler.filters):
            handler.addFilter(_NoInterruptTracebacks())


def _needed(study: optuna.Study, defn: StudyDef, counted: tuple[TrialState, ...]
            ) -> list[dict[str, Any]]:
    """The trials the study still needs, when a trial in a ``counted`` state counts as had:
    the grid points without one, or as many empty trials (the sampler fills them) as a TPE or
    random study lacks."""
    trials = [t for t in study.get_trials(deepcopy=False)
              if t.state in counted and not skipped(t)]
    if defn.sampler == "grid":
        had = [_queued_params(t) for t in trials]
        return [p for p in _grid_points(defn) if p not in had]
    return [{} for _ in range(defn.n_trials - len(trials))]


def queue_missing_trials(study: optuna.Study, defn: StudyDef) -> int:
    """Queue what the study still needs (see the module docstring); returns how many."""
    from optuna.storages import fail_stale_trials

    fail_stale_trials(study)  # a dead worker's trial is failed and queued again first
    missing = _needed(study, defn, DONE + LIVE)
    for params in missing:
        study.enqueue_trial(params, user_attrs={"queued": True})
    return len(missing)


def unfinished(study: optuna.Study, defn: StudyDef) -> int:
    """Trials the study still needs: grid points, or TPE/random trials, not yet finished."""
    return len(_needed(study, defn, DONE))


def still_running(study: optuna.Study) -> int:
    """Trials marked running: once this process's workers are done, another process's (on
    another machine, or one gone from a journal file, which has no heartbeat to tell)."""
    return len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))


def _states(study: optuna.Study) -> dict[TrialState, int]:
    counts: dict[TrialState, int] = {}
    for t in study.get_trials(deepcopy=False):
        counts[t.state] = counts.get(t.state, 0) + 1
    return counts


def work(study: optuna.Study, defn: StudyDef, runs_root: Path, progress: bool,
         artifacts: Path, heartbeat: bool, label: str = "", seed_workers: int = 1,
         bars: bool = True, eval_processes: int | None = None) -> int:
    """Take queued trials until none is queued or running; returns how many this one ran.
    ``seed_workers`` > 1: each trial's seeds train that many at a time in processes."""
    from optuna.storages import fail_stale_trials

    name = study.study_name
    # A stop that a finalizer swallowed is raised again at the trial's next evaluation.
    trial_objective = make_objective(defn, name, runs_root, progress, artifacts,
                                     check_stop=_DEFERRED_STOP.check, seed_workers=seed_workers,
                                     bars=bars, label=label, eval_processes=eval_processes)
    disk_full: list[DiskFull] = []

    def objective(trial: optuna.Trial) -> float | tuple[float, float]:
        # Optuna fails a trial on any exception and goes on; a full disk must stop the worker
        # instead, or every trial after it fails the same way.
        # Named before the held stop comes: the trial is this worker's from its first line.
        trial.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
        _DEFERRED_STOP.release()
        try:
            return trial_objective(trial)
        except DiskFull as exc:
            disk_full.append(exc)
            raise
        except OSError as exc:  # a write outside the run's own handling (config, artifacts)
            if is_disk_full(exc):
                where = f" writing {exc.filename!r}" if exc.filename else ""
                disk_full.append(DiskFull(f"disk full{where}: {exc.strerror}; the study "
                                          "stopped, what was written is kept"))
            raise
        finally:
            _DEFERRED_STOP.hold()  # while Optuna records the result

    ran = 0
    while True:
        _DEFERRED_STOP.check()
        states = _states(study)
        if states.get(TrialState.WAITING):
            failed_before = _failed_here(study)
            try:
                _DEFERRED_STOP.hold()
                try:
                    study.optimize(objective, n_trials=1, catch=(Exception,))
                except (optuna.exceptions.UpdateFinishedTrialError, ValueError) as exc:
                    # The trial was finished by another worker (taken for dead): go on.
                    _log(f"{label}a trial was ended elsewhere while it ran here: {exc}")
                _DEFERRED_STOP.release()  # a stop held back meanwhile stops here
                if disk_full:
                    raise disk_full[0]
            except KeyboardInterrupt:
                _DEFERRED_STOP.clear()
                _fail_running_of(study, [os.getpid()])
                _log(f"{label}{_stopped(study, failed_before)}")
                raise Stopped from None
            ran += 1
            _log_trial(study, label)
            continue
        if not states.get(TrialState.RUNNING):
            return ran
        if heartbeat:
            # Another worker's trial is running: if that worker died, its heartbeat stops,
            # the trial is failed and queued again here, and this worker runs it.
            time.sleep(1.0)
            fail_stale_trials(study)
        elif _running_on_this_machine(study):
            # No heartbeat (a journal file), but its worker is a live process here: wait for
            # its result, so that this one's table and count include it.
            time.sleep(1.0)
        else:
            return ran


class Stopped(KeyboardInterrupt):
    """A stop (Ctrl-C, SIGTERM, the parent's death) after its one line was printed."""


def _mine(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    return [t for t in study.get_trials(deepcopy=False)
            if t.state != TrialState.WAITING and t.user_attrs.get("worker", "").endswith(
                f":{os.getpid()}")]


def _fail_running_of(study: optuna.Study, pids: list[int]) -> None:
    """Mark failed what the workers ``pids`` leave RUNNING, so that the next command queues it
    again: a trial of this worker stopped outside its objective (Optuna fails the one whose
    objective was stopped), or of a worker killed, which cannot do it itself."""
    with contextlib.suppress(Exception):  # the storage is gone too: nothing more to do here
        ends = tuple(f":{pid}" for pid in pids)
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
            if t.user_attrs.get("worker", "").endswith(ends):
                with contextlib.suppress(Exception):  # finished meanwhile
                    study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)


def _failed_here(study: optuna.Study) -> dict[int, dict[str, Any]]:
    """This process's failed trials: number → parameters."""
    return {t.number: t.params for t in _mine(study) if t.state == TrialState.FAIL}


def _stopped(study: optuna.Study, failed_before: dict[int, dict[str, Any]]) -> str:
    """The line a stopped worker prints: which trial it left, and what becomes of it."""
    try:
        left = {n: p for n, p in _failed_here(study).items() if n not in failed_before}
    except Exception:  # the storage is gone too: say what is known
        left = {}
    if not left:
        return "stopped"
    number = max(left)
    return (f"stopped: trial {number} {left[number]} is marked failed; the same command runs "
            "it again")


def _running_on_this_machine(study: optuna.Study) -> bool:
    """Whether another live process on this machine runs one of the study's trials (or has
    just taken one, and not yet named itself on it)."""
    host = socket.gethostname()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = t.user_attrs.get("worker")
        if worker is None:
            started = t.datetime_start
            if started is not None and (datetime.now() - started).total_seconds() < 30:
                return True
            continue
        where, _, pid = worker.rpartition(":")
        if where == host and pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's: alive
        return True
    return True


def _log_trial(study: optuna.Study, label: str) -> None:
    mine = _mine(study)
    if not mine:
        return
    _log(trial_line(max(mine, key=lambda t: t.number), label))


def _worker_main(defn: StudyDef, url: str, runs_root: str, heartbeat_s: float,
                 index: int, parent: int, seed_workers: int = 1, progress: bool = False,
                 eval_processes: int | None = None) -> None:
    label = f"[worker {index}] "
    _stop_once()
    end_with_parent(parent)
    # Started with these blocked (see run_workers): one sent while this process was still
    # starting is delivered now, inside the try below.
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
        single_thread_torch()
        quiet_optuna()
        storage = open_storage(url, heartbeat_s)
        study = optuna.load_study(study_name=study_name(defn), storage=storage,
                                  pruner=study_pruner(defn))
        study.sampler = study_sampler(defn, sampler_seed(study, index))
        # No bars here: several workers' would interleave; a line per evaluation instead.
        work(study, defn, Path(runs_root), progress, artifact_dir(url),
             isinstance(storage, optuna.storages.RDBStorage), label=label,
             seed_workers=seed_workers, bars=False, eval_processes=eval_processes)
    except Stopped:
        sys.exit(130)
    except KeyboardInterrupt:
        _log(f"{label}stopped")
        sys.exit(130)
    except UsageError as exc:
        _log(f"{label}safedrl: error: {exc}")
        sys.exit(2)
    except DiskFull as exc:
        _log(f"{label}safedrl: error: {exc}")
        sys.exit(1)


class _DeferredStop:
    """A worker's stop, held back while Optuna takes a trial or records one: a KeyboardInterrupt
    there (after the trial is RUNNING, before or after the objective) would leave it RUNNING
    for good. And remembered: one raised inside a finalizer (a garbage-collection callback)
    is swallowed by Python, so the next safe point (an evaluation, the next trial) raises it
    again."""

    def __init__(self) -> None:
        self.holding = False
        self.requested = False

    def stop(self) -> None:
        self.requested = True
        if not self.holding:
            raise KeyboardInterrupt

    def hold(self) -> None:
        self.holding = True

    def release(self) -> None:
        """Stop now if a stop came while held."""
        self.holding = False
        self.check()

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    def clear(self) -> None:
        self.holding = self.requested = False


_DEFERRED_STOP = _DeferredStop()


def _stop_once() -> None:
    """The first SIGINT or SIGTERM stops this worker as at Ctrl-C (its trial is marked failed,
    its run folder completed); later ones, from the parent, its death watch or the terminal,
    are ignored rather than break that clean-up. The parent kills a worker that hangs."""
    def stop(signum, frame) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _DEFERRED_STOP.stop()

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    # A stop raised inside a finalizer is swallowed by Python with an "Exception ignored"
    # traceback; it is remembered and raised again at a safe point, so say nothing of it.
    default_hook = sys.unraisablehook

    def quiet_stops(unraisable) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            default_hook(unraisable)

    sys.unraisablehook = quiet_stops


STOP_WAIT_S = 30.0  # for stopped workers to complete their run folders, before they are killed


def run_workers(defn: StudyDef, url: str, runs_root: str | Path, heartbeat_s: float,
                 workers: int, seed_workers: int = 1, progress: bool = False,
                 eval_processes: int | None = None) -> None:
    # spawn, not fork: torch and PyBullet hold threads and state a fork would copy half-made.
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_main,
                         args=(defn, url, str(runs_root), heartbeat_s, i, os.getpid(),
                               seed_workers, progress, eval_processes),
                         name=f"study-worker-{i}") for i in range(workers)]
    stopping = False

    # A SIGTERM (a scheduler, `timeout`, `kill PID`) or a SIGINT sent to this process alone
    # must stop the workers too, not leave them training: each is asked to stop as at Ctrl-C
    # (its trial is marked failed, its run folder completed; a worker heeds the first ask).
    def stop_workers(signum, frame) -> None:
        nonlocal stopping
        _ask_to_stop(procs)
        if not stopping:
            stopping = True
            raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop_workers)
    try:
        # The workers inherit the blocked signals: a stop that comes while one is starting
        # waits until it can stop cleanly, instead of breaking its start-up with a traceback.
        # Multiprocessing's resource tracker is started first: its start unblocks them.
        from multiprocessing import resource_tracker

        resource_tracker.ensure_running()
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            for p in procs:
                p.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        _log(f"started {workers} workers: pids {', '.join(str(p.pid) for p in procs)}")
        for p in procs:
            p.join()
    except KeyboardInterrupt:
        stopping = True
        _ask_to_stop(procs)  # a Ctrl-C at the terminal reached them already: no matter
        try:
            deadline = time.monotonic() + STOP_WAIT_S
            for p in procs:
                if p.pid is not None:
                    p.join(timeout=max(0.0, deadline - time.monotonic()))
        except KeyboardInterrupt:  # a second Ctrl-C: stop waiting
            pass
        killed = []
        for i, p in enumerate(procs):
            if p.pid is not None and p.is_alive():
                p.kill()
                p.join(timeout=5)
                killed.append(p.pid)
                _log(f"worker {i} (pid {p.pid}) did not stop: killed; its trial is run again "
                     "by running the same command again")
        if killed:
            _fail_trials_of(defn, url, heartbeat_s, killed)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    for i, p in enumerate(procs):
        if p.exitcode:
            how = f"signal {-p.exitcode}" if p.exitcode < 0 else f"exit status {p.exitcode}"
            _log(f"worker {i} (pid {p.pid}) ended with {how}; its trial is run again by a "
                 "worker still alive, or by running the same command again")


def _fail_trials_of(defn: StudyDef, url: str, heartbeat_s: float, pids: list[int]) -> None:
    """For the parent, which holds no study: a later heartbeat check fails what this misses."""
    with contextlib.suppress(Exception):
        _fail_running_of(optuna.load_study(study_name=study_name(defn),
                                           storage=open_storage(url, heartbeat_s)), pids)


def _ask_to_stop(procs: list[multiprocessing.process.BaseProcess]) -> None:
    for p in procs:
        if p.pid is not None and p.is_alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGINT)

