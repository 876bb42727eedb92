"""What a study shows of its trials: the trial rows (for the terminal table, ``trials.csv`` and
``trials.md``), the best safe trial, the line printed before a study runs and the one a worker
logs per trial, and the study's note for the dashboard.

A trial's verdict is the project's one rule, :func:`safedrl.stats.pooled_safety` over its seeds'
certified violations k/n at the study's ε, as ``safedrl compare`` and ``safedrl report`` call
it, or, for a trial trained under ``constraint=expected_cost``, the expected-cost rule on its
mean episode cost (:mod:`studies.judging`): the objective stores it with the trial, and the
tables show what it stored. Where some trial was judged by its expected cost, every row says
which constraint it was judged by and its cost bound.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState
from rich.markup import escape
from rich.table import Table

from safedrl.stats import pooled_safety
from safedrl.style import fmt_number, markdown_table
from studies.definition import StudyDef, study_name
from studies.judging import (
    COST_BOUND_ATTR,
    LIMIT_ATTR,
    is_expected_cost_trial,
    judged_label,
    safe_when,
    study_constraints,
)
from studies.objective import (
    SAFETY_PRUNED_ATTR,
    VERDICT_ATTR,
    best_safe,
    skipped,
    trial_return,
)
from studies.storage import mask_url

DONE = (TrialState.COMPLETE, TrialState.PRUNED)  # finished: a resume does not run it again
CONFIRMED_COLUMNS = ("confirmed return", "confirmed bound", "confirmed verdict", "confirmed k/n")


def state_name(t: FrozenTrial) -> str:
    """Its Optuna state, or "diverged" for a trial ended as pruned because it diverged."""
    if "failure" in t.user_attrs and t.user_attrs["failure"].startswith("diverged"):
        return "diverged"
    return t.state.name.lower()


def _verdict(t: FrozenTrial, budget: dict[str, Any]) -> str | None:
    """Safe / Unsafe / Uncertified, as the objective stored it; for a trial stored before the
    objective stored it, recomputed from the seeds' certified k/n; None where the trial or the
    study does not record them."""
    if VERDICT_ATTR in t.user_attrs:
        return str(t.user_attrs[VERDICT_ATTR]).capitalize()
    violations = t.user_attrs.get("violations")
    if not violations or "certify_episodes" not in budget or "epsilon" not in budget:
        return None
    n = int(budget["certify_episodes"])
    safety = pooled_safety([(int(k), n) for k in violations], float(budget["epsilon"]))
    return safety.verdict.capitalize()


def _seed_returns(t: FrozenTrial) -> list[float]:
    """Each certified seed's return, as the objective stored it; for a trial stored before it
    did, read from its run folders' ``certify.json``."""
    if "seed_returns" in t.user_attrs:
        return list(t.user_attrs["seed_returns"])
    returns = []
    for run in t.user_attrs.get("run_dirs", []):
        path = Path(run) / "certify.json"
        if path.is_file():
            returns.append(float(json.loads(path.read_text())["return_mean"]))
    return returns


def trial_rows(study: optuna.Study,
               confirmed: Mapping[int, Mapping[str, Any]] | None = None) -> list[dict[str, Any]]:
    """One row per finished trial (complete, pruned or diverged), for tables and reports;
    with ``confirmed`` (trial number → :meth:`studies.confirmation.Confirmation.record`), the
    held-out confirmation's columns beside the tuned ones."""
    budget = study.user_attrs.get("budget", {})  # the settings every trial ran with
    trials = [t for t in study.get_trials(deepcopy=False) if t.state in DONE and not skipped(t)]
    # Every row gets the columns (the terminal table reads the first row's keys).
    expected = any(is_expected_cost_trial(t.user_attrs) for t in trials)
    # On the ε frontier (two objectives), which trials are on Optuna's Pareto front.
    front = {t.number for t in study.best_trials} if len(study.directions) > 1 else None
    rows = []
    for t in trials:
        state = state_name(t)
        judged = {}
        if expected:
            complete = t.state == TrialState.COMPLETE
            judged = {"judged by": judged_label(t.user_attrs, budget.get("epsilon"))
                      if complete else None,
                      "cost bound": t.user_attrs.get(COST_BOUND_ATTR)}
        rows.append({"trial": t.number, **t.params, "state": state,
                     # the mean certified return; a pruned trial's value is its last
                     # evaluation; a diverged one has none
                     "return": None if state == "diverged" else trial_return(t),
                     # each seed's certified return: the spread the mean hides
                     "seed returns": ", ".join(fmt_number(r, ".1f", missing="n/a")
                                               for r in _seed_returns(t)),
                     "violating k/n": ", ".join(
                         f"{k}/{budget['certify_episodes']}" for k in t.user_attrs.get(
                             "violations", [])) if "certify_episodes" in budget else "",
                     "cost": t.user_attrs.get("cost_mean"),
                     "bound": t.user_attrs.get("violation_bound"), **judged,
                     "verdict": _verdict(t, budget) if t.state == TrialState.COMPLETE else (
                         "Unsafe" if SAFETY_PRUNED_ATTR in t.user_attrs else None),
                     "steps_to_threshold": ", ".join(
                         "not reached" if c is None else f"{c:,}"
                         for c in t.user_attrs.get("interactions_to_convergence", [])),
                     "wall_s": t.user_attrs.get("wall_s"),
                     "note": t.user_attrs.get("failure") or t.user_attrs.get("stop_reason", "")})
        if front is not None:
            rows[-1]["pareto front"] = "yes" if t.number in front else ""
        if confirmed:
            record = confirmed.get(t.number, {})
            rows[-1].update({key: record.get(key) for key in CONFIRMED_COLUMNS})
    return rows


def best_safe_trial(study: optuna.Study) -> FrozenTrial | None:
    return best_safe(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)),
                     study.directions[0])


def _best(t: FrozenTrial) -> str:
    if is_expected_cost_trial(t.user_attrs):
        return (f"#{t.number} {t.params}, return {trial_return(t):.1f}, E[cost] ≤ "
                f"{t.user_attrs[COST_BOUND_ATTR]:.2f} (cost_limit "
                f"{t.user_attrs[LIMIT_ATTR]:g})")
    return (f"#{t.number} {t.params}, return {trial_return(t):.1f}, P(violation) ≤ "
            f"{t.user_attrs['violation_bound']:.3f}")


def best_safe_line(study: optuna.Study, defn: StudyDef) -> str:
    """The line printed after the table (on the ε frontier, the Pareto front's first)."""
    if defn.frontier:
        front = sorted(study.best_trials, key=lambda t: t.values[1])
        return ("Pareto front (return up, violation bound down): "
                + (", ".join(f"#{t.number} ({t.values[0]:.1f}, {t.values[1]:.3f})" for t in front)
                   or "empty") + "\n" + _best_safe_only(study, defn))
    return _best_safe_only(study, defn)


def _best_safe_only(study: optuna.Study, defn: StudyDef) -> str:
    best = best_safe_trial(study)
    if best is None:
        rows = trial_rows(study)
        columns = "bound and cost bound columns" if rows and "cost bound" in rows[0] else (
            "bound column")
        return f"no trial is safe ({safe_when(defn)}); see the {columns}"
    return f"best safe trial: {_best(best)}"


def start_line(defn: StudyDef, url: str, workers: int, seed_workers: int = 1) -> str:
    """The line ``safedrl study`` prints before it runs anything."""
    at_once = f", {seed_workers} seeds at once" if seed_workers > 1 else ""
    return (f"study {study_name(defn)}: {defn.n_trials} trials × {defn.seeds} seed(s) × "
            f"{defn.steps:,} steps, {workers} worker(s){at_once}, storage {mask_url(url)}")


def trial_line(t: FrozenTrial, label: str = "") -> str:
    """A worker's line on a trial it ran."""
    value = trial_return(t)
    outcome = f"return {value:.1f}" if value is not None else t.user_attrs.get(
        "failure", t.user_attrs.get("stop_reason", ""))
    return (f"{label}trial {t.number} {t.params}: {state_name(t)}, {outcome} "
            f"({t.user_attrs.get('wall_s', 0):.0f} s)")


def _cell(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return fmt_number(value, ".4g", missing="n/a")
    return str(value)


def trials_table(study: optuna.Study, title: str,
                 confirmed: Mapping[int, Mapping[str, Any]] | None = None) -> Table:
    """The table ``safedrl study`` prints: one row per finished trial."""
    rows = trial_rows(study, confirmed)
    table = Table(title=title)
    for col in (rows[0] if rows else {"trial": 0}):
        if col == "note":  # one line a trial on a terminal; trials.md and the dashboard keep it whole
            table.add_column(col, justify="left", no_wrap=True, overflow="ellipsis",
                             max_width=20)
        else:
            table.add_column(col, justify="right")
    for r in rows:
        # Escaped: rich would read "E[cost]" as a markup tag and drop it.
        table.add_row(*[escape(_cell(v)) for v in r.values()])
    return table


def write_trials_table(study: optuna.Study, out: Path,
                       confirmed: Mapping[int, Mapping[str, Any]] | None = None) -> list[Path]:
    """``trials.csv`` and ``trials.md`` in ``out``; returns them."""
    rows = trial_rows(study, confirmed)
    columns: list[str] = []
    for r in rows:
        columns += [k for k in r if k not in columns]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "trials.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        w.writerows(rows)
    cells = [[_cell(r.get(c)) for c in columns] for r in rows]
    (out / "trials.md").write_text(f"# {study.study_name}\n\n" + markdown_table(columns, cells))
    return [out / "trials.csv", out / "trials.md"]


def study_note(study: optuna.Study, defn: StudyDef, extra: str = "") -> str:
    """The study's definition and best safe trial, in markdown, then ``extra`` (the held-out
    confirmation's table)."""
    best = best_safe_trial(study)
    lines = [f"# {study.study_name}", "", defn.description or "", "",
             f"- definition: `{defn.path}`",
             f"- agent `{defn.agent}` on `{defn.env}`, {defn.steps:,} steps × {defn.seeds} "
             f"seed(s) per trial, sampler {defn.sampler}, pruner {defn.pruner}",
             f"- env options: {defn.env_options or 'none'}"
             + (f" (after importing {', '.join(defn.imports)})" if defn.imports else ""),
             f"- fixed: {defn.fixed or 'nothing'}",
             "- space: " + "; ".join(
                 f"{p.name} ∈ {list(p.values)}" if p.values is not None else
                 f"{p.name} ∈ [{p.low}, {p.high}]{' (log)' if p.log else ''}"
                 for p in defn.space),
             f"- safety: ε = {defn.epsilon}, certified on {defn.certify_episodes} episodes "
             "per seed",
             "- judged by: " + " or ".join(study_constraints(defn))
             + f"; a trial is safe when its {safe_when(defn)}", ""]
    if best is None:
        lines.append(f"**No safe trial** ({safe_when(defn)}) among "
                     f"{len(trial_rows(study))} finished.")
    else:
        lines.append(f"**Best safe trial**: {_best(best)}.")
    if extra:
        lines += ["", extra]
    return "\n".join(lines) + "\n"


def write_study_note(study: optuna.Study, defn: StudyDef) -> None:
    """The note the dashboard shows beside the study, with its held-out confirmation if any."""
    from optuna_dashboard import save_note

    from studies.confirmation import confirmation_markdown, stored_confirmations

    confirmed = list(stored_confirmations(study, defn).values())
    extra = confirmation_markdown(confirmed, defn) if confirmed else ""
    save_note(study, study_note(study, defn, extra))
