"""Which constraint a study's trials are judged by, and what a trial stores of it.

A trial is judged as ``safedrl compare`` judges a row: by the expected-cost constraint when its
agent config has ``constraint=expected_cost`` (in ``[fixed]`` or drawn from ``[space]``), its
Optuna constraint then (cost bound − cost_limit), the cost bound being the largest of its
seeds' Student-t 95 % upper ends on the mean episode cost
(:func:`safedrl.stats.pooled_expected_cost`); by the chance constraint otherwise, (violation
bound − ε) at the study's ε (:func:`safedrl.stats.pooled_safety`). A constraint value ≤ 0 is a
safe trial, so Optuna's best trial is the best one safe under its own constraint.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from safedrl.evaluation import EvalResult
from safedrl.safety import Constraint
from safedrl.stats import pooled_expected_cost, pooled_safety
from safedrl.training import build_config
from studies.definition import StudyDef

JUDGED_ATTR = "judged_by"  # "chance" or "expected_cost"; a trial without it: chance
LIMIT_ATTR = "judged_limit"  # ε or cost_limit
COST_BOUND_ATTR = "cost_bound"  # under expected_cost: the bound its verdict read


def trial_constraint(agent: str, overrides: Mapping[str, Any]) -> Constraint | None:
    """The expected-cost constraint a trial's config (``[fixed]`` and its drawn parameters)
    trains under, or None: the chance constraint, or an agent that has no constraint field."""
    config = build_config(agent, dict(overrides))
    if getattr(config, "constraint", None) != "expected_cost":
        return None
    return Constraint.of(config)


@dataclass(frozen=True)
class Judgement:
    """A trial's verdict under its constraint, over its certified seeds."""

    kind: str  # "chance" or "expected_cost"
    limit: float  # ε, or cost_limit
    bound: float  # the violation bound, or the cost bound (NaN: one episode, no interval)
    verdict: str  # safe / unsafe / uncertified

    @property
    def value(self) -> float:
        """Optuna's constraint, ≤ 0 when safe. An unknown bound is +inf: never safe, and
        Optuna refuses NaN."""
        return math.inf if math.isnan(self.bound) else self.bound - self.limit

    def attrs(self) -> dict[str, Any]:
        """What the trial stores (besides its verdict and violation bound)."""
        out: dict[str, Any] = {JUDGED_ATTR: self.kind, LIMIT_ATTR: self.limit}
        if self.kind == "expected_cost":
            out[COST_BOUND_ATTR] = None if math.isnan(self.bound) else self.bound
        return out


def judge_trial(results: Sequence[EvalResult], epsilon: float,
                constraint: Constraint | None) -> Judgement:
    """The verdict over a trial's seeds (one certification each) under ``constraint``
    (:func:`trial_constraint`; None: the chance constraint at ``epsilon``)."""
    if constraint is not None:
        cost = pooled_expected_cost([[ep.cost for ep in r.episodes] for r in results],
                                    constraint.limit)
        return Judgement("expected_cost", constraint.limit, cost.bound, cost.verdict)
    safety = pooled_safety([(sum(ep.violated for ep in r.episodes), len(r.episodes))
                            for r in results], epsilon)  # the worst seed's bound
    return Judgement("chance", epsilon, safety.bound, safety.verdict)


def judged_label(attrs: Mapping[str, Any], epsilon: float | None) -> str:
    """How a stored trial names its constraint (``chance ε=0.05``, ``E[cost] ≤ 25``); a trial
    stored before it was recorded was judged by chance at the study's ``epsilon``."""
    kind = attrs.get(JUDGED_ATTR, "chance")
    limit = attrs.get(LIMIT_ATTR, epsilon)
    if limit is None:
        return kind
    return Constraint(kind, float(limit)).label


def is_expected_cost_trial(attrs: Mapping[str, Any]) -> bool:
    """Whether a stored trial was judged by the expected-cost constraint."""
    return attrs.get(JUDGED_ATTR) == "expected_cost"


def _kinds(defn: StudyDef, default: str) -> list[str]:
    """The constraints the study's trials train under: searched (a string field has values
    only), else the fixed one or the default."""
    for p in defn.space:
        if p.name == "constraint":
            return [str(v) for v in p.values or ()]
    return [default]


def _number(value: Any) -> str:
    return f"{value:g}" if isinstance(value, (int, float)) else str(value)


def _limits(defn: StudyDef, default: float) -> str:
    """``cost_limit = 25``, or what the space searches: ``cost_limit ∈ {10, 25}``, ``∈ [a, b]``."""
    for p in defn.space:
        if p.name == "cost_limit":
            if p.values is not None:
                return "cost_limit ∈ {" + ", ".join(map(_number, p.values)) + "}"
            return f"cost_limit ∈ [{_number(p.low)}, {_number(p.high)}]"
    return f"cost_limit = {_number(default)}"


def _rules(defn: StudyDef) -> list[tuple[str, str]]:
    """(constraint, its limit as the notes write it) for each constraint the study's config
    allows: ``("chance", "ε = 0.05")``, ``("expected_cost", "cost_limit = 25")``."""
    config = build_config(defn.agent, dict(defn.fixed))
    chance = ("chance", f"ε = {defn.epsilon:g}")
    if not hasattr(config, "constraint"):  # an agent without one: judged by chance
        return [chance]
    kinds = _kinds(defn, config.constraint)
    return ([chance] if "chance" in kinds else []) + (
        [("expected_cost", _limits(defn, config.cost_limit))] if "expected_cost" in kinds else [])


def study_constraints(defn: StudyDef) -> list[str]:
    """What the study's trials are judged by, one entry per constraint its config allows:
    ``P(violation) ≤ ε = 0.05`` and/or ``E[episode cost] ≤ cost_limit = 25``."""
    names = {"chance": "P(violation)", "expected_cost": "E[episode cost]"}
    return [f"{names[kind]} ≤ {limit}" for kind, limit in _rules(defn)]


def safe_when(defn: StudyDef) -> str:
    """When a trial of the study is safe, as the notes say it."""
    bounds = {"chance": "violation bound", "expected_cost": "cost bound"}
    rules = [f"{bounds[kind]} ≤ {limit}" for kind, limit in _rules(defn)]
    if len(rules) == 1:
        return rules[0]
    return f"{rules[0]} (chance trials) or {rules[1]} (expected_cost trials)"
