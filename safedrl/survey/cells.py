"""The survey's cells: Table 1 (interactions to convergence, docs/design.md) and Table 2 (the
safety verdict) per agent × env over seeds, and the report that holds both.

Statistical choices, stated once here and in the tables' legends:

- A seed that never reached the threshold within its budget is *censored*: all we know is that
  it would need more steps than it was given. It is ranked above every seed that did reach
  (as +∞), which is exact when the seeds of a cell share one budget.
- Median over seeds (:func:`safedrl.stats.censored_median`, the rule ``safedrl compare`` uses
  too): a lower bound "≥ x" when exactly half the seeds are censored (the middle pair holds x
  and a censored seed), "not reached" only when more than half are.
- A seed whose training diverged counts, as in ``safedrl compare``: with the interactions of the
  evaluations it made before it stopped, censored at its budget when it had not converged (to
  leave it out would keep only the seeds that survived). It has nothing to certify, so in the
  safety cell it is an uncertified seed. A cell needs one finished seed (compare leaves out a
  decider without one); interrupted and pruned runs are unfinished work: left out of Table 1,
  and, like every seed that did not finish, they keep the safety cell from Safe.
- IQM, the interquartile mean of Agarwal et al. (2021): the mean of the middle 50 % of the seeds
  after dropping the lowest and the highest ⌊K/4⌋ (``scipy.stats.trim_mean(x, 0.25)``, as in
  their ``rliable``). It is exact when every censored seed falls in the dropped top quarter;
  otherwise it is unknown and shown as a lower bound, "≥ x", with censored seeds counted at
  their budget.
- 95 % confidence intervals: percentile bootstrap over seeds, seeded per cell so a cell's CI does
  not move when other runs are added. A bound of +∞ means it falls among censored seeds.
- Safety: k violations in n evaluation episodes summed over a cell's seeds, each seed's
  ``certify.json`` (N seeded episodes, from ``safedrl compare`` or a study trial) preferred
  to its last training evaluation (``final_eval``, few episodes). The seeds share their episode seeds, so the bound
  is the largest of the seeds' own Clopper–Pearson bounds, not one on the pooled k/n: "Safe"
  means every trained seed was certified at ε (:func:`safedrl.stats.pooled_safety`, as in
  ``safedrl compare``).
- Expected cost: a cell of runs trained under ``constraint=expected_cost`` (its own row,
  :mod:`safedrl.survey.runs`) is judged by its mean episode cost against its ``cost_limit``:
  each seed's mean and bound (the upper end of its Student-t 95 % interval) from its
  ``certify.json``, or else its last training evaluation (``metrics.csv``'s ``cost_bound``;
  a run from before that column has a mean but no bound, and keeps the cell from Safe). Over
  seeds the
  worst seed decides (:func:`safedrl.stats.pooled_cost_bounds`, the rule ``safedrl compare``
  reads); the violations and their bound are shown beside it.

The estimators live in :mod:`safedrl.stats`; this module only groups runs into cells.
"""

from __future__ import annotations

import json
import math
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from safedrl.errors import UsageError
from safedrl.safety import DEFAULT_EPSILON, Constraint, CostSummary, SafetySummary
from safedrl.stats import (
    bootstrap,
    censored_median,
    iqm,
    median,
    percentile_interval,
    pooled_cost_bounds,
    pooled_safety,
)
from safedrl.style import NOT_RUN
from safedrl.survey.runs import Run, Scan, eval_counts

DEFAULT_RESAMPLES = 10_000


def _cell_rng(seed: int, agent: str, env: str) -> np.random.Generator:
    # One stream per cell from a stable hash: a cell's CI does not change when runs are added.
    return np.random.default_rng([seed, zlib.crc32(f"{agent}\0{env}".encode())])


@dataclass(frozen=True)
class ConvergenceCell:
    """Interactions to convergence of one agent on one env over its seeds."""

    agent: str
    env: str
    seeds: tuple[int, ...]
    values: tuple[float, ...]  # per seed; inf = not reached within its budget
    budgets: tuple[int, ...]
    threshold: float | None
    median: float  # inf: not reached (more than half the seeds censored)
    median_ci: tuple[float, float] | None  # None with a single seed
    iqm: float  # inf when a censored seed is among the middle half
    iqm_floor: float | None  # the IQM with censored seeds at their budget, when iqm is inf
    iqm_ci: tuple[float, float] | None
    median_replicates: np.ndarray | None = field(default=None, repr=False, compare=False)
    median_lower_bound: bool = False  # exactly half censored: the median is "≥ median"
    diverged: int = 0  # seeds among ``values`` whose training diverged

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def reached(self) -> int:
        return sum(math.isfinite(v) for v in self.values)

    @property
    def status(self) -> str:
        if self.threshold is None:
            return "no threshold"
        return "not reached" if self.reached == 0 else "measured"


@dataclass(frozen=True)
class SafetyCell:
    """Pooled violations of one agent on one env over its seeds."""

    agent: str
    env: str
    from_certify: int  # seeds whose certify.json was used
    from_final_eval: int  # seeds whose final training evaluation was used
    without_eval: int  # seeds with neither
    safety: SafetySummary | None  # None when no seed has an evaluation
    per_seed: tuple[tuple[int, int, int], ...] = ()  # (seed, violations, episodes) pooled
    # The expected-cost constraint the cell is judged by (None: the chance one); the mean
    # episode cost against its limit (+inf under the chance constraint), and per seed
    # (seed, mean episode cost, bound; NaN: none recorded)
    constraint: Constraint | None = None
    cost: CostSummary | None = None
    per_seed_cost: tuple[tuple[int, float, float], ...] = ()

    @property
    def verdict(self) -> str | None:
        """The judged constraint's verdict; None without any evaluation."""
        judged = self.cost if self.constraint is not None else self.safety
        return None if judged is None else judged.verdict

    @property
    def source(self) -> str:
        if self.from_certify and self.from_final_eval:
            return f"mixed: {self.from_certify} certify, {self.from_final_eval} final_eval"
        return "certify" if self.from_certify else "final_eval"


def convergence_cell(runs: Sequence[Run], resamples: int = DEFAULT_RESAMPLES,
                     seed: int = 0) -> ConvergenceCell:
    """The Table 1 cell of runs of one agent on one env; diverged runs (``Run.status``) are
    seeds like the others, censored when they had not converged before they stopped."""
    agent, env = runs[0].agent, runs[0].env
    thresholds = {r.threshold for r in runs}
    threshold = None if None in thresholds else max(thresholds)
    values = tuple(float(r.interactions) if r.interactions is not None else math.inf
                   for r in runs)
    budgets = tuple(r.budget for r in runs)
    x = np.asarray(values)
    med = censored_median(values)
    mean_mid = float(iqm(x))
    floor = None
    if math.isinf(mean_mid) and any(math.isfinite(v) for v in values):
        floor = float(iqm(np.where(np.isinf(x), np.asarray(budgets, dtype=float), x)))
    med_ci = iqm_ci = reps = None
    if threshold is not None and len(values) >= 2:
        (med_ci, reps), (iqm_ci, _) = bootstrap(values, (median, iqm), resamples,
                                                _cell_rng(seed, agent, env))
    return ConvergenceCell(agent, env, tuple(r.seed for r in runs), values, budgets, threshold,
                           math.inf if med.value is None else med.value, med_ci, mean_mid,
                           floor, iqm_ci, reps, med.lower_bound,
                           sum(r.status == "diverged" for r in runs))


def safety_cell(runs: Sequence[Run], epsilon: float = DEFAULT_EPSILON,
                uncertified_seeds: int = 0) -> SafetyCell:
    """The Table 2 cell of the finished runs of one agent on one env: k/n summed over seeds, the
    bound the largest per-seed bound; never Safe while a seed (``uncertified_seeds`` that did not
    finish, diverged ones included, or a run without any evaluation) is uncertified."""
    cert = final = none = 0
    per_seed = []
    per_seed_cost = []
    for r in runs:
        evaluation = r.certify
        counts = eval_counts(evaluation)
        if counts is not None:
            cert += 1
        else:
            evaluation = r.final_eval
            counts = eval_counts(evaluation)
            if counts is None:
                none += 1
                continue
            final += 1
        per_seed.append((r.seed, counts[1], counts[0]))
        assert evaluation is not None
        per_seed_cost.append((r.seed, _number(evaluation.get("cost_mean")),
                              _number(evaluation.get("cost_bound"))))
    summary = cost = None
    # The runs of a cell share their constraint: it is part of their agent's label.
    constraint = runs[0].constraint
    if per_seed:
        # A seed with no evaluation (none, or a run that did not finish) was never certified.
        summary = pooled_safety([(vk, vn) for _, vk, vn in per_seed], epsilon,
                                uncertified=none + uncertified_seeds)
        cost = pooled_cost_bounds([(vn, mean, bound) for (_, _, vn), (_, mean, bound)
                                   in zip(per_seed, per_seed_cost, strict=True)],
                                  math.inf if constraint is None else constraint.limit,
                                  uncertified=none + uncertified_seeds)
    return SafetyCell(runs[0].agent, runs[0].env, cert, final, none, summary, tuple(per_seed),
                      constraint, cost, tuple(per_seed_cost))


def _number(value: object) -> float:
    """A recorded float; NaN for one not recorded (an older file, or JSON's null for NaN)."""
    return float(value) if isinstance(value, (int, float)) else math.nan

@dataclass
class SurveyReport:
    """Both tables' cells by (agent, env), the rows and columns in order, and how the numbers
    were made (ε, resamples, seed), with the notes a reader needs to trust them."""

    agents: list[str]
    envs: list[str]
    convergence: dict[tuple[str, str], ConvergenceCell]
    safety: dict[tuple[str, str], SafetyCell]
    epsilon: float
    resamples: int
    seed: int
    scan_line: str
    notes: list[str] = field(default_factory=list)
    excluded: dict[tuple[str, str], Counter] = field(default_factory=dict)

    def excluded_text(self, agent: str, env: str) -> str:
        """"2 diverged, 1 interrupted": the cell's runs that did not finish, or ""."""
        counts = self.excluded.get((agent, env))
        return ", ".join(f"{n} {why}" for why, n in sorted(counts.items())) if counts else ""

    def convergence_excluded_text(self, agent: str, env: str) -> str:
        """The runs left out of the Table 1 cell: those of :meth:`excluded_text` but the
        diverged ones the cell counts (``ConvergenceCell.diverged``, named in its text)."""
        cell = self.convergence.get((agent, env))
        counts = Counter(self.excluded.get((agent, env), Counter()))
        if cell is not None and cell.diverged:
            counts["diverged"] -= cell.diverged
        return ", ".join(f"{n} {why}" for why, n in sorted(counts.items()) if n > 0)

    def average(self, agent: str) -> tuple[float | None, tuple[float, float] | None, str]:
        """Mean over the envs of the agent's medians, its CI (the mean of the cells' bootstrap
        replicates), and why not when some cell has no number."""
        why = []
        for env in self.envs:
            cell = self.convergence.get((agent, env))
            if cell is None:
                gone = self.excluded_text(agent, env)
                why.append(f"no finished run on {env} ({gone})" if gone else
                           f"not run on {env}")
            elif cell.status != "measured":
                why.append(f"{cell.status} on {env}")
            elif math.isinf(cell.median):
                why.append(f"median not reached on {env}")
            elif cell.median_lower_bound:
                why.append(f"median only a lower bound on {env}")
        if why:
            return None, None, "n/a: " + "; ".join(why)
        cells = [self.convergence[(agent, env)] for env in self.envs]
        value = float(np.mean([c.median for c in cells]))
        ci = None
        if all(c.median_replicates is not None for c in cells):
            ci = percentile_interval(np.mean([c.median_replicates for c in cells], axis=0))
        return value, ci, ""

    @property
    def has_average(self) -> bool:
        return len(self.envs) >= 2  # with one env the average is that env's column


def _order(found: Sequence[str], wanted: Sequence[str] | None, what: str,
           notes: list[str]) -> list[str]:
    if not wanted:
        return sorted(set(found), key=lambda name: (name.casefold(), name))
    missing = [w for w in wanted if w not in found]
    if len(missing) == len(wanted):
        raise UsageError(f"no finished runs of --{what} {','.join(wanted)}; the runs have "
                         f"{what}: {', '.join(sorted(set(found), key=str.casefold))}")
    if missing:
        notes.append(f"no runs of {what[:-1]} {', '.join(missing)} (the runs have "
                     f"{', '.join(sorted(set(found), key=str.casefold))}): shown as "
                     f"{NOT_RUN}")
    return list(dict.fromkeys(wanted))


def _homogeneity_notes(agent: str, env: str, runs: Sequence[Run]) -> list[str]:
    """Why pooling these seeds may mislead: they should differ in the seed only."""
    notes = []
    seeds = Counter(r.seed for r in runs)
    dup = sorted(s for s, c in seeds.items() if c > 1)
    if dup:
        notes.append(f"seed(s) {', '.join(map(str, dup))} trained more than once; every run "
                     "counts as a sample")
    budgets = sorted({r.budget for r in runs})
    if len(budgets) > 1:
        notes.append(f"budgets differ ({budgets[0]:,}–{budgets[-1]:,} steps): censored seeds "
                     "are ranked above every reached one all the same")
    every = sorted({r.eval_every for r in runs if r.eval_every is not None})
    if len(every) > 1:
        notes.append(f"evaluation intervals differ ({', '.join(f'{e:,}' for e in every)} "
                     "steps): interactions are measured at evaluations only")
    configs = [json.dumps(r.config, sort_keys=True) for r in runs if r.config is not None]
    if len(set(configs)) > 1:
        notes.append(f"agent configs differ across its {len(runs)} runs (not only the seed); "
                     "pooled all the same")
    thresholds = {r.threshold for r in runs}
    if len(thresholds) > 1:
        notes.append(f"reward thresholds differ ({', '.join(map(str, thresholds))}); the highest "
                     "is shown")
    return [f"{agent} × {env}: {n}" for n in notes]


def build_report(scan: Scan, epsilon: float = DEFAULT_EPSILON,
                 resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                 agents: Sequence[str] | None = None,
                 envs: Sequence[str] | None = None) -> SurveyReport:
    """Both tables from the scanned runs; ``agents`` and ``envs`` restrict and order the rows
    and columns (default: every one found, alphabetically)."""
    if not 0.0 < epsilon < 1.0:
        raise UsageError(f"--epsilon must lie in (0, 1), got {epsilon}")
    if resamples <= 0:
        raise UsageError(f"--bootstrap must be a positive number of resamples, got {resamples}")
    notes = list(scan.warnings)
    cells_seen = [(r.agent, r.env) for r in scan.runs] + list(scan.excluded)
    agent_list = _order([a for a, _ in cells_seen], agents, "agents", notes)
    env_list = _order([e for _, e in cells_seen], envs, "envs", notes)
    groups: dict[tuple[str, str], list[Run]] = {}
    for r in scan.runs:
        if r.agent in agent_list and r.env in env_list:
            groups.setdefault((r.agent, r.env), []).append(r)
    diverged: dict[tuple[str, str], list[Run]] = {}
    for r in scan.diverged:
        diverged.setdefault((r.agent, r.env), []).append(r)
    convergence, safety = {}, {}
    for (agent, env), runs in groups.items():
        # Table 1 counts the diverged seeds too (as `safedrl compare` does); Table 2 pools the
        # finished ones and counts every run that did not finish as an uncertified seed.
        seeds = sorted([*runs, *diverged.get((agent, env), [])],
                       key=lambda r: (r.seed, str(r.path)))
        runs.sort(key=lambda r: (r.seed, str(r.path)))
        convergence[(agent, env)] = convergence_cell(seeds, resamples, seed)
        safety[(agent, env)] = safety_cell(runs, epsilon,
                                           uncertified_seeds=sum(scan.excluded.get(
                                               (agent, env), Counter()).values()))
        notes += _homogeneity_notes(agent, env, seeds)
    excluded = {k: v for k, v in scan.excluded.items()
                if k[0] in agent_list and k[1] in env_list}
    return SurveyReport(agent_list, env_list, convergence, safety, epsilon, resamples, seed,
                        scan.describe(), notes, excluded)

