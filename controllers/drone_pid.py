"""The drone's rule controller: the Crazyflie's cascaded PID (:mod:`envs.crazyflie_pid`)
holding the vehicle at its target.

It reads only the observation (so sensor noise reaches it as it reaches an agent) and the
env's action scaling (``rpm_range``). The loops, their gains and how they were chosen are in
:mod:`envs.crazyflie_pid`; ``--set`` changes any gain.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from controllers.options import check_nonnegative, check_positive
from envs.crazyflie_pid import CascadedPID, PIDGains


class DronePIDController:
    kind = "rule"
    envs = ("safedrl/DroneHover-v0",)

    @dataclass(frozen=True)
    class Options(PIDGains):
        def __post_init__(self) -> None:
            check_nonnegative(self, "kp_horizontal", "kp_vertical", "kd_horizontal",
                              "kd_vertical", "ki_horizontal", "ki_vertical", "kp_tilt",
                              "kp_yaw", "kd_tilt", "kd_yaw", "integral_limit")
            check_positive(self, "max_tilt")

    def __init__(self, env: gym.Env | None = None, options: Options | None = None):
        self.options = self.Options() if options is None else options
        env = getattr(env, "unwrapped", env)
        self.pid = CascadedPID(self.options, float(getattr(env, "rpm_range", 0.05)),
                               float(getattr(env, "control_hz", 30)))

    def reset(self) -> None:
        self.pid.reset()

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        return self.pid.command(obs[0:3], obs[3:6], obs[6:9], obs[9:12])
