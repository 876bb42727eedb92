"""Seeded evaluation episodes spread over processes, each with its own decider and env.

A certification of 100 episodes on highway-env takes minutes in one process; its episodes are
independent (episode i is reset with ``seed + i``, and the decider with its ``reset()``), so
they can run anywhere. Each worker process builds its decider and env once with a picklable
``build()`` (a controller reads the state of the env it was built with, so the two are built
together), plays a contiguous block of the episodes, and hands back their statistics; the
blocks are put back in episode order. A decider that acts deterministically (greedy agents,
controllers) gives the same per-episode results as :func:`safedrl.evaluation.evaluate` in one
process: ``tests/test_parallel_evaluation.py`` checks the episode table.

The decider's diagnostics that add up (``summed_diagnostics``) are summed over the processes; of the
others, those every process reports alike (a setting: the solver, the horizon) are kept, and those
that differ (a solver's time percentiles, which describe one process's share) are left out, as
:func:`safedrl.comparison.comparison_row` does over seeds. Decision times are those of every
decision, measured in the workers.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import gymnasium as gym
import numpy as np

from safedrl.cores import usable_cores
from safedrl.decider import Decider
from safedrl.evaluation import EvalResult, evaluate
from safedrl.seeding import seed_everything, single_thread_torch

# A picklable function that builds, in the process that calls it, a decider and its env.
DeciderOnEnv = Callable[[], tuple[Decider, gym.Env]]


def blocks(episodes: int, processes: int) -> list[range]:
    """Contiguous blocks of episode indices, one per process, sizes differing by at most 1."""
    processes = max(1, min(processes, episodes))
    size, extra = divmod(episodes, processes)
    out, start = [], 0
    for p in range(processes):
        stop = start + size + (p < extra)
        out.append(range(start, stop))
        start = stop
    return out


def _play(build: DeciderOnEnv, seed: int, indices: range) -> EvalResult:
    """A worker's share: the episodes ``indices``, reset with ``seed + i`` (contiguous)."""
    single_thread_torch()
    decider, env = build()
    try:
        seed_everything(seed)  # as the one-process evaluation does before its first episode
        return evaluate(decider, env, len(indices), seed + indices.start)
    finally:
        env.close()


def evaluate_in_processes(build: DeciderOnEnv, episodes: int, seed: int, processes: int,
                          name: str = "decider", env_name: str = "") -> EvalResult:
    """Evaluate ``build()``'s decider on ``episodes`` episodes seeded ``seed, seed + 1, …``,
    over up to ``processes`` spawned processes (one: in this process, exactly
    :func:`~safedrl.evaluation.evaluate`)."""
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    # More processes than cores buy nothing and each holds its own torch (hundreds of MB): a
    # 64-env run's certification would otherwise start 64.
    processes = min(processes, usable_cores())
    if processes <= 1 or episodes == 1:
        decider, env = build()
        try:
            seed_everything(seed)
            return evaluate(decider, env, episodes, seed, name, env_name)
        finally:
            env.close()
    parts = blocks(episodes, processes)
    # Spawned, not forked: a forked child inherits torch's thread pools and locks.
    with ProcessPoolExecutor(len(parts), mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(_play, [build] * len(parts), [seed] * len(parts), parts))
    stats = [ep for r in results for ep in r.episodes]
    times = np.concatenate([r.decision_seconds for r in results])
    summed = results[0].summed_diagnostics
    extra: dict[str, Any] = {}
    for key, first in results[0].extra.items():
        values = [r.extra.get(key) for r in results]
        if key in summed and all(isinstance(v, int) for v in values):
            extra[key] = sum(values)
        elif all(v == first for v in values):  # a setting (the solver, the horizon): all agree
            extra[key] = first
    return EvalResult(name, env_name or "env", seed, stats, times, extra, summed,
                      results[0].diagnostic_columns, results[0].constraint)
