import math

import gymnasium as gym
import pytest

from safedrl.safety import (
    CostWrapper,
    EpisodeStats,
    SafetySummary,
    clopper_pearson_upper,
    episodes_needed_for_zero_violations,
    is_safe,
)
from safedrl.stats import mean_and_ci95


@pytest.mark.parametrize("k,n,expected", [
    # Reference values of the one-sided 95 % exact upper bound (e.g. R's binom.test with
    # alternative="less", or scipy.stats.binomtest(k, n).proportion_ci(0.90) upper end).
    (0, 10, 0.2588655508930522),
    (1, 10, 0.3941633),
    (5, 10, 0.7775589),
    (0, 59, 0.0495),
    (3, 100, 0.0757),
    (10, 10, 1.0),
])
def test_clopper_pearson_matches_reference_values(k, n, expected):
    assert clopper_pearson_upper(k, n) == pytest.approx(expected, abs=5e-4)


def test_zero_violations_closed_form():
    # With k = 0 the bound is 1 − 0.05^(1/n).
    for n in (1, 7, 59, 300):
        assert clopper_pearson_upper(0, n) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-9)


def test_fifty_nine_episodes_certify_five_percent():
    assert episodes_needed_for_zero_violations(0.05) == 59
    assert is_safe(0, 59)
    assert not is_safe(0, 58)
    assert not is_safe(1, 59)


def test_agrees_with_scipy_binomtest():
    from scipy.stats import binomtest

    for k, n in [(0, 20), (2, 50), (7, 30), (19, 20)]:
        ref = binomtest(k, n).proportion_ci(confidence_level=0.90, method="exact").high
        assert clopper_pearson_upper(k, n) == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("k,n", [(-1, 5), (6, 5), (0, 0)])
def test_bad_counts_are_rejected(k, n):
    with pytest.raises(ValueError):
        clopper_pearson_upper(k, n)


def test_episode_stats_records_reward_cost_and_first_violation():
    ep = EpisodeStats()
    ep.record(1.0, {"cost": 0.0, "danger": []})
    ep.record(1.0, {"cost": 1.0, "danger": ["crash"]})
    ep.record(0.5, {"cost": 1.0, "danger": ["crash", "headway"]})
    ep.record(1.0, {"cost": 0.0, "danger": []})
    assert ep.ret == 3.5 and ep.length == 4 and ep.cost == 2.0
    assert ep.violated and ep.first_violation_step == 1
    assert ep.reasons == {"crash": 2, "headway": 1}


def test_safety_summary_counts_episodes_not_steps():
    safe = EpisodeStats()
    safe.record(1.0, {"cost": 0.0})
    bad = EpisodeStats()
    for _ in range(5):
        bad.record(1.0, {"cost": 1.0, "danger": ["tilt"]})
    s = SafetySummary.of([safe] * 9 + [bad])
    assert (s.episodes, s.violations, s.rate) == (10, 1, 0.1)
    assert s.bound == pytest.approx(0.3941633, abs=5e-4)
    assert not s.safe
    assert s.reasons == {"tilt": 5}


def test_verdicts_distinguish_unsafe_from_uncertified():
    clean, bad = EpisodeStats(), EpisodeStats()
    bad.record(0.0, {"cost": 1.0})
    assert SafetySummary.of([clean] * 59).verdict == "safe"
    assert SafetySummary.of([clean] * 20).verdict == "uncertified"
    assert SafetySummary.of([clean] * 99 + [bad]).verdict == "safe"  # bound 0.047
    assert SafetySummary.of([clean] * 95 + [bad] * 5).verdict == "unsafe"


def test_cost_wrapper_adds_fields_from_a_predicate():
    def predicate(obs, info):
        margin = 0.5 - abs(float(obs[0]))
        return (["off_center"] if margin <= 0 else []), margin

    env = CostWrapper(gym.make("CartPole-v1"), predicate)
    obs, info = env.reset(seed=0)
    assert info["cost"] == 0.0 and info["danger"] == [] and info["margin"] > 0
    env.unwrapped.state[0] = 0.6
    _, _, _, _, info = env.step(1)
    assert info["cost"] == 1.0 and info["danger"] == ["off_center"] and info["margin"] < 0


def test_cost_wrapper_default_is_never_in_danger():
    env = CostWrapper(gym.make("CartPole-v1"))
    env.reset(seed=0)
    _, _, _, _, info = env.step(0)
    assert info["cost"] == 0.0 and info["margin"] == math.inf


def test_mean_and_ci95():
    mean, half = mean_and_ci95([1.0, 2.0, 3.0, 4.0])
    # t(0.975, 3) = 3.182446; s = 1.290994; half = t · s / 2
    assert mean == 2.5
    assert half == pytest.approx(3.182446 * 1.290994 / 2, rel=1e-5)
    assert math.isnan(mean_and_ci95([5.0])[1])
