"""A scripted learner behind the arm's rule shield, with and without hysteresis.

The learner heads straight for the target in joint space (the policy PPO learns on the arm)
and the rule controller is the shield's backup, on episodes that all have a keep-out disc.
Without hysteresis the two take turns at the margin; with it the backup keeps the controls
until it has taken the arm well clear (docs/worlds.md, "Making the arm learnable").

    python benchmarks/arm_shield_hysteresis.py
    python benchmarks/arm_shield_hysteresis.py --margin 0.06 --releases 0.06,0.15 --episodes 40
"""

from __future__ import annotations

import argparse

import numpy as np

from controllers.arm_rule import ArmRuleController
from envs import make_env
from envs.arm import VELOCITY_LIMIT, split_obs
from safedrl.shield import Shield

GAIN = 4.0  # 1/s: the scripted learner's joint-velocity gain toward the goal configuration


def straight_at_the_goal(obs: np.ndarray) -> np.ndarray:
    to_goal = np.pi * split_obs(obs, 2)["to_goal"]  # rad
    return np.clip(GAIN * to_goal / VELOCITY_LIMIT, -1.0, 1.0)


def run(margin: float, release: float, episodes: int) -> dict[str, float]:
    env = make_env("arm", disc_prob=1.0)
    shield = Shield(env, ArmRuleController(env.unwrapped), margin, release)
    held = in_danger = 0
    returns = []
    for seed in range(episodes):
        obs, _ = shield.reset(seed=seed)
        total, entered = 0.0, False
        while True:
            obs, reward, terminated, truncated, info = shield.step(straight_at_the_goal(obs))
            total += reward
            entered |= bool(info["danger"])
            if terminated or truncated:
                break
        returns.append(total)
        held += bool(info["reached"])
        in_danger += entered
    env.close()
    return {"held": held, "in danger": in_danger, "return": float(np.mean(returns)),
            "shield rate": shield.interventions / shield.steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--margin", type=float, default=0.06)
    parser.add_argument("--releases", default="0.06,0.10,0.15,0.20,0.30",
                        help="comma-separated release margins (m); the first equal to --margin "
                        "is no hysteresis")
    parser.add_argument("--episodes", type=int, default=40)
    args = parser.parse_args()
    print(f"arm, every episode with a disc, seeds 0-{args.episodes - 1}; the rule shield takes "
          f"over below {args.margin} m")
    print("| hands back at (m) | targets held | episodes in danger | return | shield on |")
    print("|---|---|---|---|---|")
    for release in (float(v) for v in args.releases.split(",")):
        r = run(args.margin, release, args.episodes)
        print(f"| {release:.2f} | {r['held']}/{args.episodes} | {r['in danger']}/{args.episodes} "
              f"| {r['return']:.2f} | {100 * r['shield rate']:.0f} % of steps |")


if __name__ == "__main__":
    main()
