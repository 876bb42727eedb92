"""Training from N envs: env steps/s and return at equal env steps, ours against
Stable-Baselines3's PPO on ``SubprocVecEnv`` at the same N.

Rows (one run each, seed 0):

- Safeguard on ``drone`` and PPO on ``highway`` (safedrl, ``--envs N``; N = 1 steps in this
  process, N > 1 one spawned subprocess per env);
- Stable-Baselines3's PPO on the same worlds (``envs.make_env``), ``DummyVecEnv`` for N = 1 and
  ``SubprocVecEnv`` (spawned) for N > 1, with the same rollout size in transitions (our
  ``n_steps`` counts transitions over all envs, SB3's counts them per env: ``n_steps / N``),
  batch size and epochs.

Speed is env steps / wall time of the whole training call, process start-up of the envs
included (a few seconds for spawned PyBullet and highway-env workers: it weighs on short
runs). The return is the mean over ``--eval-episodes`` greedy episodes on the seeds
10,000 + i, the same for every row. Results are appended to ``--out`` (JSON lines) as each row
ends, and a rerun skips the rows it already has, so the campaign can be stopped and resumed.

Run (needs the ``bench`` extra: ``pip install -e '.[bench]'``)::

    python benchmarks/vector_envs.py --out benchmarks/results/vector_envs.jsonl
    python benchmarks/vector_envs.py --worlds drone --ns 1 2 --drone-steps 20000
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from envs import make_env
from safedrl.app import prepare_run, train
from safedrl.evaluation import evaluate
from safedrl.seeding import single_thread_torch

EVAL_SEED = 10_000
WORLDS = {"drone": "safeguard", "highway": "ppo"}  # world → our agent
N_STEPS = 2048  # transitions per rollout on both sides (SB3: N_STEPS / N per env)


class _Peer:
    """An SB3 model as a decider, so that both sides are evaluated by the same code."""

    def __init__(self, model: Any):
        self.model = model

    def act(self, obs: Any, explore: bool = False) -> Any:
        action = self.model.predict(obs, deterministic=True)[0]
        return int(action) if np.ndim(action) == 0 else action


def _ours(world: str, n: int, steps: int, episodes: int, vector: str) -> dict[str, Any]:
    agent = WORLDS[world]
    with tempfile.TemporaryDirectory() as folder:
        spec = prepare_run(agent, world, steps, 0, {"n_steps": N_STEPS}, None,
                           Path(folder) / "run", eval_every=steps, eval_episodes=1,
                           progress=False, tensorboard=False, envs=n, vector=vector)
        start = time.perf_counter()
        run = train(spec)
        wall = time.perf_counter() - start
        env = spec.make_env()
        result = evaluate(run.agent, env, episodes, EVAL_SEED, agent, world)
        env.close()
    return {"side": "safedrl", "agent": agent, "wall_s": wall, "return": result.summary()}


def _make(world: str):
    return lambda: make_env(world)


def _sb3(world: str, n: int, steps: int, episodes: int, vector: str) -> dict[str, Any]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    fns = [_make(world) for _ in range(n)]
    venv = (DummyVecEnv(fns) if n == 1 else SubprocVecEnv(fns, start_method="spawn"))
    venv.seed(0)
    model = PPO("MlpPolicy", venv, n_steps=N_STEPS // n, batch_size=64, n_epochs=10, seed=0,
                device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    venv.close()
    env = make_env(world)
    result = evaluate(_Peer(model), env, episodes, EVAL_SEED, "sb3-ppo", world)
    env.close()
    return {"side": "sb3", "agent": "ppo", "wall_s": wall, "return": result.summary()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=list(WORLDS))
    p.add_argument("--ns", nargs="+", type=int, default=[1, 2, 4])
    p.add_argument("--drone-steps", type=int, default=20_480)
    p.add_argument("--highway-steps", type=int, default=4_096)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--sides", nargs="+", default=["safedrl", "sb3"], choices=["safedrl", "sb3"])
    p.add_argument("--out", type=Path, default=Path("vector_envs.jsonl"))
    p.add_argument("--vector", default="async", choices=("auto", "sync", "async"),
                   help="our envs' mode for N > 1 (default async: a subprocess each, as SB3's "
                   "SubprocVecEnv; the table in docs/speed.md was made so)")
    args = p.parse_args()
    single_thread_torch()
    done = set()
    if args.out.is_file():
        for line in args.out.read_text().splitlines():
            r = json.loads(line)
            done.add((r["world"], r["n"], r["side"]))
    machine = f"{platform.processor() or platform.machine()}, {multiprocessing.cpu_count()} cores"
    for world in args.worlds:
        steps = args.drone_steps if world == "drone" else args.highway_steps
        for n in args.ns:
            for side in args.sides:
                if (world, n, side) in done:
                    continue
                run = _ours if side == "safedrl" else _sb3
                row = run(world, n, steps, args.eval_episodes, args.vector)
                s = row.pop("return")
                row.update({"world": world, "n": n, "steps": steps,
                            "steps_per_s": steps / row["wall_s"],
                            "return_mean": s["return_mean"], "return_std": s["return_std"],
                            "violations": s["violations"], "episodes": s["episodes"],
                            "machine": machine})
                with args.out.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
                print(f"{world:8s} N={n} {side:8s} {row['steps_per_s']:7.1f} steps/s  "
                      f"return {row['return_mean']:8.1f} ± {row['return_std']:.1f}  "
                      f"violations {row['violations']}/{row['episodes']}", flush=True)


if __name__ == "__main__":
    main()
