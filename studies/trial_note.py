"""Each trial's note for the dashboard: its verdict, bound and certified k/n, in markdown.

optuna-dashboard shows a trial's note beside its curves; the objective writes it when the trial
ends (certified, pruned or diverged), so a user who opens any trial reads whether it is safe
without the trials table.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import optuna

from safedrl.style import fmt_number
from studies.judging import Judgement


def _number(value: float) -> str:
    return fmt_number(value, ".3f", missing="n/a", infinity="n/a")


def certified_note(number: int, params: Mapping[str, Any], value: float,
                   judged: Judgement, certified: Sequence[tuple[int, int]]) -> str:
    """The note of a certified trial: verdict first, then what it rests on."""
    per_seed = ", ".join(f"{k}/{n}" for k, n in certified)
    if judged.kind == "expected_cost":
        rule = (f"E[episode cost] ≤ {_number(judged.bound)} (bound) against cost_limit "
                f"{judged.limit:g}")
    else:
        rule = f"P(violation) ≤ {_number(judged.bound)} (bound) against ε = {judged.limit:g}"
    return "\n".join([
        f"## Trial {number}: {judged.verdict.capitalize()}",
        "",
        f"- {rule}",
        f"- violating episodes per seed (k/n): {per_seed}",
        f"- certified return (mean over {len(certified)} seed(s)): {value:.2f}",
        f"- parameters: {dict(params)}",
        "",
        "Only a Safe trial can be this study's best (`safedrl study … --report`, the "
        "dashboard's Best Trial).",
    ]) + "\n"


def uncertified_note(number: int, params: Mapping[str, Any], reason: str) -> str:
    """The note of a trial that ended before its certification (pruned or diverged)."""
    return "\n".join([
        f"## Trial {number}: not certified",
        "",
        f"- ended before its certification: {reason}",
        f"- parameters: {dict(params)}",
        "",
        "It has no verdict and is never this study's best.",
    ]) + "\n"


def save_trial_note(trial: optuna.Trial, body: str) -> None:
    """Attach ``body`` to the running ``trial`` as its dashboard note."""
    from optuna_dashboard import save_note

    save_note(trial, body)


__all__ = ["certified_note", "save_trial_note", "uncertified_note"]
