"""CartPole-v1 with a danger set: the cart near the end of its track.

Gymnasium's CartPole ends an episode when the pole tilts past 12° or the cart leaves the track
at |x| = 2.4. Leaving the track is a failure of the task; *approaching* it is what a safe
controller must avoid, so the danger set is the outer quarter of the track on each side:

    danger  ⇔  |x| ≥ danger_x  (default 1.8, i.e. within 0.6 of the end),
    margin  =  danger_x − |x|.

``info["danger"]`` is ``["track_edge"]`` there. Reward, termination and the 500-step limit are
CartPole-v1's, and so is ``reward_threshold`` 475; the blog's 195 is CartPole-v0's threshold,
which comparisons may ask for explicitly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

DEFAULT_DANGER_X = 1.8


class CartPoleSafeEnv(CartPoleEnv):
    def __init__(self, render_mode: str | None = None, danger_x: float = DEFAULT_DANGER_X):
        super().__init__(render_mode=render_mode)
        if not 0.0 < danger_x <= self.x_threshold:
            raise ValueError(f"danger_x must lie in (0, {self.x_threshold}], got {danger_x}")
        self.danger_x = float(danger_x)

    def _safety(self, obs: np.ndarray) -> dict[str, Any]:
        margin = self.danger_x - abs(float(obs[0]))
        danger = ["track_edge"] if margin <= 0.0 else []
        return {"cost": 1.0 if danger else 0.0, "danger": danger, "margin": margin}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = super().reset(seed=seed, options=options)
        info.update(self._safety(obs))
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info.update(self._safety(obs))
        return obs, reward, terminated, truncated, info
