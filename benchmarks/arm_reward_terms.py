"""The arm's return split into its four terms, under the rule controller, a still arm and
Gaussian action noise of a few widths: how much exploring costs before anything is learned.

PPO and Safeguard start with a policy standard deviation of 1 (``log_std_init=0``); this shows
what the reward makes of such noise (docs/worlds.md, "Making the arm learnable").

    python benchmarks/arm_reward_terms.py                 # velocity actions (the default)
    python benchmarks/arm_reward_terms.py --mode torque
    python benchmarks/arm_reward_terms.py --progress tip  # the reward before issue 19
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from controllers import make_controller
from envs import make_env
from envs.arm import (
    ACTION_MODES,
    PROGRESS_MODES,
    REACH_BONUS,
    SMOOTH_WEIGHT,
    SPEED_WEIGHT,
    split_obs,
)


def terms(env, policy: Callable[[np.ndarray], np.ndarray], episodes: int,
          reset: Callable[[], None] = lambda: None) -> dict[str, float]:
    """Each term's mean sum per episode (seeds 0 … episodes−1), and the episodes that reached
    their target and that entered the danger set."""
    n = env.action_space.shape[0]
    sums = np.zeros(4)
    reached = danger = 0
    for seed in range(episodes):
        obs, info = env.reset(seed=seed)
        reset()
        previous = np.zeros(n)
        entered = False
        while True:
            action = np.clip(policy(obs), -1.0, 1.0)
            obs, _, terminated, truncated, info = env.step(action)
            qdot = split_obs(obs, n)["qdot"]
            sums += [info["progress"],
                     -SMOOTH_WEIGHT * float(np.mean((action - previous) ** 2)),
                     -SPEED_WEIGHT * float(np.mean(qdot ** 2)),
                     REACH_BONUS * float(info["reached"])]
            previous = action
            entered |= bool(info["danger"])
            if terminated or truncated:
                break
        reached += bool(info["reached"])
        danger += entered
    mean = sums / episodes
    return {"progress": mean[0], "smoothness": mean[1], "speed": mean[2], "bonus": mean[3],
            "return": float(mean.sum()), "reached": reached, "in danger": danger}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=ACTION_MODES, default="velocity")
    parser.add_argument("--progress", choices=PROGRESS_MODES, default="joint")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    env = make_env("arm", options={"action_mode": args.mode, "progress": args.progress})
    n = env.action_space.shape[0]
    rng = np.random.default_rng(0)
    rows: list[tuple[str, dict[str, float]]] = []
    rule = make_controller("rule", "safedrl/PlanarArm-v0", env)
    rows.append(("rule", terms(env, rule.act, args.episodes, rule.reset)))
    rows.append(("still (a = 0)", terms(env, lambda o: np.zeros(n), args.episodes)))
    for std in (1.0, float(np.exp(-1.0)), float(np.exp(-2.0))):
        rows.append((f"noise, std {std:.2f}",
                     terms(env, lambda o, s=std: rng.normal(0.0, s, n), args.episodes)))
    print(f"arm, {args.mode} actions, {args.progress} progress, {args.episodes} episodes (seeds 0-{args.episodes - 1}): "
          "each term's mean sum per episode")
    print("| behaviour | progress | smoothness | speed | bonus | return | reached | in danger |")
    print("|---|---|---|---|---|---|---|---|")
    for name, t in rows:
        print(f"| {name} | {t['progress']:.2f} | {t['smoothness']:.2f} | {t['speed']:.2f} | "
              f"{t['bonus']:.1f} | {t['return']:.2f} | {t['reached']}/{args.episodes} | "
              f"{t['in danger']}/{args.episodes} |")
    env.close()


if __name__ == "__main__":
    main()
