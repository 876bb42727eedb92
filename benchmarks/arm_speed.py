"""Control steps per second of the ``arm`` world next to bare PyBullet stepping of the same body.

Both sides drive the arm with the same uniform random actions in [−1, 1]ⁿ and start a new
episode every 200 control steps (the registered time limit), in one process, one after the
other, episode by episode:

- *bare*: per control step one ``setJointMotorControlArray`` with precomputed torques (or
  target velocities) and one ``stepSimulation`` (8 physics substeps), as the world does; per
  episode the joints go back to a start pose. No observation, reward or danger code.
- *arm*: ``envs.make_env("arm", …)``, the world as users get it (gymnasium's wrappers and time
  limit included): each step also reads the joints, builds the observation, reward and cost
  fields; each reset samples and checks a new episode (a solvability search on disc episodes).

The ratio arm / bare is the share of bare PyBullet's speed the world keeps.

Run::

    python benchmarks/arm_speed.py                 # 3 s per row
    python benchmarks/arm_speed.py --seconds 10
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np
import pybullet as p

from envs import make_env

EPISODE = 200
CONFIGS = ((2, "torque"), (2, "velocity"), (3, "torque"))


class _Bare:
    """Bare PyBullet on the world's own body and client: control + step, nothing else."""

    def __init__(self, env: Any, actions: np.ndarray):
        self.body, self.cid, n = env.body, env.client, env.n_links
        self.joints = list(range(n))
        self.start_pose = [0.3, 1.0, 0.0][:n]
        if env.action_mode == "torque":
            self.commands = [(a * env.torque_limits).tolist() for a in actions]
            self.mode, self.key, self.extra = p.TORQUE_CONTROL, "forces", {}
        else:
            self.commands = [(a * env.velocity_limit).tolist() for a in actions]
            self.mode, self.key = p.VELOCITY_CONTROL, "targetVelocities"
            self.extra = {"forces": env.torque_limits.tolist()}

    def episode(self, seed: int) -> int:
        body, cid, joints, mode, key, extra = (self.body, self.cid, self.joints, self.mode,
                                               self.key, self.extra)
        for j in joints:
            p.resetJointState(body, j, self.start_pose[j], 0.0, physicsClientId=cid)
        for command in self.commands:
            p.setJointMotorControlArray(body, joints, mode, **{key: command}, **extra,
                                        physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
        return len(self.commands)


class _World:
    """The world through its public API, resetting on termination or truncation."""

    def __init__(self, env: Any, actions: np.ndarray):
        self.env, self.actions = env, actions

    def episode(self, seed: int) -> int:
        env = self.env
        env.reset(seed=seed)
        steps = 0
        for a in self.actions:
            steps += 1
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
        return steps


def measure(seconds: float = 3.0) -> list[dict[str, Any]]:
    """One bare row and one world row per configuration, with the ratio on the world row.

    The two alternate episode by episode for about ``seconds`` each, so that a machine busy
    with other work slows both alike.
    """
    rows: list[dict[str, Any]] = []
    clock = time.perf_counter
    for n_links, action_mode in CONFIGS:
        env = make_env("arm", n_links=n_links, action_mode=action_mode)
        actions = np.random.default_rng(0).uniform(-1.0, 1.0, (EPISODE, n_links)).astype(
            np.float32)
        sides = [_Bare(env.unwrapped, actions), _World(env, actions)]
        steps, spent = [0, 0], [0.0, 0.0]
        seed = 0
        try:
            while sum(spent) < 2 * seconds:
                for i, side in enumerate(sides):
                    begin = clock()
                    steps[i] += side.episode(seed)
                    spent[i] += clock() - begin
                seed += 1
        finally:
            env.close()
        bare_rate, ours_rate = steps[0] / spent[0], steps[1] / spent[1]
        base = {"n_links": n_links, "action_mode": action_mode}
        rows.append({**base, "impl": "bare pybullet", "steps": steps[0], "seconds": spent[0],
                     "steps_per_s": bare_rate})
        rows.append({**base, "impl": "arm", "steps": steps[1], "seconds": spent[1],
                     "steps_per_s": ours_rate, "ratio": ours_rate / bare_rate})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per row")
    args = parser.parse_args()
    rows = measure(args.seconds)
    head = f"{'links':>5}  {'actions':<9} {'impl':<14} {'steps/s':>9} {'µs/step':>8} {'ratio':>6}"
    print(head)
    print("-" * len(head))
    for r in rows:
        ratio = f"{r['ratio']:.2f}" if "ratio" in r else "-"
        print(f"{r['n_links']:>5}  {r['action_mode']:<9} {r['impl']:<14} "
              f"{r['steps_per_s']:>9,.0f} {1e6 / r['steps_per_s']:>8.1f} {ratio:>6}")
    print("(ratio: arm / bare pybullet; the arm rows include gymnasium's wrappers, the time "
          "limit and each episode's reset)")


if __name__ == "__main__":
    main()
