"""TRACE: a trust-region actor-critic with experience replay under a safety constraint (chance or expected cost).

The survey's TRACE, made into an algorithm (its box clips a normalised gradient, which is not a
trust region). The pieces, top to bottom:

1. **Segments and replay.** The agent acts for ``n_steps`` env steps and keeps the segment
   (observations, actions, the behaviour policy's log-probabilities μ(a|s), rewards, costs,
   next observations, episode ends) in a replay of ``buffer_size`` transitions (10,000, the
   survey's size). Each segment is learned from once fresh (on-policy) and then, ``replay_ratio``
   times per fresh segment, batches of ``batch_segments`` replayed segments are learned from.
   With several envs each env is a lane with its own segment under construction (V-trace needs
   consecutive steps of one trajectory), its own pending decision and violation indicator; a
   lane's full segment is stored and learned from exactly as one env's. Segments then come n
   times as often per vector step but as often per env step, so the updates per env step do
   not grow with the envs.
2. **V-trace critics** (Espeholt et al. 2018). Replayed data came from older policies, so the
   targets of the reward critic and of the cost critic are corrected with truncated importance
   weights ρ_t = min(ρ̄, π/μ), c_t = min(c̄, π/μ) (ρ̄ = c̄ = 1):
   v_t = V(x_t) + δ_t + γ c_t (v_{t+1} − V(x_{t+1})),  δ_t = ρ_t (r_t + γ V(x_{t+1}) − V(x_t)),
   cut at episode ends (termination: V = 0; truncation: V of the final observation).
3. **Policy gradient** with truncated importance weights: ρ_t (r_t + γ v_{t+1} − V(x_t)) ∇ log π,
   with the reward and cost advantages combined as (A_r − λ A_c) / (1 + λ).
4. **Trust region** as in ACER (Wang et al. 2017): the gradient g with respect to the policy's
   distribution statistics φ (logits, or mean and log std) is projected per sample so that the
   linearised KL to a Polyak-averaged policy (rate ``tau``) stays within δ (``delta``):
   z = g − max(0, (kᵀg − δ) / ‖k‖²) k,  k = ∇_φ KL(π_avg ‖ π_φ); z is then back-propagated.
5. **Constraint.** The cost critic learns ``cost_signal`` as in Safeguard: the per-step danger
   cost by default, or the increment of the episode's violation indicator (whose cost process
   ends at the first entry: later steps carry no cost advantage and no cost-critic target);
   λ comes from the same PID Lagrangian, fed every ``lagrange_interval`` env
   steps with the fraction of finished training episodes that violated, against ε. With
   ``constraint="expected_cost"`` it is fed their mean episode cost against ``cost_limit``
   instead (as Safeguard's; the indicator cost signal is then refused).
6. **Normalisation** (optional, off by default; :mod:`safedrl.normalization`):
   ``normalize_obs`` and ``normalize_reward`` as PPO's. The acting policy sees observations
   normalised with the statistics of the moment; the replay keeps the raw observations and
   rewards, normalised with the current statistics whenever a batch is learned from, so old
   and fresh segments meet the networks on one scale.

Defaults are the survey's: actor lr 1e-3, critic lr 1e-2, two hidden ReLU layers (64 units),
replay 10,000, δ 0.1, γ 0.99, ε 0.05; ACER's replay ratio 4 and averaging rate 0.01. For Box
actions δ defaults to 1.0 instead: at the survey's 0.1 the trust region held a Gaussian policy
back (Pendulum-v1, 20,000 steps: −966 at δ 0.1, about −150 at δ 1.0; docs/agents.md). The
entropy bonus is ACER's 0.01 for discrete actions and 0 for Box actions: a Gaussian's entropy
has no ceiling, and past the action bounds or under a large multiplier (which scales the
reward's advantage by 1 / (1 + λ) but not the bonus) nothing pushes back, so its log std grew
without bound on the arm and the drone (docs/agents.md).

Presets, the ablations (``--preset``; ``trace[NAME]`` in ``safedrl report``):

- ``no-trust-region``: δ = 10⁹, a bound no step's linearised KL comes near, so the projection
  never acts and the update is the plain V-trace actor-critic with replay (a finite bound,
  because a run's config is recorded as strict JSON, where infinity is not a number);
- ``no-constraint``: λ ≡ 0 (``max_multiplier=0``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from safedrl.agents.base import Agent, obs_tensor
from safedrl.config import check, check_network, check_policy_blocks
from safedrl.divergence import policy_kl
from safedrl.lagrange import MEASURED_LOG_KEYS, check_constraint, constraint_multiplier
from safedrl.networks import mlp, polyak_update
from safedrl.normalization import Normalizer, check_normalization
from safedrl.residual import check_residual
from safedrl.safety import DEFAULT_COST_LIMIT, Constraint, ViolationIndicator, take_measured_cost

DISCRETE_DELTA = 0.1  # the survey's trust region
BOX_DELTA = 1.0  # measured on Pendulum-v1 (the module's docstring)
DISCRETE_ENT_COEF = 0.01  # ACER's
BOX_ENT_COEF = 0.0  # PPO's and Safeguard's: a Gaussian's entropy has no ceiling (docstring)


@dataclass(frozen=True)
class TRACEConfig:
    topology: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    lr: float = 1e-3  # the actor's
    critic_lr: float = 1e-2
    gamma: float = 0.99
    n_steps: int = 32  # segment length: consecutive steps of one env
    buffer_size: int = 10_000  # transitions
    # Replayed batches per fresh segment; with n envs the segments come n times as often per
    # vector step but as often per env step, so the updates per env step stay the same.
    replay_ratio: int = 4
    batch_segments: int = 8
    replay_start: int = 1_000  # transitions stored before replay starts
    rho_bar: float = 1.0
    c_bar: float = 1.0
    # Trust region on the linearised KL to the average policy; None: DISCRETE_DELTA for
    # discrete actions, BOX_DELTA for Box actions (the module's docstring).
    delta: float | None = None
    tau: float = 0.01  # averaging rate of the average policy
    # Entropy bonus; None: DISCRETE_ENT_COEF for discrete actions, BOX_ENT_COEF for Box.
    ent_coef: float | None = None
    vf_coef: float = 0.5
    max_grad_norm: float = 10.0  # 0 disables clipping
    log_std_init: float = 0.0
    constraint: str = "chance"  # or "expected_cost", as Safeguard's
    epsilon: float = 0.05
    cost_limit: float = DEFAULT_COST_LIMIT  # read only under constraint="expected_cost"
    cost_signal: Literal["indicator", "steps"] = "steps"  # as Safeguard's
    pid_kp: float = 1.0
    pid_ki: float = 0.5
    pid_kd: float = 0.0
    max_multiplier: float = 100.0
    lagrange_interval: int = 2_048  # env steps (summed over the envs) between multiplier updates
    normalize_obs: bool = False  # as PPO's (safedrl/normalization.py)
    normalize_reward: bool = False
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
        check_network(self.topology, self.activation)
        check_policy_blocks(self.policy_blocks)
        check_residual(self)
        check(self.lr > 0 and self.critic_lr > 0, "learning rates must be positive")
        check(0.0 <= self.gamma <= 1.0, f"gamma must lie in [0, 1], got {self.gamma}")
        check(self.n_steps > 0, f"n_steps must be positive, got {self.n_steps}")
        check(self.buffer_size >= self.n_steps, "buffer_size must hold at least one segment")
        check(self.replay_ratio >= 0, "replay_ratio must be >= 0")
        check(self.batch_segments > 0, "batch_segments must be positive")
        check(self.replay_start >= 0, "replay_start must be >= 0")
        check(self.rho_bar > 0 and self.c_bar > 0, "rho_bar and c_bar must be positive")
        check(self.delta is None or self.delta > 0, f"delta must be positive, got {self.delta}")
        check(0.0 < self.tau <= 1.0, f"tau must lie in (0, 1], got {self.tau}")
        check((self.ent_coef is None or self.ent_coef >= 0) and self.vf_coef >= 0,
              "coefficients must be >= 0")
        check(self.max_grad_norm >= 0, "max_grad_norm must be >= 0")
        check(0.0 < self.epsilon < 1.0, f"epsilon must lie in (0, 1), got {self.epsilon}")
        check(min(self.pid_kp, self.pid_ki, self.pid_kd) >= 0, "PID gains must be >= 0")
        check(self.max_multiplier >= 0, "max_multiplier must be >= 0")
        check(self.lagrange_interval > 0, "lagrange_interval must be positive")
        check_constraint(self)
        check_normalization(self)


def vtrace(values: torch.Tensor, next_values: torch.Tensor, rewards: torch.Tensor,
           log_rhos: torch.Tensor, terminated: torch.Tensor, ends: torch.Tensor, gamma: float,
           rho_bar: float = 1.0, c_bar: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """V-trace targets and policy-gradient advantages over segments, shape [B, T].

    ``values[:, t]`` = V(x_t), ``next_values[:, t]`` = V(x_{t+1}) of the step's own next
    observation (also at a truncation); ``terminated`` zeroes it; ``ends`` (terminated or
    truncated) cuts the recursion, as does the segment's end. Returns (v_t, ρ_t (r_t + γ v_{t+1}
    − V(x_t))), where v_{t+1} is the next V-trace target inside an episode and the bootstrap
    V(x_{t+1}) at its end.
    """
    rhos = log_rhos.exp()
    clipped_rho = rhos.clamp(max=rho_bar)
    cs = rhos.clamp(max=c_bar)
    bootstrap = gamma * (1.0 - terminated) * next_values
    deltas = clipped_rho * (rewards + bootstrap - values)
    T = values.shape[1]
    corrections = torch.zeros_like(values)  # v_t − V(x_t)
    running = torch.zeros_like(values[:, 0])
    for t in range(T - 1, -1, -1):
        cont = 0.0 if t == T - 1 else gamma * (1.0 - ends[:, t]) * cs[:, t]
        running = deltas[:, t] + cont * running
        corrections[:, t] = running
    vs = values + corrections
    # v_{t+1}: the next target inside the episode, the bootstrap at an end or the segment's end.
    next_vs = next_values.clone()
    inside = (1.0 - ends[:, :-1])
    next_vs[:, :-1] = inside * vs[:, 1:] + (1.0 - inside) * next_values[:, :-1]
    advantages = clipped_rho * (rewards + gamma * (1.0 - terminated) * next_vs - values)
    return vs, advantages


def project_trust_region(g: torch.Tensor, k: torch.Tensor, delta: float) -> torch.Tensor:
    """ACER's per-sample projection: the z closest to g with kᵀz ≤ δ (rows are samples)."""
    excess = ((k * g).sum(-1) - delta).clamp(min=0.0)
    scale = excess / (k * k).sum(-1).clamp(min=1e-12)
    return g - scale.unsqueeze(-1) * k


class _SegmentReplay:
    """Preallocated replay of whole segments (V-trace needs sequences, not single steps)."""

    def __init__(self, capacity: int, n_steps: int, obs_dim: int, action_shape: tuple,
                 action_dtype: Any):
        S, T = capacity, n_steps
        self.obs = np.zeros((S, T, obs_dim), np.float32)
        self.next_obs = np.zeros((S, T, obs_dim), np.float32)
        self.actions = np.zeros((S, T, *action_shape), action_dtype)
        self.log_mu = np.zeros((S, T), np.float32)
        self.rewards = np.zeros((S, T), np.float32)
        self.costs = np.zeros((S, T), np.float32)
        self.terminated = np.zeros((S, T), np.float32)
        self.ends = np.zeros((S, T), np.float32)
        self.alive = np.zeros((S, T), np.float32)  # no violation yet in the episode at this step
        self.capacity, self.size, self.pos = S, 0, 0

    def columns(self) -> tuple[np.ndarray, ...]:
        return (self.obs, self.next_obs, self.actions, self.log_mu, self.rewards, self.costs,
                self.terminated, self.ends, self.alive)

    def add(self, segment: tuple[np.ndarray, ...]) -> int:
        for column, values in zip(self.columns(), segment, strict=True):
            column[self.pos] = values
        index = self.pos
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return index

    def batch(self, idx: np.ndarray, device: torch.device,
              normalizer: Normalizer | None = None) -> tuple[torch.Tensor, ...]:
        columns = [c[idx] for c in self.columns()]
        if normalizer is not None and normalizer.active:  # the statistics of this moment
            # obs, next_obs and rewards, at their places in columns()
            columns[0] = normalizer.normalize(columns[0])
            columns[1] = normalizer.normalize(columns[1])
            columns[4] = normalizer.scale(columns[4])
        # .to() of a CPU tensor to the CPU is the tensor itself: no copy.
        return tuple(torch.from_numpy(c).to(device) for c in columns)


@dataclass
class _Lane:
    """One env's part of the agent: its segment under construction, the decision awaiting its
    ``observe`` and its episode's violation state."""

    segment: _SegmentReplay
    indicator: ViolationIndicator = field(default_factory=ViolationIndicator)
    t: int = 0  # position in the segment
    # (proposed action, its log-probability, the acting policy's statistics φ)
    pending: tuple[np.ndarray, float, list[torch.Tensor]] | None = None


class _Policy(nn.Module):
    """The actor: logits, or a Gaussian mean with a state-independent log std."""

    def __init__(self, obs_dim: int, action_space: gym.Space, cfg: TRACEConfig):
        super().__init__()
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        act_dim = int(action_space.n) if self.discrete else int(np.prod(action_space.shape))
        self.blocks = int(cfg.policy_blocks)
        if self.blocks > 1 and self.discrete:
            raise ValueError("policy_blocks > 1 needs a Box action space")
        self.net = mlp(obs_dim, act_dim, cfg.topology, cfg.activation, out_gain=0.01,
                       blocks=self.blocks)
        if not self.discrete:  # shared, like the network, across the blocks
            self.log_std = nn.Parameter(torch.full((act_dim // self.blocks,),
                                                   cfg.log_std_init))

    def statistics(self, obs: torch.Tensor) -> list[torch.Tensor]:
        """φ: the tensors the distribution is made of, per sample."""
        out = self.net(obs)
        if self.discrete:
            return [out]
        log_std = self.log_std if self.blocks == 1 else self.log_std.repeat(self.blocks)
        return [out, log_std.expand_as(out)]

    def dist(self, stats: list[torch.Tensor]):
        if self.discrete:
            return Categorical(logits=stats[0])
        return Normal(stats[0], stats[1].exp())

    def log_prob(self, d, actions: torch.Tensor) -> torch.Tensor:
        lp = d.log_prob(actions)
        return lp if self.discrete else lp.sum(-1)


class TRACE(Agent):
    name = "trace"
    # A segment must be consecutive steps of one env (V-trace follows the trajectory), so each
    # env is a lane of its own; nothing about the config depends on how many there are.
    trains_from_several_envs = True
    Config = TRACEConfig
    presets = {"no-trust-region": {"delta": 1e9}, "no-constraint": {"max_multiplier": 0.0}}

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: TRACEConfig | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or TRACEConfig(), seed,
                         device)
        cfg = self.config
        obs_dim = int(np.prod(observation_space.shape))
        # Built on the CPU (the same initial weights on every device), then moved before the
        # optimizer is made.
        self.policy = _Policy(obs_dim, action_space, cfg).to(self.device)
        self.average_policy = copy.deepcopy(self.policy).requires_grad_(False)
        self.critic = mlp(obs_dim, 2, cfg.topology, cfg.activation,  # V_r, V_c
                          out_gain=1.0).to(self.device)
        self.optimizer = torch.optim.Adam(
            [{"params": self.policy.parameters(), "lr": cfg.lr},
             {"params": self.critic.parameters(), "lr": cfg.critic_lr}], fused=True)
        discrete = self.policy.discrete
        # The trust region the config asks for, or the action space's default.
        self.delta = cfg.delta if cfg.delta is not None else (
            DISCRETE_DELTA if discrete else BOX_DELTA)
        self.ent_coef = cfg.ent_coef if cfg.ent_coef is not None else (
            DISCRETE_ENT_COEF if discrete else BOX_ENT_COEF)
        action_shape = () if discrete else tuple(action_space.shape)
        action_dtype = np.int64 if discrete else np.float32
        self.replay = _SegmentReplay(max(1, cfg.buffer_size // cfg.n_steps), cfg.n_steps,
                                     obs_dim, action_shape, action_dtype)
        self._segment_shape = (cfg.n_steps, obs_dim, action_shape, action_dtype)
        self.lanes = [self._new_lane()]  # one per env (use_envs)
        if not discrete:
            self.low = action_space.low.astype(np.float32)
            self.high = action_space.high.astype(np.float32)
        self.lagrangian = constraint_multiplier(cfg)
        self.normalizer = Normalizer.of(cfg, (obs_dim,))
        self.measured_cost = float("nan")
        self.steps = 0  # env steps, summed over the envs
        self.steps_at_lagrange = 0
        self.updates = 0

    def _new_lane(self) -> _Lane:
        return _Lane(_SegmentReplay(1, *self._segment_shape))

    def resolved_settings(self) -> dict[str, Any]:
        return {"delta": self.delta, "ent_coef": self.ent_coef}

    def use_envs(self, n: int) -> None:
        super().use_envs(n)
        self.lanes = [self._new_lane() for _ in range(n)]
        self.normalizer.use_envs(n)

    @property
    def constraint(self) -> Constraint:
        """What it is trained under, and so what its evaluations judge it by."""
        return Constraint.of(self.config)

    @property
    def segment(self) -> _SegmentReplay:
        """The first env's segment under construction (the only one with one env)."""
        return self.lanes[0].segment

    # -- acting ---------------------------------------------------------------------------
    def _env_action(self, action: np.ndarray) -> Any:
        if self.policy.discrete:
            return int(action)
        return np.clip(action, self.low, self.high)

    def act(self, obs: Any, explore: bool = False, env: int = 0) -> Any:
        # Training observations move the statistics; evaluation only reads them. The segment
        # keeps the raw observation (observe's ``obs``).
        x = self.normalizer.observation(obs, update=explore)
        with torch.no_grad():
            stats = self.policy.statistics(obs_tensor(x, self.device))
            if not explore:
                mode = stats[0].argmax(-1) if self.policy.discrete else stats[0]
                return self._env_action(mode[0].cpu().numpy())
            d = self.policy.dist(stats)
            action = d.sample()
            log_prob = float(self.policy.log_prob(d, action)[0])
        a = action[0].cpu().numpy()
        # φ too: another lane's segment may update the policy before this lane's observe, and a
        # shielded action's μ must still be the acting policy's (cloned: the Gaussian's log std
        # is a view of the parameter that an update changes in place).
        self.lanes[env].pending = (a, log_prob, [s.clone() for s in stats])
        return self._env_action(a)

    def _log_prob_of(self, stats: list[torch.Tensor], action: np.ndarray) -> float:
        with torch.no_grad():
            d = self.policy.dist(stats)
            a = torch.as_tensor(action).unsqueeze(0).to(self.device)
            return float(self.policy.log_prob(d, a)[0])

    # -- learning -------------------------------------------------------------------------
    def observe(self, obs, action, reward, cost, next_obs, terminated, truncated, env=0
                ) -> dict[str, float]:
        lane = self.lanes[env]
        if lane.pending is None:
            raise RuntimeError("observe() without a preceding act(obs, explore=True)")
        proposed, log_mu, stats = lane.pending
        lane.pending = None
        seg, t = lane.segment, lane.t
        stored = proposed
        if not self._same_action(action, proposed):  # a shield acted: keep what ran
            stored = np.asarray(action, dtype=seg.actions.dtype)
            log_mu = self._log_prob_of(stats, stored)
        seg.obs[0, t] = obs
        seg.next_obs[0, t] = next_obs
        seg.actions[0, t] = stored
        seg.log_mu[0, t] = log_mu
        seg.rewards[0, t] = reward
        self.normalizer.reward(reward, terminated or truncated, env)  # its statistics only
        indicator_cost = self.config.cost_signal == "indicator"
        seg.alive[0, t] = 0.0 if indicator_cost and lane.indicator.violated else 1.0
        first_entry = lane.indicator(cost, terminated or truncated)
        seg.costs[0, t] = first_entry if indicator_cost else cost
        seg.terminated[0, t] = float(terminated)
        seg.ends[0, t] = float(terminated or truncated)
        lane.t += 1
        self.steps += 1
        if lane.t < self.config.n_steps:
            return {}
        lane.t = 0
        return self._iterate(seg)

    def _same_action(self, executed: Any, proposed: np.ndarray) -> bool:
        if self.policy.discrete:
            return int(executed) == int(proposed)
        return np.array_equal(np.asarray(executed, dtype=np.float32),
                              self._env_action(proposed))

    def _take_rate(self) -> float | None:
        """The constraint's measured cost over the episodes finished since the last call, over
        all lanes (None if none finished): the fraction that violated, or their mean episode
        cost under ``expected_cost``; the constraint is on every env's episodes."""
        return take_measured_cost([lane.indicator for lane in self.lanes],
                                  self.config.constraint)

    def _iterate(self, segment: _SegmentReplay) -> dict[str, float]:
        """One fresh segment: maybe a multiplier update, one on-policy update, then replay."""
        cfg = self.config
        if self.steps - self.steps_at_lagrange >= cfg.lagrange_interval:
            measured = self._take_rate()
            if measured is not None:
                self.measured_cost = measured
                self.lagrangian.update(measured)
                self.steps_at_lagrange = self.steps
        index = self.replay.add(tuple(c[0] for c in segment.columns()))
        logs = self._learn(self.replay.batch(np.array([index]), self.device, self.normalizer))
        stored = self.replay.size * cfg.n_steps
        if cfg.replay_ratio and stored >= max(cfg.replay_start, cfg.n_steps):
            for _ in range(cfg.replay_ratio):
                idx = self.rng.integers(0, self.replay.size, cfg.batch_segments)
                replay_logs = self._learn(self.replay.batch(idx, self.device, self.normalizer))
            logs.update({f"replay_{k}": v for k, v in replay_logs.items()
                         if k in ("policy_loss", "value_loss", "rho_mean")})
        logs.update({"lagrange_multiplier": self.lagrangian.multiplier,
                     "lagrange_integral": self.lagrangian.integral,
                     MEASURED_LOG_KEYS[cfg.constraint]: self.measured_cost})
        return logs

    def _learn(self, batch: tuple[torch.Tensor, ...]) -> dict[str, float]:
        cfg = self.config
        obs, next_obs, actions, log_mu, rewards, costs, terminated, ends, alive = batch
        B, T = rewards.shape
        flat_obs = obs.reshape(B * T, -1)
        stats = self.policy.statistics(flat_obs)
        d = self.policy.dist(stats)
        log_pi = self.policy.log_prob(d, actions.reshape(B * T, *actions.shape[2:]))
        values = self.critic(flat_obs).reshape(B, T, 2)
        with torch.no_grad():
            next_values = self.critic(next_obs.reshape(B * T, -1)).reshape(B, T, 2)
            log_rhos = log_pi.detach().reshape(B, T) - log_mu
            v_r, adv_r = vtrace(values[..., 0].detach(), next_values[..., 0], rewards, log_rhos,
                                terminated, ends, cfg.gamma, cfg.rho_bar, cfg.c_bar)
            # The indicator's cost process ends at the first entry (terminal for the cost only);
            # after it the indicator cannot change: zero advantage, no critic target.
            entry = ((costs > 0).float() if cfg.cost_signal == "indicator"
                     else torch.zeros_like(costs))
            v_c, adv_c = vtrace(values[..., 1].detach(), next_values[..., 1], costs, log_rhos,
                                torch.maximum(terminated, entry), torch.maximum(ends, entry),
                                cfg.gamma, cfg.rho_bar, cfg.c_bar)
            adv_c = adv_c * alive
            lam = self.lagrangian.multiplier
            advantage = ((adv_r - lam * adv_c) / (1.0 + lam)).reshape(B * T)

        # Policy: per-sample objective, its gradient in φ, projected onto the trust region.
        n = B * T
        entropy = d.entropy() if self.policy.discrete else d.entropy().sum(-1)
        objective = advantage * log_pi + self.ent_coef * entropy
        g = torch.autograd.grad(objective.sum(), stats, retain_graph=True)
        with torch.no_grad():
            avg_dist = self.average_policy.dist(self.average_policy.statistics(flat_obs))
        live = [s.detach().requires_grad_(True) for s in stats]
        kl = policy_kl(avg_dist, self.policy.dist(live))
        k = torch.autograd.grad(kl.sum(), live)
        g_flat, k_flat = torch.cat(g, -1), torch.cat(k, -1)
        z = project_trust_region(g_flat, k_flat, self.delta)
        z_parts = torch.split(z, [s.shape[-1] for s in stats], dim=-1)

        value_loss = ((values[..., 0] - v_r) ** 2).mean()
        cost_value_loss = (((values[..., 1] - v_c) ** 2) * alive).sum() / alive.sum().clamp(min=1)
        self.optimizer.zero_grad(set_to_none=True)
        # Ascend z in φ (hence −z / n as the gradient of a loss), descend the critics' loss.
        torch.autograd.backward([*stats, cfg.vf_coef * (value_loss + cost_value_loss)],
                                [*(-zp / n for zp in z_parts),
                                 torch.ones((), device=self.device)])
        if cfg.max_grad_norm > 0:
            nn.utils.clip_grad_norm_([*self.policy.parameters(), *self.critic.parameters()],
                                     cfg.max_grad_norm)
        self.optimizer.step()
        polyak_update(self.average_policy, self.policy, cfg.tau)
        self.updates += 1
        with torch.no_grad():
            projected = float(((k_flat * g_flat).sum(-1) > self.delta).float().mean())
            return {"policy_loss": float(-objective.mean()), "value_loss": float(value_loss),
                    "cost_value_loss": float(cost_value_loss), "entropy": float(entropy.mean()),
                    "kl_to_average": float(kl.mean()), "projected_fraction": projected,
                    "rho_mean": float(log_rhos.exp().mean()),
                    "cost_advantage_mean": float(adv_c.mean())}

    # -- checkpoints ----------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module]:
        return {"policy": self.policy, "average_policy": self.average_policy,
                "critic": self.critic}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"all": self.optimizer}

    def extra_state(self) -> dict[str, torch.Tensor]:
        return {"steps": torch.tensor(self.steps), "updates": torch.tensor(self.updates),
                **self.lagrangian.checkpoint_tensors(), **self.normalizer.state_tensors()}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        self.steps = int(state.get("steps", 0))
        self.steps_at_lagrange = self.steps
        self.updates = int(state.get("updates", 0))
        self.lagrangian.load_checkpoint_tensors(state)
        self.normalizer.load_state_tensors(state)
