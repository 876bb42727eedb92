"""``safedrl report RUNS_DIR``: the survey's two tables and their figures from measured runs."""

from __future__ import annotations

import argparse
from pathlib import Path

from safedrl.cli.common import check_epsilon, check_seed, count
from safedrl.errors import UsageError

MAX_BOOTSTRAP = 10**7  # resamples: more only takes longer, and their indices memory


def _names(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected names separated by commas, got {text!r}")
    return names


def add_parsers(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("report", help="Table 1 (interactions to convergence) and Table 2 "
                       "(safety) over the training runs in a folder, with figures")
    r.add_argument("runs_dir", metavar="RUNS_DIR",
                   help="folder searched at any depth for run folders (summary.json)")
    r.add_argument("--epsilon", type=float, default=0.05, help="safety level ε of Table 2")
    r.add_argument("--out", help="where the tables and figures go (default RUNS_DIR/report)")
    r.add_argument("--bootstrap", type=count, default=10_000, metavar="N",
                   help="bootstrap resamples of the seeds for the CIs")
    r.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    r.add_argument("--agents", type=_names, help="comma-separated agents: restrict and order "
                   "the rows (a preset shows as AGENT[PRESET])")
    r.add_argument("--envs", type=_names, help="comma-separated envs: restrict and order the "
                   "columns")
    r.set_defaults(func=cmd_report)


def _env_labels() -> dict[str, str]:
    """Our gymnasium ids → their aliases, so `cartpole` and `safedrl/CartPoleSafe-v0` runs
    share a column."""
    from envs import ENVS

    labels = {env_id: alias for alias, (env_id, _, _) in ENVS.items()}
    labels.update({alias: alias for alias in ENVS})
    return labels


def cmd_report(args: argparse.Namespace) -> int:
    from safedrl.survey import (
        build_report,
        notes_markdown,
        scan_runs,
        table1_markdown,
        table2_markdown,
        write_report,
    )
    from safedrl.training import check_out_folder

    check_epsilon(args.epsilon)
    check_seed(args.seed)
    if not 1 <= args.bootstrap <= MAX_BOOTSTRAP:
        raise UsageError(f"--bootstrap must lie in [1, {MAX_BOOTSTRAP:,}], got "
                         f"{args.bootstrap:,}")
    labels = _env_labels()
    scan = scan_runs(args.runs_dir, labels)
    out = Path(args.out) if args.out else Path(args.runs_dir) / "report"
    check_out_folder(out, "report folder", must_be_empty=False)  # it is rewritten
    envs = [labels.get(e, e) for e in args.envs] if args.envs else None
    report = build_report(scan, args.epsilon, args.bootstrap, args.seed, args.agents, envs)
    own = set(labels.values())
    foreign = [e for e in report.envs if e not in own]
    if foreign:  # a third-party env is wrapped with no danger set: 0 violations says nothing
        report.notes.append(f"{', '.join(foreign)}: not one of safedrl's envs; unless it reports "
                            "info['cost'] itself it has no danger set, and its Table 2 cells "
                            "cannot show a violation")
    paths = write_report(report, out)
    print(table1_markdown(report))
    print(table2_markdown(report))
    print(notes_markdown(report))
    print(f"wrote {', '.join(p.name for p in paths)} in {out}")
    return 0
