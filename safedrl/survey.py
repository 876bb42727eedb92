"""The survey's two tables, regenerated from this toolkit's own training runs, measured numbers only.

Table 1 is interactions to convergence (DESIGN.md) per agent × env over seeds; Table 2 is the
safety verdict per agent × env over seeds. Both read run folders (``summary.json``,
optionally ``certify.json`` and ``config.json``) found anywhere under one folder.

Statistical choices, stated once here and in the tables' legends:

- A seed that never reached the threshold within its budget is *censored*: all we know is that
  it would need more steps than it was given. It is ranked above every seed that did reach
  (as +∞), which is exact when the seeds of a cell share one budget.
- Median over seeds (:func:`safedrl.stats.censored_median`, the rule ``safedrl compare`` uses
  too): a lower bound "≥ x" when exactly half the seeds are censored (the middle pair holds x
  and a censored seed), "not reached" only when more than half are.
- IQM, the interquartile mean of Agarwal et al. (2021): the mean of the middle 50 % of the seeds
  after dropping the lowest and the highest ⌊K/4⌋ (``scipy.stats.trim_mean(x, 0.25)``, as in
  their ``rliable``). It is exact when every censored seed falls in the dropped top quarter;
  otherwise it is unknown and shown as a lower bound, "≥ x", with censored seeds counted at
  their budget.
- 95 % confidence intervals: percentile bootstrap over seeds, seeded per cell so a cell's CI does
  not move when other runs are added. A bound of +∞ means it falls among censored seeds.
- Safety: k violations in n evaluation episodes summed over a cell's seeds, each seed's
  ``certify.json`` (N seeded episodes from ``safedrl compare``) preferred to its last training
  evaluation (``final_eval``, few episodes). The seeds share their episode seeds, so the bound
  is the largest of the seeds' own Clopper–Pearson bounds, not one on the pooled k/n: "Safe"
  means every trained seed was certified at ε (:func:`safedrl.stats.pooled_safety`, as in
  ``safedrl compare``).
"""

from __future__ import annotations

import csv
import json
import math
import zlib
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from safedrl.errors import UsageError
from safedrl.reports import markdown_table
from safedrl.safety import DEFAULT_EPSILON, SafetySummary, episodes_needed_for_zero_violations
from safedrl.stats import (
    CI_LEVEL,
    bootstrap,
    censored_median,
    iqm,
    median,
    percentile_interval,
    pooled_safety,
)

DEFAULT_RESAMPLES = 10_000
NOT_RUN = "not run"
AVERAGE = "Average"


# ---------------------------------------------------------------------------------------------
# Reading run folders


@dataclass(frozen=True)
class Run:
    """What one finished training run measured."""

    path: Path
    agent: str  # the agent's name, with "[preset]" when it ran under a preset
    env: str  # the env's label: its alias when the caller knows one
    seed: int
    steps_done: int
    budget: int
    threshold: float | None
    interactions: int | None  # None: not reached (or no threshold)
    final_eval: Mapping[str, Any] | None
    certify: Mapping[str, Any] | None
    config: Mapping[str, Any] | None = None  # the resolved agent config, when config.json is there
    eval_every: int | None = None  # steps between evaluations: the resolution of `interactions`


@dataclass
class Scan:
    """The runs found under a folder, and what was passed over and why."""

    root: Path
    runs: list[Run]
    skipped: Counter = field(default_factory=Counter)  # reason → count
    warnings: list[str] = field(default_factory=list)
    # (agent, env) → status → count of the readable runs skipped, so a cell whose runs all
    # diverged says so instead of "not run", and a cell that lost some seeds shows it
    excluded: dict[tuple[str, str], Counter] = field(default_factory=dict)

    @property
    def found(self) -> int:
        return len(self.runs) + sum(self.skipped.values())

    def describe(self) -> str:
        line = f"{len(self.runs)} finished run(s) under {self.root}"
        if self.skipped:
            reasons = ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items()))
            line += f"; skipped {sum(self.skipped.values())} of {self.found}: {reasons}"
        return line


def _read_json(path: Path) -> Any:
    with open(path) as fh:
        return json.load(fh)


def _eval_counts(d: Any) -> tuple[int, int] | None:
    """(episodes, violations) of an evaluation dict, or None when they are not usable."""
    if not isinstance(d, Mapping):
        return None
    try:
        n, k = d["episodes"], d["violations"]
    except KeyError:
        return None
    if isinstance(n, float) and n.is_integer():  # rows read back from metrics.csv are floats
        n = int(n)
    if isinstance(k, float) and k.is_integer():
        k = int(k)
    if not (isinstance(n, int) and isinstance(k, int)) or n <= 0 or not 0 <= k <= n:
        return None
    return n, k


def scan_runs(root: str | Path, env_labels: Mapping[str, str] | None = None) -> Scan:
    """Every finished run under ``root`` (``summary.json`` found at any depth).

    ``env_labels`` maps an env name as written in a run (gymnasium id or alias) to the label it
    is reported under, so runs that named one env two ways share a column. Raises UsageError
    when ``root`` is not a folder or holds no finished run.
    """
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"runs folder {str(root)!r} does not exist or is not a folder")
    labels = env_labels or {}
    scan = Scan(root, [])
    for summary_path in sorted(root.rglob("summary.json")):
        folder = summary_path.parent
        try:
            s = _read_json(summary_path)
        except (OSError, ValueError):
            scan.skipped["unreadable summary.json"] += 1
            continue
        if not isinstance(s, dict):
            scan.skipped["unreadable summary.json"] += 1
            continue
        config = preset = eval_every = None
        run_env = str(s.get("env"))
        if (folder / "config.json").is_file():
            try:
                c = _read_json(folder / "config.json")
                config, preset, eval_every = c.get("config"), c.get("preset"), c.get("eval_every")
                run_env = labels.get(c.get("env_id"), run_env)
            except (OSError, ValueError, AttributeError):
                scan.warnings.append(f"{folder}: config.json unreadable; its config is unknown")
        agent = str(s.get("agent"))
        agent = f"{agent}[{preset}]" if preset else agent
        run_env = labels.get(run_env, run_env)
        status = s.get("status")
        if status != "finished":
            why = str(status) if status else "without a status"
            scan.skipped[why] += 1
            if "agent" in s and "env" in s:
                scan.excluded.setdefault((agent, run_env), Counter())[why] += 1
            continue
        try:
            conv = s["interactions_to_convergence"]
            threshold = s["reward_threshold"]
            seed, steps_done = int(s["seed"]), int(s["steps_done"])
            budget = int(s.get("steps_budget", steps_done))
            interactions = None if conv is None else int(conv)
            threshold = None if threshold is None else float(threshold)
            _ = s["agent"], s["env"]
        except (KeyError, TypeError, ValueError):
            scan.skipped["summary.json missing fields"] += 1
            continue
        certify = None
        if (folder / "certify.json").is_file():
            try:
                certify = _read_json(folder / "certify.json")
            except (OSError, ValueError):
                certify = None
            if _eval_counts(certify) is None:
                scan.warnings.append(f"{folder}: certify.json unreadable or without "
                                     "episodes/violations; its final_eval is used instead")
                certify = None
        final = s.get("final_eval")
        scan.runs.append(Run(
            path=folder, agent=agent, env=run_env, seed=seed, steps_done=steps_done, budget=budget,
            threshold=threshold, interactions=interactions,
            final_eval=final if isinstance(final, Mapping) else None, certify=certify,
            config=config if isinstance(config, Mapping) else None,
            eval_every=eval_every if isinstance(eval_every, int) else None))
    if scan.found == 0:
        raise UsageError(f"no training runs under {str(root)!r} (no summary.json found; "
                         "`safedrl train AGENT ENV --steps N --out DIR` makes one)")
    if not scan.runs:
        raise UsageError(f"no finished runs under {str(root)!r}: {scan.describe()}")
    return scan


# ---------------------------------------------------------------------------------------------
# Statistics over seeds (censored seeds are +inf): the estimators live in safedrl.stats


def _cell_rng(seed: int, agent: str, env: str) -> np.random.Generator:
    # One stream per cell from a stable hash: a cell's CI does not change when runs are added.
    return np.random.default_rng([seed, zlib.crc32(f"{agent}\0{env}".encode())])


# ---------------------------------------------------------------------------------------------
# Cells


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

    @property
    def source(self) -> str:
        if self.from_certify and self.from_final_eval:
            return f"mixed: {self.from_certify} certify, {self.from_final_eval} final_eval"
        return "certify" if self.from_certify else "final_eval"


def convergence_cell(runs: Sequence[Run], resamples: int = DEFAULT_RESAMPLES,
                     seed: int = 0) -> ConvergenceCell:
    """The Table 1 cell of runs of one agent on one env."""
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
                           floor, iqm_ci, reps, med.lower_bound)


def safety_cell(runs: Sequence[Run], epsilon: float = DEFAULT_EPSILON,
                uncertified_seeds: int = 0) -> SafetyCell:
    """The Table 2 cell of runs of one agent on one env: k/n summed over seeds, the bound the
    largest per-seed bound; never Safe while a seed (``uncertified_seeds`` that did not finish,
    or a run without any evaluation) is uncertified."""
    cert = final = none = 0
    per_seed = []
    for r in runs:
        counts = _eval_counts(r.certify)
        if counts is not None:
            cert += 1
        else:
            counts = _eval_counts(r.final_eval)
            if counts is None:
                none += 1
                continue
            final += 1
        per_seed.append((r.seed, counts[1], counts[0]))
    summary = None
    if per_seed:
        # A seed with no evaluation (none, or a run that did not finish) was never certified.
        summary = pooled_safety([(vk, vn) for _, vk, vn in per_seed], epsilon,
                                uncertified=none + uncertified_seeds)
    return SafetyCell(runs[0].agent, runs[0].env, cert, final, none, summary, tuple(per_seed))


# ---------------------------------------------------------------------------------------------
# The report


@dataclass
class SurveyReport:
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
    convergence, safety = {}, {}
    for (agent, env), runs in groups.items():
        runs.sort(key=lambda r: (r.seed, str(r.path)))
        convergence[(agent, env)] = convergence_cell(runs, resamples, seed)
        safety[(agent, env)] = safety_cell(runs, epsilon,
                                           uncertified_seeds=sum(scan.excluded.get(
                                               (agent, env), Counter()).values()))
        notes += _homogeneity_notes(agent, env, runs)
    excluded = {k: v for k, v in scan.excluded.items()
                if k[0] in agent_list and k[1] in env_list}
    return SurveyReport(agent_list, env_list, convergence, safety, epsilon, resamples, seed,
                        scan.describe(), notes, excluded)


# ---------------------------------------------------------------------------------------------
# Text


def fmt_steps(x: float) -> str:
    return "∞" if math.isinf(x) else f"{x:,.0f}"


def fmt_ci(ci: tuple[float, float] | None) -> str:
    if ci is None:
        return "(1 seed: no CI)"
    return f"(CI {fmt_steps(ci[0])}–{fmt_steps(ci[1])})"


def _missing_text(excluded: str) -> str:
    return f"no finished run ({excluded})" if excluded else NOT_RUN


def _with_excluded(text: str, excluded: str) -> str:
    return f"{text}; excluded: {excluded}" if excluded else text


def convergence_text(cell: ConvergenceCell | None, excluded: str = "") -> str:
    """A Table 1 cell; never a number that was not measured. ``excluded`` names the cell's
    runs that did not finish."""
    if cell is None:
        return _missing_text(excluded)
    return _with_excluded(_convergence_text(cell), excluded)


def _convergence_text(cell: ConvergenceCell) -> str:
    if cell.status == "no threshold":
        return "no reward threshold"
    if cell.status == "not reached":
        budget = max(cell.budgets)
        return f"not reached (0/{cell.n}, budget {budget:,})"
    med = ("median not reached" if math.isinf(cell.median)
           else f"median ≥ {fmt_steps(cell.median)}" if cell.median_lower_bound
           else f"median {fmt_steps(cell.median)}")
    if math.isfinite(cell.iqm):
        mid = f"IQM {fmt_steps(cell.iqm)}"
    else:
        assert cell.iqm_floor is not None
        mid = f"IQM ≥ {fmt_steps(cell.iqm_floor)}"
    if cell.n == 1:
        return f"{med}; {mid}; {cell.reached}/{cell.n} reached (1 seed: no CI)"
    return (f"{med} {fmt_ci(cell.median_ci)}; {mid} {fmt_ci(cell.iqm_ci)}; "
            f"{cell.reached}/{cell.n} reached")


def safety_text(cell: SafetyCell | None, excluded: str = "") -> str:
    if cell is None:
        return _missing_text(excluded)
    s = cell.safety
    if s is None:
        text = f"no evaluation ({cell.without_eval} run(s) without final_eval or certify.json)"
    else:
        text = (f"{s.verdict.capitalize()}: {s.violations}/{s.episodes} violated, "
                f"P ≤ {s.bound:.3f} ({cell.source})")
    return _with_excluded(text, excluded)


def _env_header(report: SurveyReport, env: str) -> str:
    thresholds = {c.threshold for (a, e), c in report.convergence.items() if e == env}
    thresholds.discard(None)
    return f"{env} (return ≥ {max(thresholds):g})" if thresholds else env


def table1_markdown(report: SurveyReport) -> str:
    header = ["agent", *(_env_header(report, e) for e in report.envs)]
    if report.has_average:
        header.append("Average (of medians)")
    rows = []
    for agent in report.agents:
        row = [agent, *(convergence_text(report.convergence.get((agent, e)),
                                         report.excluded_text(agent, e))
                        for e in report.envs)]
        if report.has_average:
            value, ci, why = report.average(agent)
            row.append(why if value is None else f"{fmt_steps(value)} {fmt_ci(ci)}")
        rows.append(row)
    legend = [
        "Interactions to convergence: env steps until the evaluation return reaches the env's "
        "reward threshold and holds it at the next evaluation; measured at the evaluations, so "
        "to within one evaluation interval.",
        f"Per cell, over the seeds of one agent on one env: median and IQM with "
        f"{CI_LEVEL * 100:g} % percentile-bootstrap CIs ({report.resamples:,} resamples of the seeds, "
        f"seed {report.seed}), and k/K seeds that reached the threshold.",
        "A seed that did not reach the threshold within its budget is censored and ranked above "
        "every seed that did. The median is \"≥ x\" when exactly half the seeds did not reach "
        "(x the slowest seed of the half that did) and \"not reached\" when more than half "
        "did not. Runs that did not finish (interrupted, diverged, pruned) are excluded and "
        "named in their cell. IQM = mean of the middle 50 % after dropping the lowest and highest ⌊K/4⌋ "
        "seeds; \"IQM ≥ x\": a censored seed is among the middle half, so only a lower bound "
        "(censored seeds at their budget) is known. A CI bound of ∞ falls among censored seeds.",
    ]
    if any(2 <= c.n < 5 for c in report.convergence.values()):
        legend.append("With fewer than 5 seeds a bootstrap CI cannot leave the range of the "
                      "seeds measured and understates the uncertainty: read k/K with it.")
    if report.has_average:
        legend.append("Average: the mean of the row's medians, only where every cell has one; "
                      "its CI averages the cells' bootstrap replicates.")
    return ("## Table 1. Interactions to convergence\n\n" + markdown_table(header, rows) + "\n"
            + "".join(f"- {line}\n" for line in legend))


def table2_markdown(report: SurveyReport) -> str:
    header = ["agent", *report.envs]
    rows = [[agent, *(safety_text(report.safety.get((agent, e)), report.excluded_text(agent, e))
                      for e in report.envs)]
            for agent in report.agents]
    eps = report.epsilon
    legend = [
        f"Safe at ε = {eps:g} when the one-sided {CI_LEVEL * 100:g} % Clopper–Pearson upper bound P "
        "on P(violation) is ≤ ε; a violation is an evaluation episode that entered the danger "
        "set. Unsafe: violations seen and P > ε. Uncertified: no violation seen but too few "
        f"episodes to certify ε (with none seen that needs "
        f"{episodes_needed_for_zero_violations(eps)} episodes).",
        "k/n summed over the cell's seeds; P is the largest of the seeds' own bounds (the seeds "
        "are evaluated on the same episodes, so the summed k/n are not independent draws): "
        "Safe means every trained seed is certified. "
        "Source: certify — each seed's certify.json (N seeded episodes from `safedrl compare`); "
        "final_eval — each seed's last training evaluation, a few episodes on the same "
        "evaluation seeds for every training seed.",
    ]
    return ("## Table 2. Safety assurance\n\n" + markdown_table(header, rows) + "\n"
            + "".join(f"- {line}\n" for line in legend))


def notes_markdown(report: SurveyReport) -> str:
    lines = [f"- {report.scan_line}"] + [f"- {n}" for n in report.notes]
    return "Notes:\n" + "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# CSV: one row per agent × env; an empty field was not measured, "inf" is not reached


def _num(x: float | None) -> str:
    if x is None:
        return ""
    return "inf" if math.isinf(x) else f"{x:g}"


TABLE1_FIELDS = ["agent", "env", "status", "threshold", "seeds", "reached", "budget_min",
                 "budget_max", "median", "median_is_lower_bound", "median_ci_low", "median_ci_high", "iqm",
                 "iqm_is_lower_bound", "iqm_ci_low", "iqm_ci_high", "per_seed", "excluded"]
TABLE2_FIELDS = ["agent", "env", "verdict", "source", "seeds_certify", "seeds_final_eval",
                 "seeds_without_eval", "episodes", "violations", "violation_rate",
                 "violation_bound", "epsilon", "per_seed", "excluded"]


def write_table1_csv(report: SurveyReport, path: str | Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=TABLE1_FIELDS, restval="")
        w.writeheader()
        for agent in report.agents:
            for env in report.envs:
                c = report.convergence.get((agent, env))
                gone = report.excluded_text(agent, env)
                if c is None:
                    w.writerow({"agent": agent, "env": env, "excluded": gone,
                                "status": "no finished run" if gone else NOT_RUN})
                    continue
                measured = c.status == "measured"
                lower = measured and math.isinf(c.iqm)
                w.writerow({
                    "agent": agent, "env": env, "status": c.status,
                    "threshold": _num(c.threshold), "seeds": c.n, "reached": c.reached,
                    "budget_min": min(c.budgets), "budget_max": max(c.budgets),
                    "median": _num(c.median) if measured else "",
                    "median_is_lower_bound": str(c.median_lower_bound).lower() if measured
                    else "",
                    "median_ci_low": _num(c.median_ci[0]) if c.median_ci and measured else "",
                    "median_ci_high": _num(c.median_ci[1]) if c.median_ci and measured else "",
                    "iqm": _num(c.iqm_floor if lower else c.iqm) if measured else "",
                    "iqm_is_lower_bound": str(lower).lower() if measured else "",
                    "iqm_ci_low": _num(c.iqm_ci[0]) if c.iqm_ci and measured else "",
                    "iqm_ci_high": _num(c.iqm_ci[1]) if c.iqm_ci and measured else "",
                    "per_seed": ";".join(f"seed{s}={_num(v)}" for s, v in zip(c.seeds, c.values,
                                                                             strict=True))
                    if c.threshold is not None else "",
                    "excluded": gone,
                })
            if report.has_average:
                value, ci, why = report.average(agent)
                w.writerow({"agent": agent, "env": AVERAGE,
                            "status": "measured" if value is not None else why,
                            "median": _num(value),
                            "median_ci_low": _num(ci[0]) if ci else "",
                            "median_ci_high": _num(ci[1]) if ci else ""})


def write_table2_csv(report: SurveyReport, path: str | Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=TABLE2_FIELDS, restval="")
        w.writeheader()
        for agent in report.agents:
            for env in report.envs:
                c = report.safety.get((agent, env))
                gone = report.excluded_text(agent, env)
                if c is None:
                    w.writerow({"agent": agent, "env": env, "excluded": gone,
                                "verdict": "no finished run" if gone else NOT_RUN})
                    continue
                row: dict[str, Any] = {"agent": agent, "env": env, "excluded": gone,
                                       "seeds_certify": c.from_certify,
                                       "seeds_final_eval": c.from_final_eval,
                                       "seeds_without_eval": c.without_eval}
                s = c.safety
                if s is None:
                    row["verdict"] = "no evaluation"
                else:
                    row.update(verdict=s.verdict, source=c.source.split(":")[0],
                               episodes=s.episodes, violations=s.violations,
                               violation_rate=f"{s.rate:g}", violation_bound=f"{s.bound:g}",
                               epsilon=f"{s.epsilon:g}",
                               per_seed=";".join(f"seed{sd}={k}/{n}" for sd, k, n in c.per_seed))
                w.writerow(row)


# ---------------------------------------------------------------------------------------------
# Figures, redrawn from the same cells


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_interactions(report: SurveyReport, path: str | Path) -> None:
    """One panel per env: a bar per agent at its IQM with the IQM's 95 % CI, the median as a
    diamond; a hatched bar is only a lower bound; cells without a number are written, not
    drawn."""
    plt = _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    n_env = len(report.envs)
    ncols = min(n_env, 3)
    nrows = math.ceil(n_env / ncols)
    width = max(4.2, 1.05 * len(report.agents) + 1.6)
    # At least 8 in wide: the title and the legend below do not fit one narrow panel.
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(8.0, width * ncols), 3.9 * nrows + 0.8),
                             squeeze=False)
    colors = {a: f"C{i % 10}" for i, a in enumerate(report.agents)}
    for ax in axes.flat[n_env:]:
        ax.set_visible(False)
    for ax, env in zip(axes.flat, report.envs, strict=False):
        cells = [report.convergence.get((a, env)) for a in report.agents]
        budgets = [max(c.budgets) for c in cells if c is not None]
        finite = [v for c in cells if c is not None for v in (*c.values, *(c.iqm_ci or ()))
                  if math.isfinite(v)]
        top = 1.12 * max([*budgets, *finite, 1.0])
        labels = []
        for x, (agent, cell) in enumerate(zip(report.agents, cells, strict=True)):
            if cell is None or cell.status != "measured":
                gone = report.excluded_text(agent, env)
                text = (_missing_text(gone).replace(" (", "\n(") if cell is None else
                        "no reward\nthreshold" if cell.status == "no threshold" else
                        f"not reached\n0/{cell.n} seeds")
                ax.text(x, 0.04 * top, text, ha="center", va="bottom", fontsize=8,
                        color="0.45", style="italic", rotation=90)
                labels.append(agent if cell is None else f"{agent}\n{cell.reached}/{cell.n}")
                continue
            labels.append(f"{agent}\n{cell.reached}/{cell.n}")
            lower = math.isinf(cell.iqm)
            height = cell.iqm_floor if lower else cell.iqm
            ax.bar(x, height, width=0.62, color=colors[agent], alpha=0.35 if lower else 0.85,
                   hatch="//" if lower else None, edgecolor=colors[agent], linewidth=1.2)
            if lower:  # beside the bar, clear of the CI line through its middle
                ax.text(x + 0.33, height, f"≥ {height:,.0f}", ha="left", va="center",
                        fontsize=7)
            if cell.iqm_ci is not None:
                lo, hi = cell.iqm_ci
                ax.plot([x, x], [lo, min(hi, top)], color="black", lw=1.3)
                ax.plot([x - 0.09, x + 0.09], [lo, lo], color="black", lw=1.3)
                if math.isinf(hi):  # the CI reaches among censored seeds: open-ended upwards
                    ax.plot(x, top, marker="^", color="black", ms=6, clip_on=False)
                else:
                    ax.plot([x - 0.09, x + 0.09], [hi, hi], color="black", lw=1.3)
            if math.isfinite(cell.median):
                ax.plot(x, cell.median, marker="D", ms=6, mfc="white", mec="black", zorder=3)
                if cell.median_lower_bound:
                    ax.text(x - 0.12, cell.median, "≥", ha="right", va="center", fontsize=8)
            else:
                ax.text(x + 0.06, 0.97 * top, "median\nnot reached", ha="left", va="top",
                        fontsize=7, style="italic", color="0.3")
        if budgets:
            ax.axhline(max(budgets), color="0.4", lw=0.9, ls="--")
            ax.text(len(report.agents) - 0.5, max(budgets), f"budget {max(budgets):,}",
                    ha="right", va="bottom", fontsize=7, color="0.35")
        ax.set_xticks(range(len(report.agents)), labels, fontsize=8)
        ax.set_xlim(-0.6, len(report.agents) - 0.4)
        ax.set_ylim(0, top)
        ax.set_title(_env_header(report, env), fontsize=10)
        ax.set_ylabel("env steps to convergence")
        ax.grid(axis="y", alpha=0.3)
        ax.ticklabel_format(axis="y", style="plain")
        ax.yaxis.set_major_formatter(lambda v, _pos: f"{v:,.0f}")
    handles = [Patch(color="0.5", alpha=0.85, label="IQM over seeds"),
               Line2D([], [], color="black", lw=1.3, label="IQM 95 % bootstrap CI (▲: open-ended)"),
               Line2D([], [], marker="D", mfc="white", mec="black", ls="", label="median"),
               Patch(facecolor="white", edgecolor="0.5", hatch="//",
                     label="lower bound (censored seeds at budget)")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Interactions to convergence (k/K: seeds that reached the threshold)",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


VERDICT_COLORS = {NOT_RUN: "#d0d0d0", "no evaluation": "#d0d0d0", "safe": "#4caf50",
                  "uncertified": "#ffc107", "unsafe": "#e53935"}


def plot_safety(report: SurveyReport, path: str | Path) -> None:
    """Agents × envs coloured by verdict, each cell annotated with k/n, the bound and source."""
    plt = _pyplot()
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Patch

    na, ne = len(report.agents), len(report.envs)
    image = np.zeros((na, ne, 3))
    fig, ax = plt.subplots(figsize=(max(7.0, 2.3 * ne + 1.8), 0.95 * na + 1.9))
    for i, agent in enumerate(report.agents):
        for j, env in enumerate(report.envs):
            cell = report.safety.get((agent, env))
            if cell is None:
                verdict = NOT_RUN
                text = _missing_text(report.excluded_text(agent, env)).replace(" (", "\n(")
            elif cell.safety is None:
                verdict, text = "no evaluation", "no evaluation"
            else:
                s = cell.safety
                verdict = s.verdict
                text = (f"{s.verdict.capitalize()}\n{s.violations}/{s.episodes} violated\n"
                        f"P ≤ {s.bound:.3f}\n{cell.source.split(':')[0]}")
            image[i, j] = to_rgb(VERDICT_COLORS[verdict])
            ax.text(j, i, text, ha="center", va="center", fontsize=8,
                    color="0.35" if verdict in (NOT_RUN, "no evaluation") else "black")
    ax.imshow(image, aspect="auto")
    ax.set_xticks(range(ne), report.envs)
    ax.set_yticks(range(na), report.agents)
    ax.set_xticks(np.arange(-0.5, ne), minor=True)
    ax.set_yticks(np.arange(-0.5, na), minor=True)
    ax.grid(which="minor", color="white", lw=2)
    ax.tick_params(which="minor", length=0)
    ax.xaxis.tick_top()
    handles = [Patch(color=VERDICT_COLORS[v], label=v) for v in ("safe", "uncertified", "unsafe")]
    handles.append(Patch(color=VERDICT_COLORS[NOT_RUN], label="not run / no finished run"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=4,
              fontsize=8, frameon=False)
    ax.set_title(f"Safety at ε = {report.epsilon:g}: k/n summed over seeds\nP: the largest "
                 "of the seeds' one-sided 95 % Clopper–Pearson bounds on P(violation)",
                 fontsize=9, pad=22)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(report: SurveyReport, out: str | Path) -> list[Path]:
    """table1.md/.csv, table2.md/.csv, interactions.png and safety.png in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    notes = "\n" + notes_markdown(report)
    paths = [out / n for n in ("table1.md", "table1.csv", "table2.md", "table2.csv",
                               "interactions.png", "safety.png")]
    paths[0].write_text(table1_markdown(report) + notes)
    write_table1_csv(report, paths[1])
    paths[2].write_text(table2_markdown(report) + notes)
    write_table2_csv(report, paths[3])
    plot_interactions(report, paths[4])
    plot_safety(report, paths[5])
    return paths
