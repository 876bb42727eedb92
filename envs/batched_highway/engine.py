"""The engine: K highways stepped together, one decision at a time, without autoreset.

``HighwayBatch.step`` is highway-env's ``AbstractEnv.step`` for all K envs: the clock advances by
a decision period, the ego's action is applied at the first simulation step of the decision, and
each of the decision's simulation steps runs ``road.act()`` and ``road.step(dt)``
(:mod:`envs.batched_highway.dynamics`); then the observation, reward, termination, truncation
and the danger set are read out. The gymnasium envs of :mod:`envs.batched_highway.envs` add the
autoreset.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding

from envs.batched_highway import dynamics, observation, reward
from envs.batched_highway import scenario as sc
from envs.batched_highway.scenario import Scenario
from envs.batched_highway.traffic import Traffic, spawn


class HighwayBatch:
    """K copies of one highway scenario; env ``k`` draws its traffic from ``rngs[k]``."""

    def __init__(self, k: int, scenario: Scenario):
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1:
            raise ValueError(f"the batched highway needs at least one env, got {k!r}")
        self.k = int(k)
        self.scenario = scenario
        self.traffic = Traffic(self.k, 1 + scenario.vehicles_count)
        self.rngs: list[np.random.Generator | None] = [None] * self.k

    # -- episodes ------------------------------------------------------------------------

    def reset(self, rows: np.ndarray | list[int], seeds: list[int | None] | None = None,
              rngs: list[np.random.Generator] | None = None) -> None:
        """New episodes in ``rows``: each env reseeded with its seed (gymnasium's
        ``np_random``), given its generator, or drawing on from the one it has."""
        for i, k in enumerate(rows):
            if rngs is not None:
                self.rngs[k] = rngs[i]
            elif seeds is not None and seeds[i] is not None:
                self.rngs[k] = seeding.np_random(int(seeds[i]))[0]
            elif self.rngs[k] is None:
                self.rngs[k] = seeding.np_random()[0]
            spawn(self.traffic, int(k), self.rngs[k], self.scenario)

    # -- one decision ----------------------------------------------------------------------

    def check_actions(self, actions: Any) -> np.ndarray:
        """The actions as an array of K, or a ValueError that says what was wrong."""
        a = np.asarray(actions)
        if self.scenario.continuous:
            if a.shape != (self.k, 2):
                raise ValueError(f"batched highway (continuous): actions must have shape "
                                 f"({self.k}, 2), got {a.shape}")
            if not np.issubdtype(a.dtype, np.floating):
                a = a.astype(np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError("batched highway (continuous): actions must be finite")
            return a
        if a.shape != (self.k,):
            raise ValueError(f"batched highway: actions must have shape ({self.k},), one "
                             f"meta-action per env, got {a.shape}")
        if not np.issubdtype(a.dtype, np.integer):
            if not (np.issubdtype(a.dtype, np.floating) and np.all(a == np.round(a))):
                raise ValueError(f"batched highway: meta-actions are integers in [0, 4], got "
                                 f"{a.dtype} values")
            a = a.astype(np.int64)
        if np.any((a < 0) | (a >= len(sc.META_ACTIONS))):
            raise ValueError(f"batched highway: meta-actions are integers in [0, 4] "
                             f"({', '.join(sc.META_ACTIONS)}), got {a[(a < 0) | (a > 4)][0]}")
        return a

    def apply_action(self, actions: np.ndarray) -> None:
        """``action_type.act``: a meta-action for the ego's controllers, or a continuous
        action mapped to acceleration and steering (in the action's own precision, as
        highway-env's ``lmap`` computes it)."""
        t, s = self.traffic, self.scenario
        if not s.continuous:
            dynamics.ego_meta_action(t, actions, s.lanes_count, np.arange(self.k))
            return
        a = np.clip(actions, -1, 1)
        (acc_lo, acc_hi), (st_lo, st_hi) = sc.ACCELERATION_RANGE, sc.STEERING_RANGE
        acc = acc_lo + (a[:, 0] - (-1)) * (acc_hi - acc_lo) / (1 - (-1))
        steer = st_lo + (a[:, 1] - (-1)) * (st_hi - st_lo) / (1 - (-1))
        t.acceleration[:, 0] = acc.astype(np.float64)
        t.steering[:, 0] = steer.astype(np.float64)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        """One decision in every env: (obs, reward, terminated, truncated, info arrays)."""
        a = self.check_actions(actions)
        t, s = self.traffic, self.scenario
        t.time = t.time + 1 / s.policy_frequency
        dt = 1 / s.simulation_frequency
        for frame in range(s.frames):
            if frame == 0:  # highway-env acts when its step count is a multiple of the frames
                self.apply_action(a)
            dynamics.act(t, s.lanes_count, s.continuous)
            dynamics.step(t, dt, s.lanes_count)
            t.steps += 1
        r, terms = reward.rewards(t, s)
        return (self.observe(), r.astype(np.float64), reward.terminated(t, s),
                reward.truncated(t, s), self.info(terms))

    # -- read-outs -------------------------------------------------------------------------

    def observe(self) -> np.ndarray:
        return observation.observe(self.traffic, self.scenario.lanes_count)

    def info(self, terms: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
        """highway-env's info (speed, crashed, rewards) and the danger set's fields; ``terms``
        are the reward's, when the caller has them already."""
        t = self.traffic
        if terms is None:
            _, terms = reward.rewards(t, self.scenario)
        return {"speed": t.speed[:, 0].copy(), "crashed": t.crashed[:, 0].copy(),
                "rewards": terms, **reward.safety(t, self.scenario)}
