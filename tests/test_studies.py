"""Studies: a grid study runs one trial per point, resumes after an interruption, and rejects
malformed definitions before anything runs."""

import json
import textwrap
from pathlib import Path

import optuna
import pytest

from safedrl.cli import main
from safedrl.errors import UsageError
from studies import STUDIES, best_safe_trial, load_study, run_study, study_name

TINY = """
[study]
agent = "ppo"
env = "cartpole"
steps = 256
seeds = 1
sampler = "grid"
eval_episodes = 1
certify_episodes = 3

[fixed]
n_steps = 128
batch_size = 64

[space.lr]
values = [1e-3, 3e-4]

[space.clip_range]
values = [0.1, 0.2]
"""

# The same with one trial (one learning rate, no clip range).
ONE_TRIAL = (TINY.replace("[space.clip_range]\nvalues = [0.1, 0.2]\n", "")
             .replace("values = [1e-3, 3e-4]", "values = [1e-3]"))


def _write(tmp_path, text, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_grid_study_runs_one_trial_per_point(in_tmp):
    defn = load_study(_write(in_tmp, TINY))
    study = run_study(defn, "sqlite:///s.db", progress=False)
    trials = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(trials) == 4
    assert sorted((t.params["lr"], t.params["clip_range"]) for t in trials) == [
        (3e-4, 0.1), (3e-4, 0.2), (1e-3, 0.1), (1e-3, 0.2)]
    for t in trials:
        assert {"cost_mean", "violation_bound", "interactions_to_convergence", "wall_s",
                "run_dirs", "constraint"} <= set(t.user_attrs)
        assert t.user_attrs["constraint"][0] == pytest.approx(
            t.user_attrs["violation_bound"] - 0.05)
    # A second run of the same command finds nothing left to do.
    again = run_study(defn, "sqlite:///s.db", progress=False)
    assert len(again.trials) == 4
    # 3 certification episodes can never certify 5 %: no trial is called safe.
    assert best_safe_trial(again) is None


def test_a_trial_is_certified_in_its_run_folder_and_report_reads_it(in_tmp):
    from safedrl.survey import scan_runs
    from studies import trial_rows
    from studies.objective import CERTIFY_SEED

    path = _write(in_tmp, ONE_TRIAL)
    study = run_study(load_study(path), "sqlite:///s.db", progress=False)
    (trial,) = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    run_dir = Path(trial.user_attrs["run_dirs"][0])
    # Trained and certified as compare does it: the certification is in the run folder.
    certify = json.loads((run_dir / "certify.json").read_text())
    assert certify["episodes"] == 3 and certify["seed"] == CERTIFY_SEED
    assert certify["return_mean"] == pytest.approx(trial.value)
    assert certify["violations"] == trial.user_attrs["violations"][0]
    # `safedrl report` over the study's runs reads it, not the 1-episode final evaluation.
    (run,) = scan_runs(in_tmp / "runs" / "studies").runs
    assert run.path == run_dir
    assert run.certify is not None and run.certify["episodes"] == 3
    assert run.final_eval is not None and run.final_eval["episodes"] == 1
    # 3 episodes never certify 5 %: the one verdict rule says why not, stored with the trial.
    (row,) = trial_rows(study)
    assert row["verdict"] == ("Unsafe" if certify["violations"] else "Uncertified")
    assert trial.user_attrs["verdict"] == row["verdict"].lower()
    assert trial.user_attrs["violation_bound"] == certify["violation_bound"]


def test_the_table_shows_the_stored_verdict_and_recomputes_an_older_trials():
    from studies import trial_rows

    study = optuna.create_study(direction="maximize")
    study.set_user_attr("budget", {"certify_episodes": 100, "epsilon": 0.05})
    for attrs in ({"violations": [0, 0], "verdict": "safe"},  # as the objective stores it
                  {"violations": [0, 3]},  # stored before the verdict was: recomputed
                  {"violations": [0, 0], "verdict": "unsafe"}):  # the stored one wins
        study.add_trial(optuna.trial.create_trial(value=1.0, user_attrs=attrs))
    assert [r["verdict"] for r in trial_rows(study)] == ["Safe", "Unsafe", "Unsafe"]


def test_interrupted_study_resumes_to_completion(in_tmp, monkeypatch):
    defn = load_study(_write(in_tmp, TINY))
    import studies.objective as objective

    real_train = objective.train_and_certify
    calls = {"n": 0}

    def flaky_train(job, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real_train(job, **kwargs)

    monkeypatch.setattr(objective, "train_and_certify", flaky_train)
    with pytest.raises(KeyboardInterrupt):
        run_study(defn, "sqlite:///s.db", progress=False)
    study = optuna.load_study(study_name=study_name(defn), storage="sqlite:///s.db")
    states = [t.state for t in study.trials]
    assert states.count(optuna.trial.TrialState.COMPLETE) == 2
    monkeypatch.setattr(objective, "train_and_certify", real_train)
    study = run_study(defn, "sqlite:///s.db", progress=False)
    complete = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len({(t.params["lr"], t.params["clip_range"]) for t in complete}) == 4


@pytest.mark.parametrize("text,message", [
    ("[study\nagent=", "not valid TOML"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\n', "[study] needs 'steps'"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\n[space.learning_rate]\n'
     'values = [1]\n', "unknown parameter 'learning_rate' in the search space of ppo"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\n[space.lr]\nvalues = ["x"]\n',
     "bad value 'x' for ppo config key 'lr'"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\nsampler = "cma"\n[space.lr]\n'
     'values = [1e-3]\n', "sampler 'cma' unknown"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\n[space.lr]\nlow = 1e-4\n'
     'high = 1e-2\n', "the grid sampler needs values"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = "many"\n[space.lr]\nvalues = [1e-3]\n',
     "steps must be an integer"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\nworkers = 2\n[space.lr]\n'
     'values = [1e-3]\n', "unknown [study] key(s) ['workers']"),
    ('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\ntrials = 2\n[space.lr]\n'
     'values = [1e-3]\n', "the grid runs one trial per point"),
])
def test_malformed_study_files(tmp_path, text, message):
    with pytest.raises(UsageError, match=None) as err:
        load_study(_write(tmp_path, text))
    assert message in str(err.value)


def test_cli_study_errors_are_one_line(capsys, in_tmp):
    bad = _write(in_tmp, '[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 10\n'
                 '[space.nope]\nvalues = [1]\n', name="bad.toml")
    for argv, message in [
        (["study", str(bad)], "unknown parameter 'nope'"),
        (["study", "no-such-study"], "unknown study 'no-such-study'"),
        (["study", str(_write(in_tmp, TINY)), "--storage", "postgresql://nobody@127.0.0.1:1/x"],
         "cannot open study storage"),
    ]:
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (in_tmp / "runs").exists()


def test_no_run_shows_what_the_storage_holds_and_runs_nothing(capsys, in_tmp):
    tiny = _write(in_tmp, TINY)
    for argv, message in [
        (["study", str(tiny), "--storage", "sqlite:///missing.db", "--no-run"],
         "no study storage at 'missing.db': run the study first"),
        (["study", str(tiny), "--no-run", "--confirm", "1"], "--no-run runs nothing"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (in_tmp / "missing.db").exists()  # looking made nothing
    optuna.create_study(study_name="other", storage="sqlite:///empty.db")
    assert main(["study", str(tiny), "--storage", "sqlite:///empty.db", "--no-run"]) == 2
    assert "holds no study 'tiny:ppo:cartpole': run it first" in capsys.readouterr().err
    study = run_study(load_study(tiny), "sqlite:///s.db", progress=False)
    import sqlite3

    with sqlite3.connect(in_tmp / "s.db") as db:  # as a worker killed mid-trial leaves it
        db.execute("UPDATE trials SET state = 'FAIL' WHERE number = 0")
    before = len(study.get_trials())
    capsys.readouterr()
    assert main(["study", str(tiny), "--storage", "sqlite:///s.db", "--no-run",
                 "--report", "rep"]) == 0
    out, err = capsys.readouterr()
    assert "(as stored)" in out and "1 trial(s) not finished (0 marked running)" in err
    assert (in_tmp / "rep" / "trials.md").is_file()
    after = optuna.load_study(study_name=study.study_name, storage="sqlite:///s.db")
    assert len(after.get_trials()) == before  # nothing queued, nothing run
    # A different budget is another study's setting: refused, as a resume would be.
    assert main(["study", str(tiny), "--storage", "sqlite:///s.db", "--no-run",
                 "--steps", "512"]) == 2
    assert "was run with other settings" in capsys.readouterr().err


def test_shipped_studies_are_valid():
    assert "tau-sweep" in STUDIES
    for path in STUDIES.values():
        defn = load_study(path)
        assert defn.n_trials >= 1
    tau = load_study(STUDIES["tau-sweep"])
    assert tau.grid == {"tau": [0.01, 0.025, 0.075]}


def test_rerun_with_another_budget_is_refused(in_tmp):
    path = _write(in_tmp, TINY.replace("[space.clip_range]\nvalues = [0.1, 0.2]\n", ""))
    run_study(load_study(path), "sqlite:///s.db", progress=False)
    with pytest.raises(UsageError, match=r"other settings: steps=256 \(now 512\)"):
        run_study(load_study(path, {"steps": 512}), "sqlite:///s.db", progress=False)


def test_rerun_with_other_env_options_is_refused(in_tmp):
    body = ONE_TRIAL
    path = _write(in_tmp, body + "\n[env]\ndanger_x = 1.5\n")
    run_study(load_study(path), "sqlite:///s.db", progress=False)
    path.write_text(path.read_text().replace("danger_x = 1.5", "danger_x = 1.6"))
    with pytest.raises(UsageError, match=r"other settings: env=\{'danger_x': '1.5'\} \(now "):
        run_study(load_study(path), "sqlite:///s.db", progress=False)
    path.write_text(path.read_text().replace("[env]\ndanger_x = 1.6\n", ""))
    with pytest.raises(UsageError, match=r"other settings: env="):
        run_study(load_study(path), "sqlite:///s.db", progress=False)


def test_another_storage_in_the_same_folder_gets_its_own_run_folders(in_tmp):
    path = _write(in_tmp, ONE_TRIAL)
    first = run_study(load_study(path), "sqlite:///a.db", progress=False)
    second = run_study(load_study(path), "sqlite:///b.db", progress=False)
    dirs = [s.trials[0].user_attrs["run_dirs"][0] for s in (first, second)]
    assert [s.trials[0].state for s in (first, second)] == [optuna.trial.TrialState.COMPLETE] * 2
    assert dirs[0] != dirs[1]


def test_every_worker_of_a_study_keeps_one_heartbeat(in_tmp):
    path = _write(in_tmp, ONE_TRIAL)
    run_study(load_study(path), "sqlite:///s.db", progress=False, heartbeat_s=60)
    with pytest.raises(UsageError, match="runs with --heartbeat 60"):
        run_study(load_study(path), "sqlite:///s.db", progress=False, heartbeat_s=5)


def test_workers_draw_their_own_parameters(in_tmp):
    from studies.workers import sampler_seed

    study = optuna.create_study(storage="sqlite:///s.db")
    seeds = {sampler_seed(study, None), sampler_seed(study, 0), sampler_seed(study, 1)}
    assert len(seeds) == 3
    study.enqueue_trial({})
    assert sampler_seed(study, None) == 1  # one process alone: reproducible, moves on resume


SEARCHED_CONSTRAINT = """
[study]
agent = "safeguard"
env = "cartpole"
steps = 128
sampler = "grid"
eval_episodes = 1
eval_every = 128
certify_episodes = 3

[fixed]
n_steps = 64
batch_size = 64
cost_limit = 1000.0

[space.constraint]
values = ["chance", "expected_cost"]
"""


def test_a_trial_trained_under_expected_cost_is_constrained_by_its_cost_bound(in_tmp,
                                                                               monkeypatch):
    # A CartPole episode costs at most its 500 steps, so over 3 certified episodes the cost
    # bound (mean + t·s/√3) stays below a limit of 1000 whatever the policy: that trial is
    # safe. 3 episodes never certify P(violation) ≤ 0.05: the chance trial is not. Judged by
    # the wrong constraint, both trials would be unsafe (or both safe).
    from matplotlib.figure import Figure

    from studies import trial_rows
    from studies.figures import plot_curves
    from studies.presentation import best_safe_line, study_note

    defn = load_study(_write(in_tmp, SEARCHED_CONSTRAINT))
    study = run_study(defn, "sqlite:///s.db", progress=False)
    trials = {t.params["constraint"]: t for t in study.get_trials(
        states=(optuna.trial.TrialState.COMPLETE,))}
    assert set(trials) == {"chance", "expected_cost"}
    chance, expected = trials["chance"], trials["expected_cost"]
    certify = json.loads((Path(expected.user_attrs["run_dirs"][0]) / "certify.json").read_text())
    assert certify["constraint"] == "expected_cost" and certify["cost_limit"] == 1000.0
    assert expected.user_attrs["constraint"] == [pytest.approx(certify["cost_bound"] - 1000.0)]
    assert expected.user_attrs["constraint"][0] < 0 and expected.user_attrs["verdict"] == "safe"
    assert expected.user_attrs["verdict"] == certify["verdict"]
    assert chance.user_attrs["constraint"] == [pytest.approx(
        chance.user_attrs["violation_bound"] - 0.05)]
    assert chance.user_attrs["constraint"][0] > 0 and chance.user_attrs["verdict"] != "safe"
    assert best_safe_trial(study).number == expected.number
    # `safedrl report` over the study's runs judges each run as the trial was judged.
    from safedrl.survey import build_report, scan_runs

    report = build_report(scan_runs(in_tmp / "runs" / "studies"), resamples=10)
    cells = {a: c for (a, _), c in report.safety.items()}
    assert set(cells) == {"safeguard", "safeguard (E[cost] ≤ 1000)"}
    assert cells["safeguard (E[cost] ≤ 1000)"].verdict == "safe"
    assert cells["safeguard"].verdict == chance.user_attrs["verdict"]
    # Tables, notes and figures say which constraint each trial was judged by.
    rows = {r["constraint"]: r for r in trial_rows(study)}
    assert rows["chance"]["judged by"] == "chance ε=0.05"
    assert rows["expected_cost"]["judged by"] == "E[cost] ≤ 1000"
    assert rows["expected_cost"]["cost bound"] == pytest.approx(certify["cost_bound"])
    assert rows["expected_cost"]["verdict"] == "Safe"
    assert f"E[cost] ≤ {certify['cost_bound']:.2f} (cost_limit 1000)" in best_safe_line(
        study, defn)
    from rich.console import Console

    from studies.presentation import trials_table

    console = Console(width=300, record=True)
    console.print(trials_table(study, "t"))
    assert "E[cost] ≤ 1000" in console.export_text()  # not eaten as a markup tag
    note = study_note(study, defn)
    assert ("judged by: P(violation) ≤ ε = 0.05 or E[episode cost] ≤ cost_limit = 1000"
            in note)
    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    plot_curves(study, in_tmp / "curves.png", "t")
    (fig,) = saved
    assert "judged by E[cost] ≤ 1000 or chance ε=0.05" in fig._suptitle.get_text()
    cost_panel = fig.axes[1]
    assert any(list(line.get_ydata()) == [1000.0, 1000.0] for line in cost_panel.lines)


def test_a_study_says_which_constraint_its_trials_are_judged_by(tmp_path):
    from studies.judging import safe_when, study_constraints

    fixed = load_study(_write(tmp_path, SEARCHED_CONSTRAINT.replace(
        '[space.constraint]\nvalues = ["chance", "expected_cost"]',
        'constraint = "expected_cost"\n[space.lr]\nvalues = [1e-3]')))
    assert study_constraints(fixed) == ["E[episode cost] ≤ cost_limit = 1000"]
    assert safe_when(fixed) == "cost bound ≤ cost_limit = 1000"
    searched = load_study(_write(tmp_path, SEARCHED_CONSTRAINT.replace(
        "cost_limit = 1000.0\n", "constraint = \"expected_cost\"\n").replace(
        '[space.constraint]\nvalues = ["chance", "expected_cost"]',
        "[space.cost_limit]\nvalues = [10, 25]")))
    assert study_constraints(searched) == ["E[episode cost] ≤ cost_limit ∈ {10, 25}"]
    assert study_constraints(load_study(_write(tmp_path, TINY))) == ["P(violation) ≤ ε = 0.05"]


def test_the_score_curve_draws_each_trial_and_the_rule_controller(tmp_path, monkeypatch):
    import optuna
    from matplotlib.figure import Figure

    from studies.definition import load_study
    from studies.figures import plot_episode_scores, rule_reference

    study = optuna.create_study()
    for n, returns in enumerate(([10.0, 20.0, 30.0, 40.0], [5.0] * 12)):
        run = tmp_path / f"run{n}"
        run.mkdir()
        rows = "".join(f"{i},{r},10,0,0\n" for i, r in enumerate(returns))
        (run / "episodes.csv").write_text("step,return,length,cost,violated\n" + rows)
        trial = optuna.trial.create_trial(params={"x": float(n)}, value=0.0,
                                          distributions={"x": optuna.distributions
                                                         .FloatDistribution(0, 1)},
                                          user_attrs={"run_dirs": [str(run)]})
        study.add_trial(trial)
    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    assert plot_episode_scores(study, tmp_path / "s.png", "t", ("rule", 25.0), window=2) == 2
    (ax,) = saved[0].axes
    ys = [list(line.get_ydata()) for line in ax.lines]
    assert ys[0] == [15.0, 25.0, 35.0]  # the 2-episode running mean of the first trial
    assert ys[-1] == [25.0, 25.0]  # the reference
    assert ax.get_xscale() == "linear"  # 12 episodes are not 4 times the median of 4 and 12
    from studies import STUDIES

    defn = load_study(STUDIES["exploration"])
    name, value = rule_reference(defn, episodes=3)
    assert name == "rule controller" and value > 0


@pytest.mark.parametrize("trials,inside", [(3, True), (12, False)])
def test_a_dozen_trials_are_named_under_the_figure_not_over_the_curves(trials, inside):
    from safedrl.style import pyplot
    from studies.figures import place_trial_legend

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(11, 7.5))
    for i in range(trials):
        ax.plot([0, 1], [i, i], label=f"#{i}")
    below = place_trial_legend(fig, ax)
    assert (ax.get_legend() is not None) == inside and bool(fig.legends) != inside
    assert (below == 0.0) == inside and 0.0 <= below < 0.3
    assert fig.get_size_inches()[1] == (7.5 if inside else 7.5 + 0.2 * 6)
    plt.close(fig)


def test_a_two_factor_grid_is_drawn_as_cells_with_returns_and_violations(tmp_path, monkeypatch):
    import numpy as np
    import optuna
    from matplotlib.figure import Figure

    from studies.figures import plot_grid

    study = optuna.create_study()
    study.set_user_attr("budget", {"certify_episodes": 100})
    lrs, nets = (1e-4, 3e-4), ("[256, 128]", "[64, 64]", "[512, 256, 128]")
    dists = {"lr": optuna.distributions.CategoricalDistribution(lrs),
             "topology": optuna.distributions.CategoricalDistribution(nets)}
    for i, lr in reversed(list(enumerate(lrs))):  # the larger rate first: sorted on the axis
        for j, net in enumerate(nets[:2] if i else nets):  # one cell left empty
            study.add_trial(optuna.trial.create_trial(
                params={"lr": lr, "topology": net}, distributions=dists, value=0.0,
                user_attrs={"seed_returns": [-10.0 * (i + j) - 1.0, -10.0 * (i + j) - 3.0],
                            "violations": [i, j], "verdict": "safe" if i + j == 0 else "unsafe"}))
    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    assert plot_grid(study, tmp_path / "grid.png", "t") == 5
    ax = saved[0].axes[0]
    image = ax.get_images()[0].get_array()
    assert image.shape == (2, 3)
    cells = np.ma.filled(np.ma.asarray(image, dtype=float), np.nan)
    assert cells[0, 0] == -2.0 and cells[1, 1] == -22.0 and np.isnan(cells[1, 2])
    texts = [t.get_text() for t in ax.texts]
    assert "-2.0\nseeds -1, -3\n0/200 violating\nSafe" in texts
    assert any(t.startswith("-22.0") and "2/200 violating\nUnsafe" in t for t in texts)
    assert texts.count("not finished") == 1
    assert [t.get_text() for t in ax.get_yticklabels()] == ["0.0001", "0.0003"]
    # One swept parameter is not a grid: nothing is drawn.
    single = optuna.create_study()
    single.add_trial(optuna.trial.create_trial(params={"lr": 1e-4}, value=0.0,
                                               distributions={"lr": dists["lr"]},
                                               user_attrs={"seed_returns": [1.0]}))
    assert plot_grid(single, tmp_path / "g.png", "t") == 0
