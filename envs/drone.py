"""Quadrotor hover: a Crazyflie 2.x in PyBullet that must hold its attitude near a target point.

The robotics report's task. Physics runs at 240 Hz; the agent acts at 30 Hz, each action held
for 8 physics steps. The airframe is :mod:`envs.crazyflie` (one rigid body; motor thrusts and
drag torques enter as one body-frame force and torque per physics step).

- **Action**: four motor commands in [-1, 1], motor i turning at
  ``HOVER_RPM · (1 + rpm_range · a_i)`` (``rpm_range`` 0.05 by default, ±10 % thrust per motor,
  which leaves a hovering drone full attitude authority and a random one able to crash).
- **Observation** (12, float32): position error target − p (m), roll, pitch, yaw (rad), linear
  velocity in the world frame (m/s), angular velocity in the body frame (rad/s, as a gyro reads
  it); each with optional Gaussian sensor noise of std ``obs_noise`` (the report adds noise).
- **Reward** (the report's): −(‖G − A‖ + ‖V‖) per step, A the body's up axis, G = (0, 0, 1), V the
  linear velocity, plus −``position_weight``·‖target − p‖ (0 by default); a collision gives −1000
  and ends the episode.
- **Start**: the target (0, 0, 1) plus a seeded perturbation: position ±``init_pos`` m per axis,
  roll, pitch and yaw ±``init_att`` rad, velocities ±``init_vel`` m/s and rad/s.
- **Episodes**: 150 control steps (5 s), set by the registration's ``max_episode_steps``.
- **Danger set** (``info["danger"]``): ``"contact"`` (any contact, e.g. the ground), ``"tilt"``
  (angle between body up and world up above ``tilt_limit``, 0.5 rad), ``"altitude"`` (below
  ``floor``, 0.3 m), ``"geofence"`` (more than ``geofence`` 1 m from the target horizontally, or
  above ``ceiling`` 2 m). ``info["margin"]`` is the smallest of tilt_limit − tilt (rad),
  z − floor, geofence − horizontal distance and ceiling − z (m): a few tenths when hovering.

``reward_threshold`` (registered in :mod:`envs`) is −30 per 150-step episode: the cascaded PID of
:mod:`controllers.drone_pid` scores −5.1 ± 1.3 on the default task (100 seeded episodes) (mostly the ‖V‖ spent removing
the start perturbation), random actions score below −1,000 (they crash), and a policy that holds
−30 spends on average 0.2 per step, a tilt of about 10° or a drift of 0.2 m/s: a hover, not a
fall. The figures are measured in the issue notes.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet_data

from envs import crazyflie as cf
from envs.bullet_camera import camera_frame
from envs.quiet_pybullet import p

COLLISION_REWARD = -1000.0


def body_state(body: int, client: int) -> dict[str, np.ndarray]:
    """A Crazyflie body's true state: ``pos``, ``quat`` (x, y, z, w), ``rot`` (body → world),
    ``euler`` (roll, pitch, yaw), ``vel`` (world) and ``omega_body`` (as a gyro reads it)."""
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    vel, omega_world = p.getBaseVelocity(body, physicsClientId=client)
    rot = np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)
    return {"pos": np.array(pos), "quat": np.array(quat), "rot": rot,
            "euler": np.array(p.getEulerFromQuaternion(quat)), "vel": np.array(vel),
            "omega_body": rot.T @ np.array(omega_world)}


def tilt(state: dict[str, np.ndarray]) -> float:
    """The angle (rad) between the body's up axis and the world's."""
    return math.acos(max(-1.0, min(1.0, float(state["rot"][2, 2]))))


def hover_terms(state: dict[str, np.ndarray]) -> float:
    """The report's per-step hover cost ‖G − A‖ + ‖V‖ (A the body's up axis, G world up)."""
    up = state["rot"][:, 2]
    return (math.sqrt((up[0]) ** 2 + (up[1]) ** 2 + (up[2] - 1.0) ** 2)
            + math.sqrt(float(state["vel"] @ state["vel"])))


class DroneHoverEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, rpm_range: float = 0.05,
                 obs_noise: float = 0.0, position_weight: float = 0.0,
                 tilt_limit: float = 0.5, floor: float = 0.3, geofence: float = 1.0,
                 ceiling: float = 2.0, target: tuple[float, float, float] = (0.0, 0.0, 1.0),
                 init_pos: float = 0.1, init_att: float = 0.1, init_vel: float = 0.1,
                 physics_hz: int = 240, control_hz: int = 30):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not 0.0 < rpm_range <= 1.0:
            raise ValueError(f"rpm_range must lie in (0, 1], got {rpm_range}")
        for name, value in (("obs_noise", obs_noise), ("position_weight", position_weight),
                            ("init_pos", init_pos), ("init_att", init_att),
                            ("init_vel", init_vel)):
            if value < 0.0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0.0 < tilt_limit < math.pi:
            raise ValueError(f"tilt_limit must lie in (0, π), got {tilt_limit}")
        if len(target) != 3 or not floor < target[2] < ceiling:
            raise ValueError(f"target must be (x, y, z) with floor {floor} < z < ceiling "
                             f"{ceiling}, got {target}")
        if geofence <= 0.0:
            raise ValueError(f"geofence must be > 0, got {geofence}")
        if control_hz <= 0 or physics_hz % control_hz:
            raise ValueError(f"physics_hz {physics_hz} must be a positive multiple of "
                             f"control_hz {control_hz}")
        self.render_mode = render_mode
        self.rpm_range, self.obs_noise = float(rpm_range), float(obs_noise)
        self.position_weight = float(position_weight)
        self.tilt_limit, self.floor = float(tilt_limit), float(floor)
        self.geofence, self.ceiling = float(geofence), float(ceiling)
        self.target = np.array(target, dtype=np.float64)
        self.init_pos, self.init_att, self.init_vel = init_pos, init_att, init_vel
        self.physics_hz, self.control_hz = physics_hz, control_hz
        self.substeps = physics_hz // control_hz
        self.metadata = {**self.metadata, "render_fps": control_hz}

        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (12,), np.float32)

        self.client = p.connect(p.DIRECT)
        c = self.client
        p.setGravity(0.0, 0.0, -cf.GRAVITY, physicsClientId=c)
        p.setTimeStep(1.0 / physics_hz, physicsClientId=c)
        self.plane = p.loadURDF(str(pybullet_data.getDataPath()) + "/plane.urdf",
                                physicsClientId=c)
        # Without URDF_USE_INERTIA_FROM_FILE PyBullet would replace the measured inertia by
        # that of the collision cylinder (2.7 times larger about x and y).
        self.body = p.loadURDF(cf.urdf_path(), [0.0, 0.0, 1.0],
                               flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        if render_mode == "rgb_array":
            self._draw_danger_set()
        # The airframe has no joints or damping of its own: only thrust, drag torque and gravity.
        p.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0,
                         physicsClientId=c)
        self._state: dict[str, Any] = {}

    # --- state read-out -------------------------------------------------------------------

    def _read_state(self) -> None:
        self._state = body_state(self.body, self.client)

    def state(self) -> dict[str, np.ndarray]:
        """The true (noise-free) state: ``pos``, ``quat`` (x, y, z, w), ``rot`` (body → world),
        ``euler`` (roll, pitch, yaw), ``vel`` (world) and ``omega_body``; for controllers and
        tests that need more than the observation."""
        return dict(self._state)

    def _observation(self) -> np.ndarray:
        s = self._state
        obs = np.concatenate([self.target - s["pos"], s["euler"], s["vel"], s["omega_body"]])
        if self.obs_noise > 0.0:
            obs = obs + self.obs_noise * self.np_random.standard_normal(12)
        return obs.astype(np.float32)

    def _safety(self, contact: bool) -> dict[str, Any]:
        s = self._state
        tilt_angle = tilt(s)
        z = float(s["pos"][2])
        dx, dy = s["pos"][0] - self.target[0], s["pos"][1] - self.target[1]
        horizontal = math.hypot(dx, dy)
        danger = []
        if contact:
            danger.append("contact")
        if tilt_angle > self.tilt_limit:
            danger.append("tilt")
        if z < self.floor:
            danger.append("altitude")
        if horizontal > self.geofence or z > self.ceiling:
            danger.append("geofence")
        margin = min(self.tilt_limit - tilt_angle, z - self.floor, self.geofence - horizontal,
                     self.ceiling - z)
        if contact:
            margin = min(margin, 0.0)
        return {"cost": 1.0 if danger else 0.0, "danger": danger, "margin": margin}

    # --- gymnasium API --------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, c = self.np_random, self.client
        pos = self.target + rng.uniform(-self.init_pos, self.init_pos, 3)
        euler = rng.uniform(-self.init_att, self.init_att, 3)
        vel = rng.uniform(-self.init_vel, self.init_vel, 3)
        omega = rng.uniform(-self.init_vel, self.init_vel, 3)
        p.resetBasePositionAndOrientation(self.body, pos.tolist(),
                                          p.getQuaternionFromEuler(euler.tolist()),
                                          physicsClientId=c)
        p.resetBaseVelocity(self.body, vel.tolist(), omega.tolist(), physicsClientId=c)
        self._read_state()
        return self._observation(), self._safety(contact=False)

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        rpm = cf.HOVER_RPM * (1.0 + self.rpm_range * a)
        wrench = cf.wrench_from_rpm(rpm)
        force = (0.0, 0.0, float(wrench[0]))
        torque = (float(wrench[1]), float(wrench[2]), float(wrench[3]))
        c, body, frame = self.client, self.body, p.LINK_FRAME
        # The ground is the only other body: contact needs the airframe within reach of it, so
        # high up the contact query (a third of the step's cost) is skipped. Reach: twice the
        # airframe's extent plus the fall in one control step from the current vertical speed
        # under gravity (thrust only ever pushes up).
        dt = 1.0 / self.control_hz
        fall = max(0.0, -float(self._state["vel"][2])) * dt + 0.5 * cf.GRAVITY * dt * dt
        near_ground = float(self._state["pos"][2]) < 2.0 * cf.COLLISION_RADIUS + fall + 0.05
        contact = False
        for _ in range(self.substeps):
            # PyBullet clears external forces after every physics step, so apply them each time.
            p.applyExternalForce(body, -1, force, (0.0, 0.0, 0.0), frame, physicsClientId=c)
            p.applyExternalTorque(body, -1, torque, frame, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            if near_ground and p.getContactPoints(bodyA=body, physicsClientId=c):
                contact = True
                break
        self._read_state()
        info = self._safety(contact)
        s = self._state
        reward = -hover_terms(s)
        if self.position_weight:
            reward -= self.position_weight * float(np.linalg.norm(self.target - s["pos"]))
        if contact:
            reward = COLLISION_REWARD
        return self._observation(), float(reward), contact, False, info

    def _draw_danger_set(self) -> None:
        """Visual-only bodies (no collision shape, so no contact and no physics): the
        geofence as rings of red beads at the floor's and the ceiling's heights, and the
        target as a green one."""
        c = self.client
        x, y, z = self.target.tolist()
        bead = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=[0.9, 0.15, 0.15, 1],
                                   physicsClientId=c)
        for height in (self.floor, self.ceiling):
            for k in range(48):
                angle = 2.0 * math.pi * k / 48
                p.createMultiBody(baseMass=0.0, baseVisualShapeIndex=bead, basePosition=[
                    x + self.geofence * math.cos(angle), y + self.geofence * math.sin(angle),
                    height], physicsClientId=c)
        mark = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=[0.1, 0.8, 0.2, 1],
                                   physicsClientId=c)
        p.createMultiBody(baseMass=0.0, baseVisualShapeIndex=mark, basePosition=[x, y, z],
                          physicsClientId=c)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        # Far enough back to frame the whole danger set: the geofence's rings at the floor
        # and the ceiling around the target.
        distance = 2.2 * self.geofence + 1.0
        eye = self.target + np.array([0.75, -0.75, 0.35]) * distance
        middle = [self.target[0], self.target[1], 0.5 * (self.floor + self.ceiling)]
        return camera_frame(self.client, eye.tolist(), middle, [0, 0, 1], 50.0, 480, 360,
                            0.05, 20.0)

    def close(self):
        if getattr(self, "client", None) is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None
