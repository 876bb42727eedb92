"""What every agent is to the training loop, evaluation and checkpoints.

An agent file holds one algorithm and its config. The training loop owns the env, logging and
checkpoint plumbing and drives the agent through three calls:

- ``act(obs, explore)``: the decider protocol; with ``explore=True`` it samples and remembers
  what it needs of the decision (log-probability, value) for the next ``observe``;
- ``observe(obs, action, reward, cost, next_obs, terminated, truncated)``: one env step's
  outcome; the agent stores it and updates itself when its schedule says so, returning the
  update's scalar diagnostics (empty when it did not update);
- ``state_dict()`` / ``load_state_dict()``: tensors only, for ``weights_only=True`` checkpoints.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn


class Agent(ABC):
    name: ClassVar[str]
    Config: ClassVar[type]
    # Named presets: preset name → field overrides, each documented in the agent's module.
    presets: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, observation_space: gym.Space, action_space: gym.Space, config: Any,
                 seed: int = 0, device: str = "cpu"):
        problem = self.unsupported(observation_space, action_space)
        if problem:
            raise ValueError(problem)
        self.observation_space = observation_space
        self.action_space = action_space
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        # Where the networks and their updates live; the env's arrays cross over in
        # obs_tensor and come back with .cpu(). "cpu" keeps the one-thread CPU path.
        self.device = resolve_device(device)

    # Whether it keeps one lane of pending decisions and episode state per env (use_envs):
    # an agent that does not trains from one env only.
    trains_from_several_envs: ClassVar[bool] = False

    @classmethod
    def envs_problem(cls, config: Any, n: int) -> str | None:
        """Why this agent cannot train from ``n`` envs with ``config``, or None when it can
        (checked by ``prepare_run`` before anything is written)."""
        if n > 1 and not cls.trains_from_several_envs:
            return f"{cls.name} does not train from several envs yet: use --envs 1"
        return None

    def resolved_settings(self) -> dict[str, Any]:
        """The config's fields left to the agent (``None`` in the config) as it resolved them
        for this run's spaces; ``config.json`` records them beside the config."""
        return {}

    def use_envs(self, n: int) -> None:
        """Train from ``n`` envs stepped together. Every vector step the training loop calls
        ``act(obs_i, explore=True, env=i)`` for i = 0 … n−1, steps the envs, then
        ``observe(..., env=i)`` for each i in the same order (the budget may end after some of
        them): an agent keeps one lane of pending decisions and episode state per env. One env
        needs nothing; the default refuses more."""
        problem = self.envs_problem(self.config, n)
        if problem:
            raise ValueError(problem)
        self.num_envs = n

    num_envs: int = 1

    @classmethod
    def learned_info(cls, config: Any) -> dict[str, tuple[int, ...]]:
        """The fields of each step's info that the agent learns from with ``config``, with
        their shapes (TD3's per-vehicle rewards): the training loop passes them to observe()
        as keyword arguments, and ``prepare_run`` checks on one probe step that the env gives
        them. None by default."""
        return {}

    # The action spaces the agent acts in; an agent with narrower needs (DQN, TD3) checks
    # them first in its own unsupported, with its own advice.
    action_spaces: tuple[type[gym.Space], ...] = (gym.spaces.Discrete, gym.spaces.Box)

    @classmethod
    def unsupported(cls, observation_space: gym.Space, action_space: gym.Space) -> str | None:
        """Why this agent cannot run on these spaces, or None when it can."""
        if not isinstance(action_space, cls.action_spaces):
            names = " or ".join(t.__name__ for t in cls.action_spaces)
            return f"{cls.name} needs a {names} action space, got {action_space}"
        if not isinstance(observation_space, gym.spaces.Box) or len(observation_space.shape) != 1:
            return f"{cls.name} needs a flat Box observation space, got {observation_space}"
        return None

    @abstractmethod
    def act(self, obs: Any, explore: bool = False, env: int = 0) -> Any: ...

    @abstractmethod
    def observe(self, obs: Any, action: Any, reward: float, cost: float, next_obs: Any,
                terminated: bool, truncated: bool, env: int = 0) -> dict[str, float]: ...

    @abstractmethod
    def modules(self) -> dict[str, nn.Module]:
        """The networks that define the agent (saved and restored)."""

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimizers whose state is saved with the networks (to resume training)."""
        return {}

    def extra_state(self) -> dict[str, torch.Tensor]:
        """Scalars of the agent's own (steps taken, exploration rate …) as tensors."""
        return {}

    def load_extra_state(self, state: dict[str, torch.Tensor]) -> None:
        return None

    def state_dict(self) -> dict[str, Any]:
        return {
            "modules": {k: m.state_dict() for k, m in self.modules().items()},
            "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
            "extra": self.extra_state(),
        }

    @classmethod
    def memory_bytes(cls, config: Any, observation_space: gym.Space,
                     action_space: gym.Space) -> dict[str, int]:
        """A rough upper bound on what the agent allocates for ``config`` on these spaces, by
        the config field that sizes it: ``topology`` (the networks with their gradients, Adam's
        moments and targets), ``buffer_size`` / ``n_steps`` (replay and rollout buffers) and
        ``batch_size`` (one minibatch and its activations).

        Checked before the agent is built, so that a size that cannot be allocated is one line
        of error rather than a failed allocation halfway through building it.
        """
        obs_dim = int(np.prod(observation_space.shape or (1,)))
        act_dim = (int(action_space.n) if isinstance(action_space, gym.spaces.Discrete)
                   else int(np.prod(action_space.shape or (1,))))
        widths = [obs_dim + act_dim, *map(int, getattr(config, "topology", ())),
                  max(act_dim, 2)]
        per_net = sum((a + 1) * b for a, b in zip(widths, widths[1:], strict=False))
        transition = (2 * obs_dim + act_dim + 8) * 8  # observations, action, scalars; 8-byte
        # Up to four networks of that size trained (actor, twin critics), each with a gradient
        # and two Adam moments, plus their targets: 16 float32 copies bound every agent here.
        return {"topology": 16 * per_net * 4,
                "buffer_size": getattr(config, "buffer_size", 0) * transition,
                "n_steps": getattr(config, "n_steps", 0) * transition,
                "batch_size": getattr(config, "batch_size", 0) * (transition
                                                                  + 3 * 4 * sum(widths))}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        modules = self.modules()
        saved = state["modules"]
        if set(saved) != set(modules):
            raise ValueError(f"checkpoint holds networks {sorted(saved)}, "
                             f"this agent has {sorted(modules)}")
        for key, module in modules.items():
            module.load_state_dict(saved[key])
        for key, opt in self.optimizers().items():
            if key in state.get("optimizers", {}):
                opt.load_state_dict(state["optimizers"][key])
        self.load_extra_state(state.get("extra", {}))

    # ``train --init``: the old run's normalisation statistics count as this many observations.
    INIT_STATISTICS_WEIGHT: ClassVar[float] = 10_000.0

    def init_from(self, state: dict[str, Any]) -> None:
        """Start from another run's networks (a checkpoint's ``state``): every network is
        loaded, and the normalisation statistics where the agent has them
        (:meth:`~safedrl.normalization.Normalizer.start_from`). The optimizers, step counters
        and any multiplier start fresh: this is a new run, not a resumed one. A ValueError
        says which network is missing or does not fit."""
        modules = self.modules()
        saved = state.get("modules", {})
        missing = sorted(set(modules) - set(saved))
        if missing:
            raise ValueError(f"the checkpoint has no network {', '.join(missing)} "
                             f"(it holds {', '.join(sorted(saved)) or 'none'})")
        for key, module in modules.items():
            own = module.state_dict()
            theirs = saved[key]
            unfit = sorted(k for k in set(own) | set(theirs)
                           if k not in own or k not in theirs or own[k].shape != theirs[k].shape)
            if unfit:
                k = unfit[0]
                shapes = (f"{tuple(theirs[k].shape) if k in theirs else 'absent'} in the "
                          f"checkpoint, {tuple(own[k].shape) if k in own else 'absent'} here")
                raise ValueError(f"network {key!r} does not fit the checkpoint's: {k} is "
                                 f"{shapes} (another env, topology or agent config?)")
            module.load_state_dict(theirs)
        normalizer = getattr(self, "normalizer", None)
        if normalizer is not None and normalizer.active:
            normalizer.start_from(state.get("extra", {}), self.INIT_STATISTICS_WEIGHT)


def obs_tensor(obs: Any, device: torch.device | None = None) -> torch.Tensor:
    """One observation as a float32 batch of one, on ``device`` (default the CPU)."""
    x = torch.as_tensor(np.asarray(obs, dtype=np.float32)).unsqueeze(0)
    return x if device is None or device.type == "cpu" else x.to(device)


DEVICES = ("cpu", "cuda", "auto")


def device_problem(name: str) -> str | None:
    """Why ``name`` (cpu, cuda, cuda:N or auto) cannot be used on this machine, or None."""
    if name not in DEVICES and not (name.startswith("cuda:") and name[5:].isdigit()):
        return f"--device must be one of {', '.join(DEVICES)} (or cuda:N), got {name!r}"
    if name.startswith("cuda") and not torch.cuda.is_available():
        return (f"--device {name}: this machine has no CUDA device that torch "
                f"{torch.__version__} can use (the CPU wheel has none; see the README)")
    if name.startswith("cuda:") and int(name[5:]) >= torch.cuda.device_count():
        return f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)"
    return None


def resolve_device(name: str) -> torch.device:
    """``auto`` is the first CUDA device where there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    problem = device_problem(name)
    if problem:
        raise ValueError(problem)
    return torch.device(name)


def available_memory() -> int | None:
    """Bytes of memory this process may still allocate: Linux's MemAvailable, else the
    physical memory, else None (not known here)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


MEMORY_CAP = 1 << 40  # where the available memory cannot be read: 1 TiB


def blocks_problem(config: Any, observation_space: gym.Space,
                   action_space: gym.Space) -> str | None:
    """Why ``config.policy_blocks`` (parameter sharing, :func:`safedrl.networks.mlp`) does not
    fit these spaces, or None."""
    blocks = int(getattr(config, "policy_blocks", 1))
    if blocks == 1:
        return None
    if not isinstance(action_space, gym.spaces.Box):
        return f"policy_blocks={blocks} needs a Box action space, got {action_space}"
    obs_dim = int(np.prod(observation_space.shape))
    act_dim = int(np.prod(action_space.shape))
    if obs_dim % blocks or act_dim % blocks:
        return (f"policy_blocks={blocks} must divide the observation size ({obs_dim}) and the "
                f"action size ({act_dim}); on swarm it is n_drones")
    return None


def size_problem(cls: type[Agent], config: Any, observation_space: gym.Space,
                 action_space: gym.Space) -> str | None:
    """Why ``cls`` with ``config`` cannot be built here for lack of memory, or None."""
    parts = cls.memory_bytes(config, observation_space, action_space)
    need = sum(parts.values())
    have = available_memory()
    if need <= (have if have is not None else MEMORY_CAP):
        return None
    where = (f"the {_bytes(have)} available" if have is not None
             else f"the {_bytes(MEMORY_CAP)} allowed")
    largest = max(parts, key=parts.__getitem__)
    return (f"{cls.name} with this config needs about {_bytes(need)} of memory, more than "
            f"{where} ({_bytes(parts[largest])} for its {largest} of "
            f"{_field(getattr(config, largest))}): lower {largest}")


def _field(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return f"{value:,}"


def _bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:,.0f} {unit}" if unit == "B" else f"{n:,.1f} {unit}"
        n /= 1024
    raise AssertionError  # the loop returns
