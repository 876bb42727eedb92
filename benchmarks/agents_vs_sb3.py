"""PPO, TRPO and TD3 next to Stable-Baselines3's PPO and TD3 and sb3-contrib's TRPO, in one run.

Runs ``onpolicy_vs_sb3.run`` (PPO and TRPO on CartPole-v1 and Pendulum-v1) and
``td3_vs_sb3.run`` (TD3 on Pendulum-v1) one after the other in this process and prints one
table: steps/s of each side, final return (greedy episodes on the same seeds), and ours / peer.
The issue's target: at least the peer's return at no less than 1.5× its steps/s. Each
underlying script documents its hyperparameters and timing.

Run (needs the ``bench`` extra)::

    python benchmarks/agents_vs_sb3.py                      # 20,000 steps per agent, seed 0
    python benchmarks/agents_vs_sb3.py --steps 50000 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import onpolicy_vs_sb3  # noqa: E402
import td3_vs_sb3  # noqa: E402

SPEED_TARGET = 1.5


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per agent")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--eval-episodes", type=int, default=20)
    args = parser.parse_args()
    if args.steps <= 0 or args.eval_episodes <= 0:
        parser.error("--steps and --eval-episodes must be positive")

    table = []
    onpolicy = onpolicy_vs_sb3.run({"CartPole-v1": args.steps, "Pendulum-v1": args.steps},
                                   seeds=args.seeds, eval_episodes=args.eval_episodes,
                                   log=False)
    for r in onpolicy:
        if r["side"] == "safedrl" and (len(args.seeds) == 1 or r["seed"] == "mean"):
            peer = next(p for p in onpolicy if p["side"] == "sb3" and p["env"] == r["env"]
                        and p["algo"] == r["algo"] and p["seed"] == r["seed"])
            table.append((r["env"], r["algo"], r, peer))
    td3 = td3_vs_sb3.run("Pendulum-v1", args.steps, tuple(args.seeds), args.eval_episodes)
    for r in td3:
        if r["agent"] == "ours" and (len(args.seeds) == 1 or r["seed"] == "mean"):
            peer = next(p for p in td3 if p["agent"] == "sb3" and p["seed"] == r["seed"])
            table.append((r["env"], "td3", r, peer))

    print(f"{'env':<12} {'algo':<5} {'ours steps/s':>12} {'peer steps/s':>12} {'speed ×':>8} "
          f"{'ours return':>12} {'peer return':>12}  target (≥ peer return, ≥ {SPEED_TARGET}×)")
    for env, algo, ours, peer in table:
        speed = ours["steps_per_s"] / peer["steps_per_s"]
        met = ours["return_mean"] >= peer["return_mean"] and speed >= SPEED_TARGET
        print(f"{env:<12} {algo:<5} {ours['steps_per_s']:>12,.0f} {peer['steps_per_s']:>12,.0f} "
              f"{speed:>8.2f} {ours['return_mean']:>12.1f} {peer['return_mean']:>12.1f}  "
              f"{'met' if met else 'missed'}")


if __name__ == "__main__":
    main()
