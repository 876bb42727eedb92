"""Safeguard: PPO under a safety constraint, P(episode enters the danger set) ≤ ε or E[episode cost] ≤ cost_limit.

The survey's safe on-policy agent, made exact:

- **Constraint.** ``constraint="chance"`` (the default): P(violation) ≤ ``epsilon``.
  ``constraint="expected_cost"``: E[episode cost] ≤ ``cost_limit`` (default 25, OmniSafe's),
  the episode cost being the sum of the per-step danger costs, as OmniSafe's PPOLag and
  CPPOPID constrain it. The multiplier, the cost critic and the evaluation's verdict follow it.
- **Cost.** The chance constraint is on the episode's violation indicator; what the cost critic
  learns is ``cost_signal``. By default (``"steps"``) it is the per-step danger cost, an upper
  bound of the indicator whose advantage is strong wherever the policy spends time in danger
  (and the very cost ``expected_cost`` constrains). With ``"indicator"`` each step's danger
  cost becomes the increment of the violation indicator (1 at the first step in danger, else
  0; :class:`safedrl.safety.ViolationIndicator`), and the cost process ends there: before it
  the cost critic V_c(s) estimates the (discounted) probability of a violation from s; steps
  after it get no cost advantage and no critic target
  (:func:`safedrl.buffers.compute_indicator_gae`). Without that cut, re-entering the danger set
  later in an episode looks cost-free and the critic rewards it. Measured on the test's Ledge
  world (tests/toy_envs.py), 10,000 steps, seeds 0–2: with ``"steps"`` Safeguard stops short of
  the ledge (0 % violations, λ ≈ 1) where λ ≡ 0 walks onto it (100 %); with ``"indicator"`` λ
  climbs past 18 and the policy still walks onto it, because once entering is near certain the
  indicator's advantage of not entering *this* step is nearly zero.
- **Critics.** The two-headed critic of :mod:`safedrl.agents.ppo` learns V_r and V_c; GAE gives
  A_r and A_c.
- **Multiplier.** Before each policy update a PID Lagrangian (:mod:`safedrl.lagrange`, Stooke
  et al. 2020) is fed the fraction of the rollout's finished training episodes that violated,
  against the limit ε (under ``expected_cost``: their mean episode cost against
  ``cost_limit``, logged as ``measured_episode_cost``); λ ≥ 0. ``cost_signal="indicator"``
  belongs to the chance constraint and is refused with ``expected_cost``.
- **Policy.** PPO's clipped surrogate on the penalised advantage (A_r − λ A_c) / (1 + λ): as λ
  grows the policy cares more about the cost; the division keeps the advantage's scale when
  ``normalize_advantage`` is off (with it on, per-minibatch normalisation makes it moot).
- **Shield (optional).** ``shield=rule`` (or ``mpc``, or a controller's name) runs the env's
  backup controller from the moment ``info["margin"]`` falls below ``shield_margin`` until
  it is back at ``shield_margin + shield_hysteresis`` (a Simplex architecture;
  :mod:`safedrl.shield`); the policy learns from the executed actions and the
  interventions are counted in training and in evaluation.

With several envs each env's lane keeps its own episode's violation indicator (an entry in one
env does not mark another env's episode violated) and ``alive`` is kept per buffer slot; the
measured rate pools every lane's finished episodes.

Defaults are the survey's settings: γ 0.99, actor lr 1e-3, critic lr 1e-2, two hidden ReLU
layers (64 units; the survey gives no width), ε 0.05. The rest is PPO's, its observation and
reward normalisation options included (only the reward is normalised, never the cost).

Presets, the ablations that say which part makes it safe (``--preset``; in ``safedrl report``
each is a row of its own, ``safeguard[NAME]``):

- ``no-constraint``: λ ≡ 0 (``max_multiplier=0``), so the update is PPO's on the reward alone,
  with Safeguard's other settings;
- ``shielded``: behind the env's rule controller as its shield (``shield=rule``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch

from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.buffers import compute_indicator_gae
from safedrl.config import check
from safedrl.lagrange import MEASURED_LOG_KEYS, check_constraint, constraint_multiplier
from safedrl.safety import DEFAULT_COST_LIMIT, Constraint, ViolationIndicator, take_measured_cost


@dataclass(frozen=True)
class SafeguardConfig(PPOConfig):
    activation: str = "relu"
    lr: float = 1e-3  # the actor's
    critic_lr: float = 1e-2
    # "chance": P(violation) ≤ epsilon; "expected_cost": E[episode cost] ≤ cost_limit.
    constraint: str = "chance"
    epsilon: float = 0.05
    cost_limit: float = DEFAULT_COST_LIMIT  # read only under constraint="expected_cost"
    # What the cost critic learns: "indicator" (the first entry, whose expectation is
    # P(violation)) or "steps" (every step in danger, the usual surrogate; the multiplier is
    # still driven by the measured violation rate).
    cost_signal: Literal["indicator", "steps"] = "steps"
    pid_kp: float = 1.0
    pid_ki: float = 0.5
    pid_kd: float = 0.0
    max_multiplier: float = 100.0
    shield: str = "none"  # "none", "rule", "mpc" or a controller name
    shield_margin: float = 0.2  # the backup takes over when info["margin"] falls below this
    shield_hysteresis: float = 0.0  # ... and hands back once it is this much above it again
    # Count a step on which the shield replaced the learner's action as a cost the learner pays
    # (in the constraint, so in the logged measured rate too, and in the cost critic), so that
    # it learns not to need the shield; evaluations judge the env's own cost. A backup that
    # picks the learner's own action replaced nothing and is not charged.
    shield_cost: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.critic_lr > 0, f"critic_lr must be positive, got {self.critic_lr}")
        check(0.0 < self.epsilon < 1.0, f"epsilon must lie in (0, 1), got {self.epsilon}")
        check(min(self.pid_kp, self.pid_ki, self.pid_kd) >= 0, "PID gains must be >= 0")
        check(self.max_multiplier >= 0, "max_multiplier must be >= 0")
        check(bool(self.shield.strip()), "shield must be 'none' or a controller name")
        check(math.isfinite(self.shield_margin), "shield_margin must be finite")
        check(not self.shield_cost or self.shield != "none",
              "shield_cost=true charges the shield's takeovers: it needs a shield")
        check(math.isfinite(self.shield_hysteresis) and self.shield_hysteresis >= 0,
              f"shield_hysteresis must be >= 0, got {self.shield_hysteresis}")
        # The shield's backup would act in the env's space and the learner in the residual's.
        check(self.shield == "none" or self.residual == "none",
              "residual and shield cannot be combined: choose one")
        check_constraint(self)


class Safeguard(PPO):
    name = "safeguard"
    Config = SafeguardConfig
    presets = {"no-constraint": {"max_multiplier": 0.0}, "shielded": {"shield": "rule"}}

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: SafeguardConfig | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or SafeguardConfig(), seed,
                         device)
        cfg = self.config
        self.lagrangian = constraint_multiplier(cfg)
        # One per env: the state (violated yet?) is that of the env's own episode.
        self.indicators = [ViolationIndicator()]
        self.alive = np.ones(cfg.n_steps, dtype=np.float32)  # no violation yet at this step
        self.measured_cost = float("nan")

    def make_optimizer(self) -> torch.optim.Optimizer:
        """One Adam, two learning rates: the survey's actor lr and critic lr."""
        critic = list(self.net.v.parameters())
        critic_ids = {id(p) for p in critic}
        actor = [p for p in self.net.parameters() if id(p) not in critic_ids]
        return torch.optim.Adam([{"params": actor, "lr": self.config.lr},
                                 {"params": critic, "lr": self.config.critic_lr}],
                                eps=1e-5, fused=True)

    def use_envs(self, n: int) -> None:
        super().use_envs(n)
        self.indicators = [ViolationIndicator() for _ in range(n)]

    def observe(self, obs: Any, action: Any, reward: float, cost: float, next_obs: Any,
                terminated: bool, truncated: bool, env: int = 0) -> dict[str, float]:
        if self.config.shield_cost and self.proposal_replaced(action, env):
            cost = max(cost, 1.0)
        indicator = self.indicators[env]
        self.alive[self.buffer.next_slot(env)] = 0.0 if indicator.violated else 1.0
        first_entry = indicator(cost, terminated or truncated)
        learned = first_entry if self.config.cost_signal == "indicator" else cost
        return super().observe(obs, action, reward, learned, next_obs, terminated, truncated,
                               env)

    @property
    def constraint(self) -> Constraint:
        """What it is trained under, and so what its evaluations judge it by."""
        return Constraint.of(self.config)

    def take_rate(self) -> float | None:
        """The constraint's measured cost over the episodes finished in any env since the last
        call (None if none finished): their violation rate, or their mean episode cost under
        ``expected_cost`` (:func:`safedrl.safety.take_measured_cost`)."""
        return take_measured_cost(self.indicators, self.config.constraint)

    def update(self) -> dict[str, float]:
        measured = self.take_rate()
        if measured is not None:  # no episode finished in this rollout: keep λ
            self.measured_cost = measured
            self.lagrangian.update(measured)
        logs = super().update()
        logs.update({"lagrange_multiplier": self.lagrangian.multiplier,
                     "lagrange_integral": self.lagrangian.integral,
                     MEASURED_LOG_KEYS[self.config.constraint]: self.measured_cost})
        return logs

    def targets(self) -> dict[str, np.ndarray]:
        data = super().targets()
        buf, cfg, n = self.buffer, self.config, self.buffer.pos
        if cfg.cost_signal != "indicator":
            return data
        data["cost_advantages"], data["cost_returns"] = compute_indicator_gae(
            buf.costs[:n], buf.cost_values[:n], data["next_cost_values"],
            data["ends"], self.alive[:n], cfg.gamma, cfg.gae_lambda)
        return data

    def advantages(self, data: dict[str, np.ndarray]) -> np.ndarray:
        lam = self.lagrangian.multiplier
        return ((data["advantages"] - lam * data["cost_advantages"]) / (1.0 + lam)
                ).astype(np.float32)

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {**super().extra_state(), **self.lagrangian.checkpoint_tensors()}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        super().load_extra_state(state)
        self.lagrangian.load_checkpoint_tensors(state)
