"""Comparing deciders on the same seeded episodes, with several training seeds per agent.

Every decider is evaluated on the same N episodes (episode i reset with ``seed + i``): each
controller and checkpoint once, each agent once per training seed, behind its shield if its
config has one. :func:`pool` turns the evaluations of one decider into one row of the
comparison: return with a 95 % interval over seeds and episodes, violations k/n pooled over
seeds with the largest of the seeds' Clopper–Pearson bounds (:func:`safedrl.stats.pooled_safety`), decision times over all decisions, MPC fallbacks,
shield interventions and interactions to convergence (median over seeds,
:func:`safedrl.stats.censored_median`).

Like :mod:`safedrl.training`, this module does not import ``envs`` or ``controllers``: a
:class:`TrainJob` carries its :class:`~safedrl.training.RunSpec`, whose env and backup makers the
caller chose, and controllers arrive already built.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safedrl.decider import Decider
from safedrl.evaluation import EvalResult, evaluate
from safedrl.metrics import interactions_to_convergence
from safedrl.reports import to_json
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.shield import shield_name
from safedrl.stats import bootstrap_ci, censored_median, pooled_safety
from safedrl.training import RunSpec, train


@dataclass(frozen=True)
class TrainJob:
    """Train one agent with one seed, then certify it on the comparison's episodes."""

    token: str  # the decider's name in the comparison
    spec: RunSpec
    episodes: int
    seed: int  # episode i of the certification is reset with seed + i
    epsilon: float


@dataclass
class SeedOutcome:
    """One decider (one training seed of it, for an agent) evaluated on the shared episodes."""

    token: str
    train_seed: int | None  # None: not trained here (a controller or a checkpoint)
    result: EvalResult | None  # None when training did not finish (interrupted, diverged)
    curve: list[dict[str, float]] | None = None  # training evaluations (metrics.csv rows)
    info: dict[str, Any] = field(default_factory=dict)  # status, wall_s, run_dir, steps …

    @property
    def interrupted(self) -> bool:
        return self.info.get("status") == "interrupted"


def train_and_certify(job: TrainJob) -> SeedOutcome:
    """Train ``job.spec`` and evaluate the agent on the shared episodes; the evaluation is also
    written to ``certify.json`` in the run folder (``EvalResult.summary`` plus extras)."""
    start = time.perf_counter()
    run = train(job.spec)
    info: dict[str, Any] = {"status": run.status, "run_dir": str(job.spec.run_dir),
                            "train_steps": run.steps_done,
                            "train_wall_s": run.summary.get("wall_s"),
                            "stop_reason": run.summary.get("stop_reason")}
    if run.status != "finished":  # a diverged agent has nothing left to certify
        info["wall_s"] = time.perf_counter() - start
        return SeedOutcome(job.token, job.spec.seed, None, run.metrics, info)
    seed_everything(job.seed)
    env = job.spec.make_env()  # behind the shield the config asks for, as it was trained
    try:
        result = evaluate(run.agent, env, job.episodes, job.seed, job.token, job.spec.env)
    finally:
        env.close()
    result.extra.update({"kind": "agent", "agent": job.spec.agent, "train_seed": job.spec.seed,
                         "train_steps": run.steps_done, "run_dir": str(job.spec.run_dir),
                         "shield": shield_name(job.spec.config)})
    _write_json(job.spec.run_dir / "certify.json", result.summary(job.epsilon))
    info["wall_s"] = time.perf_counter() - start
    return SeedOutcome(job.token, job.spec.seed, result, run.metrics, info)


def evaluate_fixed(token: str, decider: Decider, env: gym.Env, episodes: int, seed: int,
                   env_name: str, extra: dict[str, Any]) -> SeedOutcome:
    """Evaluate a decider that is not trained here (a controller or a checkpoint)."""
    start = time.perf_counter()
    seed_everything(seed)
    result = evaluate(decider, env, episodes, seed, token, env_name)
    result.extra.update(extra)
    result.extra.setdefault("shield", shield_name(getattr(decider, "config", None)))
    return SeedOutcome(token, None, result, None,
                       {"status": "finished", "wall_s": time.perf_counter() - start})


def _worker_init() -> None:
    single_thread_torch()


def run_training(jobs: Sequence[TrainJob], workers: int = 1,
                 on_done: Callable[[SeedOutcome, int, int], None] | None = None
                 ) -> list[SeedOutcome]:
    """Run ``jobs`` (in their order in the result) in this process, or in up to ``workers``
    processes; ``on_done(outcome, done, total)`` after each one.

    The processes are spawned, not forked: a forked child inherits torch's thread pools and
    locks in whatever state they were in. Each job seeds everything itself, so the numbers do
    not depend on which process ran it, nor on the order the jobs finish in. Without a shield
    or an MPC inside, nothing of an agent's behaviour depends on timing; its decision times,
    measured while the other jobs run, do.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    total = len(jobs)
    if workers == 1 or total <= 1:
        single_thread_torch()
        outcomes = []
        for job in jobs:
            outcome = train_and_certify(job)
            outcomes.append(outcome)
            if on_done is not None:
                on_done(outcome, len(outcomes), total)
            if outcome.interrupted:  # Ctrl-C reached train(): stop here, as a single run does
                raise KeyboardInterrupt
        return outcomes
    # Bars from several processes would interleave: the caller reports each job as it ends.
    jobs = [replace(j, spec=replace(j.spec, progress=False)) for j in jobs]
    context = multiprocessing.get_context("spawn")
    results: dict[int, SeedOutcome] = {}
    with ProcessPoolExecutor(max_workers=min(workers, total), mp_context=context,
                             initializer=_worker_init) as pool_:
        futures: dict[Future, int] = {pool_.submit(train_and_certify, j): i
                                      for i, j in enumerate(jobs)}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    results[futures[fut]] = outcome = fut.result()
                    if on_done is not None:
                        on_done(outcome, len(results), total)
        except KeyboardInterrupt:
            # The workers got the same Ctrl-C and are completing their run folders: let them.
            pool_.shutdown(wait=True, cancel_futures=True)
            raise
    outcomes = [results[i] for i in range(total)]
    if any(o.interrupted for o in outcomes):
        raise KeyboardInterrupt
    return outcomes


def _counter_keys(extras: Sequence[dict[str, Any]]) -> list[str]:
    """Diagnostics that are counts over the evaluation (an MPC's solves, fallbacks …), which
    add up over seeds; present in every extra, as integers."""
    keys = [k for k, v in extras[0].items()
            if k.startswith("mpc_") and isinstance(v, int) and not isinstance(v, bool)]
    return [k for k in keys if all(isinstance(e.get(k), int) for e in extras)]


def pool(outcomes: Sequence[SeedOutcome], epsilon: float,
         thresholds: Sequence[float] = ()) -> dict[str, Any]:
    """One decider's row of the comparison from its evaluations (one per training seed).

    Every field of :meth:`EvalResult.summary` is kept, pooled over the evaluated seeds:
    ``episodes`` is the number per seed, ``episodes_total`` = episodes × seeds is the n of
    violations k/n; the bound is the largest per-seed bound. A seed whose training did not finish (it diverged) has no
    evaluation: it is listed in ``seeds_failed`` and left out of the pooled evaluation, while its
    interactions to convergence are read from the evaluations it made before it stopped (none:
    not reached). ValueError when no seed is left to pool. ``mpc_fallbacks`` and
    ``shield_interventions`` are None where they do not apply.
    ``interactions`` maps each threshold to the median over seeds (None: not reached), with
    ``interactions_reached`` seeds out of ``seeds`` and the per-seed values beside them.
    """
    if not outcomes:
        raise ValueError("pool needs at least one outcome")
    token = outcomes[0].token
    failed = [o for o in outcomes if o.result is None]
    curves = [o.curve for o in outcomes]
    outcomes = [o for o in outcomes if o.result is not None]
    if not outcomes:
        raise ValueError(f"{token}: no seed has an evaluation (every training stopped early)")
    results = [o.result for o in outcomes]
    sizes = {len(r.episodes) for r in results}
    if len(sizes) != 1:
        raise ValueError(f"{token}: seeds were evaluated on different numbers of episodes")
    episodes = [ep for r in results for ep in r.episodes]
    reasons: Counter = Counter()
    for ep in episodes:
        reasons.update(ep.reasons)
    # The worst seed's bound; never Safe while a seed that did not finish is uncertified.
    safety = pooled_safety([(sum(ep.violated for ep in r.episodes), len(r.episodes))
                            for r in results], epsilon, uncertified=len(failed), reasons=reasons)
    n, k, bound = safety.episodes, safety.violations, safety.bound
    returns = np.array([ep.ret for ep in episodes])
    low, high = bootstrap_ci([r.returns for r in results])
    ms = np.concatenate([r.decision_seconds for r in results]) * 1e3
    trained = [o.train_seed for o in outcomes if o.train_seed is not None]

    row: dict[str, Any] = {}
    if len(results) == 1:  # a single evaluation keeps all its diagnostics (solve times …)
        row.update(results[0].extra)
    for key in ("kind", "agent", "checkpoint", "shield"):
        if key in results[0].extra:
            row[key] = results[0].extra[key]
    row.pop("train_seed", None)
    row.pop("run_dir", None)
    extras = [r.extra for r in results]
    for key in _counter_keys(extras):
        row[key] = sum(e[key] for e in extras)
    shielded = bool(row.get("shield"))
    row.update({
        "decider": token,
        "env": results[0].env,
        "episodes": sizes.pop(),
        "seeds": len(results),
        "episodes_total": n,
        "seed": results[0].seed,
        "train_seeds": trained,
        "seeds_failed": [{"train_seed": o.train_seed, "status": o.info.get("status"),
                          "reason": o.info.get("stop_reason")} for o in failed],
        "return_mean": float(returns.mean()),
        "return_ci_low": low,
        "return_ci_high": high,
        "return_ci95": (high - low) / 2.0,  # half-width, for readers of the single-run format
        "return_ci_method": "two-level bootstrap (seeds, then episodes), percentile",
        "return_std": float(returns.std()),
        "length_mean": float(np.mean([ep.length for ep in episodes])),
        "cost_mean": float(np.mean([ep.cost for ep in episodes])),
        "violations": k,
        "violation_rate": safety.rate,
        "violation_bound": bound,
        "epsilon": epsilon,
        "safe": safety.safe,
        "verdict": safety.verdict,
        "danger_reasons": safety.reasons,
        "decision_ms_p50": float(np.percentile(ms, 50)) if len(ms) else math.nan,
        "decision_ms_p99": float(np.percentile(ms, 99)) if len(ms) else math.nan,
        "mpc_fallbacks": (sum(e["mpc_fallbacks"] for e in extras)
                          if all("mpc_fallbacks" in e for e in extras) else None),
        "shield_interventions": (sum(ep.shield_interventions for ep in episodes)
                                 if shielded else None),
    })
    if trained:
        row["train_steps"] = outcomes[0].info.get("train_steps")
        row["run_dirs"] = [o.info.get("run_dir") for o in outcomes]
        row["per_seed"] = [{"train_seed": o.train_seed, "return_mean": float(np.mean(r.returns)),
                            "violations": sum(ep.violated for ep in r.episodes),
                            "violation_bound": r.safety(epsilon).bound}
                           for o, r in zip(outcomes, results, strict=True)]
    if thresholds and all(c is not None for c in curves):
        row["interactions"], row["interactions_reached"] = {}, {}
        row["interactions_lower_bound"], row["interactions_per_seed"] = {}, {}
        for th in thresholds:
            key = f"{th:g}"
            per_seed = [interactions_to_convergence([r["step"] for r in c],
                                                    [r["return_mean"] for r in c], th)
                        for c in curves]
            median, reached, at_least = censored_median(per_seed)
            row["interactions"][key] = median
            row["interactions_reached"][key] = reached
            row["interactions_lower_bound"][key] = at_least
            row["interactions_per_seed"][key] = per_seed
    return row


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")  # readers never see half a file
    tmp.write_text(to_json(data, indent=2) + "\n")
    os.replace(tmp, path)
