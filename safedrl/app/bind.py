"""The one place where the core's env and controller makers are bound to the worlds and
controllers: every caller that needs aliases, shields and residuals gets them from here."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from controllers import make_controller
from envs import EnvMaker, make_env, resolve_env_id
from envs.options import make_kwargs
from safedrl import training
from safedrl.errors import UsageError
from safedrl.training import RunSpec


def env_maker(env: str, env_options: Mapping[str, Any] | None = None,
              imports: Iterable[str] = ()) -> EnvMaker:
    """The env maker for env ``env`` with ``env_options`` (strings or typed values) checked
    and typed, and ``imports`` imported first; a UsageError on a bad name or option."""
    maker = EnvMaker(tuple(imports), dict(env_options or {}))
    return EnvMaker(maker.imports, maker.checked(env))


def prepare_run(agent: str, env: str, steps: int, seed: int = 0,
                overrides: dict[str, Any] | None = None, preset: str | None = None,
                out: str | Path | None = None, *, env_options: Mapping[str, Any] | None = None,
                imports: Iterable[str] = (), **options: Any) -> RunSpec:
    """:func:`safedrl.training.prepare_run` with the worlds' envs (``env_options`` and
    ``imports`` as ``--env-set`` and ``--import`` give them) and the controllers' backups; the
    other keywords (``runs_root``, ``eval_every`` …) pass through."""
    maker = env_maker(env, env_options, imports)
    # The options as keywords of the env's own vector env, used where it has one (whose
    # options leave out max_episode_steps: envs/options.py).
    native = make_kwargs(resolve_env_id(env, maker.imports), maker.options)
    return training.prepare_run(agent, env, steps, seed, overrides, preset, out,
                                env_maker=maker, controller_maker=make_controller,
                                env_options=dict(maker.options), env_imports=maker.imports,
                                vector_kwargs=native, **options)


def prepare_resume(run_dir: str | Path, progress: bool = True,
                   tensorboard: bool = True) -> RunSpec:
    """The run in ``run_dir`` made ready to go on from its ``resume.pt``, with the settings its
    ``config.json`` recorded (agent, env and its options, budget, seed, envs, device, config);
    a UsageError if there is no such run."""
    folder = Path(run_dir)
    config_file = folder / "config.json"
    if not config_file.is_file():
        raise UsageError(f"--resume {str(folder)!r}: no config.json there; give the folder of "
                         "a run that `safedrl train` started")
    try:
        config = json.loads(config_file.read_text())
        options = {"agent": config["agent"], "env": config["env"], "steps": config["steps"],
                   "seed": config["seed"], "overrides": config["config"]}
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"--resume {str(folder)!r}: its config.json is malformed ({exc})"
                         ) from None
    spec = prepare_run(options["agent"], options["env"], options["steps"], options["seed"],
                       options["overrides"], None, folder,
                       eval_every=config.get("eval_every"),
                       eval_episodes=config.get("eval_episodes", 10), progress=progress,
                       tensorboard=tensorboard, envs=config.get("envs", 1),
                       device=config.get("device", "cpu"),
                       vector=config.get("vector", "auto"),
                       env_options=config.get("env_options") or {},
                       imports=config.get("env_imports") or (), resume=True)
    training.check_resumable(spec)
    return spec


__all__ = ["env_maker", "make_controller", "make_env", "prepare_resume", "prepare_run"]
