"""The worlds, registered with gymnasium under ``safedrl/…``, and their short aliases.

Every env here reports the cost fields of docs/design.md in ``info``: ``cost``, ``danger``,
``margin``. :func:`make_env` takes an alias or any gymnasium id; a third-party env without a danger
set is wrapped in :class:`safedrl.safety.CostWrapper`, so it reports zero cost and infinite margin.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from safedrl.errors import UsageError
from safedrl.safety import CostWrapper

# alias → (gymnasium id, entry point, registration kwargs)
ENVS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "cartpole": ("safedrl/CartPoleSafe-v0", "envs.cartpole:CartPoleSafeEnv",
                 {"max_episode_steps": 500, "reward_threshold": 475.0}),
    "arm": ("safedrl/PlanarArm-v0", "envs.arm:ArmEnv",
            {"max_episode_steps": 200, "reward_threshold": 15.0}),
    "drone": ("safedrl/DroneHover-v0", "envs.drone:DroneHoverEnv",
              {"max_episode_steps": 150, "reward_threshold": -30.0}),
    # highway-env's scenarios; envs/highway.py gives each reward_threshold's reasoning
    "highway": ("safedrl/Highway-v0", "envs.highway:SafeHighwayEnv",
                {"reward_threshold": 20.0}),
    "highway-continuous": ("safedrl/HighwayContinuous-v0",
                           "envs.highway:SafeHighwayContinuousEnv", {"reward_threshold": 105.0}),
    "merge": ("safedrl/Merge-v0", "envs.highway:SafeMergeEnv", {"reward_threshold": 11.0}),
    "merge-continuous": ("safedrl/MergeContinuous-v0", "envs.highway:SafeMergeContinuousEnv",
                         {"reward_threshold": 56.0}),
    "intersection": ("safedrl/Intersection-v0", "envs.highway:SafeIntersectionEnv",
                     {"reward_threshold": 2.9}),
    "intersection-continuous": ("safedrl/IntersectionContinuous-v0",
                                "envs.highway:SafeIntersectionContinuousEnv",
                                {"reward_threshold": 15.0}),
    "roundabout": ("safedrl/Roundabout-v0", "envs.highway:SafeRoundaboutEnv",
                   {"reward_threshold": 8.6}),
    "roundabout-continuous": ("safedrl/RoundaboutContinuous-v0",
                              "envs.highway:SafeRoundaboutContinuousEnv",
                              {"reward_threshold": 44.0}),
    # The highway world as arrays over K envs (envs/batched_highway): same scenario, same
    # thresholds; `--envs K` makes one engine of K envs through its vector entry point.
    "highway-batched": ("safedrl/HighwayBatched-v0", "envs.batched_highway.envs:make_discrete",
                        {"reward_threshold": 20.0,
                         "vector_entry_point": "envs.batched_highway.envs:make_discrete_vector"}),
    "highway-batched-continuous": (
        "safedrl/HighwayBatchedContinuous-v0", "envs.batched_highway.envs:make_continuous",
        {"reward_threshold": 105.0,
         "vector_entry_point": "envs.batched_highway.envs:make_continuous_vector"}),
}

OWN_IDS = {env_id for env_id, _, _ in ENVS.values()}


def _register() -> None:
    for env_id, entry_point, kwargs in ENVS.values():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, **kwargs)


_register()


def resolve_env_id(name: str) -> str:
    """Alias or gymnasium id → gymnasium id; a UsageError naming the choices otherwise."""
    if name in ENVS:
        return ENVS[name][0]
    if name in gym.registry:
        return name
    raise UsageError(f"unknown env {name!r}; allowed: the aliases {', '.join(ENVS)}, "
                     "or any registered gymnasium id such as CartPole-v1")


def alias_of(env_id: str) -> str:
    """The short alias of one of our ids, else the id itself (for run folder names)."""
    for alias, (own_id, _, _) in ENVS.items():
        if own_id == env_id:
            return alias
    return env_id.replace("/", "_")


def make_env(name: str, **kwargs: Any) -> gym.Env:
    """Make an env by alias or id, with the cost fields guaranteed in ``info``."""
    env_id = resolve_env_id(name)
    try:
        env = gym.make(env_id, **kwargs)
    except TypeError as exc:
        raise UsageError(f"bad env option for {name!r}: {exc}") from None
    return env if env_id in OWN_IDS else CostWrapper(env)
