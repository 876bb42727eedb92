"""``safedrl dashboard``: optuna-dashboard on a study storage, with each trial's curves (its
artifacts, see :mod:`studies.objective`), each study's and each trial's note, and as its best
trial the best safe one (:mod:`studies.safe_best`).

optuna-dashboard has no login (one DELETE request removes a study): it serves a loopback
address unless told ``allow_remote``, and then says what that exposes.
"""

from __future__ import annotations

import sys
from pathlib import Path

from safedrl.errors import UsageError
from studies.storage import DEFAULT_STORAGE, artifact_dir, local_file, mask_url, open_storage


def serve_dashboard(storage: str | None = None, host: str = "127.0.0.1", port: int = 8080,
                    artifacts: str | Path | None = None, allow_remote: bool = False) -> None:
    """Serve the dashboard on ``host:port`` until Ctrl-C; every input is checked (a UsageError)
    before anything is opened or made. ``storage`` defaults to :data:`DEFAULT_STORAGE`,
    ``artifacts`` to the folder beside its SQLite file. What it serves, and any warning, is
    printed to stderr before the server starts."""
    warning = remote_warning(host, allow_remote)  # before anything is opened
    url = storage or DEFAULT_STORAGE
    local = local_file(url)
    if local is not None and not local.is_file():
        raise UsageError(f"no study storage at {mask_url(url)!r}: run `safedrl study …` first, "
                         "or give --storage")
    if not 0 < port < 65536:
        raise UsageError(f"--port must lie in 1..65535, got {port}")
    import socket

    try:  # fail in one line now, before the server prints that it is listening
        with socket.create_server((host, port)):
            pass
    except OSError as exc:
        raise UsageError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    opened = open_storage(url)
    import bottle
    from optuna.artifacts import FileSystemArtifactStore
    from optuna_dashboard import wsgi

    from studies.safe_best import SafeBestTrials

    folder = Path(artifacts) if artifacts else artifact_dir(url)
    folder.mkdir(parents=True, exist_ok=True)
    if warning:
        print(f"safedrl: warning: {warning}", file=sys.stderr)
    where = f"[{host}]" if ":" in host else host  # an IPv6 address
    print(f"optuna-dashboard on http://{where}:{port}/ (storage {mask_url(url)}, "
          f"curves in {folder}); Ctrl-C stops it", file=sys.stderr)
    try:
        # optuna-dashboard's own app, its best trial the best safe one (studies/safe_best.py),
        # on the server its run_server uses.
        app = wsgi(opened, artifact_store=FileSystemArtifactStore(str(folder)))
        bottle.run(SafeBestTrials(app, opened), host=host, port=port)
    except OSError as exc:
        raise UsageError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None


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
