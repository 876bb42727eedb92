"""The comparison's work: train one agent with one seed and certify it on the shared episodes
(the same function serves ``safedrl compare`` and the studies' trials), evaluate a decider
that is not trained here, and run the training jobs in worker processes.

Like :mod:`safedrl.training`, it does not import ``envs`` or ``controllers``: a
:class:`TrainJob` carries its :class:`~safedrl.training.RunSpec`, whose env and backup makers
the caller chose (:mod:`safedrl.app` binds them), and controllers arrive already built.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from multiprocessing import resource_tracker
from typing import Any

import gymnasium as gym

from safedrl.agents import AGENTS
from safedrl.child_process import end_with_parent
from safedrl.decider import Decider
from safedrl.evaluation import EvalResult, evaluate
from safedrl.json_io import write_json
from safedrl.parallel_evaluation import DeciderOnEnv, evaluate_in_processes
from safedrl.residual import residual_name
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.shield import shield_name
from safedrl.training import RunSpec, train


@dataclass(frozen=True)
class TrainJob:
    """Train one agent with one seed, then certify it on the comparison's episodes."""

    token: str  # the decider's name in the comparison
    spec: RunSpec
    episodes: int
    seed: int  # episode i of the certification is reset with seed + i
    epsilon: float
    eval_envs: int = 1  # processes the certification's episodes are spread over
    # Non-empty: a line per periodic evaluation to stderr, starting with this label (progress
    # of a job trained in a worker process, where bars from several would interleave).
    eval_lines: str = ""


@dataclass(frozen=True)
class AgentOnEnv:
    """Builds, in an evaluation's worker process, a trained agent (from its tensors) on an env
    of its run, deployed as its config asks (shield, residual; :mod:`safedrl.parallel_evaluation`)."""

    spec: RunSpec
    state: dict[str, Any]

    def __call__(self) -> tuple[Decider, gym.Env]:
        env = self.spec.make_env()
        agent = AGENTS[self.spec.agent](env.observation_space, env.action_space,
                                        self.spec.config, self.spec.seed)
        agent.load_state_dict(self.state)
        return agent, env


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


def train_and_certify(job: TrainJob,
                      on_eval: Callable[[dict[str, float]], str | None] | None = None
                      ) -> SeedOutcome:
    """Train ``job.spec`` and evaluate the agent on the shared episodes; the evaluation is also
    written to ``certify.json`` in the run folder (``EvalResult.summary`` plus extras).
    ``on_eval`` is :func:`~safedrl.training.train`'s hook (a study's pruner stops a run there)."""
    start = time.perf_counter()
    if job.eval_lines:
        on_eval = _eval_line_printer(job, on_eval)
    run = train(job.spec, on_eval=on_eval)
    info: dict[str, Any] = {"status": run.status, "run_dir": str(job.spec.run_dir),
                            "train_steps": run.steps_done,
                            "train_wall_s": run.summary.get("wall_s"),
                            "stop_reason": run.summary.get("stop_reason"),
                            "interactions_to_convergence":
                                run.summary.get("interactions_to_convergence")}
    if run.status != "finished":  # a diverged agent has nothing left to certify
        info["wall_s"] = time.perf_counter() - start
        return SeedOutcome(job.token, job.spec.seed, None, run.metrics, info)
    if job.eval_envs > 1:
        result = evaluate_in_processes(AgentOnEnv(job.spec, run.agent.state_dict()),
                                       job.episodes, job.seed, job.eval_envs, job.token,
                                       job.spec.env)
    else:
        seed_everything(job.seed)
        env = job.spec.make_env()  # deployed as the config asks (shield, residual), as trained
        try:
            result = evaluate(run.agent, env, job.episodes, job.seed, job.token, job.spec.env)
        finally:
            env.close()
    result.extra.update({"kind": "agent", "agent": job.spec.agent, "train_seed": job.spec.seed,
                         "train_steps": run.steps_done, "run_dir": str(job.spec.run_dir),
                         "shield": shield_name(job.spec.config),
                         "residual": residual_name(job.spec.config)})
    write_json(job.spec.run_dir / "certify.json", result.summary(job.epsilon))
    info["wall_s"] = time.perf_counter() - start
    return SeedOutcome(job.token, job.spec.seed, result, run.metrics, info)


def _eval_line_printer(job: TrainJob,
                       then: Callable[[dict[str, float]], str | None] | None = None
                       ) -> Callable[[dict[str, float]], str | None]:
    """A line per evaluation to stderr, then the hook ``then`` (a study's pruner)."""
    start = time.perf_counter()

    def line(row: dict[str, float]) -> str | None:
        print(f"{job.eval_lines}step {int(row['step']):,}/{job.spec.steps:,}: return "
              f"{row['return_mean']:.1f}, {int(row['violations'])}/{int(row['episodes'])} "
              f"violating ({time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)
        return then(row) if then is not None else None

    return line


def evaluate_fixed(token: str, decider: Decider, env: gym.Env, episodes: int, seed: int,
                   env_name: str, extra: dict[str, Any], build: DeciderOnEnv | None = None,
                   processes: int = 1) -> SeedOutcome:
    """Evaluate a decider that is not trained here (a controller or a checkpoint); with
    ``build`` and ``processes`` > 1, over that many processes, each building its own."""
    start = time.perf_counter()
    if build is not None and processes > 1:
        result = evaluate_in_processes(build, episodes, seed, processes, token, env_name)
    else:
        seed_everything(seed)
        result = evaluate(decider, env, episodes, seed, token, env_name)
    result.extra.update(extra)
    result.extra.setdefault("shield", shield_name(getattr(decider, "config", None)))
    result.extra.setdefault("residual", residual_name(getattr(decider, "config", None)))
    return SeedOutcome(token, None, result, None,
                       {"status": "finished", "wall_s": time.perf_counter() - start})


def _quiet_exit(signum: int, frame: object) -> None:
    os._exit(130)  # no exit handlers: a half-finished torch import must not run its own


def _stopped_by_sigint(pool: ProcessPoolExecutor) -> bool:
    """Whether one of the broken pool's workers ended by its SIGINT exit (130): a Ctrl-C reached
    it (the terminal's reaches the whole group, and a worker can die of it before this process
    heeds its own), or its parent died. The pool then broke because of a stop, not an error."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for proc in processes:
        proc.join(timeout=10)  # the pool's manager terminates and joins the others
    return any(proc.exitcode == 130 for proc in processes)


def _worker_init(parent: int) -> None:
    """A training process of the pool, once its imports are done. It was spawned with SIGINT
    blocked (run_training), so that a Ctrl-C at the terminal while it still imported torch
    did not break the imports with a traceback; it is delivered now, if one came. Outside
    training, where it has nothing to keep (idle, starting, certifying), a SIGINT (a Ctrl-C, its
    parent's death) ends it at once; train() installs its own handler, which heeds the first
    stop and completes the run folder."""
    single_thread_torch()
    signal.signal(signal.SIGINT, _quiet_exit)
    end_with_parent(parent)  # a killed parent must not leave its jobs training
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """While the pool is alive, a SIGTERM (``timeout``, a scheduler) to this process stops it
    as a Ctrl-C does, so the jobs are told (below) instead of left training; where SIGTERM
    already has a handler (a study worker's) or this is not the main thread, that stays."""
    def stop(signum, frame) -> None:
        raise KeyboardInterrupt

    installed = (threading.current_thread() is threading.main_thread()
                 and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL)
    if installed:
        signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        if installed:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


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
    with _sigterm_as_interrupt(), ProcessPoolExecutor(
            max_workers=min(workers, total), mp_context=context, initializer=_worker_init,
            initargs=(os.getpid(),)) as pool_:
        # The workers start (at the submits) with SIGINT blocked, and inherit that; the pool's
        # resource tracker is started first, as its start unblocks it.
        resource_tracker.ensure_running()
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            futures: dict[Future, int] = {pool_.submit(train_and_certify, j): i
                                          for i, j in enumerate(jobs)}
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    try:
                        results[futures[fut]] = outcome = fut.result()
                    except BrokenProcessPool:
                        if _stopped_by_sigint(pool_):
                            raise KeyboardInterrupt from None
                        raise
                    if on_done is not None:
                        on_done(outcome, len(results), total)
        except KeyboardInterrupt:
            # Each worker is told with a SIGTERM: one in a job's training heeds it as a Ctrl-C
            # and completes its run folder (we wait for that; training heeds the first stop and
            # only notes later ones, such as a Ctrl-C at the terminal that reached it too); one
            # still starting, idle or certifying has nothing to keep, and ends at once.
            for proc in list(getattr(pool_, "_processes", {}).values()):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(proc.pid, signal.SIGTERM)
            pool_.shutdown(wait=True, cancel_futures=True)
            raise
    outcomes = [results[i] for i in range(total)]
    if any(o.interrupted for o in outcomes):
        raise KeyboardInterrupt
    return outcomes
