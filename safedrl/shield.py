"""A safety shield in the Simplex architecture: a backup controller takes over near danger.

Before each step the shield looks at the margin the env reported for the current state
(``info["margin"]``, docs/design.md). At or above ``threshold`` the proposed action runs; below it
the backup decider acts instead. Either way ``info["executed_action"]`` is what ran and
``info["shield"]`` is 1.0 on a step the backup took, so a learner can learn from what was
executed and reports can count interventions.

The core never imports ``controllers``: :mod:`safedrl.deployment` is handed the backup decider.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym

from safedrl.decider import Decider, reset_decider


def shield_name(config: Any) -> str:
    """The backup controller an agent config asks for (its ``shield`` field), or ""."""
    name = getattr(config, "shield", "none")
    return "" if name == "none" else name


class Shield(gym.Wrapper):
    def __init__(self, env: gym.Env, backup: Decider, threshold: float):
        super().__init__(env)
        if not math.isfinite(threshold):
            raise ValueError(f"shield threshold must be finite, got {threshold}")
        self.backup = backup
        self.threshold = float(threshold)
        self.interventions = 0
        self.steps = 0
        self._obs: Any = None
        self._margin = math.inf

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        reset_decider(self.backup)
        self._obs, self._margin = obs, float(info.get("margin", math.inf))
        return obs, info

    def step(self, action):
        take_over = self._margin < self.threshold
        executed = self.backup.act(self._obs) if take_over else action
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self.steps += 1
        self.interventions += take_over
        info["shield"] = 1.0 if take_over else 0.0
        info["executed_action"] = executed
        self._obs, self._margin = obs, float(info.get("margin", math.inf))
        return obs, reward, terminated, truncated, info
