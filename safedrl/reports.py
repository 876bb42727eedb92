"""Tables and plots: reward and cost side by side, always with the violation bound.

A result is called "Safe" only when the Clopper–Pearson bound holds at ε.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# (column title, formatter of one summary dict)
COLUMNS: list[tuple[str, Any]] = [
    ("decider", lambda s: s["decider"]),
    ("episodes", lambda s: str(s["episodes"])),
    ("return", lambda s: f"{s['return_mean']:.1f} ± {_num(s['return_ci95'], '.1f')}"),
    ("cost/ep", lambda s: f"{s['cost_mean']:.2f}"),
    ("violations", lambda s: f"{s['violations']}/{s['episodes']}"),
    ("P(viol) ≤", lambda s: f"{s['violation_bound']:.3f}"),
    ("safety", lambda s: f"{s['verdict'].capitalize()} at ε={s['epsilon']:g}"),
    ("decide p50/p99 ms", lambda s: f"{s['decision_ms_p50']:.3f}/{s['decision_ms_p99']:.3f}"),
]


def _num(x: Any, fmt: str) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return format(x, fmt)


def _convergence_columns(summaries: Sequence[Mapping[str, Any]]) -> list[str]:
    keys: list[str] = []
    for s in summaries:
        for k in s.get("interactions", {}) or {}:
            if k not in keys:
                keys.append(k)
    return keys


def table_rows(summaries: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and formatted rows of the comparison table."""
    conv = _convergence_columns(summaries)
    header = [c for c, _ in COLUMNS] + [f"steps to {k}" for k in conv]
    rows = []
    for s in summaries:
        row = [fmt(s) for _, fmt in COLUMNS]
        inter = s.get("interactions") or {}
        for k in conv:
            if k not in inter:
                row.append("—")  # not an agent, or not measured
            else:
                row.append("not reached" if inter[k] is None else f"{inter[k]:,}")
        rows.append(row)
    return header, rows


def terminal():
    """A rich console on stdout; files and pipes get whole tables, unwrapped."""
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=160)


def print_table(summaries: Sequence[Mapping[str, Any]], title: str = "") -> None:
    from rich.table import Table

    header, rows = table_rows(summaries)
    table = Table(title=title or None)
    for h in header:
        table.add_column(h, justify="left" if h == "decider" else "right")
    for row in rows:
        table.add_row(*row)
    terminal().print(table)


def markdown_table(summaries: Sequence[Mapping[str, Any]]) -> str:
    header, rows = table_rows(summaries)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["decider", "env", "episodes", "seed", "return_mean", "return_ci95", "return_std",
              "length_mean", "cost_mean", "violations", "violation_rate", "violation_bound",
              "epsilon", "safe", "decision_ms_p50", "decision_ms_p99", "train_steps"]


def write_csv(summaries: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    conv = _convergence_columns(summaries)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS + [f"steps_to_{k}" for k in conv])
        for s in summaries:
            inter = s.get("interactions") or {}
            w.writerow([s.get(f, "") for f in CSV_FIELDS]
                       + ["" if inter.get(k) is None else inter[k] for k in conv])


def plot_learning_curves(curves: Mapping[str, Sequence[Mapping[str, float]]], path: str | Path,
                         title: str = "", threshold: float | None = None,
                         levels: Mapping[str, float] | None = None,
                         bound_levels: Mapping[str, float] | None = None) -> None:
    """Evaluation return against env steps for each agent (top) and the violation bound
    (bottom); controllers, which do not learn, are horizontal lines at their level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
    for name, rows in curves.items():
        steps = [r["step"] for r in rows]
        ax_r.plot(steps, [r["return_mean"] for r in rows], marker="o", ms=3, label=name)
        ax_c.plot(steps, [r["violation_bound"] for r in rows], marker="o", ms=3, label=name)
    styles = ["--", ":", "-."]
    for i, (name, level) in enumerate((levels or {}).items()):
        ax_r.axhline(level, ls=styles[i % 3], color=f"C{len(curves) + i}", label=f"{name}")
    for i, (name, level) in enumerate((bound_levels or {}).items()):
        ax_c.axhline(level, ls=styles[i % 3], color=f"C{len(curves) + i}", label=f"{name}")
    if threshold is not None:
        ax_r.axhline(threshold, color="grey", lw=0.8, label=f"threshold {threshold:g}")
    ax_r.set_ylabel("evaluation return")
    ax_r.legend(loc="best", fontsize=8)
    ax_r.grid(alpha=0.3)
    ax_c.axhline(0.05, color="red", lw=0.8, ls="--", label="ε = 0.05")
    ax_c.set_ylabel("P(violation) bound")
    ax_c.set_xlabel("env steps")
    ax_c.set_ylim(0, 1.02)
    ax_c.grid(alpha=0.3)
    ax_c.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
