"""``safedrl compare``: every decider on the same seeded episodes, agents trained first."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from safedrl.cli.common import (
    check_epsilon,
    check_seed,
    count,
    decider_kind,
    deployed_env,
    float_list,
    load_decider,
    split_sets,
)
from safedrl.errors import UsageError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("compare", help="train agents and evaluate every decider on the same "
                       "seeded episodes")
    c.add_argument("env")
    c.add_argument("--deciders", required=True,
                   help="comma-separated controllers, agents to train, or checkpoints")
    c.add_argument("--episodes", type=count, default=100)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--train-steps", type=count, help="budget for each agent to train")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="[AGENT.]KEY=VALUE",
                   help="override a config field of the agents trained (repeatable)")
    c.add_argument("--preset", action="append", default=[], metavar="AGENT=NAME")
    c.add_argument("--thresholds", type=float_list,
                   help="returns for interactions to convergence (default the env's "
                   "reward_threshold)")
    c.add_argument("--epsilon", type=float, default=0.05)
    c.add_argument("--eval-every", type=count, help="env steps between the agents' training "
                   "evaluations (default budget/20)")
    c.add_argument("--eval-episodes", type=count, default=10,
                   help="episodes per training evaluation (highway-env is slow: lower it)")
    c.add_argument("--out", help="folder for the comparison (default runs/<env>/compare/<id>)")
    c.add_argument("--json", action="store_true", help="one JSON object per decider on stdout")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_compare)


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
    check_seed(args.seed)
    check_epsilon(args.epsilon)
    env_id = resolve_env_id(args.env)
    kinds = {t: decider_kind(t) for t in tokens}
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
    sets = split_sets(args.sets, to_train)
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
    deciders = {t: load_decider(t, args.env, env) for t in tokens if t not in to_train}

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
        result = evaluate(decider, deployed_env(env, decider, args.env), args.episodes,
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


