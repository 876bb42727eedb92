"""``safedrl compare``: every decider on the same seeded episodes, agents trained first."""

from __future__ import annotations

import argparse

from safedrl.cli.common import add_env_options, add_training_options, count, env_sets, float_list
from safedrl.errors import UsageError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser(
        "compare", help="train agents and evaluate every decider on the same seeded episodes",
        description="Evaluate controllers, checkpoints and agents (trained here, once per "
        "training seed)\non the same seeded episodes; tabulate return, cost, violations, the "
        "bound on\nP(violation), the verdict at ε, decision times and interactions to "
        "convergence.",
        epilog="example:\n  safedrl compare drone --deciders rule,mpc,td3 --train-steps 50k "
        "--seeds 3 --workers 3 --episodes 100\n\nwrites to --out: compare.csv, compare.md, "
        "compare.json, compare.png (return with its\n95 % CI next to the violation bound), "
        "curves.png (learning curves over seeds)\nand runs/<agent>/seed<s>/ per training run, "
        "with certify.json (its evaluation).\nThe return's CI is a two-level bootstrap over "
        "seeds, then episodes; violations\nk/n are summed over seeds (n = episodes × seeds); the bound is the largest\nof the seeds' own bounds, since the seeds replay the same episodes.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("env", help="env name or alias (`safedrl list` shows them)")
    c.add_argument("--deciders", required=True, metavar="A,B,…",
                   help="comma-separated controllers (rule, mpc, …), agents to train (dqn, "
                   "td3, …) and checkpoints ([AGENT:]PATH.pt)")
    c.add_argument("--episodes", type=count, default=100, metavar="N",
                   help="evaluation episodes per decider and training seed; episode i is reset "
                   "with seed+i for every decider (default 100)")
    c.add_argument("--seed", type=int, default=0,
                   help="first evaluation episode's seed and first training seed (default 0)")
    c.add_argument("--train-steps", type=count, metavar="STEPS",
                   help="budget for each agent to train (e.g. 50k)")
    c.add_argument("--seeds", type=int, default=1, metavar="K",
                   help="training seeds per agent: seed, seed+1, …, seed+K-1 (default 1); "
                   "violations are summed over them, and the bound is the worst seed's")
    add_training_options(c, "--train-steps")
    add_env_options(c)
    c.add_argument("--eval-envs", type=count, metavar="N",
                   help="processes each certification's episodes are spread over (default "
                   "--envs); the episodes and their results are the same")
    c.add_argument("--workers", type=int, default=1, metavar="W",
                   help="processes that train (and certify) the agent × seed runs at once "
                   "(default 1); every run is seeded, so only timings depend on it")
    c.add_argument("--set", dest="sets", action="append", default=[],
                   metavar="[DECIDER.]KEY=VALUE",
                   help="a config field of an agent trained, or an option of a controller "
                   "(mpc.horizon=30); a bare KEY goes to every agent trained, or to every "
                   "controller when none is (repeatable)")
    c.add_argument("--preset", action="append", default=[], metavar="AGENT=NAME",
                   help="start an agent's config from one of its presets (repeatable)")
    c.add_argument("--thresholds", type=float_list, metavar="R1,R2",
                   help="returns for interactions to convergence (default the env's "
                   "reward_threshold)")
    c.add_argument("--epsilon", type=float, default=0.05,
                   help="level ε of the safety verdict: safe when P(violation) ≤ ε at 95 %% "
                   "confidence (default 0.05)")
    c.add_argument("--eval-every", type=count, metavar="STEPS",
                   help="env steps between the agents' training evaluations (default "
                   "budget/20)")
    c.add_argument("--eval-episodes", type=count, default=10, metavar="N",
                   help="episodes per training evaluation (highway-env is slow: lower it)")
    c.add_argument("--out", help="folder for the comparison (default runs/<env>/compare/<id>)")
    c.add_argument("--json", action="store_true", help="one JSON object per decider on stdout")
    c.add_argument("--quiet", action="store_true", help="no progress on stderr")
    c.set_defaults(func=cmd_compare)


def cmd_compare(args: argparse.Namespace) -> int:
    from safedrl.app.comparisons import compare, split_options
    from safedrl.app.deciders import decider_kind
    from safedrl.comparison.tables import print_comparison
    from safedrl.config import parse_set_args
    from safedrl.json_io import to_json

    tokens = [t.strip() for t in args.deciders.split(",") if t.strip()]
    presets: dict[str, str] = {}
    for item in args.preset:
        agent, sep, name = item.partition("=")
        if not sep:
            raise UsageError(f"--preset {item!r}: expected AGENT=NAME")
        presets[agent] = name
    kinds = {t: decider_kind(t)[0] for t in tokens}
    options = split_options(parse_set_args(args.sets),
                            [t for t in tokens if kinds[t] == "agent"],
                            [t for t in tokens if kinds[t] == "controller"])
    result = compare(args.env, tokens, episodes=args.episodes, seed=args.seed,
                     train_steps=args.train_steps, seeds=args.seeds, workers=args.workers,
                     envs=args.envs, eval_envs=args.eval_envs, device=args.device,
                     vector=args.vector, env_options=env_sets(args.env_sets),
                     imports=args.imports,
                     options=options, presets=presets, thresholds=args.thresholds or None,
                     epsilon=args.epsilon, eval_every=args.eval_every,
                     eval_episodes=args.eval_episodes, out=args.out, progress=not args.quiet)
    if args.json:
        for row in result.rows:
            print(to_json(row))
    else:
        print_comparison(result.rows, title=result.title)
        for note in result.notes:
            print(note)
        print(f"saved: {result.out}/{', '.join(result.saved)}")
    return 0
