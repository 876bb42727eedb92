"""A cascaded PID that holds the Crazyflie at its target: position → attitude → motor mixing.

It reads only the observation (so sensor noise reaches it as it reaches an agent) and the
env's action scaling (``rpm_range``). All three loops run at the control rate.

1. Position: desired acceleration a = Kp·e − Kd·v + Ki·∫e (e the position error), so each axis
   behaves as a damped second-order system.
2. Thrust and tilt: the collective thrust m(g + a_z)/(cos φ cos θ); the horizontal part of a,
   rotated into the yaw frame, gives the small-angle tilt set-points θ = a_x'/g, φ = −a_y'/g,
   clipped to ``max_tilt``.
3. Attitude: body torques τ = I·(Kp_att·(set-point − angle) − Kd_att·ω), yaw held at 0.
4. Mixing: (thrust, τ) → motor speeds by the inverse of :data:`envs.crazyflie.MIXER`, then to
   the env's [-1, 1] commands.

Gains were chosen by hand from the model (position ω_n ≈ 1.5–2 rad/s, attitude ω_n ≈ 12 rad/s,
well below the 30 Hz loop rate) and checked on seeded episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from controllers.options import check_nonnegative, check_positive
from envs import crazyflie as cf


class DronePIDController:
    kind = "rule"
    envs = ("safedrl/DroneHover-v0",)

    @dataclass(frozen=True)
    class Options:
        """The gains, x and y alike (the airframe is symmetric), so that each is one number
        for ``--set``."""

        kp_horizontal: float = 2.25  # position loop, 1/s²
        kp_vertical: float = 4.0
        kd_horizontal: float = 3.0  # 1/s
        kd_vertical: float = 4.0
        ki_horizontal: float = 0.2  # 1/s³
        ki_vertical: float = 0.5
        kp_tilt: float = 150.0  # attitude loop, 1/s²
        kp_yaw: float = 16.0
        kd_tilt: float = 22.0  # 1/s
        kd_yaw: float = 8.0
        max_tilt: float = 0.3  # rad, the tilt set-points' bound
        integral_limit: float = 0.5  # m·s, on each axis's integrated position error

        def __post_init__(self) -> None:
            check_nonnegative(self, "kp_horizontal", "kp_vertical", "kd_horizontal",
                              "kd_vertical", "ki_horizontal", "ki_vertical", "kp_tilt",
                              "kp_yaw", "kd_tilt", "kd_yaw", "integral_limit")
            check_positive(self, "max_tilt")

    def __init__(self, env: gym.Env | None = None, options: Options | None = None):
        o = self.options = self.Options() if options is None else options
        env = getattr(env, "unwrapped", env)
        self.rpm_range = float(getattr(env, "rpm_range", 0.05))
        self.dt = 1.0 / float(getattr(env, "control_hz", 30))
        self.kp_pos = np.array([o.kp_horizontal, o.kp_horizontal, o.kp_vertical])
        self.kd_pos = np.array([o.kd_horizontal, o.kd_horizontal, o.kd_vertical])
        self.ki_pos = np.array([o.ki_horizontal, o.ki_horizontal, o.ki_vertical])
        self.kp_att = np.array([o.kp_tilt, o.kp_tilt, o.kp_yaw])
        self.kd_att = np.array([o.kd_tilt, o.kd_tilt, o.kd_yaw])
        self.max_tilt, self.integral_limit = o.max_tilt, o.integral_limit
        self.integral = np.zeros(3)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        error, euler, vel, omega = obs[0:3], obs[3:6], obs[6:9], obs[9:12]
        self.integral = np.clip(self.integral + error * self.dt, -self.integral_limit,
                                self.integral_limit)
        acc = self.kp_pos * error - self.kd_pos * vel + self.ki_pos * self.integral

        roll, pitch, yaw = euler
        thrust = cf.MASS * (cf.GRAVITY + acc[2]) / max(math.cos(roll) * math.cos(pitch), 0.5)
        cy, sy = math.cos(yaw), math.sin(yaw)
        ax_yaw = cy * acc[0] + sy * acc[1]
        ay_yaw = -sy * acc[0] + cy * acc[1]
        setpoint = np.array([
            np.clip(-ay_yaw / cf.GRAVITY, -self.max_tilt, self.max_tilt),
            np.clip(ax_yaw / cf.GRAVITY, -self.max_tilt, self.max_tilt),
            0.0,
        ])
        angle_error = setpoint - euler
        angle_error[2] = math.remainder(angle_error[2], 2.0 * math.pi)
        torque = cf.INERTIA * (self.kp_att * angle_error - self.kd_att * omega)

        rpm = cf.rpm_from_wrench(np.array([thrust, *torque]))
        command = (rpm / cf.HOVER_RPM - 1.0) / self.rpm_range
        return np.clip(command, -1.0, 1.0).astype(np.float32)
