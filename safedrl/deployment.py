"""The env as an agent is deployed on it: on top of the controller it corrects
(:mod:`safedrl.residual`) or behind the shield that guards it (:mod:`safedrl.shield`), as its
config asks. Training, evaluation and ``compare`` all build the agent's env here, so an agent
is always measured as it was trained.

The core never imports ``controllers``: whoever builds the run passes a ``ControllerMaker`` in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym

from safedrl.decider import Decider
from safedrl.residual import ResidualAction, residual_name
from safedrl.shield import Shield, shield_name

# (controller name, env id, unwrapped env) → a decider: how a deployment gets its controllers
# without the core importing ``controllers``.
ControllerMaker = Callable[[str, str, gym.Env], Decider]


def deployed_controllers(config: Any) -> tuple[str, ...]:
    """The controllers ``config``'s deployment runs beside the agent: its residual's base and
    its shield's backup, where it has them."""
    return tuple(name for name in (residual_name(config), shield_name(config)) if name)


def deployment_label(config: Any) -> str:
    """What ``config`` deploys beside the agent, as its settings read (for messages):
    ``residual='rule' and shield='mpc'``, or ""."""
    return " and ".join(f"{field}={name!r}" for field, name in
                        (("residual", residual_name(config)), ("shield", shield_name(config)))
                        if name)


def deploy(env: gym.Env, config: Any, env_id: str, maker: ControllerMaker) -> gym.Env:
    """``env`` as an agent with ``config`` acts on it."""
    residual = residual_name(config)
    if residual:
        env = ResidualAction(env, maker(residual, env_id, env.unwrapped),
                             float(config.residual_scale))
    shield = shield_name(config)
    if shield:
        margin = float(config.shield_margin)
        env = Shield(env, maker(shield, env_id, env.unwrapped), margin,
                     margin + float(getattr(config, "shield_hysteresis", 0.0)))
    return env
