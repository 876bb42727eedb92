"""The ``safedrl`` command line: list, train, eval, compare, report, study, dashboard.

This package is the one leaf of the core allowed to import ``envs``, ``controllers`` and
``studies``; nothing imports it. Each command module adds its parser with ``add_parsers`` and
sets ``func``. Bad input ends with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from safedrl.errors import UsageError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"safedrl: error: {message} (see `{self.prog} --help`)\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    from safedrl.cli import basic, compare, report, study

    p = _Parser(prog="safedrl", description="Safe deep RL: train agents, evaluate deciders, "
                "compare them with controllers on the same seeded episodes, run studies.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for module in (basic, compare, report, study):
        module.add_parsers(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        sys.stderr.write(f"safedrl: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("safedrl: interrupted; what was written is kept\n")
        return 130
    except BrokenPipeError:  # `safedrl list | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
