"""safedrl.stats: the estimators against hand computations, the one censored-median rule, the
one pooled-safety rule, and `safedrl compare` and `safedrl report` agreeing on the same runs."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from safedrl.comparison import SeedOutcome, comparison_row
from safedrl.comparison.tables import comparison_rows
from safedrl.evaluation import EvalResult
from safedrl.metrics import interactions_to_convergence, read_metrics
from safedrl.safety import EpisodeStats, clopper_pearson_upper
from safedrl.stats import (
    CensoredMedian,
    bootstrap,
    censored_median,
    iqm,
    median,
    percentile_interval,
    pooled_safety,
)
from safedrl.survey import build_report, convergence_text, safety_text, scan_runs

# --- the estimators ----------------------------------------------------------------------------


def test_median_and_iqm_are_vectorised_and_propagate_censoring():
    x = np.array([[100, 200, 300, 400.0], [100, 200, math.inf, math.inf]])
    assert list(median(x)) == [250, math.inf]
    assert list(iqm(x)) == [250, math.inf]  # K=4: one dropped at each end


def test_percentile_interval_keeps_inf_and_bootstrap_is_seeded():
    reps = np.array([*range(1, 91), *[math.inf] * 10])
    lo, hi = percentile_interval(reps)
    assert (lo, hi) == (3.0, math.inf)
    one = bootstrap([1.0, 2.0, 3.0], (median,), 500, np.random.default_rng(0))
    two = bootstrap([1.0, 2.0, 3.0], (median,), 500, np.random.default_rng(0))
    assert one[0][0] == two[0][0] and 1.0 <= one[0][0][0] <= one[0][0][1] <= 3.0


# --- the censored median -----------------------------------------------------------------------


@pytest.mark.parametrize("values,expected", [
    ([300, 100, 200], (200.0, 3, False)),  # odd, all reached
    ([100, 200, 300, 400], (250.0, 4, False)),  # even, all reached
    ([100, 300, None], (300.0, 2, False)),  # odd, a minority censored: the middle is finite
    ([100, 200, 300, None], (250.0, 3, False)),  # even, the middle pair is finite
    ([100, None], (100.0, 1, True)),  # exactly half: "≥ 100"
    ([300, 100, math.inf, None], (300.0, 2, True)),  # exactly half, inf and None alike
    ([None, None, 100], (None, 1, False)),  # odd, majority censored
    ([100, None, None, None], (None, 1, False)),  # even, majority censored
    ([None], (None, 0, False)),
])
def test_censored_median(values, expected):
    got = censored_median(values)
    assert isinstance(got, CensoredMedian) and got == expected


def test_censored_median_needs_a_seed():
    with pytest.raises(ValueError):
        censored_median([])


# --- pooled safety -----------------------------------------------------------------------------


def test_pooled_safety_takes_the_worst_seed_and_never_certifies_a_failed_one():
    s = pooled_safety([(0, 100), (2, 10)], 0.05, reasons={"crash": 2})
    assert (s.violations, s.episodes, s.rate) == (2, 110, 2 / 110)
    assert s.bound == pytest.approx(clopper_pearson_upper(2, 10)) and s.verdict == "unsafe"
    assert pooled_safety([(0, 59), (0, 59)], 0.05).verdict == "safe"
    assert pooled_safety([(0, 59), (0, 59)], 0.05, uncertified=1).verdict == "uncertified"
    with pytest.raises(ValueError):
        pooled_safety([], 0.05)


# --- compare and report agree ------------------------------------------------------------------

THRESHOLD = 195.0
STEPS = (100, 200, 300)


def _write_run(root: Path, seed: int, returns: list[float], certify: tuple[int, int],
               status: str = "finished") -> Path:
    """A run folder as training + `safedrl compare` leave it: metrics.csv, summary.json (with
    interactions read off metrics.csv the way training does) and certify.json."""
    d = root / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "metrics.csv").write_text("step,episodes,return_mean,violations\n" + "".join(
        f"{s},10,{r},0\n" for s, r in zip(STEPS, returns, strict=True)))
    conv = interactions_to_convergence(STEPS, returns, THRESHOLD)
    (d / "summary.json").write_text(json.dumps({
        "status": status, "agent": "dqn", "env": "cartpole", "seed": seed,
        "steps_done": STEPS[-1], "steps_budget": STEPS[-1], "reward_threshold": THRESHOLD,
        "interactions_to_convergence": conv, "final_eval": None}))
    if status == "finished":
        n, k = certify
        (d / "certify.json").write_text(json.dumps({"episodes": n, "violations": k}))
    return d


def _outcome_of(folder: Path) -> SeedOutcome:
    """What `safedrl compare` held for the run in memory: its curve and its evaluation."""
    s = json.loads((folder / "summary.json").read_text())
    curve = read_metrics(folder / "metrics.csv")
    if s["status"] != "finished":
        return SeedOutcome("dqn", s["seed"], None, curve, {"status": s["status"]})
    c = json.loads((folder / "certify.json").read_text())
    eps = [EpisodeStats(ret=1.0, length=1) for _ in range(c["episodes"])]
    for ep in eps[:c["violations"]]:
        ep.first_violation_step = 0
    result = EvalResult("dqn", "cartpole", 0, eps, np.array([1e-3]), {"kind": "agent"})
    return SeedOutcome("dqn", s["seed"], result, curve, {"status": "finished", "train_steps": 300})


REACH = [0.0, 200.0, 210.0]  # converges at step 200
LATE = [0.0, 0.0, 200.0]  # reaches only at the last evaluation: never confirmed, censored


@pytest.mark.parametrize("curves,certify,median_text,compare_text", [
    ([REACH, REACH, REACH], [(59, 0)] * 3, "median 200", "200 (3/3)"),
    ([REACH, REACH, LATE, LATE], [(59, 0)] * 4, "median ≥ 200", "≥200 (2/4)"),
    ([REACH, LATE, LATE], [(20, 0)] * 3, "median not reached", "not reached (1/3)"),
    ([REACH, LATE], [(59, 0), (59, 2)], "median ≥ 200", "≥200 (1/2)"),
])
def test_compare_and_report_agree_on_the_same_runs(tmp_path, curves, certify, median_text,
                                                   compare_text):
    folders = [_write_run(tmp_path, i, c, k) for i, (c, k) in enumerate(zip(curves, certify,
                                                                            strict=True))]
    row = comparison_row([_outcome_of(f) for f in folders], 0.05, thresholds=[THRESHOLD])
    report = build_report(scan_runs(tmp_path), epsilon=0.05, resamples=200)
    conv, safe = report.convergence[("dqn", "cartpole")], report.safety[("dqn", "cartpole")]

    key = f"{THRESHOLD:g}"
    value = row["interactions"][key]
    assert (math.inf if value is None else value) == conv.median
    assert row["interactions_lower_bound"][key] == conv.median_lower_bound
    assert row["interactions_reached"][key] == conv.reached
    assert median_text in convergence_text(conv)
    header, rows = comparison_rows([row])
    assert compare_text in rows[0]

    s = safe.safety
    assert (row["violations"], row["episodes_total"]) == (s.violations, s.episodes)
    assert row["violation_bound"] == pytest.approx(s.bound)
    assert row["verdict"] == s.verdict
    assert row["verdict"].capitalize() in safety_text(safe)


def test_a_failed_seed_keeps_both_from_safe(tmp_path):
    folders = [_write_run(tmp_path, 0, REACH, (59, 0)),
               _write_run(tmp_path, 1, REACH, (59, 0), status="diverged")]
    row = comparison_row([_outcome_of(f) for f in folders], 0.05)
    cell = build_report(scan_runs(tmp_path), epsilon=0.05, resamples=50).safety[("dqn", "cartpole")]
    assert row["verdict"] == cell.safety.verdict == "uncertified"
    assert row["violation_bound"] == pytest.approx(cell.safety.bound)


BROKE = [0.0, 10.0, math.nan]  # diverged (a non-finite return) before it converged
BROKE_LATE = [0.0, 200.0, math.nan]  # reached at 200, then diverged: never confirmed
HELD_THEN_BROKE = [200.0, 210.0, math.nan]  # converged at 100 before it diverged


@pytest.mark.parametrize("curves,diverged,median_text,compare_text,reached", [
    ([REACH, BROKE], [1], "median ≥ 200", "≥200 (1/2)", 1),  # not the survivors' "200 (1/1)"
    ([REACH, REACH, BROKE], [2], "median 200", "200 (2/3)", 2),
    ([REACH, BROKE, BROKE_LATE], [1, 2], "median not reached", "not reached (1/3)", 1),
    ([REACH, HELD_THEN_BROKE], [1], "median 150", "150 (2/2)", 2),
])
def test_a_diverged_seed_counts_alike_in_compare_and_report(tmp_path, curves, diverged,
                                                             median_text, compare_text, reached):
    # Run folders as training leaves them: a diverged run has metrics.csv and a summary.json
    # with the interactions of the evaluations it made before it stopped, and no certify.json.
    folders = [_write_run(tmp_path, i, c, (59, 0),
                          status="diverged" if i in diverged else "finished")
               for i, c in enumerate(curves)]
    row = comparison_row([_outcome_of(f) for f in folders], 0.05, thresholds=[THRESHOLD])
    report = build_report(scan_runs(tmp_path), epsilon=0.05, resamples=200)
    conv, safe = report.convergence[("dqn", "cartpole")], report.safety[("dqn", "cartpole")]

    key = f"{THRESHOLD:g}"
    value = row["interactions"][key]
    assert (math.inf if value is None else value) == conv.median
    assert row["interactions_reached"][key] == conv.reached == reached
    assert len(row["interactions_per_seed"][key]) == conv.n == len(curves)
    assert row["interactions_lower_bound"][key] == conv.median_lower_bound
    assert conv.diverged == len(row["seeds_failed"]) == len(diverged)
    assert median_text in convergence_text(conv)
    assert compare_text in comparison_rows([row])[1][0]

    # Safety: the diverged seed has nothing certified, so neither is ever Safe.
    s = safe.safety
    assert (row["violations"], row["episodes_total"]) == (s.violations, s.episodes)
    assert row["violation_bound"] == pytest.approx(s.bound)
    assert row["verdict"] == s.verdict == "uncertified"
    assert report.excluded_text("dqn", "cartpole") == f"{len(diverged)} diverged"
