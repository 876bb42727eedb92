"""TD3: twin delayed deep deterministic policy gradient, for continuous (Box) actions.

Fujimoto, van Hoof and Meger 2018 ("Addressing Function Approximation Error in Actor-Critic
Methods"), the algorithm of the robotics report (TD3 hovering a quadrotor). A deterministic
actor π(s) ∈ [-1, 1]^d (a tanh head, scaled affinely to the Box bounds) is trained through two
critics Q1, Q2, with three fixes to DDPG's overestimation:

- clipped double-Q: both critics regress on one target built from the smaller of the two
  target critics,

      y = r + γ (1 − terminated) min(Q1'(s', ã), Q2'(s', ã));

- target-policy smoothing: ã = clip(π'(s') + clip(ε, −c, c), −1, 1), ε ~ N(0, σ̃²), so the
  target does not reward a sharp peak of the critic at one action;
- delayed updates: the actor (by −Q1(s, π(s))) and the three target networks (Polyak at
  ``tau``) move once every ``policy_delay`` critic updates.

Time-limit truncations are not terminal: their next state is bootstrapped. Before
``learning_starts`` env steps the agent acts uniformly at random; after, it explores with
π(s) + N(0, σ²). All noise scales (``exploration_noise``, ``target_noise``,
``target_noise_clip``) are fractions of the half-range of each action dimension, i.e. they act
in the tanh space [-1, 1], as Fujimoto's ``max_action · noise`` and SB3's do.

Defaults are the report's best setting (layers 256-256-128 for the actor and each critic,
Adam 3e-4 for both, tau 0.01) with Fujimoto's other choices (γ 0.99, batch 256, a 1e6 replay,
one update per env step, policy delay 2, smoothing 0.2 clipped at 0.5, exploration 0.1).
``learning_starts`` is 1,000 random steps, not Fujimoto's 25,000: those were sized for
1M-step MuJoCo runs, while the toolkit's studies spend tens of thousands of steps in all, and
1,000 steps already hold several Pendulum episodes and dozens of random drone crashes.

Cost: every transition's cost goes into the replay buffer, and each update logs the mean cost
of its sampled batch (``batch_cost``: the share of danger-set transitions the critics train on).
TD3 itself is the unconstrained baseline, so it learns no cost critic: a third critic would
cost about a third more compute per update for a figure the evaluation already measures
exactly (episode cost, violations and their bound); the constrained agents own that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from safedrl.agents.base import Agent
from safedrl.buffers import ReplayBuffer
from safedrl.config import check, check_network, check_policy_blocks
from safedrl.networks import mlp, polyak_update
from safedrl.residual import check_residual


@dataclass(frozen=True)
class TD3Config:
    topology: tuple[int, ...] = (256, 256, 128)  # the actor's and each critic's hidden layers
    activation: str = "relu"
    lr: float = 3e-4  # Adam, actor and critics alike (the report tunes one learning rate)
    gamma: float = 0.99
    tau: float = 0.01  # Polyak rate of the target networks, at each delayed update
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 1_000  # env steps of uniform random actions before any update
    train_freq: int = 1  # env steps between rounds of updates
    gradient_steps: int = 1  # critic updates per round
    policy_delay: int = 2  # critic updates per actor and target update
    target_noise: float = 0.2  # std of the target-policy smoothing noise (tanh space)
    target_noise_clip: float = 0.5  # that noise is clipped to ± this
    exploration_noise: float = 0.1  # std of the Gaussian exploration noise (tanh space)
    # > 1: the policy is one network applied to each of this many equal slices of the
    # observation, each giving its slice of the action (parameter sharing across a swarm's
    # vehicles: n_drones); the critics see the whole observation and action.
    policy_blocks: int = 1
    # A controller whose action this agent's corrects (safedrl/residual.py): the env runs
    # clip(base + residual_scale * action). "none": the agent's action runs alone.
    residual: str = "none"
    residual_scale: float = 0.2
    # With policy_blocks > 1: learn from the env's per-vehicle rewards (info["vehicle_rewards"],
    # the swarm's), the critics shared like the policy, each valuing one vehicle's own return
    # from its own observation and action (independent learners with parameter sharing).
    vehicle_rewards: bool = False

    def __post_init__(self) -> None:
        check_network(self.topology, self.activation)
        check_policy_blocks(self.policy_blocks)
        check_residual(self)
        check(not self.vehicle_rewards or self.policy_blocks > 1,
              "vehicle_rewards=true needs policy_blocks > 1 (one block per vehicle)")
        check(self.lr > 0, f"lr must be positive, got {self.lr}")
        check(0.0 <= self.gamma <= 1.0, f"gamma must lie in [0, 1], got {self.gamma}")
        check(0.0 < self.tau <= 1.0, f"tau must lie in (0, 1], got {self.tau}")
        check(self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}")
        check(self.buffer_size >= self.batch_size,
              f"buffer_size ({self.buffer_size}) must be at least batch_size ({self.batch_size})")
        check(self.learning_starts >= 0, "learning_starts must be >= 0")
        check(self.train_freq > 0, f"train_freq must be positive, got {self.train_freq}")
        check(self.gradient_steps > 0, "gradient_steps must be positive")
        check(self.policy_delay > 0, f"policy_delay must be positive, got {self.policy_delay}")
        check(self.target_noise >= 0, "target_noise must be >= 0")
        check(self.target_noise_clip >= 0, "target_noise_clip must be >= 0")
        check(self.exploration_noise >= 0, "exploration_noise must be >= 0")


def td3_target(reward: torch.Tensor, terminated: torch.Tensor, next_q1: torch.Tensor,
               next_q2: torch.Tensor, gamma: float) -> torch.Tensor:
    """y = r + γ (1 − terminated) min(Q1', Q2'): the clipped double-Q target.

    The minimum of two independently trained critics counters the overestimation that the
    actor's maximisation of one critic would otherwise feed back into its own targets.
    ``terminated`` is 1 only at a real end of the task; a truncated step passes 0 here, so its
    next state is still bootstrapped.
    """
    return reward + gamma * (1.0 - terminated) * torch.minimum(next_q1, next_q2)


def smoothed_target_action(target_action: torch.Tensor, noise: torch.Tensor,
                           noise_clip: float) -> torch.Tensor:
    """ã = clip(π'(s') + clip(ε, −c, c), −1, 1), in the actor's tanh space.

    Clipping ε keeps the smoothed action near π'(s') (a neighbourhood, not a random action);
    clipping the sum keeps it a valid action.
    """
    return (target_action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


class TwinCritic(nn.Module):
    """Q1 and Q2 of one (obs, action) batch, two independent MLPs trained on one target.

    ``blocks`` > 1 values each block (vehicle) apart: both inputs are cut into that many equal
    slices, block i's observation and action slices go through the same two MLPs, and Q has
    one column per block, shape (batch, blocks).
    """

    def __init__(self, obs_dim: int, act_dim: int, topology: tuple[int, ...], activation: str,
                 blocks: int = 1):
        super().__init__()
        self.blocks = int(blocks)
        width = (obs_dim + act_dim) // self.blocks
        self.q1 = mlp(width, 1, topology, activation)
        self.q2 = mlp(width, 1, topology, activation)

    def _inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.blocks == 1:
            return torch.cat((obs, action), dim=1)
        return torch.cat((obs.unflatten(-1, (self.blocks, -1)),
                          action.unflatten(-1, (self.blocks, -1))), dim=-1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._inputs(obs, action)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def q1_value(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q1 alone: the actor follows one critic (Fujimoto's choice), half the work of both."""
        return self.q1(self._inputs(obs, action)).squeeze(-1)


class _Staging:
    """Host arrays that the updates use as tensors on a CUDA device: the arrays are views of
    one pinned buffer, sent in one non-blocking copy into a device buffer of the same layout.
    ``wait`` (before writing the arrays) holds until the last copy has read them."""

    def __init__(self, shapes: dict[str, tuple[int, ...]], device: torch.device):
        sizes = {k: math.prod(shape) for k, shape in shapes.items()}
        self.host = torch.zeros(sum(sizes.values()), pin_memory=True)
        self.on_device = torch.zeros(sum(sizes.values()), device=device)
        flat = self.host.numpy()
        self.arrays: dict[str, np.ndarray] = {}
        self.tensors: dict[str, torch.Tensor] = {}
        start = 0
        for key, shape in shapes.items():
            end = start + sizes[key]
            self.arrays[key] = flat[start:end].reshape(shape)
            self.tensors[key] = self.on_device[start:end].view(shape)
            start = end
        self.device = device
        self.copied = torch.cuda.Event()

    def wait(self) -> None:
        self.copied.synchronize()  # at once if no copy was recorded yet

    def upload(self) -> None:
        self.on_device.copy_(self.host, non_blocking=True)
        self.copied.record(torch.cuda.current_stream(self.device))


class TD3(Agent):
    name = "td3"
    # A transition is all it keeps of a step: several envs only interleave the replay's
    # additions, and train_freq/gradient_steps count env steps summed over the envs, so the
    # updates per env step (gradient_steps / train_freq) do not grow with the envs.
    trains_from_several_envs = True
    Config = TD3Config

    @classmethod
    def unsupported(cls, observation_space: gym.Space, action_space: gym.Space) -> str | None:
        if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
            return (f"td3 needs a continuous (flat Box) action space, got {action_space}; "
                    "for discrete actions use dqn or ppo")
        low, high = action_space.low, action_space.high
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            return (f"td3 needs finite action bounds with low < high (its tanh actor is scaled "
                    f"to them), got {action_space}")
        return super().unsupported(observation_space, action_space)

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: TD3Config | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or TD3Config(), seed,
                         device=device)
        cfg = self.config
        obs_dim = int(observation_space.shape[0])
        act_dim = int(action_space.shape[0])
        self.act_dim = act_dim
        # env action = center + half · unit action, unit action ∈ [-1, 1]^d (the tanh space).
        low = action_space.low.astype(np.float32)
        high = action_space.high.astype(np.float32)
        self.center = (high + low) / 2
        self.half = (high - low) / 2

        # Built on the CPU (the seed alone fixes the first weights), then moved.
        dev = self.device
        blocks = cfg.policy_blocks
        self.actor = mlp(obs_dim, act_dim, cfg.topology, cfg.activation,
                         blocks=blocks).append(nn.Tanh()).to(dev)
        self.actor_target = mlp(obs_dim, act_dim, cfg.topology, cfg.activation,
                                blocks=blocks).append(nn.Tanh()).to(dev)
        # Per-vehicle critics value each block apart; the default sees everything.
        critic_blocks = blocks if cfg.vehicle_rewards else 1
        self.critic = TwinCritic(obs_dim, act_dim, cfg.topology, cfg.activation,
                                 critic_blocks).to(dev)
        self.critic_target = TwinCritic(obs_dim, act_dim, cfg.topology, cfg.activation,
                                        critic_blocks).to(dev)
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_target.requires_grad_(False)
        self.critic_target.requires_grad_(False)
        # The fused kernel (CPU or CUDA) is markedly faster than the per-tensor loop for
        # small MLPs.
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, fused=True)

        extra = {"vehicle_rewards": (blocks,)} if cfg.vehicle_rewards else None
        self.buffer = ReplayBuffer(cfg.buffer_size, observation_space.shape, (act_dim,),
                                   extra=extra)
        # Target-policy noise has its own generator, so the agent's seed alone fixes it.
        # (On a CUDA device the generator lives there: its stream differs from the CPU's.)
        self.generator = torch.Generator(device=dev).manual_seed(seed)
        # Preallocated: one observation for act(), one sampled batch and its smoothing noise
        # for the updates. On the CPU, numpy arrays and the tensors that share their memory;
        # on a GPU, pinned host arrays copied to device tensors at each use (_Staging).
        b = cfg.batch_size
        batch_shapes = {"obs": (b, obs_dim), "actions": (b, act_dim), "rewards": (b,),
                        "costs": (b,), "next_obs": (b, obs_dim), "terminated": (b,)}
        if cfg.vehicle_rewards:
            batch_shapes["vehicle_rewards"] = (b, blocks)
        self._obs_staging: _Staging | None = None
        self._batch_staging: _Staging | None = None
        if dev.type == "cpu":
            self._obs = np.zeros((1, obs_dim), dtype=np.float32)
            self._obs_t = torch.from_numpy(self._obs)
            self._batch = {k: np.zeros(shape, dtype=np.float32)
                           for k, shape in batch_shapes.items()}
            self._batch_t = {k: torch.from_numpy(v) for k, v in self._batch.items()}
        else:
            self._obs_staging = _Staging({"obs": (1, obs_dim)}, dev)
            self._obs, self._obs_t = (self._obs_staging.arrays["obs"],
                                      self._obs_staging.tensors["obs"])
            self._batch_staging = _Staging(batch_shapes, dev)
            self._batch = self._batch_staging.arrays
            self._batch_t = self._batch_staging.tensors
        self._noise = torch.zeros(b, act_dim, device=dev)
        self.steps = 0  # env steps observed
        self.updates = 0  # critic updates done; the actor moves when this is a multiple of d
        self.actor_updates = 0

    # -- acting ---------------------------------------------------------------------------
    def act(self, obs: Any, explore: bool = False, env: int = 0) -> np.ndarray:
        cfg = self.config
        if explore and self.steps < cfg.learning_starts:
            unit = self.rng.uniform(-1.0, 1.0, size=self.act_dim).astype(np.float32)
        else:
            if self._obs_staging is not None:
                self._obs_staging.wait()
            self._obs[0] = obs
            if self._obs_staging is not None:
                self._obs_staging.upload()
            with torch.inference_mode():
                unit = self.actor(self._obs_t)[0].cpu().numpy()
            if explore and cfg.exploration_noise > 0:
                noise = self.rng.normal(0.0, cfg.exploration_noise, size=self.act_dim)
                unit = np.clip(unit + noise, -1.0, 1.0).astype(np.float32)
        return self.center + self.half * unit

    def to_unit(self, action: Any) -> np.ndarray:
        """An env action back in the tanh space, as the critics see it."""
        unit = (np.asarray(action, dtype=np.float32) - self.center) / self.half
        return np.clip(unit, -1.0, 1.0)

    # -- learning -------------------------------------------------------------------------
    @classmethod
    def learned_info(cls, config: Any) -> dict[str, tuple[int, ...]]:
        # One reward per vehicle, as many vehicles as policy blocks.
        return {"vehicle_rewards": (config.policy_blocks,)} if config.vehicle_rewards else {}

    def observe(self, obs, action, reward, cost, next_obs, terminated, truncated, env=0,
                **learned) -> dict[str, float]:
        cfg = self.config
        # The action given back is the one the env ran (a shield may have replaced ours).
        self.buffer.add(obs, self.to_unit(action), reward, cost, next_obs, terminated,
                        **learned)
        self.steps += 1
        if self.steps >= cfg.learning_starts and self.steps % cfg.train_freq == 0 \
                and len(self.buffer) >= cfg.batch_size:
            return self._update_round()
        return {}

    def _sample(self) -> dict[str, torch.Tensor]:
        """One uniform batch, gathered into the preallocated arrays (no new batch tensors)."""
        idx = self.buffer.sample_indices(self.rng, self.config.batch_size)
        buf = self.buffer
        if self._batch_staging is not None:
            self._batch_staging.wait()
        for key, column in (("obs", buf.obs), ("actions", buf.actions), ("rewards", buf.rewards),
                            ("costs", buf.costs), ("next_obs", buf.next_obs),
                            ("terminated", buf.terminated), *buf.extra.items()):
            np.take(column, idx, axis=0, out=self._batch[key], mode="clip")
        if self._batch_staging is not None:
            self._batch_staging.upload()
        return self._batch_t

    def target_action(self, next_obs: torch.Tensor) -> torch.Tensor:
        """ã for a batch of next states: the target actor's action, smoothed by clipped noise."""
        cfg = self.config
        target = self.actor_target(next_obs)
        noise = self._noise if target.shape == self._noise.shape else torch.empty_like(target)
        noise.normal_(0.0, cfg.target_noise, generator=self.generator)
        return smoothed_target_action(target, noise, cfg.target_noise_clip)

    def _update_round(self) -> dict[str, float]:
        cfg = self.config
        sums = {"critic_loss": 0.0, "q_mean": 0.0, "batch_cost": 0.0}
        actor_loss_sum = 0.0
        actor_steps = 0
        for _ in range(cfg.gradient_steps):
            b = self._sample()
            obs, actions = b["obs"], b["actions"]
            with torch.no_grad():
                next_q1, next_q2 = self.critic_target(b["next_obs"],
                                                      self.target_action(b["next_obs"]))
                if cfg.vehicle_rewards:  # one target per vehicle; the episode ends for all
                    y = td3_target(b["vehicle_rewards"], b["terminated"].unsqueeze(1),
                                   next_q1, next_q2, cfg.gamma)
                else:
                    y = td3_target(b["rewards"], b["terminated"], next_q1, next_q2, cfg.gamma)
            q1, q2 = self.critic(obs, actions)
            critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
            self.critic_optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()
            self.critic_optimizer.step()
            self.updates += 1
            sums["critic_loss"] += critic_loss.item()
            sums["q_mean"] += (q1.detach().mean() + q2.detach().mean()).item() / 2
            sums["batch_cost"] += float(self._batch["costs"].mean())

            if self.updates % cfg.policy_delay == 0:
                actor_loss_sum += self._update_actor(obs)
                actor_steps += 1
        n = cfg.gradient_steps
        logs = {k: v / n for k, v in sums.items()}
        if actor_steps:
            logs["actor_loss"] = actor_loss_sum / actor_steps
        return logs

    def _update_actor(self, obs: torch.Tensor) -> float:
        """One delayed step: the actor up Q1's gradient, then every target net towards its own."""
        # The actor needs dQ1/da only; frozen critic weights skip their unused gradients.
        self.critic.requires_grad_(False)
        actor_loss = -self.critic.q1_value(obs, self.actor(obs)).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)
        polyak_update(self.critic_target, self.critic, self.config.tau)
        polyak_update(self.actor_target, self.actor, self.config.tau)
        self.actor_updates += 1
        return actor_loss.item()

    # -- checkpoints ----------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "actor_target": self.actor_target, "critic": self.critic,
                "critic_target": self.critic_target}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optimizer, "critic": self.critic_optimizer}

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {"steps": torch.tensor(self.steps), "updates": torch.tensor(self.updates),
                "actor_updates": torch.tensor(self.actor_updates)}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        if "steps" in state:
            self.steps = int(state["steps"])
            self.updates = int(state["updates"])
            self.actor_updates = int(state["actor_updates"])
