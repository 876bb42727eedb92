"""Held-out confirmation (``safedrl study NAME --confirm K``): retrain the study's best K safe
trials on fresh training seeds, certify each run on fresh episodes, and put the confirmed return
and bound beside the tuned ones.

A tuned trial's value is a maximum over the trials searched, so it is biased upward (the
winner's curse), and its bound was read on the episodes the search selected it by. The
confirmation uses neither: training seeds from :data:`CONFIRM_SEED` on (the search uses
``0 … seeds-1``) and certification episodes from :data:`CONFIRM_CERTIFY_SEED` (the search's
are from :data:`studies.objective.CERTIFY_SEED`), as many seeds as the search gave a trial, the
same budget and the same judging rule (:func:`studies.judging.judge_trial`).

Each finished run is stored at once in the study (a user attribute of the study per trial, as
a finished trial's own attributes cannot change), so an interrupted confirmation resumes with
the runs it lacks, and the same command again prints the stored result without training.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial, TrialState

from safedrl.app import prepare_run
from safedrl.comparison import TrainJob, run_training
from safedrl.comparison.jobs import SeedOutcome
from safedrl.cores import usable_cores
from safedrl.errors import UsageError
from safedrl.evaluation import EvalResult
from safedrl.stats import pooled_expected_cost, pooled_safety
from safedrl.style import fmt_number, markdown_table
from studies.definition import StudyDef
from studies.judging import COST_BOUND_ATTR, trial_constraint
from studies.objective import VERDICT_ATTR, is_safe_trial, study_folder, trial_return
from studies.trial_note import set_confirmation_section

CONFIRM_SEED = 10_000  # training seeds of the confirmation runs: CONFIRM_SEED + i
CONFIRM_CERTIFY_SEED = 3_000_000  # their certification episodes, unseen by the search
ATTR_PREFIX = "confirm:"  # the study's user attribute "confirm:<trial number>"


@dataclass(frozen=True)
class Confirmation:
    """One trial, tuned and confirmed."""

    trial: FrozenTrial
    runs: list[dict[str, Any]]  # one per fresh seed: seed, return, cost, k, n, wall_s
    bound: float  # the confirmed violation bound, or cost bound under expected_cost
    verdict: str  # safe / unsafe / uncertified, by the trial's own rule
    kind: str  # "chance" or "expected_cost"

    @property
    def tuned_bound(self) -> float | None:
        attrs = self.trial.user_attrs
        if self.kind == "expected_cost":
            return attrs.get(COST_BOUND_ATTR)
        return attrs.get("violation_bound")

    @property
    def certified(self) -> list[dict[str, Any]]:
        """The runs that trained to their budget and were certified."""
        return [r for r in self.runs if "k" in r]

    @property
    def confirmed_return(self) -> float:
        """The mean over the certified runs (NaN when none was)."""
        returns = [r["return"] for r in self.certified]
        return float(np.mean(returns)) if returns else float("nan")

    @property
    def per_seed(self) -> str:
        """k/n of each run, or why it has none (``diverged``)."""
        return ", ".join(f"{r['k']}/{r['n']}" if "k" in r else str(r["status"])
                         for r in self.runs)

    def record(self) -> dict[str, Any]:
        """What the trials table and the notes show of it."""
        return {"confirmed return": self.confirmed_return, "confirmed bound": self.bound,
                "confirmed verdict": self.verdict.capitalize(),
                "confirmed k/n": self.per_seed}


def confirm_candidates(study: optuna.Study, k: int) -> list[FrozenTrial]:
    """The best ``k`` safe complete trials, best first (fewer when fewer are safe)."""
    safe = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
            if trial_return(t) is not None and is_safe_trial(t)]
    return sorted(safe, key=trial_return, reverse=True)[:k]


def stored_runs(study: optuna.Study, number: int) -> list[dict[str, Any]]:
    return list(study.user_attrs.get(f"{ATTR_PREFIX}{number}", []))


def stored_confirmations(study: optuna.Study, defn: StudyDef) -> dict[int, Confirmation]:
    """The trials confirmed so far (all their seeds run), by trial number."""
    trials = {t.number: t for t in study.get_trials(deepcopy=False)}
    out = {}
    for key in study.user_attrs:
        if not key.startswith(ATTR_PREFIX):
            continue
        number = int(key[len(ATTR_PREFIX):])
        runs = stored_runs(study, number)
        if number in trials and len(runs) >= defn.seeds:
            out[number] = _judge(trials[number], runs[:defn.seeds], defn)
    return out


def _judge(trial: FrozenTrial, runs: list[dict[str, Any]], defn: StudyDef) -> Confirmation:
    """The confirmed verdict by the rule the trial was judged by in the search. A run that did
    not finish (it diverged) is an uncertified seed: the trial cannot be confirmed Safe."""
    constraint = trial_constraint(defn.agent, {**defn.fixed, **trial.params})
    kind = "chance" if constraint is None else "expected_cost"
    done = [r for r in runs if "k" in r]
    failed = len(runs) - len(done)
    if not done:
        return Confirmation(trial, runs, float("nan"), "uncertified", kind)
    if constraint is not None:
        cost = pooled_expected_cost([r["costs"] for r in done], constraint.limit, failed)
        return Confirmation(trial, runs, cost.bound, cost.verdict, kind)
    safety = pooled_safety([(r["k"], r["n"]) for r in done], defn.epsilon, failed)
    return Confirmation(trial, runs, safety.bound, safety.verdict, kind)


def _run_record(seed: int, result: EvalResult, wall_s: float) -> dict[str, Any]:
    episodes = result.episodes
    return {"seed": seed, "return": float(np.mean([ep.ret for ep in episodes])),
            "costs": [float(ep.cost) for ep in episodes],
            "k": int(sum(ep.violated for ep in episodes)), "n": len(episodes),
            "wall_s": round(wall_s, 1)}


def _job(defn: StudyDef, trial: FrozenTrial, seed: int, out: Path, progress: bool,
         eval_processes: int) -> TrainJob:
    if out.exists():  # a run interrupted before it was stored: start it again
        shutil.rmtree(out)
    spec = prepare_run(defn.agent, defn.env, defn.steps, seed,
                       overrides={**defn.fixed, **trial.params}, out=out,
                       eval_every=defn.eval_every, eval_episodes=defn.eval_episodes,
                       progress=progress, envs=defn.envs, device=defn.device, vector=defn.vector,
                       env_options=defn.env_options, imports=defn.imports)
    return TrainJob(defn.agent, spec, defn.certify_episodes, CONFIRM_CERTIFY_SEED, defn.epsilon,
                    eval_envs=min(defn.envs, eval_processes))


def confirm_best(study: optuna.Study, defn: StudyDef, k: int, runs_root: str | Path,
                 workers: int = 1, progress: bool = True) -> list[Confirmation]:
    """Confirm the best ``k`` safe trials (:func:`confirm_candidates`), running only the seeds
    not stored yet, ``workers`` runs at a time; returns them best first."""
    if k < 1:
        raise UsageError(f"--confirm must be a number of trials >= 1, got {k}")
    picked = confirm_candidates(study, k)
    if not picked:
        return []
    if len(picked) < k:
        print(f"confirm: only {len(picked)} safe trial(s) to confirm (asked for {k})",
              file=sys.stderr)
    root = study_folder(runs_root, study.study_name) / study.user_attrs.get("run_tag", "")
    jobs: list[tuple[int, int, TrainJob]] = []
    for t in picked:
        done = {r["seed"] for r in stored_runs(study, t.number)}
        for i in range(defn.seeds):
            seed = CONFIRM_SEED + i
            if seed not in done:
                out = (root / f"trial{t.number:04d}" / f"confirm-seed{seed}").resolve()
                job = _job(defn, t, seed, out, progress and workers == 1,
                           max(1, usable_cores() // workers))
                if workers > 1 and progress:  # a line per evaluation: bars would interleave
                    job = replace(job, eval_lines=f"confirm trial {t.number} seed {seed}: ")
                jobs.append((t.number, seed, job))
    if jobs:
        print(f"confirm: {len(jobs)} run(s) on fresh seeds ({len(picked)} trial(s) × "
              f"{defn.seeds} seed(s), {defn.steps:,} steps each, {min(workers, len(jobs))} at "
              "a time)", file=sys.stderr)
    start = time.perf_counter()

    owner = {str(job.spec.run_dir): (number, seed) for number, seed, job in jobs}

    def store(outcome: SeedOutcome, done: int, total: int) -> None:
        number, seed = owner[outcome.info["run_dir"]]
        runs = [r for r in stored_runs(study, number) if r["seed"] != seed]
        if outcome.result is None:
            if outcome.interrupted:  # not stored: the same command runs it again
                return
            # Diverged: it counts against the trial (an uncertified seed), and is not retried,
            # since the same seed would diverge again.
            record = {"seed": seed, "status": outcome.info.get("status"),
                      "reason": outcome.info.get("stop_reason"),
                      "wall_s": round(outcome.info.get("wall_s", 0.0), 1)}
            study.set_user_attr(f"{ATTR_PREFIX}{number}",
                                sorted(runs + [record], key=lambda r: r["seed"]))
            print(f"confirm [{done}/{total}]: trial {number} seed {seed}: {record['status']} "
                  f"({record['reason']}); counted as an uncertified seed", file=sys.stderr)
            return
        record = _run_record(seed, outcome.result, outcome.info.get("wall_s", 0.0))
        study.set_user_attr(f"{ATTR_PREFIX}{number}", sorted(runs + [record],
                                                             key=lambda r: r["seed"]))
        print(f"confirm [{done}/{total}, {time.perf_counter() - start:.0f} s]: trial {number} "
              f"seed {seed}: return {record['return']:.1f}, {record['k']}/{record['n']} "
              "violating", file=sys.stderr)

    run_training([j for _, _, j in jobs], workers=workers, on_done=store)
    confirmed = stored_confirmations(study, defn)
    out = [confirmed[t.number] for t in picked if t.number in confirmed]
    for c in out:
        set_confirmation_section(study, c.trial, confirmation_note(c))
    return out


def _num(value: float | None, spec: str) -> str:
    return fmt_number(value, spec, missing="—", infinity="n/a")


def confirmation_rows(confirmations: list[Confirmation]) -> list[dict[str, Any]]:
    """Tuned against confirmed, a row per trial."""
    rows = []
    for c in confirmations:
        t = c.trial
        rows.append({"trial": t.number, **t.params,
                     "tuned return": trial_return(t), "confirmed return": c.confirmed_return,
                     "change": c.confirmed_return - (trial_return(t) or 0.0),
                     "tuned bound": c.tuned_bound, "confirmed bound": c.bound,
                     "tuned verdict": str(t.user_attrs.get(VERDICT_ATTR, "")).capitalize(),
                     "confirmed verdict": c.verdict.capitalize(),
                     "confirmed k/n": c.per_seed,
                     "seeds": ", ".join(str(r["seed"]) for r in c.runs)})
    return rows


def confirmation_markdown(confirmations: list[Confirmation], defn: StudyDef) -> str:
    """The table ``--confirm`` prints and the report writes."""
    rows = confirmation_rows(confirmations)
    if not rows:
        return "No safe trial to confirm.\n"
    columns = list(rows[0])
    cells = [[_cell(r[c]) for c in columns] for r in rows]
    kept = sum(c.verdict == "safe" for c in confirmations)
    return (f"Held-out confirmation: {len(rows)} trial(s) retrained on fresh seeds "
            f"{CONFIRM_SEED}… ({defn.seeds} each, {defn.steps:,} steps), certified on "
            f"{defn.certify_episodes} fresh episodes per seed; {kept}/{len(rows)} stay Safe.\n\n"
            + markdown_table(columns, cells))


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return _num(value, ".4g")
    return "—" if value is None else str(value)


def confirmation_note(c: Confirmation) -> str:
    """The section appended to the trial's dashboard note."""
    per_seed = c.per_seed
    what = "cost bound" if c.kind == "expected_cost" else "violation bound"
    return "\n".join([
        f"### Held-out confirmation: {c.verdict.capitalize()}",
        "",
        f"- retrained on fresh seeds {', '.join(str(r['seed']) for r in c.runs)}, certified on "
        "fresh episodes",
        f"- return: tuned {_num(trial_return(c.trial), '.2f')}, confirmed "
        f"{c.confirmed_return:.2f}",
        f"- {what}: tuned {_num(c.tuned_bound, '.3f')}, confirmed {_num(c.bound, '.3f')}",
        f"- violating episodes per seed (k/n): {per_seed}",
    ]) + "\n"


def write_confirmation(study: optuna.Study, defn: StudyDef,
                       folder: Path) -> dict[int, Confirmation]:
    """``confirmation.md`` in the report ``folder`` when some trial was confirmed; returns the
    confirmations, by trial number."""
    confirmed = stored_confirmations(study, defn)
    if confirmed:
        folder.mkdir(parents=True, exist_ok=True)
        best_first = sorted(confirmed.values(), key=lambda c: -(trial_return(c.trial) or 0.0))
        (folder / "confirmation.md").write_text(
            f"# {study.study_name}: held-out confirmation\n\n"
            + confirmation_markdown(best_first, defn))
    return confirmed
