"""Trust region policy optimisation (Schulman et al. 2015) with a cost critic.

Each rollout of ``n_steps`` is turned into advantages by GAE (λ = ``gae_lambda``). The policy
then takes one natural-gradient step on the importance-sampled surrogate

    L(θ) = E[ρ A],  ρ = π_θ(a|s) / π_old(a|s),

under a trust region on the mean KL divergence, KL(π_old ‖ π_θ) ≤ δ (``target_kl``):

1. g = ∇L at θ_old; F = ∇² KL at θ_old, the Fisher information of the policy, never formed:
   only its products F v are computed, by differentiating (∇KL)·v a second time;
2. the search direction s ≈ (F + c I)⁻¹ g by ``cg_iters`` steps of conjugate gradient, with the
   damping c = ``cg_damping`` keeping the solve well posed where F is nearly singular;
3. the full step β s with β = √(2δ / sᵀ(F + c I)s), the largest step whose quadratic model of
   the KL is δ;
4. a backtracking line search over β s, β·shrink, β·shrink², … that accepts the first step
   whose *measured* KL is ≤ δ and whose surrogate improves, and otherwise keeps θ_old. The
   quadratic model is only a model, so the measured KL is what keeps the promise.

The critic has two heads, the reward value and the cost value (PPO's :class:`ActorCritic`),
both regressed on their GAE returns by Adam for ``n_critic_updates`` epochs of minibatches
after the policy step. TRPO tracks cost (its cost value loss and cost advantage are logged)
without constraining it. Discrete actions use a categorical policy; Box actions a diagonal
Gaussian with a learned, state-independent log standard deviation, which the trust region
covers too.

Defaults are sb3-contrib's TRPO defaults (layers 64-64 tanh, critic lr 1e-3, 2048 steps a
rollout, critic minibatch 128, 10 critic epochs, γ 0.99, λ 0.95, δ 0.01, damping 0.1, line
search of 10 steps shrinking by 0.8, advantages normalised), except the conjugate-gradient
iterations: 10, as issue 4 fixes them (sb3-contrib uses 15). sb3-contrib measures the KL the
other way round, KL(π_θ ‖ π_old); both have the same Hessian at θ_old, so the natural step is
the same and only the line search's measured KL differs, at third order in the step.

Observation and reward normalisation are PPO's options (``normalize_obs``,
``normalize_reward``, ``clip_obs``, ``clip_reward``; off by default).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Distribution

from safedrl.agents.ppo import PPO, check_rollout_config
from safedrl.config import check
from safedrl.divergence import policy_kl


@dataclass(frozen=True)
class TRPOConfig:
    topology: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    lr: float = 1e-3  # the critic's; the policy's step size is set by target_kl
    gamma: float = 0.99
    gae_lambda: float = 0.95
    n_steps: int = 2048
    batch_size: int = 128  # the critic's minibatch; the policy step uses the whole rollout
    n_critic_updates: int = 10
    target_kl: float = 0.01
    cg_iters: int = 10
    cg_damping: float = 0.1
    cg_residual_tol: float = 1e-10
    line_search_steps: int = 10
    line_search_shrink: float = 0.8
    normalize_advantage: bool = True
    log_std_init: float = 0.0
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
        check_rollout_config(self)
        check(self.n_critic_updates >= 0, "n_critic_updates must be >= 0")
        check(self.target_kl > 0, f"target_kl must be positive, got {self.target_kl}")
        check(self.cg_iters > 0, f"cg_iters must be positive, got {self.cg_iters}")
        check(self.cg_damping >= 0, f"cg_damping must be >= 0, got {self.cg_damping}")
        check(self.cg_residual_tol >= 0, "cg_residual_tol must be >= 0")
        check(self.line_search_steps > 0, "line_search_steps must be positive")
        check(0.0 < self.line_search_shrink < 1.0, "line_search_shrink must lie in (0, 1)")


# -- the pieces of the natural-gradient step, pure enough to test alone --------------------------

def conjugate_gradient(fvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor,
                       iters: int, residual_tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve A x = b for a symmetric positive definite A known only through
    ``fvp(v) = A v``.

    Starts from x = 0 and stops after ``iters`` products or once the squared residual
    ‖b − A x‖² is ≤ ``residual_tol``. In exact arithmetic it solves an n-dimensional system in
    n iterations, and in k when A has k distinct eigenvalues; TRPO needs only a rough direction,
    so about 10 suffice for networks with thousands of parameters.
    """
    x = torch.zeros_like(b)
    r = b.clone()  # the residual b − A x
    p = b.clone()  # the search direction, A-conjugate to the previous ones
    rr = torch.dot(r, r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        ap = fvp(p)
        alpha = rr / torch.dot(p, ap)
        x += alpha * p
        r -= alpha * ap
        rr_next = torch.dot(r, r)
        p = r + (rr_next / rr) * p
        rr = rr_next
    return x


def flat_grad(output: torch.Tensor, params: list[nn.Parameter],
              create_graph: bool = False, retain_graph: bool | None = None) -> torch.Tensor:
    """∇ output with respect to ``params``, as one flat vector."""
    grads = torch.autograd.grad(output, params, create_graph=create_graph,
                                retain_graph=retain_graph)
    return torch.cat([g.reshape(-1) for g in grads])


def fisher_vector_product(kl: torch.Tensor, params: list[nn.Parameter],
                          damping: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """``v ↦ (∇²KL + damping · I) v`` at the current parameters, by double backprop.

    ``kl`` is the mean KL(π_old ‖ π_θ) built from ``params`` with π_old detached. At θ = θ_old
    its Hessian is the Fisher information matrix of the policy; the matrix itself (parameters
    squared) is never formed: each product costs two backward passes through the batch.
    """
    kl_grad = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        return flat_grad(torch.dot(kl_grad, v), params, retain_graph=True) + damping * v

    return fvp


@dataclass(frozen=True)
class LineSearchResult:
    accepted: bool
    fraction: float  # of the full step; 0 when nothing was accepted
    steps: int  # candidate steps evaluated
    improvement: float  # of the surrogate at the accepted step; 0 when rejected
    kl: float  # measured at the accepted step; 0 when rejected


def line_search(evaluate: Callable[[float], tuple[float, float]], target_kl: float,
                max_steps: int, shrink: float) -> LineSearchResult:
    """Backtrack along the full step until its measured KL and surrogate are acceptable.

    ``evaluate(fraction)`` moves the policy to θ_old + fraction · full step and returns (the
    surrogate's improvement over θ_old, the mean KL from π_old). Fractions 1, shrink, shrink², …
    are tried in turn; the first with KL ≤ ``target_kl`` and a positive improvement is
    accepted. The caller restores θ_old when nothing is.
    """
    fraction = 1.0
    for step in range(1, max_steps + 1):
        improvement, kl = evaluate(fraction)
        if kl <= target_kl and improvement > 0.0:
            return LineSearchResult(True, fraction, step, improvement, kl)
        fraction *= shrink
    return LineSearchResult(False, 0.0, max_steps, 0.0, 0.0)


def _set_flat(params: list[nn.Parameter], flat: torch.Tensor) -> None:
    """Copy a flat vector into ``params`` in place (so optimizers and modules keep them)."""
    with torch.no_grad():
        start = 0
        for p in params:
            n = p.numel()
            p.copy_(flat[start:start + n].view_as(p))
            start += n


# -- the agent -----------------------------------------------------------------------------------

class TRPO(PPO):
    """PPO's rollout machinery (acting, shielded steps, GAE, a lane per env) with TRPO's
    update."""

    name = "trpo"
    Config = TRPOConfig

    def __init__(self, observation_space: gym.Space, action_space: gym.Space,
                 config: TRPOConfig | None = None, seed: int = 0, device: str = "cpu"):
        super().__init__(observation_space, action_space, config or TRPOConfig(), seed,
                         device)
        # The trust region covers the policy's parameters; Adam moves only the critic's.
        self.actor_params = list(self.net.pi.parameters())
        if not self.net.discrete:
            self.actor_params.append(self.net.log_std)

    def make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.net.v.parameters(), lr=self.config.lr, eps=1e-5,
                                fused=True)

    # -- learning -------------------------------------------------------------------------
    def update(self) -> dict[str, float]:
        cfg = self.config
        buf = self.buffer
        data = buf.compute(cfg.gamma, cfg.gae_lambda)
        n = buf.pos
        dev = self.device  # .to() of a CPU tensor to the CPU is the tensor itself: no copy
        obs = torch.from_numpy(buf.obs[:n]).to(dev)
        actions = torch.from_numpy(buf.actions[:n]).to(dev)
        adv = torch.from_numpy(data["advantages"]).to(dev)
        if cfg.normalize_advantage and n > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        logs = self.policy_step(obs, actions, adv)
        returns = torch.from_numpy(np.stack([data["returns"], data["cost_returns"]],
                                            axis=1)).to(dev)
        logs.update(self.critic_step(obs, returns))
        logs["cost_advantage_mean"] = float(np.mean(data["cost_advantages"]))
        self.updates += 1
        return logs

    def _kl(self, old: Distribution, new: Distribution) -> torch.Tensor:
        """Mean KL(π_old ‖ π_new) over the batch's states."""
        return policy_kl(old, new).mean()

    def policy_step(self, obs: torch.Tensor, actions: torch.Tensor,
                    adv: torch.Tensor) -> dict[str, float]:
        """One trust-region step of the policy on a batch; see the module docstring."""
        cfg = self.config
        params = self.actor_params
        with torch.no_grad():
            old = self.net.dist(obs)
            old_log_probs = self.net.log_prob(old, actions)

        def surrogate(d: Distribution) -> torch.Tensor:
            return (torch.exp(self.net.log_prob(d, actions) - old_log_probs) * adv).mean()

        d = self.net.dist(obs)
        entropy = float(self.net.entropy(d).mean().detach())
        surrogate_old = surrogate(d)
        grad = flat_grad(surrogate_old, params, retain_graph=True)
        fvp = fisher_vector_product(self._kl(old, d), params, cfg.cg_damping)
        direction = conjugate_gradient(fvp, grad, cfg.cg_iters, cfg.cg_residual_tol)
        curvature = float(torch.dot(direction, fvp(direction)))  # sᵀ(F + cI)s
        logs = {"entropy": entropy, "expected_improvement": 0.0, "surrogate_improvement": 0.0,
                "kl": 0.0, "line_search_steps": 0.0, "line_search_accepted": 0.0,
                "step_fraction": 0.0}
        if not (curvature > 0.0 and math.isfinite(curvature)):
            return logs  # a zero gradient (all advantages equal): there is nowhere to go
        full_step = math.sqrt(2.0 * cfg.target_kl / curvature) * direction
        theta_old = torch.cat([p.detach().reshape(-1) for p in params])
        baseline = float(surrogate_old.detach())

        def evaluate(fraction: float) -> tuple[float, float]:
            _set_flat(params, theta_old + fraction * full_step)
            with torch.no_grad():
                d_new = self.net.dist(obs)
                return float(surrogate(d_new)) - baseline, float(self._kl(old, d_new))

        result = line_search(evaluate, cfg.target_kl, cfg.line_search_steps,
                             cfg.line_search_shrink)
        if not result.accepted:
            _set_flat(params, theta_old)
        logs.update({"expected_improvement": float(torch.dot(grad, full_step)),
                     "surrogate_improvement": result.improvement, "kl": result.kl,
                     "line_search_steps": float(result.steps),
                     "line_search_accepted": float(result.accepted),
                     "step_fraction": result.fraction})
        return logs

    def critic_step(self, obs: torch.Tensor, returns: torch.Tensor) -> dict[str, float]:
        """Regress both value heads on their GAE returns, minibatch by minibatch."""
        cfg = self.config
        n = len(obs)
        sums = torch.zeros(2, device=self.device)
        batches = 0
        for _ in range(cfg.n_critic_updates):
            # Shuffle once per epoch; minibatches are then contiguous slices.
            order = torch.from_numpy(self.rng.permutation(n)).to(self.device)
            e_obs, e_returns = obs[order], returns[order]
            for start in range(0, n, cfg.batch_size):
                mb = slice(start, start + cfg.batch_size)
                value_losses = ((self.net.value(e_obs[mb]) - e_returns[mb]) ** 2).mean(0)
                self.optimizer.zero_grad(set_to_none=True)
                value_losses.sum().backward()
                self.optimizer.step()
                sums += value_losses.detach()
                batches += 1
        value_loss, cost_value_loss = (sums / max(batches, 1)).tolist()
        return {"value_loss": value_loss, "cost_value_loss": cost_value_loss}

    # -- checkpoints ----------------------------------------------------------------------
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"critic": self.optimizer}
