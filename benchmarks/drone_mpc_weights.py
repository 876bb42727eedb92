"""The drone MPC's cost weights against the alternatives tried, and the PID, on seeded episodes.

Seeds 100–109 by default, apart from the evaluation's 0–99, so that the weights are not chosen
on the episodes they are judged on. Per weighting: the mean return, violations, and the mean
distance from the target at the start and at the end of the episodes (the reward prices speed
and tilt, not distance, so a weighting that scores well may still leave the drone off the
point). docs/controllers.md has the figures.

Run::

    python benchmarks/drone_mpc_weights.py [--episodes 10] [--seed 100]
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import numpy as np

from controllers.drone_mpc import DroneMPCController
from controllers.drone_pid import DronePIDController
from envs import make_env

# name → the drone MPC's options changed from its defaults (None: the PID)
WEIGHTINGS: dict[str, dict[str, float] | None] = {
    "default (position 2, velocity 40)": {},
    "position 10, velocity 5": {"q_position": 10.0, "q_velocity": 5.0},
    "velocity 100": {"q_velocity": 100.0},
    "PID": None,
}


def measure(changes: dict[str, float] | None, episodes: int, seed: int) -> dict[str, Any]:
    env = make_env("drone")
    u = env.unwrapped
    controller = DronePIDController(u) if changes is None else DroneMPCController(u, **changes)
    returns, start, end, violations = [], [], [], 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        controller.reset()
        start.append(float(np.linalg.norm(obs[0:3])))
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(controller.act(obs))
            total += float(reward)
            violations += bool(info.get("danger"))
            done = terminated or truncated
        returns.append(total)
        end.append(float(np.linalg.norm(obs[0:3])))
    env.close()
    return {"return": float(np.mean(returns)), "violations": violations,
            "start_m": float(np.mean(start)), "end_m": float(np.mean(end))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    print(f"{args.episodes} episodes from seed {args.seed}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print("| weighting | return | violating steps | distance at start, m | at end, m |\n"
          "|---|---|---|---|---|")
    for name, changes in WEIGHTINGS.items():
        r = measure(changes, args.episodes, args.seed)
        print(f"| {name} | {r['return']:.2f} | {r['violations']} | {r['start_m']:.3f} "
              f"| {r['end_m']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
