"""A run's ``metrics.csv``: reading it, and interactions to convergence."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

METRICS_COLUMNS = (
    "step", "episodes", "return_mean", "return_std", "length_mean", "cost_mean", "violations",
    "violation_rate", "violation_bound", "cost_ci_low", "cost_ci_high", "cost_bound",
    "train_episodes", "train_return", "train_cost", "wall_s", "steps_per_s",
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
