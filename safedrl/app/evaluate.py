"""``safedrl eval``: one controller or checkpoint on seeded episodes."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym

from envs import EnvMaker
from safedrl.app.bind import env_maker
from safedrl.app.deciders import (
    DeciderOnItsEnv,
    decider_kind,
    deployed_env,
    load_decider,
    trained_env_setup,
)
from safedrl.errors import UsageError
from safedrl.evaluation import EvalResult, evaluate
from safedrl.parallel_evaluation import evaluate_in_processes
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.training import check_envs, check_episodes, check_out_folder, check_seed
from safedrl.vector import MAX_SUBPROCESSES
from safedrl.video import check_renders, check_video_support, recorded


def evaluate_decider(decider: str, env: str, episodes: int = 100, seed: int = 0,
                     options: Mapping[str, Any] | None = None, envs: int = 1, *,
                     env_options: Mapping[str, Any] | None = None,
                     imports: Iterable[str] = (), video: str | Path | None = None,
                     video_episodes: int | None = None) -> EvalResult:
    """Evaluate a controller (with its ``options``) or a checkpoint on ``episodes`` episodes
    seeded ``seed, seed + 1, …``, behind the shield its config asks for, spread over ``envs``
    processes (each with its own env and decider; the same episodes either way); its
    ``summary(ε)`` is the row ``safedrl eval`` prints.

    The env is made with ``env_options`` after importing ``imports``; a checkpoint's env gets
    the options and imports it was trained with first, which ``env_options`` override key by
    key. With ``video`` (a new or empty folder) the first ``video_episodes`` episodes (all by
    default) are recorded there, one MP4 each, in this process."""
    check_episodes(episodes)
    check_seed(seed)
    check_envs(envs, limit=MAX_SUBPROCESSES)
    if video_episodes is not None and video is None:
        raise UsageError("--video-episodes needs --video DIR")
    if video is not None:
        if envs > 1:
            raise UsageError("--video records the episodes in this process: use --envs 1")
        if video_episodes is not None and not 1 <= video_episodes <= episodes:
            raise UsageError(f"--video-episodes must lie in [1, {episodes}] (the episodes), "
                             f"got {video_episodes}")
        check_video_support()
        check_out_folder(video, "video folder", "--video")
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
    world = maker(env) if video is None else _rendering(maker, env)
    try:  # built here first, so that a bad name, option or checkpoint fails in one line
        ready, extra = load_decider(decider, env, world, options)
        if video is not None:
            check_renders(world, env)
            world = recorded(world, video, video_episodes or episodes,
                             Path(decider).stem if decider_kind(decider)[0] == "checkpoint"
                             else decider)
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
    if video is not None:
        result.extra["videos"] = sorted(str(f) for f in Path(video).glob("*.mp4"))
    return result


def _rendering(maker: EnvMaker, env: str) -> gym.Env:
    try:
        return maker(env, render_mode="rgb_array")
    except (ValueError, TypeError) as exc:  # an env without an rgb_array mode refuses it
        raise UsageError(f"--video: {env} does not render frames: {exc}") from None


__all__ = ["evaluate_decider"]
