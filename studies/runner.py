"""Running a study: check it and its storage (:func:`prepare_study`), create or resume it in
its storage, queue what it still needs, run it with one or more workers, then write its note
(:func:`run_study`); and whether that left it complete (:func:`study_outcome`).

One trial is :mod:`studies.objective`; the sharing of the trials between processes and
machines is :mod:`studies.workers`; what is shown of them is :mod:`studies.presentation`.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna

from safedrl.cores import usable_cores
from safedrl.errors import UsageError
from safedrl.training import check_workers
from studies.definition import StudyDef, find_study, load_study, study_name
from studies.objective import seeds_at_once, study_pruner, study_sampler
from studies.presentation import write_study_note
from studies.storage import (
    DEFAULT_HEARTBEAT_S,
    DEFAULT_STORAGE,
    artifact_dir,
    local_file,
    open_storage,
    study_lock,
)
from studies.workers import (
    queue_missing_trials,
    quiet_optuna,
    run_workers,
    sampler_seed,
    still_running,
    unfinished,
    work,
)

__all__ = ["StudyOutcome", "default_parallelism", "load_stored_study", "prepare_study",
           "run_study", "study_outcome",
           "usable_cores"]


def default_parallelism(defn: StudyDef) -> tuple[int, int]:
    """(workers, seeds at once per trial) when ``--workers`` is not given: the usable cores
    spent first on a trial's seeds (:func:`studies.objective.seeds_at_once`: one trial's seeds
    finish together, and the cores stay busy to the last trial), then on trials."""
    if defn.device != "cpu":  # one accelerator: one run on it at a time
        return 1, 1
    cores = usable_cores()
    seeds = seeds_at_once(defn, cores)
    return max(1, min(cores // seeds, defn.n_trials or 1)), seeds


def prepare_study(name: str, overrides: dict[str, Any] | None = None,
                  storage: str | None = None, heartbeat_s: float = DEFAULT_HEARTBEAT_S,
                  workers: int = 1, existing: bool = False) -> tuple[StudyDef, str]:
    """Every check before anything runs: ``name`` (a registered study or a TOML file), the
    workers, the study with its ``overrides`` (the env included: :func:`load_study`), then the
    storage, opened (and made, unless ``existing``: a SQLite or journal file must then be
    there) so that an unreachable one fails now. Returns the definition and the storage URL
    (``storage``, else :data:`DEFAULT_STORAGE`) for :func:`run_study`."""
    path = find_study(name)
    check_workers(workers)
    defn = load_study(path, overrides)
    url = storage or DEFAULT_STORAGE
    file = local_file(url)
    if existing and file is not None and not file.is_file():
        raise UsageError(f"no study storage at {str(file)!r}: run the study first (the same "
                         "command without --no-run), or give its --storage")
    open_storage(url, heartbeat_s)
    return defn, url


def run_study(defn: StudyDef, storage: str = DEFAULT_STORAGE,
              runs_root: str | Path = "runs/studies", progress: bool = True,
              workers: int = 1, heartbeat_s: float = DEFAULT_HEARTBEAT_S,
              seed_workers: int = 1) -> optuna.Study:
    """Create or resume the study, queue its missing trials and run them with ``workers``
    processes (1: in this process, each trial's seeds ``seed_workers`` at a time:
    :func:`studies.objective.seeds_at_once`)."""
    check_workers(workers)
    quiet_optuna()
    opened = open_storage(storage, heartbeat_s)
    name = study_name(defn)
    directions = ["maximize", "minimize"] if defn.frontier else ["maximize"]
    study = optuna.create_study(study_name=name, storage=opened, pruner=study_pruner(defn),
                                directions=directions, load_if_exists=True)
    if [d.name.lower() for d in study.directions] != directions:
        raise UsageError(f"study {name!r} in this storage has {len(study.directions)} "
                         f"objective(s), this definition {len(directions)}; give another "
                         "--storage")
    # Under the lock, two commands starting at once queue the missing trials only once.
    with study_lock(opened, storage, name):
        _check_budget(study, defn, name)
        _check_heartbeat(study, name, heartbeat_s)
        if "run_tag" not in study.user_attrs:
            study.set_user_attr("run_tag", uuid.uuid4().hex[:8])
        queue_missing_trials(study, defn)
    study.sampler = study_sampler(defn, sampler_seed(study, None))
    heartbeat = isinstance(opened, optuna.storages.RDBStorage)
    # Each run's certification gets its share of the cores, not all of them.
    eval_processes = max(1, usable_cores() // (workers * seed_workers))
    if workers == 1:
        work(study, defn, Path(runs_root), progress, artifact_dir(storage), heartbeat,
             seed_workers=seed_workers, eval_processes=eval_processes)
    else:
        run_workers(defn, storage, runs_root, heartbeat_s, workers, seed_workers, progress,
                    eval_processes)
    write_study_note(study, defn)
    return study


def load_stored_study(defn: StudyDef, storage: str = DEFAULT_STORAGE) -> optuna.Study:
    """The study as ``storage`` holds it, running and queueing nothing (``study --no-run``: the
    table and report of a study another process or an earlier session is running); a
    UsageError when the storage has no such study or holds it with other settings."""
    quiet_optuna()
    name = study_name(defn)
    try:
        study = optuna.load_study(study_name=name, storage=open_storage(storage))
    except KeyError:
        raise UsageError(f"storage {storage!r} holds no study {name!r}: run it first (the "
                         "same command without --no-run)") from None
    if "budget" in study.user_attrs:  # (one that never ran has none, and nothing is written)
        _check_budget(study, defn, name)
    return study


@dataclass(frozen=True)
class StudyOutcome:
    """Whether a run of :func:`run_study` left the study complete: ``status`` 0 if so, else 1
    with ``message`` saying what is missing and what to do."""

    status: int
    message: str = ""


def study_outcome(study: optuna.Study, defn: StudyDef) -> StudyOutcome:
    """After :func:`run_study`: trials that did not finish (their errors were logged), or
    trials still marked running by a process this one cannot wait for."""
    left = unfinished(study, defn)
    running = still_running(study)  # by a process this one cannot wait for
    if left > running:
        return StudyOutcome(1, f"{left - running} trial(s) did not finish (their errors are "
                               "above); run the same command again to retry them")
    if running:
        return StudyOutcome(1, f"{running} trial(s) are still running in another process on "
                               "this storage (a journal file has no heartbeat: if that process "
                               "is gone, mark them failed, and the same command runs them "
                               "again)")
    return StudyOutcome(0)


def _check_budget(study: optuna.Study, defn: StudyDef, name: str) -> None:
    """A resume must run with the settings the study's finished trials ran with."""
    budget = {"steps": defn.steps, "seeds": defn.seeds, "eval_episodes": defn.eval_episodes,
              "eval_every": defn.eval_every,
              "certify_episodes": defn.certify_episodes, "epsilon": defn.epsilon,
              "fixed": {k: str(v) for k, v in sorted(defn.fixed.items())}}
    if defn.envs != 1:  # recorded only then, so that studies stored before envs existed resume
        budget["envs"] = defn.envs
    if defn.env_options:  # likewise: the world's settings are the trials' too
        budget["env"] = {k: str(v) for k, v in sorted(defn.env_options.items())}
    if defn.imports:
        budget["imports"] = list(defn.imports)
    stored = study.user_attrs.get("budget")
    if stored is not None and stored != budget:
        diff = ", ".join(f"{k}={stored.get(k)!r} (now {budget.get(k)!r})"
                         for k in dict.fromkeys([*stored, *budget])
                         if stored.get(k) != budget.get(k))
        raise UsageError(f"study {name!r} in this storage was run with other settings: {diff}; "
                         "run it with the same settings to resume, or give another --storage")
    if stored is None:
        study.set_user_attr("budget", budget)
        study.set_user_attr("definition", str(defn.path))


def _check_heartbeat(study: optuna.Study, name: str, heartbeat_s: float) -> None:
    """Every worker of a study must use one heartbeat: one that beats less often than another
    expects would be taken for dead while alive, and its trials run twice."""
    stored = study.user_attrs.get("heartbeat_s")
    if stored is None:
        study.set_user_attr("heartbeat_s", heartbeat_s)
    elif stored != heartbeat_s:
        raise UsageError(f"study {name!r} runs with --heartbeat {stored:g}; give the same "
                         "value to every worker of it")
