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


def uncertified_note(number: int, params: Mapping[str, Any], reason: str,
                     verdict: str = "not certified") -> str:
    """The note of a trial that ended before its certification (pruned or diverged), or before
    all its seeds were certified (``verdict`` Unsafe: pruned as unsafe)."""
    ended = "ended before its certification" if verdict == "not certified" else "ended early"
    return "\n".join([
        f"## Trial {number}: {verdict}",
        "",
        f"- {ended}: {reason}",
        f"- parameters: {dict(params)}",
        "",
        "It is never this study's best.",
    ]) + "\n"


def save_trial_note(trial: optuna.Trial, body: str) -> None:
    """Attach ``body`` to the running ``trial`` as its dashboard note."""
    from optuna_dashboard import save_note

    save_note(trial, body)


# Between the objective's note and the confirmation's section (which starts with its heading).
CONFIRMATION_MARK = "\n---\n\n"


def set_confirmation_section(study: optuna.Study, trial: optuna.trial.FrozenTrial,
                             section: str) -> None:
    """Replace (or add) the held-out confirmation's ``section`` at the end of a finished
    trial's note, keeping what the objective wrote above it."""
    from optuna_dashboard._note import get_note_from_system_attrs, save_note_with_version

    storage, study_id = study._storage, study._study_id
    note = get_note_from_system_attrs(storage.get_study_system_attrs(study_id), trial._trial_id)
    body = str(note["body"]).split(CONFIRMATION_MARK)[0].rstrip("\n") + "\n"
    save_note_with_version(storage, study_id, trial._trial_id, int(note["version"]) + 1,
                           body + CONFIRMATION_MARK + section)


__all__ = ["certified_note", "save_trial_note", "set_confirmation_section", "uncertified_note"]
