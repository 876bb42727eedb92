"""The dashboard has no login (one DELETE request removes a study): it serves a loopback
address unless told --allow-remote, and then says what that exposes."""

import socket

import optuna
import pytest

from safedrl.cli import main
from safedrl.errors import UsageError
from studies.dashboard import is_loopback, remote_warning


@pytest.mark.parametrize("host", ["127.0.0.1", "127.3.2.1", "::1", "[::1]", "localhost",
                                  "LOCALHOST", "::ffff:127.0.0.1"])
def test_loopback_addresses_need_no_flag(host):
    assert is_loopback(host)
    assert remote_warning(host, allow_remote=False) is None


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.5", "10.0.0.1",
                                  "example.org", "::ffff:10.0.0.1"])
def test_other_addresses_need_allow_remote(host):
    assert not is_loopback(host)
    with pytest.raises(UsageError, match="--allow-remote"):
        remote_warning(host, allow_remote=False)
    assert "anyone who can reach this port can change and delete studies" in remote_warning(
        host, allow_remote=True)


def test_dashboard_on_all_interfaces_is_refused_without_the_flag(in_tmp, capsys):
    optuna.storages.RDBStorage("sqlite:///safedrl-studies.db")  # a storage to serve
    assert main(["dashboard", "--host", "0.0.0.0"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--allow-remote" in err, err
    assert "ssh -L 8080:127.0.0.1:8080" in err
    assert sorted(p.name for p in in_tmp.iterdir()) == ["safedrl-studies.db"]  # no artifacts


def test_dashboard_with_allow_remote_warns_then_serves(in_tmp, capsys, monkeypatch):
    import bottle

    optuna.storages.RDBStorage("sqlite:///safedrl-studies.db")
    served = {}
    monkeypatch.setattr(bottle, "run", lambda app, **kw: served.update(kw))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert main(["dashboard", "--host", "0.0.0.0", "--port", str(port), "--allow-remote"]) == 0
    err = capsys.readouterr().err
    warning = err.splitlines()[0]
    assert warning.startswith("safedrl: warning: serving on 0.0.0.0"), err
    assert "anyone who can reach this port can change and delete studies" in warning
    assert served["host"] == "0.0.0.0" and served["port"] == port
