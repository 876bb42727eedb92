"""``safedrl study``: run or resume an Optuna study; ``safedrl dashboard``: look at them."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from safedrl.cli.common import count
from safedrl.errors import UsageError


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
    s.add_argument("--trials", type=count, help="trials of a tpe or random study")
    s.add_argument("--storage", help="Optuna storage URL (default sqlite:///safedrl-studies.db "
                   "in the working folder; any RDB URL such as postgresql://…, shared by the "
                   "workers of several machines; or a journal file *.log)")
    s.add_argument("--workers", type=count, default=1,
                   help="worker processes on this machine, sharing the storage (default 1)")
    s.add_argument("--heartbeat", type=float, default=60.0, metavar="SECONDS",
                   help="a running trial's heartbeat; a worker silent for 3 beats is taken "
                   "for dead and its trial is run again (RDB storages; default 60)")
    s.add_argument("--runs", default="runs/studies",
                   help="folder for the trials' run folders (default runs/studies)")
    s.add_argument("--report", nargs="?", const="", metavar="DIR",
                   help="then write the trials table and the figures (curves per swept value, "
                   "importances, parallel coordinates) to DIR (default runs/studies/<study>/"
                   "report)")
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
    from safedrl.style import terminal
    from studies.definition import find_study, load_study, study_name
    from studies.presentation import best_safe_line, trials_table, write_trials_table
    from studies.runner import run_study
    from studies.storage import DEFAULT_STORAGE, mask_url, open_storage
    from studies.workers import still_running, unfinished

    path = find_study(args.name)
    if args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    # Every check of the study, the env included, before the storage is opened (and made).
    defn = load_study(path, {"agent": args.agent, "env": args.env, "steps": args.steps,
                             "seeds": args.seeds, "trials": args.trials})
    url = args.storage or DEFAULT_STORAGE
    open_storage(url, args.heartbeat)  # unreachable storage: fail before anything runs
    print(f"study {study_name(defn)}: {defn.n_trials} trials × {defn.seeds} seed(s) × "
          f"{defn.steps:,} steps, {args.workers} worker(s), storage {mask_url(url)}",
          file=sys.stderr)
    start = time.perf_counter()
    study = run_study(defn, url, runs_root=args.runs, progress=not args.quiet,
                      workers=args.workers, heartbeat_s=args.heartbeat)
    wall = time.perf_counter() - start
    terminal().print(trials_table(study, f"{study_name(defn)} ({wall:.0f} s this run)"))
    print(best_safe_line(study, defn.epsilon))
    if args.report is not None:
        from studies.figures import write_figures

        out = Path(args.report) if args.report else (
            Path(args.runs) / study_name(defn).replace(":", "_") / "report")
        files = write_trials_table(study, out) + write_figures(study, out)
        print("report: " + ", ".join(str(f) for f in files))
    left = unfinished(study, defn)
    running = still_running(study)  # by a process this one cannot wait for
    if left > running:
        print(f"safedrl: {left - running} trial(s) did not finish (their errors are above); "
              "run the same command again to retry them", file=sys.stderr)
        return 1
    if running:
        print(f"safedrl: {running} trial(s) are still running in another process on this "
              "storage (a journal file has no heartbeat: if that process is gone, mark them "
              "failed, and the same command runs them again)", file=sys.stderr)
        return 1
    return 0


def cmd_dashboard(args: argparse.Namespace) -> int:
    from studies.storage import DEFAULT_STORAGE, artifact_dir, local_file, mask_url, open_storage

    warning = remote_warning(args.host, args.allow_remote)  # before anything is opened
    url = args.storage or DEFAULT_STORAGE
    local = local_file(url)
    if local is not None and not local.is_file():
        raise UsageError(f"no study storage at {mask_url(url)!r}: run `safedrl study …` first, "
                         "or give --storage")
    if not 0 < args.port < 65536:
        raise UsageError(f"--port must lie in 1..65535, got {args.port}")
    import socket

    try:  # fail in one line now, before the server prints that it is listening
        with socket.create_server((args.host, args.port)):
            pass
    except OSError as exc:
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}"
                         ) from None
    storage = open_storage(url)
    from optuna.artifacts import FileSystemArtifactStore
    from optuna_dashboard import run_server

    artifacts = Path(args.artifacts) if args.artifacts else artifact_dir(url)
    artifacts.mkdir(parents=True, exist_ok=True)
    if warning:
        print(f"safedrl: warning: {warning}", file=sys.stderr)
    where = f"[{args.host}]" if ":" in args.host else args.host  # an IPv6 address
    print(f"optuna-dashboard on http://{where}:{args.port}/ (storage {mask_url(url)}, "
          f"curves in {artifacts}); Ctrl-C stops it", file=sys.stderr)
    try:
        run_server(storage, host=args.host, port=args.port,
                   artifact_store=FileSystemArtifactStore(str(artifacts)))
    except OSError as exc:
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}"
                         ) from None
    return 0


def is_loopback(host: str) -> bool:
    """127.0.0.0/8, ::1 (also as ::ffff:127.x.y.z) or localhost: reachable from this machine
    only."""
    import ipaddress

    if host.lower().rstrip(".") == "localhost":
        return True
    try:
        address = ipaddress.ip_address(host.strip("[]"))
    except ValueError:  # another host name: it may resolve to anything
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def remote_warning(host: str, allow_remote: bool) -> str | None:
    """None for a loopback --host; the warning to print for another one with
    --allow-remote; a UsageError without it (optuna-dashboard has no authentication)."""
    if is_loopback(host):
        return None
    risk = ("optuna-dashboard has no login: anyone who can reach this port can change and "
            "delete studies")
    if not allow_remote:
        raise UsageError(f"--host {host!r} is not a loopback address and {risk}; look from "
                         "elsewhere through an SSH tunnel (ssh -L 8080:127.0.0.1:8080 "
                         "user@machine), or add --allow-remote to serve it there anyway")
    return f"serving on {host} to the network: {risk}"
