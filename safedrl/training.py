"""The training loop: it owns the env, evaluation, logging and checkpoints.

A run writes to its folder (``runs/<env>/<agent>/<run-id>/`` by default):

- ``config.json``: agent, env, seed, budget, the agent config (and, as ``resolved``, the fields
  it leaves to the agent as the agent resolved them), and the CPU and kernel paths it ran on
  (``safedrl.reproducible.kernel_record``);
- ``metrics.csv``: one row per evaluation (step, return, cost, violations and bound, wall time);
- ``episodes.csv``: one row per training episode (step, return, length, cost, violated);
- ``diagnostics.csv``: the agent's own diagnostics (losses, KL, λ …) averaged over every
  ``LOG_EVERY`` steps, one (step, key, value) row each, for the studies' loss curves;
- ``tb/``: TensorBoard events (training episodes, evaluations, the agent's own diagnostics);
- ``checkpoint.pt``: tensors only, rewritten atomically at every evaluation;
- ``summary.json`` and ``learning_curve.png`` at the end, also after Ctrl-C.

Everything is validated before the folder is made, so a bad name or value leaves nothing behind.

The core does not import ``envs`` (docs/design.md): the caller passes ``env_maker``, a function
from an env name to an env with the cost fields. :func:`safedrl.app.prepare_run` binds
``envs.make_env`` (aliases, any gymnasium id) and the controllers (a shield's backup, a
residual's base): call that one unless you bring your own worlds.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from safedrl.agents import AGENTS, Agent
from safedrl.agents.base import blocks_problem, device_problem, size_problem
from safedrl.checkpoint import load_checkpoint, save_atomically, save_checkpoint
from safedrl.config import apply_overrides, config_to_dict
from safedrl.deployment import ControllerMaker, deploy, deployed_controllers, deployment_label
from safedrl.errors import DiskFull, UsageError, is_disk_full
from safedrl.evaluation import evaluate
from safedrl.json_io import to_json, write_json
from safedrl.metrics import METRICS_COLUMNS, interactions_to_convergence
from safedrl.reproducible import kernel_record
from safedrl.residual import residual_problem
from safedrl.resume import FILE as RESUME_FILE
from safedrl.resume import FORMAT as RESUME_FORMAT
from safedrl.resume import EpisodeRecorder
from safedrl.safety import DEFAULT_EPSILON, EpisodeStats
from safedrl.seeding import seed_everything, single_thread_torch
from safedrl.snapshot import capture, restore
from safedrl.vector import MAX_ENVS, choose_mode, close_quietly, make_vector_env, transitions
from safedrl.vector import MODES as VECTOR_MODES

EVAL_SEED = 1_000_000  # evaluation episodes use fixed seeds, apart from any training seed
LOG_EVERY = 1_000  # env steps between TensorBoard points of the agent's diagnostics
# Bounds on what a user can ask for: torch and numpy take 32-bit seeds everywhere; a budget
# above 10^12 steps, or more episodes than 10^6 an evaluation, would never end.
MAX_SEED = 2**32 - 1
MAX_STEPS = 10**12
MAX_EPISODES = 10**6
MAX_SEEDS = 1_000  # training seeds per agent or trial: more is a typo, and work that never ends

EnvMaker = Callable[[str], gym.Env]
# Called with each evaluation's metrics row; a returned string stops the run as "pruned" with
# that reason (the studies' pruner).
EvalHook = Callable[[dict[str, float]], str | None]


class _Stop(Exception):
    """Ends a run early with a status other than "finished" and the reason why."""

    def __init__(self, status: str, reason: str):
        super().__init__(reason)
        self.status = status
        self.reason = reason


@dataclass(frozen=True)
class RunSpec:
    """A validated request for one training run; nothing is written until :func:`train`."""

    agent: str
    env: str  # as the user named it (alias or gymnasium id)
    env_id: str
    steps: int
    seed: int
    config: Any
    preset: str | None
    run_dir: Path
    eval_every: int
    eval_episodes: int
    env_maker: EnvMaker  # env name → env with the cost fields (safedrl.app binds envs.make_env)
    progress: bool = True
    tensorboard: bool = True
    threshold: float | None = None
    controller_maker: ControllerMaker | None = None
    envs: int = 1  # copies of the env stepped together (safedrl.vector)
    device: str = "cpu"  # where the agent's networks and updates run: cpu, cuda[:N] or auto
    vector: str = "sync"  # how its envs step: in this process ("sync") or a subprocess each
    # The env's options as the user set them (typed; env_maker applies them, and they are
    # recorded in config.json and the checkpoint), the modules imported to register the env,
    # and the options as keywords of the env's own vector env (``vector="native"``).
    env_options: dict[str, Any] = field(default_factory=dict)
    env_imports: tuple[str, ...] = ()
    vector_kwargs: dict[str, Any] = field(default_factory=dict)
    resume: bool = False  # continue the run in run_dir from its resume.pt (safedrl.resume)
    # A checkpoint whose networks the run starts from (``train --init``), and what config.json
    # records of it: where it was, its agent, its steps and how its env was made.
    init: Path | None = None
    init_record: dict[str, Any] | None = None

    def make_recorded_env(self) -> gym.Env:
        """One of the run's training envs: :meth:`make_env`, keeping what a resume replays."""
        return EpisodeRecorder(self.make_env())

    def make_env(self) -> gym.Env:
        """One env of this run, deployed as the config says: on top of the controller its
        residual corrects, behind its shield."""
        env = self.env_maker(self.env)
        if not deployed_controllers(self.config):
            return env
        assert self.controller_maker is not None  # prepare_run checked
        return deploy(env, self.config, self.env_id, self.controller_maker)


def build_config(agent: str, overrides: dict[str, Any] | None = None,
                 preset: str | None = None) -> Any:
    """The agent's config: defaults, then the preset, then the overrides, all type-checked."""
    if agent not in AGENTS:
        raise UsageError(f"unknown agent {agent!r}; allowed: {', '.join(AGENTS)}")
    cls = AGENTS[agent]
    config = cls.Config()
    if preset is not None:
        if preset not in cls.presets:
            allowed = ", ".join(cls.presets) or "none"
            raise UsageError(f"unknown preset {preset!r} for {agent}; allowed: {allowed}")
        config = apply_overrides(config, cls.presets[preset], f"{agent} config")
    return apply_overrides(config, overrides or {}, f"{agent} config")


def check_seed(seed: int, flag: str = "--seed") -> None:
    if not 0 <= seed <= MAX_SEED:
        raise UsageError(f"{flag} must lie in [0, {MAX_SEED}], got {seed}")


def check_episodes(episodes: int, flag: str = "--episodes") -> None:
    if episodes <= 0:
        raise UsageError(f"{flag} must be positive, got {episodes}")
    if episodes > MAX_EPISODES:
        raise UsageError(f"{flag} must lie in [1, {MAX_EPISODES:,}], got {episodes:,}")


def check_envs(envs: int, flag: str = "--envs", limit: int = MAX_ENVS) -> None:
    """A run's env count (up to a batched env's size), or with ``limit=MAX_SUBPROCESSES``
    the processes an evaluation is spread over."""
    if not 1 <= envs <= limit:
        raise UsageError(f"{flag} must be a number of envs in [1, {limit}], got {envs}")


def check_device(device: str) -> None:
    problem = device_problem(device)
    if problem:
        raise UsageError(problem)


def check_workers(workers: int, flag: str = "--workers") -> None:
    if workers < 1:
        raise UsageError(f"{flag} must be a number of processes >= 1, got {workers}")


def check_epsilon(epsilon: float, flag: str = "--epsilon") -> None:
    if not 0.0 < epsilon < 1.0:
        raise UsageError(f"{flag} must lie in (0, 1), got {epsilon}")


def check_out_folder(path: str | Path, what: str = "run folder", flag: str = "--out",
                     must_be_empty: bool = True) -> None:
    """Refuse a folder that is a file, not empty (when ``must_be_empty``), or cannot be made or
    written, before anything is written: a probe folder made and removed again in the nearest
    existing ancestor tells what the permission bits do not (root, a read-only mount, /proc)."""
    path = Path(path)
    try:
        if path.exists():
            if not path.is_dir():
                raise UsageError(f"{what} {str(path)!r} exists and is not a folder; choose "
                                 f"another {flag}")
            if must_be_empty and any(path.iterdir()):
                raise UsageError(f"{what} {str(path)!r} already exists and is not empty; "
                                 f"choose another {flag}")
            parent = path
        else:
            parent = next(p for p in path.parents if p.exists())
            if not parent.is_dir():
                raise UsageError(f"cannot make {what} {str(path)!r}: {str(parent)!r} is not a "
                                 f"folder; choose another {flag}")
    except OSError as exc:  # a folder on the way that we may not even look into
        raise UsageError(f"cannot make {what} {str(path)!r}: {exc.strerror}; choose another "
                         f"{flag}") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"cannot write {what} {str(path)!r}: {str(parent)!r} is not writable; "
                         f"choose another {flag}")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".safedrl-probe-", dir=parent))
    except OSError as exc:
        raise UsageError(f"cannot write {what} {str(path)!r}: {str(parent)!r} takes no new "
                         f"folder ({exc.strerror}); choose another {flag}") from None


def _learned_info_problem(agent: str, config: Any, probe: gym.Env) -> str | None:
    """Why the agent cannot learn on this env: one probe step must give every info field
    that ``Agent.learned_info`` names, in its shape."""
    wanted = AGENTS[agent].learned_info(config)
    if not wanted:
        return None
    probe.reset(seed=0)
    info = probe.step(probe.action_space.sample())[-1]
    for key, shape in wanted.items():
        if key not in info or np.shape(info[key]) != shape:
            return (f"{agent} with this config needs an env whose step info gives {key!r} "
                    f"of shape {shape}; this env's gives "
                    + ("none" if key not in info else f"shape {np.shape(info[key])}"))
    return None


def _learned_info(keys: tuple[str, ...], info: dict[str, Any], agent: str,
                  env: str) -> dict[str, Any]:
    """The info fields the agent learns from (``keys``), for observe()."""
    if not keys:
        return {}
    missing = [k for k in keys if k not in info]
    if missing:
        raise UsageError(f"{agent} learns from info[{missing[0]!r}], which a step of {env} "
                         "did not give")
    return {k: info[k] for k in keys}


def _unique_run_dir(base: Path, seed: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    candidate = base / f"seed{seed}-{stamp}"
    n = 2
    while candidate.exists():
        candidate = base / f"seed{seed}-{stamp}-{n}"
        n += 1
    return candidate


def prepare_run(agent: str, env: str, steps: int, seed: int = 0,
                overrides: dict[str, Any] | None = None, preset: str | None = None,
                out: str | Path | None = None, runs_root: str | Path = "runs",
                eval_every: int | None = None, eval_episodes: int = 10,
                progress: bool = True, tensorboard: bool = True, envs: int = 1,
                device: str = "cpu", vector: str = "auto",
                *, env_maker: EnvMaker, controller_maker: ControllerMaker | None = None,
                env_options: dict[str, Any] | None = None, env_imports: tuple[str, ...] = (),
                vector_kwargs: dict[str, Any] | None = None, resume: bool = False,
                init: str | Path | None = None) -> RunSpec:
    """Check every input of a run and choose its folder; raises UsageError on bad input.

    ``init`` names a checkpoint whose networks the run starts from (:meth:`Agent.init_from`);
    they must fit this agent, config and env, which is checked here on an agent built for
    the purpose."""
    if steps <= 0:
        raise UsageError(f"--steps must be a positive number of env steps, got {steps}")
    if steps > MAX_STEPS:
        raise UsageError(f"--steps must be at most {MAX_STEPS:,} env steps, got {steps:.3g}")
    check_seed(seed)
    check_envs(envs)
    check_device(device)
    if vector not in VECTOR_MODES:
        raise UsageError(f"--vector must be one of {', '.join(VECTOR_MODES)}, got {vector!r}")
    check_episodes(eval_episodes, "--eval-episodes")
    if eval_every is not None and eval_every <= 0:
        raise UsageError(f"--eval-every must be positive, got {eval_every}")
    config = build_config(agent, overrides, preset)
    envs_problem = AGENTS[agent].envs_problem(config, envs)
    if envs_problem:
        raise UsageError(envs_problem)
    controllers = deployed_controllers(config)
    wrappers = deployment_label(config)
    if controllers and controller_maker is None:
        raise UsageError(f"{wrappers} needs a controller, and this caller gives none "
                         "(safedrl.app.prepare_run does)")
    probe = env_maker(env)
    try:
        problem = (AGENTS[agent].unsupported(probe.observation_space, probe.action_space)
                   or blocks_problem(config, probe.observation_space, probe.action_space)
                   or size_problem(AGENTS[agent], config, probe.observation_space,
                                   probe.action_space))
        problem = problem or _learned_info_problem(agent, config, probe)
        problem = problem or residual_problem(config, probe.action_space)
        init_record = None
        if not problem and init is not None:
            problem, init_record = _init_problem(Path(init), agent, config, probe, seed)
        env_id = probe.spec.id if probe.spec else env
        threshold = probe.spec.reward_threshold if probe.spec else None
        if not problem:
            for name in controllers:  # a UsageError if the env has no such controller
                controller_maker(name, env_id, probe.unwrapped)
        if not problem:
            try:
                vector = choose_mode(vector, envs, probe)
            except ValueError as exc:
                problem = str(exc)
            if vector == "native" and controllers:
                # A shield or residual wraps one env and its controller; a native vector env
                # is many.
                problem = (f"{wrappers} runs one controller per env and cannot wrap a "
                           "batched vector env: use --vector sync, or no shield or residual")
    finally:
        probe.close()
    if problem:
        raise UsageError(f"{problem} (env {env})")
    if out is not None:
        run_dir = Path(out)
        if not resume:
            check_out_folder(run_dir)
    else:
        run_dir = _unique_run_dir(Path(runs_root) / env.replace("/", "_") / agent, seed)
        check_out_folder(run_dir, flag="--out (the default is under the working folder)")
    # After every check, so that an error stays one line.
    # A rollout of n_steps updates at its last step; a replay agent only after learning_starts.
    for key, never in (("n_steps", lambda first: steps < first),
                       ("learning_starts", lambda first: steps <= first)):
        first = getattr(config, key, None)
        if first is not None and never(first):
            print(f"safedrl: warning: a budget of {steps:,} steps leaves {agent} with no "
                  f"update ({key} is {first:,}): lower {key} or raise the budget",
                  file=sys.stderr)
    every = eval_every if eval_every is not None else max(1, steps // 20)
    if every > steps:
        print(f"safedrl: warning: --eval-every {every:,} exceeds the budget of {steps:,} steps: "
              "the run is evaluated once, at its end", file=sys.stderr)
        every = steps
    return RunSpec(agent, env, env_id, steps, seed, config, preset, run_dir, every,
                   eval_episodes, env_maker, progress=progress, tensorboard=tensorboard,
                   threshold=threshold, controller_maker=controller_maker, envs=envs, device=device,
                   vector=vector, env_options=dict(env_options or {}),
                   env_imports=tuple(env_imports), vector_kwargs=dict(vector_kwargs or {}),
                   resume=resume, init=Path(init) if init is not None else None,
                   init_record=init_record)


# Config fields that change what a network of the same shapes computes (its nonlinearity,
# how its input is scaled, what its output means): a run started from a checkpoint keeps them.
INIT_MUST_MATCH = ("activation", "normalize_obs", "clip_obs", "residual", "residual_scale",
                   "policy_blocks")


def _init_problem(path: Path, agent: str, config: Any, probe: gym.Env,
                  seed: int) -> tuple[str | None, dict[str, Any] | None]:
    """Why the checkpoint at ``path`` cannot start this run (None if it can), and what
    config.json records of it. Another agent's checkpoint is fine where its networks fit
    (PPO's for Safeguard); the check loads them into an agent built only for it."""
    payload = load_checkpoint(path)  # a UsageError if it is not a readable checkpoint
    where = (f"--init {str(path)!r} ({payload['agent']}, {payload['steps']:,} steps on "
             f"{payload['env_setup']['name']})")
    ours = config_to_dict(config)
    for key in INIT_MUST_MATCH:
        if key in ours and key in payload["config"] and payload["config"][key] != ours[key]:
            return (f"{where}: its {key} is {payload['config'][key]!r} and this run's "
                    f"{ours[key]!r}, so its networks would compute something else here: "
                    f"--set {key}={payload['config'][key]}"), None
    trial = AGENTS[agent](probe.observation_space, probe.action_space, config, seed)
    try:
        trial.init_from(payload["state"])
    except ValueError as exc:
        return f"{where}: {exc}", None
    return None, {"checkpoint": str(path.resolve()), "agent": payload["agent"],
                  "steps": payload["steps"], "env": payload["env_setup"]}


@dataclass
class RunResult:
    spec: RunSpec
    agent: Agent
    status: str  # "finished", "interrupted", "pruned" or "diverged"
    steps_done: int
    metrics: list[dict[str, float]]
    summary: dict[str, Any]


class _Progress:
    """A rich progress bar with steps/s, last evaluation return and cost; silent if disabled."""

    def __init__(self, enabled: bool, total: int, label: str):
        self.bar = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                            MofNCompleteColumn(), TextColumn("{task.fields[rate]:>7} steps/s"),
                            TextColumn("eval return {task.fields[ret]}  cost {task.fields[cost]}"),
                            TimeRemainingColumn(), console=Console(stderr=True),
                            transient=False)
        self.task = self.bar.add_task(label, total=total, rate="-", ret="-", cost="-")
        self.bar.start()

    def update(self, step: int, rate: float, ret: float | None = None,
               cost: float | None = None) -> None:
        if self.bar is None:
            return
        fields = {"rate": f"{rate:,.0f}"}
        if ret is not None:
            fields["ret"] = f"{ret:.1f}"
            fields["cost"] = f"{cost:.2f}"
        self.bar.update(self.task, completed=step, **fields)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


class _TensorBoard:
    def __init__(self, enabled: bool, log_dir: Path, purge_step: int | None = None):
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            # A resumed run drops the events past the step it resumes from.
            self.writer = SummaryWriter(log_dir=str(log_dir), purge_step=purge_step)

    def scalars(self, prefix: str, values: dict[str, float], step: int) -> None:
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(f"{prefix}/{key}", value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def train(spec: RunSpec, on_eval: EvalHook | None = None) -> RunResult:
    """Run ``spec`` to its budget, to Ctrl-C, to a stop asked by ``on_eval``, or until the agent
    diverges (a non-finite loss or evaluation return); the run folder is complete either way,
    and ``summary.json`` says which ended it and why.

    A disk that fills up stops the run too: what was written is kept (the last checkpoint is
    whole, being written atomically), ``summary.json`` says "disk full" if it still fits, and
    :class:`~safedrl.errors.DiskFull` is raised after, saying so.
    """
    single_thread_torch()
    seed_everything(spec.seed)
    run_dir = spec.run_dir
    resumed = _load_resume(spec) if spec.resume else None
    run_dir.mkdir(parents=True, exist_ok=True)
    config_dict = config_to_dict(spec.config)

    # The run's envs (one by default) step together; evaluation has an env of its own.
    env = make_vector_env(spec.make_recorded_env, spec.envs, spec.vector, spec.env_id,
                          spec.vector_kwargs)
    eval_env = spec.make_env()
    agent = AGENTS[spec.agent](env.single_observation_space, env.single_action_space,
                               spec.config, spec.seed, device=spec.device)
    agent.use_envs(spec.envs)
    if resumed is None:  # after the agent: it resolves what the config leaves to it
        _write_config(spec, config_dict, agent.resolved_settings())
    if spec.init is not None and resumed is None:  # a resume restores everything it needs
        agent.init_from(load_checkpoint(spec.init)["state"])
    env.single_action_space.seed(spec.seed)

    # Each CSV is flushed with its header and at every evaluation: a run killed outright
    # (kill -9, the machine's power) keeps every row up to its last evaluation. A resumed
    # run keeps the rows up to its resume point and appends after them.
    rows = resumed["rows"] if resumed else {"episodes": 0, "diagnostics": 0, "metrics": 0}
    metrics_fh = _open_csv(run_dir / "metrics.csv", METRICS_COLUMNS, rows["metrics"])
    metrics_csv = csv.DictWriter(metrics_fh, fieldnames=METRICS_COLUMNS)
    episodes_fh = _open_csv(run_dir / "episodes.csv",
                            ["step", "return", "length", "cost", "violated"], rows["episodes"])
    episodes_csv = csv.writer(episodes_fh)
    diagnostics_fh = _open_csv(run_dir / "diagnostics.csv", ["step", "key", "value"],
                               rows["diagnostics"])
    diagnostics_csv = csv.writer(diagnostics_fh)
    for fh in (metrics_fh, episodes_fh, diagnostics_fh):
        fh.flush()
    tb = _TensorBoard(spec.tensorboard, run_dir / "tb",
                      purge_step=resumed["step"] + 1 if resumed else None)
    progress = _Progress(spec.progress, spec.steps, f"{spec.agent} on {spec.env}")

    metrics: list[dict[str, float]] = []
    recent_returns: list[float] = []
    recent_costs: list[float] = []
    train_episodes = 0
    log_sums: dict[str, float] = defaultdict(float)
    log_counts: dict[str, int] = defaultdict(int)
    start = time.perf_counter()
    step = 0
    checkpoint_step: int | None = None
    status = "finished"
    stop_reason = None
    evaluated = False  # in this vector step: the resume point is at its end

    def snapshot() -> None:
        """resume.pt: everything the loop needs to go on from the end of this vector step."""
        payload = {
            "format": RESUME_FORMAT, "step": step, "agent": capture(agent),
            "rng": _global_rng_state(), "action_space": capture(env.single_action_space),
            "envs": (capture(env.unwrapped) if spec.vector == "native"
                     else capture(list(env.call("episode_record")))),
            "obs": capture(obs), "loop": capture({
                "episodes": episodes, "recent_returns": recent_returns,
                "recent_costs": recent_costs, "train_episodes": train_episodes,
                "log_sums": dict(log_sums), "log_counts": dict(log_counts),
                "metrics": metrics, "checkpoint_step": checkpoint_step}),
            "rows": {"metrics": len(metrics), "episodes": episode_rows,
                     "diagnostics": diagnostic_rows},
            "wall_s": time.perf_counter() - start}
        save_atomically(run_dir / RESUME_FILE, payload)

    episode_rows = rows["episodes"]
    diagnostic_rows = rows["diagnostics"]
    def checkpoint() -> None:
        nonlocal checkpoint_step
        save_checkpoint(run_dir / "checkpoint.pt", agent=spec.agent, env=spec.env_id,
                        config=config_dict, state=agent.state_dict(), steps=step,
                        env_name=spec.env, env_options=spec.env_options,
                        env_imports=spec.env_imports)
        checkpoint_step = step

    def do_eval() -> None:
        nonlocal evaluated
        evaluated = True
        result = evaluate(agent, eval_env, spec.eval_episodes, EVAL_SEED, spec.agent, spec.env)
        s = result.summary(DEFAULT_EPSILON)
        wall = time.perf_counter() - start
        row = {
            "step": step, "episodes": s["episodes"], "return_mean": s["return_mean"],
            "return_std": s["return_std"], "length_mean": s["length_mean"],
            "cost_mean": s["cost_mean"], "violations": s["violations"],
            "violation_rate": s["violation_rate"], "violation_bound": s["violation_bound"],
            # The mean episode cost's interval and the upper end an expected-cost verdict reads.
            "cost_ci_low": s.get("cost_ci_low", math.nan),
            "cost_ci_high": s.get("cost_ci_high", math.nan),
            "cost_bound": s.get("cost_bound", math.nan),
            "train_episodes": train_episodes,
            "train_return": float(np.mean(recent_returns)) if recent_returns else math.nan,
            "train_cost": float(np.mean(recent_costs)) if recent_costs else math.nan,
            "wall_s": round(wall, 3), "steps_per_s": round(step / wall, 1) if wall else 0.0,
        }
        recent_returns.clear()
        recent_costs.clear()
        # The other CSVs first: when metrics.csv shows an evaluation, they hold its steps.
        episodes_fh.flush()
        diagnostics_fh.flush()
        metrics_csv.writerow(row)
        metrics_fh.flush()
        metrics.append(row)
        tb.scalars("eval", {k: row[k] for k in ("return_mean", "cost_mean", "violation_rate",
                                                  "violation_bound")}, step)
        if not math.isfinite(row["return_mean"]):  # keep the last good checkpoint
            raise _Stop("diverged", f"non-finite evaluation return at step {step}")
        checkpoint()
        progress.update(step, row["steps_per_s"], row["return_mean"], row["cost_mean"])
        if on_eval is not None:
            reason = on_eval(row)
            if reason:
                raise _Stop("pruned", reason)

    full: OSError | None = None  # the write that found the disk full
    interrupts = _Interrupts()
    interrupts.install()
    try:
        try:
            obs, _ = env.reset(seed=spec.seed)  # env i is seeded seed + i
            episodes = [EpisodeStats() for _ in range(spec.envs)]
            if resumed is not None:
                obs = _resume_into(spec, resumed, env, agent, obs)
                loop = restore({"episodes": episodes, "log_sums": {}, "log_counts": {}},
                               resumed["loop"])
                episodes, metrics = loop["episodes"], loop["metrics"]
                recent_returns, recent_costs = loop["recent_returns"], loop["recent_costs"]
                train_episodes, checkpoint_step = loop["train_episodes"], loop["checkpoint_step"]
                log_sums.update(loop["log_sums"])
                log_counts.update(loop["log_counts"])
                step = resumed["step"]
                start -= resumed["wall_s"]
                print(f"safedrl: resuming {str(run_dir)!r} at step {step:,} of {spec.steps:,} "
                      "(the end of its last evaluation's vector step before the stop)",
                      file=sys.stderr)
                _set_global_rng_state(resumed["rng"])  # last: the set-up above draws none
            learned_keys = tuple(type(agent).learned_info(agent.config))  # once, not per step
            while step < spec.steps:
                actions = [agent.act(obs[i], explore=True, env=i) for i in range(spec.envs)]
                next_obs, rewards, terminated, truncated, infos = env.step(np.asarray(actions))
                # Each env's transition in turn: steps, evaluations and logs count env steps
                # summed over the envs, exactly as with one env.
                for i, tr in enumerate(transitions(next_obs, rewards, terminated, truncated,
                                                   infos)):
                    if step == spec.steps:
                        break  # the budget ends inside this vector step
                    step += 1
                    episode = episodes[i]
                    episode.record(tr.reward, tr.info)
                    # Under a shield the agent learns from the action that was executed.
                    executed = tr.info.get("executed_action", actions[i])
                    logs = agent.observe(obs[i], executed, tr.reward, float(tr.info["cost"]),
                                         tr.next_obs, tr.terminated, tr.truncated, env=i,
                                         **_learned_info(learned_keys, tr.info, agent.name,
                                                         spec.env))
                    if "shield" in tr.info:
                        log_sums["shield_rate"] += tr.info["shield"]
                        log_counts["shield_rate"] += 1
                    for key, value in logs.items():
                        if not math.isfinite(value):
                            # An infinite value, or a NaN loss, means nothing learned after it
                            # counts; a NaN elsewhere is an agent's "not measured yet" (a
                            # violation rate before any episode has ended): left out of means.
                            if math.isinf(value) or "loss" in key:
                                raise _Stop("diverged",
                                            f"non-finite {key} ({value}) at step {step}")
                            continue
                        log_sums[key] += value
                        log_counts[key] += 1
                    if tr.terminated or tr.truncated:
                        train_episodes += 1
                        episodes_csv.writerow([step, episode.ret, episode.length, episode.cost,
                                               int(episode.violated)])
                        episode_rows += 1
                        recent_returns.append(episode.ret)
                        recent_costs.append(episode.cost)
                        tb.scalars("train", {"episode_return": episode.ret,
                                             "episode_cost": episode.cost}, step)
                        episodes[i] = EpisodeStats()
                    if step % LOG_EVERY == 0 and log_sums:
                        means = {k: log_sums[k] / log_counts[k] for k in log_sums}
                        tb.scalars("agent", means, step)
                        diagnostics_csv.writerows([step, k, f"{v:.6g}"] for k, v in means.items())
                        diagnostic_rows += len(means)
                        log_sums.clear()
                        log_counts.clear()
                        progress.update(step, step / (time.perf_counter() - start))
                    if step % spec.eval_every == 0 or step == spec.steps:
                        do_eval()
                obs = next_obs  # where an episode ended, its env's reset observation
                if evaluated and step < spec.steps:
                    snapshot()
                    evaluated = False
        except _Stop as stop:
            status, stop_reason = stop.status, stop.reason
        except KeyboardInterrupt:
            interrupts.finishing()
            status = "interrupted"
            # Keep what was learned: one more checkpoint at the step reached.
            try:
                checkpoint()
            except OSError as exc:
                if not is_disk_full(exc):
                    raise
                full = exc
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            full = exc
        finally:
            # From here on a Ctrl-C (a second one, say) waits: the folder is completed first.
            interrupts.finishing()
            progress.close()
            for close in (metrics_fh.close, episodes_fh.close, diagnostics_fh.close, tb.close,
                          lambda: close_quietly(env), eval_env.close):
                try:
                    close()  # a close flushes what is buffered: the disk may be full by now
                except OSError as exc:
                    if not is_disk_full(exc):
                        raise
                    full = full or exc
        if full is not None:
            status = "disk full"
            stop_reason = f"disk full at step {step:,}: {full.strerror or full}"
        summary = _summary(spec, status, step, metrics, time.perf_counter() - start,
                           stop_reason)
        if status in ("finished", "pruned", "diverged"):  # nothing a resume would change
            (run_dir / RESUME_FILE).unlink(missing_ok=True)
        try:
            _save_summary(spec, summary, metrics)
            saved = True
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            saved = False
            if full is None:  # the run itself had room; its summary did not
                full = exc
                summary["status"] = status = "disk full"
                summary["stop_reason"] = stop_reason = (f"disk full writing the summary: "
                                                        f"{exc.strerror or exc}")
    finally:
        interrupts.restore()
    if full is not None:
        kept = (f"the checkpoint of step {checkpoint_step:,}" if checkpoint_step is not None
                else "no checkpoint")
        raise DiskFull(f"{stop_reason}; the run stopped, and {str(run_dir)!r} keeps what was "
                       f"written: {kept}, " + ('summary.json (status "disk full")' if saved
                                               else "no summary.json (no room left for it)"))
    if interrupts.pending and status != "interrupted":
        raise KeyboardInterrupt  # asked for while the folder was being completed; it is now
    return RunResult(spec, agent, status, step, metrics, summary)


def _write_config(spec: RunSpec, config_dict: dict[str, Any],
                  resolved: dict[str, Any]) -> None:
    (spec.run_dir / "config.json").write_text(to_json({
        "agent": spec.agent, "env": spec.env, "env_id": spec.env_id,
        "env_options": spec.env_options, "env_imports": list(spec.env_imports),
        "seed": spec.seed,
        "steps": spec.steps, "envs": spec.envs, "vector": spec.vector, "device": spec.device,
        "preset": spec.preset,
        "eval_every": spec.eval_every,
        "eval_episodes": spec.eval_episodes, "eval_seed": EVAL_SEED,
        "reward_threshold": spec.threshold, "config": config_dict,
        # The config's None fields as the agent resolved them (TRACE's delta by action space).
        "resolved": resolved,
        # Where its networks started, when not from scratch (train --init).
        "init": spec.init_record,
        # Another CPU type can train the same seed to another policy: say which ran this.
        "kernels": kernel_record()}, indent=2) + "\n")


def _open_csv(path: Path, header: list[str], keep: int | None) -> Any:
    """A CSV file to append rows to: new with its header, or (a resumed run) cut back to its
    header and first ``keep`` rows, those written before the resume point."""
    if not keep:
        fh = open(path, "w", newline="")
        csv.writer(fh).writerow(header)
        return fh
    with open(path, newline="") as old:
        lines = old.readlines()[:keep + 1]
    fh = open(path, "w", newline="")
    fh.writelines(lines)
    return fh


def _global_rng_state() -> dict[str, Any]:
    import random

    import torch

    state = {"python": capture(random.getstate()), "numpy": capture(np.random.get_state()),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_global_rng_state(state: dict[str, Any]) -> None:
    import random

    import torch

    random.setstate(restore(None, state["python"]))
    np.random.set_state(restore(None, state["numpy"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def check_resumable(spec: RunSpec) -> Path:
    """``spec.run_dir``'s resume.pt; a UsageError saying why the run cannot go on if there is
    none. Its contents are read once, by :func:`train`, which checks them before it writes."""
    path = spec.run_dir / RESUME_FILE
    summary = spec.run_dir / "summary.json"
    if not path.is_file():
        if summary.is_file() and '"finished"' in summary.read_text():
            raise UsageError(f"run {str(spec.run_dir)!r} has finished: nothing to resume")
        raise UsageError(f"run {str(spec.run_dir)!r} has no {RESUME_FILE}: it stopped before "
                         "its first evaluation (start it again) or was made before resume "
                         "existed")
    return path


def _load_resume(spec: RunSpec) -> dict[str, Any]:
    """The run folder's resume.pt, checked; a UsageError saying why a run cannot go on."""
    import torch

    path = check_resumable(spec)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UsageError(f"{str(path)!r} is unreadable: {str(exc).splitlines()[0][:120]}"
                         ) from None
    if not isinstance(payload, dict) or payload.get("format") != RESUME_FORMAT:
        raise UsageError(f"{str(path)!r} is not a safedrl resume file")
    return payload


def _resume_into(spec: RunSpec, resumed: dict[str, Any], env: Any, agent: Agent,
                 obs: np.ndarray) -> np.ndarray:
    """Bring freshly made envs and agent to the resume point; the observations to act on."""
    restore(agent, resumed["agent"])
    restore(env.single_action_space, resumed["action_space"])
    saved_obs = restore(None, resumed["obs"])
    if spec.vector == "native":
        restore(env.unwrapped, resumed["envs"])
        return saved_obs
    records = restore(None, resumed["envs"])
    env.set_attr("pending_replay", list(records))
    replayed = np.stack([np.asarray(o) for o in env.call("replay_pending")])
    if not np.array_equal(replayed, np.asarray(saved_obs)):
        print("safedrl: warning: the resumed envs do not reproduce the saved observations "
              "(the env is not deterministic under replay); the run goes on from here, but "
              "will not match one that never stopped", file=sys.stderr)
    return replayed


class _Interrupts:
    """SIGINT and SIGTERM (a scheduler's or ``timeout``'s stop) raise KeyboardInterrupt once,
    while training; after that, and while the run folder is completed, further ones are only
    noted, so that a second Ctrl-C cannot cut the last checkpoint, summary.json or the plot
    short. Only the main thread may set signal handlers: elsewhere this does nothing."""

    def __init__(self) -> None:
        self.previous: dict[int, Any] = {}
        self.deferring = False
        self.pending = False

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:
        if self.deferring:
            self.pending = True
            return
        self.deferring = True
        raise KeyboardInterrupt

    def finishing(self) -> None:
        self.deferring = True

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous.clear()


def _summary(spec: RunSpec, status: str, steps_done: int, metrics: list[dict[str, float]],
             wall: float, stop_reason: str | None = None) -> dict[str, Any]:
    steps = [m["step"] for m in metrics]
    returns = [m["return_mean"] for m in metrics]
    return {
        "status": status, "stop_reason": stop_reason, "agent": spec.agent, "env": spec.env,
        "seed": spec.seed,
        "steps_done": steps_done, "steps_budget": spec.steps, "wall_s": round(wall, 3),
        "reward_threshold": spec.threshold,
        "interactions_to_convergence": (interactions_to_convergence(steps, returns,
                                                                    spec.threshold)
                                        if spec.threshold is not None else None),
        "final_eval": metrics[-1] if metrics else None,
    }


def _save_summary(spec: RunSpec, summary: dict[str, Any],
                  metrics: list[dict[str, float]]) -> None:
    """summary.json (atomically: readers never see half of it), then the learning curve."""
    from safedrl.comparison.figures import plot_seed_curves
    from safedrl.stats import seed_band

    write_json(spec.run_dir / "summary.json", summary)
    if metrics:  # one seed: the band of a comparison's curves, with nothing to spread
        band = {key: seed_band([metrics], key) for key in ("return_mean", "violation_bound")}
        plot_seed_curves({spec.agent: band}, spec.run_dir / "learning_curve.png",
                         title=f"{spec.agent} on {spec.env} (seed {spec.seed})",
                         threshold=spec.threshold, subtitle="")
