"""One trial of a study: its parameters, its runs (one per seed, trained and certified as
``safedrl compare`` does it), and what it records for Optuna.

The trial's value is the mean certified return over its seeds, each certified on
``certify_episodes`` fresh episodes (written to the run's ``certify.json``, which
``safedrl report`` reads); its safety constraint, stored for Optuna's constraints mechanism, is
(violation bound − ε), or (cost bound − cost_limit) for a trial whose agent trains under
``constraint=expected_cost`` (:mod:`studies.judging`), so the best trial reported is the best
*safe* one. Every periodic
evaluation is reported to Optuna as an intermediate value (at the trial's cumulative env step
over its seeds), so the study's pruner can stop a bad trial early. A diverging trial (a
non-finite loss or return) is ended as *pruned* with the reason in its ``failure`` attribute:
the same parameters would diverge again, so a resume does not rerun it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import optuna

from safedrl.app import prepare_run
from safedrl.comparison import SeedOutcome, TrainJob, run_training, train_and_certify
from safedrl.stats import pooled_safety
from safedrl.training import EvalHook
from studies.definition import StudyDef, study_name
from studies.judging import Judgement, judge_trial, trial_constraint
from studies.trial_note import certified_note, save_trial_note, uncertified_note

CONSTRAINT_ATTR = "constraint"
# safe / unsafe / uncertified over the seeds, under the trial's constraint (studies.judging)
VERDICT_ATTR = "verdict"
# The certification's episodes, apart from training's and the periodic evaluations' seeds.
CERTIFY_SEED = 2_000_000
# {after_seed, seeds_skipped, steps_saved} of a trial ended by prune_unsafe
SAFETY_PRUNED_ATTR = "safety_pruned"


def study_folder(runs_root: str | Path, name: str) -> Path:
    """Where the runs of study ``name`` (see :func:`studies.definition.study_name`) go under
    ``runs_root``: ``<tag>/trialNNNN/seedK/`` below it, and ``report/`` by default."""
    return Path(runs_root) / name.replace(":", "_")


def report_folder(defn: StudyDef, runs_root: str | Path, out: str | Path | None = None) -> Path:
    """``study --report``'s folder: ``out``, else ``report/`` in the study's run folder."""
    return Path(out) if out else study_folder(runs_root, study_name(defn)) / "report"


def constraints(trial: optuna.trial.FrozenTrial) -> list[float]:
    """(violation bound − ε), or (cost bound − cost_limit) for a trial judged by its expected
    cost, per constraint; a trial with none recorded counts as unsafe."""
    return trial.user_attrs.get(CONSTRAINT_ATTR, [1.0])


def is_safe_trial(trial: optuna.trial.FrozenTrial) -> bool:
    """Every constraint (its bound − its limit) satisfied."""
    return all(c <= 0 for c in constraints(trial))


def trial_return(trial: optuna.trial.FrozenTrial) -> float | None:
    """A trial's (mean certified) return: its value, or its first value in a frontier study
    (whose second is the violation bound); None when it has none."""
    return trial.values[0] if trial.values else None


def best_safe(trials: Iterable[optuna.trial.FrozenTrial],
              direction: optuna.study.StudyDirection = optuna.study.StudyDirection.MAXIMIZE,
              ) -> optuna.trial.FrozenTrial | None:
    """The safe trial (:func:`is_safe_trial`) of the best value among ``trials`` (complete
    ones, of one objective), or None when none is safe."""
    safe = [t for t in trials if trial_return(t) is not None and is_safe_trial(t)]
    if not safe:
        return None
    pick = max if direction == optuna.study.StudyDirection.MAXIMIZE else min
    return pick(safe, key=trial_return)


def skipped(trial: optuna.trial.FrozenTrial) -> bool:
    """A trial ended at once because no queued one was left for its worker (see below)."""
    return "skipped" in trial.user_attrs


def study_sampler(defn: StudyDef, seed: int = 0) -> optuna.samplers.BaseSampler:
    """The study's sampler. ``seed`` must differ between the processes of one study (and
    between a run and its resume), or they would all draw the same parameters."""
    if defn.sampler == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if defn.sampler == "tpe":
        # On the frontier the violation bound is an objective, not a constraint.
        return optuna.samplers.TPESampler(
            seed=seed, constraints_func=None if defn.frontier else constraints)
    # Grid points arrive as queued trials with fixed parameters, so any sampler serves them.
    return optuna.samplers.RandomSampler(seed=seed)


def study_pruner(defn: StudyDef) -> optuna.pruners.BasePruner:
    if defn.pruner == "median":
        # Compare only after a quarter of the first seed's budget, against two finished trials.
        return optuna.pruners.MedianPruner(n_startup_trials=2,
                                           n_warmup_steps=max(1, defn.steps // 4))
    if defn.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=max(1, defn.steps // 4),
                                              max_resource=defn.steps * defn.seeds)
    return optuna.pruners.NopPruner()


def _suggest(trial: optuna.Trial, defn: StudyDef) -> dict[str, Any]:
    params = {}
    for p in defn.space:
        if p.values is not None:
            params[p.name] = trial.suggest_categorical(p.name, list(p.values))
        elif p.integer:
            params[p.name] = trial.suggest_int(p.name, int(p.low), int(p.high), log=p.log)
        else:
            params[p.name] = trial.suggest_float(p.name, float(p.low), float(p.high), log=p.log)
    return params


def _pruning_hook(trial: optuna.Trial, defn: StudyDef, offset: int,
                  check_stop: Callable[[], None]) -> EvalHook:
    """Report each periodic evaluation to Optuna; the reason to stop training, if any."""
    def report(row: dict[str, float]) -> str | None:
        check_stop()
        if defn.frontier:  # Optuna takes no intermediate values of a multi-objective trial
            return None
        step = offset + int(row["step"])
        try:
            if math.isfinite(row["return_mean"]):
                trial.report(row["return_mean"], step)
        except optuna.exceptions.UpdateFinishedTrialError:
            # Another worker took this one for dead (a pause longer than the grace period)
            # and queued it again: stop; the retry runs it.
            return "taken for dead by another worker; its retry runs it"
        if trial.should_prune():
            return (f"pruned at step {step:,} of {defn.steps * defn.seeds:,}: "
                    f"return {row['return_mean']:.1f}")
        return None

    return report


def seeds_at_once(defn: StudyDef, processes: int) -> int:
    """How many of a trial's seeds can train at once in ``processes``: all of them, up to the
    processes, unless something must watch each seed as it trains (a pruner reads every
    evaluation, ``prune_unsafe`` each certified seed before the next starts)."""
    if defn.pruner != "none" or defn.prune_unsafe:
        return 1
    return max(1, min(defn.seeds, processes))


def _seed_job(defn: StudyDef, trial: optuna.Trial, name: str, runs_root: Path,
              overrides: dict[str, Any], index: int, progress: bool, lines: bool,
              label: str = "", eval_processes: int | None = None) -> TrainJob:
    """Seed ``index``'s run: a progress bar with ``progress``; with ``lines``, a line per
    evaluation instead, starting with ``label``."""
    # The study's tag keeps the folders of one study apart from those of a study of the same
    # name in another storage (both number their trials from 0).
    out = (study_folder(runs_root, name) / trial.study.user_attrs["run_tag"]
           / f"trial{trial.number:04d}" / f"seed{index}").resolve()
    spec = prepare_run(defn.agent, defn.env, defn.steps, index, overrides=overrides, out=out,
                       eval_every=defn.eval_every, eval_episodes=defn.eval_episodes,
                       progress=progress, envs=defn.envs, device=defn.device,
                       vector=defn.vector, env_options=defn.env_options, imports=defn.imports)
    # Certified on enough episodes for the bound to mean something (0 violations in 59
    # episodes are needed to show P(violation) <= 0.05), as compare certifies.
    return TrainJob(defn.agent, spec, defn.certify_episodes, CERTIFY_SEED, defn.epsilon,
                    eval_envs=min(defn.envs, eval_processes or defn.envs),
                    eval_lines=f"{label}trial {trial.number} seed {index}: " if lines else "")


def _train_seeds(trial: optuna.Trial, defn: StudyDef, make_job: Callable[[int], TrainJob],
                 seed_workers: int, check_stop: Callable[[], None]
                 ) -> Iterator[tuple[Path, SeedOutcome]]:
    """Each seed's (run folder, outcome), in seed order: one after another, each watched by
    the pruner (a seed's run folder is made only when it starts); or, with ``seed_workers``
    > 1 (:func:`seeds_at_once`), that many at a time in processes, their evaluations reported
    to Optuna once they are done."""
    if seed_workers <= 1:
        for index in range(defn.seeds):
            job = make_job(index)
            yield job.spec.run_dir, train_and_certify(
                job, on_eval=_pruning_hook(trial, defn, index * defn.steps, check_stop))
        return
    jobs = [make_job(index) for index in range(defn.seeds)]
    outcomes = run_training(jobs, workers=seed_workers)
    for index, (job, outcome) in enumerate(zip(jobs, outcomes, strict=True)):
        if not defn.frontier:  # the dashboard's intermediate values, as a pruned study's
            for row in outcome.curve or []:
                if math.isfinite(row["return_mean"]):
                    trial.report(row["return_mean"], index * defn.steps + int(row["step"]))
        yield job.spec.run_dir, outcome


def make_objective(defn: StudyDef, name: str, runs_root: Path, progress: bool, artifacts: Path,
                   check_stop: Callable[[], None] = lambda: None, seed_workers: int = 1,
                   bars: bool = True, label: str = "", eval_processes: int | None = None
                   ) -> Callable[[optuna.Trial], float | tuple[float, float]]:
    """The objective of study ``name``; ``check_stop`` is called at each evaluation (a worker
    raises a stop there that could not be raised where it came); ``seed_workers`` processes
    train a trial's seeds (:func:`seeds_at_once`). With ``progress``, a progress bar per seed
    where one process trains and may draw bars (``bars``), else a line per evaluation starting
    with ``label`` (bars from several processes would interleave). ``eval_processes`` caps the
    processes a seed's certification is spread over (this run's share of the cores)."""
    use_bars = progress and bars and seed_workers <= 1
    use_lines = progress and not use_bars
    def objective(trial: optuna.Trial) -> float | tuple[float, float]:
        if not trial.user_attrs.get("queued"):
            # Another worker took the last queued trial between our look and our ask.
            trial.set_user_attr("skipped", "no queued trial was left for this worker")
            raise optuna.TrialPruned("skipped")
        overrides = {**defn.fixed, **_suggest(trial, defn)}
        # What the trial is judged by follows its config, as compare judges an agent's row.
        constraint = trial_constraint(defn.agent, overrides)
        returns, costs, certified, conv, dirs, results = [], [], [], [], [], []
        start = time.perf_counter()
        def job(index: int) -> TrainJob:
            return _seed_job(defn, trial, name, runs_root, overrides, index, use_bars,
                             use_lines, label, eval_processes)

        for index, (out, outcome) in enumerate(_train_seeds(trial, defn, job, seed_workers,
                                                            check_stop)):
            dirs.append(str(out))
            trial.set_user_attr("run_dirs", dirs)
            _upload_curves(trial, out, artifacts)
            status, reason = outcome.info["status"], outcome.info["stop_reason"]
            if status == "interrupted":
                raise KeyboardInterrupt
            if outcome.result is None:  # pruned or diverged: nothing was certified
                if status == "diverged":
                    trial.set_user_attr("failure", f"diverged: {reason} (seed {index})")
                trial.set_user_attr("stop_reason", reason)
                trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
                save_trial_note(trial, uncertified_note(trial.number, trial.params,
                                                        f"{status} at seed {index}: {reason}"))
                raise optuna.TrialPruned(reason)
            final = outcome.result.summary(defn.epsilon)
            results.append(outcome.result)
            returns.append(final["return_mean"])
            costs.append(final["cost_mean"])
            certified.append((int(final["violations"]), int(final["episodes"])))
            conv.append(outcome.info["interactions_to_convergence"])
            if defn.prune_unsafe and index < defn.seeds - 1:
                so_far = judge_trial(results, defn.epsilon, constraint)
                # No later seed can lower the worst seed's bound (an unknown bound, from one
                # certification episode, is not a bound past the limit: no prune).
                if so_far.value > 0 and math.isfinite(so_far.bound):
                    _prune_unsafe(trial, defn, index, so_far, certified, start)
        value = float(np.mean(returns))
        safety = pooled_safety(certified, defn.epsilon)  # the worst seed's bound
        judged = judge_trial(results, defn.epsilon, constraint)
        trial.set_user_attr("cost_mean", float(np.mean(costs)))
        trial.set_user_attr("violation_bound", float(safety.bound))
        trial.set_user_attr(VERDICT_ATTR, judged.verdict)
        for key, attr in judged.attrs().items():
            trial.set_user_attr(key, attr)
        trial.set_user_attr("violations", [k for k, _ in certified])
        trial.set_user_attr("seed_returns", [float(r) for r in returns])
        trial.set_user_attr("interactions_to_convergence", conv)
        trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
        trial.set_user_attr(CONSTRAINT_ATTR, [judged.value])
        if not math.isfinite(value):
            trial.set_user_attr("failure", "diverged: non-finite certified return")
            save_trial_note(trial, uncertified_note(trial.number, trial.params,
                                                    "diverged: non-finite certified return"))
            raise optuna.TrialPruned("diverged: non-finite certified return")
        save_trial_note(trial, certified_note(trial.number, trial.params, value, judged,
                                              certified))
        # On the ε frontier, the worst seed's violation bound is the second objective.
        return (value, float(safety.bound)) if defn.frontier else value

    return objective


def _prune_unsafe(trial: optuna.Trial, defn: StudyDef, index: int, judged: Judgement,
                  certified: list[tuple[int, int]], start: float) -> NoReturn:
    """End a trial that can no longer be safe (``prune_unsafe``): a trial's verdict is its
    worst seed's bound (:func:`safedrl.stats.pooled_safety`, and the largest cost bound under
    expected_cost), so once a certified seed's bound is past the limit, the seeds still to run
    cannot make it safe. Sound by construction: no trial that would have been safe is dropped."""
    left = defn.seeds - 1 - index
    reason = (f"pruned as unsafe after seed {index}: bound {judged.bound:.3f} > "
              f"{judged.limit:g}, so no later seed can make it safe ({left} seed(s) not run)")
    trial.set_user_attr(SAFETY_PRUNED_ATTR, {"after_seed": index, "seeds_skipped": left,
                                             "steps_saved": left * defn.steps})
    # The chance bound always (the table's bound column); under expected_cost the cost bound
    # it was pruned by goes with judged.attrs(), as for a certified trial.
    trial.set_user_attr("violation_bound",
                        float(pooled_safety(certified, defn.epsilon).bound))
    for key, attr in judged.attrs().items():
        trial.set_user_attr(key, attr)
    trial.set_user_attr(VERDICT_ATTR, "unsafe")
    trial.set_user_attr("violations", [k for k, _ in certified])
    trial.set_user_attr("stop_reason", reason)
    trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
    trial.set_user_attr(CONSTRAINT_ATTR, [judged.value])
    save_trial_note(trial, uncertified_note(trial.number, trial.params, reason, "Unsafe"))
    raise optuna.TrialPruned(reason)


def _upload_curves(trial: optuna.Trial, run_dir: Path, artifacts: Path) -> None:
    """The run's learning curve and metrics, attached to the trial for the dashboard."""
    from optuna.artifacts import FileSystemArtifactStore, upload_artifact

    artifacts.mkdir(parents=True, exist_ok=True)
    store = FileSystemArtifactStore(str(artifacts))
    for name in ("learning_curve.png", "metrics.csv"):
        path = run_dir / name
        if path.is_file():
            upload_artifact(artifact_store=store, file_path=str(path), study_or_trial=trial)
