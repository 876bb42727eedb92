"""``safedrl compare``: pooling over training seeds, its intervals and medians, the files it
writes, and that the number of worker processes changes no number."""

import contextlib
import csv
import io
import json
import math

import numpy as np
import pytest

from safedrl.cli import main
from safedrl.comparison import SeedOutcome, comparison_row
from safedrl.comparison.tables import comparison_rows
from safedrl.evaluation import EvalResult
from safedrl.safety import EpisodeStats, clopper_pearson_upper
from safedrl.stats import bootstrap_ci, censored_median, mean_and_ci95, seed_band


def _episode(ret: float, violated: bool = False, cost: float = 0.0, shield: int = 0,
             length: int = 10) -> EpisodeStats:
    ep = EpisodeStats(ret=ret, length=length, cost=cost, shield_interventions=shield)
    if violated:
        ep.first_violation_step = 3
        ep.reasons["crash"] += 1
    return ep


def _outcome(returns, violated, seed=None, times_ms=(1.0,), extra=None, curve=None,
             shield=0, summed=(), columns=None) -> SeedOutcome:
    eps = [_episode(r, v, cost=float(v), shield=shield) for r, v in zip(returns, violated, strict=True)]
    result = EvalResult("d", "toy", 0, eps, np.array(times_ms) / 1e3, dict(extra or {}),
                        tuple(summed), dict(columns or {}))
    return SeedOutcome("d", seed, result, curve, {"train_steps": 100, "run_dir": f"r{seed}"})


def test_pool_adds_up_violations_over_seeds_and_bounds_them():
    a = _outcome([1.0, 2.0, 3.0], [True, False, False], seed=0, times_ms=(1, 2, 3),
                 extra={"kind": "agent", "agent": "dqn"})
    b = _outcome([4.0, 5.0, 6.0], [True, True, False], seed=1, times_ms=(4, 5),
                 extra={"kind": "agent", "agent": "dqn"})
    row = comparison_row([a, b], epsilon=0.05)
    assert (row["violations"], row["episodes_total"], row["episodes"], row["seeds"]) == (3, 6, 3, 2)
    # The seeds share their episodes: the bound is the worse seed's, not one on 3/6.
    assert row["violation_bound"] == pytest.approx(clopper_pearson_upper(2, 3))
    assert row["verdict"] == "unsafe" and row["safe"] is False
    assert row["return_mean"] == pytest.approx(3.5)
    assert row["cost_mean"] == pytest.approx(0.5)
    assert row["decision_ms_p50"] == pytest.approx(3.0)  # over all five decisions
    assert row["train_seeds"] == [0, 1] and row["danger_reasons"] == {"crash": 3}
    assert [p["violations"] for p in row["per_seed"]] == [1, 2]
    assert "mpc_fallbacks" not in row and row["shield_interventions"] is None
    assert row["return_ci_low"] <= row["return_mean"] <= row["return_ci_high"]


def test_pool_certifies_only_with_enough_episodes():
    assert comparison_row([_outcome([0.0] * 59, [False] * 59)], 0.05)["verdict"] == "safe"
    # Two seeds on the same 30 episodes are not 60 independent ones: each needs its own 59.
    assert comparison_row([_outcome([0.0] * 30, [False] * 30, seed=s) for s in (0, 1)],
                0.05)["verdict"] == "uncertified"
    assert comparison_row([_outcome([0.0] * 59, [False] * 59, seed=s) for s in (0, 1)],
                0.05)["verdict"] == "safe"
    assert comparison_row([_outcome([0.0] * 10, [False] * 10)], 0.05)["verdict"] == "uncertified"


def test_row_sums_the_diagnostics_a_decider_declares_summed_and_shield_steps():
    mpc = {"kind": "controller", "mpc_fallbacks": 3, "mpc_solves": 40, "solve_ms_p50": 0.9}
    row = comparison_row([_outcome([1.0], [False], extra=mpc, summed=("mpc_fallbacks",),
                                   columns={"mpc_fallbacks": "MPC fallbacks"})], 0.05)
    assert row["mpc_fallbacks"] == 3 and row["mpc_solves"] == 40 and row["solve_ms_p50"] == 0.9
    assert row["diagnostic_columns"] == {"mpc_fallbacks": "MPC fallbacks"}
    shielded = [_outcome([1.0, 1.0], [False, False], seed=s, shield=2,
                         extra={"kind": "agent", "shield": "rule", "fallbacks": s + 1,
                                "solve_ms_p50": 0.5 + s}, summed=("fallbacks",))
                for s in (0, 1)]
    row = comparison_row(shielded, 0.05)
    assert row["shield_interventions"] == 8  # 2 steps × 2 episodes × 2 seeds
    assert row["fallbacks"] == 3  # declared summed: 1 + 2
    assert "solve_ms_p50" not in row  # a percentile does not add up over seeds


def test_median_of_interactions_counts_unreached_seeds():
    assert censored_median([100, 200]) == (150.0, 2, False)
    assert censored_median([100, 300, None]) == (300.0, 2, False)
    assert censored_median([None, None, 100]) == (None, 1, False)
    assert censored_median([100, None]) == (100.0, 1, True)  # a lower bound: "≥ 100"
    assert censored_median([None]) == (None, 0, False)


def test_pool_interactions_per_seed():
    def curve(returns):
        return [{"step": 100.0 * (i + 1), "return_mean": r} for i, r in enumerate(returns)]

    seeds = [_outcome([1.0], [False], seed=0, curve=curve([0, 200, 210])),
             _outcome([1.0], [False], seed=1, curve=curve([200, 210, 220])),
             _outcome([1.0], [False], seed=2, curve=curve([0, 0, 200]))]  # never confirmed
    row = comparison_row(seeds, 0.05, thresholds=[195.0, 500.0])
    assert row["interactions_per_seed"]["195"] == [200, 100, None]
    assert row["interactions"] == {"195": 200.0, "500": None}
    assert row["interactions_reached"] == {"195": 2, "500": 0}
    steps, mean, lo, hi = seed_band([s.curve for s in seeds], "return_mean")
    assert steps == [100.0, 200.0, 300.0] and lo[0] == 0 and hi[0] == 200
    assert mean[2] == pytest.approx(210.0)


def test_a_diverged_seed_keeps_the_row_from_being_safe():
    certified = _outcome([0.0] * 59, [False] * 59, seed=0)
    diverged = SeedOutcome("d", 1, None, [], {"status": "diverged", "stop_reason": "nan"})
    assert comparison_row([certified], 0.05)["verdict"] == "safe"
    row = comparison_row([certified, diverged], 0.05)
    assert row["violation_bound"] <= 0.05 and row["verdict"] == "uncertified"


def test_pool_leaves_out_a_diverged_seed_but_counts_its_convergence():
    ok = _outcome([1.0, 3.0], [False, True], seed=0,
                  curve=[{"step": 100.0, "return_mean": 50.0}, {"step": 200.0,
                                                                "return_mean": 60.0}])
    diverged = SeedOutcome("d", 1, None, [{"step": 100.0, "return_mean": 0.0}],
                           {"status": "diverged", "stop_reason": "non-finite loss"})
    row = comparison_row([ok, diverged], 0.05, thresholds=[40.0])
    assert (row["seeds"], row["episodes_total"], row["violations"]) == (1, 2, 1)
    assert row["seeds_failed"] == [{"train_seed": 1, "status": "diverged",
                                    "reason": "non-finite loss"}]
    assert row["interactions_per_seed"]["40"] == [100, None]
    assert row["interactions"]["40"] == 100.0 and row["interactions_lower_bound"]["40"]
    header, rows = comparison_rows([row])
    assert rows[0][header.index("seeds")] == "1 of 2"
    assert rows[0][header.index("steps to 40")] == "≥100 (1/2)"
    with pytest.raises(ValueError, match="no seed has an evaluation"):
        comparison_row([diverged], 0.05)


def test_bootstrap_interval_sees_the_spread_between_seeds():
    assert bootstrap_ci([[5.0, 5.0, 5.0]]) == (5.0, 5.0)
    assert all(math.isnan(v) for v in bootstrap_ci([[5.0]]))
    # Two policies, each perfectly consistent: the interval spans both, where a t-interval
    # over the 40 pooled returns would claim ±1.6.
    lo, hi = bootstrap_ci([[0.0] * 20, [10.0] * 20])
    assert (lo, hi) == (0.0, 10.0)
    _, half = mean_and_ci95([0.0] * 20 + [10.0] * 20)
    assert half < 2.0
    # One seed: the ordinary bootstrap, close to the t-interval on many returns.
    xs = np.random.default_rng(3).normal(10.0, 2.0, size=400)
    lo, hi = bootstrap_ci([xs])
    mean, half = mean_and_ci95(xs)
    assert lo < mean < hi and (hi - lo) / 2 == pytest.approx(half, rel=0.15)
    assert bootstrap_ci([xs[:200], xs[200:]]) == bootstrap_ci([xs[:200], xs[200:]])


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(argv))
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
    return code, out.getvalue(), err.getvalue()


COMPARE = ("compare", "cartpole", "--deciders", "rule,dqn", "--train-steps", "2k", "--seeds",
           "2", "--episodes", "5", "--eval-every", "500", "--eval-episodes", "3", "--set",
           "learning_starts=200", "--thresholds", "30")


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """The same comparison with two worker processes and with one."""
    base = tmp_path_factory.mktemp("compare")
    runs = {}
    for workers in ("2", "1"):
        folder = base / f"w{workers}"
        runs[workers] = (folder, *_cli(*COMPARE, "--workers", workers, "--out", str(folder)))
    return runs


def test_compare_writes_one_row_per_decider_and_certifies_each_seed(compared):
    folder, code, out, err = compared["2"]
    assert code == 0, err
    for name in ("compare.csv", "compare.md", "compare.json", "compare.png", "curves.png"):
        assert (folder / name).is_file(), name
    md = (folder / "compare.md").read_text().splitlines()
    assert md[0].startswith("# cartpole: 5 episodes") and "2 seeds" in md[0]
    assert [line.split("|")[1].strip() for line in md[4:] if line.startswith("|")] == [
        "rule", "dqn"]
    rows = list(csv.DictReader(open(folder / "compare.csv")))
    assert [r["decider"] for r in rows] == ["rule", "dqn"]
    assert rows[1]["episodes_total"] == "10" and rows[1]["train_seeds"] == "0 1"
    summaries = json.loads((folder / "compare.json").read_text())
    dqn = summaries[1]
    k, bounds = 0, []
    for seed in (0, 1):
        run = folder / "runs" / "dqn" / f"seed{seed}"
        certify = json.loads((run / "certify.json").read_text())
        assert certify["episodes"] == 5 and certify["seed"] == 0
        assert certify["train_seed"] == seed and certify["train_steps"] == 2000
        assert (run / "summary.json").is_file() and (run / "metrics.csv").is_file()
        k += certify["violations"]
        bounds.append(clopper_pearson_upper(certify["violations"], 5))
    assert dqn["violations"] == k
    assert dqn["violation_bound"] == pytest.approx(max(bounds))
    assert dqn["interactions_reached"]["30"] in (0, 1, 2)
    assert "dqn seed 0 done" in err and "dqn seed 1 done" in err  # one line per job
    assert "rule" in out and "dqn" in out and "P(viol)" in out


def test_workers_change_no_number(compared):
    (_, c2, _, e2), (_, c1, _, e1) = compared["2"][:4], compared["1"][:4]
    assert c2 == 0 and c1 == 0, e2 + e1
    two = json.loads((compared["2"][0] / "compare.json").read_text())
    one = json.loads((compared["1"][0] / "compare.json").read_text())
    timing = {"decision_ms_p50", "decision_ms_p99", "run_dirs"}
    for a, b in zip(two, one, strict=True):
        assert {k: v for k, v in a.items() if k not in timing} == \
            {k: v for k, v in b.items() if k not in timing}


@pytest.mark.parametrize("option,value,message", [
    ("--seeds", "0", "--seeds must be"), ("--seeds", "-2", "--seeds must be"),
    ("--workers", "0", "--workers must be"), ("--workers", "-1", "--workers must be"),
    ("--workers", "two", "invalid int value"),
])
def test_bad_seeds_or_workers_is_one_line_and_exit_2(in_tmp, option, value, message):
    code, _, err = _cli("compare", "cartpole", "--deciders", "rule,dqn", "--train-steps", "1k",
                        option, value)
    assert code == 2 and message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (in_tmp / "runs").exists()
