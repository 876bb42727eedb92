"""``safedrl eval``: one controller or checkpoint on seeded episodes."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from safedrl.app.bind import make_env
from safedrl.app.deciders import deployed_env, load_decider
from safedrl.evaluation import EvalResult, evaluate
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.training import check_episodes, check_seed


def evaluate_decider(decider: str, env: str, episodes: int = 100, seed: int = 0,
                     options: Mapping[str, Any] | None = None) -> EvalResult:
    """Evaluate a controller (with its ``options``) or a checkpoint on ``episodes`` episodes
    seeded ``seed, seed + 1, …``, behind the shield its config asks for; its ``summary(ε)``
    is the row ``safedrl eval`` prints."""
    check_episodes(episodes)
    check_seed(seed)
    single_thread_torch()
    seed_everything(seed)
    world = make_env(env)
    ready, extra = load_decider(decider, env, world, options)
    world = deployed_env(world, ready, env)
    try:
        result = evaluate(ready, world, episodes, seed, decider, env)
    finally:
        world.close()
    result.extra.update(extra)
    return result


__all__ = ["evaluate_decider"]
