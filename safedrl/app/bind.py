"""The one place where the core's env and backup makers are bound to the worlds and
controllers: every caller that needs aliases and shields gets them from here."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from controllers import make_controller
from envs import make_env
from safedrl import training
from safedrl.training import RunSpec


def prepare_run(agent: str, env: str, steps: int, seed: int = 0,
                overrides: dict[str, Any] | None = None, preset: str | None = None,
                out: str | Path | None = None, **options: Any) -> RunSpec:
    """:func:`safedrl.training.prepare_run` with the worlds' envs and the controllers'
    backups; the other keywords (``runs_root``, ``eval_every`` …) pass through."""
    return training.prepare_run(agent, env, steps, seed, overrides, preset, out,
                                env_maker=make_env, backup_maker=make_controller, **options)


__all__ = ["make_controller", "make_env", "prepare_run"]
