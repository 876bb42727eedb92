"""A run's ``metrics.csv``: reading it, interactions to convergence, its learning curve."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

METRICS_COLUMNS = (
    "step", "episodes", "return_mean", "return_std", "length_mean", "cost_mean", "violations",
    "violation_rate", "violation_bound", "train_episodes", "train_return", "train_cost",
    "wall_s", "steps_per_s",
)
# Columns that measure the machine rather than the learning; excluded when runs are compared.
WALL_COLUMNS = ("wall_s", "steps_per_s")


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``metrics.csv`` as floats (empty cells become NaN)."""
    with open(path, newline="") as fh:
        return [{k: (float(v) if v != "" else math.nan) for k, v in row.items()}
                for row in csv.DictReader(fh)]


def interactions_to_convergence(steps: Sequence[float], returns: Sequence[float],
                                threshold: float) -> int | None:
    """Env steps until the evaluation return first reaches ``threshold`` and holds it at the
    next evaluation too (docs/design.md). None if it never does; a last evaluation that reaches the
    threshold with no later one to confirm it does not count."""
    for i in range(len(returns) - 1):
        if returns[i] >= threshold and returns[i + 1] >= threshold:
            return int(steps[i])
    return None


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
