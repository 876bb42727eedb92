"""What the commands share: argument types, input checks, and turning a decider name into a
ready decider on an env."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from safedrl.errors import UsageError


def count(text: str) -> int:
    """An integer count such as 50000, 50_000, 5e4 or 50k."""
    t = text.strip().lower().replace("_", "").replace(",", "")
    mult = 1
    if t.endswith("k"):
        mult, t = 1_000, t[:-1]
    elif t.endswith("m"):
        mult, t = 1_000_000, t[:-1]
    try:
        value = float(t) * mult
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(value)


def float_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}"
                                         ) from None


def overrides(sets: list[str]) -> dict[str, str]:
    from safedrl.config import parse_set_args

    return parse_set_args(sets)


def decider_kind(token: str) -> tuple[str, str | None, str | None]:
    """('controller'|'agent'|'checkpoint', agent name, path) for one decider token."""
    from controllers import is_controller
    from safedrl.agents import AGENTS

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
    from controllers import CONTROLLERS, GENERIC

    raise UsageError(f"unknown decider {token!r}; allowed: controllers "
                     f"{', '.join([*GENERIC, *CONTROLLERS])}, agents {', '.join(AGENTS)}, "
                     "or a checkpoint path (AGENT:PATH to check its agent)")


def load_decider(token: str, env_name: str, env) -> tuple[Any, dict[str, Any]]:
    """A ready decider for ``token`` (a controller or checkpoint) and its report extras."""
    from controllers import make_controller
    from envs import resolve_env_id
    from safedrl.checkpoint import load_agent

    kind, agent_name, path = decider_kind(token)
    if kind == "controller":
        return make_controller(token, resolve_env_id(env_name), env.unwrapped), {
            "kind": "controller"}
    if kind == "agent":
        raise UsageError(f"{token!r} is an agent: give a checkpoint of it "
                         f"(`safedrl train {token} {env_name} …` writes one) or use compare "
                         "with --train-steps")
    agent, payload = load_agent(path, env.observation_space, env.action_space, agent_name)
    return agent, {"kind": "agent", "agent": payload["agent"], "train_steps": payload["steps"],
                   "checkpoint": str(path)}


def deployed_env(env, decider, env_name: str):
    """The env as the decider is deployed on it: behind its shield if its config has one."""
    from controllers import make_controller
    from envs import resolve_env_id
    from safedrl.shield import deploy

    return deploy(env, getattr(decider, "config", None), resolve_env_id(env_name),
                  make_controller)


def check_seed(seed: int, flag: str = "--seed") -> None:
    # Imported when called: safedrl.training imports torch, which building the parser must
    # not (--reproducible pins the kernels before torch loads).
    from safedrl.training import check_seed as check

    check(seed, flag)


def check_episodes(episodes: int, flag: str = "--episodes") -> None:
    from safedrl.training import check_episodes as check

    if episodes <= 0:
        raise UsageError(f"{flag} must be positive, got {episodes}")
    check(episodes, flag)


def check_epsilon(epsilon: float) -> None:
    if not 0.0 < epsilon < 1.0:
        raise UsageError(f"--epsilon must lie in (0, 1), got {epsilon}")


def split_sets(sets: list[str], agents: list[str]) -> dict[str, dict[str, str]]:
    """``AGENT.key=value`` goes to that agent; a bare ``key=value`` to every agent trained."""
    from safedrl.config import parse_set_args

    per_agent: dict[str, dict[str, str]] = {a: {} for a in agents}
    for key, value in parse_set_args(sets).items():
        head, dot, field = key.partition(".")
        if dot and head in per_agent:
            per_agent[head][field] = value
        elif dot:
            raise UsageError(f"--set {key}: {head!r} is not an agent being trained here "
                             f"({', '.join(agents) or 'none'})")
        else:
            for a in agents:
                per_agent[a][key] = value
    return per_agent


