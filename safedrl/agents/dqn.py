"""DQN with double-Q targets, a target network and ε-greedy or Boltzmann exploration.

Mnih et al. 2015 ("Human-level control through deep reinforcement learning") with the
double-Q target of van Hasselt et al. 2016: the online network picks the next action, the
target network values it,

    y = r + γ (1 − terminated) Q_target(s', argmax_a Q(s', a)),

and the loss is the Huber loss between Q(s, a) and y. The target network follows the online one
every ``target_update_interval`` env steps, by a hard copy (``tau = 1``) or a Polyak step.
Time-limit truncations are not terminal: their next state is bootstrapped.

Defaults are the RL Baselines3 Zoo's tuned set for CartPole-v1 (lr 2.3e-3, batch 64, buffer
100,000, learning starts 1,000, γ 0.99, target update every 10 steps, 128 gradient steps every
256 env steps, ε 1 → 0.04 over 8,000 steps, layers 256-256), a good start on small discrete
control tasks. The preset ``blog`` is the CartPole DQN of the source blog article: layers
128-128, Adam 1e-3, γ 0.99, batch 64, replay 10,000, one update per step, ε from 1.0 decayed by
0.995 per step to 0.01, MSE loss. (The blog's listing never copies its target network; the
preset copies it every 500 steps.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from safedrl.agents.base import Agent, obs_tensor
from safedrl.buffers import ReplayBuffer
from safedrl.config import check, check_network
from safedrl.networks import mlp, polyak_update


@dataclass(frozen=True)
class DQNConfig:
    topology: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    lr: float = 2.3e-3
    gamma: float = 0.99
    batch_size: int = 64
    buffer_size: int = 100_000
    learning_starts: int = 1_000
    train_freq: int = 256  # env steps between rounds of updates
    gradient_steps: int = 128  # updates per round
    target_update_interval: int = 10  # env steps between target updates
    tau: float = 1.0  # target update rate: 1 is a hard copy, < 1 a Polyak average
    double_q: bool = True
    loss: Literal["huber", "mse"] = "huber"
    max_grad_norm: float = 10.0  # 0 disables clipping
    exploration: Literal["epsilon", "boltzmann"] = "epsilon"
    epsilon_start: float = 1.0
    epsilon_end: float = 0.04
    epsilon_decay_steps: int = 8_000  # linear decay from start to end over this many steps
    epsilon_decay_rate: float = 0.0  # if > 0: ε ← max(end, ε · rate) each step instead
    temperature_start: float = 1.0  # Boltzmann: softmax(Q / T), T decays like ε
    temperature_end: float = 0.05

    def __post_init__(self) -> None:
        check_network(self.topology, self.activation)
        check(self.lr > 0, f"lr must be positive, got {self.lr}")
        check(0.0 <= self.gamma <= 1.0, f"gamma must lie in [0, 1], got {self.gamma}")
        check(self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}")
        check(self.buffer_size > 0, f"buffer_size must be positive, got {self.buffer_size}")
        check(self.learning_starts >= 0, "learning_starts must be >= 0")
        check(self.train_freq > 0, f"train_freq must be positive, got {self.train_freq}")
        check(self.gradient_steps > 0, "gradient_steps must be positive")
        check(self.target_update_interval > 0, "target_update_interval must be positive")
        check(0.0 < self.tau <= 1.0, f"tau must lie in (0, 1], got {self.tau}")
        check(0.0 <= self.epsilon_end <= self.epsilon_start <= 1.0,
              "need 0 <= epsilon_end <= epsilon_start <= 1")
        check(self.epsilon_decay_steps >= 0, "epsilon_decay_steps must be >= 0")
        check(0.0 <= self.epsilon_decay_rate < 1.0, "epsilon_decay_rate must lie in [0, 1)")
        check(0.0 < self.temperature_end <= self.temperature_start,
              "need 0 < temperature_end <= temperature_start")
        check(self.max_grad_norm >= 0, "max_grad_norm must be >= 0")


class DQN(Agent):
    name = "dqn"
    # A transition is all it keeps of a step: several envs only interleave the replay's
    # additions, and train_freq/gradient_steps count env steps summed over the envs, so the
    # updates per env step (gradient_steps / train_freq) do not grow with the envs.
    trains_from_several_envs = True
    Config = DQNConfig
    presets = {
        "blog": {
            "topology": (128, 128), "lr": 1e-3, "gamma": 0.99, "batch_size": 64,
            "buffer_size": 10_000, "learning_starts": 64, "train_freq": 1, "gradient_steps": 1,
            "target_update_interval": 500, "tau": 1.0, "epsilon_start": 1.0,
            "epsilon_end": 0.01, "epsilon_decay_rate": 0.995, "loss": "mse",
        },
    }

    @classmethod
    def unsupported(cls, observation_space: gym.Space, action_space: gym.Space) -> str | None:
        if not isinstance(action_space, gym.spaces.Discrete):
            return f"dqn needs a discrete action space, got {action_space}"
        return super().unsupported(observation_space, action_space)

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: DQNConfig | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or DQNConfig(), seed,
                         device=device)
        cfg = self.config
        obs_dim = int(np.prod(observation_space.shape))
        self.n_actions = int(action_space.n)
        # Built on the CPU (the seed alone fixes the first weights), then moved.
        self.q = mlp(obs_dim, self.n_actions, cfg.topology, cfg.activation).to(self.device)
        self.q_target = mlp(obs_dim, self.n_actions, cfg.topology,
                            cfg.activation).to(self.device)
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        # The fused kernel (CPU or CUDA) is markedly faster than the per-tensor loop for
        # small MLPs.
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=cfg.lr, fused=True)
        self.buffer = ReplayBuffer(cfg.buffer_size, observation_space.shape, (), np.int64)
        self.loss_fn = F.smooth_l1_loss if cfg.loss == "huber" else F.mse_loss
        self.steps = 0
        self.epsilon = cfg.epsilon_start
        self.temperature = cfg.temperature_start

    # -- acting ---------------------------------------------------------------------------
    def act(self, obs: Any, explore: bool = False, env: int = 0) -> int:
        if explore and self.config.exploration == "epsilon" and self.rng.random() < self.epsilon:
            return int(self.rng.integers(self.n_actions))
        with torch.no_grad():
            q = self.q(obs_tensor(obs, self.device))[0]
        if explore and self.config.exploration == "boltzmann":
            p = torch.softmax(q / self.temperature, dim=0).double().cpu().numpy()
            return int(self.rng.choice(self.n_actions, p=p / p.sum()))
        return int(q.argmax().cpu())

    def _decay_exploration(self) -> None:
        cfg = self.config
        if cfg.epsilon_decay_rate > 0:
            self.epsilon = max(cfg.epsilon_end, self.epsilon * cfg.epsilon_decay_rate)
            frac = (self.epsilon - cfg.epsilon_end) / max(cfg.epsilon_start - cfg.epsilon_end,
                                                          1e-12)
            progress = 1.0 - frac
        else:
            progress = min(1.0, self.steps / cfg.epsilon_decay_steps) if cfg.epsilon_decay_steps \
                else 1.0
            self.epsilon = cfg.epsilon_start + progress * (cfg.epsilon_end - cfg.epsilon_start)
        self.temperature = cfg.temperature_start + progress * (
            cfg.temperature_end - cfg.temperature_start)

    # -- learning -------------------------------------------------------------------------
    def observe(self, obs, action, reward, cost, next_obs, terminated, truncated, env=0
                ) -> dict[str, float]:
        cfg = self.config
        self.buffer.add(obs, action, reward, cost, next_obs, terminated)
        self.steps += 1
        self._decay_exploration()
        logs: dict[str, float] = {}
        if self.steps >= cfg.learning_starts and self.steps % cfg.train_freq == 0 \
                and len(self.buffer) >= cfg.batch_size:
            logs = self._update_round()
        if self.steps % cfg.target_update_interval == 0:
            polyak_update(self.q_target, self.q, cfg.tau)
        return logs

    def td_targets(self, rewards: torch.Tensor, next_obs: torch.Tensor,
                   terminated: torch.Tensor) -> torch.Tensor:
        """y = r + γ (1 − terminated) Q_target(s', a*), a* from the online net if double-Q."""
        with torch.no_grad():
            next_q_target = self.q_target(next_obs)
            if self.config.double_q:
                best = self.q(next_obs).argmax(dim=1, keepdim=True)
                next_q = next_q_target.gather(1, best).squeeze(1)
            else:
                next_q = next_q_target.max(dim=1).values
            return rewards + self.config.gamma * (1.0 - terminated) * next_q

    def _update_round(self) -> dict[str, float]:
        cfg = self.config
        buf = self.buffer
        dev = self.device  # .to() of a CPU tensor to the CPU is the tensor itself: no copy
        loss_sum = torch.zeros((), device=dev)
        q_sum = torch.zeros((), device=dev)
        for _ in range(cfg.gradient_steps):
            idx = buf.sample_indices(self.rng, cfg.batch_size)
            obs = torch.from_numpy(buf.obs[idx]).to(dev)
            actions = torch.from_numpy(buf.actions[idx]).to(dev).unsqueeze(1)
            y = self.td_targets(torch.from_numpy(buf.rewards[idx]).to(dev),
                                torch.from_numpy(buf.next_obs[idx]).to(dev),
                                torch.from_numpy(buf.terminated[idx]).to(dev))
            q_sa = self.q(obs).gather(1, actions).squeeze(1)
            loss = self.loss_fn(q_sa, y)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm > 0:
                nn.utils.clip_grad_norm_(self.q.parameters(), cfg.max_grad_norm)
            self.optimizer.step()
            loss_sum += loss.detach()
            q_sum += q_sa.detach().mean()
        n = cfg.gradient_steps
        return {"loss": float(loss_sum.cpu()) / n, "q_mean": float(q_sum.cpu()) / n,
                "epsilon": self.epsilon}

    # -- checkpoints ----------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module]:
        return {"q": self.q, "q_target": self.q_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"q": self.optimizer}

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {"steps": torch.tensor(self.steps), "epsilon": torch.tensor(self.epsilon),
                "temperature": torch.tensor(self.temperature)}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        if "steps" in state:
            self.steps = int(state["steps"])
            self.epsilon = float(state["epsilon"])
            self.temperature = float(state["temperature"])
