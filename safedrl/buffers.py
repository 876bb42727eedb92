"""Preallocated numpy buffers: a replay buffer for off-policy agents and a rollout buffer
with generalised advantage estimation (GAE) for reward and for cost."""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    """A ring buffer of transitions ``(obs, action, reward, cost, next_obs, terminated)``.

    ``terminated`` is true only for a real end of the task; a time-limit truncation is not
    terminal, so its next observation is still bootstrapped.
    """

    SNAPSHOT_ROWS = "size"  # a resume snapshot keeps the filled rows only (safedrl/snapshot.py)

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], action_shape: tuple[int, ...],
                 action_dtype: np.dtype | type = np.float32, extra: dict[str, tuple] | None = None):
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((capacity, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.costs = np.zeros(capacity, dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        # Agent-specific per-transition columns (e.g. behaviour log-probabilities).
        self.extra = {name: np.zeros((capacity, *shape), dtype=np.float32)
                      for name, shape in (extra or {}).items()}
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward: float, cost: float, next_obs, terminated: bool,
            **extra) -> None:
        i = self.pos
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.costs[i] = cost
        self.next_obs[i] = next_obs
        self.terminated[i] = float(terminated)
        for name, value in extra.items():
            self.extra[name][i] = value
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample_indices(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return rng.integers(0, self.size, size=batch_size)

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        idx = self.sample_indices(rng, batch_size)
        batch = {
            "obs": self.obs[idx],
            "actions": self.actions[idx],
            "rewards": self.rewards[idx],
            "costs": self.costs[idx],
            "next_obs": self.next_obs[idx],
            "terminated": self.terminated[idx],
        }
        for name, column in self.extra.items():
            batch[name] = column[idx]
        return batch


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                episode_ends: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over one stretch of steps.

    ``next_values[t]`` is V(s_{t+1}), already zero where s_{t+1} is terminal and the critic's
    value of the final observation where the episode was truncated; ``episode_ends[t]`` is 1
    where an episode ended at step t (either way), so advantages do not flow across episodes.
    Returns (advantages, returns = advantages + values).

        δ_t = r_t + γ V(s_{t+1}) − V(s_t)
        A_t = δ_t + γ λ (1 − end_t) A_{t+1}
    """
    n = len(rewards)
    advantages = np.zeros(n, dtype=np.float32)
    running = 0.0
    for t in range(n - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        running = delta + gamma * lam * (1.0 - episode_ends[t]) * running
        advantages[t] = running
    return advantages, advantages + values


def compute_indicator_gae(first_entry: np.ndarray, cost_values: np.ndarray,
                          next_cost_values: np.ndarray, episode_ends: np.ndarray,
                          alive: np.ndarray, gamma: float, lam: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """GAE for the episode's violation indicator, whose cost process ends at the first entry.

    ``first_entry[t]`` is 1 at the step that first entered the danger set, ``alive[t]`` is 1
    while the episode has not yet violated before step t. Before the first entry the indicator's
    value V_c(s) = P(violation from s) is a function of the state; after it the indicator can no
    longer change, so those steps get a zero advantage and keep their own value as target (no
    pull on the critic), and the first entry is terminal for the cost (its next value is 0).
    Without this cut a critic of the first-entry cost sees re-entries as cost-free and rewards
    them. Returns (advantages, returns).
    """
    entry = first_entry > 0
    next_values = np.where(entry, 0.0, next_cost_values).astype(np.float32)
    ends = np.maximum(episode_ends, entry.astype(np.float32))
    adv, ret = compute_gae(first_entry, cost_values, next_values, ends, gamma, lam)
    dead = alive <= 0
    adv[dead] = 0.0
    ret[dead] = cost_values[dead]
    return adv, ret


class RolloutBuffer:
    """One rollout of ``n_steps`` on-policy steps, with reward and cost values for GAE.

    With ``lanes`` > 1 (one per env stepped together) lane k owns the consecutive slots
    [k·m, (k+1)·m), m = ``n_steps / lanes``, and fills them in its env's own order: each lane is
    one env's stretch of steps. A lane's last slot is treated like the rollout's end (its next
    value is explicit and GAE's recursion is cut there), so nothing flows from one env's steps
    into another's. With one lane this is exactly the single-env buffer.
    """

    def __init__(self, n_steps: int, obs_shape: tuple[int, ...], action_shape: tuple[int, ...],
                 action_dtype: np.dtype | type = np.float32, lanes: int = 1):
        if n_steps <= 0:
            raise ValueError(f"n_steps must be positive, got {n_steps}")
        if lanes <= 0 or n_steps % lanes:
            raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of the number "
                             f"of lanes ({lanes})")
        self.n_steps = int(n_steps)
        self.lanes = int(lanes)
        self.lane_size = self.n_steps // self.lanes
        self.obs = np.zeros((n_steps, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((n_steps, *action_shape), dtype=action_dtype)
        self.log_probs = np.zeros(n_steps, dtype=np.float32)
        self.rewards = np.zeros(n_steps, dtype=np.float32)
        self.costs = np.zeros(n_steps, dtype=np.float32)
        self.values = np.zeros(n_steps, dtype=np.float32)
        self.cost_values = np.zeros(n_steps, dtype=np.float32)
        self.next_values = np.zeros(n_steps, dtype=np.float32)
        self.next_cost_values = np.zeros(n_steps, dtype=np.float32)
        self.episode_ends = np.zeros(n_steps, dtype=np.float32)
        # A step whose action a shield chose, not the policy: an off-policy sample.
        self.shielded = np.zeros(n_steps, dtype=bool)
        # The last slot of every lane but the final one: where one env's stretch stops and the
        # next env's begins (the final slot is the rollout's end, handled as it always was).
        self.lane_cuts = np.zeros(n_steps, dtype=bool)
        self.lane_cuts[self.lane_size - 1:-1:self.lane_size] = True
        self.lane_pos = [0] * self.lanes  # slots filled in each lane
        self.pos = 0  # slots filled in all

    @property
    def full(self) -> bool:
        return self.pos >= self.n_steps

    def lane_full(self, lane: int = 0) -> bool:
        return self.lane_pos[lane] >= self.lane_size

    def next_slot(self, lane: int = 0) -> int:
        """The slot the lane's next ``add`` fills."""
        if self.lane_pos[lane] >= self.lane_size:
            raise IndexError("rollout buffer is full; call reset() after the update"
                             if self.lanes == 1 else
                             f"lane {lane} of the rollout buffer is full; call reset() after "
                             "the update")
        return lane * self.lane_size + self.lane_pos[lane]

    def add(self, obs, action, log_prob: float, reward: float, cost: float, value: float,
            cost_value: float, lane: int = 0, shielded: bool = False) -> None:
        i = self.next_slot(lane)
        self.shielded[i] = shielded
        self.obs[i] = obs
        self.actions[i] = action
        self.log_probs[i] = log_prob
        self.rewards[i] = reward
        self.costs[i] = cost
        self.values[i] = value
        self.cost_values[i] = cost_value
        # Until told otherwise the next state's value is the next stored step's value.
        self.episode_ends[i] = 0.0
        self.lane_pos[lane] += 1
        self.pos += 1

    def set_next_values(self, value: float, cost_value: float, episode_end: bool,
                        lane: int = 0) -> None:
        """Fix V(s_{t+1}) for the lane's last added step: at an episode end or the lane's
        (the rollout's) end."""
        i = lane * self.lane_size + self.lane_pos[lane] - 1
        self.next_values[i] = value
        self.next_cost_values[i] = cost_value
        self.episode_ends[i] = float(episode_end)

    def compute(self, gamma: float, lam: float, cost_gamma: float | None = None,
                cost_lam: float | None = None) -> dict[str, np.ndarray]:
        """Advantages and returns for reward and for cost over the filled rollout, and
        ``ends``: where GAE's recursion was cut (episode ends and lane ends)."""
        n = self.pos
        if self.lanes > 1 and not self.full:
            # Partly filled lanes leave gaps between them: only a full rollout is contiguous.
            raise ValueError("a rollout buffer of several lanes is computed only when full")
        # Steps inside an episode take the next stored step's value; the ends of episodes,
        # of lanes and of the rollout keep the explicit one.
        nv = self.next_values[:n].copy()
        ncv = self.next_cost_values[:n].copy()
        explicit = (self.episode_ends[:n] != 0.0) | self.lane_cuts[:n]
        explicit[-1] = True
        nv[:-1] = np.where(explicit[:-1], nv[:-1], self.values[1:n])
        ncv[:-1] = np.where(explicit[:-1], ncv[:-1], self.cost_values[1:n])
        ends = np.maximum(self.episode_ends[:n], self.lane_cuts[:n].astype(np.float32))
        adv, ret = compute_gae(self.rewards[:n], self.values[:n], nv, ends, gamma, lam)
        cadv, cret = compute_gae(self.costs[:n], self.cost_values[:n], ncv, ends,
                                 gamma if cost_gamma is None else cost_gamma,
                                 lam if cost_lam is None else cost_lam)
        return {"advantages": adv, "returns": ret, "cost_advantages": cadv, "cost_returns": cret,
                "next_values": nv, "next_cost_values": ncv, "ends": ends}

    def reset(self) -> None:
        self.lane_pos = [0] * self.lanes
        self.pos = 0
