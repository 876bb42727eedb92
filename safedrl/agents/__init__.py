"""The agent registry: name → agent class. Adding an agent is one file plus one line here."""

from __future__ import annotations

from safedrl.agents.base import Agent
from safedrl.agents.dqn import DQN
from safedrl.agents.ppo import PPO

AGENTS: dict[str, type[Agent]] = {
    "dqn": DQN,
    "ppo": PPO,
}

__all__ = ["AGENTS", "Agent"]
