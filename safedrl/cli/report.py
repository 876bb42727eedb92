"""``safedrl report RUNS_DIR``: the survey's two tables and their figures from measured runs."""

from __future__ import annotations

import argparse

from safedrl.cli.common import count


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
                   "the rows (a preset shows as AGENT[PRESET], an agent trained under "
                   "constraint=expected_cost as 'AGENT (E[cost] ≤ LIMIT)')")
    r.add_argument("--envs", type=_names, help="comma-separated envs: restrict and order the "
                   "columns")
    r.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from safedrl.app.report import survey_report
    from safedrl.survey import notes_markdown, table1_markdown, table2_markdown

    done = survey_report(args.runs_dir, args.out, args.epsilon, args.bootstrap, args.seed,
                         args.agents, args.envs)
    print(table1_markdown(done.report))
    print(table2_markdown(done.report))
    print(notes_markdown(done.report))
    print(f"wrote {', '.join(p.name for p in done.files)} in {done.out}")
    return 0
