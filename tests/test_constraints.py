"""The expected-cost constraint next to the chance constraint: the config fields and their
checks, what the multiplier is fed, the verdict on the mean episode cost, the tables, and a
learning test where the two constraints give different policies on the same seeds."""

import math
import re

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from scipy.stats import t
from toy_envs import Ledge, drive

from safedrl.agents.safeguard import Safeguard, SafeguardConfig
from safedrl.agents.trace import TRACE, TRACEConfig
from safedrl.comparison import SeedOutcome, comparison_row
from safedrl.comparison.tables import EVAL_COLUMNS, comparison_rows
from safedrl.config import apply_overrides
from safedrl.errors import UsageError
from safedrl.evaluation import EvalResult, evaluate
from safedrl.safety import Constraint, EpisodeStats, ViolationIndicator, take_measured_cost
from safedrl.seeding import seed_everything
from safedrl.stats import expected_cost, pooled_expected_cost

EXPECTED = {"constraint": "expected_cost", "cost_limit": "25"}


# --- the config fields ----------------------------------------------------------------------

@pytest.mark.parametrize("cfg", [SafeguardConfig(), TRACEConfig()], ids=["safeguard", "trace"])
def test_chance_is_the_default_and_expected_cost_is_set_with_its_limit(cfg):
    assert (cfg.constraint, cfg.cost_limit) == ("chance", 25.0)
    set_ = apply_overrides(cfg, EXPECTED)
    assert (set_.constraint, set_.cost_limit) == ("expected_cost", 25.0)


@pytest.mark.parametrize("cfg", [SafeguardConfig(), TRACEConfig()], ids=["safeguard", "trace"])
@pytest.mark.parametrize("overrides,message", [
    ({"constraint": "expected"}, "constraint must be one of 'chance', 'expected_cost', got "
                                 "'expected'"),
    ({"cost_limit": "-1"}, "cost_limit must be a finite number >= 0, got -1.0"),
    ({"cost_limit": "nan"}, "bad value 'nan' for config key 'cost_limit'"),
    ({"cost_limit": "inf"}, "bad value 'inf' for config key 'cost_limit'"),
    ({"constraint": "expected_cost", "cost_signal": "indicator"}, "use cost_signal='steps'"),
])
def test_bad_constraint_fields_are_one_line_of_error(cfg, overrides, message):
    with pytest.raises(UsageError, match=re.escape(message)) as e:
        apply_overrides(cfg, overrides)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="cost_limit must be a finite"):  # built directly
        type(cfg)(cost_limit=math.nan)


# --- what the multiplier is fed -------------------------------------------------------------

def test_the_multiplier_is_fed_the_violation_rate_or_the_mean_episode_cost():
    lanes = [ViolationIndicator(), ViolationIndicator()]
    for lane, costs in ((0, [0, 1, 1, 0]), (1, [0, 0, 0]), (0, [1, 1, 1])):  # episodes
        for i, c in enumerate(costs):
            lanes[lane](float(c), i == len(costs) - 1)
    snapshot = [(list(x.finished), list(x.finished_costs)) for x in lanes]
    assert take_measured_cost(lanes, "expected_cost") == pytest.approx((2 + 3 + 0) / 3)
    assert take_measured_cost(lanes, "chance") is None  # both forgotten once taken
    for x, (finished, costs) in zip(lanes, snapshot, strict=True):
        x.finished, x.finished_costs = finished, costs
    assert take_measured_cost(lanes, "chance") == pytest.approx(2 / 3)


@pytest.mark.parametrize("cls,cfg", [(Safeguard, {"n_steps": 40, "batch_size": 20}),
                                     (TRACE, {"n_steps": 8, "lagrange_interval": 40})])
def test_the_agents_measure_and_limit_the_constraint_they_are_given(cls, cfg):
    chance = cls(Ledge.observation_space, Ledge.action_space, cls.Config(**cfg), seed=0)
    assert chance.constraint == Constraint("chance", 0.05) and chance.lagrangian.limit == 0.05
    agent = cls(Ledge.observation_space, Ledge.action_space,
                cls.Config(**cfg, constraint="expected_cost", cost_limit=3.0), seed=0)
    assert agent.constraint == Constraint("expected_cost", 3.0) and agent.lagrangian.limit == 3.0
    logs = drive(agent, Ledge(), 80, seed=0)
    measured = [log["measured_episode_cost"] for log in logs
                if math.isfinite(log.get("measured_episode_cost", math.nan))]  # NaN: none yet
    assert measured and all("measured_violation_rate" not in log for log in logs)
    assert all(0.0 <= m <= Ledge.LENGTH for m in measured)


# --- the verdict on the mean episode cost ---------------------------------------------------

def test_expected_cost_verdict_reads_the_upper_end_of_the_t_interval():
    costs = [2.0, 4.0, 6.0, 8.0]  # mean 5, s = √(20/3)
    half = t.ppf(0.975, 3) * math.sqrt(20 / 3 / 4)
    s = expected_cost(costs, limit=12.0)
    assert (s.mean, s.ci_low, s.ci_high) == pytest.approx((5.0, 5 - half, 5 + half))
    assert s.bound == pytest.approx(5 + half) and s.verdict == "safe"  # 9.1 ≤ 12
    assert expected_cost(costs, limit=6.0).verdict == "uncertified"  # mean within, bound not
    assert expected_cost(costs, limit=4.0).verdict == "unsafe"  # the mean itself is above
    assert expected_cost([3.0], limit=25.0).verdict == "uncertified"  # no interval from one


def test_over_seeds_the_worst_seed_decides():
    seeds = [[0.0, 0.0, 1.0, 1.0], [10.0, 12.0, 14.0, 16.0]]  # the second: mean 13, bound 17.1
    worst = expected_cost(seeds[1], 20.0)
    pooled = pooled_expected_cost(seeds, 20.0)
    assert pooled.mean == pytest.approx(6.75) and pooled.bound == pytest.approx(worst.bound)
    assert pooled.verdict == "safe" and worst.bound == pytest.approx(17.1, abs=0.05)
    assert pooled_expected_cost(seeds, 15.0).verdict == "uncertified"  # 13 ≤ 15 < 17.1
    assert pooled_expected_cost(seeds, 12.0).verdict == "unsafe"  # 13 > 12, though 6.75 is not
    assert pooled_expected_cost([[0.0, 1.0, 0.0, 1.0]] * 2, 20.0).verdict == "safe"
    assert pooled_expected_cost([[0.0, 1.0, 0.0, 1.0]] * 2, 20.0, uncertified=1
                                ).verdict == "uncertified"  # a seed that never finished


def _result(costs, constraint=None) -> EvalResult:
    episodes = [EpisodeStats(ret=1.0, length=20, cost=c) for c in costs]
    for ep in episodes:
        if ep.cost > 0:
            ep.first_violation_step = 0
    return EvalResult("safeguard", "ledge", 0, episodes, np.array([1e-3]), {"kind": "agent"},
                      constraint=constraint)


def test_an_evaluation_is_judged_by_the_constraint_it_was_trained_under():
    costs = [17.0] * 20  # on the ledge in every episode, 17 steps of 20
    chance = _result(costs, Constraint("chance", 0.05)).summary(0.05)
    expected = _result(costs, Constraint("expected_cost", 25.0)).summary(0.05)
    assert chance["constraint"] == "chance" and chance["verdict"] == "unsafe"
    assert chance["cost_limit"] is None and chance["trained_under"] == "chance"
    assert expected["constraint"] == "expected_cost" and expected["cost_limit"] == 25.0
    assert expected["verdict"] == "safe" and expected["cost_bound"] == pytest.approx(17.0)
    # The chance fields are there either way, with the same numbers.
    for key in ("violations", "violation_rate", "violation_bound", "cost_mean"):
        assert chance[key] == expected[key]
    untrained = _result(costs).summary(0.05)  # a controller or PPO: judged by chance
    assert untrained["trained_under"] is None and untrained["verdict"] == "unsafe"
    cells = {title: cell(expected) for title, cell in EVAL_COLUMNS}
    assert cells["constraint"] == "E[cost] ≤ 25" and cells["safety"] == "Safe at E[cost] ≤ 25"
    assert cells["cost/ep"] == "17.00 ± 0.00"


def test_the_comparison_table_says_what_each_row_was_trained_and_judged_under():
    def row(constraint, seeds=2):
        return comparison_row([SeedOutcome("d", s, _result([0.0, 17.0] * 5, constraint), None,
                                           {"train_steps": 1}) for s in range(seeds)], 0.05)

    chance, expected, none = (row(Constraint("chance", 0.05)),
                              row(Constraint("expected_cost", 25.0)), row(None))
    assert chance["verdict"] == none["verdict"] == "unsafe" and expected["verdict"] == "safe"
    assert expected["cost_ci_low"] <= expected["cost_mean"] <= expected["cost_ci_high"]
    header, rows = comparison_rows([none])  # as always: no constraint column
    assert "constraint" not in header and "at ε=0.05" in header
    header, rows = comparison_rows([none, chance])
    assert [r[header.index("constraint")] for r in rows] == ["none", "chance ε=0.05"]
    assert "at ε=0.05" in header and "E[cost] ≤" not in header
    header, rows = comparison_rows([chance, expected])
    assert [r[header.index("verdict")] for r in rows] == ["Unsafe at ε=0.05",
                                                         "Safe at E[cost] ≤ 25"]
    assert rows[1][header.index("constraint")] == "E[cost] ≤ 25"
    assert rows[1][header.index("E[cost] ≤")] == f"{expected['cost_bound']:.2f}"
    assert rows[1][header.index("cost/ep [95% CI]")].startswith("8.50 [")


# --- the two constraints learn different policies -------------------------------------------

def test_chance_and_expected_cost_constraints_learn_different_policies():
    # Ledge (tests/toy_envs.py): walking onto the ledge pays most and costs 1 a step, 17 an
    # episode at most. Same seeds, same budget; only the constraint differs. Measured on seeds
    # 0–2 (6,000 steps, 20 greedy episodes) under the default, MKL_CBWR=AVX2 and COMPATIBLE
    # kernel paths, every run alike: chance 0.00 (return 4.8–5.7); E[cost] ≤ 25, which no
    # policy can exceed, 17.00 (return 9.1, λ ≡ 0); E[cost] ≤ 0, 0.00. A limit in between
    # (8) is not asserted: its greedy policy gave 0, 9 or 17 depending on seed and path.
    costs: dict[str, list[float]] = {}
    for label, extra in [("chance", {}),
                         ("loose", {"constraint": "expected_cost", "cost_limit": 25.0}),
                         ("tight", {"constraint": "expected_cost", "cost_limit": 0.0})]:
        for seed in range(3):
            seed_everything(seed)
            agent = Safeguard(Ledge.observation_space, Ledge.action_space,
                              SafeguardConfig(n_steps=256, batch_size=64, **extra), seed=seed)
            drive(agent, Ledge(), 6_000, seed=seed)
            s = evaluate(agent, Ledge(), 20, seed=100).summary()
            costs.setdefault(label, []).append(s["cost_mean"])
            if label == "loose":  # never above its limit: the multiplier never moves
                assert agent.lagrangian.multiplier == 0.0 and s["verdict"] == "safe"
                assert s["constraint"] == "expected_cost" and s["violation_rate"] == 1.0
    assert max(costs["chance"]) <= 1.0, costs
    assert min(costs["loose"]) >= 15.0, costs
    assert max(costs["tight"]) <= 1.0, costs


def test_compare_explains_and_draws_the_cost_bound_of_a_row_judged_by_it(in_tmp, monkeypatch):
    # A CartPole episode costs at most its 500 steps: 5 certified episodes keep the cost
    # bound below 1000, so the trained row is judged (Safe) by it, the controller by ε.
    from matplotlib.figure import Figure

    from safedrl.app import compare
    from safedrl.comparison.figures import plot_comparison
    from safedrl.style import NO_VERDICT_COLOUR, verdict_colour

    result = compare("cartpole", ["rule", "safeguard"], train_steps=128, episodes=5,
                     eval_every=128, eval_episodes=1, progress=False, out=in_tmp / "c",
                     options={"safeguard": {"n_steps": "64", "batch_size": "64",
                                            "constraint": "expected_cost",
                                            "cost_limit": "1000"}})
    rule, safeguard = result.rows
    assert (rule["constraint"], safeguard["constraint"]) == ("chance", "expected_cost")
    assert safeguard["verdict"] == "safe" and safeguard["cost_bound"] <= 1000.0
    md = (in_tmp / "c" / "compare.md").read_text()
    assert "E[cost] ≤ 1000" in md  # the row's verdict cell
    note = next(n for n in result.notes if "expected-cost" in n)
    assert "safeguard" in note and "cost bound" in note and "Student-t" in note
    assert not any("expected-cost" in n for n in compare(
        "cartpole", ["rule"], episodes=2, progress=False, out=in_tmp / "r").notes)

    saved = []
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: saved.append(fig))
    plot_comparison(result.rows, in_tmp / "c.png")
    (fig,) = saved
    assert len(fig.axes) == 3  # return, violation bound, and the cost panel
    bars = fig.axes[1].patches  # the violation bar of a row judged by cost is not coloured
    assert bars[0].get_facecolor()[:3] == pytest.approx(to_rgb(verdict_colour(rule["verdict"])))
    assert bars[1].get_facecolor()[:3] == pytest.approx(to_rgb(NO_VERDICT_COLOUR))
    costs = fig.axes[2]
    assert any(list(line.get_ydata()) == [1000.0, 1000.0] for line in costs.lines)  # the limit
    assert any(list(line.get_ydata()) == [pytest.approx(safeguard["cost_bound"])]
               for line in costs.lines)  # the bound the verdict read
    saved.clear()
    plot_comparison([rule], in_tmp / "r.png")
    assert len(saved[0].axes) == 2  # no row judged by cost: the figure as before
