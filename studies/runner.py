"""Running a study with Optuna: one trial trains the agent on each of its seeds.

The trial's value is the mean final return over its seeds, each certified on
``certify_episodes`` fresh episodes; its safety constraint, stored for Optuna's constraints
mechanism, is (violation bound − ε), so the best trial reported is the best *safe* one. Every
periodic evaluation is reported to Optuna as an intermediate value (at the trial's cumulative
env step over its seeds), so the study's pruner can stop a bad trial early.

How the work is shared, on one machine or many:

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
- A diverging trial (a non-finite loss or return) is ended as *pruned* with the reason in its
  ``failure`` attribute: the same parameters would diverge again, so a resume does not rerun it.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import math
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
import uuid
import zlib
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from controllers import make_controller
from envs import make_env
from safedrl.errors import DiskFull, UsageError, is_disk_full
from safedrl.evaluation import evaluate
from safedrl.seeding import single_thread_torch
from safedrl.training import prepare_run, train
from studies.definition import StudyDef
from studies.storage import (
    DEFAULT_HEARTBEAT_S,
    DEFAULT_STORAGE,
    artifact_dir,
    open_storage,
    study_lock,
)

__all__ = ["DEFAULT_STORAGE", "artifact_dir", "open_storage", "run_study", "study_name"]

CONSTRAINT_ATTR = "constraint"
CERTIFY_SEED = 2_000_000  # final evaluation episodes, apart from training and periodic evals
DONE = (TrialState.COMPLETE, TrialState.PRUNED)
LIVE = (TrialState.WAITING, TrialState.RUNNING)


def study_name(defn: StudyDef) -> str:
    return f"{defn.name}:{defn.agent}:{defn.env}"


def _constraints(trial: optuna.trial.FrozenTrial) -> list[float]:
    return trial.user_attrs.get(CONSTRAINT_ATTR, [1.0])


def is_safe_trial(trial: optuna.trial.FrozenTrial) -> bool:
    """Every constraint (violation bound − ε) satisfied."""
    return all(c <= 0 for c in _constraints(trial))


def _skipped(trial: optuna.trial.FrozenTrial) -> bool:
    return "skipped" in trial.user_attrs


def _sampler(defn: StudyDef, seed: int = 0) -> optuna.samplers.BaseSampler:
    """The study's sampler. ``seed`` must differ between the processes of one study (and
    between a run and its resume), or they would all draw the same parameters."""
    if defn.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=seed, constraints_func=_constraints)
    # Grid points arrive as queued trials with fixed parameters, so any sampler serves them.
    return optuna.samplers.RandomSampler(seed=seed)


def _sampler_seed(study: optuna.Study, worker: int | None) -> int:
    """Reproducible for one worker on one machine (the trials so far); apart from every other
    process for several (their host, pid and index)."""
    n = len(study.get_trials(deepcopy=False))
    if worker is None:
        return n
    return zlib.crc32(f"{socket.gethostname()}:{os.getpid()}:{worker}:{n}".encode())


def _pruner(defn: StudyDef) -> optuna.pruners.BasePruner:
    if defn.pruner == "median":
        # Compare only after a quarter of the first seed's budget, against two finished trials.
        return optuna.pruners.MedianPruner(n_startup_trials=2,
                                           n_warmup_steps=max(1, defn.steps // 4))
    if defn.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=max(1, defn.steps // 4),
                                              max_resource=defn.steps * defn.seeds)
    return optuna.pruners.NopPruner()


def _suggest(trial: optuna.Trial, defn: StudyDef) -> dict[str, Any]:
    params = {}
    for p in defn.space:
        if p.values is not None:
            params[p.name] = trial.suggest_categorical(p.name, list(p.values))
        elif p.integer:
            params[p.name] = trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
        else:
            params[p.name] = trial.suggest_float(p.name, float(p.low), float(p.high), log=p.log)
    return params


def _grid_points(defn: StudyDef) -> list[dict[str, Any]]:
    import itertools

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


def _quiet_optuna() -> None:
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    for handler in logging.getLogger("optuna").handlers:
        if not any(isinstance(f, _NoInterruptTracebacks) for f in handler.filters):
            handler.addFilter(_NoInterruptTracebacks())


def _objective(defn: StudyDef, name: str, runs_root: Path, progress: bool, artifacts: Path
               ) -> Callable[[optuna.Trial], float]:
    def objective(trial: optuna.Trial) -> float:
        if not trial.user_attrs.get("queued"):
            # Another worker took the last queued trial between our look and our ask.
            trial.set_user_attr("skipped", "no queued trial was left for this worker")
            raise optuna.TrialPruned("skipped")
        params = _suggest(trial, defn)  # work() has named this trial's worker already
        overrides = {**defn.fixed, **params}
        returns, costs, bounds, violations, conv, dirs = [], [], [], [], [], []
        start = time.perf_counter()
        for index in range(defn.seeds):
            # The study's tag keeps the folders of one study apart from those of a study of
            # the same name in another storage (both number their trials from 0).
            out = (runs_root / name.replace(":", "_") / trial.study.user_attrs["run_tag"]
                   / f"trial{trial.number:04d}" / f"seed{index}").resolve()
            spec = prepare_run(defn.agent, defn.env, defn.steps, index, overrides=overrides,
                               out=out, eval_every=defn.eval_every,
                               eval_episodes=defn.eval_episodes, progress=progress,
                               env_maker=make_env, backup_maker=make_controller)
            offset = index * defn.steps

            def report(row: dict[str, float], offset: int = offset) -> str | None:
                _DEFERRED_STOP.check()  # a worker's stop that a finalizer swallowed
                step = offset + int(row["step"])
                try:
                    if math.isfinite(row["return_mean"]):
                        trial.report(row["return_mean"], step)
                except optuna.exceptions.UpdateFinishedTrialError:
                    # Another worker took this one for dead (a pause longer than the grace
                    # period) and queued it again: stop; the retry runs it.
                    return "taken for dead by another worker; its retry runs it"
                if trial.should_prune():
                    return (f"pruned at step {step:,} of {defn.steps * defn.seeds:,}: "
                            f"return {row['return_mean']:.1f}")
                return None

            result = train(spec, on_eval=report)
            dirs.append(str(out))
            trial.set_user_attr("run_dirs", dirs)
            _upload_curves(trial, out, artifacts)
            if result.status == "interrupted":
                raise KeyboardInterrupt
            if result.status in ("pruned", "diverged"):
                reason = result.summary["stop_reason"]
                if result.status == "diverged":
                    trial.set_user_attr("failure", f"diverged: {reason} (seed {index})")
                trial.set_user_attr("stop_reason", reason)
                trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
                raise optuna.TrialPruned(reason)
            # Certify the final policy on enough episodes for the bound to mean something
            # (0 violations in 59 episodes are needed to show P(violation) <= 0.05), on the
            # env as the agent is deployed: behind its shield when its config has one.
            env = spec.make_env()
            final = evaluate(result.agent, env, defn.certify_episodes, CERTIFY_SEED,
                             defn.agent, defn.env).summary(defn.epsilon)
            env.close()
            returns.append(final["return_mean"])
            costs.append(final["cost_mean"])
            bounds.append(final["violation_bound"])
            violations.append(int(final["violations"]))
            conv.append(result.summary["interactions_to_convergence"])
        value = float(np.mean(returns))
        bound = float(np.max(bounds))
        trial.set_user_attr("cost_mean", float(np.mean(costs)))
        trial.set_user_attr("violation_bound", bound)
        trial.set_user_attr("violations", violations)
        trial.set_user_attr("interactions_to_convergence", conv)
        trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
        trial.set_user_attr(CONSTRAINT_ATTR, [bound - defn.epsilon])
        if not math.isfinite(value):
            trial.set_user_attr("failure", "diverged: non-finite certified return")
            raise optuna.TrialPruned("diverged: non-finite certified return")
        return value

    return objective


def _upload_curves(trial: optuna.Trial, run_dir: Path, artifacts: Path) -> None:
    """The run's learning curve and metrics, attached to the trial for the dashboard."""
    from optuna.artifacts import FileSystemArtifactStore, upload_artifact

    artifacts.mkdir(parents=True, exist_ok=True)
    store = FileSystemArtifactStore(str(artifacts))
    for name in ("learning_curve.png", "metrics.csv"):
        path = run_dir / name
        if path.is_file():
            upload_artifact(artifact_store=store, file_path=str(path), study_or_trial=trial)


def _check_budget(study: optuna.Study, defn: StudyDef, name: str) -> None:
    budget = {"steps": defn.steps, "seeds": defn.seeds, "eval_episodes": defn.eval_episodes,
              "eval_every": defn.eval_every,
              "certify_episodes": defn.certify_episodes, "epsilon": defn.epsilon,
              "fixed": {k: str(v) for k, v in sorted(defn.fixed.items())}}
    stored = study.user_attrs.get("budget")
    if stored is not None and stored != budget:
        diff = ", ".join(f"{k}={stored.get(k)!r} (now {v!r})" for k, v in budget.items()
                         if stored.get(k) != v)
        raise UsageError(f"study {name!r} in this storage was run with other settings: {diff}; "
                         "run it with the same settings to resume, or give another --storage")
    if stored is None:
        study.set_user_attr("budget", budget)
        study.set_user_attr("definition", str(defn.path))


def _needed(study: optuna.Study, defn: StudyDef, counted: tuple[TrialState, ...]
            ) -> list[dict[str, Any]]:
    """The trials the study still needs, when a trial in a ``counted`` state counts as had:
    the grid points without one, or as many empty trials (the sampler fills them) as a TPE or
    random study lacks."""
    trials = [t for t in study.get_trials(deepcopy=False)
              if t.state in counted and not _skipped(t)]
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


def _states(study: optuna.Study) -> dict[TrialState, int]:
    counts: dict[TrialState, int] = {}
    for t in study.get_trials(deepcopy=False):
        counts[t.state] = counts.get(t.state, 0) + 1
    return counts


def work(study: optuna.Study, defn: StudyDef, runs_root: Path, progress: bool,
         artifacts: Path, heartbeat: bool, label: str = "") -> int:
    """Take queued trials until none is queued or running; returns how many this one ran."""
    from optuna.storages import fail_stale_trials

    name = study.study_name
    trial_objective = _objective(defn, name, runs_root, progress, artifacts)
    disk_full: list[DiskFull] = []

    def objective(trial: optuna.Trial) -> float:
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
    t = max(mine, key=lambda t: t.number)
    state = _state_name(t)
    value = f"return {t.value:.1f}" if t.value is not None else t.user_attrs.get(
        "failure", t.user_attrs.get("stop_reason", ""))
    _log(f"{label}trial {t.number} {t.params}: {state}, {value} "
         f"({t.user_attrs.get('wall_s', 0):.0f} s)")


def _worker_main(defn: StudyDef, url: str, runs_root: str, heartbeat_s: float,
                 index: int, parent: int) -> None:
    label = f"[worker {index}] "
    _stop_once()
    _end_with(parent)
    # Started with these blocked (see _run_workers): one sent while this process was still
    # starting is delivered now, inside the try below.
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
        single_thread_torch()
        _quiet_optuna()
        storage = open_storage(url, heartbeat_s)
        study = optuna.load_study(study_name=study_name(defn), storage=storage,
                                  pruner=_pruner(defn))
        study.sampler = _sampler(defn, _sampler_seed(study, index))
        work(study, defn, Path(runs_root), False, artifact_dir(url),
             isinstance(storage, optuna.storages.RDBStorage), label=label)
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


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _end_with(parent: int) -> None:
    """Stop this worker (SIGINT, as at Ctrl-C) when its parent dies, even by SIGKILL, rather
    than leave it training with no one to wait for it: the kernel's parent-death signal on
    Linux, and a thread watching the parent's pid where that is missing or came too late."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGINT)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def run_study(defn: StudyDef, storage: str = DEFAULT_STORAGE,
              runs_root: str | Path = "runs/studies", progress: bool = True,
              workers: int = 1, heartbeat_s: float = DEFAULT_HEARTBEAT_S) -> optuna.Study:
    """Create or resume the study, queue its missing trials and run them with ``workers``
    processes (1: in this process)."""
    if workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    _quiet_optuna()
    opened = open_storage(storage, heartbeat_s)
    name = study_name(defn)
    study = optuna.create_study(study_name=name, storage=opened, pruner=_pruner(defn),
                                direction="maximize", load_if_exists=True)
    with study_lock(opened, storage, name):
        _check_budget(study, defn, name)
        _check_heartbeat(study, name, heartbeat_s)
        if "run_tag" not in study.user_attrs:
            study.set_user_attr("run_tag", uuid.uuid4().hex[:8])
        queue_missing_trials(study, defn)
    study.sampler = _sampler(defn, _sampler_seed(study, None))
    heartbeat = isinstance(opened, optuna.storages.RDBStorage)
    if workers == 1:
        work(study, defn, Path(runs_root), progress, artifact_dir(storage), heartbeat)
    else:
        _run_workers(defn, storage, runs_root, heartbeat_s, workers)
    write_study_note(study, defn)
    return study


def _check_heartbeat(study: optuna.Study, name: str, heartbeat_s: float) -> None:
    """Every worker of a study must use one heartbeat: one that beats less often than another
    expects would be taken for dead while alive, and its trials run twice."""
    stored = study.user_attrs.get("heartbeat_s")
    if stored is None:
        study.set_user_attr("heartbeat_s", heartbeat_s)
    elif stored != heartbeat_s:
        raise UsageError(f"study {name!r} runs with --heartbeat {stored:g}; give the same "
                         "value to every worker of it")


STOP_WAIT_S = 30.0  # for stopped workers to complete their run folders, before they are killed


def _run_workers(defn: StudyDef, url: str, runs_root: str | Path, heartbeat_s: float,
                 workers: int) -> None:
    # spawn, not fork: torch and PyBullet hold threads and state a fork would copy half-made.
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_worker_main,
                         args=(defn, url, str(runs_root), heartbeat_s, i, os.getpid()),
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


def write_study_note(study: optuna.Study, defn: StudyDef) -> None:
    """The study's definition and best safe trial as the markdown note the dashboard shows."""
    from optuna_dashboard import save_note

    save_note(study, study_note(study, defn))


def study_note(study: optuna.Study, defn: StudyDef) -> str:
    rows = trial_rows(study)
    best = best_safe_trial(study)
    lines = [f"# {study.study_name}", "", defn.description or "", "",
             f"- definition: `{defn.path}`",
             f"- agent `{defn.agent}` on `{defn.env}`, {defn.steps:,} steps × {defn.seeds} "
             f"seed(s) per trial, sampler {defn.sampler}, pruner {defn.pruner}",
             f"- fixed: {defn.fixed or 'nothing'}",
             "- space: " + "; ".join(
                 f"{p.name} ∈ {list(p.values)}" if p.values is not None else
                 f"{p.name} ∈ [{p.low}, {p.high}]{' (log)' if p.log else ''}"
                 for p in defn.space),
             f"- safety: ε = {defn.epsilon}, certified on {defn.certify_episodes} episodes "
             "per seed", ""]
    if best is None:
        lines.append(f"**No safe trial** (violation bound ≤ {defn.epsilon}) among "
                     f"{len(rows)} finished.")
    else:
        lines.append(f"**Best safe trial**: #{best.number} {best.params}, return "
                     f"{best.value:.1f}, P(violation) ≤ "
                     f"{best.user_attrs['violation_bound']:.3f}.")
    return "\n".join(lines) + "\n"


def _state_name(t: optuna.trial.FrozenTrial) -> str:
    if "failure" in t.user_attrs and t.user_attrs["failure"].startswith("diverged"):
        return "diverged"
    return t.state.name.lower()


def _verdict(t: optuna.trial.FrozenTrial) -> str:
    """Safe / Unsafe / Uncertified, as every other table calls it."""
    if is_safe_trial(t):
        return "Safe"
    return "Unsafe" if any(t.user_attrs.get("violations", [])) else "Uncertified"


def trial_rows(study: optuna.Study) -> list[dict[str, Any]]:
    """One row per finished trial (complete, pruned or diverged), for tables and reports."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in DONE or _skipped(t):
            continue
        rows.append({"trial": t.number, **t.params, "state": _state_name(t),
                     # the mean certified return; a pruned trial's value is its last
                     # evaluation; a diverged one has none
                     "return": None if _state_name(t) == "diverged" else t.value,
                     "cost": t.user_attrs.get("cost_mean"),
                     "bound": t.user_attrs.get("violation_bound"),
                     "verdict": _verdict(t) if t.state == TrialState.COMPLETE else None,
                     "steps_to_threshold": ", ".join(
                         "not reached" if c is None else f"{c:,}"
                         for c in t.user_attrs.get("interactions_to_convergence", [])),
                     "wall_s": t.user_attrs.get("wall_s"),
                     "note": t.user_attrs.get("failure") or t.user_attrs.get("stop_reason", "")})
    return rows


def best_safe_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    safe = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            if is_safe_trial(t)]
    return max(safe, key=lambda t: t.value) if safe else None


def still_running(study: optuna.Study) -> int:
    """Trials marked running: once this process's workers are done, another process's (on
    another machine, or one gone from a journal file, which has no heartbeat to tell)."""
    return len(study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)))
