"""Studies at scale: several workers on one PostgreSQL study (also when one is killed), diverging
and pruned trials recorded as such, the report's files, and the dashboard on 127.0.0.1.

The PostgreSQL tests need a server: ``.ci/run`` starts one and sets SAFEDRL_TEST_POSTGRES (by
hand: ``eval "$(bash .ci/postgres)"``). Without it they are skipped, except in CI, where a
missing server is a failure rather than a silent pass.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
import uuid
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from safedrl.cli import main
from studies.definition import load_study, study_name
from studies.runner import run_study
from studies.storage import open_storage

PG = os.environ.get("SAFEDRL_TEST_POSTGRES")

GRID = """
[study]
agent = "dqn"
env = "cartpole"
steps = {steps}
seeds = 1
sampler = "grid"
eval_episodes = 2
certify_episodes = 3

[space.lr]
values = {values}
"""


def _study_file(tmp_path: Path, values: str, steps: int = 2000) -> Path:
    path = tmp_path / "grid.toml"
    path.write_text(textwrap.dedent(GRID.format(steps=steps, values=values)))
    return path


def _cli(tmp_path: Path, *args: str, timeout: float = 400) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("safedrl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "safedrl.cli"]
    return subprocess.Popen([*cmd, *args], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.fixture
def pg_url():
    if not PG:
        if os.environ.get("CI"):
            pytest.fail("SAFEDRL_TEST_POSTGRES is not set: .ci/run must start PostgreSQL")
        pytest.skip("no PostgreSQL (eval \"$(bash .ci/postgres)\" starts one)")
    import psycopg

    name = f"safedrl_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(PG, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    yield PG.rsplit("/", 1)[0] + "/" + name
    with psycopg.connect(PG, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def _load(url: str, path: Path) -> optuna.Study:
    return optuna.load_study(study_name=study_name(load_study(path)), storage=open_storage(url))


def _by_state(study: optuna.Study) -> dict[str, list[optuna.trial.FrozenTrial]]:
    out: dict[str, list] = {}
    for t in study.get_trials():
        out.setdefault(t.state.name, []).append(t)
    return out


def test_two_workers_share_a_postgres_study(tmp_path, pg_url):
    path = _study_file(tmp_path, "[1e-3, 3e-3, 1e-2, 3e-2]")
    proc = _cli(tmp_path, "study", str(path), "--storage", pg_url, "--workers", "2",
                "--heartbeat", "1", "--quiet")
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, err
    study = _load(pg_url, path)
    states = _by_state(study)
    assert set(states) == {"COMPLETE"}, states
    assert sorted(t.params["lr"] for t in states["COMPLETE"]) == [1e-3, 3e-3, 1e-2, 3e-2]
    # Both workers took trials: the work was shared, not run twice.
    assert len({t.user_attrs["worker"] for t in states["COMPLETE"]}) == 2
    assert "[worker 0]" in err and "[worker 1]" in err


def test_a_killed_worker_loses_no_trial(tmp_path, pg_url):
    # Trials long enough (a few seconds) to be killed in the middle of one.
    path = _study_file(tmp_path, "[1e-3, 3e-3, 1e-2]", steps=4000)
    proc = _cli(tmp_path, "study", str(path), "--storage", pg_url, "--workers", "2",
                "--heartbeat", "1", "--quiet")
    victim = None
    deadline = time.time() + 200
    while victim is None and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            study = _load(pg_url, path)
        except Exception:  # the study is not created yet
            continue
        running = [t for t in study.get_trials(states=(TrialState.RUNNING,))
                   if "worker" in t.user_attrs]
        if running:
            victim = running[0]
            os.kill(int(victim.user_attrs["worker"].rsplit(":", 1)[1]), signal.SIGKILL)
    assert victim is not None, "no trial was seen running"
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, err
    assert "ended with signal 9" in err
    study = _load(pg_url, path)
    trials = study.get_trials()
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    assert sorted(t.params["lr"] for t in complete) == [1e-3, 3e-3, 1e-2]
    killed = next(t for t in trials if t.number == victim.number)
    assert killed.state == TrialState.FAIL  # marked by a surviving worker's heartbeat check
    retry = [t for t in complete if t.system_attrs.get("failed_trial") == victim.number]
    assert len(retry) == 1 and retry[0].params == killed.params
    assert not [t for t in trials if t.state in (TrialState.RUNNING, TrialState.WAITING)]


def test_diverging_trial_is_recorded_and_the_study_goes_on(in_tmp, capsys):
    path = _study_file(in_tmp, "[1e-3, 1e30]")  # lr 1e30: the Q-network overflows to NaN
    assert main(["study", str(path), "--quiet", "--report"]) == 0
    out = capsys.readouterr().out
    study = _load("sqlite:///safedrl-studies.db", path)
    by_lr = {t.params["lr"]: t for t in study.trials}
    assert by_lr[1e-3].state == TrialState.COMPLETE
    bad = by_lr[1e30]
    assert bad.state == TrialState.PRUNED
    assert bad.user_attrs["failure"].startswith("diverged: non-finite loss")
    run = json.loads((Path(bad.user_attrs["run_dirs"][0]) / "summary.json").read_text())
    assert run["status"] == "diverged" and "non-finite" in run["stop_reason"]
    assert "diverged" in out
    report = in_tmp / "runs" / "studies" / "grid_dqn_cartpole" / "report"
    assert {"trials.csv", "trials.md", "curves.png", "scores.png"} <= {
        p.name for p in report.iterdir()}
    assert "diverged" in (report / "trials.md").read_text()
    # A resume does not rerun a diverged trial: the same parameters would diverge again.
    assert run_study(load_study(path), progress=False).trials == study.trials


def test_pruned_trial_stops_training_and_keeps_its_curve(in_tmp, monkeypatch):
    path = _study_file(in_tmp, "[1e-3, 3e-3]")
    text = path.read_text().replace('sampler = "grid"', 'sampler = "grid"\npruner = "median"')
    path.write_text(text)
    # Whatever the returns, the pruner says stop at the first evaluation it is shown.
    monkeypatch.setattr(optuna.pruners.MedianPruner, "prune", lambda self, study, trial: True)
    study = run_study(load_study(path), "sqlite:///s.db", progress=False)
    for t in study.trials:
        assert t.state == TrialState.PRUNED
        assert t.user_attrs["stop_reason"].startswith("pruned at step 100 of 2,000")
        assert list(t.intermediate_values) == [100]  # the first evaluation, at budget/20
        run = json.loads((Path(t.user_attrs["run_dirs"][0]) / "summary.json").read_text())
        assert run["status"] == "pruned" and run["steps_done"] == 100


def test_workers_must_be_positive(in_tmp, capsys):
    path = _study_file(in_tmp, "[1e-3]")
    assert main(["study", str(path), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "--workers must be a number of processes >= 1, got 0" in err
    assert len(err.strip().splitlines()) == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dashboard_lists_the_study_with_its_note_and_curves(in_tmp):
    from optuna.artifacts import get_all_artifact_meta
    from optuna_dashboard import get_note

    path = _study_file(in_tmp, "[1e-3]")
    assert main(["study", str(path), "--quiet"]) == 0
    study = _load("sqlite:///safedrl-studies.db", path)
    assert "grid:dqn:cartpole" in get_note(study)
    metas = get_all_artifact_meta(study.trials[0], storage=study._storage)
    assert {m.filename for m in metas} == {"learning_curve.png", "metrics.csv"}

    port = _free_port()
    proc = _cli(in_tmp, "dashboard", "--port", str(port))
    try:
        body = None
        for _ in range(60):
            time.sleep(0.5)
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies",
                                            timeout=2) as r:
                    body = json.loads(r.read())
                break
            except OSError:
                assert proc.poll() is None, proc.communicate()[1]
        assert body is not None, "the dashboard never answered"
        assert "grid:dqn:cartpole" in [s["study_name"] for s in body["study_summaries"]]
    finally:
        proc.terminate()
        proc.communicate(timeout=30)


def test_dashboard_without_a_storage_is_one_line(in_tmp, capsys):
    assert main(["dashboard"]) == 2
    err = capsys.readouterr().err
    assert "no study storage" in err and len(err.strip().splitlines()) == 1


def _running_trial_pids(tmp_path: Path, path: Path, proc: subprocess.Popen) -> list[int]:
    """The pids of the workers seen running a trial, once one is."""
    url = f"sqlite:///{tmp_path}/safedrl-studies.db"
    deadline = time.time() + 180
    pids: list[int] = []
    while not pids and time.time() < deadline and proc.poll() is None:
        time.sleep(0.5)
        try:
            running = _load(url, path).get_trials(states=(TrialState.RUNNING,))
        except Exception:  # not created yet
            continue
        pids = [int(t.user_attrs["worker"].rsplit(":", 1)[1]) for t in running
                if "worker" in t.user_attrs]
    assert pids, "no trial was seen running"
    return pids


def _worker_pids(parent: int) -> list[int]:
    """The parent's multiprocessing workers (not its resource tracker), from /proc."""
    children = Path(f"/proc/{parent}/task/{parent}/children").read_text().split()
    return [int(c) for c in children
            if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]


def _alive(pid: int) -> bool:
    """Running, not a zombie left for whoever adopted it to reap."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def test_sigterm_to_the_parent_stops_its_workers(tmp_path):
    path = _study_file(tmp_path, "[1e-3, 3e-3]", steps=20000)
    proc = _cli(tmp_path, "study", str(path), "--workers", "2", "--quiet")
    pids = _running_trial_pids(tmp_path, path, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    for pid in pids:  # the workers are gone, not left training on their own
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    url = f"sqlite:///{tmp_path}/safedrl-studies.db"
    states = {t.state for t in _load(url, path).trials}
    assert TrialState.RUNNING not in states and TrialState.FAIL in states
    # One line per worker, saying what became of its trial; none of Optuna's tracebacks.
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    for i in range(2):
        lines = [line for line in err.splitlines() if line.startswith(f"[worker {i}] stopped")]
        assert len(lines) == 1, err
    assert "is marked failed; the same command runs it again" in err
    assert err.strip().splitlines()[-1] == "safedrl: interrupted; what was written is kept"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_when_their_parent_is_killed(tmp_path):
    path = _study_file(tmp_path, "[1e-3, 3e-3]", steps=20000)
    proc = _cli(tmp_path, "study", str(path), "--workers", "2", "--quiet")
    _running_trial_pids(tmp_path, path, proc)  # one is in mid-trial, the other may be too
    pids = _worker_pids(proc.pid)
    assert len(pids) == 2, pids
    proc.kill()  # SIGKILL: the parent cannot pass anything on
    proc.wait(timeout=30)
    try:
        deadline = time.time() + 60  # each completes its run folder first
        while any(_alive(pid) for pid in pids) and time.time() < deadline:
            time.sleep(0.5)
        assert not [pid for pid in pids if _alive(pid)], "workers outlived their parent"
    finally:
        for pid in pids:  # whatever this test left behind
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.communicate(timeout=30)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_stops_the_seeds_trained_at_once(tmp_path):
    from safedrl.cores import usable_cores

    if usable_cores() < 2:
        pytest.skip("seeds are trained at once only with 2 cores or more")
    path = tmp_path / "seeds.toml"
    path.write_text(textwrap.dedent(GRID.format(steps=40000, values="[1e-3]"))
                    .replace("seeds = 1", "seeds = 2"))
    proc = _cli(tmp_path, "study", str(path), "--quiet")  # the default: 2 seeds at once
    _running_trial_pids(tmp_path, path, proc)
    deadline = time.time() + 60
    while len(_worker_pids(proc.pid)) < 2 and time.time() < deadline:
        time.sleep(0.5)
    seeds = _worker_pids(proc.pid)
    assert len(seeds) >= 2, seeds
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=180)  # a hang detector: it ends in seconds unloaded
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err  # nor from a seed's process stopped in its imports
    deadline = time.time() + 30
    while any(_alive(pid) for pid in seeds) and time.time() < deadline:
        time.sleep(0.5)
    assert not any(_alive(pid) for pid in seeds), "a seed's process was left training"
    states = {t.state for t in _load(f"sqlite:///{tmp_path}/safedrl-studies.db", path).trials}
    assert TrialState.RUNNING not in states
