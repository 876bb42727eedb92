"""Control steps/s of the ``drone`` env against bare PyBullet stepping of the same airframe.

Both in one process and one run:

- ``drone``: ``envs.make_env("drone")`` (so gymnasium's wrappers included) driven by uniform
  random actions, resetting when an episode ends;
- bare PyBullet: the same URDF in the same world (plane, gravity, 240 Hz), 8 physics steps per
  control step with the hover force and torque applied, state read once per control step and
  nothing else: no observation, reward, danger set or wrappers; reset every 150 control steps.

Target (issue 3): the env at least 5,000 control steps/s in one process.

Run::

    python benchmarks/drone_speed.py [--seconds 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pybullet as p
import pybullet_data

from envs import crazyflie as cf
from envs import make_env

TARGET_STEPS_PER_S = 5000.0


def _env_rate(seconds: float) -> float:
    env = make_env("drone")
    env.action_space.seed(0)
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        steps += 100
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def _bare_rate(seconds: float, substeps: int = 8) -> float:
    c = p.connect(p.DIRECT)
    p.setGravity(0.0, 0.0, -cf.GRAVITY, physicsClientId=c)
    p.setTimeStep(1.0 / 240.0, physicsClientId=c)
    p.loadURDF(pybullet_data.getDataPath() + "/plane.urdf", physicsClientId=c)
    body = p.loadURDF(cf.urdf_path(), [0, 0, 1], flags=p.URDF_USE_INERTIA_FROM_FILE,
                      physicsClientId=c)
    force, torque = (0.0, 0.0, cf.MASS * cf.GRAVITY), (0.0, 0.0, 0.0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        p.resetBasePositionAndOrientation(body, [0, 0, 1], [0, 0, 0, 1], physicsClientId=c)
        for _ in range(150):
            for _ in range(substeps):
                p.applyExternalForce(body, -1, force, (0, 0, 0), p.LINK_FRAME,
                                     physicsClientId=c)
                p.applyExternalTorque(body, -1, torque, p.LINK_FRAME, physicsClientId=c)
                p.stepSimulation(physicsClientId=c)
            p.getBasePositionAndOrientation(body, physicsClientId=c)
            p.getBaseVelocity(body, physicsClientId=c)
        steps += 150
    rate = steps / (time.perf_counter() - start)
    p.disconnect(physicsClientId=c)
    return rate


def measure(seconds: float = 5.0) -> list[dict]:
    """One row per engine: name, control steps/s, and ours / bare."""
    ours = _env_rate(seconds)
    bare = _bare_rate(seconds)
    return [
        {"env": "drone", "engine": "safedrl env (random actions)", "steps_per_s": ours,
         "ratio_to_raw": ours / bare, "target": TARGET_STEPS_PER_S,
         "meets_target": ours >= TARGET_STEPS_PER_S},
        {"env": "drone", "engine": "bare PyBullet, same body", "steps_per_s": bare,
         "ratio_to_raw": 1.0},
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    for row in measure(args.seconds):
        extra = (f"  (target ≥ {row['target']:,.0f}: "
                 f"{'met' if row['meets_target'] else 'NOT met'})" if "target" in row else "")
        print(f"{row['env']:8s} {row['engine']:32s} {row['steps_per_s']:9,.0f} steps/s  "
              f"{row['ratio_to_raw']:5.2f}× raw{extra}")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
