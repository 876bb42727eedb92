"""Env options from the command line and study files: ``--env-set key=value`` and ``[env]``.

An env's options are what its constructor takes (but ``render_mode``: ``eval --video`` sets it) (read from the signature of the entry point
gymnasium registered it with), plus gymnasium's own ``max_episode_steps`` (not for an env with a
vector entry point of its own, whose episodes end by its own clock); for highway-env's
envs, whose constructor takes one ``config`` dict, each key of the scenario's default config is
an option too (``--env-set vehicles_count=30`` goes into ``config``). A value is typed by the
parameter's annotation, or else by its default (a registration's kwargs override the
constructor's defaults); lists and dicts are given as JSON. An unknown key is an error that
lists the known ones. Options already typed (from TOML, or a run's ``config.json``) are checked
the same way.
"""

from __future__ import annotations

import inspect
import json
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, get_args, get_origin

import gymnasium as gym
from gymnasium.envs.registration import load_env_creator

from safedrl.config import coerce
from safedrl.errors import UsageError

CONFIG = "config"  # highway-env's one dict of settings
MAX_EPISODE_STEPS = "max_episode_steps"  # gymnasium.make's own, not the env's
_EMPTY = inspect.Parameter.empty
# Not settings of the world: how it is drawn is the commands' business (eval --video makes it
# with render_mode="rgb_array"; training and evaluation are headless).
NOT_OPTIONS = ("self", "render_mode")


class Option(typing.NamedTuple):
    """One option: its type (an annotation, or the default's type) and its default."""

    tp: Any
    default: Any
    in_config: bool = False  # a key of highway-env's ``config`` dict


def _creator(env_id: str) -> Callable[..., Any]:
    entry = gym.spec(env_id).entry_point
    return load_env_creator(entry) if isinstance(entry, str) else entry


def _hints(creator: Callable[..., Any]) -> dict[str, Any]:
    target = creator.__init__ if isinstance(creator, type) else creator
    try:
        return typing.get_type_hints(target)
    except Exception:  # an annotation that names something the module no longer has
        return {}


def _default_config(creator: Callable[..., Any]) -> dict[str, Any] | None:
    default_config = getattr(creator, "default_config", None)
    if not callable(default_config):
        return None
    try:
        config = default_config()
    except TypeError:  # an instance method, not highway-env's classmethod
        return None
    return config if isinstance(config, dict) else None


def env_options(env_id: str) -> dict[str, Option]:
    """Every option a registered env takes, by name (sorted), with its type and default."""
    spec = gym.spec(env_id)
    creator = _creator(env_id)
    hints = _hints(creator)
    try:
        parameters = inspect.signature(creator).parameters
    except (TypeError, ValueError):  # a builtin: nothing to read
        parameters = {}
    registered = dict(spec.kwargs or {})
    out: dict[str, Option] = {}
    for name, param in parameters.items():
        if param.kind in (param.VAR_POSITIONAL, param.VAR_KEYWORD) or name in NOT_OPTIONS:
            continue
        default = registered.get(name, None if param.default is _EMPTY else param.default)
        tp = hints.get(name)
        out[name] = Option(tp if tp is not None else _type_of(default), default)
    for name, default in registered.items():  # kwargs the registration passes through **kwargs
        if name not in NOT_OPTIONS:
            out.setdefault(name, Option(_type_of(default), default))
    config = _default_config(creator) if CONFIG in out else None
    if config is not None:
        config.update(registered.get(CONFIG) or {})
        for name, default in config.items():
            if name not in out:
                # highway-env writes some float settings as whole numbers (collision_reward
                # = -1): an int default takes a float too, a whole number staying an int.
                tp = _type_of(default)
                out[name] = Option(int | float if tp is int else tp, default, in_config=True)
    if spec.vector_entry_point is None:  # a batched env's episodes end by its own duration
        out.setdefault(MAX_EPISODE_STEPS, Option(int, spec.max_episode_steps))
    return dict(sorted(out.items()))


def _type_of(default: Any) -> Any:
    if default is None:
        return None  # anything: JSON if it parses, else the text
    return type(default)


def _is_optional(tp: Any) -> bool:
    return get_origin(tp) in (typing.Union, types.UnionType) and type(None) in get_args(tp)


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _typed(raw: Any, tp: Any) -> Any:
    """``raw`` (a string from the command line, or a TOML/JSON value) as ``tp``; ValueError."""
    if isinstance(raw, str) and raw.strip().lower() in ("none", "null") and (
            tp is None or _is_optional(tp)):
        return None
    if get_origin(tp) in (typing.Union, types.UnionType):
        for arg in get_args(tp):
            if arg is type(None):
                continue
            try:
                return _typed(raw, arg)
            except (ValueError, TypeError):
                continue
        raise ValueError(raw)
    origin = get_origin(tp) or tp
    if tp is None or tp is Any:
        return _json(raw) if isinstance(raw, str) else raw
    if origin in (tuple, list):
        items = raw
        if isinstance(raw, str):
            text = raw.strip()
            items = _json(text) if text.startswith("[") else [p for p in
                                                                text.strip("()").split(",")]
        if not isinstance(items, (list, tuple)):
            raise ValueError(raw)
        args = [a for a in get_args(tp) if a is not Ellipsis]
        if args and get_args(tp)[-1] is not Ellipsis and len(args) != len(items):
            raise ValueError(raw)
        item_tp = args[0] if args else None
        values = [_typed(v.strip() if isinstance(v, str) else v, item_tp) for v in items]
        return tuple(values) if origin is tuple else values
    if origin is dict:
        value = _json(raw) if isinstance(raw, str) else raw
        if not isinstance(value, dict):
            raise ValueError(raw)
        return value
    if tp is float and isinstance(raw, int) and not isinstance(raw, bool):
        return float(raw)
    if tp in (bool, int, float, str):
        value = coerce(raw, tp)
        if tp is float and not math.isfinite(value):
            raise ValueError(raw)
        return value
    if isinstance(raw, tp):
        return raw
    raise ValueError(raw)


def _describe(tp: Any) -> str:
    if tp is None:
        return "a JSON value or text"
    return getattr(tp, "__name__", None) if isinstance(tp, type) else str(tp)


def parse_env_options(env: str, env_id: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """``raw`` options for env ``env`` (as the user named it; ``env_id`` registered) checked
    and typed: unknown keys and bad values are UsageErrors naming what is allowed."""
    if not raw:
        return {}
    known = env_options(env_id)
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in known:
            raise UsageError(f"unknown env option {key!r} for {env}; allowed: "
                             f"{', '.join(known) or 'none'}")
        option = known[key]
        try:
            out[key] = _typed(value, option.tp)
        except (ValueError, TypeError):
            raise UsageError(f"bad value {value!r} for env option {key!r} of {env}: expected "
                             f"{_describe(option.tp)}") from None
    return out


def make_kwargs(env_id: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """Typed options → ``gym.make`` keywords: highway-env config keys go into ``config``."""
    if not options:
        return {}
    known = env_options(env_id)
    kwargs: dict[str, Any] = {}
    config: dict[str, Any] = {}
    for key, value in options.items():
        if key in known and known[key].in_config:
            config[key] = value
        else:
            kwargs[key] = value
    if config:
        kwargs[CONFIG] = {**(kwargs.get(CONFIG) or {}), **config}
    return kwargs


def describe_options(env_id: str) -> str:
    """One line per option, ``name=default (type)``, for a listing."""
    return "\n".join(f"{name}={json.dumps(opt.default, default=str)} ({_describe(opt.tp)})"
                     for name, opt in env_options(env_id).items())


__all__ = ["Option", "describe_options", "env_options", "make_kwargs", "parse_env_options"]
