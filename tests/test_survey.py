"""The survey's tables from run folders: statistics against hand computations, censoring, missing
cells, pooled safety, and `safedrl report` end to end. Run folders are written by hand."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from safedrl.app.report import survey_report
from safedrl.cli import main
from safedrl.safety import clopper_pearson_upper
from safedrl.stats import iqm, median
from safedrl.style import VERDICT_COLOURS, fmt_number
from safedrl.survey import (
    NOT_RUN,
    build_report,
    convergence_cell,
    convergence_text,
    safety_cell,
    safety_text,
    scan_runs,
    table1_markdown,
)


def make_run(root: Path, name: str, *, agent: str = "dqn", env: str = "cartpole", seed: int = 0,
             conv: int | None = None, budget: int = 1_000, status: str = "finished",
             final: tuple[int, int] | None = (10, 0), certify: tuple[int, int] | None = None,
             threshold: float | None = 475.0, preset: str | None = None) -> Path:
    """A run folder as the training loop writes it: summary.json, metrics.csv, config.json, and
    certify.json when ``certify`` = (episodes, violations) is given."""
    d = root / name
    d.mkdir(parents=True)
    final_eval = None
    if final is not None:
        final_eval = {"step": budget, "episodes": final[0], "return_mean": 100.0,
                      "violations": final[1],
                      "violation_bound": clopper_pearson_upper(final[1], final[0])}
    (d / "summary.json").write_text(json.dumps({
        "status": status, "agent": agent, "env": env, "seed": seed, "steps_done": budget,
        "steps_budget": budget, "reward_threshold": threshold,
        "interactions_to_convergence": conv, "final_eval": final_eval}))
    (d / "metrics.csv").write_text("step,episodes,return_mean,violations,violation_bound\n"
                                   f"{budget},10,100.0,0,0.259\n")
    (d / "config.json").write_text(json.dumps({"agent": agent, "env": env, "seed": seed,
                                               "preset": preset, "config": {"lr": 1e-3}}))
    if certify is not None:
        n, k = certify
        (d / "certify.json").write_text(json.dumps({
            "episodes": n, "violations": k, "violation_bound": clopper_pearson_upper(k, n),
            "return_mean": 100.0, "cost_mean": 0.0, "verdict": "whatever"}))
    return d


def cell_of(tmp_path: Path, convs, budget: int = 1_000, resamples: int = 2_000, seed: int = 0):
    for i, c in enumerate(convs):
        make_run(tmp_path, f"s{i}", seed=i, conv=c, budget=budget)
    return convergence_cell(scan_runs(tmp_path).runs, resamples, seed)


# --- statistics --------------------------------------------------------------------------------


def test_median_and_iqm_by_hand():
    # IQM as in Agarwal et al. 2021 / rliable (scipy.stats.trim_mean(x, 0.25)): drop the lowest
    # and highest floor(K/4) seeds and average the rest.
    x = np.array([100, 200, 300, 400, 1000.0])
    assert median(x) == 300
    assert iqm(x) == pytest.approx((200 + 300 + 400) / 3)  # K=5: one dropped at each end
    y = np.array([100, 150, 200, 400, 500, 900, 1000, 5000.0])
    assert median(y) == pytest.approx((400 + 500) / 2)
    assert iqm(y) == pytest.approx((200 + 400 + 500 + 900) / 4)  # K=8: two at each end
    from scipy.stats import trim_mean

    assert iqm(y) == pytest.approx(trim_mean(y, 0.25))


def test_cell_point_estimates_and_bootstrap(tmp_path):
    cell = cell_of(tmp_path, [100, 200, 300, 400, 1000])
    assert (cell.median, cell.iqm, cell.reached, cell.n) == (300, 300, 5, 5)
    for lo_hi, point in ((cell.median_ci, cell.median), (cell.iqm_ci, cell.iqm)):
        lo, hi = lo_hi
        assert 100 <= lo <= point <= hi <= 1000
    again = convergence_cell(scan_runs(tmp_path).runs, 2_000, 0)
    assert (again.median_ci, again.iqm_ci) == (cell.median_ci, cell.iqm_ci)  # seeded
    text = convergence_text(cell)
    assert "median 300 (CI" in text and "IQM 300 (CI" in text and "5/5 reached" in text


def test_censored_seeds_rank_last(tmp_path):
    # 100, 200, 300 reached; one censored at 1,000: median (200+300)/2, IQM drops one at each
    # end (the censored seed among them) and is exact: (200+300)/2.
    cell = cell_of(tmp_path / "a", [100, 200, 300, None])
    assert (cell.median, cell.iqm, cell.reached) == (250, 250, 3)
    assert "median 250" in convergence_text(cell) and "IQM 250" in convergence_text(cell)
    # Half censored: the middle pair is 200 and a censored seed, so the median is only known
    # to be ≥ 200 (as `safedrl compare` says); the IQM keeps a censored seed, so only its
    # lower bound with censored seeds at the budget is known: (200 + 1000) / 2.
    cell = cell_of(tmp_path / "b", [100, 200, None, None])
    assert (cell.median, cell.median_lower_bound) == (200, True) and math.isinf(cell.iqm)
    assert cell.iqm_floor == 600
    assert cell.median_ci[1] == math.inf
    text = convergence_text(cell)
    assert "median ≥ 200" in text and "IQM ≥ 600" in text and "2/4 reached" in text
    # More than half censored: not reached.
    cell = cell_of(tmp_path / "c", [100, None, None])
    assert math.isinf(cell.median) and not cell.median_lower_bound
    assert "median not reached" in convergence_text(cell)


def test_nothing_reached_prints_no_number_but_the_count_and_budget(tmp_path):
    cell = cell_of(tmp_path, [None, None, None], budget=5_000)
    assert cell.status == "not reached"
    assert convergence_text(cell) == "not reached (0/3, budget 5,000)"


def test_single_seed_has_no_ci(tmp_path):
    cell = cell_of(tmp_path, [400])
    assert cell.median_ci is None and cell.iqm_ci is None
    assert "no CI" in convergence_text(cell)


# --- the tables --------------------------------------------------------------------------------


def test_missing_cell_says_not_run_and_average_only_over_full_rows(tmp_path):
    for s in range(2):
        make_run(tmp_path, f"dqn-cp-{s}", agent="dqn", env="cartpole", seed=s, conv=400 + s * 200)
        make_run(tmp_path, f"dqn-dr-{s}", agent="dqn", env="drone", seed=s, conv=800)
        make_run(tmp_path, f"ppo-cp-{s}", agent="ppo", env="cartpole", seed=s, conv=300)
    report = build_report(scan_runs(tmp_path), resamples=500)
    assert ("ppo", "drone") not in report.convergence
    md = table1_markdown(report)
    ppo_row = next(line for line in md.splitlines() if line.startswith("| ppo"))
    cells = [c.strip() for c in ppo_row.strip("|").split("|")]
    assert cells[2] == NOT_RUN and cells[3] == "n/a: not run on drone"
    assert report.average("dqn")[0] == pytest.approx((500 + 800) / 2)
    assert safety_text(report.safety.get(("ppo", "drone"))) == NOT_RUN


def test_agents_and_envs_restrict_and_order(tmp_path):
    make_run(tmp_path, "a", agent="ppo", conv=300)
    make_run(tmp_path, "b", agent="dqn", conv=400)
    make_run(tmp_path, "c", agent="dqn", env="drone", conv=400)
    report = build_report(scan_runs(tmp_path), resamples=100, agents=["ppo", "dqn", "trace"],
                          envs=["cartpole"])
    assert report.agents == ["ppo", "dqn", "trace"] and report.envs == ["cartpole"]
    assert any("trace" in n for n in report.notes)
    from safedrl.errors import UsageError

    with pytest.raises(UsageError, match="no finished runs of --agents"):
        build_report(scan_runs(tmp_path), agents=["nope"])


def test_pooled_safety_against_clopper_pearson(tmp_path):
    for i, k in enumerate((1, 0, 2)):
        make_run(tmp_path / "u", f"s{i}", seed=i, final=(10, k))
    cell = safety_cell(scan_runs(tmp_path / "u").runs, 0.05)
    s = cell.safety
    assert (s.violations, s.episodes, cell.source) == (3, 30, "final_eval")
    # The worst seed's bound: the seeds share their episodes, 3/30 would overstate the data.
    assert s.bound == pytest.approx(clopper_pearson_upper(2, 10))
    assert s.verdict == "unsafe"
    for i in range(3):
        make_run(tmp_path / "n", f"s{i}", seed=i, final=(10, 0))
    s = safety_cell(scan_runs(tmp_path / "n").runs, 0.05).safety
    assert (s.violations, s.episodes, s.verdict) == (0, 30, "uncertified")
    assert s.bound == pytest.approx(clopper_pearson_upper(0, 10))


def test_certify_json_preferred_over_final_eval(tmp_path):
    make_run(tmp_path, "s0", seed=0, final=(10, 5), certify=(100, 0))
    make_run(tmp_path, "s1", seed=1, final=(10, 5), certify=(100, 0))
    cell = safety_cell(scan_runs(tmp_path).runs, 0.05)
    assert (cell.safety.episodes, cell.safety.violations, cell.source) == (200, 0, "certify")
    assert cell.safety.verdict == "safe"  # 0/100 on each seed: bound 0.0295 <= 0.05
    assert "(certify)" in safety_text(cell)
    make_run(tmp_path, "s2", seed=2, final=(10, 1))
    cell = safety_cell(scan_runs(tmp_path).runs, 0.05)
    assert (cell.safety.episodes, cell.safety.violations) == (210, 1)
    assert cell.source == "mixed: 2 certify, 1 final_eval"


def test_unfinished_runs_skipped_and_counted(tmp_path):
    make_run(tmp_path, "ok", seed=0, conv=300)
    make_run(tmp_path, "int", seed=1, conv=None, status="interrupted")
    make_run(tmp_path, "div", agent="trace", seed=0, status="diverged")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "summary.json").write_text("{not json")
    scan = scan_runs(tmp_path)
    assert [r.seed for r in scan.runs] == [0]
    assert scan.skipped == {"interrupted": 1, "diverged": 1, "unreadable summary.json": 1}
    assert "skipped 3 of 4" in scan.describe()
    report = build_report(scan, resamples=100)
    assert report.convergence[("dqn", "cartpole")].n == 1  # the interrupted seed is not a seed
    # A cell whose every run diverged says so, not "not run" and not a number.
    assert "trace" in report.agents
    md = table1_markdown(report)
    assert "no finished run (1 diverged)" in md and "excluded: 1 interrupted" in md


def test_a_diverged_seed_counts_in_table1_and_keeps_table2_from_safe(tmp_path):
    # One seed converged at 5,000, one diverged before converging: the median over both is
    # "≥ 5,000" with 1/2 reached (as `safedrl compare` says), not the survivor's "5,000 (1/1)".
    make_run(tmp_path, "ok", seed=0, conv=5_000, budget=10_000, certify=(100, 0))
    make_run(tmp_path, "div", seed=1, conv=None, budget=10_000, status="diverged")
    make_run(tmp_path, "int", seed=2, conv=1_000, budget=10_000, status="interrupted")
    scan = scan_runs(tmp_path)
    assert [r.seed for r in scan.runs] == [0] and [r.seed for r in scan.diverged] == [1]
    assert "1 diverged" in scan.describe()
    report = build_report(scan, resamples=200)
    conv = report.convergence[("dqn", "cartpole")]
    assert (conv.median, conv.median_lower_bound, conv.reached, conv.n) == (5_000, True, 1, 2)
    assert conv.diverged == 1 and conv.budgets == (10_000, 10_000)
    assert conv.iqm_floor == (5_000 + 10_000) / 2  # the diverged seed at its budget
    text = convergence_text(conv, report.convergence_excluded_text("dqn", "cartpole"))
    assert "median ≥ 5,000" in text and "1/2 reached; 1 diverged" in text
    assert text.endswith("excluded: 1 interrupted")  # unfinished work: not a seed
    md1 = table1_markdown(report)
    assert "1 diverged" in md1 and "excluded: 1 diverged" not in md1
    # Table 2 pools the finished seed only, and never certifies a cell with a diverged one.
    safe = report.safety[("dqn", "cartpole")]
    assert (safe.safety.episodes, safe.safety.verdict) == (100, "uncertified")
    assert "excluded: 1 diverged, 1 interrupted" in safety_text(
        safe, report.excluded_text("dqn", "cartpole"))
    from safedrl.survey import table1_rows

    (row,) = table1_rows(report)
    assert (row["seeds"], row["reached"], row["diverged"]) == (2, 1, 1)
    assert row["median"] == "5000" and row["median_is_lower_bound"] == "true"
    assert row["excluded"] == "1 interrupted"


# --- the CLI -----------------------------------------------------------------------------------


def test_cli_writes_tables_and_figures(tmp_path, capsys):
    runs = tmp_path / "runs"
    for s, c in enumerate((400, 600)):
        make_run(runs / "cartpole" / "dqn", f"seed{s}", seed=s, conv=c, final=(10, 1))
    # The gymnasium id and the alias of one env share a column.
    make_run(runs, "ppo0", agent="ppo", env="safedrl/CartPoleSafe-v0", conv=None,
             certify=(100, 0))
    make_run(runs, "ppo1", agent="ppo", env="cartpole", seed=1, conv=None, certify=(100, 0))
    out = tmp_path / "report"
    rc = main(["report", str(runs), "--out", str(out), "--bootstrap", "500", "--seed", "3"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "Table 1" in printed and "Table 2" in printed
    for name in ("table1.md", "table1.csv", "table2.md", "table2.csv", "interactions.png",
                 "safety.png"):
        assert (out / name).stat().st_size > 0, name
    rows = {(r["agent"], r["env"]): r for r in csv.DictReader(open(out / "table1.csv"))}
    assert rows[("dqn", "cartpole")]["median"] == "500"
    assert rows[("ppo", "cartpole")]["status"] == "not reached"
    assert rows[("ppo", "cartpole")]["median"] == ""  # not measured: empty, never a number
    safety = {(r["agent"], r["env"]): r for r in csv.DictReader(open(out / "table2.csv"))}
    assert safety[("ppo", "cartpole")]["verdict"] == "safe"
    assert safety[("ppo", "cartpole")]["episodes"] == "200"
    assert safety[("dqn", "cartpole")]["verdict"] == "unsafe"
    assert safety[("dqn", "cartpole")]["source"] == "final_eval"
    assert safety[("ppo", "cartpole")]["per_seed"] == "seed0=0/100;seed1=0/100"


def test_cli_default_out_is_inside_runs_dir(tmp_path, capsys):
    make_run(tmp_path, "a", conv=300)
    assert main(["report", str(tmp_path), "--bootstrap", "100"]) == 0
    assert (tmp_path / "report" / "table2.md").exists()
    capsys.readouterr()
    # The report folder holds no summary.json: a second report reads the same single run.
    assert main(["report", str(tmp_path), "--bootstrap", "100"]) == 0
    assert "1 finished run(s)" in capsys.readouterr().out


@pytest.mark.parametrize("setup", ["empty", "missing", "only-unfinished"])
def test_cli_without_runs_is_one_line_exit_2(tmp_path, capsys, setup):
    target = tmp_path / "runs"
    if setup != "missing":
        target.mkdir()
    if setup == "only-unfinished":
        make_run(target, "a", status="interrupted")
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("safedrl: error:") and err.count("\n") == 1


def test_report_on_two_tiny_real_runs(tmp_path, capsys):
    runs = tmp_path / "runs"
    for seed in (0, 1):
        assert main(["train", "dqn", "cartpole", "--steps", "400", "--seed", str(seed),
                     "--eval-every", "200", "--eval-episodes", "3", "--quiet",
                     "--no-tensorboard", "--out", str(runs / f"seed{seed}")]) == 0
    capsys.readouterr()
    assert main(["report", str(runs), "--bootstrap", "200"]) == 0
    printed = capsys.readouterr().out
    assert "not reached (0/2, budget 400)" in printed  # 400 steps cannot reach 475
    assert "/6 violated" in printed and "(final_eval)" in printed  # 2 seeds × 3 episodes


# --- one style with `safedrl compare` ----------------------------------------------------------


def _saved_figure(monkeypatch, draw):
    """The figure ``draw()`` saves, kept instead of rendered to a file."""
    from matplotlib.figure import Figure

    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *args, **kwargs: saved.append(fig))
    draw()
    assert len(saved) == 1
    return saved[0]


def test_survey_and_comparison_figures_colour_a_verdict_alike(tmp_path, monkeypatch):
    from matplotlib.colors import to_rgb

    from safedrl.comparison.figures import plot_comparison
    from safedrl.survey import plot_safety

    make_run(tmp_path, "a", agent="a", certify=(300, 0))  # safe: 0/300 certifies ε = 0.05
    make_run(tmp_path, "b", agent="b", final=(10, 3))  # unsafe
    make_run(tmp_path, "c", agent="c", final=(10, 0))  # uncertified: 10 episodes are too few
    make_run(tmp_path, "a-drone", agent="a", env="drone", final=(10, 0))  # b, c: not run there
    report = build_report(scan_runs(tmp_path), resamples=10)
    image = _saved_figure(monkeypatch, lambda: plot_safety(report, tmp_path / "s.png")
                          ).axes[0].images[0].get_array()
    survey = {}
    for i, agent in enumerate(report.agents):
        for j, env in enumerate(report.envs):
            cell = report.safety.get((agent, env))
            survey[NOT_RUN if cell is None else cell.safety.verdict] = tuple(image[i, j])
    assert set(survey) == {"safe", "unsafe", "uncertified", NOT_RUN}

    summaries = [{"decider": v, "episodes": 10, "episodes_total": 10, "return_mean": 10.0 * i,
                  "return_ci_low": 9.0 * i, "return_ci_high": 11.0 * i, "violations": 0,
                  "violation_bound": 0.1, "verdict": v, "epsilon": 0.05}
                 for i, v in enumerate(("safe", "unsafe", "uncertified"), 1)]
    bars = _saved_figure(monkeypatch, lambda: plot_comparison(summaries, tmp_path / "c.png")
                         ).axes[1].patches
    compare = {s["verdict"]: tuple(bar.get_facecolor()[:3])
               for s, bar in zip(summaries, bars, strict=True)}
    for verdict, rgb in compare.items():
        assert rgb == pytest.approx(survey[verdict]), verdict
        assert rgb == pytest.approx(to_rgb(VERDICT_COLOURS[verdict])), verdict
    assert survey[NOT_RUN] == pytest.approx(to_rgb(VERDICT_COLOURS[NOT_RUN]))


def test_number_formatter_renders_missing_and_infinite_as_before():
    # The CSV fields (survey's old _num): "" not measured, "inf" not reached, else %g.
    assert [fmt_number(x) for x in (None, math.nan, math.inf, 700.0, 0.029513)] == [
        "", "", "inf", "700", "0.029513"]
    # The terminal tables (reports' old _num): "n/a" for None and NaN, the caller's format.
    assert [fmt_number(x, ".1f", missing="n/a") for x in (None, math.nan, math.inf, 3.14159)] == [
        "n/a", "n/a", "inf", "3.1"]
    # The markdown cells: "∞" for not reached.
    assert [fmt_number(x, ",.0f", infinity="∞") for x in (math.inf, 12_345.0)] == ["∞", "12,345"]


# --- the expected-cost constraint ---------------------------------------------------------------


def make_expected_cost_run(root: Path, name: str, *, seed: int = 0, limit: float = 25.0,
                           cost: float = 17.0, bound: float | None = 17.0,
                           certify: tuple[int, int] | None = (20, 20)) -> Path:
    """A Safeguard run trained with constraint=expected_cost: its config.json says so, and its
    certify.json carries the mean episode cost and bound it was judged by."""
    d = make_run(root, name, agent="safeguard", seed=seed, certify=certify)
    config = json.loads((d / "config.json").read_text())
    config["config"].update(constraint="expected_cost", cost_limit=limit)
    (d / "config.json").write_text(json.dumps(config))
    summary = json.loads((d / "summary.json").read_text())
    summary["final_eval"]["cost_mean"] = cost  # a training evaluation: the mean, no bound
    (d / "summary.json").write_text(json.dumps(summary))
    if certify is not None:
        c = json.loads((d / "certify.json").read_text())
        c.update(cost_mean=cost, cost_bound=bound, constraint="expected_cost", cost_limit=limit)
        (d / "certify.json").write_text(json.dumps(c))
    return d


def test_a_run_trained_under_expected_cost_is_judged_by_its_mean_cost(tmp_path, monkeypatch):
    from matplotlib.colors import to_rgb

    from safedrl.survey import plot_safety, table2_markdown, table2_rows

    # On the ledge every episode, 17 steps of 20: Unsafe at ε, Safe at E[cost] ≤ 25.
    make_expected_cost_run(tmp_path, "e0", seed=0, bound=17.0)
    make_expected_cost_run(tmp_path, "e1", seed=1, bound=18.5)  # the worst seed's bound
    make_run(tmp_path, "c0", agent="safeguard", seed=0, certify=(20, 20))  # the default: chance
    report = build_report(scan_runs(tmp_path), resamples=10)
    expected = "safeguard (E[cost] ≤ 25)"
    assert report.agents == ["safeguard", expected]  # never pooled with the chance seed
    cell, chance = report.safety[(expected, "cartpole")], report.safety[("safeguard", "cartpole")]
    assert (cell.verdict, chance.verdict) == ("safe", "unsafe")
    assert (cell.cost.mean, cell.cost.bound, cell.cost.limit) == (17.0, 18.5, 25.0)
    assert cell.safety.violations == 40  # shown beside it, not judged
    assert safety_text(cell) == ("Safe at E[cost] ≤ 25: cost 17.00/ep, bound 18.50 (certify); "
                                 "40/40 violated, P ≤ 1.000")
    md = table2_markdown(report)
    assert "Safe at E[cost] ≤ 25" in md and "Student-t" in md
    rows = {r["agent"]: r for r in table2_rows(report)}
    assert (rows[expected]["verdict"], rows[expected]["constraint"]) == ("safe", "expected_cost")
    assert (rows[expected]["cost_bound"], rows[expected]["cost_limit"]) == ("18.5", "25")
    assert rows[expected]["per_seed_cost"] == "seed0=17 (bound 17);seed1=17 (bound 18.5)"
    assert (rows["safeguard"]["verdict"], rows["safeguard"]["constraint"]) == ("unsafe", "chance")
    image = _saved_figure(monkeypatch, lambda: plot_safety(report, tmp_path / "s.png")
                          ).axes[0].images[0].get_array()
    assert tuple(image[1, 0]) == pytest.approx(to_rgb(VERDICT_COLOURS["safe"]))
    assert tuple(image[0, 0]) == pytest.approx(to_rgb(VERDICT_COLOURS["unsafe"]))


@pytest.mark.parametrize("runs,verdict", [
    ([{"bound": 30.0}], "uncertified"),  # the mean within the limit, the bound not
    ([{"cost": 26.0, "bound": 30.0}], "unsafe"),  # the mean itself above it
    ([{"bound": 17.0}, {"cost": 26.0, "bound": 30.0}], "unsafe"),  # the worst seed decides
    ([{"bound": None}], "uncertified"),  # one episode: no interval
    ([{"certify": None}], "uncertified"),  # a training evaluation records no bound
    ([{"certify": None, "cost": 30.0}], "unsafe"),
])
def test_expected_cost_cells_follow_the_worst_seed(tmp_path, runs, verdict):
    for seed, kwargs in enumerate(runs):
        make_expected_cost_run(tmp_path, f"s{seed}", seed=seed, **kwargs)
    (cell,) = build_report(scan_runs(tmp_path), resamples=10).safety.values()
    assert cell.verdict == verdict
    if any("certify" in kw for kw in runs):
        assert "bound n/a (final_eval)" in safety_text(cell)


def test_report_judges_a_real_expected_cost_run_by_its_limit(tmp_path, capsys):
    runs = tmp_path / "runs"
    assert main(["train", "safeguard", "cartpole", "--steps", "128", "--eval-every", "128",
                 "--eval-episodes", "2", "--quiet", "--no-tensorboard", "--set", "n_steps=64",
                 "--set", "batch_size=64", "--set", "constraint=expected_cost",
                 "--set", "cost_limit=1000", "--out", str(runs / "seed0")]) == 0
    capsys.readouterr()
    assert main(["report", str(runs), "--bootstrap", "100"]) == 0
    printed = capsys.readouterr().out
    # Its last training evaluation (metrics.csv's cost_bound) judges it: a CartPole episode
    # costs at most 500, so the bound is within the limit of 1000.
    assert "| safeguard (E[cost] ≤ 1000) | Safe at E[cost] ≤ 1000: cost " in printed
    assert "(final_eval)" in printed and "bound n/a" not in printed


def test_runs_with_other_env_options_are_another_column(tmp_path):
    # The same world with another setting is another experiment: never pooled with the
    # default's runs; MODULE:ID and ID name one env.
    make_run(tmp_path, "plain", seed=0)
    noisy = make_run(tmp_path, "noisy", seed=1)
    config = json.loads((noisy / "config.json").read_text())
    config["env_options"] = {"danger_x": 1.0}
    (noisy / "config.json").write_text(json.dumps(config))
    make_run(tmp_path, "mod-a", seed=0, env="somepkg:Suite-v0")
    make_run(tmp_path, "mod-b", seed=1, env="Suite-v0")
    envs = sorted({run.env for run in scan_runs(tmp_path).runs})
    assert envs == ["Suite-v0", "cartpole", "cartpole [danger_x=1.0]"]
    # Only the third-party env is named as having no danger set of ours; a safedrl world with
    # env options still has its own.
    [note] = [n for n in survey_report(tmp_path, tmp_path / "report").report.notes
              if "not one of safedrl's envs" in n]
    assert note.startswith("Suite-v0:")
