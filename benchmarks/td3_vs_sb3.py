"""safedrl's TD3 against Stable-Baselines3's TD3, same env, same hyperparameters, one run.

Both are trained with safedrl's TD3 defaults, the robotics report's best setting (layers
256-256-128 ReLU for the actor and each critic, Adam 3e-4 for both, tau 0.01) with Fujimoto's
other choices (gamma 0.99, batch 256, replay 1,000,000, 1,000 uniform random steps first, one
critic update per env step, actor and targets every 2nd update, target-policy noise 0.2 clipped
at 0.5, Gaussian exploration noise 0.1 in the tanh space: SB3's ``NormalActionNoise`` with
sigma 0.1), on the same budget, with torch limited to one thread for both. For each it reports:

- training speed: env steps of training / training wall time (ours is timed by safedrl's own
  training loop, ``summary["wall_s"]``, which holds one 1-episode evaluation and a checkpoint
  at the end, counted against us; SB3's is the wall time of ``model.learn``), and env steps per
  CPU second of the process, which a busy shared machine disturbs less (both run one torch
  thread, so CPU time is compute time; ours' also holds ``train``'s end-of-run summary and
  learning-curve plot, about a second);
- final return: mean and std over N greedy episodes on the same seeds (10,000 + i) for both,
  on the same env (``envs.make_env``, which both train on too);
- the ratios ours / SB3 of both. The issue's target: at least SB3's return at no less than
  1.5x its steps/s.

``--topology`` changes both networks alike (e.g. ``64,64``, where per-step overheads rather
than the matrix products dominate the time); ``--env drone`` trains on the quadrotor.

Run (needs the ``bench`` extra: ``pip install -e '.[bench]'``)::

    python benchmarks/td3_vs_sb3.py                          # Pendulum-v1, 20,000 steps, seed 0
    python benchmarks/td3_vs_sb3.py --steps 50000 --env drone --seeds 0 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs import make_env
from safedrl.agents.td3 import TD3Config
from safedrl.app import prepare_run, train
from safedrl.evaluation import evaluate

EVAL_SEED = 10_000
TARGET_SPEED_RATIO = 1.5


class SB3Decider:
    """An SB3 model behind safedrl's decider protocol: greedy ``act``."""

    def __init__(self, model: Any):
        self.model = model

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        return self.model.predict(obs, deterministic=True)[0]


def eval_returns(decider: Any, env_name: str, episodes: int) -> list[float]:
    env = make_env(env_name)
    try:
        return evaluate(decider, env, episodes, EVAL_SEED).returns
    finally:
        env.close()


def run_ours(env_name: str, steps: int, seed: int, config: TD3Config,
             episodes: int) -> dict[str, Any]:
    overrides = {"topology": config.topology, "learning_starts": config.learning_starts}
    import matplotlib.pyplot  # noqa: F401  (train() plots at the end: import it off the clock)

    with tempfile.TemporaryDirectory() as tmp:
        spec = prepare_run("td3", env_name, steps, seed, overrides=overrides,
                           out=Path(tmp) / "run", eval_every=steps, eval_episodes=1,
                           progress=False, tensorboard=False)
        cpu = time.process_time()
        result = train(spec)
        cpu = time.process_time() - cpu
    wall = float(result.summary["wall_s"])
    return {"wall_s": wall, "steps_per_s": steps / wall, "cpu_s": cpu,
            "steps_per_cpu_s": steps / cpu,
            "returns": eval_returns(result.agent, env_name, episodes)}


def run_sb3(env_name: str, steps: int, seed: int, config: TD3Config,
            episodes: int) -> dict[str, Any]:
    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.noise import NormalActionNoise

    torch.set_num_threads(1)
    env = make_env(env_name)
    n = int(np.prod(env.action_space.shape))
    # SB3 adds action noise in its [-1, 1] scaled space, as ours does: the same sigma.
    noise = NormalActionNoise(np.zeros(n), config.exploration_noise * np.ones(n))
    model = SB3TD3("MlpPolicy", env, learning_rate=config.lr, buffer_size=config.buffer_size,
                   learning_starts=config.learning_starts, batch_size=config.batch_size,
                   tau=config.tau, gamma=config.gamma, train_freq=config.train_freq,
                   gradient_steps=config.gradient_steps, action_noise=noise,
                   policy_delay=config.policy_delay, target_policy_noise=config.target_noise,
                   target_noise_clip=config.target_noise_clip,
                   policy_kwargs={"net_arch": list(config.topology),
                                  "activation_fn": torch.nn.ReLU},
                   seed=seed, device="cpu", verbose=0)
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    returns = eval_returns(SB3Decider(model), env_name, episodes)
    env.close()
    return {"wall_s": wall, "steps_per_s": steps / wall, "cpu_s": cpu,
            "steps_per_cpu_s": steps / cpu, "returns": returns}


def ratio(a: float, b: float) -> float:
    return a / b if b else float("nan")


def run(env_name: str = "Pendulum-v1", steps: int = 20_000, seeds: tuple[int, ...] = (0,),
        episodes: int = 20, topology: tuple[int, ...] | None = None,
        learning_starts: int | None = None, log: bool = False) -> list[dict[str, Any]]:
    """Train both on each seed; one row per (seed, agent), plus 'mean' rows for several seeds.

    Rows of ours carry ``speed_ratio`` and ``return_ratio`` against SB3 on the same seed; a
    return ratio is ours / SB3 of the (negative, here) mean returns, so on Pendulum a ratio
    below 1 is a better return for ours; ``return_diff`` (ours − SB3) reads either way.
    """
    torch.set_num_threads(1)
    changes: dict[str, Any] = {}
    if topology is not None:
        changes["topology"] = tuple(topology)
    if learning_starts is not None:
        changes["learning_starts"] = learning_starts
    config = TD3Config(**changes)
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        for agent, runner in (("ours", run_ours), ("sb3", run_sb3)):
            if log:
                print(f"  training {agent} on {env_name}, seed {seed} ...", flush=True)
            raw = runner(env_name, steps, seed, config, episodes)
            returns = np.asarray(raw["returns"], dtype=float)
            rows.append({"env": env_name, "seed": seed, "agent": agent, **raw,
                         "return_mean": float(returns.mean()),
                         "return_std": float(returns.std())})
            if log:
                print(f"    {rows[-1]['steps_per_s']:,.0f} steps/s, return "
                      f"{rows[-1]['return_mean']:.1f}", flush=True)
    if len(seeds) > 1:
        for agent in ("ours", "sb3"):
            mine = [r for r in rows if r["agent"] == agent]
            rows.append({"env": env_name, "seed": "mean", "agent": agent, "returns": [],
                         **{k: statistics.fmean(r[k] for r in mine)
                            for k in ("wall_s", "steps_per_s", "cpu_s", "steps_per_cpu_s",
                                      "return_mean", "return_std")}})
    for r in rows:
        if r["agent"] == "ours":
            peer = next(b for b in rows if b["seed"] == r["seed"] and b["agent"] == "sb3")
            r["speed_ratio"] = ratio(r["steps_per_s"], peer["steps_per_s"])
            r["cpu_speed_ratio"] = ratio(r["steps_per_cpu_s"], peer["steps_per_cpu_s"])
            r["return_ratio"] = ratio(r["return_mean"], peer["return_mean"])
            r["return_diff"] = r["return_mean"] - peer["return_mean"]
            r["meets_target"] = (r["speed_ratio"] >= TARGET_SPEED_RATIO
                                 and r["return_mean"] >= peer["return_mean"])
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    head = (f"{'env':<14} {'seed':>4}  {'agent':<5} {'steps/s':>8} {'/cpu-s':>7} {'wall s':>7} "
            f"{'return':>16}  {'speed ratio':>11} {'cpu ratio':>9} {'ret ours-sb3':>12}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ret = f"{r['return_mean']:.1f} ± {r['return_std']:.1f}"
        speed = f"{r['speed_ratio']:.2f}" if "speed_ratio" in r else "-"
        cpu = f"{r['cpu_speed_ratio']:.2f}" if "cpu_speed_ratio" in r else "-"
        diff = f"{r['return_diff']:+.1f}" if "return_diff" in r else "-"
        print(f"{r['env']:<14} {r['seed']!s:>4}  {r['agent']:<5} {r['steps_per_s']:>8,.0f} "
              f"{r['steps_per_cpu_s']:>7,.0f} {r['wall_s']:>7.1f} {ret:>16}  {speed:>11} "
              f"{cpu:>9} {diff:>12}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="Pendulum-v1", help="an alias (drone) or gymnasium id")
    parser.add_argument("--steps", type=int, default=20_000, help="env steps of training")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--topology", help="hidden layers of every network, e.g. 64,64 "
                        "(default 256,256,128)")
    parser.add_argument("--learning-starts", type=int, help="random steps first (default 1000)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args()
    topology = tuple(int(h) for h in args.topology.split(",")) if args.topology else None

    config = TD3Config(**({"topology": topology} if topology else {}))
    print(f"TD3 on {args.env}: safedrl vs Stable-Baselines3, {args.steps:,} steps, seeds "
          f"{args.seeds}, layers {'-'.join(map(str, config.topology))}, "
          f"{args.eval_episodes} greedy eval episodes (seeds {EVAL_SEED}+i); "
          "torch.set_num_threads(1) for both.", flush=True)
    rows = run(args.env, args.steps, tuple(args.seeds), args.eval_episodes, topology,
               args.learning_starts, log=True)
    print()
    print_table(rows)
    print(f"(return: mean ± std over the eval episodes; 'mean' rows average the seeds' values; "
          f"ratios are ours / SB3 of steps per wall second and per CPU second of the process; "
          f"target: speed ratio ≥ {TARGET_SPEED_RATIO} and ours' return ≥ SB3's)")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "env": args.env, "steps": args.steps, "seeds": args.seeds,
            "eval_episodes": args.eval_episodes, "eval_seed": EVAL_SEED, "torch_threads": 1,
            "hyperparameters": {**config.__dict__, "topology": list(config.topology),
                                **({"learning_starts": args.learning_starts}
                                   if args.learning_starts is not None else {})},
            "results": rows}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
