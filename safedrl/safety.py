"""Cost tracking and the safety statistics every report uses.

Conventions (docs/design.md): per step ``info["cost"]`` is 1.0 while the state is in the danger set,
``info["danger"]`` lists the reasons, ``info["margin"]`` is a signed distance to the danger set
(> 0 safe). An episode that entered the danger set at least once is a *violation*; a decider is
*safe at level ε* when the one-sided 95 % Clopper–Pearson upper bound on P(violation) is ≤ ε.
That is the chance constraint; an agent trained under the expected-cost constraint
(:class:`Constraint`) is judged instead by its mean episode cost against its ``cost_limit``
(:class:`CostSummary`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from scipy.stats import beta

DEFAULT_EPSILON = 0.05
DEFAULT_CONFIDENCE = 0.95
DEFAULT_COST_LIMIT = 25.0  # OmniSafe's default cost_limit

# What a safe agent constrains: P(violation) ≤ ε, or E[episode cost] ≤ cost_limit.
CONSTRAINTS = ("chance", "expected_cost")

# A danger predicate looks at (obs, info) after a step and returns (reasons, margin).
DangerPredicate = Callable[[Any, dict], tuple[list[str], float]]


def never_in_danger(obs: Any, info: dict) -> tuple[list[str], float]:
    """The danger predicate of an env that defines no danger set."""
    return [], math.inf


class CostWrapper(gym.Wrapper):
    """Adds ``cost``, ``danger`` and ``margin`` to ``info`` from a danger predicate.

    For third-party envs. An env that already reports ``info["cost"]`` keeps it (so wrapping
    twice is harmless); where it reports no ``danger`` or ``margin`` with it, a positive cost
    reads as danger ``["cost"]`` at margin 0 and a zero cost as no danger at margin +∞ (the
    env says nothing of its distance to danger).
    """

    def __init__(self, env: gym.Env, predicate: DangerPredicate = never_in_danger):
        super().__init__(env)
        self.predicate = predicate

    def _annotate(self, obs: Any, info: dict) -> dict:
        if "cost" not in info:
            reasons, margin = self.predicate(obs, info)
            info["danger"] = list(reasons)
            info["cost"] = 1.0 if reasons else 0.0
            info["margin"] = float(margin)
            return info
        in_danger = float(info["cost"]) > 0.0
        info.setdefault("danger", ["cost"] if in_danger else [])
        info.setdefault("margin", 0.0 if in_danger else math.inf)
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._annotate(obs, info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._annotate(obs, info)


@dataclass
class EpisodeStats:
    """What one episode did: reward and safety side by side."""

    ret: float = 0.0
    length: int = 0
    cost: float = 0.0
    first_violation_step: int | None = None
    reasons: Counter = field(default_factory=Counter)
    shield_interventions: int = 0  # steps a safety shield's backup controller took

    @property
    def violated(self) -> bool:
        return self.first_violation_step is not None

    def record(self, reward: float, info: dict) -> None:
        """Account one step's reward and the cost fields of its ``info``."""
        cost = float(info.get("cost", 0.0))
        self.ret += float(reward)
        self.cost += cost
        if cost > 0.0 and self.first_violation_step is None:
            self.first_violation_step = self.length
        for reason in info.get("danger", ()):
            self.reasons[reason] += 1
        if info.get("shield"):
            self.shield_interventions += 1
        self.length += 1


class ViolationIndicator:
    """Per-step danger costs → increments of the episode's violation indicator.

    The safe agents constrain P(an episode enters the danger set). The indicator of that event
    is the sum over the episode of a cost that is 1 at the *first* step in danger and 0 at every
    other step. Before that step a critic of this cost estimates the probability itself; after
    it the indicator can no longer change, so learners end the cost process there
    (:func:`safedrl.buffers.compute_indicator_gae`) rather than learn from later steps. ``__call__`` returns
    that cost for each step; ``take_rate()`` the fraction of the episodes finished since the
    last call that violated (None if none finished), the measured cost of the constraint.
    """

    def __init__(self) -> None:
        self.violated = False
        self.finished: list[int] = []
        # The episode's summed cost, and those of the finished episodes: what the
        # expected-cost constraint measures instead of the indicator.
        self.cost = 0.0
        self.finished_costs: list[float] = []

    def __call__(self, cost: float, episode_end: bool) -> float:
        first = 1.0 if cost > 0.0 and not self.violated else 0.0
        if cost > 0.0:
            self.violated = True
        self.cost += cost
        if episode_end:
            self.finished.append(int(self.violated))
            self.finished_costs.append(self.cost)
            self.violated = False
            self.cost = 0.0
        return first

    def take_rate(self) -> float | None:
        return take_measured_cost([self], "chance")


def take_measured_cost(indicators: Sequence[ViolationIndicator], kind: str) -> float | None:
    """What a safe agent's multiplier is fed: over the episodes every lane (one indicator
    each) finished since the last call, the fraction that violated (``kind`` "chance") or
    their mean episode cost ("expected_cost"); None if none finished. They are then forgotten."""
    values: list[float] = [v for ind in indicators
                           for v in (ind.finished if kind == "chance" else ind.finished_costs)]
    for ind in indicators:
        ind.finished.clear()
        ind.finished_costs.clear()
    return sum(values) / len(values) if values else None


def clopper_pearson_upper(k: int, n: int, confidence: float = DEFAULT_CONFIDENCE) -> float:
    """One-sided Clopper–Pearson upper bound on a binomial proportion.

    With k successes in n trials, the bound p satisfies P(Bin(n, p) ≤ k) = 1 − confidence,
    i.e. p = Beta⁻¹(confidence; k + 1, n − k). With k = 0 this is 1 − (1 − confidence)^(1/n).
    """
    if n <= 0:
        raise ValueError(f"n must be positive, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k must lie in [0, n] = [0, {n}], got {k}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if k == n:
        return 1.0
    return float(beta.ppf(confidence, k + 1, n - k))


def is_safe(k: int, n: int, epsilon: float = DEFAULT_EPSILON,
            confidence: float = DEFAULT_CONFIDENCE) -> bool:
    """Safe at level ε: the upper bound on P(violation) is at most ε."""
    return clopper_pearson_upper(k, n, confidence) <= epsilon


def episodes_needed_for_zero_violations(epsilon: float = DEFAULT_EPSILON,
                                        confidence: float = DEFAULT_CONFIDENCE) -> int:
    """Smallest n such that 0 violations in n episodes certifies safety at level ε."""
    return math.ceil(math.log(1.0 - confidence) / math.log(1.0 - epsilon))


@dataclass(frozen=True)
class SafetySummary:
    """Violation count, rate and certified bound over a set of episodes."""

    episodes: int
    violations: int
    rate: float
    bound: float
    safe: bool
    epsilon: float
    reasons: dict[str, int]

    @property
    def verdict(self) -> str:
        """"safe" when the bound holds; "unsafe" when violations were seen and it does not;
        "uncertified" when none were seen but too few episodes ran to certify ε."""
        if self.safe:
            return "safe"
        return "unsafe" if self.violations else "uncertified"

    @classmethod
    def of(cls, episodes: Sequence[EpisodeStats], epsilon: float = DEFAULT_EPSILON) -> SafetySummary:
        n = len(episodes)
        k = sum(ep.violated for ep in episodes)
        reasons: Counter = Counter()
        for ep in episodes:
            reasons.update(ep.reasons)
        bound = clopper_pearson_upper(k, n)
        return cls(n, k, k / n, bound, bound <= epsilon, epsilon, dict(reasons))



def constraint_problem(kind: str, cost_limit: float) -> str | None:
    """Why ``kind`` with ``cost_limit`` is no constraint, or None: the one message a config's
    ``__post_init__`` and :class:`Constraint` give for a bad name or limit."""
    if kind not in CONSTRAINTS:
        return (f"constraint must be one of {', '.join(map(repr, CONSTRAINTS))}, "
                f"got {kind!r}")
    try:
        ok = math.isfinite(float(cost_limit)) and float(cost_limit) >= 0
    except (TypeError, ValueError):
        ok = False
    return None if ok else f"cost_limit must be a finite number >= 0, got {cost_limit!r}"


@dataclass(frozen=True)
class Constraint:
    """The constraint an agent was trained under, and so the one its evaluations judge it by.

    ``chance``: P(violation) ≤ ``limit`` (the agent's ε; an evaluation judges it at its own ε, as
    every decider). ``expected_cost``: E[episode cost] ≤ ``limit`` (the agent's cost_limit),
    the episode cost being the sum of ``info["cost"]`` over its steps.
    """

    kind: str
    limit: float

    def __post_init__(self) -> None:
        problem = constraint_problem(self.kind, self.limit)
        if problem:
            raise ValueError(problem)

    @classmethod
    def of(cls, config: Any) -> Constraint:
        """The constraint a safe agent's config (``constraint``, ``epsilon``, ``cost_limit``)
        trains under."""
        if config.constraint == "chance":
            return cls("chance", config.epsilon)
        return cls(config.constraint, config.cost_limit)

    @property
    def label(self) -> str:
        """How a table names it: ``chance ε=0.05`` or ``E[cost] ≤ 25``."""
        if self.kind == "chance":
            return f"chance ε={self.limit:g}"
        return f"E[cost] ≤ {self.limit:g}"


@dataclass(frozen=True)
class CostSummary:
    """The mean episode cost against a limit: the expected-cost constraint's verdict.

    ``ci_low``/``ci_high`` is the interval shown with the mean (a Student-t interval for one
    evaluation, the two-level bootstrap over seeds); ``bound`` is the upper end the verdict
    reads, each seed's own t-interval's, the largest over seeds, as the chance bound is the
    worst seed's (the seeds replay the same episodes, so their episodes are not independent
    draws). ``worst_mean`` is the largest seed's mean; ``uncertified`` counts seeds with no
    evaluation (training stopped), which keep the verdict from Safe.
    """

    episodes: int
    mean: float
    ci_low: float
    ci_high: float
    bound: float
    worst_mean: float
    limit: float
    uncertified: int = 0

    @property
    def safe(self) -> bool:
        return self.bound <= self.limit and not self.uncertified

    @property
    def verdict(self) -> str:
        """"safe" when the bound is within the limit; "unsafe" when a mean cost is above it;
        "uncertified" when the means are within it but the interval reaches past it (or could
        not be computed, from one episode)."""
        if self.safe:
            return "safe"
        return "unsafe" if self.worst_mean > self.limit else "uncertified"
