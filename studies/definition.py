"""A study definition: one TOML file naming the agent, env, budget, sampler and search space.

    [study]
    agent = "dqn"          # a name from safedrl.agents.AGENTS
    env = "cartpole"       # an alias or gymnasium id
    steps = 20000          # training budget of each run
    seeds = 1              # runs per trial (seeds 0 … seeds-1); the trial's value is their mean
    envs = 1               # envs each run steps together; steps counts env steps over all
    device = "cpu"         # where the networks and updates run: cpu, cuda, cuda:N or auto
    vector = "auto"        # envs in this process (sync) or a subprocess each (async)
    sampler = "grid"       # grid, tpe or random
    pruner = "none"        # none, median or hyperband (on the periodic evaluation returns)
    prune_unsafe = false   # end a trial once a certified seed makes it unsafe for certain
    objectives = ["return"]  # or ["return", "violation_bound"]: the ε frontier (multi-objective)
    controllers = []       # controllers drawn on the report's frontier figure ("rule", "mpc")
    trials = 0             # tpe and random only (required there); the grid runs every point
    epsilon = 0.05         # safety level of the constraint
    eval_episodes = 10     # episodes of each periodic evaluation during training
    eval_every = 1000      # env steps between them (default steps/20); the pruner sees each
    certify_episodes = 100 # episodes of the final evaluation that gives value, cost and bound

    imports = []           # modules to import first, for env ids a package registers on import

    [env]                  # env options, as --env-set gives them (checked against the env)
    obs_noise = 0.05

    [fixed]                # agent config fields held fixed over the study
    target_update_interval = 1

    [space.tau]            # one table per searched config field
    values = [0.01, 0.025, 0.075]          # a list: categorical (and the grid)
    # or: low = 1e-4, high = 1e-2, log = true   (a range, for tpe and random)

Everything is checked against the agent's config before anything runs.
"""

from __future__ import annotations

import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safedrl.agents import AGENTS
from safedrl.config import config_fields
from safedrl.errors import UsageError
from safedrl.training import (
    MAX_SEEDS,
    MAX_STEPS,
    VECTOR_MODES,
    build_config,
    check_device,
    check_envs,
    check_episodes,
    check_epsilon,
)

SAMPLERS = ("grid", "tpe", "random", "nsga2")
# What a study maximises: the mean certified return alone (safety is Optuna's constraint), or
# return and the violation bound together (Optuna's multi-objective mode: the ε frontier).
OBJECTIVES = (("return",), ("return", "violation_bound"))
PRUNERS = ("none", "median", "hyperband")

STUDY_KEYS = {"agent", "env", "steps", "seeds", "envs", "vector", "device", "sampler", "pruner",
              "prune_unsafe", "objectives", "controllers",
              "trials", "epsilon", "imports",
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
    envs: int = 1  # envs each run steps together (safedrl.vector); --steps sums over them
    device: str = "cpu"  # where the agents' networks and updates run
    vector: str = "auto"  # how a run's envs step: auto, sync or async (safedrl.vector)
    sampler: str = "grid"
    pruner: str = "none"
    prune_unsafe: bool = False  # end a trial at the first certified seed past the limit
    objectives: tuple[str, ...] = ("return",)  # one of OBJECTIVES
    controllers: tuple[str, ...] = ()  # drawn on the frontier figure (studies.frontier)
    trials: int = 0
    epsilon: float = 0.05
    eval_episodes: int = 10
    eval_every: int | None = None  # env steps between evaluations (default steps/20)
    certify_episodes: int = 100
    description: str = ""
    fixed: dict[str, Any] = field(default_factory=dict)
    space: tuple[Param, ...] = ()
    env_options: dict[str, Any] = field(default_factory=dict)  # the [env] table, typed
    imports: tuple[str, ...] = ()  # modules imported to register the env

    @property
    def frontier(self) -> bool:
        """Return and violation bound are both objectives (Optuna's multi-objective mode)."""
        return len(self.objectives) > 1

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


def study_name(defn: StudyDef) -> str:
    """The study's name in its storage: a definition run with another agent or env (``--agent``,
    ``--env``) is another study."""
    return f"{defn.name}:{defn.agent}:{defn.env}"


def _fail(path: Path, message: str) -> UsageError:
    return UsageError(f"study file {str(path)!r}: {message}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _plain(value: Any) -> bool:
    """What a config field can take from TOML: a scalar, or a list of them (a topology)."""
    scalar = (str, int, float, bool)
    return isinstance(value, scalar) or (isinstance(value, list)
                                         and all(isinstance(v, scalar) for v in value))


def _table(path: Path, data: dict[str, Any], name: str) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise _fail(path, f"{name} must be a table ([{name}]), got {table!r}")
    return dict(table)


def find_study(name: str) -> Path:
    """A registered study's file (``tau-sweep``) or a path to a study TOML file."""
    from studies import STUDIES

    if name in STUDIES:
        return STUDIES[name]
    path = Path(name)
    if name.endswith(".toml") and not path.is_file():
        raise UsageError(f"study file {name!r} not found")
    if not path.is_file():
        raise UsageError(f"unknown study {name!r}; allowed: {', '.join(STUDIES)}, or a path "
                         "to a study TOML file")
    return path


def load_study(path: str | Path, overrides: dict[str, Any] | None = None) -> StudyDef:
    """Parse and check a study file; ``overrides`` replace keys of its [study] table.

    Every check is made here, before any storage is opened: a study that cannot run (a space
    its sampler cannot draw from, a point with a bad config, an agent that does not fit the
    env) is refused rather than recorded as trials that fail on every rerun."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"study file {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise _fail(path, f"not valid TOML: {exc}") from None
    unknown_tables = set(data) - {"study", "fixed", "space", "env"}
    if unknown_tables:
        raise _fail(path, f"unknown table(s) {sorted(unknown_tables)}; allowed: study, env, "
                          "fixed, space")
    study = _table(path, data, "study")
    study.update({k: v for k, v in (overrides or {}).items() if v is not None})
    unknown = set(study) - STUDY_KEYS
    if unknown:
        raise _fail(path, f"unknown [study] key(s) {sorted(unknown)}; allowed: "
                          f"{', '.join(sorted(STUDY_KEYS))}")
    for key in ("agent", "env", "steps"):
        if key not in study:
            raise _fail(path, f"[study] needs {key!r}")
    for key in ("agent", "env", "sampler", "pruner", "description", "device", "vector"):
        if key in study and not isinstance(study[key], str):
            raise _fail(path, f"[study] {key} must be a string, got {study[key]!r}")
    imports = study.get("imports", [])
    if not isinstance(imports, list) or not all(isinstance(m, str) and m for m in imports):
        raise _fail(path, f"[study] imports must be a list of module names, got {imports!r}")
    agent = study["agent"]
    if agent not in AGENTS:
        raise UsageError(f"unknown agent {agent!r}; allowed: {', '.join(AGENTS)}")
    for key in ("steps", "seeds", "envs", "trials", "eval_episodes", "eval_every",
                "certify_episodes"):
        if key in study and (not isinstance(study[key], int) or isinstance(study[key], bool)):
            raise _fail(path, f"[study] {key} must be an integer, got {study[key]!r}")
    if (study["steps"] <= 0 or study.get("seeds", 1) <= 0 or study.get("trials", 0) < 0
            or study.get("eval_every", 1) <= 0):
        raise _fail(path, "steps, seeds and eval_every must be positive, trials >= 0")
    # The same caps as the command line's, here so that a study past them creates no storage.
    if study["steps"] > MAX_STEPS:
        raise _fail(path, f"[study] steps must be at most {MAX_STEPS:,}, got {study['steps']:,}")
    if study.get("seeds", 1) > MAX_SEEDS:
        raise _fail(path, f"[study] seeds must be at most {MAX_SEEDS:,}, got {study['seeds']:,}")
    epsilon = study.get("epsilon", 0.05)
    if not _number(epsilon):
        raise _fail(path, f"[study] epsilon must be a number in (0, 1), got {epsilon!r}")
    try:  # the command line's own checks, named by the study file's keys
        for key, default in (("eval_episodes", 10), ("certify_episodes", 100)):
            check_episodes(study.get(key, default), f"[study] {key}")
        check_epsilon(epsilon, "[study] epsilon")
        check_envs(study.get("envs", 1), "[study] envs")
        check_device(study.get("device", "cpu"))
        if study.get("vector", "auto") not in VECTOR_MODES:
            raise UsageError(f"[study] vector must be one of {', '.join(VECTOR_MODES)}, got "
                             f"{study['vector']!r}")
    except UsageError as exc:
        raise _fail(path, str(exc)) from None
    sampler = study.get("sampler", "grid")
    if sampler not in SAMPLERS:
        raise _fail(path, f"sampler {sampler!r} unknown; allowed: {', '.join(SAMPLERS)}")
    pruner = study.get("pruner", "none")
    if pruner not in PRUNERS:
        raise _fail(path, f"pruner {pruner!r} unknown; allowed: {', '.join(PRUNERS)}")
    prune_unsafe = study.get("prune_unsafe", False)
    if not isinstance(prune_unsafe, bool):
        raise _fail(path, f"[study] prune_unsafe must be true or false, got {prune_unsafe!r}")
    objectives = study.get("objectives", ["return"])
    if not isinstance(objectives, list) or tuple(objectives) not in OBJECTIVES:
        raise _fail(path, f"[study] objectives must be one of "
                          f"{' or '.join(str(list(o)) for o in OBJECTIVES)}, got {objectives!r}")
    if len(objectives) > 1 and (pruner != "none" or prune_unsafe):
        raise _fail(path, "a study with two objectives cannot prune (Optuna reports no "
                          "intermediate values for them, and an unsafe trial is a point of the "
                          "frontier): set pruner = \"none\" and prune_unsafe = false")
    if prune_unsafe and study.get("seeds", 1) < 2:
        raise _fail(path, "prune_unsafe stops a trial between its seeds: it needs seeds >= 2")
    if sampler == "nsga2" and len(objectives) < 2:
        raise _fail(path, "sampler nsga2 is for two objectives (objectives = [\"return\", "
                          "\"violation_bound\"]); use tpe or random for one")
    controllers = study.get("controllers", [])
    if not isinstance(controllers, list) or not all(isinstance(c, str) for c in controllers):
        raise _fail(path, f"[study] controllers must be a list of controller names, got "
                          f"{controllers!r}")

    fields = config_fields(AGENTS[agent].Config)
    fixed = _table(path, data, "fixed")
    for name, value in fixed.items():
        if not _plain(value):
            raise _fail(path, f"[fixed] {name} must be a number, string, boolean or list, got "
                              f"{value!r}")
    build_config(agent, fixed)  # unknown keys and bad values fail here
    space = [_param(path, agent, fields, sampler, name, spec)
             for name, spec in _table(path, data, "space").items()]
    if not space:
        raise _fail(path, "the search space is empty; add a [space.<field>] table")
    if sampler != "grid" and not study.get("trials"):
        raise _fail(path, f"sampler {sampler!r} needs trials > 0")
    if sampler == "grid" and study.get("trials"):
        raise _fail(path, "trials is for the tpe and random samplers; the grid runs one trial "
                          "per point")
    defn = StudyDef(name=path.stem, path=path, agent=agent, env=study["env"],
                    steps=study["steps"], seeds=study.get("seeds", 1),
                    envs=study.get("envs", 1), device=study.get("device", "cpu"),
                    vector=study.get("vector", "auto"),
                    sampler=sampler,
                    pruner=pruner, prune_unsafe=prune_unsafe, objectives=tuple(objectives),
                    controllers=tuple(controllers),
                    eval_every=study.get("eval_every"),
                    trials=study.get("trials", 0), epsilon=float(epsilon),
                    eval_episodes=study.get("eval_episodes", 10),
                    certify_episodes=study.get("certify_episodes", 100),
                    description=study.get("description", ""), fixed=fixed, space=tuple(space),
                    env_options=_env_options(path, study["env"], _table(path, data, "env"),
                                             tuple(imports)),
                    imports=tuple(imports))
    from studies.checks import check_runnable

    _check_controllers(path, defn)
    _check_frontier(path, defn)
    check_runnable(defn)
    return defn


def _check_frontier(path: Path, defn: StudyDef) -> None:
    """The frontier's second objective is the chance constraint's bound: a trial judged by its
    expected cost would be Safe or not by another rule than the one the figure draws."""
    if not defn.frontier:
        return
    kinds = {str(getattr(build_config(defn.agent, dict(defn.fixed)), "constraint", "chance"))}
    for p in defn.space:
        if p.name == "constraint":
            kinds |= {str(v) for v in p.values or ()}
    if "expected_cost" in kinds:
        raise _fail(path, "objectives = [\"return\", \"violation_bound\"] draws the chance "
                          "constraint's bound; a trial under constraint = \"expected_cost\" "
                          "is judged by its cost bound: use one objective for it")


def _check_controllers(path: Path, defn: StudyDef) -> None:
    """Each name of ``controllers`` is a controller of the study's env."""
    if not defn.controllers:
        return
    from controllers import controller_class
    from envs import resolve_env_id

    env_id = resolve_env_id(defn.env, defn.imports)
    for name in defn.controllers:
        try:
            controller_class(name, env_id)
        except UsageError as exc:
            raise _fail(path, f"[study] controllers: {exc}") from None


def _env_options(path: Path, env: str, raw: dict[str, Any],
                 imports: tuple[str, ...]) -> dict[str, Any]:
    """The [env] table checked and typed against the env, as --env-set is."""
    from envs import EnvMaker

    try:
        return EnvMaker(imports, raw).checked(env)
    except UsageError as exc:
        raise _fail(path, f"[env]: {exc}") from None


def _number_kind(tp: Any) -> Any:
    """int or float for a number field, an optional one (``float | None``: TRACE's delta)
    included; else the annotation itself."""
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and len(args) == 1:
        return args[0]
    return tp


def _param(path: Path, agent: str, fields: dict[str, Any], sampler: str, name: str,
           spec: Any) -> Param:
    """One [space.NAME] table, checked so that Optuna can draw from it; whether each value
    makes a good config is for ``check_runnable``."""
    if name not in fields:
        raise UsageError(f"study file {str(path)!r}: unknown parameter {name!r} in the "
                         f"search space of {agent}; allowed: {', '.join(sorted(fields))}")
    where = f"[space.{name}]"
    if not isinstance(spec, dict):
        raise _fail(path, f"{where} must be a table with values or low/high")
    if "values" in spec:
        if set(spec) != {"values"}:
            raise _fail(path, f"{where} has values, so it cannot also have "
                              f"{', '.join(sorted(set(spec) - {'values'}))}")
        values = spec["values"]
        if not isinstance(values, list) or not values:
            raise _fail(path, f"{where} values must be a non-empty list")
        for v in values:
            if not _plain(v):
                raise _fail(path, f"{where} values must be numbers, strings, booleans or lists "
                                  f"of them, got {v!r}")
        # A topology given as a TOML array becomes "512,256,128": Optuna's categorical
        # choices must be scalars (and strings read well in the dashboard).
        values = [",".join(map(str, v)) if isinstance(v, list) else v for v in values]
        return Param(name, values=tuple(values))
    if "low" not in spec or "high" not in spec:
        raise _fail(path, f"{where} needs values = [...] or low and high")
    extra = set(spec) - {"low", "high", "log"}
    if extra:
        raise _fail(path, f"{where} unknown key(s) {sorted(extra)}; a range has low, high and "
                          "log")
    if sampler == "grid":
        raise _fail(path, f"{where} is a range; the grid sampler needs values")
    kind = _number_kind(fields[name])
    if kind not in (int, float):
        raise _fail(path, f"{where} is a range, but {name} is not a number field: give values "
                          "= [...]")
    low, high, log = spec["low"], spec["high"], spec.get("log", False)
    if not (_number(low) and _number(high) and math.isfinite(low) and math.isfinite(high)):
        raise _fail(path, f"{where} low and high must be finite numbers, got {low!r} and "
                          f"{high!r}")
    if kind is int and not (isinstance(low, int) and isinstance(high, int)):
        raise _fail(path, f"{where} {name} is an integer field: low and high must be whole "
                          f"numbers, got {low!r} and {high!r}")
    if not low < high:
        raise _fail(path, f"{where} needs low < high")
    if not isinstance(log, bool):
        raise _fail(path, f"{where} log must be true or false, got {log!r}")
    if log and low <= 0:
        raise _fail(path, f"{where} log = true needs low > 0, got {low!r}")
    return Param(name, low=low, high=high, log=log, integer=kind is int)
