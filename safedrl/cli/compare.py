"""``safedrl compare``: every decider on the same seeded episodes, agents trained first."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from safedrl.cli.common import (
    check_episodes,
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

MAX_SEEDS = 1_000  # training seeds per agent: more is a typo, and a job list that never ends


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
    c.add_argument("--workers", type=int, default=1, metavar="W",
                   help="processes that train (and certify) the agent × seed runs at once "
                   "(default 1); every run is seeded, so only timings depend on it")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="[AGENT.]KEY=VALUE",
                   help="override a config field of the agents trained (repeatable)")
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
    from controllers import make_controller
    from envs import alias_of, make_env, resolve_env_id
    from safedrl.comparison import TrainJob, evaluate_fixed, pool, run_training
    from safedrl.metrics import read_metrics
    from safedrl.reports import (
        comparison_markdown,
        plot_comparison,
        plot_seed_curves,
        print_comparison,
        to_json,
        write_comparison_csv,
    )
    from safedrl.seeding import single_thread_torch
    from safedrl.stats import seed_band
    from safedrl.training import MAX_STEPS, build_config, check_out_folder, prepare_run

    tokens = [t.strip() for t in args.deciders.split(",") if t.strip()]
    if not tokens:
        raise UsageError("--deciders is empty; give e.g. rule,dqn")
    if len(set(tokens)) != len(tokens):
        raise UsageError(f"--deciders names a decider twice: {args.deciders}")
    check_episodes(args.episodes)
    if not 1 <= args.seeds <= MAX_SEEDS:
        raise UsageError(f"--seeds must be a number of training seeds in [1, {MAX_SEEDS}], "
                         f"got {args.seeds}")
    if args.workers < 1:
        raise UsageError(f"--workers must be a number of processes >= 1, got {args.workers}")
    check_seed(args.seed)
    check_seed(args.seed + args.seeds - 1, "--seed + --seeds - 1 (the last training seed)")
    check_epsilon(args.epsilon)
    env_id = resolve_env_id(args.env)
    kinds = {t: decider_kind(t) for t in tokens}
    to_train = [t for t in tokens if kinds[t][0] == "agent"]
    if to_train and (args.train_steps is None or args.train_steps <= 0):
        raise UsageError(f"--train-steps must be a positive budget to train "
                         f"{', '.join(to_train)}")
    if to_train and args.train_steps > MAX_STEPS:
        raise UsageError(f"--train-steps must be at most {MAX_STEPS:,} env steps, got "
                         f"{args.train_steps:.3g}")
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
    check_out_folder(out, "comparison folder")
    train_seeds = [args.seed + i for i in range(args.seeds)]
    parallel = args.workers > 1 and len(to_train) * len(train_seeds) > 1
    jobs: list[TrainJob] = []
    for a in to_train:
        # One check per agent; the other seeds differ only in seed and folder.
        spec = prepare_run(a, args.env, args.train_steps, args.seed, sets[a], presets.get(a),
                           out / "runs" / a / f"seed{args.seed}", eval_every=args.eval_every,
                           eval_episodes=args.eval_episodes,
                           progress=not args.quiet and not parallel,
                           env_maker=make_env, backup_maker=make_controller)
        jobs += [TrainJob(a, replace(spec, seed=s, run_dir=out / "runs" / a / f"seed{s}"),
                          args.episodes, args.seed, args.epsilon) for s in train_seeds]
    env = make_env(args.env)
    # Built now so that a bad controller or checkpoint fails before any training.
    fixed = {t: load_decider(t, args.env, env) for t in tokens if t not in to_train}

    if args.seeds > 1 and not to_train:
        print(f"safedrl: warning: --seeds {args.seeds} is for agents trained here, and "
              "none is: each decider is evaluated once", file=sys.stderr)
    if jobs and not args.quiet:
        procs = min(args.workers, len(jobs))
        sys.stderr.write(f"training {', '.join(to_train)} × {_plural(len(train_seeds), 'seed')}"
                         f" ({args.train_steps:,} steps each): {_plural(len(jobs), 'run')} in "
                         f"{_plural(procs, 'process', 'processes')}\n")

    def on_done(outcome, done: int, total: int) -> None:
        if outcome.result is None:  # shown even with --quiet: the table leaves this seed out
            sys.stderr.write(f"safedrl: warning: {outcome.token} seed {outcome.train_seed} "
                             f"{outcome.info['status']} ({outcome.info.get('stop_reason')}); "
                             "the comparison leaves it out\n")
            return
        if args.quiet:
            return
        r = outcome.result
        k = sum(ep.violated for ep in r.episodes)
        mean = sum(r.returns) / len(r.returns)
        sys.stderr.write(f"[{done}/{total}] {outcome.token} seed {outcome.train_seed} done: "
                         f"{outcome.info['train_steps']:,} steps, {outcome.info['wall_s']:.1f} "
                         f"s; {len(r.episodes)} episodes: return {mean:.1f}, violations "
                         f"{k}/{len(r.episodes)}\n")

    single_thread_torch()
    trained = run_training(jobs, args.workers, on_done)
    outcomes = {t: [o for o in trained if o.token == t] for t in to_train}
    # Controllers run here, after the training, so that their decision times (and an MPC's
    # deadline) are not measured against our own training processes.
    for token, (decider, extra) in fixed.items():
        outcome = evaluate_fixed(token, decider, deployed_env(env, decider, args.env),
                                 args.episodes, args.seed, args.env, extra)
        if "checkpoint" in extra:
            metrics = Path(extra["checkpoint"]).parent / "metrics.csv"
            if metrics.is_file():
                outcome.curve = read_metrics(metrics)
        outcomes[token] = [outcome]

    threshold = env.spec.reward_threshold if env.spec else None
    thresholds = args.thresholds or ([threshold] if threshold is not None else [])
    summaries = []
    for t in tokens:
        if all(o.result is None for o in outcomes[t]):
            sys.stderr.write(f"safedrl: warning: {t}: no training seed finished; it is left "
                             "out of the comparison (see its run folders)\n")
            continue
        summaries.append(pool(outcomes[t], args.epsilon, thresholds))

    out.mkdir(parents=True, exist_ok=True)
    title = _title(args, to_train, train_seeds)
    write_comparison_csv(summaries, out / "compare.csv")
    notes = _notes(args, parallel)
    (out / "compare.md").write_text(f"# {title}\n\n" + comparison_markdown(summaries)
                                    + "".join(f"\n{n}\n" for n in notes))
    (out / "compare.json").write_text(to_json(summaries, indent=2) + "\n")
    plot_comparison(summaries, out / "compare.png", title=title)
    saved = ["compare.csv", "compare.md", "compare.json", "compare.png"]
    # The band is over the seeds that finished: one that diverged would cut it short.
    curves = {t: [o.curve for o in outcomes[t] if o.curve and o.result is not None]
              for t in tokens}
    curves = {t: cs for t, cs in curves.items() if cs}
    if curves:
        bands = {t: {key: seed_band(cs, key) for key in ("return_mean", "violation_bound")}
                 for t, cs in curves.items()}
        controllers = [s for s in summaries if s.get("kind") == "controller"]
        plot_seed_curves(bands, out / "curves.png", title=title,
                         threshold=thresholds[0] if thresholds else None,
                         levels={s["decider"]: s["return_mean"] for s in controllers},
                         bound_levels={s["decider"]: s["violation_bound"] for s in controllers},
                         epsilon=args.epsilon)
        saved.append("curves.png")
    if args.json:
        for s in summaries:
            print(to_json(s))
    else:
        print_comparison(summaries, title=title)
        for n in notes:
            print(n)
        print(f"saved: {out}/{', '.join(saved)}")
    return 0


def _title(args: argparse.Namespace, to_train: list[str], train_seeds: list[int]) -> str:
    title = f"{args.env}: {args.episodes} episodes from seed {args.seed}"
    if to_train:
        seeds = (f"seed {train_seeds[0]}" if len(train_seeds) == 1
                 else f"{len(train_seeds)} seeds {train_seeds[0]}–{train_seeds[-1]}")
        title += f"; agents trained {args.train_steps:,} steps, {seeds}"
    return title


def _notes(args: argparse.Namespace, parallel: bool) -> list[str]:
    notes = ["The violation bound of an agent is the largest of its seeds' bounds: the seeds "
             "replay the same episodes, so their pooled k/n would overstate what was shown."]
    if parallel:
        notes.append(f"Agents were evaluated inside {args.workers} parallel training processes: "
                     "their decision times were measured on a shared CPU (p99 above all).")
    return notes


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else many or one + 's'}"
