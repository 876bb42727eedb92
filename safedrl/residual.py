"""Residual policy learning: the agent's action corrects a controller's instead of replacing it.

With ``residual="rule"`` (or any controller of the env) in an agent's config, each step runs
``clip(base(obs) + residual_scale · action)``: the base controller's command plus the agent's,
scaled, cut to the action space. The agent starts near the controller (its first actions are
small corrections) and learns what the controller gets wrong, instead of learning to fly from
nothing (Johannink et al. 2019, "Residual Reinforcement Learning for Robot Control"; Silver et
al. 2018, "Residual Policy Learning"). The agent learns from its own action, the correction:
the wrapper does not report the composed command as ``info["executed_action"]`` (a shield's
convention), so the learner's action and the env's stay in one space.

The base controller is part of the deployed decider: evaluations and ``compare`` run it too
(:mod:`safedrl.deployment`). It runs inside the env's step, so an evaluation's decision time
(the agent's ``act``) does not include it.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from safedrl.config import check
from safedrl.decider import Decider, reset_decider


def residual_name(config: Any) -> str:
    """The controller an agent config corrects (its ``residual`` field), or ""."""
    name = getattr(config, "residual", "none")
    return "" if name == "none" else name


def check_residual(cfg: Any) -> None:
    """The range checks of the residual fields every config that has them shares."""
    check(bool(cfg.residual.strip()), "residual must be 'none' or a controller name")
    check(math.isfinite(cfg.residual_scale) and cfg.residual_scale > 0,
          f"residual_scale must be positive, got {cfg.residual_scale}")


def residual_problem(config: Any, action_space: gym.Space) -> str:
    """Why ``config``'s residual cannot run on ``action_space``, or "" (a residual with a shield
    is refused by the config itself)."""
    name = residual_name(config)
    if not name:
        return ""
    if not isinstance(action_space, gym.spaces.Box):
        return f"residual={name!r} adds to a Box action; this env's actions are {action_space}"
    return ""


class ResidualAction(gym.Wrapper):
    """The env as a residual agent acts on it: ``base``'s action plus ``scale`` times the
    agent's, clipped to the action space."""

    def __init__(self, env: gym.Env, base: Decider, scale: float):
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"a residual needs a Box action space, got {env.action_space}")
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"residual scale must be positive, got {scale}")
        self.base = base
        self.scale = float(scale)
        self._low = env.action_space.low
        self._high = env.action_space.high
        self._obs: Any = None

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        reset_decider(self.base)
        self._obs = obs
        return obs, info

    def step(self, action):
        base = np.asarray(self.base.act(self._obs), dtype=np.float64)
        correction = self.scale * np.asarray(action, dtype=np.float64).reshape(base.shape)
        command = np.clip(base + correction, self._low, self._high).astype(
            self.env.action_space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(command)
        self._obs = obs
        return obs, reward, terminated, truncated, info
