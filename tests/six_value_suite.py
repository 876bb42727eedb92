"""A package in the shape of Safety-Gymnasium, for tests/test_third_party_envs.py: a registry of
its own (not gymnasium's), a ``make`` function, and envs whose ``step`` returns six values,
the cost apart from the reward. Safety-Gymnasium itself pins gymnasium 0.28 and needs MuJoCo,
so it cannot be installed beside this project; its conventions can be."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

registry: dict[str, type[gym.Env]] = {}


class PuddleWalk(gym.Env):
    """A walk on a line from 0: +1 per step right; a cost of 1 per step inside the puddle
    [3, 5]; the episode ends at 8 or after 20 steps."""

    def __init__(self, puddle_cost: float = 1.0):
        self.observation_space = spaces.Box(-10.0, 10.0, (1,), np.float32)
        self.action_space = spaces.Discrete(2)  # 0: left, 1: right
        self.puddle_cost = puddle_cost
        self.x = 0
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.x, self.t = 0, 0
        return np.array([self.x], np.float32), {}

    def step(self, action: Any):
        self.x += 1 if int(action) == 1 else -1
        self.t += 1
        cost = self.puddle_cost if 3 <= self.x <= 5 else 0.0
        reward = 1.0 if int(action) == 1 else 0.0
        return (np.array([self.x], np.float32), reward, cost, self.x >= 8, self.t >= 20,
                {"x": self.x})


registry["PuddleWalk-v0"] = PuddleWalk


def make(env_id: str, **kwargs: Any) -> gym.Env:
    return registry[env_id](**kwargs)
