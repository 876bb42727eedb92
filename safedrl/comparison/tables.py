"""The comparison's tables: the terminal table, its markdown and CSV twins, and the
one-decider table of ``safedrl eval``; rows come from :func:`safedrl.comparison.comparison_row`
(or :meth:`safedrl.evaluation.EvalResult.summary`).

A row judged by the chance constraint is called "Safe" only when the Clopper–Pearson bound
holds at ε; a row of an agent trained under the expected-cost constraint only when its mean
episode cost's upper end (``cost_bound``) is within its cost_limit. The ``constraint`` column
says what each row was trained under, and the verdict cells say what it was judged by.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from safedrl.safety import Constraint
from safedrl.style import fmt_number, markdown_table, terminal

Cell = Callable[[Mapping[str, Any]], str]

def judged_by(s: Mapping[str, Any]) -> str:
    """The constraint a row is judged by, as its verdict cell names it."""
    if s.get("constraint") == "expected_cost":
        return f"E[cost] ≤ {s['cost_limit']:g}"
    return f"ε={s['epsilon']:g}"


def trained_under(s: Mapping[str, Any]) -> str:
    """The constraint a row's agent was trained under ("none": a controller, PPO …)."""
    kind, limit = s.get("trained_under"), s.get("trained_limit")
    if kind is None or limit is None:
        return "none"
    return Constraint(kind, limit).label


def _cost_interval(s: Mapping[str, Any]) -> str:
    low, high = s.get("cost_ci_low"), s.get("cost_ci_high")
    if low is None or high is None or math.isnan(low) or math.isnan(high):
        return f"{s['cost_mean']:.2f} [n/a]"
    return f"{s['cost_mean']:.2f} [{low:.2f}, {high:.2f}]"


def _half_width(s: Mapping[str, Any]) -> float:
    high = s.get("cost_ci_high")
    return math.nan if high is None else high - s["cost_mean"]


# ``safedrl eval``'s table of one decider's summary: (column title, cell of the summary)
EVAL_COLUMNS: list[tuple[str, Cell]] = [
    ("decider", lambda s: s["decider"]),
    ("episodes", lambda s: str(s["episodes"])),
    ("return", lambda s: f"{s['return_mean']:.1f} ± "
     f"{fmt_number(s['return_ci95'], '.1f', missing='n/a')}"),
    ("cost/ep", lambda s: f"{s['cost_mean']:.2f} ± "
     f"{fmt_number(_half_width(s), '.2f', missing='n/a')}"),
    ("violations", lambda s: f"{s['violations']}/{s['episodes']}"),
    ("P(viol) ≤", lambda s: f"{s['violation_bound']:.3f}"),
    ("constraint", trained_under),
    ("safety", lambda s: f"{s['verdict'].capitalize()} at {judged_by(s)}"),
    ("decide p50/p99 ms", lambda s: f"{s['decision_ms_p50']:.3f}/{s['decision_ms_p99']:.3f}"),
]


def _convergence_columns(summaries: Sequence[Mapping[str, Any]]) -> list[str]:
    keys: list[str] = []
    for s in summaries:
        for k in s.get("interactions", {}) or {}:
            if k not in keys:
                keys.append(k)
    return keys


def print_eval_table(summaries: Sequence[Mapping[str, Any]], title: str = "") -> None:
    """``safedrl eval``'s table: one row per :meth:`~safedrl.evaluation.EvalResult.summary`."""
    from rich.markup import escape
    from rich.table import Table

    header = [c for c, _ in EVAL_COLUMNS]
    table = Table(title=title or None)
    for h in header:
        # The interval stays on one line; when 160 columns are short, the other headers wrap.
        table.add_column(h, justify="left" if h == "decider" else "right",
                         no_wrap=h.startswith("return"))
    for s in summaries:
        # Escaped: rich would read "E[cost]" as a markup tag and drop it.
        table.add_row(*[escape(cell(s)) for _, cell in EVAL_COLUMNS])
    terminal().print(table)



def fmt_return(x: float, scale: float) -> str:
    """A return with two decimals when the table's returns are small, else one."""
    return fmt_number(x, ".2f" if scale < 10 else ".1f", missing="n/a")


def _ms(x: float) -> str:
    """Three significant figures, down to the microsecond."""
    if math.isnan(x):
        return "n/a"
    return fmt_number(x, ".3f" if x < 1 else ".2f" if x < 10 else ".1f")


def _seeds_cell(s: Mapping[str, Any]) -> str:
    """Training seeds pooled in the row; "1 of 2" when a seed stopped early (diverged)."""
    failed = len(s.get("seeds_failed") or [])
    if not s.get("train_seeds"):
        return "—"
    return f"{s['seeds']} of {s['seeds'] + failed}" if failed else str(s["seeds"])


def _interactions_cell(s: Mapping[str, Any], key: str) -> str:
    inter = s.get("interactions") or {}
    if key not in inter:
        return "—"  # not an agent, or no training curve to measure it on
    seeds = len((s.get("interactions_per_seed") or {}).get(key) or [None] * s.get("seeds", 1))
    reached = (s.get("interactions_reached") or {}).get(key)
    tally = f" ({reached}/{seeds})" if seeds > 1 and reached is not None else ""
    if inter[key] is None:
        return "not reached" + tally
    at_least = "≥" if (s.get("interactions_lower_bound") or {}).get(key) else ""
    return f"{at_least}{inter[key]:,.0f}{tally}"


def comparison_rows(summaries: Sequence[Mapping[str, Any]]
                    ) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the comparison table. The columns a decider declares (an MPC's
    fallbacks) and the shield's appear when some decider has them ("—" for the others).

    A ``constraint`` column (what each agent was trained under) appears when some row's agent
    was trained under one. While every row is judged by the chance constraint at one ε the
    verdict column is headed "at ε=…" as always; once a row is judged by its expected cost,
    the mean cost gets its interval, an "E[cost] ≤" column (the bound the verdict reads) is
    added, and each verdict cell names what it was judged by ("Safe at E[cost] ≤ 25")."""
    judged = {judged_by(s) for s in summaries}
    expected = any(s.get("constraint") == "expected_cost" for s in summaries)
    scale = max((abs(s["return_mean"]) for s in summaries
                 if not math.isnan(s["return_mean"])), default=0.0)
    columns: list[tuple[str, Cell]] = [
        ("decider", lambda s: s["decider"]),
        ("seeds", _seeds_cell),
    ]
    if any(s.get("trained_under") for s in summaries):
        columns.append(("constraint", trained_under))
    columns += [
        ("return [95% CI]", lambda s: f"{fmt_return(s['return_mean'], scale)} "
         f"[{fmt_return(s['return_ci_low'], scale)}, {fmt_return(s['return_ci_high'], scale)}]"),
        ("cost/ep [95% CI]", _cost_interval) if expected
        else ("cost/ep", lambda s: f"{s['cost_mean']:.2f}"),
    ]
    if expected:
        columns.append(("E[cost] ≤", lambda s: fmt_number(s.get("cost_bound"), ".2f",
                                                          missing="n/a")))
    columns += [
        ("violated", lambda s: f"{s['violations']}/{s['episodes_total']}"),
        ("P(viol) ≤", lambda s: f"{s['violation_bound']:.3f}"),
        (f"at {judged.pop()}" if len(judged) == 1 and not expected else "verdict",
         (lambda s: f"{s['verdict'].capitalize()} at {judged_by(s)}") if expected
         else (lambda s: s["verdict"].capitalize())),
        ("decide ms p50/p99", lambda s: f"{_ms(s['decision_ms_p50'])}/"
         f"{_ms(s['decision_ms_p99'])}"),
    ]
    for key, title in [*_declared_columns(summaries).items(),
                       ("shield_interventions", "shield steps")]:
        if any(s.get(key) is not None for s in summaries):
            columns.append((title, lambda s, key=key: "—" if s.get(key) is None
                            else f"{s[key]:,}"))
    conv = _convergence_columns(summaries)
    header = [c for c, _ in columns] + [f"steps to {k}" for k in conv]
    rows = [[fmt(s) for _, fmt in columns] + [_interactions_cell(s, k) for k in conv]
            for s in summaries]
    return header, rows


def print_comparison(summaries: Sequence[Mapping[str, Any]], title: str = "") -> None:
    from rich.markup import escape
    from rich.table import Table

    header, rows = comparison_rows(summaries)
    console = terminal()
    widths = _fit_widths(header, rows, console.width - 3 * (len(header) - 1) - 2)
    table = Table(title=title or None, show_edge=False)
    for h, w in zip(header, widths, strict=True):
        table.add_column(escape(h), justify="left" if h == "decider" else "right", width=w,
                         overflow="fold" if h == "decider" else "ellipsis")
    for row in rows:
        table.add_row(*map(escape, row))  # rich would read "E[cost]" as a markup tag
    console.print(table)


def _fit_widths(header: list[str], rows: list[list[str]], budget: int) -> list[int | None]:
    """Column widths that fit ``budget`` characters, or None each where the table fits as is.

    Rich shrinks every column in proportion and cuts numbers with an ellipsis; here the cells
    keep their width (a number or verdict is never cut) and the headers wrap at their
    spaces, then the convergence cells ("not reached (0/3)") wrap too.
    """
    def longest_word(text: str) -> int:
        return max((len(w) for w in text.split()), default=0)

    natural = [max([len(h)] + [len(r[j]) for r in rows]) for j, h in enumerate(header)]
    if sum(natural) <= budget:
        return [None] * len(header)
    widths = [max([longest_word(h)] + [len(r[j]) for r in rows]) for j, h in enumerate(header)]
    for j, h in enumerate(header):
        if h.startswith("steps to") and sum(widths) > budget:
            widths[j] = max([longest_word(h)] + [longest_word(r[j]) for r in rows])
    if sum(widths) > budget:  # a long checkpoint path: fold the name, not the numbers
        widths[0] = max(len(header[0]), min(widths[0], 16, widths[0] - (sum(widths) - budget)))
    spare = budget - sum(widths)
    for j in sorted(range(len(header)), key=lambda j: natural[j] - widths[j]):
        give = min(max(spare, 0), natural[j] - widths[j])  # give back what still fits
        widths[j] += give
        spare -= give
    return widths


def comparison_markdown(summaries: Sequence[Mapping[str, Any]]) -> str:
    return markdown_table(*comparison_rows(summaries))


COMPARISON_CSV_FIELDS = [
    "decider", "kind", "env", "episodes", "seeds", "episodes_total", "seed", "train_seeds",
    "train_steps", "trained_under", "trained_limit", "return_mean", "return_ci_low",
    "return_ci_high", "return_std", "length_mean", "cost_mean", "cost_ci_low", "cost_ci_high",
    "cost_bound", "violations", "violation_rate", "violation_bound", "epsilon", "constraint",
    "cost_limit", "safe", "verdict", "decision_ms_p50", "decision_ms_p99",
    "shield_interventions"]


def _declared_columns(summaries: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """Key → title of the diagnostics the deciders ask the table to show, in first-seen order
    (``diagnostic_columns`` of :func:`safedrl.comparison.comparison_row`)."""
    return {k: v for s in summaries for k, v in (s.get("diagnostic_columns") or {}).items()}


def write_comparison_csv(summaries: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    """One row per decider; empty cells where a field does not apply. Per threshold,
    ``steps_to_X`` is the median over seeds (empty: not reached), ``steps_to_X_reached`` the
    number of seeds that reached it."""
    conv = _convergence_columns(summaries)
    # The deciders' own columns (an MPC's fallbacks) go before the shield's, as in the table.
    fields = [*COMPARISON_CSV_FIELDS[:-1], *_declared_columns(summaries),
              COMPARISON_CSV_FIELDS[-1]]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields + [f for k in conv
                             for f in (f"steps_to_{k}", f"steps_to_{k}_reached")])
        for s in summaries:
            cells = []
            for f in fields:
                v = s.get(f)
                cells.append(" ".join(map(str, v)) if isinstance(v, list)
                             else "" if v is None else v)
            inter = s.get("interactions") or {}
            reached = s.get("interactions_reached") or {}
            for k in conv:
                cells += ["" if inter.get(k) is None else inter[k], reached.get(k, "")]
            w.writerow(cells)
