"""A study definition: one TOML file naming the agent, env, budget, sampler and search space.

    [study]
    agent = "dqn"          # a name from safedrl.agents.AGENTS
    env = "cartpole"       # an alias or gymnasium id
    steps = 20000          # training budget of each run
    seeds = 1              # runs per trial (seeds 0 … seeds-1); the trial's value is their mean
    sampler = "grid"       # grid, tpe or random
    pruner = "none"        # none, median or hyperband (on the periodic evaluation returns)
    trials = 0             # tpe and random only (required there); the grid runs every point
    epsilon = 0.05         # safety level of the constraint
    eval_episodes = 10     # episodes of each periodic evaluation during training
    eval_every = 1000      # env steps between them (default steps/20); the pruner sees each
    certify_episodes = 100 # episodes of the final evaluation that gives value, cost and bound

    [fixed]                # agent config fields held fixed over the study
    target_update_interval = 1

    [space.tau]            # one table per searched config field
    values = [0.01, 0.025, 0.075]          # a list: categorical (and the grid)
    # or: low = 1e-4, high = 1e-2, log = true   (a range, for tpe and random)

Everything is checked against the agent's config before anything runs.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safedrl.agents import AGENTS
from safedrl.config import apply_overrides, config_fields
from safedrl.errors import UsageError
from safedrl.training import build_config

SAMPLERS = ("grid", "tpe", "random")
PRUNERS = ("none", "median", "hyperband")
STUDY_KEYS = {"agent", "env", "steps", "seeds", "sampler", "pruner", "trials", "epsilon",
              "eval_episodes", "eval_every", "certify_episodes", "description"}


@dataclass(frozen=True)
class Param:
    name: str
    values: tuple[Any, ...] | None = None  # categorical
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False


@dataclass(frozen=True)
class StudyDef:
    name: str
    path: Path
    agent: str
    env: str
    steps: int
    seeds: int = 1
    sampler: str = "grid"
    pruner: str = "none"
    trials: int = 0
    epsilon: float = 0.05
    eval_episodes: int = 10
    eval_every: int | None = None  # env steps between evaluations (default steps/20)
    certify_episodes: int = 100
    description: str = ""
    fixed: dict[str, Any] = field(default_factory=dict)
    space: tuple[Param, ...] = ()

    @property
    def grid(self) -> dict[str, list[Any]]:
        return {p.name: list(p.values or ()) for p in self.space}

    @property
    def n_trials(self) -> int:
        if self.sampler != "grid":
            return self.trials
        n = 1
        for p in self.space:
            n *= len(p.values or ())
        return n


def _fail(path: Path, message: str) -> UsageError:
    return UsageError(f"study file {str(path)!r}: {message}")


def load_study(path: str | Path, overrides: dict[str, Any] | None = None) -> StudyDef:
    """Parse and check a study file; ``overrides`` replace keys of its [study] table."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"study file {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise _fail(path, f"not valid TOML: {exc}") from None
    unknown_tables = set(data) - {"study", "fixed", "space"}
    if unknown_tables:
        raise _fail(path, f"unknown table(s) {sorted(unknown_tables)}; allowed: study, fixed, "
                          "space")
    study = dict(data.get("study", {}))
    study.update({k: v for k, v in (overrides or {}).items() if v is not None})
    unknown = set(study) - STUDY_KEYS
    if unknown:
        raise _fail(path, f"unknown [study] key(s) {sorted(unknown)}; allowed: "
                          f"{', '.join(sorted(STUDY_KEYS))}")
    for key in ("agent", "env", "steps"):
        if key not in study:
            raise _fail(path, f"[study] needs {key!r}")
    agent = study["agent"]
    if agent not in AGENTS:
        raise UsageError(f"unknown agent {agent!r}; allowed: {', '.join(AGENTS)}")
    for key in ("steps", "seeds", "trials", "eval_episodes", "eval_every", "certify_episodes"):
        if key in study and (not isinstance(study[key], int) or isinstance(study[key], bool)):
            raise _fail(path, f"[study] {key} must be an integer, got {study[key]!r}")
    if (study["steps"] <= 0 or study.get("seeds", 1) <= 0 or study.get("trials", 0) < 0
            or study.get("eval_episodes", 10) <= 0 or study.get("certify_episodes", 100) <= 0
            or study.get("eval_every", 1) <= 0):
        raise _fail(path, "steps, seeds and episode counts must be positive, trials >= 0")
    sampler = study.get("sampler", "grid")
    if sampler not in SAMPLERS:
        raise _fail(path, f"sampler {sampler!r} unknown; allowed: {', '.join(SAMPLERS)}")
    pruner = study.get("pruner", "none")
    if pruner not in PRUNERS:
        raise _fail(path, f"pruner {pruner!r} unknown; allowed: {', '.join(PRUNERS)}")

    fields = config_fields(AGENTS[agent].Config)
    fixed = dict(data.get("fixed", {}))
    base = build_config(agent, fixed)  # unknown keys and bad values fail here
    space = []
    for name, spec in data.get("space", {}).items():
        if name not in fields:
            raise UsageError(f"study file {str(path)!r}: unknown parameter {name!r} in the "
                             f"search space of {agent}; allowed: {', '.join(sorted(fields))}")
        if not isinstance(spec, dict):
            raise _fail(path, f"[space.{name}] must be a table with values or low/high")
        if "values" in spec:
            values = spec["values"]
            if not isinstance(values, list) or not values:
                raise _fail(path, f"[space.{name}] values must be a non-empty list")
            # A topology given as a TOML array becomes "512,256,128": Optuna's categorical
            # choices must be scalars (and strings read well in the dashboard).
            values = [",".join(map(str, v)) if isinstance(v, list) else v for v in values]
            for v in values:  # each value must be valid for the field
                apply_overrides(base, {name: v}, f"{agent} config")
            space.append(Param(name, values=tuple(values)))
        elif "low" in spec and "high" in spec:
            if sampler == "grid":
                raise _fail(path, f"[space.{name}] is a range; the grid sampler needs values")
            low, high = spec["low"], spec["high"]
            if not low < high:
                raise _fail(path, f"[space.{name}] needs low < high")
            integer = fields[name] is int
            space.append(Param(name, low=low, high=high, log=bool(spec.get("log", False)),
                               integer=integer))
        else:
            raise _fail(path, f"[space.{name}] needs values = [...] or low and high")
    if not space:
        raise _fail(path, "the search space is empty; add a [space.<field>] table")
    if sampler != "grid" and not study.get("trials"):
        raise _fail(path, f"sampler {sampler!r} needs trials > 0")
    if sampler == "grid" and study.get("trials"):
        raise _fail(path, "trials is for the tpe and random samplers; the grid runs one trial "
                          "per point")
    return StudyDef(name=path.stem, path=path, agent=agent, env=study["env"],
                    steps=study["steps"], seeds=study.get("seeds", 1), sampler=sampler,
                    pruner=pruner, eval_every=study.get("eval_every"),
                    trials=study.get("trials", 0), epsilon=float(study.get("epsilon", 0.05)),
                    eval_episodes=study.get("eval_episodes", 10),
                    certify_episodes=study.get("certify_episodes", 100),
                    description=study.get("description", ""), fixed=fixed, space=tuple(space))
