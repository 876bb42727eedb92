"""The source blog's rule-based CartPole controller, exactly as it reasons.

If the pole leans right past 0.01 rad push right, if it leans left past −0.01 rad push left;
inside that band push the way the pole is turning: right when the angular velocity is
positive, else left.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from controllers.options import NoOptions

PUSH_LEFT, PUSH_RIGHT = 0, 1
ANGLE_BAND = 0.01  # rad


class CartPoleRuleController:
    kind = "rule"
    envs = ("safedrl/CartPoleSafe-v0", "CartPole-v1", "CartPole-v0")
    Options = NoOptions

    def __init__(self, env: gym.Env | None = None, options: NoOptions | None = None):
        self.env = env

    def act(self, obs: Any, explore: bool = False) -> int:
        angle, angular_velocity = float(obs[2]), float(obs[3])
        if angle > ANGLE_BAND:
            return PUSH_RIGHT
        if angle < -ANGLE_BAND:
            return PUSH_LEFT
        return PUSH_RIGHT if angular_velocity > 0 else PUSH_LEFT
