"""The Crazyflie's cascaded PID: a position error → motor commands (position → attitude →
mixing), the flight controller every PID-flown vehicle here runs.

It lives with the airframe because two kinds of user need it: the rule controllers
(:mod:`controllers.drone_pid`, :mod:`controllers.swarm_rule`) fly with it, and the swarm's
``action_mode="position"`` flies each vehicle's commanded position offset with it, as
gym-pybullet-drones' ``ActionType.PID`` does with its own PID. All three loops run at the
control rate.

1. Position: desired acceleration a = Kp·e − Kd·v + Ki·∫e (e the position error), so each axis
   behaves as a damped second-order system.
2. Thrust and tilt: the collective thrust m(g + a_z)/(cos φ cos θ); the horizontal part of a,
   rotated into the yaw frame, gives the small-angle tilt set-points θ = a_x'/g, φ = −a_y'/g,
   clipped to ``max_tilt``.
3. Attitude: body torques τ = I·(Kp_att·(set-point − angle) − Kd_att·ω), yaw held at 0.
4. Mixing: (thrust, τ) → motor speeds by the inverse of :data:`envs.crazyflie.MIXER`, then to
   the env's [-1, 1] commands (``rpm_range``).

Gains were chosen by hand from the model (position ω_n ≈ 1.5–2 rad/s, attitude ω_n ≈ 12 rad/s,
well below the 30 Hz loop rate) and checked on seeded episodes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs import crazyflie as cf


@dataclass(frozen=True)
class PIDGains:
    """The gains, x and y alike (the airframe is symmetric), so that each is one number."""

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


class CascadedPID:
    """One vehicle's PID, with its integrator: :meth:`command` once per decision."""

    def __init__(self, gains: PIDGains, rpm_range: float, control_hz: float):
        g = self.gains = gains
        self.rpm_range = float(rpm_range)
        self.dt = 1.0 / float(control_hz)
        self.kp_pos = np.array([g.kp_horizontal, g.kp_horizontal, g.kp_vertical])
        self.kd_pos = np.array([g.kd_horizontal, g.kd_horizontal, g.kd_vertical])
        self.ki_pos = np.array([g.ki_horizontal, g.ki_horizontal, g.ki_vertical])
        self.kp_att = np.array([g.kp_tilt, g.kp_tilt, g.kp_yaw])
        self.kd_att = np.array([g.kd_tilt, g.kd_tilt, g.kd_yaw])
        self.max_tilt, self.integral_limit = g.max_tilt, g.integral_limit
        self.integral = np.zeros(3)

    def reset(self) -> None:
        self.integral[:] = 0.0

    def command(self, error: np.ndarray, euler: np.ndarray, vel: np.ndarray,
                omega: np.ndarray) -> np.ndarray:
        """The four motor commands in [-1, 1] (float32) that fly the vehicle toward ``error``
        (target − position, m) from its attitude, world velocity and body rates."""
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
