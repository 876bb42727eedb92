"""What every agent is to the training loop, evaluation and checkpoints.

An agent file holds one algorithm and its config. The training loop owns the env, logging and
checkpoint plumbing and drives the agent through three calls:

- ``act(obs, explore)``: the decider protocol; with ``explore=True`` it samples and remembers
  what it needs of the decision (log-probability, value) for the next ``observe``;
- ``observe(obs, action, reward, cost, next_obs, terminated, truncated)``: one env step's
  outcome; the agent stores it and updates itself when its schedule says so, returning the
  update's scalar diagnostics (empty when it did not update);
- ``state_dict()`` / ``load_state_dict()``: tensors only, for ``weights_only=True`` checkpoints.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn


class Agent(ABC):
    name: ClassVar[str]
    Config: ClassVar[type]
    # Named presets: preset name → field overrides, each documented in the agent's module.
    presets: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, config: Any,
                 seed: int = 0):
        problem = self.unsupported(observation_space, action_space)
        if problem:
            raise ValueError(problem)
        self.observation_space = observation_space
        self.action_space = action_space
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    # The action spaces the agent acts in; an agent with narrower needs (DQN, TD3) checks
    # them first in its own unsupported, with its own advice.
    action_spaces: tuple[type[gym.Space], ...] = (gym.spaces.Discrete, gym.spaces.Box)

    @classmethod
    def unsupported(cls, observation_space: gym.Space, action_space: gym.Space) -> str | None:
        """Why this agent cannot run on these spaces, or None when it can."""
        if not isinstance(action_space, cls.action_spaces):
            names = " or ".join(t.__name__ for t in cls.action_spaces)
            return f"{cls.name} needs a {names} action space, got {action_space}"
        if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
            return f"{cls.name} needs a flat Box observation space, got {observation_space}"
        return None

    @abstractmethod
    def act(self, obs: Any, explore: bool = False) -> Any: ...

    @abstractmethod
    def observe(self, obs: Any, action: Any, reward: float, cost: float, next_obs: Any,
                terminated: bool, truncated: bool) -> dict[str, float]: ...

    @abstractmethod
    def modules(self) -> dict[str, nn.Module]:
        """The networks that define the agent (saved and restored)."""

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimizers whose state is saved with the networks (to resume training)."""
        return {}

    def extra_state(self) -> dict[str, torch.Tensor]:
        """Scalars of the agent's own (steps taken, exploration rate …) as tensors."""
        return {}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return {
            "modules": {k: m.state_dict() for k, m in self.modules().items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
            "extra": self.extra_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        modules = self.modules()
        saved = state["modules"]
        if set(saved) != set(modules):
            raise ValueError(f"checkpoint holds networks {sorted(saved)}, "
                             f"this agent has {sorted(modules)}")
        for key, module in modules.items():
            module.load_state_dict(saved[key])
        for key, opt in self.optimizers().items():
            if key in state.get("optimizers", {}):
                opt.load_state_dict(state["optimizers"][key])
        self.load_extra_state(state.get("extra", {}))


def obs_tensor(obs: Any) -> torch.Tensor:
    """One observation as a float32 batch of one."""
    return torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
