"""The ε frontier: a study with two objectives (return up, violation bound down) keeps both per
trial, names its Pareto front, and the report draws return against bound with the world's
controllers on the same certification episodes."""

import textwrap

import optuna
import pytest
from test_studies import TINY

from safedrl.errors import UsageError
from studies import load_study, run_study, trial_rows
from studies.frontier import CONTROLLER_PREFIX, Point, pareto_front

FRONTIER = TINY.replace('sampler = "grid"', 'sampler = "grid"\nobjectives = ["return", '
                        '"violation_bound"]\ncontrollers = ["rule"]').replace(
    "\n[space.clip_range]\nvalues = [0.1, 0.2]\n", "")


def _load(tmp, text, name="frontier.toml"):
    path = tmp / name
    path.write_text(textwrap.dedent(text))
    return load_study(path)


def test_a_frontier_study_keeps_return_and_bound_and_draws_them(in_tmp):
    from safedrl.cli import main

    defn = _load(in_tmp, FRONTIER)
    assert defn.frontier and defn.controllers == ("rule",)
    study = run_study(defn, "sqlite:///s.db", progress=False)
    assert [d.name for d in study.directions] == ["MAXIMIZE", "MINIMIZE"]
    trials = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(trials) == 2
    for t in trials:
        assert t.values[1] == pytest.approx(t.user_attrs["violation_bound"])
    rows = trial_rows(study)
    assert {r["pareto front"] for r in rows} <= {"yes", ""}
    assert sum(r["pareto front"] == "yes" for r in rows) == len(study.best_trials) >= 1
    # The report: the frontier figure, with the rule controller evaluated once and stored.
    assert main(["study", "frontier.toml", "--storage", "sqlite:///s.db", "--report", "rep",
                 "--quiet"]) == 0
    assert (in_tmp / "rep" / "frontier.png").stat().st_size > 0
    again = optuna.load_study(study_name=study.study_name, storage="sqlite:///s.db")
    stored = again.user_attrs[f"{CONTROLLER_PREFIX}rule"]
    assert stored["episodes"] == defn.certify_episodes


def test_the_front_keeps_only_undominated_points():
    pts = [Point("a", 10, 0.5, 0.4, False), Point("b", 8, 0.1, 0.0, False),
           Point("c", 7, 0.2, 0.1, False), Point("d", 10, 0.6, 0.5, False)]
    assert [p.label for p in pareto_front(pts)] == ["b", "a"]


@pytest.mark.parametrize("extra, message", [
    ('objectives = ["violation_bound"]', "objectives must be one of"),
    ('objectives = ["return", "violation_bound"]\npruner = "median"', "cannot prune"),
    ('controllers = ["drone-pid"]', "controllers: controller 'drone-pid' drives"),
    ('controllers = "rule"', "controllers must be a list"),
])
def test_bad_frontier_settings_are_refused(tmp_path, extra, message):
    text = TINY.replace('sampler = "grid"\n', f'sampler = "grid"\n{extra}\n')
    with pytest.raises(UsageError, match=message):
        _load(tmp_path, text)


def test_nsga2_needs_two_objectives(tmp_path):
    text = TINY.replace('sampler = "grid"', 'sampler = "nsga2"\ntrials = 2')
    with pytest.raises(UsageError, match="nsga2 is for two objectives"):
        _load(tmp_path, text)


def test_a_frontier_of_expected_cost_trials_is_refused(tmp_path):
    text = FRONTIER.replace('agent = "ppo"', 'agent = "safeguard"').replace(
        "[fixed]", '[fixed]\nconstraint = "expected_cost"')
    with pytest.raises(UsageError, match="is judged by its cost bound"):
        _load(tmp_path, text)
