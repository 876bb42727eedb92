"""Envs of other packages, named as gymnasium names them.

- ``module:EnvId-vN`` imports ``module`` (which registers its ids on import, as
  Bullet-Safety-Gym, highway-env and gymnasium-robotics do), then makes ``EnvId-vN``;
- ``--import MODULE`` (repeatable) imports modules before any env is named, for ids
  registered on import and named without a module;
- a package with a registry of its own and a ``make`` function (Safety-Gymnasium's
  ``safety_gymnasium.make``) is asked when gymnasium's registry lacks the id;
- Safety-Gymnasium's six-value ``step`` (reward and cost apart) is turned into gymnasium's five
  values with the cost in ``info["cost"]`` (:class:`CostFromStep`);
- an observation that is not a flat Box (a grid of cells, a Discrete state, a Dict) is
  flattened with gymnasium's own ``FlattenObservation``, so that every agent can read it;
- a registration whose default is ``render_mode="human"`` is made without a window
  (``render_mode=None``) unless the options ask for one: runs and evaluations are headless.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any

import gymnasium as gym
from gymnasium import spaces
from gymnasium.wrappers import FlattenObservation

from safedrl.errors import UsageError


def split_env_name(name: str) -> tuple[str | None, str]:
    """``"pkg.mod:EnvId-v0"`` → ``("pkg.mod", "EnvId-v0")``; a plain id → ``(None, id)``."""
    module, sep, env_id = name.partition(":")
    if not sep:
        return None, name
    if not module or not env_id:
        raise UsageError(f"bad env name {name!r}: expected MODULE:ENV_ID, such as "
                         "highway_env:highway-fast-v0")
    return module, env_id


def import_modules(modules: Iterable[str]) -> None:
    """Import each module (it registers its envs); one line naming the module if it fails."""
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise UsageError(f"cannot import {module!r} (named to register envs): {exc}; is "
                             "its package installed in this environment?") from None


def own_registry_maker(module: str | None, env_id: str) -> Any:
    """The ``make`` of a package that registers ``env_id`` in a registry of its own, or None."""
    if module is None:
        return None
    package = importlib.import_module(module)
    make = getattr(package, "make", None)
    registry = getattr(package, "registry", None)
    if registry is None:  # Safety-Gymnasium keeps it in utils.registration
        registration = getattr(getattr(package, "utils", None), "registration", None)
        registry = getattr(registration, "registry", None)
    if callable(make) and registry is not None and env_id in registry:
        return make
    return None


class CostFromStep(gym.Wrapper):
    """A six-value ``step`` (obs, reward, cost, terminated, truncated, info) as gymnasium's
    five, its cost in ``info["cost"]``; an env that already returns five is passed through."""

    def step(self, action: Any):
        out = self.env.step(action)
        if len(out) == 5:
            return out
        obs, reward, cost, terminated, truncated, info = out
        info = dict(info)
        info["cost"] = float(cost)
        return obs, reward, terminated, truncated, info


def flat_observations(env: gym.Env) -> gym.Env:
    """``env`` with a flat Box observation: unchanged if it has one, else flattened."""
    space = env.observation_space
    if isinstance(space, spaces.Box) and len(space.shape) == 1:
        return env
    try:
        spaces.flatten_space(space)
    except NotImplementedError:  # a Graph, a Sequence: nothing flat to learn from
        return env
    return FlattenObservation(env)


def headless(env_id: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` with ``render_mode=None`` where the registration defaults to a window."""
    spec = gym.spec(env_id)
    if (spec.kwargs or {}).get("render_mode") == "human" and "render_mode" not in kwargs:
        return {**kwargs, "render_mode": None}
    return kwargs


__all__ = ["CostFromStep", "flat_observations", "headless", "import_modules",
           "own_registry_maker", "split_env_name"]
