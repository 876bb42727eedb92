"""What ``safedrl train --resume RUN_DIR`` continues from: ``resume.pt`` beside the checkpoint.

A run writes it after each vector step that held an evaluation (atomically, as the checkpoint):
the agent whole (networks, optimizers, multiplier and PID terms, normalisers, replay or rollout
buffer, its random generators: :mod:`safedrl.snapshot`), the global random generators, the
action space's, the loop's own state (step, episodes under way, the means being gathered, the
metrics so far, how many rows each CSV held), and where every env stands.

Where an env stands is not something an env can hand over (a PyBullet client, highway-env's
vehicles), so each env of a run is wrapped in an :class:`EpisodeRecorder`: it keeps how its
current episode began (the reset seed, or its generator's state before an unseeded reset) and
the actions since. A resumed run makes the envs again, starts each episode over the same way
and replays its actions; for a deterministic env that is the same state, and the resumed run
checks it against the observations it saved and says so on stderr where they differ. An env
that is a vector env of its own (the batched highway) is arrays: it is captured and restored
whole.

A resumed run therefore starts again from the last evaluation before the stop: what was done
after it is done again (and its rows in the CSV files are dropped first). The file is removed
when the run finishes.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

FILE = "resume.pt"
FORMAT = "safedrl-resume/1"


class EpisodeRecorder(gym.Wrapper):
    """Keeps what it takes to bring its env back to where the current episode stands."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.episode_start: dict[str, Any] = {"seed": None, "rng": None}
        self.episode_actions: list[np.ndarray] = []
        self.pending_replay: dict[str, Any] | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        rng = None if seed is not None else _rng_state(self.env)
        self.episode_start = {"seed": seed, "rng": rng, "options": options}
        self.episode_actions = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any):
        self.episode_actions.append(np.array(action, copy=True))
        return self.env.step(action)

    def episode_record(self) -> dict[str, Any]:
        return {"start": self.episode_start, "actions": list(self.episode_actions)}

    def replay_pending(self) -> Any:
        """Start the episode of ``pending_replay`` over and replay its actions; the last
        observation (what the agent would see next)."""
        record, self.pending_replay = self.pending_replay, None
        assert record is not None
        start = record["start"]
        if start["rng"] is not None:
            _set_rng_state(self.env, start["rng"])
        obs, _ = self.reset(seed=start["seed"], options=start.get("options"))
        for action in record["actions"]:
            obs, _, terminated, truncated, _ = self.step(action)
            if terminated or truncated:  # cannot be: the record is of an unfinished episode
                raise RuntimeError("a replayed episode ended early: the env is not "
                                   "deterministic under replay")
        return obs


def _rng_state(env: gym.Env) -> dict[str, Any] | None:
    generator = getattr(env.unwrapped, "_np_random", None)
    return None if generator is None else generator.bit_generator.state


def _set_rng_state(env: gym.Env, state: dict[str, Any]) -> None:
    env.unwrapped.np_random.bit_generator.state = state


__all__ = ["FILE", "FORMAT", "EpisodeRecorder"]
