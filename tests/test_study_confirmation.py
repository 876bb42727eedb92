"""Held-out confirmation (``safedrl study NAME --confirm K``): the best K safe trials are
retrained on seeds the search never used, certified on fresh episodes, stored in the study
(so the command resumes) and shown beside the tuned numbers."""

import json
import textwrap
from pathlib import Path

import optuna
import pytest
from optuna.distributions import CategoricalDistribution
from test_studies import ONE_TRIAL, TINY

from safedrl.cli import main
from studies import load_study, study_name
from studies.confirmation import (
    CONFIRM_CERTIFY_SEED,
    CONFIRM_SEED,
    confirm_best,
    confirm_candidates,
    stored_confirmations,
)
from studies.objective import CERTIFY_SEED
from studies.presentation import CONFIRMED_COLUMNS, trial_rows

SPACE = {"lr": CategoricalDistribution([1e-3, 3e-4]),
         "clip_range": CategoricalDistribution([0.1, 0.2])}


def _tuned_study(tmp: Path) -> tuple[optuna.Study, object]:
    """TINY's study with three finished trials as a search would leave them: two safe (values
    5 and 7) and an unsafe one with the best value (9)."""
    path = tmp / "tiny.toml"
    path.write_text(textwrap.dedent(TINY))
    defn = load_study(path)
    study = optuna.create_study(study_name=study_name(defn), storage="sqlite:///s.db",
                                direction="maximize")
    study.set_user_attr("run_tag", "tag")
    for value, bound, lr in ((5.0, 0.04, 1e-3), (9.0, 0.6, 3e-4), (7.0, 0.03, 3e-4)):
        verdict = "safe" if bound <= 0.05 else "unsafe"
        study.add_trial(optuna.trial.create_trial(
            params={"lr": lr, "clip_range": 0.2}, distributions=SPACE, value=value,
            user_attrs={"constraint": [bound - 0.05], "violation_bound": bound,
                        "verdict": verdict}))
    return study, defn


def test_the_best_safe_trials_are_retrained_on_fresh_seeds_and_episodes(in_tmp):
    study, defn = _tuned_study(in_tmp)
    # Best safe first; the unsafe trial's higher value does not make it a candidate.
    assert [t.number for t in confirm_candidates(study, 5)] == [2, 0]
    confirmed = confirm_best(study, defn, 1, in_tmp / "runs", progress=False)
    (c,) = confirmed
    assert c.trial.number == 2
    (run,) = c.runs
    assert run["seed"] == CONFIRM_SEED and run["n"] == defn.certify_episodes
    folder = in_tmp / "runs" / study.study_name.replace(":", "_") / "tag" / "trial0002"
    run_dir = folder / f"confirm-seed{CONFIRM_SEED}"
    config = json.loads((run_dir / "config.json").read_text())
    certify = json.loads((run_dir / "certify.json").read_text())
    # Neither the search's training seeds (0 …) nor its certification episodes.
    assert config["seed"] == CONFIRM_SEED
    assert certify["seed"] == CONFIRM_CERTIFY_SEED != CERTIFY_SEED
    assert config["config"]["lr"] == pytest.approx(3e-4)
    assert c.confirmed_return == pytest.approx(certify["return_mean"])
    assert run["k"] == certify["violations"]
    # 3 episodes never certify 5 %: the confirmation does not keep the tuned "safe".
    assert c.verdict in ("unsafe", "uncertified")
    # The dashboard's trial note has the confirmation under the objective's text.
    from optuna_dashboard._note import get_note_from_system_attrs

    attrs = study._storage.get_study_system_attrs(study._study_id)
    assert "Held-out confirmation" in get_note_from_system_attrs(attrs, c.trial._trial_id)["body"]
    # The trials table carries the confirmed columns, empty for trials not confirmed.
    rows = {r["trial"]: r for r in trial_rows(study, {n: x.record() for n, x in
                                                       stored_confirmations(study, defn).items()})}
    assert set(CONFIRMED_COLUMNS) <= set(rows[0])
    assert rows[2]["confirmed return"] == pytest.approx(c.confirmed_return)
    assert rows[0]["confirmed return"] is None


def test_a_confirmation_resumes_with_what_it_lacks(in_tmp, monkeypatch):
    study, defn = _tuned_study(in_tmp)
    confirm_best(study, defn, 1, in_tmp / "runs", progress=False)
    stored = stored_confirmations(study, defn)[2].runs
    ran = []
    import studies.confirmation as confirmation

    real = confirmation.run_training
    monkeypatch.setattr(confirmation, "run_training",
                        lambda jobs, **kw: ran.append(len(jobs)) or real(jobs, **kw))
    # The same K again trains nothing; K = 2 trains only the second trial.
    again = confirm_best(study, defn, 1, in_tmp / "runs", progress=False)
    assert ran == [0] and again[0].runs == stored
    both = confirm_best(study, defn, 2, in_tmp / "runs", progress=False)
    assert ran == [0, 1] and [c.trial.number for c in both] == [2, 0]


def test_the_cli_says_when_no_trial_is_safe_to_confirm(in_tmp, capsys):
    (in_tmp / "one.toml").write_text(textwrap.dedent(ONE_TRIAL))
    assert main(["study", "one.toml", "--confirm", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "No safe trial to confirm" in out


def test_confirm_needs_a_positive_count(in_tmp, capsys):
    assert main(["study", "tau-sweep", "--confirm", "0"]) == 2
    err = capsys.readouterr().err
    assert "--confirm must be a number of trials >= 1" in err and len(err.splitlines()) == 1
    assert not (in_tmp / "safedrl-studies.db").exists()


def test_a_diverged_retrain_counts_against_the_trial_and_is_not_retried(in_tmp, monkeypatch):
    import studies.confirmation as confirmation
    from safedrl.comparison.jobs import SeedOutcome

    study, defn = _tuned_study(in_tmp)
    calls = []

    def diverge(jobs, workers=1, on_done=None):
        calls.append(len(jobs))
        for i, job in enumerate(jobs):
            on_done(SeedOutcome(job.token, job.spec.seed, None, None,
                                {"status": "diverged", "stop_reason": "non-finite loss",
                                 "run_dir": str(job.spec.run_dir), "wall_s": 1.0}),
                    i + 1, len(jobs))
        return []

    monkeypatch.setattr(confirmation, "run_training", diverge)
    (c,) = confirm_best(study, defn, 1, in_tmp / "runs", progress=False)
    # Not dropped from the table: an uncertified seed, so never confirmed Safe.
    assert c.verdict == "uncertified" and c.per_seed == "diverged"
    assert "0/1 stay Safe" in confirmation.confirmation_markdown([c], defn)
    # Stored, so the same command does not train it again.
    confirm_best(study, defn, 1, in_tmp / "runs", progress=False)
    assert calls == [1, 0]
