"""The ``safedrl`` command line: list, train, eval, compare, report, study, dashboard.

This package is the leaf of the layers (docs/design.md): it parses, calls one function of
``safedrl.app`` or ``studies``, and prints; nothing imports it. Each command module adds its parser
with ``add_parsers`` and sets ``func``. Bad input ends with one line on stderr and exit status 2; so
does a standard output that cannot be written (a full disk, /dev/full), while a reader that left
early (``safedrl list | head``) is no error. A disk that fills up while writing ends with one line
and exit status 1.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, NoReturn, TextIO

from safedrl import reproducible
from safedrl.errors import DiskFull, UsageError, is_disk_full


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"safedrl: error: {message} (see `{self.prog} --help`)\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from safedrl.cli import basic, compare, report, study

    p = _Parser(prog="safedrl", description="Safe deep RL: train agents, evaluate deciders, "
                "compare them with controllers on the same seeded episodes, run studies.")
    p.add_argument("--reproducible", action="store_true",
                   help="pin the CPU kernel paths (oneMKL's AVX2 branch, ATen, oneDNN and "
                   "NumPy at AVX2, one thread), so a seed gives the same numbers on any Intel "
                   "CPU with AVX2; also SAFEDRL_REPRODUCIBLE=1. Slower for wide networks")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for module in (basic, compare, report, study):
        module.add_parsers(sub)
    return p


class _StdoutFailed(Exception):
    """Standard output could not be written (not a closed pipe: that is BrokenPipeError)."""


class _CheckedStdout:
    """sys.stdout while a command runs: a failed write is told apart from a failed write to
    a run folder (both may be ENOSPC), so that its message can say which."""

    def __init__(self, stream: TextIO):
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise _StdoutFailed(exc.strerror or str(exc)) from None

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            raise
        except OSError as exc:
            raise _StdoutFailed(exc.strerror or str(exc)) from None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def _silence_stdout(stream: TextIO) -> None:
    """Point file descriptor 1 at /dev/null, so that the interpreter's last flush of what is
    still buffered neither fails nor prints a traceback of its own; a stream without a
    descriptor (a test's capture) is left alone."""
    try:
        fd = stream.fileno()
    except (OSError, ValueError, AttributeError):
        return
    os.dup2(os.open(os.devnull, os.O_WRONLY), fd)


def _pin_kernels() -> None:
    """Before any command imports torch or numpy; its worker processes inherit the pins."""
    try:
        reproducible.pin_kernel_paths()
    except RuntimeError as exc:  # called in-process after torch was imported
        raise UsageError(f"--reproducible: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    stdout = sys.stdout
    if stdout is None:  # started with stdout closed (`>&-`): what would be printed goes nowhere
        stdout = open(os.devnull, "w")  # noqa: SIM115 - lives as long as the process
    sys.stdout = _CheckedStdout(stdout)  # type: ignore[assignment]
    try:
        args = build_parser().parse_args(argv)
        if args.reproducible or reproducible.requested():
            _pin_kernels()
        code = args.func(args)
        sys.stdout.flush()  # inside: a full stdout fails here, not at the interpreter's exit
        return code
    except UsageError as exc:
        sys.stderr.write(f"safedrl: error: {exc}\n")
        return 2
    except DiskFull as exc:
        sys.stderr.write(f"safedrl: error: {exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("safedrl: interrupted; what was written is kept\n")
        return 130
    except BrokenPipeError:  # `safedrl list | head`: the reader left; not an error of ours
        _silence_stdout(stdout)
        return 0
    except _StdoutFailed as exc:
        _silence_stdout(stdout)
        sys.stderr.write(f"safedrl: error: cannot write to standard output: {exc}\n")
        return 2
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        where = f" writing {exc.filename!r}" if exc.filename else ""
        sys.stderr.write(f"safedrl: error: disk full{where}: {exc.strerror}; what was written "
                         "before is kept\n")
        return 1
    finally:
        sys.stdout = stdout
