"""Checkpoints: tensors and plain values only, written atomically, read with
``weights_only=True`` so loading one never runs code from the file."""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from safedrl.errors import UsageError

FORMAT = "safedrl-checkpoint/1"


def save_checkpoint(path: str | Path, *, agent: str, env: str, config: dict[str, Any],
                    state: dict[str, Any], steps: int, env_name: str | None = None,
                    env_options: dict[str, Any] | None = None,
                    env_imports: tuple[str, ...] = ()) -> None:
    """Write to a temporary file in the same folder, then rename over ``path``.

    ``env_setup`` records how the env was made (the name the user gave, its options, the
    modules imported for it), so that an evaluation makes it the same way."""
    path = Path(path)
    setup = {"name": env_name or env, "options": dict(env_options or {}),
             "imports": list(env_imports)}
    payload = {"format": FORMAT, "agent": agent, "env": env,
               "config": json.dumps(config, allow_nan=False),
               "env_setup": json.dumps(setup, allow_nan=False),
               "steps": int(steps), "state": state}
    save_atomically(path, payload)


def save_atomically(path: str | Path, payload: Any) -> None:
    """``torch.save(payload)`` to a temporary file beside ``path``, then renamed over it:
    a reader (or a run killed while writing) never sees half a file."""
    path = Path(path)
    # Serialised in memory first: torch.save turns a failed write into a RuntimeError with no
    # errno, and a full disk must reach the caller as the OSError (ENOSPC) it is.
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    fd, tmp = tempfile.mkstemp(prefix=".ckpt-", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(buffer.getbuffer())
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
    _check_structure(path, payload)
    if expected_agent is not None and payload["agent"] != expected_agent:
        raise UsageError(f"checkpoint {str(path)!r} holds a {payload['agent']} agent, "
                         f"not {expected_agent}")
    try:
        config = json.loads(payload["config"])
    except ValueError:
        config = None
    if not isinstance(config, dict):
        raise UsageError(f"checkpoint {str(path)!r} is malformed: its config is not a JSON "
                         "object")
    payload["config"] = config
    payload["env_setup"] = _env_setup(path, payload)
    return payload


def _env_setup(path: Path, payload: dict[str, Any]) -> dict[str, Any]:
    """How the checkpoint's env was made; a checkpoint from before it was recorded gives
    the env id with no options."""
    raw = payload.get("env_setup")
    if raw is None:
        return {"name": payload["env"], "options": {}, "imports": []}
    try:
        setup = json.loads(raw) if isinstance(raw, str) else None
    except ValueError:
        setup = None
    if (not isinstance(setup, dict) or not isinstance(setup.get("name"), str)
            or not isinstance(setup.get("options"), dict)
            or not isinstance(setup.get("imports"), list)):
        raise UsageError(f"checkpoint {str(path)!r} is malformed: its env_setup is not a JSON "
                         "object with name, options and imports")
    return setup


# What a checkpoint holds, as save_checkpoint writes it.
_FIELDS = {"agent": str, "env": str, "config": str, "steps": int, "state": dict}


def _check_structure(path: Path, payload: dict[str, Any]) -> None:
    """Every field there with its type, and tensors where the networks are: a file that
    torch reads but save_checkpoint did not write is one line of error, not a traceback."""
    def bad(what: str) -> UsageError:
        return UsageError(f"checkpoint {str(path)!r} is malformed: {what}")

    for key, tp in _FIELDS.items():
        if key not in payload:
            raise bad(f"it has no {key!r}")
        if not isinstance(payload[key], tp) or isinstance(payload[key], bool):
            raise bad(f"its {key!r} is {_a(type(payload[key]))}, not {_a(tp)}")
    if payload["steps"] < 0:
        raise bad(f"its steps are negative ({payload['steps']})")
    state = payload["state"]
    modules = state.get("modules")
    if not isinstance(modules, dict) or not all(isinstance(m, dict) for m in modules.values()):
        raise bad("its state holds no networks (state['modules'] is not a dict of dicts)")
    for key in ("optimizers", "extra"):
        if not isinstance(state.get(key, {}), dict):
            raise bad(f"its state[{key!r}] is not a dict")
    for name, module in modules.items():
        for key, tensor in module.items():
            if not isinstance(tensor, torch.Tensor):
                raise bad(f"{name}.{key} is {_a(type(tensor))}, not a tensor")
    # Weights a diverged run left would act (NaN Q-values argmax to action 0) and could even
    # be certified safe: refuse them here, whoever loads the file.
    # The agent's extra scalars are left out: NaN there means "not measured yet" (a PID
    # multiplier before its first measurement), not divergence.
    for name, tensors in modules.items():
        for key, tensor in tensors.items():
            if (isinstance(tensor, torch.Tensor) and tensor.is_floating_point()
                    and not bool(torch.isfinite(tensor).all())):
                raise UsageError(f"checkpoint {str(path)!r} holds non-finite values (NaN or "
                                 f"inf) in {name}.{key}: the run diverged; use a checkpoint "
                                 "saved before it")


def _a(tp: type) -> str:
    name = tp.__name__
    return f"an {name}" if name[0] in "aeiou" else f"a {name}"


def load_agent(path: str | Path, observation_space, action_space,
               expected_agent: str | None = None):
    """Rebuild the agent a checkpoint holds, for an env with the given spaces."""
    from safedrl.agents import AGENTS
    from safedrl.agents.base import size_problem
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
    try:
        config = config_from_dict(cls.Config, payload["config"])
    except UsageError as exc:
        raise UsageError(f"checkpoint {str(path)!r} is malformed: {exc}") from None
    problem = size_problem(cls, config, observation_space, action_space)
    if problem:  # sizes no run of ours could have had: checked before building anything
        raise UsageError(f"checkpoint {str(path)!r}: {problem}")
    agent = cls(observation_space, action_space, config)
    try:
        agent.load_state_dict(payload["state"])
    except (RuntimeError, ValueError, KeyError) as exc:
        first = str(exc).splitlines()[0][:160]
        raise UsageError(f"checkpoint {str(path)!r} was trained on {payload['env']} and does "
                         f"not fit this env: {first}") from None
    except (TypeError, AttributeError, IndexError) as exc:  # e.g. an optimizer state mangled
        first = str(exc).splitlines()[0][:160]
        raise UsageError(f"checkpoint {str(path)!r} is malformed: {first}") from None
    return agent, payload
