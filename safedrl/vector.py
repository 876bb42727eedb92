"""Several copies of a run's env stepped together, as gymnasium vector envs.

One env runs in this process (``SyncVectorEnv``). Several run one subprocess each
(``AsyncVectorEnv``) when a step is slow enough for the cores to share the work (highway-env: tens
of milliseconds), and in this process too when it is not (CartPole, the PyBullet drone: a step costs
less than passing it through a pipe): ``mode="auto"`` times a few steps of the run's probe env to
choose (:func:`choose_mode`). Sync or async, the envs, their seeds and the order of their
transitions are the same, so the choice changes the speed, not the numbers. Either way the autoreset
mode is gymnasium's ``SAME_STEP``: an env that ends an episode is reset inside the same ``step``,
its real final observation and the final step's ``info`` arrive in ``info["final_obs"]`` and
``info["final_info"]``. :func:`transitions` unpacks a step into one transition per env, so that no
transition crosses an episode boundary and a truncated episode bootstraps from its real last
observation.

An env registered with a ``vector_entry_point`` (the batched highway) is a vector env of its own:
``mode="native"`` (what ``auto`` picks for it) makes one such env of ``n`` with
``gymnasium.make_vec``, which steps all ``n`` at once in this process. Its autoreset must be
``SAME_STEP`` too.

The subprocesses are spawned, not forked (a forked child inherits torch's thread pools and
locks in whatever state they were in), and each builds its env with the run's env maker.
"""

from __future__ import annotations

import inspect
import signal
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv

MAX_ENVS = 4096  # envs of one run: a batched env's own limit (subprocess envs: MAX_SUBPROCESSES)
MAX_SUBPROCESSES = 256  # more subprocesses than any machine here has cores for
MODES = ("auto", "sync", "async", "native")
# A step slower than this goes to a subprocess: a pipe round trip with its pickled info costs
# a fraction of a millisecond, and on few cores the envs share them with the learner.
SUBPROCESS_STEP_S = 0.005


def step_seconds(env: gym.Env, steps: int = 10) -> float:
    """The median wall time of ``steps`` random steps of ``env`` (reset first, seed 0)."""
    env.reset(seed=0)
    env.action_space.seed(0)
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        times.append(time.perf_counter() - start)
        if terminated or truncated:
            env.reset()
    return float(np.median(times))


def native_vector(env_id: str | None) -> bool:
    """Whether gymnasium's registry gives ``env_id`` a vector entry point of its own that
    resets in the same step (gymnasium's own CartPole-v1 has one that resets in the next:
    its envs are stepped one by one instead)."""
    if env_id is None or env_id not in gym.registry:
        return False
    entry = gym.spec(env_id).vector_entry_point
    if entry is None:
        return False
    creator = load_env_creator(entry) if isinstance(entry, str) else entry
    metadata = getattr(creator, "metadata", None)
    if not isinstance(metadata, dict):  # a factory function: the class it returns
        metadata = getattr(_returned_class(creator), "metadata", None) or {}
    return metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP


def _returned_class(factory: Any) -> Any:
    """The class a factory's return annotation names (a string under postponed
    annotations: looked up in the factory's module), or None."""
    annotation = inspect.signature(factory).return_annotation
    if isinstance(annotation, str):
        return getattr(inspect.getmodule(factory), annotation, None)
    return annotation if isinstance(annotation, type) else None


def choose_mode(mode: str, n: int, probe: gym.Env) -> str:
    """"sync", "async" or "native" for ``n`` envs like ``probe``: ``auto`` takes the env's own
    vector env where it has one, else times ``probe``'s steps."""
    if mode not in MODES:
        raise ValueError(f"vector mode must be one of {', '.join(MODES)}, got {mode!r}")
    env_id = probe.spec.id if probe.spec else None
    if mode == "native" and not native_vector(env_id):
        raise ValueError(f"--vector native needs an env with a vector entry point of its own "
                         f"that resets in the same step (such as highway-batched); "
                         f"{env_id or 'this env'} has none")
    if mode == "auto" and native_vector(env_id):
        return "native"
    if mode == "native":
        return mode
    if mode == "async" and n > MAX_SUBPROCESSES:
        raise ValueError(f"at most {MAX_SUBPROCESSES} envs run in subprocesses, got {n}")
    if n == 1:
        return "sync"
    if mode != "auto":
        return mode
    if n > MAX_SUBPROCESSES:
        return "sync"
    return "async" if step_seconds(probe) > SUBPROCESS_STEP_S else "sync"


class _InSubprocess:
    """Builds the env inside its subprocess, which first stops listening to Ctrl-C: a
    terminal's SIGINT reaches the whole process group, and the run (this process) ends its
    envs itself, after it has kept its checkpoint; an env that died first would end the run in
    a traceback instead. A subprocess whose parent is gone ends at its pipe's end of file."""

    def __init__(self, make_one: Callable[[], gym.Env]):
        self.make_one = make_one

    def __call__(self) -> gym.Env:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return self.make_one()


def make_vector_env(make_one: Callable[[], gym.Env], n: int, mode: str = "async",
                    env_id: str | None = None,
                    native_kwargs: dict[str, Any] | None = None) -> VectorEnv:
    """``n`` copies of ``make_one()``: in this process for one or with ``mode="sync"``, a
    subprocess each with ``"async"``; with ``"native"``, env ``env_id``'s own vector env,
    made with ``native_kwargs`` (the env's options, as ``make_one`` applies them)."""
    if n < 1:
        raise ValueError(f"a vector env needs at least one env, got {n}")
    if mode == "native":
        if not native_vector(env_id):
            raise ValueError(f"{env_id!r} has no vector entry point")
        env = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                           **dict(native_kwargs or {}))
        if env.metadata.get("autoreset_mode") != AutoresetMode.SAME_STEP:
            raise ValueError(f"{env_id}'s vector env must reset in the same step "
                             "(gymnasium's AutoresetMode.SAME_STEP)")
        return env
    if n == 1 or mode == "sync":
        return SyncVectorEnv([make_one] * n, autoreset_mode=AutoresetMode.SAME_STEP)
    return AsyncVectorEnv([_InSubprocess(make_one)] * n, autoreset_mode=AutoresetMode.SAME_STEP,
                          context="spawn")


@dataclass
class Transition:
    """One env's part of a vector step."""

    next_obs: Any  # the real next observation: the final one where the episode ended
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]  # the step's own info (the final step's, where the episode ended)


def _info_of(info: dict[str, Any], i: int) -> dict[str, Any]:
    """Env ``i``'s entries of a vector info dict (gymnasium marks each with ``_key``)."""
    out = {}
    for key, value in info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = info.get(f"_{key}")
        if mask is None or mask[i]:
            out[key] = _info_of(value, i) if isinstance(value, dict) else value[i]
    return out


def transitions(obs: np.ndarray, rewards: np.ndarray, terminated: np.ndarray,
                truncated: np.ndarray, info: dict[str, Any]) -> list[Transition]:
    """One :class:`Transition` per env of a ``SAME_STEP`` vector step; ``obs`` is what the
    envs observe next (a reset observation where an episode ended)."""
    done = np.logical_or(terminated, truncated)
    final_obs: Sequence[Any] = info.get("final_obs", ())
    final_info: dict[str, Any] = info.get("final_info", {})
    out = []
    for i in range(len(rewards)):
        if done[i]:
            out.append(Transition(final_obs[i], float(rewards[i]), bool(terminated[i]),
                                  bool(truncated[i]), _info_of(final_info, i)))
        else:
            out.append(Transition(obs[i], float(rewards[i]), False, False, _info_of(info, i)))
    return out


def close_quietly(env: gym.Env | VectorEnv) -> None:
    """Close ``env``. Subprocess envs are terminated rather than asked: a run stopped by Ctrl-C
    or SIGTERM may have left them inside a step, whose answer would then meet a closed pipe
    (a traceback per env); they hold nothing that a clean close would keep."""
    if isinstance(env, AsyncVectorEnv):
        env.close(terminate=True)
    else:
        env.close()


__all__ = ["MAX_ENVS", "MAX_SUBPROCESSES", "MODES", "Transition", "choose_mode",
           "close_quietly", "make_vector_env", "native_vector", "step_seconds", "transitions"]
