"""Study storage: opening an Optuna storage from a URL, and where a study's artifacts live.

Kept apart from the runner so that the dashboard starts without importing the worlds.
"""

from __future__ import annotations

import contextlib
import warnings
import zlib
from collections.abc import Iterator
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
    ``journal:PATH``) has no heartbeats in Optuna: a dead worker's trial stays running there,
    and is queued again only once it is marked failed by hand (``optuna`` CLI or API).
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
        if url.startswith("sqlite"):
            _serialise_sqlite(storage)
        storage.get_all_studies()  # connect now: an unreachable server fails here, not later
        return storage
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot open study storage {url!r}: {first}") from None


def _serialise_sqlite(storage: optuna.storages.RDBStorage) -> None:
    """Make every SQLite transaction take the write lock when it begins.

    Optuna takes a queued trial by reading it as waiting, then marking it running, under a row
    lock that SQLite ignores; and Python's sqlite3 opens the transaction only at the write. Two
    workers could both read the same trial as waiting and both run it (seen: 29 duplicates in
    300 takes by 4 processes). ``BEGIN IMMEDIATE`` makes the read and the write one step.
    """
    from sqlalchemy import event

    engine = storage.engine

    @event.listens_for(engine, "connect")
    def _no_implicit_transactions(dbapi_connection, record) -> None:
        dbapi_connection.isolation_level = None  # we say when a transaction begins

    @event.listens_for(engine, "begin")
    def _begin_immediate(connection) -> None:
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    engine.dispose()  # connections made before the listeners would not have them


@contextlib.contextmanager
def study_lock(storage: optuna.storages.BaseStorage, url: str, name: str) -> Iterator[None]:
    """Held while a study's missing trials are queued, so that workers started together on
    several machines do not each queue the whole study: a PostgreSQL advisory lock, or a file
    lock beside a SQLite or journal file."""
    if isinstance(storage, optuna.storages.RDBStorage) and url.startswith("postgresql"):
        from sqlalchemy import text

        key = zlib.crc32(name.encode())
        with storage.engine.connect() as connection:
            connection.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
            try:
                yield
            finally:
                connection.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
                connection.commit()
        return
    path = local_file(url)
    if path is None:  # another RDB: its own transactions are all there is
        yield
        return
    import fcntl

    with open(path.with_name(path.name + ".lock"), "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def local_file(url: str) -> Path | None:
    """The file behind a SQLite or journal URL; None for a server."""
    if url.startswith("sqlite:///"):
        return Path(url.removeprefix("sqlite:///"))
    if url.endswith(".log") or url.startswith("journal:"):
        return Path(url.removeprefix("journal:"))
    return None


def artifact_dir(url: str) -> Path:
    """Where a study's curves are kept for the dashboard: beside a SQLite or journal file,
    else ``safedrl-artifacts`` in the working folder (a shared disk for several machines)."""
    path = local_file(url)
    return path.with_name(path.stem + "-artifacts") if path else Path("safedrl-artifacts")
