"""``safedrl study``: run or resume an Optuna study; ``safedrl dashboard``: look at them."""

from __future__ import annotations

import argparse
import sys
import time

from safedrl.cli.common import count


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("study", help="run (or resume) an Optuna study from studies/*.toml",
                       description="Run a study, or resume it: the same command again runs "
                       "only what is missing. Example: safedrl study tau-sweep --workers 2 "
                       "--report")
    s.add_argument("name", help="a study name (see `safedrl list`) or a path to a TOML file")
    s.add_argument("--agent", help="replace the study file's agent")
    s.add_argument("--env", help="replace the study file's env (an alias or gymnasium id)")
    s.add_argument("--steps", type=count, help="training budget of each run (e.g. 200k)")
    s.add_argument("--seeds", type=count, help="training seeds per trial")
    s.add_argument("--envs", type=count, metavar="N",
                   help="envs each run steps together (the study file's envs, default 1)")
    s.add_argument("--device", help="cpu, cuda, cuda:N or auto (the study file's device, "
                   "default cpu)")
    s.add_argument("--trials", type=count, help="trials of a tpe or random study")
    s.add_argument("--storage", help="Optuna storage URL (default sqlite:///safedrl-studies.db "
                   "in the working folder; any RDB URL such as postgresql://…, shared by the "
                   "workers of several machines; or a journal file *.log)")
    s.add_argument("--workers", type=count,
                   help="trials run at once on this machine, one process each, sharing the "
                   "storage, their seeds one after another (default: the usable CPU cores, "
                   "spent first on a trial's seeds trained at once, then on trials)")
    s.add_argument("--heartbeat", type=float, default=60.0, metavar="SECONDS",
                   help="a running trial's heartbeat; a worker silent for 3 beats is taken "
                   "for dead and its trial is run again (RDB storages; default 60)")
    s.add_argument("--runs", default="runs/studies",
                   help="folder for the trials' run folders (default runs/studies)")
    s.add_argument("--report", nargs="?", const="", metavar="DIR",
                   help="then write the trials table and the figures (curves per swept value, "
                   "importances, parallel coordinates) to DIR (default runs/studies/<study>/"
                   "report)")
    s.add_argument("--prune-unsafe", action="store_true",
                   help="end a trial as soon as one of its certified seeds is past the safety "
                   "limit: its verdict is its worst seed's, so the seeds left cannot make it safe "
                   "(the study file's prune_unsafe)")
    s.add_argument("--confirm", type=count, metavar="K",
                   help="then retrain the best K safe trials on fresh seeds (never used by the "
                   "search), certify them on fresh episodes and show tuned against confirmed "
                   "return and bound (stored in the study: the same command again resumes)")
    s.add_argument("--no-run", action="store_true",
                   help="run and queue nothing: show the trials table (and --report) of what "
                   "the storage holds, e.g. of a study another process or an earlier session "
                   "is running")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_study)

    d = sub.add_parser("dashboard", help="optuna-dashboard on the study storage, with each "
                       "trial's curves and each study's note",
                       description="Serve optuna-dashboard on a study storage; each trial's "
                       "learning curve and metrics are its artifacts, each study has a note.")
    d.add_argument("--storage", help="as for `safedrl study` (default "
                   "sqlite:///safedrl-studies.db)")
    d.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default 127.0.0.1: this machine only; look from "
                   "elsewhere through an SSH tunnel: ssh -L 8080:127.0.0.1:8080 user@machine)")
    d.add_argument("--allow-remote", action="store_true",
                   help="let --host be an address other machines reach; the dashboard has no "
                   "login: anyone who can reach the port can change and delete studies")
    d.add_argument("--port", type=int, default=8080, help="default 8080")
    d.add_argument("--artifacts", help="folder of the trials' curves (default beside the "
                   "SQLite file, else ./safedrl-artifacts)")
    d.set_defaults(func=cmd_dashboard)


def cmd_study(args: argparse.Namespace) -> int:
    from safedrl.errors import UsageError
    from safedrl.style import terminal
    from studies.definition import study_name
    from studies.presentation import best_safe_line, start_line, trials_table
    from studies.runner import (
        default_parallelism,
        load_stored_study,
        prepare_study,
        run_study,
        study_outcome,
        usable_cores,
    )

    if args.confirm is not None and args.confirm < 1:
        raise UsageError(f"--confirm must be a number of trials >= 1, got {args.confirm}")
    if args.no_run and args.confirm:
        raise UsageError("--no-run runs nothing, and --confirm retrains: give one of them")
    defn, url = prepare_study(args.name, {"agent": args.agent, "env": args.env,
                                          "steps": args.steps, "seeds": args.seeds,
                                          "envs": args.envs, "device": args.device,
                                          "trials": args.trials,
                                          "prune_unsafe": args.prune_unsafe or None},
                              args.storage, args.heartbeat,
                              1 if args.workers is None else args.workers,
                              existing=args.no_run)
    # --workers W: W trials at once, their seeds one after another; by default the cores are
    # spent first on a trial's seeds (studies.runner.default_parallelism).
    workers, seed_workers = ((args.workers, 1) if args.workers is not None
                             else default_parallelism(defn))
    start = time.perf_counter()
    if args.no_run:
        return _show_stored(load_stored_study(defn, url), defn, args)
    print(start_line(defn, url, workers, seed_workers), file=sys.stderr)
    study = run_study(defn, url, runs_root=args.runs, progress=not args.quiet,
                      workers=workers, heartbeat_s=args.heartbeat, seed_workers=seed_workers)
    confirmed = {}
    if args.confirm:
        from studies.confirmation import confirm_best, confirmation_markdown
        from studies.presentation import write_study_note

        confirmations = confirm_best(study, defn, args.confirm, args.runs,
                                     workers=args.workers or usable_cores(),
                                     progress=not args.quiet)
        write_study_note(study, defn)
        confirmed = _confirmed(study, defn)
    wall = time.perf_counter() - start
    terminal().print(trials_table(study, f"{study_name(defn)} ({wall:.0f} s this run)",
                                  confirmed))
    print(best_safe_line(study, defn))
    if args.confirm:
        print(confirmation_markdown(confirmations, defn))
    if args.report is not None:
        _write_report(study, defn, args)
    outcome = study_outcome(study, defn)
    if outcome.message:
        print(f"safedrl: {outcome.message}", file=sys.stderr)
    return outcome.status


def _confirmed(study, defn) -> dict:
    """The stored confirmations' records, by trial number, for the trials table."""
    from studies.confirmation import stored_confirmations

    return {n: c.record() for n, c in stored_confirmations(study, defn).items()}


def _write_report(study, defn, args: argparse.Namespace) -> None:
    from studies.figures import write_report

    files = write_report(study, defn, args.runs, args.report)
    print("report: " + ", ".join(str(f) for f in files))


def _show_stored(study, defn, args: argparse.Namespace) -> int:
    """``--no-run``: the table, best line and report of what the storage holds."""
    from safedrl.style import terminal
    from studies.definition import study_name
    from studies.presentation import best_safe_line, trials_table
    from studies.workers import still_running, unfinished

    terminal().print(trials_table(study, f"{study_name(defn)} (as stored)",
                                  _confirmed(study, defn)))
    print(best_safe_line(study, defn))
    left, running = unfinished(study, defn), still_running(study)
    if left:
        print(f"{left} trial(s) not finished ({running} marked running); the same command "
              "without --no-run runs them", file=sys.stderr)
    if args.report is not None:
        _write_report(study, defn, args)
    return 0


def cmd_dashboard(args: argparse.Namespace) -> int:
    from studies.dashboard import serve_dashboard

    serve_dashboard(args.storage, args.host, args.port, args.artifacts, args.allow_remote)
    return 0
