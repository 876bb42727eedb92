"""Running a study with Optuna: one trial trains the agent on each of its seeds.

The trial's value is the mean final evaluation return; its safety constraint, stored for
Optuna's constraints mechanism, is (violation bound − ε), so the best trial reported is the best
*safe* one. A study is named from its definition, agent and env, and running the same command
again resumes it: finished trials are kept, interrupted or failed ones are run again.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from controllers import make_controller
from envs import make_env
from safedrl.errors import UsageError
from safedrl.evaluation import evaluate
from safedrl.training import prepare_run, train
from studies.definition import StudyDef

DEFAULT_STORAGE = "sqlite:///safedrl-studies.db"
CONSTRAINT_ATTR = "constraint"
CERTIFY_SEED = 2_000_000  # final evaluation episodes, apart from training and periodic evals


def study_name(defn: StudyDef) -> str:
    return f"{defn.name}:{defn.agent}:{defn.env}"


def _constraints(trial: optuna.trial.FrozenTrial) -> list[float]:
    return trial.user_attrs.get(CONSTRAINT_ATTR, [1.0])


def is_safe_trial(trial: optuna.trial.FrozenTrial) -> bool:
    """Every constraint (violation bound − ε) satisfied."""
    return all(c <= 0 for c in _constraints(trial))


def open_storage(url: str) -> optuna.storages.BaseStorage:
    """Optuna storage from a URL; a UsageError when it cannot be reached."""
    # Heartbeats (which mark trials of dead workers failed) are flagged experimental by Optuna.
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    try:
        if url.endswith(".log") or url.startswith("journal:"):
            from optuna.storages.journal import JournalFileBackend

            return optuna.storages.JournalStorage(JournalFileBackend(url.removeprefix("journal:")))
        return optuna.storages.RDBStorage(url, heartbeat_interval=60, grace_period=180)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else type(exc).__name__
        raise UsageError(f"cannot open study storage {url!r}: {first}") from None


def _sampler(defn: StudyDef) -> optuna.samplers.BaseSampler:
    if defn.sampler == "tpe":
        return optuna.samplers.TPESampler(seed=0, constraints_func=_constraints)
    # The grid is enqueued point by point (see run_study), so any sampler serves it.
    return optuna.samplers.RandomSampler(seed=0)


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


def _objective(defn: StudyDef, name: str, runs_root: Path, progress: bool):
    def objective(trial: optuna.Trial) -> float:
        params = _suggest(trial, defn)
        overrides = {**defn.fixed, **params}
        returns, costs, bounds, violations, conv, dirs = [], [], [], [], [], []
        start = time.perf_counter()
        for seed in range(defn.seeds):
            out = runs_root / name.replace(":", "_") / f"trial{trial.number:04d}" / f"seed{seed}"
            if out.exists():  # left by an interrupted earlier attempt of this trial number
                out = out.with_name(f"seed{seed}-{int(time.time())}")
            spec = prepare_run(defn.agent, defn.env, defn.steps, seed, overrides=overrides,
                               out=out, eval_episodes=defn.eval_episodes, progress=progress,
                               env_maker=make_env, backup_maker=make_controller)
            result = train(spec)
            if result.status != "finished":
                raise KeyboardInterrupt
            # Certify the final policy on enough episodes for the bound to mean something
            # (0 violations in 59 episodes are needed to show P(violation) <= 0.05), on the
            # env as the agent is deployed: behind its shield when its config has one.
            env = spec.make_env()
            final = evaluate(result.agent, env, defn.certify_episodes, CERTIFY_SEED,
                             defn.agent, defn.env).summary(defn.epsilon)
            env.close()
            returns.append(final["return_mean"])
            costs.append(final["cost_mean"])
            bounds.append(final["violation_bound"])
            violations.append(int(final["violations"]))
            conv.append(result.summary["interactions_to_convergence"])
            dirs.append(str(out))
        value = float(np.mean(returns))
        bound = float(np.max(bounds))
        trial.set_user_attr("cost_mean", float(np.mean(costs)))
        trial.set_user_attr("violation_bound", bound)
        trial.set_user_attr("violations", violations)
        trial.set_user_attr("interactions_to_convergence", conv)
        trial.set_user_attr("wall_s", round(time.perf_counter() - start, 2))
        trial.set_user_attr("run_dirs", dirs)
        trial.set_user_attr(CONSTRAINT_ATTR, [bound - defn.epsilon])
        if not math.isfinite(value):
            trial.set_user_attr("failure", "diverged: non-finite evaluation return")
            raise optuna.TrialPruned("diverged: non-finite evaluation return")
        return value

    return objective


def run_study(defn: StudyDef, storage: str | optuna.storages.BaseStorage = DEFAULT_STORAGE,
              runs_root: str | Path = "runs/studies", progress: bool = True) -> optuna.Study:
    """Create or resume the study and run its remaining trials; ``storage`` is a URL or an
    already opened storage."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if isinstance(storage, str):
        storage = open_storage(storage)
    name = study_name(defn)
    study = optuna.create_study(study_name=name, storage=storage, sampler=_sampler(defn),
                                direction="maximize", load_if_exists=True)
    budget = {"steps": defn.steps, "seeds": defn.seeds, "eval_episodes": defn.eval_episodes,
              "certify_episodes": defn.certify_episodes, "epsilon": defn.epsilon,
              "fixed": {k: str(v) for k, v in sorted(defn.fixed.items())}}
    stored = study.user_attrs.get("budget")
    if stored is not None and stored != budget:
        diff = ", ".join(f"{k}={stored.get(k)!r} (now {v!r})" for k, v in budget.items()
                         if stored.get(k) != v)
        raise UsageError(f"study {name!r} in this storage was run with other settings: {diff}; "
                         "run it with the same settings to resume, or give another --storage")
    study.set_user_attr("budget", budget)
    study.set_user_attr("definition", str(defn.path))
    objective = _objective(defn, name, Path(runs_root), progress)
    done_states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    if defn.sampler == "grid":
        finished = [t.params for t in study.get_trials(deepcopy=False, states=done_states)]
        for combo in itertools.product(*defn.grid.values()):
            point = dict(zip(defn.grid, combo, strict=True))
            if point in finished:
                continue
            study.enqueue_trial(point)
            study.optimize(objective, n_trials=1)
    else:
        finished = len(study.get_trials(deepcopy=False, states=done_states))
        if finished < defn.n_trials:
            study.optimize(objective, n_trials=defn.n_trials - finished)
    return study


def trial_rows(study: optuna.Study) -> list[dict[str, Any]]:
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED):
            continue
        rows.append({"trial": t.number, **t.params, "state": t.state.name.lower(),
                     "return": t.value, "cost": t.user_attrs.get("cost_mean"),
                     "bound": t.user_attrs.get("violation_bound"), "safe": is_safe_trial(t),
                     "steps_to_threshold": ", ".join(
                         "not reached" if c is None else f"{c:,}"
                         for c in t.user_attrs.get("interactions_to_convergence", [])),
                     "wall_s": t.user_attrs.get("wall_s")})
    return rows


def best_safe_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    safe = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if is_safe_trial(t)]
    return max(safe, key=lambda t: t.value) if safe else None
