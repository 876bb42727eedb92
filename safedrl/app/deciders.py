"""Decider names as the commands take them: a controller (``rule``, ``mpc``, ``drone-pid`` …),
an agent to train (``td3``), or a checkpoint (``[AGENT:]PATH.pt``), made ready on an env."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym

from controllers import CONTROLLERS, GENERIC, is_controller
from envs import EnvMaker, resolve_env_id
from safedrl.agents import AGENTS
from safedrl.app.bind import make_controller
from safedrl.checkpoint import load_agent, load_checkpoint
from safedrl.deployment import deploy
from safedrl.errors import UsageError

Kind = Literal["controller", "agent", "checkpoint"]


def decider_kind(token: str) -> tuple[Kind, str | None, str | None]:
    """(kind, agent name, checkpoint path) of one decider name; a UsageError if it is none."""
    if is_controller(token):
        return "controller", None, None
    head, sep, rest = token.partition(":")
    if sep and head in AGENTS:
        return "checkpoint", head, rest
    if sep and head and not Path(token).exists():
        raise UsageError(f"unknown agent {head!r} in {token!r}; allowed: {', '.join(AGENTS)}")
    if token in AGENTS:
        return "agent", token, None
    if token.endswith(".pt") or Path(token).exists():
        return "checkpoint", None, token
    raise UsageError(f"unknown decider {token!r}; allowed: controllers "
                     f"{', '.join([*GENERIC, *CONTROLLERS])}, agents {', '.join(AGENTS)}, "
                     "or a checkpoint path (AGENT:PATH to check its agent)")


def load_decider(token: str, env_name: str, env: gym.Env,
                 options: Mapping[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
    """A ready decider for ``token`` (a controller with its ``options``, or a checkpoint) and
    the extras its evaluation reports."""
    kind, agent_name, path = decider_kind(token)
    if kind == "controller":
        controller = make_controller(token, resolve_env_id(env_name), env.unwrapped,
                                     overrides=dict(options or {}))
        return controller, {"kind": "controller"}
    if kind == "agent":
        raise UsageError(f"{token!r} is an agent: give a checkpoint of it "
                         f"(`safedrl train {token} {env_name} …` writes one) or use compare "
                         "with --train-steps")
    if options:
        raise UsageError(f"{token}: a checkpoint takes no --set (its config is the one it was "
                         f"trained with); got {', '.join(options)}")
    assert path is not None
    agent, payload = load_agent(path, env.observation_space, env.action_space, agent_name)
    return agent, {"kind": "agent", "agent": payload["agent"], "train_steps": payload["steps"],
                   "checkpoint": str(path)}


def trained_env_setup(token: str) -> dict[str, Any] | None:
    """How a checkpoint's env was made in training (name, options, imports), or None for a
    decider that is not a checkpoint."""
    kind, agent_name, path = decider_kind(token)
    if kind != "checkpoint":
        return None
    assert path is not None
    return load_checkpoint(path, agent_name)["env_setup"]


def deployed_env(env: gym.Env, decider: Any, env_name: str) -> gym.Env:
    """The env as the decider is deployed on it: on its residual's base controller, behind its
    shield, as its config says."""
    return deploy(env, getattr(decider, "config", None), resolve_env_id(env_name),
                  make_controller)


@dataclass(frozen=True)
class DeciderOnItsEnv:
    """Builds a controller or checkpoint ready on a fresh env of ``env_name``, deployed as
    :func:`load_decider` and :func:`deployed_env` deploy it: what an evaluation's worker
    process calls (:mod:`safedrl.parallel_evaluation`)."""

    token: str
    env_name: str
    options: Mapping[str, Any] = field(default_factory=dict)
    make: EnvMaker = field(default_factory=EnvMaker)  # the env's imports and options

    def __call__(self) -> tuple[Any, gym.Env]:
        env = self.make(self.env_name)
        decider, _ = load_decider(self.token, self.env_name, env, self.options)
        return decider, deployed_env(env, decider, self.env_name)
