"""Study storage: opening an Optuna storage from a URL, and where a study's artifacts live.

Kept apart from the runner so that the dashboard starts without importing the worlds.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import optuna

from safedrl.errors import UsageError

DEFAULT_STORAGE = "sqlite:///safedrl-studies.db"
DEFAULT_HEARTBEAT_S = 60
MAX_RETRY = 2  # reruns of a trial whose worker died, before it stays failed


def open_storage(url: str, heartbeat_s: float = DEFAULT_HEARTBEAT_S
                 ) -> optuna.storages.BaseStorage:
    """Optuna storage from a URL; a UsageError when it cannot be reached.

    RDB storages (SQLite, PostgreSQL …) get heartbeats every ``heartbeat_s`` seconds, a grace
    period of three beats, and the retry of a dead worker's trial. A journal file (``*.log`` or
    ``journal:PATH``) has no heartbeats in Optuna: a dead worker's trial stays running there.
    """
    # Heartbeats and the retry callback are flagged experimental by Optuna.
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    if heartbeat_s <= 0:
        raise UsageError(f"--heartbeat must be positive seconds, got {heartbeat_s}")
    try:
        if url.endswith(".log") or url.startswith("journal:"):
            from optuna.storages.journal import JournalFileBackend

            return optuna.storages.JournalStorage(JournalFileBackend(url.removeprefix("journal:")))
        # Several SQLite writers wait for each other's locks instead of failing at once.
        engine = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else None
        storage = optuna.storages.RDBStorage(
            url, engine_kwargs=engine, heartbeat_interval=max(1, round(heartbeat_s)),
            grace_period=max(3, round(3 * heartbeat_s)),
            heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                max_retry=MAX_RETRY))
        storage.get_all_studies()  # connect now: an unreachable server fails here, not later
        return storage
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot open study storage {url!r}: {first}") from None


def artifact_dir(url: str) -> Path:
    """Where a study's curves are kept for the dashboard: beside a SQLite or journal file,
    else ``safedrl-artifacts`` in the working folder (a shared disk for several machines)."""
    if url.startswith("sqlite:///"):
        db = Path(url.removeprefix("sqlite:///"))
        return db.with_name(db.stem + "-artifacts")
    if url.endswith(".log") or url.startswith("journal:"):
        log = Path(url.removeprefix("journal:"))
        return log.with_name(log.stem + "-artifacts")
    return Path("safedrl-artifacts")
