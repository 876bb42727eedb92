"""``safedrl eval``: one controller or checkpoint on seeded episodes."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from typing import Any

from safedrl.app.bind import env_maker
from safedrl.app.deciders import DeciderOnItsEnv, deployed_env, load_decider, trained_env_setup
from safedrl.evaluation import EvalResult, evaluate
from safedrl.parallel_evaluation import evaluate_in_processes
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.training import check_envs, check_episodes, check_seed
from safedrl.vector import MAX_SUBPROCESSES


def evaluate_decider(decider: str, env: str, episodes: int = 100, seed: int = 0,
                     options: Mapping[str, Any] | None = None, envs: int = 1, *,
                     env_options: Mapping[str, Any] | None = None,
                     imports: Iterable[str] = ()) -> EvalResult:
    """Evaluate a controller (with its ``options``) or a checkpoint on ``episodes`` episodes
    seeded ``seed, seed + 1, …``, behind the shield its config asks for, spread over ``envs``
    processes (each with its own env and decider; the same episodes either way); its
    ``summary(ε)`` is the row ``safedrl eval`` prints.

    The env is made with ``env_options`` after importing ``imports``; a checkpoint's env gets
    the options and imports it was trained with first, which ``env_options`` override key by
    key."""
    check_episodes(episodes)
    check_seed(seed)
    check_envs(envs, limit=MAX_SUBPROCESSES)
    given = dict(env_options or {})
    imports = list(imports)
    trained = trained_env_setup(decider)
    if trained is not None:
        imports = [*trained["imports"], *(m for m in imports if m not in trained["imports"])]
        kept = {k: v for k, v in trained["options"].items() if k not in given}
        if kept:
            print("safedrl: evaluating with the env options it was trained with: "
                  + ", ".join(f"{k}={v}" for k, v in kept.items())
                  + " (--env-set KEY=VALUE to change one)", file=sys.stderr)
        given = {**trained["options"], **given}
    maker = env_maker(env, given, imports)
    single_thread_torch()
    seed_everything(seed)
    world = maker(env)
    try:  # built here first, so that a bad name, option or checkpoint fails in one line
        ready, extra = load_decider(decider, env, world, options)
        if envs > 1:
            result = evaluate_in_processes(DeciderOnItsEnv(decider, env, dict(options or {}),
                                                           maker),
                                           episodes, seed, envs, decider, env)
        else:
            world = deployed_env(world, ready, env)
            result = evaluate(ready, world, episodes, seed, decider, env)
    finally:
        world.close()
    result.extra.update(extra)
    if maker.options:
        result.extra["env_options"] = dict(maker.options)
    return result


__all__ = ["evaluate_decider"]
