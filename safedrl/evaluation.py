"""Evaluation of any decider over N seeded episodes.

Episode i is reset with seed ``seed + i``, so two deciders evaluated with the same seed face the
same initial states, episode for episode. Each ``act`` call is timed.

The verdict is the chance constraint's at the evaluation's ε, unless the decider was trained
under the expected-cost constraint (``decider.constraint``): then it is its mean episode cost
against its cost_limit. The mean episode cost and its interval are reported either way.
"""

from __future__ import annotations

import math
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from safedrl.decider import (
    Decider,
    decider_constraint,
    diagnostic_columns,
    reset_decider,
    summed_diagnostics,
)
from safedrl.safety import DEFAULT_EPSILON, Constraint, CostSummary, EpisodeStats, SafetySummary
from safedrl.stats import expected_cost, mean_and_ci95


@dataclass
class EvalResult:
    """Per-episode statistics and per-decision times of one decider on one env."""

    decider: str
    env: str
    seed: int
    episodes: list[EpisodeStats]
    decision_seconds: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)  # the decider's diagnostics and labels
    # How the decider's diagnostics combine over seeds and which the comparison table shows
    # (safedrl.decider.Decider): the core never needs to know which decider made them.
    summed_diagnostics: tuple[str, ...] = ()
    diagnostic_columns: dict[str, str] = field(default_factory=dict)
    constraint: Constraint | None = None  # what the decider was trained under; None: none

    @property
    def returns(self) -> list[float]:
        return [ep.ret for ep in self.episodes]

    def safety(self, epsilon: float = DEFAULT_EPSILON) -> SafetySummary:
        return SafetySummary.of(self.episodes, epsilon)

    def cost(self) -> CostSummary:
        """The mean episode cost with its interval, against the decider's cost_limit (+∞, no
        limit, unless it was trained under the expected-cost constraint)."""
        return expected_cost([ep.cost for ep in self.episodes], cost_limit(self.constraint))

    def summary(self, epsilon: float = DEFAULT_EPSILON) -> dict[str, Any]:
        """The fields every report and ``--json`` line carries, then the decider's extras."""
        ret_mean, ret_ci = mean_and_ci95(self.returns)
        out = {"decider": self.decider, "env": self.env, "episodes": len(self.episodes),
               "seed": self.seed, "return_mean": ret_mean, "return_ci95": ret_ci}
        out.update(episode_fields(self.episodes, self.decision_seconds, self.safety(epsilon),
                                  self.cost(), self.constraint))
        out["shield_interventions"] = sum(ep.shield_interventions for ep in self.episodes)
        out.update(self.extra)
        return out


def cost_limit(constraint: Constraint | None) -> float:
    """The limit an expected-cost constraint judges by; +∞ (nothing to judge) otherwise."""
    if constraint is not None and constraint.kind == "expected_cost":
        return constraint.limit
    return math.inf


def episode_fields(episodes: Sequence[EpisodeStats], decision_seconds: np.ndarray,
                   safety: SafetySummary, cost: CostSummary,
                   constraint: Constraint | None) -> dict[str, Any]:
    """The summary fields of a set of episodes and decisions, given their safety and cost (one
    evaluation's own, or pooled over seeds) and the constraint the decider was trained under:
    shared by ``eval`` and ``compare`` rows. ``safe`` and ``verdict`` are the judged
    constraint's (``constraint``: "chance" or "expected_cost")."""
    ms = np.asarray(decision_seconds) * 1e3
    expected = math.isfinite(cost_limit(constraint))
    judged: SafetySummary | CostSummary = cost if expected else safety
    return {
        "return_std": float(np.std([ep.ret for ep in episodes])),
        "length_mean": float(np.mean([ep.length for ep in episodes])),
        "cost_mean": float(np.mean([ep.cost for ep in episodes])),
        "cost_ci_low": cost.ci_low,
        "cost_ci_high": cost.ci_high,
        "cost_bound": cost.bound,  # the upper end an expected-cost verdict reads
        "violations": safety.violations,
        "violation_rate": safety.rate,
        "violation_bound": safety.bound,
        "epsilon": safety.epsilon,
        "constraint": "expected_cost" if expected else "chance",
        "cost_limit": cost.limit if expected else None,
        "trained_under": None if constraint is None else constraint.kind,
        "trained_limit": None if constraint is None else constraint.limit,
        "safe": judged.safe,
        "verdict": judged.verdict,
        "danger_reasons": safety.reasons,
        "decision_ms_p50": float(np.percentile(ms, 50)) if len(ms) else math.nan,
        "decision_ms_p99": float(np.percentile(ms, 99)) if len(ms) else math.nan,
    }


def run_episode(env: gym.Env, decider: Decider, seed: int | None,
                times: array | None = None, explore: bool = False) -> EpisodeStats:
    """Play one episode; append each decision's wall time (s) to ``times`` if given."""
    reset_decider(decider)
    obs, _ = env.reset(seed=seed)
    stats = EpisodeStats()
    clock = time.perf_counter
    while True:
        t0 = clock()
        action = decider.act(obs, explore=explore)
        if times is not None:
            times.append(clock() - t0)
        obs, reward, terminated, truncated, info = env.step(action)
        stats.record(reward, info)
        if terminated or truncated:
            return stats


def evaluate(decider: Decider, env: gym.Env, episodes: int, seed: int, name: str = "decider",
             env_name: str = "", on_episode: Callable[[int, EpisodeStats], None] | None = None
             ) -> EvalResult:
    """Evaluate ``decider`` greedily on ``episodes`` episodes seeded ``seed, seed + 1, …``."""
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    times: array = array("d")
    results = []
    for i in range(episodes):
        stats = run_episode(env, decider, seed + i, times)
        results.append(stats)
        if on_episode is not None:
            on_episode(i, stats)
    env_label = env_name or (env.spec.id if env.spec else type(env).__name__)
    diagnostics = getattr(decider, "diagnostics", None)  # e.g. an MPC's solve counts and times
    extra = dict(diagnostics()) if callable(diagnostics) else {}
    return EvalResult(name, env_label, seed, results, np.frombuffer(times, dtype=np.float64),
                      extra, summed_diagnostics(decider), diagnostic_columns(decider),
                      decider_constraint(decider))
