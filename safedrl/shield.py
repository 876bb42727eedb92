"""A safety shield in the Simplex architecture: a backup controller takes over near danger.

Before each step the shield looks at the margin the env reported for the current state
(``info["margin"]``, docs/design.md). Below ``threshold`` the backup decider takes over, and it
keeps the controls until the margin is back at ``release`` (``threshold`` plus a hysteresis; by
default the two are equal and the proposed action runs whenever the margin is at or above
``threshold``). The hysteresis is the Simplex architecture's recovery set: a learner that
heads straight for the danger set and a backup that turns it away, handing back at the same
margin, take turns at that edge for the rest of an episode; a backup that keeps the controls
until it has taken the system well clear gets it past the obstacle (the arm: docs/worlds.md).
Either way ``info["executed_action"]`` is what ran and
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
    def __init__(self, env: gym.Env, backup: Decider, threshold: float,
                 release: float | None = None):
        super().__init__(env)
        if not math.isfinite(threshold):
            raise ValueError(f"shield threshold must be finite, got {threshold}")
        release = threshold if release is None else float(release)
        if not (math.isfinite(release) and release >= threshold):
            raise ValueError(f"shield release must be finite and at least the threshold "
                             f"{threshold}, got {release}")
        self.backup = backup
        self.threshold = float(threshold)
        self.release = release
        self._engaged = False
        self.interventions = 0
        self.steps = 0
        self._obs: Any = None
        self._margin = math.inf

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        reset_decider(self.backup)
        self._obs, self._margin = obs, float(info.get("margin", math.inf))
        self._engaged = False
        return obs, info

    def step(self, action):
        if self._margin < self.threshold:
            self._engaged = True
        elif self._margin >= self.release:
            self._engaged = False
        take_over = self._engaged
        executed = self.backup.act(self._obs) if take_over else action
        obs, reward, terminated, truncated, info = self.env.step(executed)
        self.steps += 1
        self.interventions += take_over
        info["shield"] = 1.0 if take_over else 0.0
        info["executed_action"] = executed
        self._obs, self._margin = obs, float(info.get("margin", math.inf))
        return obs, reward, terminated, truncated, info
