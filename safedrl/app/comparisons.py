"""``safedrl compare`` as a function: every decider on the same seeded episodes, the agents
trained here first (once per training seed), the table, its files and figures written.

From a script::

    from safedrl.app import compare
    result = compare("cartpole", ["rule", "ppo"], train_steps=20_000, seeds=3, episodes=100)
    for row in result.rows:
        print(row["decider"], row["return_mean"], row["verdict"])
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from envs import alias_of, resolve_env_id
from safedrl.app.bind import env_maker, prepare_run
from safedrl.app.deciders import (
    DeciderOnItsEnv,
    decider_kind,
    deployed_env,
    load_decider,
    trained_env_setup,
)
from safedrl.comparison import (
    SeedOutcome,
    TrainJob,
    comparison_row,
    evaluate_fixed,
    run_training,
)
from safedrl.comparison.figures import plot_comparison, plot_seed_curves
from safedrl.comparison.tables import comparison_markdown, write_comparison_csv
from safedrl.errors import UsageError
from safedrl.json_io import write_json
from safedrl.metrics import read_metrics
from safedrl.safety import DEFAULT_EPSILON
from safedrl.seeding import single_thread_torch
from safedrl.stats import seed_band
from safedrl.training import (
    MAX_SEEDS,
    MAX_STEPS,
    build_config,
    check_envs,
    check_episodes,
    check_epsilon,
    check_out_folder,
    check_seed,
    check_workers,
)
from safedrl.vector import MAX_SUBPROCESSES

Log = Callable[[str], None]


def _stderr(line: str) -> None:
    sys.stderr.write(line + "\n")


@dataclass
class Comparison:
    """What :func:`compare` measured and wrote."""

    title: str
    rows: list[dict[str, Any]]  # one per decider that has an evaluation, as in compare.json
    notes: list[str]
    out: Path
    saved: list[str] = field(default_factory=list)  # file names written in ``out``
    outcomes: dict[str, list[SeedOutcome]] = field(default_factory=dict)


def split_options(sets: Mapping[str, Any], agents: Sequence[str],
                  controllers: Sequence[str] = ()) -> dict[str, dict[str, Any]]:
    """``DECIDER.key`` goes to that decider; a bare ``key`` to every agent trained (to every
    controller when no agent is trained), as ``--set`` does."""
    targets = [*agents, *controllers]
    per: dict[str, dict[str, Any]] = {t: {} for t in targets}
    for key, value in sets.items():
        head, dot, name = key.partition(".")
        if dot and head in per:
            per[head][name] = value
        elif dot:
            raise UsageError(f"--set {key}: {head!r} is not a decider of this command "
                             f"({', '.join(targets) or 'none'})")
        else:
            for t in agents or controllers:
                per[t][key] = value
    return per


def compare(env: str, deciders: Sequence[str], *, episodes: int = 100, seed: int = 0,
            train_steps: int | None = None, seeds: int = 1, workers: int = 1, envs: int = 1,
            eval_envs: int | None = None, device: str = "cpu", vector: str = "auto",
            options: Mapping[str, Mapping[str, Any]] | None = None,
            presets: Mapping[str, str] | None = None,
            thresholds: Sequence[float] | None = None, epsilon: float = DEFAULT_EPSILON,
            eval_every: int | None = None, eval_episodes: int = 10,
            out: str | Path | None = None, progress: bool = True,
            log: Log = _stderr, env_options: Mapping[str, Any] | None = None,
            imports: Sequence[str] = ()) -> Comparison:
    """Train the agents among ``deciders`` (``train_steps`` each, seeds ``seed … seed+seeds-1``,
    in up to ``workers`` processes, each stepping ``envs`` envs), evaluate every decider on
    ``episodes`` episodes (episode i reset with ``seed + i``), and write compare.csv/.md/.json/.png
    and curves.png to ``out``.

    Every certification's episodes are spread over ``eval_envs`` processes (default
    ``envs``), the same episodes either way.
    ``options`` maps a decider to its config fields (an agent's) or options (a controller's);
    ``presets`` an agent to its preset. ``env_options`` (``--env-set``) and ``imports``
    (``--import``) make the one env every decider meets, checkpoints included (whatever options
    they were trained with). Every input is checked before any work: a bad one raises
    :class:`UsageError`. ``log`` receives warnings, and progress when ``progress`` is true.
    """
    tokens = list(deciders)
    if not tokens:
        raise UsageError("--deciders is empty; give e.g. rule,dqn")
    if len(set(tokens)) != len(tokens):
        raise UsageError(f"--deciders names a decider twice: {','.join(tokens)}")
    check_episodes(episodes)
    if not 1 <= seeds <= MAX_SEEDS:
        raise UsageError(f"--seeds must be a number of training seeds in [1, {MAX_SEEDS}], "
                         f"got {seeds}")
    check_workers(workers)
    check_envs(envs)
    eval_envs = envs if eval_envs is None else eval_envs
    check_envs(eval_envs, "--eval-envs", limit=MAX_SUBPROCESSES)
    check_seed(seed)
    check_seed(seed + seeds - 1, "--seed + --seeds - 1 (the last training seed)")
    check_epsilon(epsilon)
    env_id = resolve_env_id(env, imports)
    maker = env_maker(env, env_options, imports)
    to_train = [t for t in tokens if decider_kind(t)[0] == "agent"]
    if to_train and (train_steps is None or train_steps <= 0):
        raise UsageError(f"--train-steps must be a positive budget to train "
                         f"{', '.join(to_train)}")
    if to_train and train_steps is not None and train_steps > MAX_STEPS:
        raise UsageError(f"--train-steps must be at most {MAX_STEPS:,} env steps, got "
                         f"{train_steps:.3g}")
    presets = dict(presets or {})
    for agent in presets:
        if agent not in to_train:
            raise UsageError(f"--preset {agent}={presets[agent]}: expected AGENT=NAME with "
                             f"AGENT one of {', '.join(to_train) or '(no agent trained)'}")
    unknown = sorted(set(options or {}) - set(tokens))
    if unknown:
        raise UsageError(f"options for {', '.join(unknown)}, which is not among the deciders")
    per_decider = {t: dict((options or {}).get(t, {})) for t in tokens}
    for agent in to_train:
        build_config(agent, per_decider[agent], presets.get(agent))  # fail before any work
    folder = Path(out) if out is not None else (Path("runs") / alias_of(env_id) / "compare"
                                                / time.strftime("%Y%m%d-%H%M%S"))
    check_out_folder(folder, "comparison folder")
    train_seeds = [seed + i for i in range(seeds)]
    parallel = workers > 1 and len(to_train) * len(train_seeds) > 1
    jobs: list[TrainJob] = []
    for a in to_train:
        assert train_steps is not None
        # One check per agent; the other seeds differ only in seed and folder.
        spec = prepare_run(a, env, train_steps, seed, per_decider[a], presets.get(a),
                           folder / "runs" / a / f"seed{seed}", eval_every=eval_every,
                           eval_episodes=eval_episodes, progress=progress and not parallel,
                           envs=envs, device=device, vector=vector,
                           env_options=maker.options, imports=maker.imports)
        jobs += [TrainJob(a, replace(spec, seed=s, run_dir=folder / "runs" / a / f"seed{s}"),
                          episodes, seed, epsilon, eval_envs) for s in train_seeds]
    for token in tokens:  # a checkpoint meets the comparison's env, whatever it trained on
        trained = trained_env_setup(token)
        if trained is not None and trained["options"] != dict(maker.options):
            log(f"safedrl: note: {token} was trained with env options "
                f"{trained['options'] or 'none'}; it is compared on "
                f"{dict(maker.options) or 'the defaults'} (--env-set), as every decider here")
    world = maker(env)
    try:
        # Built now so that a bad controller, option or checkpoint fails before any training.
        fixed = {t: load_decider(t, env, world, per_decider[t])
                 for t in tokens if t not in to_train}

        if seeds > 1 and not to_train:
            log(f"safedrl: warning: --seeds {seeds} is for agents trained here, and none is: "
                "each decider is evaluated once")
        if jobs and progress:
            procs = min(workers, len(jobs))
            log(f"training {', '.join(to_train)} × {_plural(len(train_seeds), 'seed')} "
                f"({train_steps:,} steps each): {_plural(len(jobs), 'run')} in "
                f"{_plural(procs, 'process', 'processes')}")

        def on_done(outcome: SeedOutcome, done: int, total: int) -> None:
            if outcome.result is None:  # shown even without progress: the table leaves it out
                log(f"safedrl: warning: {outcome.token} seed {outcome.train_seed} "
                    f"{outcome.info['status']} ({outcome.info.get('stop_reason')}); the "
                    "comparison leaves it out")
            elif progress:
                r = outcome.result
                k = sum(ep.violated for ep in r.episodes)
                mean = sum(r.returns) / len(r.returns)
                log(f"[{done}/{total}] {outcome.token} seed {outcome.train_seed} done: "
                    f"{outcome.info['train_steps']:,} steps, {outcome.info['wall_s']:.1f} s; "
                    f"{len(r.episodes)} episodes: return {mean:.1f}, violations "
                    f"{k}/{len(r.episodes)}")

        single_thread_torch()
        trained = run_training(jobs, workers, on_done)
        outcomes = {t: [o for o in trained if o.token == t] for t in to_train}
        # Controllers run here, after the training, so that their decision times (and an MPC's
        # deadline) are not measured against our own training processes.
        for token, (decider, extra) in fixed.items():
            outcome = evaluate_fixed(token, decider, deployed_env(world, decider, env), episodes,
                                     seed, env, extra,
                                     DeciderOnItsEnv(token, env, per_decider[token], maker),
                                     eval_envs)
            if "checkpoint" in extra:
                metrics = Path(extra["checkpoint"]).parent / "metrics.csv"
                if metrics.is_file():
                    outcome.curve = read_metrics(metrics)
            outcomes[token] = [outcome]

        if thresholds is None:
            threshold = world.spec.reward_threshold if world.spec else None
            thresholds = [threshold] if threshold is not None else []
        rows = []
        for t in tokens:
            if all(o.result is None for o in outcomes[t]):
                log(f"safedrl: warning: {t}: no training seed finished; it is left out of the "
                    "comparison (see its run folders)")
                continue
            rows.append(comparison_row(outcomes[t], epsilon, thresholds))

        title = _title(env, episodes, seed, train_steps if to_train else None, train_seeds)
        notes = _notes(workers, parallel, rows)
        if maker.options:
            notes.append("Env options (--env-set), for every decider: " + ", ".join(
                f"{k}={v}" for k, v in maker.options.items()) + ".")
        result = Comparison(title, rows, notes, folder, outcomes=outcomes)
        _write(result, tokens, thresholds, epsilon)
        return result
    finally:
        world.close()


def _write(result: Comparison, tokens: Sequence[str], thresholds: Sequence[float],
           epsilon: float) -> None:
    out, rows = result.out, result.rows
    out.mkdir(parents=True, exist_ok=True)
    write_comparison_csv(rows, out / "compare.csv")
    (out / "compare.md").write_text(f"# {result.title}\n\n" + comparison_markdown(rows)
                                    + "".join(f"\n{n}\n" for n in result.notes))
    write_json(out / "compare.json", rows)
    plot_comparison(rows, out / "compare.png", title=result.title)
    result.saved = ["compare.csv", "compare.md", "compare.json", "compare.png"]
    # The band is over the seeds that finished: one that diverged would cut it short.
    curves = {t: [o.curve for o in result.outcomes[t] if o.curve and o.result is not None]
              for t in tokens}
    curves = {t: cs for t, cs in curves.items() if cs}
    if not curves:
        return
    bands = {t: {key: seed_band(cs, key) for key in ("return_mean", "violation_bound")}
             for t, cs in curves.items()}
    controllers = [r for r in rows if r.get("kind") == "controller"]
    plot_seed_curves(bands, out / "curves.png", title=result.title,
                     threshold=thresholds[0] if thresholds else None,
                     levels={r["decider"]: r["return_mean"] for r in controllers},
                     bound_levels={r["decider"]: r["violation_bound"] for r in controllers},
                     epsilon=epsilon)
    result.saved.append("curves.png")


def _title(env: str, episodes: int, seed: int, train_steps: int | None,
           train_seeds: list[int]) -> str:
    title = f"{env}: {episodes} episodes from seed {seed}"
    if train_steps is not None:
        seeds = (f"seed {train_seeds[0]}" if len(train_seeds) == 1
                 else f"{len(train_seeds)} seeds {train_seeds[0]}–{train_seeds[-1]}")
        title += f"; agents trained {train_steps:,} steps, {seeds}"
    return title


def _notes(workers: int, parallel: bool, rows: Sequence[Mapping[str, Any]]) -> list[str]:
    notes = ["The violation bound of an agent is the largest of its seeds' bounds: the seeds "
             "replay the same episodes, so their pooled k/n would overstate what was shown."]
    judged = [r["decider"] for r in rows if r.get("constraint") == "expected_cost"]
    if judged:
        notes.append(
            f"A row trained under the expected-cost constraint (constraint=expected_cost: "
            f"{', '.join(judged)}) is judged by it, not at ε: its cost bound (\"E[cost] ≤\") "
            "is the largest of the upper ends of its seeds' own Student-t 95 % intervals on "
            "the mean episode cost, the worst seed's for the same reason. Safe when the "
            "cost bound is within its cost_limit, Unsafe when some seed's mean episode cost is "
            "above it, Uncertified in between; the cost/ep interval beside it is the two-level "
            "bootstrap, as for the return. Its violations and their bound are shown, not "
            "judged.")
    if parallel:
        notes.append(f"Agents were evaluated inside {workers} parallel training processes: "
                     "their decision times were measured on a shared CPU (p99 above all).")
    return notes


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else many or one + 's'}"
