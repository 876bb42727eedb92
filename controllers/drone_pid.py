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
from typing import Any

import gymnasium as gym
import numpy as np

from envs import crazyflie as cf


class DronePIDController:
    kind = "rule"
    envs = ("safedrl/DroneHover-v0",)

    def __init__(self, env: gym.Env | None = None, kp_pos: tuple = (2.25, 2.25, 4.0),
                 kd_pos: tuple = (3.0, 3.0, 4.0), ki_pos: tuple = (0.2, 0.2, 0.5),
                 kp_att: tuple = (150.0, 150.0, 16.0), kd_att: tuple = (22.0, 22.0, 8.0),
                 max_tilt: float = 0.3, integral_limit: float = 0.5):
        self.rpm_range = float(getattr(env, "rpm_range", 0.05))
        self.dt = 1.0 / float(getattr(env, "control_hz", 30))
        self.kp_pos, self.kd_pos, self.ki_pos = map(np.asarray, (kp_pos, kd_pos, ki_pos))
        self.kp_att, self.kd_att = np.asarray(kp_att), np.asarray(kd_att)
        self.max_tilt, self.integral_limit = max_tilt, integral_limit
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
