"""Proximal policy optimisation (Schulman et al. 2017) with a cost critic.

Each rollout of ``n_steps`` is turned into advantages by GAE (λ = ``gae_lambda``); the policy
maximises the clipped surrogate

    L = E[min(ρ A, clip(ρ, 1 − ε_clip, 1 + ε_clip) A)] + c_ent · H(π),  ρ = π(a|s) / π_old(a|s),

over ``n_epochs`` passes of shuffled minibatches. The critic has two heads, the reward value
and the cost value, both trained by regression on their GAE returns: PPO tracks cost (its cost
value and cost advantage are logged) without constraining it; Safeguard adds the constraint.
Discrete actions use a categorical policy; Box actions a diagonal Gaussian with a learned,
state-independent log standard deviation, the sampled action clipped to the bounds only when
it is sent to the env.

With several envs stepped together (``use_envs(n)``) ``n_steps`` keeps its meaning, the
transitions of one rollout summed over the envs, so the updates per env step do not change
with n: env i fills its own lane of ``n_steps / n`` consecutive slots of the rollout buffer,
bootstrapped from V(next_obs) at the lane's end and with GAE cut there as at the rollout's end
(:class:`safedrl.buffers.RolloutBuffer`); the update runs once every lane is full, its
minibatches shuffled over all slots as with one env.

Observation and reward normalisation (:mod:`safedrl.normalization`) are options, off by
default: ``normalize_obs`` normalises each observation feature by its running mean and
variance, clipped to ±``clip_obs``; ``normalize_reward`` divides the reward by the running
standard deviation of the discounted return, clipped to ±``clip_reward``. The rollout holds the
normalised observations and rewards as they were when collected; ``act(explore=False)`` uses
the statistics without moving them; the checkpoint keeps them.

Defaults are Stable-Baselines3's PPO defaults (layers 64-64 tanh, lr 3e-4, 2048 steps a
rollout, minibatch 64, 10 epochs, γ 0.99, λ 0.95, clip 0.2, value coefficient 0.5, gradient
norm 0.5; its VecNormalize's clips of 10 when normalisation is switched on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Distribution, Normal

from safedrl.agents.base import Agent, obs_tensor
from safedrl.buffers import RolloutBuffer
from safedrl.config import check, check_network, check_policy_blocks
from safedrl.networks import mlp
from safedrl.normalization import Normalizer, check_normalization
from safedrl.residual import check_residual

# The cap on a minibatch's log-ratio (a ratio of e^20 ≈ 5·10⁸), and the dual clip's bound on a
# shielded sample's objective: c·A for A < 0, with Ye et al.'s c = 3 ("Mastering Complex
# Control in MOBA Games with Deep Reinforcement Learning", AAAI 2020).
MAX_LOG_RATIO = 20.0
SHIELDED_DUAL_CLIP = 3.0


def check_rollout_config(cfg: Any) -> None:
    """The checks every config of an agent on :class:`PPO`'s rollouts shares (PPO's, TRPO's)."""
    check_network(cfg.topology, cfg.activation)
    check_policy_blocks(cfg.policy_blocks)
    check_residual(cfg)
    check(cfg.lr > 0, f"lr must be positive, got {cfg.lr}")
    check(0.0 <= cfg.gamma <= 1.0, f"gamma must lie in [0, 1], got {cfg.gamma}")
    check(0.0 <= cfg.gae_lambda <= 1.0, "gae_lambda must lie in [0, 1]")
    check(cfg.n_steps > 1, f"n_steps must be at least 2, got {cfg.n_steps}")
    check(0 < cfg.batch_size <= cfg.n_steps, "batch_size must lie in [1, n_steps]")
    check_normalization(cfg)


@dataclass(frozen=True)
class PPOConfig:
    topology: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    n_steps: int = 2048
    batch_size: int = 64
    n_epochs: int = 10
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    normalize_advantage: bool = True
    log_std_init: float = 0.0
    normalize_obs: bool = False  # running mean and variance per feature (normalization.py)
    normalize_reward: bool = False  # divided by the running std of the discounted return
    clip_obs: float = 10.0
    clip_reward: float = 10.0
    # > 1: the policy is one network applied to each of this many equal slices of the
    # observation, each giving its slice of the action (parameter sharing across a swarm's
    # vehicles: n_drones); the critic sees the whole observation.
    policy_blocks: int = 1
    # A controller whose action this agent's corrects (safedrl/residual.py): the env runs
    # clip(base + residual_scale * action). "none": the agent's action runs alone.
    residual: str = "none"
    residual_scale: float = 0.2

    def __post_init__(self) -> None:
        check_rollout_config(self)
        check(self.n_epochs > 0, "n_epochs must be positive")
        check(self.clip_range > 0, "clip_range must be positive")
        check(self.ent_coef >= 0 and self.vf_coef >= 0, "coefficients must be >= 0")
        check(self.max_grad_norm >= 0, "max_grad_norm must be >= 0")


class ActorCritic(nn.Module):
    """A policy network and a two-headed critic (reward value, cost value).

    ``cfg`` is any agent config with ``topology``, ``activation`` and ``log_std_init`` (PPO's,
    TRPO's). Distributions are built without argument validation: the checks cost more than
    the network on a minibatch, and invalid parameters (NaN logits) still fail in sampling.
    """

    def __init__(self, obs_dim: int, action_space: gym.Space, cfg: Any):
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        act_dim = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.blocks = int(getattr(cfg, "policy_blocks", 1))
        if self.blocks > 1 and self.discrete:
            raise ValueError("policy_blocks > 1 needs a Box action space")
        self.pi = mlp(obs_dim, act_dim, cfg.topology, cfg.activation, out_gain=0.01,
                      blocks=self.blocks)
        self.v = mlp(obs_dim, 2, cfg.topology, cfg.activation, out_gain=1.0)
        if not self.discrete:  # shared, like the network, across the blocks
            self.log_std = nn.Parameter(torch.full((act_dim // self.blocks,),
                                                   cfg.log_std_init))

    def full_log_std(self) -> torch.Tensor:
        """The log std of every action dimension (each block's repeated)."""
        return self.log_std if self.blocks == 1 else self.log_std.repeat(self.blocks)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """(reward value, cost value) per observation, shape (n, 2)."""
        return _forward(self.v, obs)

    def dist(self, obs: torch.Tensor) -> Distribution:
        out = _forward(self.pi, obs)
        if self.discrete:
            return Categorical(logits=out, validate_args=False)
        return Normal(out, self.full_log_std().exp(), validate_args=False)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampled actions and their log-probabilities, for acting (call under no_grad).

        The arithmetic, and so the random stream and every bit of the result, is that of
        ``dist(obs).sample()`` and ``log_prob``; only the distribution object is skipped, whose
        construction costs more than the network itself on one observation every env step.
        """
        out = _forward(self.pi, obs)
        if self.discrete:
            logits = out - out.logsumexp(dim=-1, keepdim=True)
            action = torch.multinomial(logits.softmax(dim=-1), 1, True)
            return action.squeeze(-1), logits.gather(-1, action).squeeze(-1)
        loc, scale = torch.broadcast_tensors(out, self.full_log_std().exp())
        action = torch.normal(loc, scale)
        var = scale**2
        log_prob = -((action - loc) ** 2) / (2 * var) - scale.log() - _LOG_SQRT_2PI
        return action, log_prob.sum(-1)

    def log_prob(self, d: Distribution, actions: torch.Tensor) -> torch.Tensor:
        lp = d.log_prob(actions)
        return lp if self.discrete else lp.sum(-1)

    def entropy(self, d: Distribution) -> torch.Tensor:
        h = d.entropy()
        return h if self.discrete else h.sum(-1)

    def mode(self, d: Distribution) -> torch.Tensor:
        return d.probs.argmax(-1) if self.discrete else d.mean


_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # as torch.distributions.Normal writes it


def _forward(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` without nn.Module's per-call dispatch (these networks carry no hooks): the
    same arithmetic, at a third less overhead for a small MLP on one observation."""
    for layer in net:
        x = layer.forward(x)
    return x


class PPO(Agent):
    name = "ppo"
    Config = PPOConfig

    # One lane of the rollout buffer and one pending decision per env (see the docstring).
    trains_from_several_envs = True

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: PPOConfig | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or self.Config(), seed,
                         device)
        cfg = self.config
        obs_dim = int(np.prod(observation_space.shape))
        # Built on the CPU (the same initial weights on every device), then moved: before the
        # optimizer is made, which must see the parameters where they will be trained.
        self.net = ActorCritic(obs_dim, action_space, cfg).to(self.device)
        self.optimizer = self.make_optimizer()
        if not self.net.discrete:
            self.low = action_space.low.astype(np.float32)
            self.high = action_space.high.astype(np.float32)
        self.buffer = self._make_buffer(1)
        self.normalizer = Normalizer.of(cfg, tuple(observation_space.shape))
        # Per env: the last act(explore=True)'s (obs, action, log-prob, value, cost value).
        self._pending: list[tuple | None] = [None]
        self.updates = 0

    def _make_buffer(self, lanes: int) -> RolloutBuffer:
        discrete = self.net.discrete
        return RolloutBuffer(self.config.n_steps, self.observation_space.shape,
                             () if discrete else self.action_space.shape,
                             np.int64 if discrete else np.float32, lanes=lanes)

    @classmethod
    def envs_problem(cls, config: Any, n: int) -> str | None:
        problem = super().envs_problem(config, n)
        if problem:
            return problem
        # Every env gets an equal lane of the rollout, so n must divide n_steps.
        steps = (config or cls.Config()).n_steps
        if n > steps:
            return f"{cls.name}: --envs ({n}) must not exceed n_steps ({steps})"
        if steps % n:
            return f"{cls.name}: n_steps ({steps}) must be a multiple of --envs ({n})"
        return None

    def use_envs(self, n: int) -> None:
        super().use_envs(n)
        # Called once after construction, before any step: nothing stored is lost.
        self.buffer = self._make_buffer(n)
        self._pending = [None] * n
        self.normalizer.use_envs(n)

    def make_optimizer(self) -> torch.optim.Optimizer:
        """Adam over every parameter; agents built on this rollout machinery choose their own."""
        return torch.optim.Adam(self.net.parameters(), lr=self.config.lr, eps=1e-5, fused=True)

    # -- acting ---------------------------------------------------------------------------
    def _env_action(self, action: np.ndarray) -> Any:
        if self.net.discrete:
            return int(action)
        # np.clip's result, at a third of its call overhead on a one-element action.
        return np.minimum(np.maximum(action, self.low), self.high)

    def act(self, obs: Any, explore: bool = False, env: int = 0) -> Any:
        # Training observations move the statistics; evaluation only reads them.
        obs = self.normalizer.observation(obs, update=explore)
        with torch.no_grad():
            x = obs_tensor(obs, self.device)
            if not explore:
                return self._env_action(self.net.mode(self.net.dist(x))[0].cpu().numpy())
            action, log_prob = self.net.sample(x)
            value, cost_value = self.net.value(x)[0].tolist()
        a = action[0].cpu().numpy()
        self._pending[env] = (obs, a, float(log_prob[0]), value, cost_value)
        return self._env_action(a)

    def _same_action(self, executed: Any, proposed: np.ndarray) -> bool:
        if self.net.discrete:
            return int(executed) == int(proposed)
        return np.array_equal(np.asarray(executed, dtype=np.float32),
                              self._env_action(proposed))

    def proposal_replaced(self, executed: Any, env: int = 0) -> bool:
        """Whether a shield ran something other than the action env's pending decision
        proposed (False when nothing is pending)."""
        pending = self._pending[env]
        return pending is not None and not self._same_action(executed, pending[1])

    def values(self, obs: Any) -> tuple[float, float]:
        """(reward value, cost value) of one observation (as the env gives it)."""
        obs = self.normalizer.observation(obs)
        with torch.no_grad():
            value, cost_value = self.net.value(obs_tensor(obs, self.device))[0].tolist()
        return value, cost_value

    # -- learning -------------------------------------------------------------------------
    def observe(self, obs: Any, action: Any, reward: float, cost: float, next_obs: Any,
                terminated: bool, truncated: bool, env: int = 0) -> dict[str, float]:
        pending = self._pending[env]
        if pending is None:
            raise RuntimeError("observe() without a preceding act(obs, explore=True)"
                               + (f" for env {env}" if len(self._pending) > 1 else ""))
        shielded = self.proposal_replaced(action, env)
        p_obs, p_action, log_prob, value, cost_value = pending
        self._pending[env] = None
        if shielded:
            # A shield replaced the proposal: store what ran, with its probability under the
            # policy that was asked (the behaviour policy of this step).
            p_action = np.asarray(action, dtype=self.buffer.actions.dtype)
            with torch.no_grad():
                d = self.net.dist(obs_tensor(p_obs, self.device))
                a = torch.as_tensor(p_action).unsqueeze(0).to(self.device)
                log_prob = float(self.net.log_prob(d, a)[0])
        buf = self.buffer
        reward = self.normalizer.reward(reward, terminated or truncated, env)
        buf.add(p_obs, p_action, log_prob, reward, cost, value, cost_value, lane=env,
                shielded=shielded)
        if terminated:
            buf.set_next_values(0.0, 0.0, True, lane=env)
        elif truncated or buf.lane_full(env):
            # The lane's end is its env's rollout's end: bootstrap from the next state.
            buf.set_next_values(*self.values(next_obs), bool(truncated), lane=env)
        if not buf.full:  # the update waits for every lane
            return {}
        logs = self.update()
        buf.reset()
        return logs

    def targets(self) -> dict[str, np.ndarray]:
        """GAE advantages and returns of the filled rollout; Safeguard redefines the cost's."""
        return self.buffer.compute(self.config.gamma, self.config.gae_lambda)

    def advantages(self, data: dict[str, np.ndarray]) -> np.ndarray:
        """The advantage the policy ascends; Safeguard overrides this to add the cost."""
        return data["advantages"]

    def update(self) -> dict[str, float]:
        cfg = self.config
        buf = self.buffer
        data = self.targets()
        n = buf.pos
        dev = self.device  # .to() of a CPU tensor to the CPU is the tensor itself: no copy
        obs = torch.from_numpy(buf.obs[:n]).to(dev)
        actions = torch.from_numpy(buf.actions[:n]).to(dev)
        old_log_probs = torch.from_numpy(buf.log_probs[:n]).to(dev)
        shielded = torch.from_numpy(buf.shielded[:n]).to(dev)
        any_shielded = bool(buf.shielded[:n].any())
        adv_all = torch.from_numpy(self.advantages(data)).to(dev)
        returns = torch.from_numpy(np.stack([data["returns"], data["cost_returns"]],
                                            axis=1)).to(dev)
        stats = {"policy_loss": 0.0, "value_loss": 0.0, "cost_value_loss": 0.0, "entropy": 0.0,
                 "approx_kl": 0.0, "clip_fraction": 0.0}
        params = list(self.net.parameters())
        batches = 0
        for _ in range(cfg.n_epochs):
            # Shuffle the rollout once per epoch; minibatches are then contiguous slices.
            order = torch.from_numpy(self.rng.permutation(n)).to(dev)
            e_obs, e_actions, e_old_log_probs, e_adv, e_returns, e_shielded = (
                t[order] for t in (obs, actions, old_log_probs, adv_all, returns, shielded))
            for start in range(0, n, cfg.batch_size):
                mb = slice(start, start + cfg.batch_size)
                batch_obs = e_obs[mb]
                d = self.net.dist(batch_obs)
                log_probs = self.net.log_prob(d, e_actions[mb])
                # A shielded action can be far in the policy's tail, its ratio past float32's
                # range (exp(89) is inf, and inf × 0 a NaN gradient); on-policy ratios never
                # come near the cap, so it changes nothing for them.
                log_ratio = (log_probs - e_old_log_probs[mb]).clamp(max=MAX_LOG_RATIO)
                ratio = log_ratio.exp()
                adv = e_adv[mb]
                if cfg.normalize_advantage and len(adv) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                surrogate = torch.min(ratio * adv,
                                      ratio.clamp(1 - cfg.clip_range, 1 + cfg.clip_range) * adv)
                if any_shielded:
                    # Dual clip (Ye et al. 2020) on the shielded, off-policy samples: with a
                    # negative advantage the clipped objective is unbounded in the ratio, and
                    # one improbable takeover would outweigh the rollout.
                    bounded = torch.maximum(surrogate, SHIELDED_DUAL_CLIP * adv)
                    surrogate = torch.where(e_shielded[mb] & (adv < 0), bounded, surrogate)
                policy_loss = -surrogate.mean()
                v = self.net.value(batch_obs)
                value_losses = ((v - e_returns[mb]) ** 2).mean(0)
                if cfg.ent_coef > 0:
                    entropy = self.net.entropy(d).mean()
                    loss = policy_loss - cfg.ent_coef * entropy + cfg.vf_coef * value_losses.sum()
                else:  # the same loss, without back-propagating a term weighted by zero
                    with torch.no_grad():
                        entropy = self.net.entropy(d).mean()
                    loss = policy_loss + cfg.vf_coef * value_losses.sum()
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.max_grad_norm > 0:
                    nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    stats["policy_loss"] += float(policy_loss)
                    stats["value_loss"] += float(value_losses[0])
                    stats["cost_value_loss"] += float(value_losses[1])
                    stats["entropy"] += float(entropy)
                    kl, clipped = (ratio - 1) - log_ratio, (ratio - 1).abs() > cfg.clip_range
                    if any_shielded:  # of the policy's own samples: a capped takeover's
                        own = ~e_shielded[mb]  # ratio would swamp them
                        if bool(own.any()):
                            kl, clipped = kl[own], clipped[own]
                    stats["approx_kl"] += float(kl.mean())
                    stats["clip_fraction"] += float(clipped.float().mean())
                batches += 1
        self.updates += 1
        logs = {k: v / batches for k, v in stats.items()}
        logs["cost_advantage_mean"] = float(np.mean(data["cost_advantages"]))
        return logs

    # -- checkpoints ----------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"net": self.optimizer}

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {"updates": torch.tensor(self.updates), **self.normalizer.state_tensors()}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        if "updates" in state:
            self.updates = int(state["updates"])
        self.normalizer.load_state_tensors(state)
