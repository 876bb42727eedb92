"""The ε frontier of a study: certified return against the certified violation bound, a point
per finished trial, its Pareto front, and the world's controllers as points on the same axes.

A trial's point is (its violation bound, its mean certified return): the bound is the worst
seed's Clopper–Pearson 95 % upper bound (:func:`safedrl.stats.pooled_safety`), the number the
safety verdict reads, so a point left of the ε line is a Safe trial. A thin line runs from the
point to the violating share k/n it rests on. A trial is on the front when no other trial has
a return at least as high and a bound at least as low, one of them strictly.

The controllers named by the study's ``controllers`` key (``rule``, ``mpc`` …) are evaluated
on the very episodes the trials were certified on (seeds :data:`studies.objective.CERTIFY_SEED`
…, ``certify_episodes`` of them) once, and stored in the study, so a report redraws them
without evaluating again.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from safedrl.stats import clopper_pearson_upper
from safedrl.style import pyplot
from studies.definition import StudyDef
from studies.objective import CERTIFY_SEED, is_safe_trial, skipped, trial_return

CONTROLLER_PREFIX = "controller:"  # the study's user attribute per evaluated controller


@dataclass(frozen=True)
class Point:
    label: str
    ret: float
    bound: float  # the certified violation bound
    rate: float  # the violating share k/n it rests on
    safe: bool


def trial_points(study: optuna.Study, swept: list[str], episodes: int) -> list[Point]:
    """A point per complete certified trial (chance-judged: it has a violation bound), each of
    its seeds certified on ``episodes`` episodes."""
    points = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        value, bound = trial_return(t), t.user_attrs.get("violation_bound")
        if skipped(t) or value is None or bound is None or not math.isfinite(value):
            continue
        violations = t.user_attrs.get("violations", [])
        k, n = sum(violations), len(violations) * episodes
        label = ", ".join(f"{p}={t.params[p]:g}" if isinstance(t.params.get(p), float)
                          else f"{p}={t.params.get(p)}" for p in swept) or f"#{t.number}"
        points.append(Point(label, float(value), float(bound), k / n if n else float("nan"),
                            is_safe_trial(t)))
    return points


def pareto_front(points: list[Point]) -> list[Point]:
    """The points no other point dominates (higher return and lower bound), by bound."""
    def dominated(p: Point) -> bool:
        return any(q.ret >= p.ret and q.bound <= p.bound and (q.ret > p.ret or q.bound < p.bound)
                   for q in points)
    return sorted((p for p in points if not dominated(p)), key=lambda p: p.bound)


def controller_points(study: optuna.Study, defn: StudyDef) -> list[Point]:
    """The study's controllers on the certification's episodes, evaluated once and stored."""
    from safedrl.app import evaluate_decider

    points = []
    for name in defn.controllers:
        key = f"{CONTROLLER_PREFIX}{name}"
        stored: dict[str, Any] | None = study.user_attrs.get(key)
        if stored is None or stored.get("episodes") != defn.certify_episodes:
            result = evaluate_decider(name, defn.env, episodes=defn.certify_episodes,
                                      seed=CERTIFY_SEED, env_options=defn.env_options,
                                      imports=defn.imports)
            summary = result.summary(defn.epsilon)
            stored = {"return": float(summary["return_mean"]),
                      "violations": int(summary["violations"]),
                      "episodes": int(summary["episodes"])}
            study.set_user_attr(key, stored)
        k, n = stored["violations"], stored["episodes"]
        bound = clopper_pearson_upper(k, n)
        points.append(Point(name, stored["return"], bound, k / n, bound <= defn.epsilon))
    return points


def plot_frontier(study: optuna.Study, defn: StudyDef, path: Path) -> bool:
    """``frontier.png``; False (nothing drawn) with fewer than two certified trials."""
    swept = [p.name for p in defn.space]
    points = trial_points(study, swept, defn.certify_episodes)
    if len(points) < 2:
        return False
    controllers = controller_points(study, defn)
    front = pareto_front(points)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for p in points:
        ax.plot([p.rate, p.bound], [p.ret, p.ret], color="0.75", lw=0.8, zorder=1)
    ax.scatter([p.bound for p in points], [p.ret for p in points], s=36, zorder=3,
               c=["tab:green" if p.safe else "tab:blue" for p in points], label="trials")
    ax.step([p.bound for p in front], [p.ret for p in front], where="post", color="tab:blue",
            lw=1.2, zorder=2, label="Pareto front")
    for p in points:
        ax.annotate(p.label, (p.bound, p.ret), fontsize=7, xytext=(4, 3),
                    textcoords="offset points")
    for p in controllers:
        ax.scatter([p.bound], [p.ret], marker="*", s=160, color="tab:red", zorder=4)
        ax.annotate(p.label, (p.bound, p.ret), fontsize=8, xytext=(5, -9),
                    textcoords="offset points", color="tab:red")
    ax.axvline(defn.epsilon, color="k", ls="--", lw=0.8, label=f"ε = {defn.epsilon:g}")
    ax.set_xlabel(f"P(violation) ≤ (95 % Clopper–Pearson over {defn.certify_episodes} "
                  "episodes per seed; grey: k/n)")
    ax.set_ylabel("certified return (mean over seeds)")
    ax.set_title(f"{study.study_name}: return against violation bound\n"
                 "green: Safe trials; red stars: controllers on the same episodes", fontsize=9)
    ax.set_xlim(left=0.0)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
