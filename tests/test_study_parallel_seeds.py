"""A trial's seeds trained at once in processes give the numbers they give one after another,
and the study's defaults spend the cores on a trial's seeds first."""

import textwrap

import pytest
from test_studies import ONE_TRIAL

from studies import load_study, run_study
from studies.objective import seeds_at_once
from studies.runner import default_parallelism

TWO_SEEDS = ONE_TRIAL.replace("seeds = 1", "seeds = 2")


def _defn(tmp, text=TWO_SEEDS, name="two.toml"):
    path = tmp / name
    path.write_text(textwrap.dedent(text))
    return load_study(path)


def test_seeds_at_once_give_the_same_trial(in_tmp):
    defn = _defn(in_tmp)
    (one,) = run_study(defn, "sqlite:///one.db", progress=False).get_trials()
    (both,) = run_study(defn, "sqlite:///both.db", progress=False, seed_workers=2).get_trials()
    assert both.value == pytest.approx(one.value)
    for key in ("violations", "violation_bound", "cost_mean", "verdict"):
        assert both.user_attrs[key] == one.user_attrs[key]
    assert len(both.user_attrs["run_dirs"]) == 2
    # Each seed's evaluations reach Optuna (the dashboard's intermediate values), at the
    # trial's cumulative step as a sequential trial reports them.
    assert both.intermediate_values == one.intermediate_values


def test_defaults_spend_the_cores_on_seeds_first(tmp_path, monkeypatch):
    import studies.runner as runner

    defn = _defn(tmp_path)
    monkeypatch.setattr(runner, "usable_cores", lambda: 2)
    assert default_parallelism(defn) == (1, 2)
    monkeypatch.setattr(runner, "usable_cores", lambda: 8)
    assert default_parallelism(defn) == (1, 2)  # one trial: no second worker
    pruned = _defn(tmp_path, TWO_SEEDS.replace("[fixed]", 'pruner = "median"\n[fixed]'), "p.toml")
    # A pruner must watch each seed as it trains: seeds one after another.
    assert seeds_at_once(pruned, 8) == 1
    assert default_parallelism(pruned) == (1, 1)


def test_seeds_at_once_show_a_line_per_evaluation(in_tmp, capfd):
    # Bars from two processes would interleave: each evaluation is one line, naming its seed.
    run_study(_defn(in_tmp), "sqlite:///lines.db", progress=True, seed_workers=2)
    err = capfd.readouterr().err
    for seed in (0, 1):
        assert f"trial 0 seed {seed}: step 256/256: return" in err


def test_workers_show_a_line_per_evaluation(in_tmp, capfd):
    from test_studies import TINY

    path = in_tmp / "tiny.toml"
    path.write_text(textwrap.dedent(TINY))
    run_study(load_study(path), "sqlite:///w.db", progress=True, workers=2)
    err = capfd.readouterr().err
    assert "[worker " in err and "seed 0: step 256/256: return" in err
