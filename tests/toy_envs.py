"""Tiny worlds for the safe agents' tests: small enough to learn in seconds."""

import gymnasium as gym
import numpy as np


class Ledge(gym.Env):
    """A walk along cells 0–4 that pays more the further right, most on the ledge (cell 4),
    which is the danger set.

    Start at 0; actions left, stay, right; 20 steps. The reward-optimal policy walks onto the
    ledge and stays (return 9.1) and violates in every episode; the best policy that never
    violates stops at cell 3 (return 5.7). So reward alone and the chance constraint disagree,
    which CartPole cannot show (a policy that balances well also keeps its cart centred).
    """

    observation_space = gym.spaces.Box(0.0, 1.0, (5,), np.float32)
    action_space = gym.spaces.Discrete(3)
    PAY = (0.0, 0.1, 0.2, 0.3, 0.5)
    LENGTH = 20

    def _obs(self) -> np.ndarray:
        obs = np.zeros(5, np.float32)
        obs[self.x] = 1.0
        return obs

    def _info(self) -> dict:
        danger = ["ledge"] if self.x == 4 else []
        return {"cost": float(bool(danger)), "danger": danger, "margin": 4.0 - self.x}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = 0, 0
        return self._obs(), self._info()

    def step(self, action):
        self.x = int(np.clip(self.x + int(action) - 1, 0, 4))
        self.t += 1
        return self._obs(), self.PAY[self.x], False, self.t >= self.LENGTH, self._info()


def drive(agent, env: gym.Env, steps: int, seed: int = 0) -> list[dict[str, float]]:
    """``steps`` env steps of act/observe as the training loop does (minus the files); the
    logs of every update, in order."""
    updates = []
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action = agent.act(obs, explore=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        logs = agent.observe(obs, action, float(reward), float(info["cost"]), next_obs,
                             terminated, truncated)
        if logs:
            updates.append(logs)
        obs = env.reset()[0] if terminated or truncated else next_obs
    return updates


def train_on(agent, env: gym.Env, steps: int, seed: int = 0):
    """Drive ``agent`` through ``steps`` env steps; the agent."""
    drive(agent, env, steps, seed)
    return agent


class Chain(gym.Env):
    """Osband et al.'s chain (2016, figure 3): cells 0 … N−1, start at cell 1, actions left and
    right, N + 9 steps an episode; 0.001 for stepping left in cell 0, 1 for each step in
    cell N−1. Observations are the thermometer code 1{i ≤ cell}. Reaching the far end takes
    N − 2 rights in a row of the first N + 9 steps: about 2.7e-4 an episode for uniform actions
    at N = 20, and a dithering learner that has found the 0.001 never gets there; deep
    exploration (one posterior sample held for an episode) does."""

    action_space = gym.spaces.Discrete(2)

    def __init__(self, n: int = 20):
        self.n = n
        self.observation_space = gym.spaces.Box(0.0, 1.0, (n,), np.float32)
        self.reached_end = 0  # episodes that reached cell N−1

    def _obs(self) -> np.ndarray:
        return (np.arange(self.n) <= self.x).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t, self._counted = 1, 0, False
        return self._obs(), {"cost": 0.0, "danger": [], "margin": 1.0}

    def step(self, action):
        reward = 0.0
        if int(action) == 0:
            reward = 0.001 if self.x == 0 else 0.0
            self.x = max(self.x - 1, 0)
        else:
            self.x = min(self.x + 1, self.n - 1)
        if self.x == self.n - 1:
            reward = 1.0
            if not self._counted:
                self.reached_end += 1
                self._counted = True
        self.t += 1
        return (self._obs(), reward, False, self.t >= self.n + 9,
                {"cost": 0.0, "danger": [], "margin": 1.0})


class Targets(gym.Env):
    """``vehicles`` one-step tasks side by side: vehicle i sees its own target t_i ~ U(−1, 1)
    and is paid −|a_i − t_i| for its action, given apart in ``info["vehicle_rewards"]`` (the
    swarm's shape: observations and actions concatenated vehicle by vehicle). The joint reward
    is their sum. A uniform action scores −2/3 per vehicle; t_i itself scores 0."""

    def __init__(self, vehicles: int = 3):
        self.n = vehicles
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (vehicles,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (vehicles,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.targets = self.np_random.uniform(-1.0, 1.0, self.n).astype(np.float32)
        return self.targets.copy(), {"cost": 0.0, "danger": [], "margin": 1.0}

    def step(self, action):
        shares = -np.abs(np.clip(action, -1.0, 1.0) - self.targets).astype(np.float64)
        info = {"cost": 0.0, "danger": [], "margin": 1.0, "vehicle_rewards": shares}
        return self.targets.copy(), float(shares.sum()), True, False, info


class Indifferent(gym.Env):
    """A world whose return does not depend on the action: reward 0, no danger, 50 steps.

    Where the action does not matter the reward's advantage is noise, which is what a Gaussian
    policy meets past the bounds its actions are clipped to, and what a safe agent meets when
    (A_r − λ A_c) / (1 + λ) is scaled down by a large multiplier."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    LENGTH = 50

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {"cost": 0.0}

    def step(self, action):
        self.t += 1
        obs = self.np_random.uniform(-1, 1, 3).astype(np.float32)
        return obs, 0.0, False, self.t >= self.LENGTH, {"cost": 0.0}
