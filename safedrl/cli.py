"""The ``safedrl`` command line: list, train, eval, compare.

This module is the one leaf of the core allowed to import ``envs`` and ``controllers``; nothing
imports it. Bad input ends with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, NoReturn

from safedrl.errors import UsageError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"safedrl: error: {message} (see `{self.prog} --help`)\n")
        raise SystemExit(2)


def _count(text: str) -> int:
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


def _float_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}"
                                         ) from None


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="safedrl", description="Safe deep RL: train agents, evaluate deciders, "
                "compare them with controllers on the same seeded episodes.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    sub.add_parser("list", help="envs, agents, controllers and studies")

    t = sub.add_parser("train", help="train an agent on an env")
    t.add_argument("agent")
    t.add_argument("env", help="an alias (see `safedrl list`) or any gymnasium id")
    t.add_argument("--steps", type=_count, required=True, help="env steps budget")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override an agent config field (repeatable)")
    t.add_argument("--preset", help="a named preset of the agent's config, applied before --set")
    t.add_argument("--out", help="run folder (default runs/<env>/<agent>/<run-id>)")
    t.add_argument("--eval-every", type=_count, help="env steps between evaluations "
                   "(default budget/20)")
    t.add_argument("--eval-episodes", type=_count, default=10)
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--no-tensorboard", action="store_true")

    e = sub.add_parser("eval", help="evaluate a controller or a checkpoint")
    e.add_argument("decider", help="a controller name (`rule` is the env's own) or a "
                   "checkpoint path, optionally as AGENT:PATH")
    e.add_argument("env")
    e.add_argument("--episodes", type=_count, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--epsilon", type=float, default=0.05, help="safety level ε")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")

    c = sub.add_parser("compare", help="train agents and evaluate every decider on the same "
                       "seeded episodes")
    c.add_argument("env")
    c.add_argument("--deciders", required=True,
                   help="comma-separated controllers, agents to train, or checkpoints")
    c.add_argument("--episodes", type=_count, default=100)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--train-steps", type=_count, help="budget for each agent to train")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="[AGENT.]KEY=VALUE",
                   help="override a config field of the agents trained (repeatable)")
    c.add_argument("--preset", action="append", default=[], metavar="AGENT=NAME")
    c.add_argument("--thresholds", type=_float_list,
                   help="returns for interactions to convergence (default the env's "
                   "reward_threshold)")
    c.add_argument("--epsilon", type=float, default=0.05)
    c.add_argument("--eval-every", type=_count, help="env steps between the agents' training "
                   "evaluations (default budget/20)")
    c.add_argument("--eval-episodes", type=_count, default=10,
                   help="episodes per training evaluation (highway-env is slow: lower it)")
    c.add_argument("--out", help="folder for the comparison (default runs/<env>/compare/<id>)")
    c.add_argument("--json", action="store_true", help="one JSON object per decider on stdout")
    c.add_argument("--quiet", action="store_true")

    s = sub.add_parser("study", help="run (or resume) an Optuna study from studies/*.toml")
    s.add_argument("name", help="a study name (see `safedrl list`) or a path to a TOML file")
    s.add_argument("--agent")
    s.add_argument("--env")
    s.add_argument("--steps", type=_count)
    s.add_argument("--seeds", type=_count, help="training seeds per trial")
    s.add_argument("--trials", type=_count)
    s.add_argument("--storage", help="Optuna storage URL (default sqlite:///safedrl-studies.db "
                   "in the working folder; any RDB URL, or a journal file *.log)")
    s.add_argument("--quiet", action="store_true")
    return p


# -- commands ------------------------------------------------------------------------------

def cmd_list(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from controllers import CONTROLLERS
    from envs import ENVS
    from safedrl.agents import AGENTS
    from studies import STUDIES

    print("envs (alias → gymnasium id, reward threshold):")
    alias_w = max(map(len, ENVS))
    id_w = max(len(env_id) for env_id, _, _ in ENVS.values())
    for alias, (env_id, _, _) in ENVS.items():
        print(f"  {alias:<{alias_w}} {env_id:<{id_w}} {gym.spec(env_id).reward_threshold}")
    print("  … or any registered gymnasium id")
    print("agents:")
    for name, cls in AGENTS.items():
        presets = f"  presets: {', '.join(cls.presets)}" if cls.presets else ""
        doc = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
        print(f"  {name:<14} {doc}{presets}")
    print("controllers (kind; envs):")
    for name, cls in CONTROLLERS.items():
        print(f"  {name:<14} {cls.kind}; {', '.join(cls.envs)}")
    print("studies:")
    for name, path in STUDIES.items():
        print(f"  {name:<14} {path}")
    if not STUDIES:
        print("  (none yet)")
    return 0


def _overrides(sets: list[str]) -> dict[str, str]:
    from safedrl.config import parse_set_args

    return parse_set_args(sets)


def cmd_train(args: argparse.Namespace) -> int:
    from controllers import make_controller
    from envs import make_env
    from safedrl.training import prepare_run, train

    spec = prepare_run(args.agent, args.env, args.steps, args.seed, _overrides(args.sets),
                       args.preset, args.out, eval_every=args.eval_every,
                       eval_episodes=args.eval_episodes, progress=not args.quiet,
                       tensorboard=not args.no_tensorboard, env_maker=make_env,
                       backup_maker=make_controller)
    result = train(spec)
    final = result.summary["final_eval"] or {}
    conv = result.summary["interactions_to_convergence"]
    print(f"{result.status}: {result.steps_done:,} steps in {result.summary['wall_s']:.1f} s; "
          f"final eval return {final.get('return_mean', math.nan):.1f}, cost "
          f"{final.get('cost_mean', math.nan):.2f}, P(violation) ≤ "
          f"{final.get('violation_bound', math.nan):.3f}; interactions to convergence "
          f"({spec.threshold}): {conv if conv is not None else 'not reached'}")
    print(f"run folder: {spec.run_dir}")
    return 130 if result.status == "interrupted" else 0


def _decider_kind(token: str) -> tuple[str, str | None, str | None]:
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


def _load_decider(token: str, env_name: str, env) -> tuple[Any, dict[str, Any]]:
    """A ready decider for ``token`` (a controller or checkpoint) and its report extras."""
    from controllers import make_controller
    from envs import resolve_env_id
    from safedrl.checkpoint import load_agent

    kind, agent_name, path = _decider_kind(token)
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


def _deployed_env(env, decider, env_name: str):
    """The env as the decider is deployed on it: behind its shield if its config has one."""
    from controllers import make_controller
    from envs import resolve_env_id
    from safedrl.shield import deploy

    return deploy(env, getattr(decider, "config", None), resolve_env_id(env_name),
                  make_controller)


def cmd_eval(args: argparse.Namespace) -> int:
    from envs import make_env
    from safedrl.evaluation import evaluate
    from safedrl.reports import print_table
    from safedrl.seeding import seed_everything, single_thread_torch

    if args.episodes <= 0:
        raise UsageError(f"--episodes must be positive, got {args.episodes}")
    _check_seed(args.seed)
    _check_epsilon(args.epsilon)
    single_thread_torch()
    seed_everything(args.seed)
    env = make_env(args.env)
    decider, extra = _load_decider(args.decider, args.env, env)
    env = _deployed_env(env, decider, args.env)
    result = evaluate(decider, env, args.episodes, args.seed, args.decider, args.env)
    result.extra.update(extra)
    summary = result.summary(args.epsilon)
    if args.json:
        print(json.dumps(summary))
    else:
        print_table([summary], title=f"{args.decider} on {args.env}, {args.episodes} episodes "
                    f"from seed {args.seed}")
    return 0


def _check_seed(seed: int) -> None:
    if seed < 0:
        raise UsageError(f"--seed must be >= 0, got {seed}")


def _check_epsilon(epsilon: float) -> None:
    if not 0.0 < epsilon < 1.0:
        raise UsageError(f"--epsilon must lie in (0, 1), got {epsilon}")


def _split_sets(sets: list[str], agents: list[str]) -> dict[str, dict[str, str]]:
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


def cmd_compare(args: argparse.Namespace) -> int:
    from controllers import make_controller
    from envs import alias_of, make_env, resolve_env_id
    from safedrl.evaluation import evaluate
    from safedrl.metrics import interactions_to_convergence, read_metrics
    from safedrl.reports import markdown_table, plot_learning_curves, print_table, write_csv
    from safedrl.seeding import seed_everything, single_thread_torch
    from safedrl.training import build_config, prepare_run, train

    tokens = [t.strip() for t in args.deciders.split(",") if t.strip()]
    if not tokens:
        raise UsageError("--deciders is empty; give e.g. rule,dqn")
    if len(set(tokens)) != len(tokens):
        raise UsageError(f"--deciders names a decider twice: {args.deciders}")
    if args.episodes <= 0:
        raise UsageError(f"--episodes must be positive, got {args.episodes}")
    _check_seed(args.seed)
    _check_epsilon(args.epsilon)
    env_id = resolve_env_id(args.env)
    kinds = {t: _decider_kind(t) for t in tokens}
    to_train = [t for t in tokens if kinds[t][0] == "agent"]
    if to_train and (args.train_steps is None or args.train_steps <= 0):
        raise UsageError(f"--train-steps must be a positive budget to train "
                         f"{', '.join(to_train)}")
    presets: dict[str, str] = {}
    for item in args.preset:
        agent, sep, name = item.partition("=")
        if not sep or agent not in to_train:
            raise UsageError(f"--preset {item!r}: expected AGENT=NAME with AGENT one of "
                             f"{', '.join(to_train) or '(no agent trained)'}")
        presets[agent] = name
    sets = _split_sets(args.sets, to_train)
    for agent in to_train:
        build_config(agent, sets[agent], presets.get(agent))  # fail before any work
    out = Path(args.out) if args.out else (Path("runs") / alias_of(env_id) / "compare"
                                           / time.strftime("%Y%m%d-%H%M%S"))
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"comparison folder {str(out)!r} already exists and is not empty; "
                         "choose another --out")
    specs = {a: prepare_run(a, args.env, args.train_steps, args.seed, sets[a], presets.get(a),
                            out / "runs" / a, eval_every=args.eval_every,
                            eval_episodes=args.eval_episodes, progress=not args.quiet,
                            env_maker=make_env, backup_maker=make_controller)
             for a in to_train}
    env = make_env(args.env)
    deciders = {t: _load_decider(t, args.env, env) for t in tokens if t not in to_train}

    single_thread_torch()
    curves: dict[str, list[dict[str, float]]] = {}
    for agent, spec in specs.items():
        result = train(spec)
        if result.status != "finished":
            raise KeyboardInterrupt
        deciders[agent] = (result.agent, {"kind": "agent", "agent": agent,
                                          "train_steps": result.steps_done,
                                          "run_dir": str(spec.run_dir)})
        curves[agent] = result.metrics
    for token, (_, extra) in deciders.items():
        if "checkpoint" in extra:
            metrics = Path(extra["checkpoint"]).parent / "metrics.csv"
            if metrics.is_file():
                curves[token] = read_metrics(metrics)

    threshold = env.spec.reward_threshold if env.spec else None
    thresholds = args.thresholds or ([threshold] if threshold is not None else [])
    summaries = []
    for token in tokens:
        decider, extra = deciders[token]
        seed_everything(args.seed)
        result = evaluate(decider, _deployed_env(env, decider, args.env), args.episodes,
                          args.seed, token, args.env)
        result.extra.update(extra)
        if token in curves:
            steps = [r["step"] for r in curves[token]]
            rets = [r["return_mean"] for r in curves[token]]
            result.extra["interactions"] = {f"{th:g}": interactions_to_convergence(
                steps, rets, th) for th in thresholds}
        summaries.append(result.summary(args.epsilon))

    out.mkdir(parents=True, exist_ok=True)
    write_csv(summaries, out / "compare.csv")
    title = (f"{args.env}: {args.episodes} episodes from seed {args.seed}"
             + (f", agents trained {args.train_steps:,} steps" if to_train else ""))
    (out / "compare.md").write_text(f"# {title}\n\n" + markdown_table(summaries))
    (out / "compare.json").write_text(json.dumps(summaries, indent=2) + "\n")
    levels = {s["decider"]: s["return_mean"] for s in summaries if s.get("kind") == "controller"}
    if curves:
        bounds = {s["decider"]: s["violation_bound"] for s in summaries
                  if s.get("kind") == "controller"}
        plot_learning_curves(curves, out / "compare.png", title=title,
                             threshold=threshold, levels=levels, bound_levels=bounds)
    if args.json:
        for s in summaries:
            print(json.dumps(s))
    else:
        print_table(summaries, title=title)
        print(f"saved: {out}/compare.csv, compare.md, compare.json"
              + (", compare.png" if curves else ""))
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    from studies import STUDIES
    from studies.definition import load_study
    from studies.runner import (
        DEFAULT_STORAGE,
        best_safe_trial,
        open_storage,
        run_study,
        study_name,
        trial_rows,
    )

    path = STUDIES.get(args.name) or Path(args.name)
    if args.name not in STUDIES and not path.is_file():
        raise UsageError(f"unknown study {args.name!r}; allowed: {', '.join(STUDIES)}, or a "
                         "path to a study TOML file")
    defn = load_study(path, {"agent": args.agent, "env": args.env, "steps": args.steps,
                             "seeds": args.seeds, "trials": args.trials})
    from envs import resolve_env_id

    resolve_env_id(defn.env)
    url = args.storage or DEFAULT_STORAGE
    storage = open_storage(url)  # unreachable storage: fail before anything runs
    print(f"study {study_name(defn)}: {defn.n_trials} trials × {defn.seeds} seed(s) × "
          f"{defn.steps:,} steps, storage {url}", file=sys.stderr)
    start = time.perf_counter()
    study = run_study(defn, storage, progress=not args.quiet)
    rows = trial_rows(study)
    from rich.table import Table

    from safedrl.reports import terminal

    table = Table(title=f"{study_name(defn)} ({time.perf_counter() - start:.0f} s this run)")
    for col in (rows[0] if rows else {"trial": 0}):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(*[f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()])
    terminal().print(table)
    best = best_safe_trial(study)
    if best is None:
        print(f"no trial is safe at ε = {defn.epsilon} (violation bound ≤ ε); see the cost "
              "column")
    else:
        print(f"best safe trial: #{best.number} {best.params} return {best.value:.1f}, "
              f"P(violation) ≤ {best.user_attrs['violation_bound']:.3f}")
    return 0


COMMANDS = {"list": cmd_list, "train": cmd_train, "eval": cmd_eval, "compare": cmd_compare,
            "study": cmd_study}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except UsageError as exc:
        sys.stderr.write(f"safedrl: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("safedrl: interrupted; what was written is kept\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
