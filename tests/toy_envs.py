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
