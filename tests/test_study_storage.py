"""Study storages shared by processes: a fresh SQLite file opened by several at once, and two
commands on one journal file (whose queueing lock must not be Optuna's own lock file)."""

import multiprocessing
import os
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from studies.storage import LOCK_SUFFIX, open_storage, study_lock

RACERS = 4
ROUNDS = 5


def _race(barrier, errors, urls: list[str]) -> None:
    """Open each round's fresh storage at the same moment as the other racers."""
    for r, url in enumerate(urls):
        barrier.wait()
        try:
            open_storage(url)
        except Exception as exc:  # the test reports them all
            errors.put(f"round {r}: {exc}")


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh_urls(request, tmp_path):
    """ROUNDS storages no one has opened yet."""
    if request.param == "sqlite":
        yield [f"sqlite:///{tmp_path}/r{r}.db" for r in range(ROUNDS)]
        return
    server = os.environ.get("SAFEDRL_TEST_POSTGRES")
    if not server:
        pytest.skip("no PostgreSQL (eval \"$(bash .ci/postgres)\" starts one)")
    import psycopg

    names = [f"safedrl_race_{uuid.uuid4().hex[:10]}" for _ in range(ROUNDS)]
    with psycopg.connect(server, autocommit=True) as conn:
        for name in names:
            conn.execute(f"CREATE DATABASE {name}")
    yield [server.rsplit("/", 1)[0] + "/" + name for name in names]
    with psycopg.connect(server, autocommit=True) as conn:
        for name in names:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def test_processes_opening_a_fresh_storage_together_all_succeed(fresh_urls):
    ctx = multiprocessing.get_context("spawn")
    barrier, errors = ctx.Barrier(RACERS), ctx.Queue()
    procs = [ctx.Process(target=_race, args=(barrier, errors, fresh_urls))
             for _ in range(RACERS)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    found = []
    while not errors.empty():
        found.append(errors.get())
    assert [p.exitcode for p in procs] == [0] * RACERS
    # e.g. UNIQUE constraint failed: alembic_version.version_num, table … already exists
    assert not found, found
    for url in fresh_urls:
        storage = optuna.storages.RDBStorage(url)
        assert storage.get_all_studies() == []
        storage.engine.dispose()


def test_the_queueing_lock_of_a_journal_file_is_not_optunas(tmp_path):
    url = str(tmp_path / "s.log")
    storage = open_storage(url)
    with study_lock(storage, url, "s"):
        # Optuna's journal backend takes its lock by creating s.log.lock: ours must leave it
        # free, or every write in here waits 30 s for it and then breaks it.
        assert not (tmp_path / "s.log.lock").exists()
        assert (tmp_path / ("s.log" + LOCK_SUFFIX)).exists()
        start = time.monotonic()
        optuna.create_study(study_name="s", storage=storage).set_user_attr("k", 1)
        assert time.monotonic() - start < 10


GRID = """
[study]
agent = "dqn"
env = "cartpole"
steps = 600
sampler = "grid"
eval_episodes = 1
certify_episodes = 3

[fixed]
learning_starts = 100

[space.lr]
values = [1e-3, 2e-3, 3e-3, 4e-3]
"""


def test_two_commands_share_one_journal_file(tmp_path):
    (tmp_path / "grid.toml").write_text(textwrap.dedent(GRID))
    exe = Path(sys.executable).with_name("safedrl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "safedrl.cli"]
    start = time.monotonic()
    procs = [subprocess.Popen([*cmd, "study", "grid.toml", "--storage", "s.log", "--quiet"],
                              cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    wall = time.monotonic() - start
    for p, (_, err) in zip(procs, results, strict=True):
        assert p.returncode == 0, err
        assert "did not finish" not in err and "still running" not in err, err
        assert "lock file" not in err, err  # Optuna waiting for (then breaking) its lock
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(tmp_path / "s.log")))
    trials = optuna.load_study(study_name="grid:dqn:cartpole", storage=storage).trials
    assert sorted(t.params["lr"] for t in trials) == [1e-3, 2e-3, 3e-3, 4e-3]  # none twice
    assert {t.state for t in trials} == {TrialState.COMPLETE}
    # Each table lists all four: the first to finish waited for the other's last trial.
    for out, _ in results:
        assert out.count("complete") == 4, out
    assert wall < 200, f"{wall:.0f} s"
    assert os.path.exists(tmp_path / ("s.log" + LOCK_SUFFIX))
