"""A password in a storage URL is never printed: not in the study's start line, not in an
error that the storage cannot be opened, not in the dashboard's banner."""

import os
import socket
import textwrap

import optuna
import pytest

from safedrl.cli import main
from safedrl.errors import UsageError
from studies.storage import mask_url

SECRET_URL = "postgresql://user:secret@127.0.0.1:1/db"  # nothing listens on port 1

TINY = """
[study]
agent = "ppo"
env = "cartpole"
steps = 200
eval_episodes = 1
certify_episodes = 3

[fixed]
n_steps = 128
batch_size = 64

[space.lr]
values = [1e-3]
"""


@pytest.mark.parametrize("url,shown", [
    ("postgresql://user:secret@host/db", "postgresql://user:***@host/db"),
    ("postgresql+psycopg://u:se%40cret@h:5432/db?sslmode=require&password=secret",
     "postgresql+psycopg://u:***@h:5432/db?sslmode=require&password=***"),
    ("postgresql://u:a@secret@h/db", "postgresql://u:***@h/db"),  # a raw @ in the password
    ("postgresql://user@host/db", "postgresql://user@host/db"),
    ("sqlite:///a.db", "sqlite:///a.db"),
    ("runs/s.log", "runs/s.log"),
])
def test_mask_url(url, shown):
    assert mask_url(url) == shown


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_storage_error_hides_the_password(in_tmp, capsys):
    (in_tmp / "tiny.toml").write_text(textwrap.dedent(TINY))
    for argv in (["study", "tiny.toml", "--storage", SECRET_URL],
                 ["dashboard", "--storage", SECRET_URL, "--port", str(_port())]):
        assert main(argv) == 2
        out, err = capsys.readouterr()
        assert "secret" not in out + err
        assert "cannot open study storage 'postgresql://user:***@127.0.0.1:1/db'" in err, err


def test_the_start_line_hides_the_password(in_tmp, capsys, monkeypatch):
    import studies.runner

    (in_tmp / "tiny.toml").write_text(textwrap.dedent(TINY))

    def stop(*args, **kwargs):
        raise UsageError("stopped by the test")

    monkeypatch.setattr(studies.runner, "open_storage", lambda url, heartbeat_s: None)
    monkeypatch.setattr(studies.runner, "run_study", stop)
    assert main(["study", "tiny.toml", "--storage", SECRET_URL]) == 2
    out, err = capsys.readouterr()
    assert "storage postgresql://user:***@127.0.0.1:1/db" in err, err
    assert "secret" not in out + err


def test_the_dashboard_banner_hides_the_password(in_tmp, capsys, monkeypatch):
    import bottle

    import studies.dashboard

    storage = optuna.storages.RDBStorage("sqlite:///s.db")
    served = {}
    monkeypatch.setattr(studies.dashboard, "open_storage", lambda url, *a: storage)
    monkeypatch.setattr(bottle, "run", lambda app, **kw: served.update(kw))
    assert main(["dashboard", "--storage", SECRET_URL, "--port", str(_port()),
                 "--artifacts", "curves"]) == 0
    out, err = capsys.readouterr()
    assert "storage postgresql://user:***@127.0.0.1:1/db" in err, err
    assert "secret" not in out + err
    assert served["host"] == "127.0.0.1"


@pytest.mark.skipif(not os.environ.get("SAFEDRL_TEST_POSTGRES"), reason="no PostgreSQL")
def test_a_study_on_postgres_with_a_password_never_prints_it(in_tmp, capsys):
    import psycopg

    server = os.environ["SAFEDRL_TEST_POSTGRES"]
    name = f"safedrl_pw_{os.getpid()}"
    with psycopg.connect(server, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    try:
        # The test server trusts every local connection: any password opens it.
        url = server.rsplit("/", 1)[0].replace("postgres@", "postgres:secret@", 1) + "/" + name
        (in_tmp / "tiny.toml").write_text(textwrap.dedent(TINY))
        assert main(["study", "tiny.toml", "--storage", url, "--quiet"]) == 0
        out, err = capsys.readouterr()
        assert "postgres:***@" in err and "secret" not in out + err
    finally:
        with psycopg.connect(server, autocommit=True) as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
