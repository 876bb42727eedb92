"""What the commands share: argument types, and input checks that import the core (and
torch) only when they are called."""

from __future__ import annotations

import argparse


def count(text: str) -> int:
    """An integer count such as 50000, 50_000, 5e4 or 50k."""
    t = text.strip().lower().replace("_", "").replace(",", "")
    mult = 1
    if t.endswith("k"):
        mult, t = 1_000, t[:-1]
    elif t.endswith("m"):
        mult, t = 1_000_000, t[:-1]
    try:
        value = float(t) * mult
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}")
    return int(value)


def float_list(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}"
                                         ) from None


def overrides(sets: list[str]) -> dict[str, str]:
    from safedrl.config import parse_set_args

    return parse_set_args(sets)


def env_sets(pairs: list[str]) -> dict[str, str]:
    """``--env-set`` pairs as a dict (their values are typed against the env later)."""
    from safedrl.config import parse_set_args

    return parse_set_args(pairs, flag="--env-set")


def add_env_options(parser: argparse.ArgumentParser) -> None:
    """--env-set and --import, which every command that names an env takes alike."""
    parser.add_argument("--env-set", dest="env_sets", action="append", default=[],
                        metavar="KEY=VALUE",
                        help="an option of the env, typed and checked against it, e.g. "
                        "obs_noise=0.05 for drone or vehicles_count=30 for highway "
                        "(repeatable; a wrong key lists the env's options)")
    parser.add_argument("--import", dest="imports", action="append", default=[],
                        metavar="MODULE",
                        help="import MODULE first, for env ids a package registers on import "
                        "(repeatable); MODULE:ENV_ID as the env name does the same")


def check_seed(seed: int, flag: str = "--seed") -> None:
    # Imported when called: safedrl.training imports torch, which building the parser must
    # not (--reproducible pins the kernels before torch loads).
    from safedrl.training import check_seed as check

    check(seed, flag)


def check_epsilon(epsilon: float) -> None:
    from safedrl.training import check_epsilon as check

    check(epsilon)


def add_training_options(parser: argparse.ArgumentParser, budget_flag: str) -> None:
    """--envs, --vector and --device, which every command that trains takes alike."""
    parser.add_argument("--envs", type=count, default=1, metavar="N",
                        help=f"envs each run steps together (default 1); {budget_flag} counts "
                        "env steps summed over them; env i is seeded seed+i")
    parser.add_argument("--vector", default="auto", choices=("auto", "sync", "async", "native"),
                        help="with --envs N > 1: step the envs in this process (sync), one "
                        "subprocess each (async), or as the env's own batched vector env "
                        "(native: highway-batched); auto (default) takes native where the env "
                        "has it, else times a few steps and sends envs slower than 5 ms a step "
                        "to subprocesses. sync and async give the same numbers")
    parser.add_argument("--device", default="cpu",
                        help="where the agent's networks and updates run: cpu (default, one "
                        "torch thread), cuda, cuda:N or auto (cuda where there is one)")
