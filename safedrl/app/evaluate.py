"""``safedrl eval``: one controller or checkpoint on seeded episodes."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from safedrl.app.bind import make_env
from safedrl.app.deciders import DeciderOnItsEnv, deployed_env, load_decider
from safedrl.evaluation import EvalResult, evaluate
from safedrl.parallel_evaluation import evaluate_in_processes
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.training import check_envs, check_episodes, check_seed
from safedrl.vector import MAX_SUBPROCESSES


def evaluate_decider(decider: str, env: str, episodes: int = 100, seed: int = 0,
                     options: Mapping[str, Any] | None = None, envs: int = 1) -> EvalResult:
    """Evaluate a controller (with its ``options``) or a checkpoint on ``episodes`` episodes
    seeded ``seed, seed + 1, …``, behind the shield its config asks for, spread over ``envs``
    processes (each with its own env and decider; the same episodes either way); its
    ``summary(ε)`` is the row ``safedrl eval`` prints."""
    check_episodes(episodes)
    check_seed(seed)
    check_envs(envs, limit=MAX_SUBPROCESSES)
    single_thread_torch()
    seed_everything(seed)
    world = make_env(env)
    try:  # built here first, so that a bad name, option or checkpoint fails in one line
        ready, extra = load_decider(decider, env, world, options)
        if envs > 1:
            result = evaluate_in_processes(DeciderOnItsEnv(decider, env, dict(options or {})),
                                           episodes, seed, envs, decider, env)
        else:
            world = deployed_env(world, ready, env)
            result = evaluate(ready, world, episodes, seed, decider, env)
    finally:
        world.close()
    result.extra.update(extra)
    return result


__all__ = ["evaluate_decider"]
