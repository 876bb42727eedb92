"""Study storage: opening an Optuna storage from a URL, and where a study's artifacts live.

Kept apart from the runner so that the dashboard starts without importing the worlds.
"""

from __future__ import annotations

import contextlib
import math
import re
import time
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import unquote

import optuna

from safedrl.errors import UsageError

DEFAULT_STORAGE = "sqlite:///safedrl-studies.db"
DEFAULT_HEARTBEAT_S = 60
MAX_RETRY = 2  # reruns of a trial whose worker died, before it stays failed
# Beside a SQLite or journal file: serialises its creation and the queueing of a study's
# trials. Not ``X.log.lock``: Optuna's journal backend keeps its own lock at that path.
LOCK_SUFFIX = ".safedrl.lock"
CREATE_TRIES = 3  # two servers' first connections may both try to create the schema


def mask_url(url: str) -> str:
    """``url`` as it may be printed: the password of ``user:password@`` and of a
    ``password=`` query parameter replaced by ``***``."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return url
    at = rest.rfind("@")  # the host follows the last @ (a raw @ may sit in the password)
    if at != -1 and ":" in rest[:at]:
        user = rest[:at].split(":", 1)[0]
        rest = f"{user}:***{rest[at:]}"
    return scheme + sep + re.sub(r"([?&]password=)[^&]*", r"\1***", rest)


def _scrub(text: str, url: str) -> str:
    """``text`` (a driver's error) without the URL's password, should it quote it."""
    for secret in _secrets(url):
        text = text.replace(secret, "***")
    return text


def _secrets(url: str) -> set[str]:
    rest = url.partition("://")[2]
    found = set(re.findall(r"[?&]password=([^&]*)", rest))
    userinfo = rest[:rest.rfind("@")] if "@" in rest else ""
    if ":" in userinfo:
        found.add(userinfo.split(":", 1)[1])
    return {s for raw in found for s in (raw, unquote(raw)) if s}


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
    if not (math.isfinite(heartbeat_s) and heartbeat_s > 0):
        raise UsageError(f"--heartbeat must be positive seconds, got {heartbeat_s}")
    try:
        if url.endswith(".log") or url.startswith("journal:"):
            from optuna.storages.journal import JournalFileBackend

            return optuna.storages.JournalStorage(JournalFileBackend(url.removeprefix("journal:")))
        with _file_lock(url):  # two processes creating one SQLite file's schema at once
            storage = _rdb_storage(url, heartbeat_s)
        if url.startswith("sqlite"):
            _serialise_sqlite(storage)
        storage.get_all_studies()  # connect now: an unreachable server fails here, not later
        return storage
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot open study storage {mask_url(url)!r}: {_scrub(first, url)}"
                         ) from None


def _rdb_storage(url: str, heartbeat_s: float) -> optuna.storages.RDBStorage:
    """The RDB storage, its schema created if missing. Processes on other machines that open
    a fresh database together race to create it (``UNIQUE constraint failed:
    alembic_version``, a duplicate table): the loser tries again and finds it made."""
    from sqlalchemy.exc import IntegrityError, ProgrammingError

    # Several SQLite writers wait for each other's locks instead of failing at once.
    engine = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else None
    for attempt in range(CREATE_TRIES):
        try:
            return optuna.storages.RDBStorage(
                url, engine_kwargs=engine, heartbeat_interval=max(1, round(heartbeat_s)),
                grace_period=max(3, round(3 * heartbeat_s)),
                heartbeat_stale_trial_callback=optuna.storages.RetryHeartbeatStaleTrialCallback(
                    max_retry=MAX_RETRY))
        except (IntegrityError, ProgrammingError):
            if attempt == CREATE_TRIES - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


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
    with _file_lock(url):  # another RDB: its own transactions are all there is
        yield


@contextlib.contextmanager
def _file_lock(url: str) -> Iterator[None]:
    """An exclusive lock on ``LOCK_SUFFIX`` beside a SQLite or journal file; nothing for a
    server, or where no lock file can be made (a read-only folder has no one to race)."""
    path = local_file(url)
    if path is None or path.name in ("", ":memory:"):
        yield
        return
    import fcntl

    try:
        fh = open(path.with_name(path.name + LOCK_SUFFIX), "a")
    except OSError:
        yield
        return
    with fh:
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
