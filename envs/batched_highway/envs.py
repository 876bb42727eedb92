"""The engine as gymnasium envs: a ``VectorEnv`` of K highways, and a single env (K = 1).

The vector env resets an env that ends an episode inside the same ``step`` (gymnasium's
``SAME_STEP`` autoreset, as :mod:`safedrl.vector` expects): the returned observation is the new
episode's, the real final observation and the final step's info are in ``info["final_obs"]``
and ``info["final_info"]``, each marked by its ``_``-key. Seeding follows gymnasium's vector envs:
``reset(seed=s)`` seeds env ``i`` with ``s + i``, and later episodes draw on from each env's own
generator, so that env ``i`` runs the same episodes as a highway-env ``highway`` seeded ``s + i``.

Both envs report what envs/highway.py's worlds report in ``info``: ``speed``, ``crashed``,
``rewards`` and the danger set's ``cost``, ``danger``, ``margin``, ``headway``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs.batched_highway import observation
from envs.batched_highway.engine import HighwayBatch
from envs.batched_highway.scenario import Scenario
from envs.highway import DEFAULT_HEADWAY_S
from safedrl.vector import MAX_ENVS as MAX_BATCH  # a run's envs: one engine at most


def _spaces(continuous: bool) -> tuple[spaces.Box, spaces.Space]:
    size = observation.VEHICLES * len(observation.FEATURES)
    obs_space = spaces.Box(-1.0, 1.0, (size,), np.float32)
    act_space = (spaces.Box(-1.0, 1.0, (2,), np.float32) if continuous
                 else spaces.Discrete(5))
    return obs_space, act_space


def _rows_info(info: dict[str, Any], mask: np.ndarray) -> dict[str, Any]:
    """A vector info dict with gymnasium's ``_key`` masks (nested dicts alike)."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        out[key] = _rows_info(value, mask) if isinstance(value, dict) else value
        out[f"_{key}"] = mask.copy()
    return out


class BatchedHighwayVectorEnv(VectorEnv):
    """K batched highways (``highway-batched``, ``highway-batched-continuous``)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, continuous: bool = False,
                 config: dict[str, Any] | None = None, headway_s: float = DEFAULT_HEADWAY_S,
                 **unknown: Any):
        if unknown:
            raise TypeError(f"unexpected option(s) {', '.join(sorted(unknown))}; the batched "
                            "highway takes num_envs, config and headway_s")
        if (not isinstance(num_envs, (int, np.integer)) or isinstance(num_envs, bool)
                or not 1 <= num_envs <= MAX_BATCH):
            raise ValueError(f"the batched highway takes 1 to {MAX_BATCH} envs, got "
                             f"{num_envs!r}")
        self.scenario = Scenario.from_options(continuous, config, headway_s)
        self.batch = HighwayBatch(int(num_envs), self.scenario)
        self.num_envs = int(num_envs)
        self.single_observation_space, self.single_action_space = _spaces(continuous)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._started = False

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"the batched highway takes no reset options but reset_mask, got "
                             f"{sorted(options)}")
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset needs {self.num_envs} seeds, got {len(seeds)}")
        rows = np.arange(self.num_envs)
        if mask is not None:  # gymnasium's partial reset
            mask = np.asarray(mask, dtype=bool)
            if mask.shape != (self.num_envs,):
                raise ValueError(f"reset_mask must have shape ({self.num_envs},), got "
                                 f"{mask.shape}")
            if not self._started and not mask.all():
                raise ValueError("the first reset must reset every env")
            rows = np.flatnonzero(mask)
            seeds = [seeds[k] for k in rows]
        self.batch.reset(rows, seeds)
        self._started = True
        everyone = np.ones(self.num_envs, dtype=bool)
        return self.batch.observe(), _rows_info(self.batch.info(), everyone)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                          dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        obs, rewards, terminated, truncated, info = self.batch.step(actions)
        info["action"] = np.asarray(actions)  # highway-env's info names the action taken
        done = terminated | truncated
        everyone = np.ones(self.num_envs, dtype=bool)
        if not done.any():
            return obs, rewards, terminated, truncated, _rows_info(info, everyone)
        rows = np.flatnonzero(done)
        final_obs = np.full(self.num_envs, None, dtype=object)
        for k in rows:
            final_obs[k] = obs[k]
        final_info = _rows_info(info, done)
        self.batch.reset(rows)
        out = _rows_info(self.batch.info(), everyone)
        out["final_obs"], out["_final_obs"] = final_obs, done.copy()
        out["final_info"], out["_final_info"] = final_info, done.copy()
        return self.batch.observe(), rewards, terminated, truncated, out


class BatchedHighwayEnv(gym.Env):
    """One batched highway as a plain gymnasium env (the engine with K = 1).

    It also offers ``road_state()``, through a highway-env world that mirrors it, so that the
    highway controllers (rule driver, MPC) drive it as they drive the ``highway`` worlds."""

    metadata = {"render_modes": []}

    def __init__(self, continuous: bool = False, config: dict[str, Any] | None = None,
                 headway_s: float = DEFAULT_HEADWAY_S, render_mode: str | None = None):
        if render_mode is not None:
            raise ValueError("the batched highway does not render; watch a policy on the "
                             "'highway' world instead")
        self.scenario = Scenario.from_options(continuous, config, headway_s)
        self.continuous = continuous
        self.batch = HighwayBatch(1, self.scenario)
        self.observation_space, self.action_space = _spaces(continuous)
        self._mirror = None
        self._episode: object = None
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError(f"the batched highway takes no reset options, got "
                             f"{sorted(options)}")
        self.batch.reset([0], rngs=[self.np_random])
        self._episode = object()
        self._started = True
        # highway-env's reset puts a sampled action in its info, drawing on the action space.
        return self.batch.observe()[0], self._info(self.action_space.sample())

    def step(self, action: Any):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action)
        if self.continuous:
            if action.shape != (2,):
                raise ValueError(f"batched highway (continuous): an action has shape (2,), "
                                 f"got {action.shape}")
            batch_action = action[None]
        else:
            if action.shape != ():
                raise ValueError(f"batched highway: an action is one meta-action (an integer "
                                 f"in [0, 4]), got shape {action.shape}")
            batch_action = action.reshape(1)
        obs, rewards, terminated, truncated, _ = self.batch.step(batch_action)
        return (obs[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]),
                self._info(action))

    def _info(self, action: Any) -> dict[str, Any]:
        info = self.batch.info()
        out = {key: info[key][0] for key in ("speed", "crashed", "cost", "margin", "headway")}
        out = {key: (bool(v) if key == "crashed" else float(v)) for key, v in out.items()}
        out["danger"] = list(info["danger"][0])
        out["rewards"] = {key: float(v[0]) for key, v in info["rewards"].items()}
        out["action"] = action
        return out

    def road_state(self):
        """The ego and its road as highway-env objects (see envs/highway.py's RoadState)."""
        if self._mirror is None:
            from envs.batched_highway.transfer import HighwayEnvMirror

            self._mirror = HighwayEnvMirror(self.batch)
        return self._mirror.show(self._episode).road_state()


def _default_config() -> dict[str, Any]:
    """The highway-env settings the engine models, at the ``highway`` world's values (what
    ``--env-set`` lists for these envs)."""
    return Scenario().highway_env_config()


# Explicit signatures: envs/options.py reads an env's options from its entry point's.
def make_discrete(config: dict[str, Any] | None = None, headway_s: float = DEFAULT_HEADWAY_S,
                  render_mode: str | None = None) -> BatchedHighwayEnv:
    return BatchedHighwayEnv(False, config, headway_s, render_mode)


def make_continuous(config: dict[str, Any] | None = None, headway_s: float = DEFAULT_HEADWAY_S,
                    render_mode: str | None = None) -> BatchedHighwayEnv:
    return BatchedHighwayEnv(True, config, headway_s, render_mode)


make_discrete.default_config = make_continuous.default_config = _default_config  # type: ignore[attr-defined]


def make_discrete_vector(num_envs: int = 1, **kwargs: Any) -> BatchedHighwayVectorEnv:
    return BatchedHighwayVectorEnv(num_envs, continuous=False, **kwargs)


def make_continuous_vector(num_envs: int = 1, **kwargs: Any) -> BatchedHighwayVectorEnv:
    return BatchedHighwayVectorEnv(num_envs, continuous=True, **kwargs)
