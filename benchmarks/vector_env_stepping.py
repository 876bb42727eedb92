"""The vector envs alone, without an agent: start-up time and env steps/s with random actions,
safedrl's (``safedrl.vector.make_vector_env``) against Stable-Baselines3's ``DummyVecEnv`` /
``SubprocVecEnv`` (spawned), at each N.

Run (the ``bench`` extra for the SB3 rows)::

    python benchmarks/vector_env_stepping.py --world highway --ns 1 2 --steps 400
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs import make_env
from safedrl.vector import make_vector_env


class _World:
    """A picklable env maker (spawned processes import this module, not the caller's)."""

    def __init__(self, name: str):
        self.name = name

    def __call__(self):
        return make_env(self.name)


def measure(world: str, n: int, steps: int, side: str) -> tuple[float, float]:
    """(start-up s, env steps/s over ``steps`` env steps summed over the envs)."""
    make = _World(world)
    start = time.perf_counter()
    if side == "safedrl":
        venv = make_vector_env(make, n)
        venv.reset(seed=0)
        space = venv.single_action_space
    else:
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

        venv = DummyVecEnv([make] * n) if n == 1 else SubprocVecEnv([make] * n,
                                                                   start_method="spawn")
        venv.seed(0)
        venv.reset()
        space = venv.action_space
    ready = time.perf_counter()
    space.seed(0)
    for _ in range(steps // n):
        venv.step(np.array([space.sample() for _ in range(n)]))
    done = time.perf_counter()
    venv.close()
    return ready - start, (steps // n) * n / (done - ready)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default="highway")
    p.add_argument("--ns", nargs="+", type=int, default=[1, 2])
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--sides", nargs="+", default=["safedrl", "sb3"], choices=["safedrl", "sb3"])
    args = p.parse_args()
    for side in args.sides:
        for n in args.ns:
            startup, rate = measure(args.world, n, args.steps, side)
            print(f"{args.world} {side:8s} N={n}: start-up {startup:.1f} s, {rate:.1f} steps/s",
                  flush=True)


if __name__ == "__main__":
    main()
