"""Env steps per second: highway-env's ``highway`` against the batched engine at K = 1, 16,
64, 256, side by side in one run, and where the engine's time goes.

Both are driven by uniformly random actions (seeded) from a reset with seed 0; an env step is
one decision of one env (5 simulation steps on the discrete world, 1 on the continuous one).
Episodes end and restart as they do in training (the engine's autoreset is timed with it).
The profile is cProfile's at K = 64, grouped by the engine's parts. One JSON line per
measurement is appended to benchmarks/results/batched_highway_speed.jsonl.

    python benchmarks/batched_highway_speed.py [--seconds 10] [--continuous]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import sys
import time
from pathlib import Path

import numpy as np

from envs import make_env
from envs.batched_highway import BatchedHighwayVectorEnv
from safedrl.reproducible import kernel_record

OUT = Path("benchmarks/results/batched_highway_speed.jsonl")
SIZES = (1, 16, 64, 256)
# Engine functions → the part of the step they are (cumulative times of these, at K = 64).
PARTS = {
    "neighbour search": "dynamics.py:__init__",  # Neighbours
    "IDM and MOBIL": "dynamics.py:idm",
    "lane-change aborts": "dynamics.py:_aborts",
    "controllers (steering)": "dynamics.py:steering_control",
    "bicycle + collisions": "dynamics.py:step",
    "collisions (of which)": "dynamics.py:collide_ego",
    "observation": "observation.py:observe",
    "reward and danger set": "reward.py:safety",
    "autoreset (spawn)": "traffic.py:spawn",
}


def highway_env_rate(alias: str, seconds: float) -> float:
    env = make_env(alias)
    env.reset(seed=0)
    env.action_space.seed(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, te, tr, _ = env.step(env.action_space.sample())
        steps += 1
        if te or tr:
            env.reset()
    return steps / (time.perf_counter() - start)


def engine_rate(k: int, continuous: bool, seconds: float) -> float:
    env = BatchedHighwayVectorEnv(k, continuous=continuous)
    env.reset(seed=0)
    env.action_space.seed(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(env.action_space.sample())
        steps += k
    return steps / (time.perf_counter() - start)


def profile(continuous: bool, steps: int = 100) -> dict[str, float]:
    env = BatchedHighwayVectorEnv(64, continuous=continuous)
    env.reset(seed=0)
    env.action_space.seed(0)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        env.step(env.action_space.sample())
    prof.disable()
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())  # tottime over all functions
    out = {}
    for part, key in PARTS.items():
        file, func = key.split(":")
        cum = sum(v[3] for (f, _, name), v in st.stats.items()
                  if f.endswith(f"batched_highway/{file}") and name == func)
        out[part] = round(100 * cum / total, 1)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--continuous", action="store_true")
    args = parser.parse_args()
    kernels = kernel_record()
    machine = f"{kernels['cpu']} ({kernels['aten_capability']}), numpy {np.__version__}"
    alias = "highway-continuous" if args.continuous else "highway"
    base = highway_env_rate(alias, args.seconds)
    rows = [{"what": "highway-env", "world": alias, "k": 1, "steps_per_s": round(base, 1)}]
    for k in SIZES:
        rate = engine_rate(k, args.continuous, args.seconds)
        rows.append({"what": "engine", "world": alias, "k": k, "steps_per_s": round(rate, 1),
                     "speedup": round(rate / base, 1)})
    rows.append({"what": "profile at K=64 (% of the step)", "world": alias,
                 "parts": profile(args.continuous)})
    OUT.parent.mkdir(parents=True, exist_ok=True)
    with OUT.open("a") as fh:
        for row in rows:
            row["machine"] = machine
            print(json.dumps(row), flush=True)
            fh.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
