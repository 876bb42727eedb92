"""The agent registry: name → agent class. Adding an agent is one file plus one line here."""

from __future__ import annotations

from safedrl.agents.base import Agent
from safedrl.agents.dqn import DQN
from safedrl.agents.ppo import PPO
from safedrl.agents.safeguard import Safeguard
from safedrl.agents.td3 import TD3
from safedrl.agents.trace import TRACE
from safedrl.agents.trpo import TRPO

AGENTS: dict[str, type[Agent]] = {
    "dqn": DQN,
    "ppo": PPO,
    "safeguard": Safeguard,
    "trace": TRACE,
    "td3": TD3,
    "trpo": TRPO,
}

__all__ = ["AGENTS", "Agent"]
