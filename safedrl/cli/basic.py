"""The everyday commands: list what exists, train an agent, evaluate a decider."""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
from typing import Any

from safedrl.cli.common import add_env_options, add_training_options, count, env_sets, overrides


def add_parsers(sub: argparse._SubParsersAction) -> None:
    lst = sub.add_parser("list", help="envs, agents, controllers and studies")
    lst.add_argument("--env", help="list this env's options (for --env-set) with their "
                     "defaults instead")
    lst.add_argument("--import", dest="imports", action="append", default=[],
                     metavar="MODULE", help="import MODULE first (with --env)")
    lst.set_defaults(func=cmd_list)

    t = sub.add_parser("train", help="train an agent on an env")
    t.add_argument("agent", nargs="?")
    t.add_argument("env", nargs="?", help="an alias (see `safedrl list`) or any gymnasium id")
    t.add_argument("--steps", type=count, help="env steps budget (required)")
    t.add_argument("--resume", metavar="RUN_DIR",
                   help="go on with an interrupted run (Ctrl-C, SIGTERM, kill -9) from its last "
                   "evaluation to its budget, with the settings its config.json recorded")
    t.add_argument("--init", metavar="CHECKPOINT",
                   help="start from this checkpoint's networks (and normalisation statistics) "
                   "instead of from scratch, e.g. a policy trained on an easier setting of the "
                   "env; optimizers and counters start fresh, and the budget is this run's own")
    t.add_argument("--seed", type=int, default=0)
    add_training_options(t, "--steps")
    add_env_options(t)
    t.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override an agent config field (repeatable)")
    t.add_argument("--preset", help="a named preset of the agent's config, applied before --set")
    t.add_argument("--out", help="run folder (default runs/<env>/<agent>/<run-id>)")
    t.add_argument("--eval-every", type=count, help="env steps between evaluations "
                   "(default budget/20)")
    t.add_argument("--eval-episodes", type=count, default=10)
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--no-tensorboard", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("eval", help="evaluate a controller or a checkpoint")
    e.add_argument("decider", help="a controller name (`rule` is the env's own) or a "
                   "checkpoint path, optionally as AGENT:PATH")
    e.add_argument("env")
    e.add_argument("--episodes", type=count, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--epsilon", type=float, default=0.05, help="safety level ε")
    e.add_argument("--envs", type=count, default=1, metavar="N",
                   help="processes the episodes are spread over, each with its own env and "
                   "decider (default 1); the episodes and their results are the same")
    e.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="an option of the controller, e.g. horizon=30 solver=ipopt for mpc "
                   "(repeatable)")
    add_env_options(e)
    e.add_argument("--video", metavar="DIR", help="record the episodes as MP4 files in DIR "
                   "(new or empty), one per episode; needs the video extra")
    e.add_argument("--video-episodes", type=count, metavar="K",
                   help="with --video: record only the first K episodes")
    e.add_argument("--json", action="store_true", help="one JSON object on stdout")
    e.set_defaults(func=cmd_eval)


def cmd_list(args: argparse.Namespace) -> int:
    import gymnasium as gym

    if args.env:
        from envs import resolve_env_id
        from envs.options import describe_options

        env_id = resolve_env_id(args.env, args.imports)
        print(f"options of {args.env} ({env_id}) for --env-set, with their defaults:")
        for line in describe_options(env_id).splitlines():
            print(f"  {line}")
        return 0

    from controllers import CONTROLLERS, controller_options
    from envs import ENVS
    from safedrl.agents import AGENTS
    from studies import STUDIES

    print("envs (alias → gymnasium id, reward threshold):")
    alias_w = max(map(len, ENVS))
    id_w = max(len(env_id) for env_id, _, _ in ENVS.values())
    for alias, (env_id, _, _) in ENVS.items():
        print(f"  {alias:<{alias_w}} {env_id:<{id_w}} {gym.spec(env_id).reward_threshold}")
    print("  … or any registered gymnasium id, MODULE:ID for one a package registers on "
          "import (or --import MODULE); `safedrl list --env ENV` lists an env's options")
    print("agents:")
    for name, cls in AGENTS.items():
        presets = f"  presets: {', '.join(cls.presets)}" if cls.presets else ""
        doc = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
        print(f"  {name:<14} {doc}{presets}")
    print("controllers (kind; envs; options for --set, with their defaults):")
    for name, cls in CONTROLLERS.items():
        print(f"  {name:<14} {cls.kind}; {', '.join(cls.envs)}")
        options = controller_options(name, cls.envs[0])
        if options:
            print(textwrap.fill(", ".join(f"{k}={v}" for k, v in options.items()), 96,
                                initial_indent=" " * 17, subsequent_indent=" " * 17))
    print("  rule, mpc and planner name an env's own controller of that kind; value-iteration "
          "and policy-iteration its planner with that method")
    print("studies:")
    import tomllib

    name_w = max(map(len, STUDIES), default=14)
    for name, path in STUDIES.items():
        study = tomllib.loads(path.read_text()).get("study", {})
        what = study.get("description") or f"{study.get('agent')} on {study.get('env')}"
        print(f"  {name:<{name_w}} {what}  ({path.name})")
    if not STUDIES:
        print("  (none yet)")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from safedrl.app import prepare_run, train
    from safedrl.app.bind import prepare_resume
    from safedrl.errors import UsageError

    if args.resume:
        # Anything but the defaults would be ignored: refused instead.
        given = [flag for flag, value in (
            ("AGENT", args.agent), ("ENV", args.env), ("--steps", args.steps),
            ("--set", args.sets), ("--env-set", args.env_sets), ("--import", args.imports),
            ("--preset", args.preset), ("--out", args.out), ("--seed", args.seed != 0),
            ("--init", args.init),
            ("--envs", args.envs != 1), ("--vector", args.vector != "auto"),
            ("--device", args.device != "cpu"), ("--eval-every", args.eval_every),
            ("--eval-episodes", args.eval_episodes != 10)) if value]
        if given:
            raise UsageError(f"--resume takes the run's own settings from its config.json; "
                             f"drop {', '.join(given)}")
        spec = prepare_resume(args.resume, progress=not args.quiet,
                              tensorboard=not args.no_tensorboard)
        return _report(train(spec), spec)
    if args.agent is None or args.env is None or args.steps is None:
        raise UsageError("train needs AGENT, ENV and --steps (or --resume RUN_DIR)")
    spec = prepare_run(args.agent, args.env, args.steps, args.seed, overrides(args.sets),
                       args.preset, args.out, eval_every=args.eval_every,
                       eval_episodes=args.eval_episodes, progress=not args.quiet,
                       tensorboard=not args.no_tensorboard, envs=args.envs,
                       device=args.device, vector=args.vector,
                       env_options=env_sets(args.env_sets), imports=args.imports,
                       init=args.init)
    return _report(train(spec), spec)


def _report(result: Any, spec: Any) -> int:
    final = result.summary["final_eval"] or {}
    conv = result.summary["interactions_to_convergence"]
    if result.summary.get("stop_reason"):
        print(f"stopped early: {result.summary['stop_reason']}")
    print(f"{result.status}: {result.steps_done:,} steps in {result.summary['wall_s']:.1f} s; "
          f"final eval return {final.get('return_mean', math.nan):.1f}, cost "
          f"{final.get('cost_mean', math.nan):.2f}, P(violation) ≤ "
          f"{final.get('violation_bound', math.nan):.3f}; interactions to convergence "
          + (f"({spec.threshold}): {conv if conv is not None else 'not reached'}"
             if spec.threshold is not None else "(the env has no reward threshold): -"))
    if result.status == "interrupted" and (spec.run_dir / "resume.pt").is_file():
        print(f"resume it with: safedrl train --resume {spec.run_dir}")
    if getattr(spec.config, "constraint", "chance") == "expected_cost":
        print(f"expected-cost constraint: mean episode cost {final.get('cost_mean', math.nan):.2f}"
              f", upper 95 % bound {final.get('cost_bound', math.nan):.2f} against cost_limit "
              f"{spec.config.cost_limit:g}")
    print(f"run folder: {spec.run_dir}")
    return {"interrupted": 130, "diverged": 1}.get(result.status, 0)


def cmd_eval(args: argparse.Namespace) -> int:
    from safedrl.app.evaluate import evaluate_decider
    from safedrl.comparison.tables import print_eval_table
    from safedrl.json_io import to_json
    from safedrl.training import check_epsilon

    check_epsilon(args.epsilon)
    result = evaluate_decider(args.decider, args.env, args.episodes, args.seed,
                              overrides(args.sets), args.envs, env_options=env_sets(args.env_sets),
                              imports=args.imports, video=args.video,
                              video_episodes=args.video_episodes)
    summary = result.summary(args.epsilon)
    if args.json:
        print(to_json(summary))
    else:
        print_eval_table([summary], title=f"{args.decider} on {args.env}, {args.episodes} episodes "
                    f"from seed {args.seed}")
    return 0
