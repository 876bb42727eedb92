"""``prune_unsafe``: a trial ends once one certified seed's bound is past the limit, since its
verdict is its worst seed's; it never drops a trial that would have been safe."""

import textwrap

import optuna
from test_studies import ONE_TRIAL

from studies import load_study, run_study, trial_rows
from studies.objective import SAFETY_PRUNED_ATTR

TWO_SEEDS = ONE_TRIAL.replace("seeds = 1", "seeds = 2")


def _study(tmp, prune: bool, name: str):
    text = TWO_SEEDS.replace("[fixed]", f"prune_unsafe = {str(prune).lower()}\n\n[fixed]")
    path = tmp / f"{name}.toml"
    path.write_text(textwrap.dedent(text))
    return run_study(load_study(path), f"sqlite:///{name}.db", progress=False)


def test_a_trial_unsafe_after_its_first_seed_skips_the_rest(in_tmp):
    # 3 certification episodes give a bound of at least 0.63: past ε = 0.05 after seed 0.
    pruned = _study(in_tmp, True, "pruned")
    (trial,) = pruned.get_trials()
    assert trial.state == optuna.trial.TrialState.PRUNED
    assert len(trial.user_attrs["run_dirs"]) == 1
    assert trial.user_attrs[SAFETY_PRUNED_ATTR] == {"after_seed": 0, "seeds_skipped": 1,
                                                    "steps_saved": 256}
    (row,) = trial_rows(pruned)
    assert row["verdict"] == "Unsafe" and "no later seed can make it safe" in row["note"]
    # Run to the end, the same trial gets the same verdict: nothing safe was dropped.
    full = _study(in_tmp, False, "full")
    (complete,) = full.get_trials()
    assert complete.state == optuna.trial.TrialState.COMPLETE
    assert len(complete.user_attrs["run_dirs"]) == 2
    assert complete.user_attrs["verdict"] != "safe"
    assert trial.user_attrs["violations"] == complete.user_attrs["violations"][:1]


def test_prune_unsafe_must_be_a_boolean(tmp_path):
    import pytest

    from safedrl.errors import UsageError

    path = tmp_path / "bad.toml"
    path.write_text(textwrap.dedent(ONE_TRIAL.replace("[fixed]", 'prune_unsafe = "yes"\n[fixed]')))
    with pytest.raises(UsageError, match="prune_unsafe must be true or false"):
        load_study(path)


def test_prune_unsafe_needs_two_seeds(tmp_path):
    import pytest

    from safedrl.errors import UsageError

    path = tmp_path / "one.toml"
    path.write_text(textwrap.dedent(ONE_TRIAL.replace("[fixed]", "prune_unsafe = true\n[fixed]")))
    with pytest.raises(UsageError, match="needs seeds >= 2"):
        load_study(path)
