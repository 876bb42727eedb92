"""Running observation and reward normalisation, an option of PPO, TRPO, Safeguard and TRACE.

What Stable-Baselines3's ``VecNormalize`` does to a vector env, done inside the agent instead,
so that the env, evaluation and every decider stay as they are:

- **Observations**, per feature: (x − mean) / √(var + 1e-8), clipped to ±``clip_obs``, with
  the running mean and (population) variance of every observation the agent has acted on in
  training. Before the first one they are mean 0, variance 1: only the clip acts.
- **Rewards**: r / √(var_R + 1e-8), clipped to ±``clip_reward``, where var_R is the running
  variance of the discounted return R ← γ R + r. R is kept per env index (each env's own
  episode, reset at its end); the statistics are shared by all of them, as one policy acts in
  every env. The reward is only scaled, never shifted: a shift would change what ending an
  episode early is worth.

Costs are never normalised: the constraint is on their own scale.

The statistics move only while training: with ``update=True`` from ``act(obs, explore=True)``
and from each reward in ``observe``. ``act(obs, explore=False)`` (evaluation, certification)
reads them and never moves them. They go into the agent's checkpoint as float64 tensors
(:meth:`Normalizer.state_tensors`); the per-env discounted returns are episode state and do not.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from safedrl.config import check

VARIANCE_FLOOR = 1e-8  # inside the square root, as VecNormalize's epsilon
CHECKPOINT_PREFIX = "normalizer_"


def check_normalization(cfg: Any) -> None:
    """The range checks of the normalisation fields every config that has them shares."""
    check(cfg.clip_obs > 0, f"clip_obs must be positive, got {cfg.clip_obs}")
    check(cfg.clip_reward > 0, f"clip_reward must be positive, got {cfg.clip_reward}")


class RunningMeanStd:
    """Mean and population variance (numpy's ``var``, ddof 0) of a stream of arrays of one
    shape, merged batch by batch (Chan, Golub and LeVeque's pairwise update), in float64."""

    def __init__(self, shape: tuple[int, ...] = ()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 0.0

    def update(self, batch: np.ndarray) -> None:
        """Add a batch of rows (shape (n, *shape)) to the statistics."""
        x = np.asarray(batch, dtype=np.float64).reshape(-1, *self.mean.shape)
        n = x.shape[0]
        if n == 0:
            return
        mean, var = x.mean(axis=0), x.var(axis=0)
        if self.count == 0:  # the first batch replaces the identity's placeholders
            self.mean, self.var, self.count = mean, var, float(n)
            return
        total = self.count + n
        delta = mean - self.mean
        m2 = self.var * self.count + var * n + delta**2 * (self.count * n / total)
        self.mean = self.mean + delta * (n / total)
        self.var = m2 / total
        self.count = total

    def std(self) -> np.ndarray:
        return np.sqrt(self.var + VARIANCE_FLOOR)


class Normalizer:
    """An agent's observation and reward normalisation (see the module docstring); with both
    switched off every method hands its input back untouched."""

    def __init__(self, obs_shape: tuple[int, ...], gamma: float, normalize_obs: bool,
                 normalize_reward: bool, clip_obs: float, clip_reward: float):
        self.normalize_obs = normalize_obs
        self.normalize_reward = normalize_reward
        self.clip_obs, self.clip_reward, self.gamma = clip_obs, clip_reward, gamma
        self.obs_stats = RunningMeanStd(tuple(obs_shape))
        self.return_stats = RunningMeanStd(())
        self.returns = np.zeros(1, np.float64)  # the discounted return of each env's episode

    @classmethod
    def of(cls, cfg: Any, obs_shape: tuple[int, ...]) -> Normalizer:
        return cls(obs_shape, cfg.gamma, cfg.normalize_obs, cfg.normalize_reward, cfg.clip_obs,
                   cfg.clip_reward)

    @property
    def active(self) -> bool:
        return self.normalize_obs or self.normalize_reward

    def use_envs(self, n: int) -> None:
        self.returns = np.zeros(n, np.float64)

    def observation(self, obs: Any, update: bool = False) -> Any:
        """``obs`` normalised (float32); with ``update`` it first joins the statistics."""
        if not self.normalize_obs:
            return obs
        if update:
            self.obs_stats.update(np.asarray(obs)[None])
        return self.normalize(np.asarray(obs))

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Observations of any leading shape normalised with the statistics as they are."""
        if not self.normalize_obs:
            return obs
        stats = self.obs_stats
        z = (np.asarray(obs, np.float64) - stats.mean) / stats.std()
        return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

    def reward(self, reward: float, episode_end: bool, env: int = 0) -> float:
        """One training reward of env ``env``, scaled; it updates the return's statistics."""
        if not self.normalize_reward:
            return reward
        self.returns[env] = self.returns[env] * self.gamma + reward
        self.return_stats.update(self.returns[env:env + 1])
        scaled = float(self.scale(np.float64(reward)))
        if episode_end:
            self.returns[env] = 0.0
        return scaled

    def scale(self, rewards: np.ndarray) -> np.ndarray:
        """Rewards scaled by the return's statistics as they are (a replay's rewards)."""
        if not self.normalize_reward:
            return rewards
        scaled = np.asarray(rewards, np.float64) / float(self.return_stats.std())
        return np.clip(scaled, -self.clip_reward, self.clip_reward).astype(np.float32)

    # -- checkpoints ------------------------------------------------------------------------
    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The statistics as float64 tensors for the agent's ``extra_state``; none while
        normalisation is off, so such a checkpoint is what it always was."""
        if not self.active:
            return {}
        out: dict[str, torch.Tensor] = {}
        for name, stats in (("obs", self.obs_stats), ("return", self.return_stats)):
            # np.array copies, and keeps a 0-d result (the return's) an array for torch.
            out[f"{CHECKPOINT_PREFIX}{name}_mean"] = torch.from_numpy(np.array(stats.mean))
            out[f"{CHECKPOINT_PREFIX}{name}_var"] = torch.from_numpy(np.array(stats.var))
            out[f"{CHECKPOINT_PREFIX}{name}_count"] = torch.tensor(stats.count,
                                                                   dtype=torch.float64)
        return out

    def load_state_tensors(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore :meth:`state_tensors`; a checkpoint without them leaves the statistics as
        they are. A shape that does not fit the observations is a ValueError."""
        for name, stats in (("obs", self.obs_stats), ("return", self.return_stats)):
            keys = [f"{CHECKPOINT_PREFIX}{name}_{part}" for part in ("mean", "var", "count")]
            if not all(k in state for k in keys):
                continue
            mean = state[keys[0]].detach().cpu().to(torch.float64).numpy().copy()
            var = state[keys[1]].detach().cpu().to(torch.float64).numpy().copy()
            if mean.shape != stats.mean.shape or var.shape != stats.mean.shape:
                raise ValueError(f"normalisation statistics of shape {mean.shape} do not fit "
                                 f"observations of shape {stats.mean.shape}")
            stats.mean, stats.var, stats.count = mean, var, float(state[keys[2]])

    def start_from(self, state: Mapping[str, torch.Tensor], weight: float) -> None:
        """Begin a new run from another run's statistics (``train --init``): they are loaded,
        then counted as at most ``weight`` observations, so that the new run's own
        observations outweigh them within a few rollouts (its world may differ: that is why
        it is a new run). A feature that never varied in the old run (variance at the floor:
        a slot that always read "nothing there") has no scale to keep and starts at unit
        variance, as a fresh normaliser's does; otherwise its first values in the new world
        would all be clipped to ±``clip_obs``."""
        self.load_state_tensors(state)
        for stats in (self.obs_stats, self.return_stats):
            stats.count = min(stats.count, float(weight))
        constant = self.obs_stats.var <= VARIANCE_FLOOR
        self.obs_stats.var = np.where(constant, 1.0, self.obs_stats.var)
