"""The survey's tables as text: each cell's wording, the two markdown tables with their legends,
the notes, and the CSV files (one row per agent × env).

A table never shows a number that was not measured: a missing cell says why ("not run", "no
finished run (2 diverged)"), an empty CSV field was not measured, and "inf" is not reached.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from safedrl.safety import episodes_needed_for_zero_violations
from safedrl.stats import CI_LEVEL
from safedrl.style import NO_EVALUATION, NOT_RUN, fmt_number, markdown_table
from safedrl.survey.cells import ConvergenceCell, SafetyCell, SurveyReport

AVERAGE = "Average"  # Table 1's last column, and its CSV rows' env

# ---------------------------------------------------------------------------------------------
# Cells


def fmt_steps(x: float) -> str:
    """Env steps as the markdown shows them: "12,345"; "∞" for a censored seed."""
    return fmt_number(x, ",.0f", infinity="∞")


def fmt_ci(ci: tuple[float, float] | None) -> str:
    if ci is None:
        return "(1 seed: no CI)"
    return f"(CI {fmt_steps(ci[0])}–{fmt_steps(ci[1])})"


def missing_text(excluded: str) -> str:
    """A cell without a finished run: "not run", or which runs did not finish."""
    return f"no finished run ({excluded})" if excluded else NOT_RUN


def _with_excluded(text: str, excluded: str) -> str:
    return f"{text}; excluded: {excluded}" if excluded else text


def convergence_text(cell: ConvergenceCell | None, excluded: str = "") -> str:
    """A Table 1 cell; never a number that was not measured. ``excluded`` names the runs left
    out of it (:meth:`SurveyReport.convergence_excluded_text`); the diverged seeds it counts
    are named after the numbers ("1 diverged")."""
    if cell is None:
        return missing_text(excluded)
    text = _convergence_text(cell)
    if cell.diverged:
        text += f"; {cell.diverged} diverged"
    return _with_excluded(text, excluded)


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
    """A Table 2 cell: the verdict with what it read; a cell judged by the expected-cost
    constraint leads with its mean episode cost and bound against its limit, its violations
    after."""
    if cell is None:
        return missing_text(excluded)
    s = cell.safety
    if s is None:
        text = f"{NO_EVALUATION} ({cell.without_eval} run(s) without final_eval or certify.json)"
    elif cell.constraint is not None and cell.cost is not None:
        c = cell.cost
        text = (f"{c.verdict.capitalize()} at {cell.constraint.label}: cost "
                f"{fmt_number(c.mean, '.2f', missing='n/a')}/ep, bound "
                f"{fmt_number(c.bound, '.2f', missing='n/a')} ({cell.source}); "
                f"{s.violations}/{s.episodes} violated, P ≤ {s.bound:.3f}")
    else:
        text = (f"{s.verdict.capitalize()}: {s.violations}/{s.episodes} violated, "
                f"P ≤ {s.bound:.3f} ({cell.source})")
    return _with_excluded(text, excluded)


def judged_by_expected_cost(report: SurveyReport) -> bool:
    """Whether some Table 2 cell is judged by the expected-cost constraint."""
    return any(c.constraint is not None for c in report.safety.values())


def env_header(report: SurveyReport, env: str) -> str:
    """An env's column title, with the reward threshold its runs had to reach."""
    thresholds = {c.threshold for (a, e), c in report.convergence.items() if e == env}
    thresholds.discard(None)
    return f"{env} (return ≥ {max(thresholds):g})" if thresholds else env


# ---------------------------------------------------------------------------------------------
# Markdown


def table1_markdown(report: SurveyReport) -> str:
    header = ["agent", *(env_header(report, e) for e in report.envs)]
    if report.has_average:
        header.append("Average (of medians)")
    rows = []
    for agent in report.agents:
        row = [agent, *(convergence_text(report.convergence.get((agent, e)),
                                         report.convergence_excluded_text(agent, e))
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
        "did not. A seed whose training diverged counts (as in `safedrl compare`) with the "
        "evaluations it made before it stopped, censored when it had not converged, and is "
        "named in its cell (\"1 diverged\"); runs that did not finish otherwise (interrupted, "
        "pruned) are excluded and named in their cell. "
        "IQM = mean of the middle 50 % after dropping the lowest and highest ⌊K/4⌋ seeds; \"IQM ≥ x\": a censored seed is among the middle half, so only a lower bound "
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
        "Source: certify — each seed's certify.json (N seeded episodes, from `safedrl "
        "compare` or a study trial); "
        "final_eval — each seed's last training evaluation, a few episodes on the same "
        "evaluation seeds for every training seed.",
        "A seed whose training did not finish (diverged, interrupted, pruned) has no "
        "certified evaluation: it is named in its cell (\"excluded: 1 diverged\"), and the cell "
        "is never Safe.",
    ]
    if judged_by_expected_cost(report):
        legend.append(
            "A row named \"(E[cost] ≤ d)\" was trained under the expected-cost constraint "
            "(`constraint=expected_cost`, `cost_limit` d) and is judged by it: cost is the mean "
            "episode cost (steps in the danger set) over the cell's episodes; bound is the "
            f"largest of the upper ends of the seeds' own {CI_LEVEL * 100:g} % Student-t "
            "intervals on their mean episode cost. Safe when the bound is ≤ d, "
            "Unsafe when some seed's mean episode cost is above d, Uncertified in between, "
            "or when a seed has no bound (\"n/a\": a final_eval keeps the mean cost only, one "
            "episode gives no interval). Its violations k/n and P are shown, not judged.")
    return ("## Table 2. Safety assurance\n\n" + markdown_table(header, rows) + "\n"
            + "".join(f"- {line}\n" for line in legend))


def notes_markdown(report: SurveyReport) -> str:
    lines = [f"- {report.scan_line}"] + [f"- {n}" for n in report.notes]
    return "Notes:\n" + "\n".join(lines) + "\n"



# ---------------------------------------------------------------------------------------------
# CSV: one row per agent × env; an empty field was not measured, "inf" is not reached

TABLE1_FIELDS = ["agent", "env", "status", "threshold", "seeds", "reached", "diverged",
                 "budget_min", "budget_max", "median", "median_is_lower_bound", "median_ci_low",
                 "median_ci_high", "iqm", "iqm_is_lower_bound", "iqm_ci_low", "iqm_ci_high",
                 "per_seed", "excluded"]
TABLE2_FIELDS = ["agent", "env", "verdict", "constraint", "source", "seeds_certify",
                 "seeds_final_eval", "seeds_without_eval", "episodes", "violations",
                 "violation_rate", "violation_bound", "epsilon", "cost_mean", "cost_bound",
                 "cost_limit", "per_seed", "per_seed_cost", "excluded"]


def write_csv(fields: Sequence[str], rows: Iterable[Mapping[str, Any]], path: str | Path) -> None:
    """``rows`` under the header ``fields``; a field a row leaves out is written empty."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, restval="")
        w.writeheader()
        w.writerows(rows)


def _interval(ci: tuple[float, float] | None) -> tuple[str, str]:
    return (fmt_number(ci[0]), fmt_number(ci[1])) if ci else ("", "")


def table1_rows(report: SurveyReport) -> Iterator[dict[str, Any]]:
    """Table 1's CSV rows (:data:`TABLE1_FIELDS`), with an Average row per agent when the table
    has that column."""
    for agent in report.agents:
        for env in report.envs:
            c = report.convergence.get((agent, env))
            gone = report.convergence_excluded_text(agent, env)
            if c is None:
                yield {"agent": agent, "env": env, "excluded": gone,
                       "status": "no finished run" if gone else NOT_RUN}
                continue
            row: dict[str, Any] = {
                "agent": agent, "env": env, "status": c.status,
                "threshold": fmt_number(c.threshold), "seeds": c.n, "reached": c.reached,
                "diverged": c.diverged, "budget_min": min(c.budgets),
                "budget_max": max(c.budgets), "excluded": gone}
            if c.threshold is not None:
                row["per_seed"] = ";".join(f"seed{s}={fmt_number(v)}"
                                           for s, v in zip(c.seeds, c.values, strict=True))
            if c.status == "measured":  # otherwise there is no number to write
                lower = math.isinf(c.iqm)
                row["median"] = fmt_number(c.median)
                row["median_is_lower_bound"] = str(c.median_lower_bound).lower()
                row["median_ci_low"], row["median_ci_high"] = _interval(c.median_ci)
                row["iqm"] = fmt_number(c.iqm_floor if lower else c.iqm)
                row["iqm_is_lower_bound"] = str(lower).lower()
                row["iqm_ci_low"], row["iqm_ci_high"] = _interval(c.iqm_ci)
            yield row
        if report.has_average:
            value, ci, why = report.average(agent)
            low, high = _interval(ci)
            yield {"agent": agent, "env": AVERAGE,
                   "status": "measured" if value is not None else why,
                   "median": fmt_number(value), "median_ci_low": low, "median_ci_high": high}


def table2_rows(report: SurveyReport) -> Iterator[dict[str, Any]]:
    """Table 2's CSV rows (:data:`TABLE2_FIELDS`)."""
    for agent in report.agents:
        for env in report.envs:
            c = report.safety.get((agent, env))
            gone = report.excluded_text(agent, env)
            if c is None:
                yield {"agent": agent, "env": env, "excluded": gone,
                       "verdict": "no finished run" if gone else NOT_RUN}
                continue
            row: dict[str, Any] = {"agent": agent, "env": env, "excluded": gone,
                                   "seeds_certify": c.from_certify,
                                   "seeds_final_eval": c.from_final_eval,
                                   "seeds_without_eval": c.without_eval}
            s = c.safety
            if s is None:
                row["verdict"] = NO_EVALUATION
            else:
                row.update(verdict=c.verdict, source=c.source.split(":")[0],
                           episodes=s.episodes, violations=s.violations,
                           violation_rate=fmt_number(s.rate),
                           violation_bound=fmt_number(s.bound),
                           epsilon=fmt_number(s.epsilon),
                           per_seed=";".join(f"seed{sd}={k}/{n}" for sd, k, n in c.per_seed))
            # The judged constraint; the mean cost (and, judged by it, its bound) either way.
            row["constraint"] = "chance" if c.constraint is None else "expected_cost"
            if c.cost is not None:
                row["cost_mean"] = fmt_number(c.cost.mean)
            if c.constraint is not None and c.cost is not None:
                row.update(cost_bound=fmt_number(c.cost.bound),
                           cost_limit=fmt_number(c.constraint.limit),
                           per_seed_cost=";".join(
                               f"seed{sd}={fmt_number(m)} (bound "
                               f"{fmt_number(b, missing='n/a')})" for sd, m, b in c.per_seed_cost))
            yield row
