"""Checkpoints: tensors and plain values only, written atomically, read with
``weights_only=True`` so loading one never runs code from the file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from safedrl.errors import UsageError

FORMAT = "safedrl-checkpoint/1"


def save_checkpoint(path: str | Path, *, agent: str, env: str, config: dict[str, Any],
                    state: dict[str, Any], steps: int) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    payload = {"format": FORMAT, "agent": agent, "env": env, "config": json.dumps(config),
               "steps": int(steps), "state": state}
    fd, tmp = tempfile.mkstemp(prefix=".ckpt-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path, expected_agent: str | None = None) -> dict[str, Any]:
    """Read a checkpoint; every way it can be wrong is a UsageError that says which."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"checkpoint {str(path)!r} not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupted, or not a torch file at all
        reason = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise UsageError(f"checkpoint {str(path)!r} is unreadable (truncated or not a "
                         f"safedrl checkpoint): {reason}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise UsageError(f"{str(path)!r} is not a safedrl checkpoint (expected format {FORMAT})")
    if expected_agent is not None and payload["agent"] != expected_agent:
        raise UsageError(f"checkpoint {str(path)!r} holds a {payload['agent']} agent, "
                         f"not {expected_agent}")
    payload["config"] = json.loads(payload["config"])
    return payload


def load_agent(path: str | Path, observation_space, action_space,
               expected_agent: str | None = None):
    """Rebuild the agent a checkpoint holds, for an env with the given spaces."""
    from safedrl.agents import AGENTS
    from safedrl.config import config_from_dict

    payload = load_checkpoint(path, expected_agent)
    name = payload["agent"]
    if name not in AGENTS:
        raise UsageError(f"checkpoint {str(path)!r} holds an unknown agent {name!r}; "
                         f"known: {', '.join(AGENTS)}")
    cls = AGENTS[name]
    problem = cls.unsupported(observation_space, action_space)
    if problem:
        raise UsageError(f"checkpoint {str(path)!r} (trained on {payload['env']}): {problem}")
    config = config_from_dict(cls.Config, payload["config"])
    agent = cls(observation_space, action_space, config)
    try:
        agent.load_state_dict(payload["state"])
    except (RuntimeError, ValueError, KeyError) as exc:
        first = str(exc).splitlines()[0][:160]
        raise UsageError(f"checkpoint {str(path)!r} was trained on {payload['env']} and does "
                         f"not fit this env: {first}") from None
    return agent, payload
