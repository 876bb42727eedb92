"""``safedrl study``: run or resume an Optuna study."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from safedrl.cli.common import count
from safedrl.errors import UsageError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("study", help="run (or resume) an Optuna study from studies/*.toml")
    s.add_argument("name", help="a study name (see `safedrl list`) or a path to a TOML file")
    s.add_argument("--agent")
    s.add_argument("--env")
    s.add_argument("--steps", type=count)
    s.add_argument("--seeds", type=count, help="training seeds per trial")
    s.add_argument("--trials", type=count)
    s.add_argument("--storage", help="Optuna storage URL (default sqlite:///safedrl-studies.db "
                   "in the working folder; any RDB URL, or a journal file *.log)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_study)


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
    start = time.perfcounter()
    study = run_study(defn, storage, progress=not args.quiet)
    rows = trial_rows(study)
    from rich.table import Table

    from safedrl.reports import terminal

    table = Table(title=f"{study_name(defn)} ({time.perfcounter() - start:.0f} s this run)")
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


