"""Safeguard: PPO under the chance constraint P(episode enters the danger set) ≤ ε.

The survey's safe on-policy agent, made exact:

- **Cost.** Each step's danger cost becomes the increment of the episode's violation indicator
  (1 at the first step in danger, else 0; :class:`safedrl.safety.ViolationIndicator`), so the
  cost critic V_c(s) estimates the (discounted) probability of a violation from s.
- **Critics.** The two-headed critic of :mod:`safedrl.agents.ppo` learns V_r and V_c; GAE gives
  A_r and A_c.
- **Multiplier.** Before each policy update a PID Lagrangian (:mod:`safedrl.lagrange`, Stooke
  et al. 2020) is fed the fraction of the rollout's finished training episodes that violated,
  against the limit ε; λ ≥ 0.
- **Policy.** PPO's clipped surrogate on the penalised advantage (A_r − λ A_c) / (1 + λ): as λ
  grows the policy cares more about the cost, and the division keeps the step size in scale.
- **Shield (optional).** ``shield=rule`` (or ``mpc``, or a controller's name) runs the env's
  backup controller whenever ``info["margin"]`` is below ``shield_margin`` (a Simplex
  architecture; :mod:`safedrl.shield`); the policy learns from the executed actions and the
  interventions are counted in training and in evaluation.

Defaults are the survey's settings: γ 0.99, actor lr 1e-3, critic lr 1e-2, two hidden ReLU
layers (64 units; the survey gives no width), ε 0.05. The rest is PPO's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.config import check
from safedrl.lagrange import PIDLagrangian
from safedrl.safety import ViolationIndicator


@dataclass(frozen=True)
class SafeguardConfig(PPOConfig):
    activation: str = "relu"
    lr: float = 1e-3  # the actor's
    critic_lr: float = 1e-2
    epsilon: float = 0.05  # the constraint: P(violation) ≤ ε
    pid_kp: float = 1.0
    pid_ki: float = 0.5
    pid_kd: float = 0.0
    max_multiplier: float = 100.0
    shield: str = "none"  # "none", "rule", "mpc" or a controller name
    shield_margin: float = 0.2  # the backup acts while info["margin"] is below this

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.critic_lr > 0, f"critic_lr must be positive, got {self.critic_lr}")
        check(0.0 < self.epsilon < 1.0, f"epsilon must lie in (0, 1), got {self.epsilon}")
        check(min(self.pid_kp, self.pid_ki, self.pid_kd) >= 0, "PID gains must be >= 0")
        check(self.max_multiplier >= 0, "max_multiplier must be >= 0")
        check(bool(self.shield.strip()), "shield must be 'none' or a controller name")


class Safeguard(PPO):
    name = "safeguard"
    Config = SafeguardConfig

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: SafeguardConfig | None = None, seed: int = 0):
        super().__init__(observation_space, action_space, config or SafeguardConfig(), seed)
        cfg = self.config
        critic = list(self.net.v.parameters())
        critic_ids = {id(p) for p in critic}
        actor = [p for p in self.net.parameters() if id(p) not in critic_ids]
        self.optimizer = torch.optim.Adam([{"params": actor, "lr": cfg.lr},
                                           {"params": critic, "lr": cfg.critic_lr}],
                                          eps=1e-5, fused=True)
        self.lagrangian = PIDLagrangian(cfg.pid_kp, cfg.pid_ki, cfg.pid_kd, limit=cfg.epsilon,
                                        max_multiplier=cfg.max_multiplier)
        self.indicator = ViolationIndicator()
        self.measured_cost = float("nan")

    def observe(self, obs, action, reward, cost, next_obs, terminated, truncated
                ) -> dict[str, float]:
        first_entry = self.indicator(cost, terminated or truncated)
        return super().observe(obs, action, reward, first_entry, next_obs, terminated,
                               truncated)

    def update(self) -> dict[str, float]:
        rate = self.indicator.take_rate()
        if rate is not None:  # no episode finished in this rollout: keep λ
            self.measured_cost = rate
            self.lagrangian.update(rate)
        logs = super().update()
        logs.update({"lagrange_multiplier": self.lagrangian.multiplier,
                     "lagrange_integral": self.lagrangian.integral,
                     "measured_violation_rate": self.measured_cost})
        return logs

    def advantages(self, data: dict[str, np.ndarray]) -> np.ndarray:
        lam = self.lagrangian.multiplier
        return ((data["advantages"] - lam * data["cost_advantages"]) / (1.0 + lam)
                ).astype(np.float32)

    def extra_state(self) -> dict[str, torch.Tensor]:
        state = super().extra_state()
        for key, value in self.lagrangian.state().items():
            state[f"lagrange_{key}"] = torch.tensor(value, dtype=torch.float64)
        return state

    def load_extra_state(self, state: dict[str, Any]) -> None:
        super().load_extra_state(state)
        keys = self.lagrangian.state()
        if all(f"lagrange_{k}" in state for k in keys):
            self.lagrangian.load({k: float(state[f"lagrange_{k}"]) for k in keys})
