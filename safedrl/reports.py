"""Tables and plots: reward and cost side by side, always with the violation bound.

A result is called "Safe" only when the Clopper–Pearson bound holds at ε.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def json_ready(value: Any) -> Any:
    """``value`` with NaN and ±inf as None (JSON has no such numbers: ``json.dumps`` would
    write a bare NaN that JSON readers reject), numpy scalars as Python ones, tuples as
    lists."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, Mapping):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def to_json(value: Any, indent: int | None = None) -> str:
    """Strict JSON text of ``value``: every JSON file and ``--json`` line goes through here."""
    return json.dumps(json_ready(value), indent=indent, allow_nan=False)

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
        # The interval stays on one line; when 160 columns are short, the headers and the
        # convergence cells ("not reached (0/3)") wrap instead.
        table.add_column(h, justify="left" if h == "decider" else "right",
                         no_wrap=h.startswith("return"))
    for row in rows:
        table.add_row(*row)
    terminal().print(table)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A markdown table; a "|" inside a cell is escaped so it cannot split the cell."""
    esc = [[c.replace("|", "\\|") for c in row] for row in [header, *rows]]
    lines = ["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in esc[1:]]
    return "\n".join(lines) + "\n"


# --- the comparison of several deciders (``safedrl compare``): rows from comparison.pool ---

def _ret(x: float, scale: float) -> str:
    return _num(x, ".2f" if scale < 10 else ".1f")


def _ms(x: float) -> str:
    """Three significant figures, down to the microsecond."""
    if math.isnan(x):
        return "n/a"
    return f"{x:.3f}" if x < 1 else f"{x:.2f}" if x < 10 else f"{x:.1f}"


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
    """Header and rows of the comparison table. The MPC-fallback and shield columns appear
    when some decider has them ("—" for the others)."""
    eps = {s["epsilon"] for s in summaries}
    scale = max((abs(s["return_mean"]) for s in summaries
                 if not math.isnan(s["return_mean"])), default=0.0)
    columns: list[tuple[str, Any]] = [
        ("decider", lambda s: s["decider"]),
        ("seeds", _seeds_cell),
        ("return [95% CI]", lambda s: f"{_ret(s['return_mean'], scale)} "
         f"[{_ret(s['return_ci_low'], scale)}, {_ret(s['return_ci_high'], scale)}]"),
        ("cost/ep", lambda s: f"{s['cost_mean']:.2f}"),
        ("violated", lambda s: f"{s['violations']}/{s['episodes_total']}"),
        ("P(viol) ≤", lambda s: f"{s['violation_bound']:.3f}"),
        (f"at ε={eps.pop():g}" if len(eps) == 1 else "verdict",
         lambda s: s["verdict"].capitalize()),
        ("decide ms p50/p99", lambda s: f"{_ms(s['decision_ms_p50'])}/"
         f"{_ms(s['decision_ms_p99'])}"),
    ]
    for key, title in (("mpc_fallbacks", "MPC fallbacks"), ("shield_interventions",
                                                            "shield steps")):
        if any(s.get(key) is not None for s in summaries):
            columns.append((title, lambda s, key=key: "—" if s.get(key) is None
                            else f"{s[key]:,}"))
    conv = _convergence_columns(summaries)
    header = [c for c, _ in columns] + [f"steps to {k}" for k in conv]
    rows = [[fmt(s) for _, fmt in columns] + [_interactions_cell(s, k) for k in conv]
            for s in summaries]
    return header, rows


def print_comparison(summaries: Sequence[Mapping[str, Any]], title: str = "") -> None:
    from rich.table import Table

    header, rows = comparison_rows(summaries)
    console = terminal()
    widths = _fit_widths(header, rows, console.width - 3 * (len(header) - 1) - 2)
    table = Table(title=title or None, show_edge=False)
    for h, w in zip(header, widths, strict=True):
        table.add_column(h, justify="left" if h == "decider" else "right", width=w,
                         overflow="fold" if h == "decider" else "ellipsis")
    for row in rows:
        table.add_row(*row)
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
    "train_steps", "return_mean", "return_ci_low", "return_ci_high", "return_std",
    "length_mean", "cost_mean", "violations", "violation_rate", "violation_bound", "epsilon",
    "safe", "verdict", "decision_ms_p50", "decision_ms_p99", "mpc_fallbacks",
    "shield_interventions"]


def write_comparison_csv(summaries: Sequence[Mapping[str, Any]], path: str | Path) -> None:
    """One row per decider; empty cells where a field does not apply. Per threshold,
    ``steps_to_X`` is the median over seeds (empty: not reached), ``steps_to_X_reached`` the
    number of seeds that reached it."""
    conv = _convergence_columns(summaries)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COMPARISON_CSV_FIELDS + [f for k in conv
                                            for f in (f"steps_to_{k}", f"steps_to_{k}_reached")])
        for s in summaries:
            cells = []
            for f in COMPARISON_CSV_FIELDS:
                v = s.get(f)
                cells.append(" ".join(map(str, v)) if isinstance(v, list)
                             else "" if v is None else v)
            inter = s.get("interactions") or {}
            reached = s.get("interactions_reached") or {}
            for k in conv:
                cells += ["" if inter.get(k) is None else inter[k], reached.get(k, "")]
            w.writerow(cells)


_VERDICT_COLOURS = {"safe": "tab:green", "unsafe": "tab:red", "uncertified": "tab:orange"}


def plot_comparison(summaries: Sequence[Mapping[str, Any]], path: str | Path,
                    title: str = "") -> None:
    """Return with its 95 % interval per decider (left; one dot per training seed) next to the
    bound on P(violation) with the ε line (right; the bar's colour is the verdict)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    names = [s["decider"] for s in summaries]
    scale = max((abs(s["return_mean"]) for s in summaries), default=0.0)
    labels = [f"{s['decider']}\n{s['seeds']}×{s['episodes']} ep." if s.get("train_seeds")
              and s["seeds"] > 1 else f"{s['decider']}\n{s['episodes']} ep."
              for s in summaries]
    rotation = 20 if len(names) > 4 else 0
    x = list(range(len(names)))
    fig, (ax_r, ax_b) = plt.subplots(1, 2, figsize=(max(9.0, 2.2 + 2.0 * len(names)), 4.2))
    for i, s in enumerate(summaries):
        mean, lo, hi = s["return_mean"], s["return_ci_low"], s["return_ci_high"]
        colour = "C0" if s.get("kind") == "agent" else "C1"
        if not (math.isnan(lo) or math.isnan(hi)):
            ax_r.errorbar([i], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", ms=7,
                          capsize=6, color=colour, lw=1.5)
        else:
            ax_r.plot([i], [mean], "o", ms=7, color=colour)
        per_seed = [p["return_mean"] for p in s.get("per_seed") or []]
        if len(per_seed) > 1:
            ax_r.plot([i + 0.15] * len(per_seed), per_seed, ".", color="grey", ms=5)
        ax_r.annotate(_ret(mean, scale), (i, mean), xytext=(-9, 0), textcoords="offset points",
                      ha="right", va="center", fontsize=8)  # the seeds' dots are on the right
    ax_r.set_xticks(x, labels, rotation=rotation)
    means = [abs(s["return_mean"]) for s in summaries if abs(s["return_mean"]) > 0]
    if means and max(means) > 100 * min(means):
        # A diverged agent next to good controllers: on a linear axis the controllers'
        # intervals would shrink to a dot. Linear near zero, logarithmic beyond.
        ax_r.set_yscale("symlog", linthresh=min(means))
        ax_r.set_ylabel("return per episode (symlog scale)")
        values = [v for s in summaries for v in (s["return_mean"], s["return_ci_low"],
                                                 s["return_ci_high"]) if not math.isnan(v)]
        values += [p["return_mean"] for s in summaries for p in s.get("per_seed") or []]
        # Symlog autoscaling pads by decades; pad by 8 % of the drawn span instead.
        tr = ax_r.yaxis.get_transform()
        lo, hi = tr.transform([min(values), max(values)])
        pad = 0.08 * (hi - lo or 1.0)
        ax_r.set_ylim(*tr.inverted().transform([lo - pad, hi + pad]))
    else:
        ax_r.set_ylabel("return per episode")
    ax_r.set_title("return, 95 % CI (grey: each seed's mean)", fontsize=10)
    ax_r.grid(alpha=0.3, axis="y")
    ax_r.set_xlim(-0.6, len(names) - 0.4)
    ax_r.legend(handles=[Patch(color="C1", label="controller"), Patch(color="C0",
                                                                      label="agent")],
                loc="best", fontsize=8)

    bounds = [s["violation_bound"] for s in summaries]
    colours = [_VERDICT_COLOURS.get(s["verdict"], "grey") for s in summaries]
    ax_b.bar(x, bounds, color=colours, width=0.6)
    for i, s in enumerate(summaries):  # the label says it all: no legend to hide a bar
        ax_b.annotate(f"{s['violations']}/{s['episodes_total']}\n{s['verdict']}",
                      (i, bounds[i]), xytext=(0, 3), textcoords="offset points", ha="center",
                      va="bottom", fontsize=8)
    eps = summaries[0]["epsilon"] if summaries else 0.05
    ax_b.axhline(eps, color="black", ls="--", lw=1)
    ax_b.annotate(f"ε = {eps:g}", (1.0, eps), xycoords=("axes fraction", "data"),
                  xytext=(-3, 3), textcoords="offset points", ha="right", fontsize=8)
    ax_b.set_xticks(x, labels, rotation=rotation)
    ax_b.set_xlim(-0.6, len(names) - 0.4)
    ax_b.set_ylim(0, 1.2)
    ax_b.set_yticks([0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax_b.set_ylabel("P(violation) ≤  (one-sided 95 % Clopper–Pearson)", fontsize=9)
    ax_b.set_title("violation bound; label: violations k/n, verdict", fontsize=10)
    ax_b.grid(alpha=0.3, axis="y")
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_seed_curves(bands: Mapping[str, Mapping[str, Sequence[Sequence[float]]]],
                     path: str | Path, title: str = "", threshold: float | None = None,
                     levels: Mapping[str, float] | None = None,
                     bound_levels: Mapping[str, float] | None = None,
                     epsilon: float = 0.05) -> None:
    """Learning curves over training seeds: for each agent, ``bands[name][key]`` is
    (steps, mean, min, max) of ``key`` ("return_mean", "violation_bound") over its seeds,
    drawn as the mean with a min–max band; controllers are horizontal lines at their level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(9.5, 6.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
    for i, (name, band) in enumerate(bands.items()):
        for ax, key in ((ax_r, "return_mean"), (ax_c, "violation_bound")):
            steps, mean, lo, hi = band[key]
            # The bound's line is the worst seed's, as in the table: a mean of bounds is none.
            line = hi if key == "violation_bound" else mean
            ax.plot(steps, line, marker="o", ms=3, color=f"C{i}", label=name)
            if any(a != b for a, b in zip(lo, hi, strict=True)):
                ax.fill_between(steps, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
    styles = ["--", ":", "-."]
    for i, (name, level) in enumerate((levels or {}).items()):
        ax_r.axhline(level, ls=styles[i % 3], color=f"C{len(bands) + i}", label=name)
    for i, (name, level) in enumerate((bound_levels or {}).items()):
        ax_c.axhline(level, ls=styles[i % 3], color=f"C{len(bands) + i}", label=name)
    if threshold is not None:
        ax_r.axhline(threshold, color="grey", lw=0.8, label=f"threshold {threshold:g}")
    ax_r.set_ylabel("evaluation return")
    ax_r.set_title("agents: mean over training seeds, band min–max (training evaluations); "
                   "controllers: level on the compared episodes", fontsize=9)
    # Outside the axes: inside, a legend hides whichever curve sits in its corner.
    ax_r.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax_r.grid(alpha=0.3)
    ax_c.axhline(epsilon, color="black", lw=0.8, ls="--")
    ax_c.annotate(f"ε = {epsilon:g}", (1.0, epsilon), xycoords=("axes fraction", "data"),
                  xytext=(-3, 3), textcoords="offset points", ha="right", fontsize=8)
    ax_c.set_ylabel("P(violation) bound\n(line: worst seed)")
    ax_c.set_xlabel("env steps")
    ax_c.set_ylim(0, 1.05)
    ax_c.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
