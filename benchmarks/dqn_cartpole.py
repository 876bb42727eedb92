"""safedrl's DQN against Stable-Baselines3's DQN on gymnasium's CartPole-v1.

Both are trained with the RL Baselines3 Zoo's CartPole hyperparameters (lr 2.3e-3, batch 64,
buffer 100,000, learning starts 1,000, gamma 0.99, hard target copy every 10 env steps,
128 gradient steps every 256 env steps, epsilon 1.0 -> 0.04 linearly over the first 16 % of the
budget, layers 256-256 ReLU, Huber loss, max grad norm 10, Adam) on the same budget, with torch
limited to one thread for both. For each it reports:

- training speed: env steps of training / training wall time (evaluation excluded; ours is
  timed by safedrl's own training loop, ``summary["wall_s"]``, which holds one 1-episode eval at
  the end, negligible; SB3's is the wall time of ``model.learn``);
- final return: mean and std over N greedy episodes on the same seeds (10,000 + i) for both,
  on the same env (``envs.make_env("CartPole-v1")``);
- the ratios ours / SB3 of both.

SB3's DQN is vanilla DQN (max over the target net), so ours runs with ``double_q=False`` to
match; ``--double-q`` adds a third row, ours with double-Q targets.

Run (needs the ``bench`` extra: ``pip install -e '.[bench]'``)::

    python benchmarks/dqn_cartpole.py                      # 50,000 steps, seed 0
    python benchmarks/dqn_cartpole.py --steps 100000 --seeds 0 1 2 --double-q --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from envs import make_env
from safedrl.app import prepare_run, train
from safedrl.evaluation import evaluate

ENV_ID = "CartPole-v1"
EVAL_SEED = 10_000
EXPLORATION_FRACTION = 0.16
ZOO = {  # the RL Baselines3 Zoo's CartPole-v1 set, in safedrl's DQNConfig names
    "topology": (256, 256), "activation": "relu", "lr": 2.3e-3, "gamma": 0.99,
    "batch_size": 64, "buffer_size": 100_000, "learning_starts": 1_000, "train_freq": 256,
    "gradient_steps": 128, "target_update_interval": 10, "tau": 1.0, "loss": "huber",
    "max_grad_norm": 10.0, "exploration": "epsilon", "epsilon_start": 1.0,
    "epsilon_end": 0.04, "epsilon_decay_rate": 0.0,
}


class SB3Decider:
    """An SB3 model behind safedrl's decider protocol: greedy ``act``."""

    def __init__(self, model: Any):
        self.model = model

    def act(self, obs: Any, explore: bool = False) -> int:
        return int(self.model.predict(obs, deterministic=True)[0])


def eval_returns(decider: Any, episodes: int) -> list[float]:
    env = make_env(ENV_ID)
    try:
        return evaluate(decider, env, episodes, EVAL_SEED).returns
    finally:
        env.close()


def run_ours(steps: int, seed: int, double_q: bool, episodes: int) -> dict[str, Any]:
    overrides = {**ZOO, "double_q": double_q,
                 "epsilon_decay_steps": int(EXPLORATION_FRACTION * steps)}
    with tempfile.TemporaryDirectory() as tmp:
        spec = prepare_run("dqn", ENV_ID, steps, seed, overrides=overrides,
                           out=Path(tmp) / "run", eval_every=steps, eval_episodes=1,
                           progress=False, tensorboard=False)
        result = train(spec)
    wall = float(result.summary["wall_s"])
    return {"wall_s": wall, "steps_per_s": steps / wall,
            "returns": eval_returns(result.agent, episodes)}


def run_sb3(steps: int, seed: int, episodes: int) -> dict[str, Any]:
    from stable_baselines3 import DQN as SB3DQN

    torch.set_num_threads(1)
    model = SB3DQN("MlpPolicy", gym.make(ENV_ID), learning_rate=2.3e-3, batch_size=64,
                   buffer_size=100_000, learning_starts=1_000, gamma=0.99,
                   target_update_interval=10, tau=1.0, train_freq=256, gradient_steps=128,
                   exploration_fraction=EXPLORATION_FRACTION, exploration_initial_eps=1.0,
                   exploration_final_eps=0.04, max_grad_norm=10.0,
                   policy_kwargs={"net_arch": [256, 256], "activation_fn": torch.nn.ReLU},
                   seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    return {"wall_s": wall, "steps_per_s": steps / wall,
            "returns": eval_returns(SB3Decider(model), episodes)}


def summarize(row: dict[str, Any]) -> dict[str, Any]:
    returns = np.asarray(row["returns"], dtype=float)
    return {**row, "return_mean": float(returns.mean()), "return_std": float(returns.std())}


def ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def print_table(rows: list[dict[str, Any]]) -> None:
    head = (f"{'seed':>6}  {'agent':<16} {'steps/s':>9} {'wall s':>8} {'return':>17}"
            f"  {'steps/s ratio':>13} {'return ratio':>12}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ret = f"{r['return_mean']:.1f} ± {r['return_std']:.1f}"
        speed = f"{r['speed_ratio']:.2f}" if "speed_ratio" in r else "-"
        rret = f"{r['return_ratio']:.2f}" if "return_ratio" in r else "-"
        print(f"{r['seed']!s:>6}  {r['agent']:<16} {r['steps_per_s']:>9,.0f} "
              f"{r['wall_s']:>8.1f} {ret:>17}  {speed:>13} {rret:>12}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000, help="env steps of training")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--double-q", action="store_true",
                        help="also train ours with double-Q targets")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args()

    torch.set_num_threads(1)
    print(f"DQN on {ENV_ID}: safedrl vs Stable-Baselines3, {args.steps:,} steps, seeds "
          f"{args.seeds}, {args.eval_episodes} greedy eval episodes (seeds {EVAL_SEED}+i); "
          "torch.set_num_threads(1) for both; ours without double-Q unless named so.",
          flush=True)
    agents = ["ours", "sb3"] + (["ours (double-Q)"] if args.double_q else [])
    rows: list[dict[str, Any]] = []
    for seed in args.seeds:
        for agent in agents:
            print(f"  training {agent}, seed {seed} ...", flush=True)
            if agent == "sb3":
                raw = run_sb3(args.steps, seed, args.eval_episodes)
            else:
                raw = run_ours(args.steps, seed, agent != "ours", args.eval_episodes)
            rows.append(summarize({"seed": seed, "agent": agent, **raw}))
            print(f"    {rows[-1]['steps_per_s']:,.0f} steps/s, return "
                  f"{rows[-1]['return_mean']:.1f}", flush=True)

    if len(args.seeds) > 1:
        for agent in agents:
            mine = [r for r in rows if r["agent"] == agent]
            rows.append({"seed": "mean", "agent": agent, "returns": [],
                         **{k: statistics.fmean(r[k] for r in mine)
                            for k in ("wall_s", "steps_per_s", "return_mean", "return_std")}})
    for r in rows:
        base = next(b for b in rows if b["seed"] == r["seed"] and b["agent"] == "sb3")
        if r["agent"] != "sb3":
            r["speed_ratio"] = ratio(r["steps_per_s"], base["steps_per_s"])
            r["return_ratio"] = ratio(r["return_mean"], base["return_mean"])

    print()
    print_table(rows)
    print("(return: mean ± std over the eval episodes; 'mean' rows average the seeds' values; "
          "ratios are ours / SB3)")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "env": ENV_ID, "steps": args.steps, "seeds": args.seeds,
            "eval_episodes": args.eval_episodes, "eval_seed": EVAL_SEED, "torch_threads": 1,
            "hyperparameters": {**ZOO, "topology": list(ZOO["topology"]),
                                "exploration_fraction": EXPLORATION_FRACTION},
            "results": rows}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
