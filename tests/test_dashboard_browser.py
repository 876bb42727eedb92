"""The dashboard as a user sees it: `safedrl dashboard` opened in headless Chromium (Debian's,
which .ci/run installs) shows a finished study, its trials, their curves and notes, and its
Best Trial is the best *safe* trial: never an unsafe one of higher return, none when no trial
is safe (optuna-dashboard alone ignores Optuna's constraints)."""

import contextlib
import json
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from wsgiref.util import setup_testing_defaults

import optuna
import pytest

from studies.judging import Judgement
from studies.objective import CONSTRAINT_ATTR, VERDICT_ATTR
from studies.safe_best import SafeBestTrials, best_safe_number
from studies.trial_note import certified_note

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None,
                                    reason="no Chromium here (.ci/run installs Debian's)")
TAU = optuna.distributions.CategoricalDistribution([0.005, 0.01, 0.05])


def _synthetic_study(url: str, trials) -> optuna.Study:
    """A finished study whose trials are (value, violation bound, k per seed of 100), stored
    as the objective stores them, each with its note."""
    from optuna_dashboard import save_note

    study = optuna.create_study(study_name="demo:td3:drone", storage=url, direction="maximize")
    for value, bound, ks in trials:
        trial = study.ask({"tau": TAU})
        judged = Judgement("chance", 0.05, bound, "safe" if bound <= 0.05 else "unsafe")
        trial.set_user_attr(CONSTRAINT_ATTR, [judged.value])
        trial.set_user_attr(VERDICT_ATTR, judged.verdict)
        trial.set_user_attr("violation_bound", bound)
        save_note(trial, certified_note(trial.number, trial.params, value, judged,
                                        [(k, 100) for k in ks]))
        study.tell(trial, value)
    return study


SAFE_UNSAFE_SAFE = [(10.0, 0.03, [0, 0]), (50.0, 0.95, [80, 90]), (20.0, 0.04, [0, 1])]


def _detail(app, query: str = "") -> dict:
    environ = {"PATH_INFO": "/api/studies/1", "QUERY_STRING": query, "REQUEST_METHOD": "GET"}
    setup_testing_defaults(environ)
    answer = {}
    body = b"".join(app(environ, lambda status, headers, exc=None: answer.update(status=status)))
    assert answer["status"].startswith("200")
    return json.loads(body)


def test_the_best_trial_served_is_the_best_safe_one_or_none(in_tmp):
    from optuna_dashboard import wsgi

    study = _synthetic_study("sqlite:///s.db", SAFE_UNSAFE_SAFE)
    storage = study._storage
    plain = wsgi(storage)
    # optuna-dashboard alone crowns trial 1: return 50, P(violation) <= 0.95.
    assert [t["number"] for t in _detail(plain)["best_trials"]] == [1]
    safe = SafeBestTrials(plain, storage)
    assert best_safe_number(storage, study._study_id) == 2
    assert [t["number"] for t in _detail(safe)["best_trials"]] == [2]
    # An incremental poll carries only newer trials; the best is still there, whole.
    polled = _detail(safe, "after=3")
    assert polled["trials"] == [] and [t["number"] for t in polled["best_trials"]] == [2]
    assert polled["best_trials"][0]["params"][0]["name"] == "tau"

    _synthetic_study("sqlite:///none.db", [(50.0, 0.95, [80, 90]), (5.0, 0.2, [3, 9])])
    unsafe_only = optuna.storages.RDBStorage("sqlite:///none.db")
    assert _detail(SafeBestTrials(wsgi(unsafe_only), unsafe_only))["best_trials"] == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _dashboard(url: str):
    """`safedrl dashboard` on ``url`` in a process of its own; yields its base address."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "safedrl.cli", "dashboard", "--storage", url,
                             "--port", str(port)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(base + "/api/studies", timeout=2).read()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError(f"no dashboard: {proc.stderr.read()}") from None
                time.sleep(0.3)
        yield base
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _page_text(url: str, profile) -> str:
    """The page's text after its scripts ran, as headless Chromium renders it."""
    # The flags the machine notes give: no sandbox as root, and no background connections
    # (the network is closed).
    out = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
         "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", f"--user-data-dir={profile}", "--virtual-time-budget=15000",
         "--dump-dom", url], capture_output=True, text=True, timeout=120, check=True).stdout
    out = re.sub(r"<(style|script)[^>]*>.*?</\1>", " ", out, flags=re.S)
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", out))


@needs_chromium
def test_chromium_shows_the_safe_best_trial_and_the_trials_notes(in_tmp):
    _synthetic_study("sqlite:///s.db", SAFE_UNSAFE_SAFE)
    with _dashboard("sqlite:///s.db") as base:
        analytics = _page_text(f"{base}/dashboard/studies/1", in_tmp / "profile")
        trials = _page_text(f"{base}/dashboard/studies/1/trials", in_tmp / "profile")
    assert "demo:td3:drone" in analytics
    assert "Best Trial (number=2)" in analytics and "number=1)" not in analytics
    # The trials list marks trial 2 as the best; the first trial's note is open beside it.
    assert re.search(r"Trial 2 Complete Best Trial", trials), trials[:2000]
    assert "Trial 0: Safe" in trials and "violating episodes per seed (k/n): 0/100, 0/100" in trials


@needs_chromium
def test_chromium_shows_a_real_finished_study_with_curves_and_notes(in_tmp):
    from test_studies import ONE_TRIAL

    from studies import load_study, run_study

    (in_tmp / "tiny.toml").write_text(ONE_TRIAL)
    run_study(load_study(in_tmp / "tiny.toml"), "sqlite:///safedrl-studies.db", progress=False)
    with _dashboard("sqlite:///safedrl-studies.db") as base:
        analytics = _page_text(f"{base}/dashboard/studies/1", in_tmp / "profile")
        trials = _page_text(f"{base}/dashboard/studies/1/trials", in_tmp / "profile")
        note = _page_text(f"{base}/dashboard/studies/1/note", in_tmp / "profile")
    assert "tiny:ppo:cartpole" in analytics
    # 3 certification episodes cannot show 5 %: no trial is safe, so none is called best.
    assert "Best Trial (number=" not in analytics
    assert "Trial 0 Complete" in trials and "Trial 0 Complete Best Trial" not in trials
    assert re.search(r"Trial 0: (Unsafe|Uncertified)", trials), trials[:2000]
    assert "violating episodes per seed (k/n):" in trials and "/3" in trials
    assert "learning_curve.png" in trials and "metrics.csv" in trials  # the curves
    assert "No safe trial" in note
