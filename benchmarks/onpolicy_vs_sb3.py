"""safedrl's PPO and TRPO against Stable-Baselines3's PPO and sb3-contrib's TRPO.

Each pair is trained with the same hyperparameters on the same env and budget, in one run, with
torch limited to one thread for every agent:

- CartPole-v1: the libraries' defaults (the two agents' defaults are the peers' defaults), only
  TRPO's conjugate-gradient iterations set to 10 for both (issue 4; sb3-contrib's default is 15);
- Pendulum-v1: the defaults with the RL Baselines3 Zoo's Pendulum changes that do not need
  features we lack (rollouts of 1,024 steps, γ 0.9, PPO lr 1e-3, TRPO 15 critic epochs), without
  the zoo's gSDE exploration and parallel envs, neither of which either side uses here.

For each agent it reports:

- training speed: env steps of training / training wall time (ours is timed by safedrl's own
  training loop, ``summary["wall_s"]``, which holds one 1-episode evaluation at the end,
  negligible; the peer's is the wall time of ``model.learn``). The budget is rounded up to a
  whole number of rollouts, because SB3 always finishes the rollout it started;
- the same per second of this process's CPU time (around ``train`` for ours, so it also holds
  the run folder's files and plot; around ``model.learn`` for the peer): on a machine shared
  with other work, wall time measures the neighbours as much as the code, CPU time much less;
- final return: mean and std over N greedy episodes on the same seeds (10,000 + i) for both,
  on the same env (``envs.make_env(env_id)``);
- the ratios ours / peer of both. The issue's target is a return at least the peer's at no less
  than 1.5× its steps/s. Pendulum's returns are negative, so there a return ratio *below* 1 is
  the better one; the ``target`` column compares the returns themselves.

The two sides are not identical networks: SB3 initialises hidden layers orthogonally (gain √2),
we keep PyTorch's default there (both use small orthogonal policy heads); our critic has a second
head, the cost value, trained alongside (the gymnasium envs report zero cost).

Run (needs the ``bench`` extra: ``pip install -e '.[bench]'``)::

    python benchmarks/onpolicy_vs_sb3.py                                 # 20,480 steps each
    python benchmarks/onpolicy_vs_sb3.py --cartpole-steps 50000 --pendulum-steps 50000 \\
        --seeds 0 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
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

EVAL_SEED = 10_000
SPEED_TARGET = 1.5
ALGOS = ("ppo", "trpo")
ENVS = ("CartPole-v1", "Pendulum-v1")

# Hyperparameters per (env, algo), in safedrl's config names; the peer gets the same values
# under its own names (see sb3_kwargs). Unnamed fields are the shared defaults.
HYPERPARAMETERS: dict[tuple[str, str], dict[str, Any]] = {
    ("CartPole-v1", "ppo"): {},
    ("CartPole-v1", "trpo"): {"cg_iters": 10},
    ("Pendulum-v1", "ppo"): {"n_steps": 1024, "gamma": 0.9, "lr": 1e-3},
    ("Pendulum-v1", "trpo"): {"cg_iters": 10, "n_steps": 1024, "gamma": 0.9,
                              "n_critic_updates": 15},
}


def resolved(env_id: str, algo: str) -> dict[str, Any]:
    """Every hyperparameter both sides are given, defaults included."""
    from safedrl.agents import AGENTS
    from safedrl.config import apply_overrides, config_to_dict

    cfg = apply_overrides(AGENTS[algo].Config(), HYPERPARAMETERS[(env_id, algo)])
    return config_to_dict(cfg)


def sb3_kwargs(algo: str, hp: dict[str, Any]) -> dict[str, Any]:
    """Our config as the peer's constructor arguments."""
    activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[hp["activation"]]
    common = {"learning_rate": hp["lr"], "n_steps": hp["n_steps"],
              "batch_size": hp["batch_size"], "gamma": hp["gamma"],
              "gae_lambda": hp["gae_lambda"], "normalize_advantage": hp["normalize_advantage"],
              "policy_kwargs": {"net_arch": list(hp["topology"]), "activation_fn": activation,
                                "log_std_init": hp["log_std_init"]}}
    if algo == "ppo":
        return {**common, "n_epochs": hp["n_epochs"], "clip_range": hp["clip_range"],
                "ent_coef": hp["ent_coef"], "vf_coef": hp["vf_coef"],
                "max_grad_norm": hp["max_grad_norm"]}
    return {**common, "cg_max_steps": hp["cg_iters"], "cg_damping": hp["cg_damping"],
            "line_search_shrinking_factor": hp["line_search_shrink"],
            "line_search_max_iter": hp["line_search_steps"],
            "n_critic_updates": hp["n_critic_updates"], "target_kl": hp["target_kl"]}


class SB3Decider:
    """An SB3 model behind safedrl's decider protocol: greedy ``act``."""

    def __init__(self, model: Any, discrete: bool):
        self.model = model
        self.discrete = discrete

    def act(self, obs: Any, explore: bool = False) -> Any:
        action = self.model.predict(obs, deterministic=True)[0]
        return int(action) if self.discrete else action


def eval_returns(decider: Any, env_id: str, episodes: int) -> list[float]:
    env = make_env(env_id)
    try:
        return evaluate(decider, env, episodes, EVAL_SEED).returns
    finally:
        env.close()


def run_ours(env_id: str, algo: str, steps: int, seed: int, episodes: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        spec = prepare_run(algo, env_id, steps, seed,
                           overrides=HYPERPARAMETERS[(env_id, algo)], out=Path(tmp) / "run",
                           eval_every=steps, eval_episodes=1, progress=False,
                           tensorboard=False)
        cpu = time.process_time()
        result = train(spec)
        cpu = time.process_time() - cpu
    wall = float(result.summary["wall_s"])
    return {"steps": steps, "wall_s": wall, "steps_per_s": steps / wall, "cpu_s": cpu,
            "steps_per_cpu_s": steps / cpu,
            "returns": eval_returns(result.agent, env_id, episodes)}


def run_peer(env_id: str, algo: str, steps: int, seed: int, episodes: int) -> dict[str, Any]:
    if algo == "ppo":
        from stable_baselines3 import PPO as Peer
    else:
        from sb3_contrib import TRPO as Peer

    torch.set_num_threads(1)
    env = gym.make(env_id)
    model = Peer("MlpPolicy", env, seed=seed, device="cpu", verbose=0,
                 **sb3_kwargs(algo, resolved(env_id, algo)))
    cpu = time.process_time()
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu
    done = int(model.num_timesteps)
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    return {"steps": done, "wall_s": wall, "steps_per_s": done / wall, "cpu_s": cpu,
            "steps_per_cpu_s": done / cpu,
            "returns": eval_returns(SB3Decider(model, discrete), env_id, episodes)}


def warm_up(env_id: str, algo: str) -> None:
    """One tiny run of each side first, so that neither timed run pays for first imports
    (torch._dynamo behind fused Adam, matplotlib for our learning-curve plot, SB3's modules)."""
    run_ours(env_id, algo, 64, 0, 1)
    run_peer(env_id, algo, 64, 0, 1)


def _ratio(a: float, b: float) -> float:
    return a / b if b else math.nan


def run(env_steps: dict[str, int], seeds: list[int] | tuple[int, ...] = (0,),
        algos: tuple[str, ...] = ALGOS, eval_episodes: int = 20,
        log: bool = True) -> list[dict[str, Any]]:
    """Train and evaluate every (env, algo, seed) on both sides; one row per trained agent.

    ``env_steps`` maps an env id to its budget (rounded up to whole rollouts). Rows of ours
    carry ``speed_ratio``, ``return_ratio`` (ours / peer) and ``meets_target``; with several
    seeds, ``seed == "mean"`` rows average them.
    """
    torch.set_num_threads(1)
    rows: list[dict[str, Any]] = []
    for env_id, budget in env_steps.items():
        for algo in algos:
            warm_up(env_id, algo)
            n_steps = resolved(env_id, algo)["n_steps"]
            steps = -(-budget // n_steps) * n_steps
            for seed in seeds:
                for side in ("safedrl", "sb3"):
                    if log:
                        print(f"  {env_id} {algo} {side} seed {seed}: {steps:,} steps ...",
                              end=" ", flush=True)
                    runner = run_ours if side == "safedrl" else run_peer
                    raw = runner(env_id, algo, steps, seed, eval_episodes)
                    returns = np.asarray(raw["returns"], dtype=float)
                    rows.append({"env": env_id, "algo": algo, "side": side, "seed": seed, **raw,
                                 "return_mean": float(returns.mean()),
                                 "return_std": float(returns.std())})
                    if log:
                        print(f"{raw['steps_per_s']:,.0f} steps/s, return "
                              f"{rows[-1]['return_mean']:.1f}", flush=True)
            if len(seeds) > 1:
                for side in ("safedrl", "sb3"):
                    mine = [r for r in rows if (r["env"], r["algo"], r["side"]) ==
                            (env_id, algo, side) and r["seed"] != "mean"]
                    rows.append({"env": env_id, "algo": algo, "side": side, "seed": "mean",
                                 "steps": steps, "returns": [],
                                 **{k: statistics.fmean(r[k] for r in mine) for k in
                                    ("wall_s", "steps_per_s", "cpu_s", "steps_per_cpu_s",
                                     "return_mean", "return_std")}})
    for r in rows:
        if r["side"] != "safedrl":
            continue
        peer = next(p for p in rows if p["side"] == "sb3" and
                    (p["env"], p["algo"], p["seed"]) == (r["env"], r["algo"], r["seed"]))
        r["speed_ratio"] = _ratio(r["steps_per_s"], peer["steps_per_s"])
        r["cpu_speed_ratio"] = _ratio(r["steps_per_cpu_s"], peer["steps_per_cpu_s"])
        r["return_ratio"] = _ratio(r["return_mean"], peer["return_mean"])
        r["meets_target"] = bool(r["return_mean"] >= peer["return_mean"]
                                 and r["speed_ratio"] >= SPEED_TARGET)
    return rows


def print_table(rows: list[dict[str, Any]]) -> None:
    head = (f"{'env':<12} {'algo':<5} {'side':<8} {'seed':>5} {'steps':>7} {'steps/s':>8} "
            f"{'steps/cpu-s':>11} {'return':>17}  {'speed ×':>7} {'cpu ×':>6} {'return ×':>8} "
            f"{'target':>6}")
    print(head)
    print("-" * len(head))
    for r in rows:
        ret = f"{r['return_mean']:.1f} ± {r['return_std']:.1f}"
        ours = r["side"] == "safedrl"
        speed = f"{r['speed_ratio']:.2f}" if ours else ""
        cpu = f"{r['cpu_speed_ratio']:.2f}" if ours else ""
        rret = f"{r['return_ratio']:.2f}" if ours else ""
        target = ("met" if r["meets_target"] else "missed") if ours else ""
        print(f"{r['env']:<12} {r['algo']:<5} {r['side']:<8} {r['seed']!s:>5} {r['steps']:>7,} "
              f"{r['steps_per_s']:>8,.0f} {r['steps_per_cpu_s']:>11,.0f} {ret:>17}  "
              f"{speed:>7} {cpu:>6} {rret:>8} {target:>6}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cartpole-steps", type=int, default=20_000,
                        help="env steps of training on CartPole-v1 (0 skips it)")
    parser.add_argument("--pendulum-steps", type=int, default=20_000,
                        help="env steps of training on Pendulum-v1 (0 skips it)")
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args()
    env_steps = {env_id: steps for env_id, steps in
                 zip(ENVS, (args.cartpole_steps, args.pendulum_steps), strict=True) if steps > 0}
    if not env_steps:
        parser.error("every budget is 0: nothing to run")

    print(f"PPO and TRPO: safedrl vs Stable-Baselines3 / sb3-contrib on "
          f"{', '.join(f'{e} ({s:,} steps)' for e, s in env_steps.items())}, seeds {args.seeds}, "
          f"{args.eval_episodes} greedy eval episodes (seeds {EVAL_SEED}+i); "
          "torch.set_num_threads(1) for all.", flush=True)
    rows = run(env_steps, args.seeds, tuple(args.algos), args.eval_episodes)
    print()
    print_table(rows)
    print(f"(return: mean ± std over the eval episodes; ratios are ours / peer; target: return "
          f"≥ the peer's and ≥ {SPEED_TARGET}× its steps/s (wall clock); steps/cpu-s counts this "
          "process's CPU time only, the steadier measure on a shared machine; Pendulum's returns "
          "are negative, so a return ratio below 1 is better there)")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "env_steps": env_steps, "seeds": args.seeds, "eval_episodes": args.eval_episodes,
            "eval_seed": EVAL_SEED, "torch_threads": 1,
            "hyperparameters": {f"{e}/{a}": resolved(e, a) for e in env_steps
                                for a in args.algos},
            "results": rows}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
