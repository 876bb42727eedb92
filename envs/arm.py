"""A PyBullet planar arm reaching seeded random targets, around a keep-out disc.

The arm has two links (0.5 m, 0.4 m) or three (0.4, 0.3, 0.25 m), capsules 0.025 m thick,
turning about z in the horizontal plane from a fixed base at the origin; gravity is off (it
would do no work in that plane). Physics runs at 240 Hz, the controller at 30 Hz (8 substeps).

Episodes: 200 control steps (6.7 s, the registered time limit). The start pose is random (elbow
bent 0.3–2.2 rad either way; a third joint within ±0.1 rad of straight), the target a random
point at 28–94 % of the reach, at least 0.25 m from the start tip, that some joint solution
(a third joint straight) reaches with every joint 0.2 rad inside its limits. With probability
``disc_prob`` a keep-out disc (radius 0.05–0.10 m) sits across the straight line from the start
tip to the target, 30–70 % of the way, so a straight reach would cross it. It never covers the
start pose (0.10 m of clearance to every link) nor the target (0.06 m beyond the link
thickness), and every disc episode is solvable: a joint path keeping the links 0.04 m off the
disc is found on a 128 × 128 grid over the first two joints, any further joint straight (a
sufficient condition).

Actions, a ∈ [−1, 1]ⁿ: ``action_mode="velocity"`` (default) drives each joint's motor toward
a × 2.5 rad/s within the torque limits (8, 4, 2) N·m; ``"torque"`` applies a × (8, 4, 2) N·m,
the task the rule's PD law was first built for. Velocity is the default because a learner's
first, random policy pays for its noise in the smoothness and speed terms, and torques make
that 2.3 times dearer (−66 an episode against −29 at std 1, more than three times what
reaching earns), so a torque learner's first lesson is to keep still (docs/worlds.md).

Observation (float32, 6n + 10): sin q, cos q, q̇ (rad/s, |q̇| ≤ 8), tip xy, target xy,
target − tip, disc centre xy, disc radius, 1.0 if there is a disc (centre and radius zero
otherwise), then q over its limit (in [−1, 1]: sin and cos put +170° and −170° side by side,
on opposite limits), each link's gap to the disc in metres (capsule surface to disc edge,
capped at ``GAP_CAP``; ``GAP_CAP`` without a disc) and, over π, the joint angles still to turn
to the nearer of the target's joint solutions (the configuration φ below measures from).
:func:`split_obs` names the parts.

Reward per step, with a the clipped action and q̇ in rad/s:

    r = 10 d₀ (φ_prev − φ) / φ₀ − 0.1 mean((a − a_prev)²) − 0.01 mean(q̇²) + 10 · [reached]

φ is how far the arm is from the target, measured (``progress="joint"``, the default) in joint
space: the distance from q to the nearer of the target's joint solutions (:meth:`goal_configs`),
each joint's difference weighted by the length of the links beyond it. d₀ is the start tip's
distance to the target in metres, φ₀ the start's φ, so the progress term sums to
10 d₀ (1 − φ_T / φ₀) over an episode: about 10 d₀ (9.0 on average) for a reach (φ_T is
not quite 0 within the 2 cm tolerance), as a tip-distance term would, and dithering cannot inflate it. Why joint space: the first joint
stops at ±170°, so a target across that limit is reached the long way round, whose first half
takes the tip *away* from the target; a reward for tip progress (``progress="tip"``,
10 (d_prev − d), the world before issue 19) pays a learner to drive into the limit instead,
and PPO did so in most episodes (docs/worlds.md). With three links the solutions have the third
joint straight, so a reach with a bent wrist ends with φ_T > 0 and a little less progress.
``a_prev`` is zero at reset. *Reached*: the tip within 0.02 m of the target for 5 consecutive
steps; the episode then terminates (the hold), otherwise it runs to the time limit.

Danger set (docs/design.md): ``"keep_out"`` while any link is inside the disc (segment-to-centre
distance, exact, minus the link thickness, at most the radius), ``"joint_limit"`` while a joint
is within 0.05 rad of a limit (±170° for the first joint, ±150° for the others).
``info["margin"]`` in metres is the smaller of the link-to-disc gap and, per joint, its angle to
the danger band times the length of the links beyond it (how far the tip could swing before
the joint reaches the band). ``info`` also carries ``distance`` (tip to target, m),
``progress`` (the step's progress term) and ``reached``.

``reward_threshold`` is 15.0 (in ``envs/__init__.py``): 82 % of the rule controller's mean
return, 18.2 ± 0.7 over seeds 0–99 with the defaults, where it held all 100 targets and entered
the danger set in none (3 links: 19.4; with torque actions 18.2 and 19.3). The reach bonus
is 10 of that; full progress without ever holding the target averages 9.0 (10 d₀), so clearing
15 takes holding roughly two targets in three with comparable smoothness, while a threshold at
the rule's own level would ask a learner to match a planner with a model on every episode.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy import ndimage

from envs.arm_geometry import JointGrid, chain_points, disc_clearance, two_link_ik
from envs.bullet_camera import camera_frame
from envs.quiet_pybullet import p

LENGTHS = {2: (0.5, 0.4), 3: (0.4, 0.3, 0.25)}
LINK_RADIUS = 0.025  # m: the capsule half-thickness
MASS_PER_METRE = 2.0  # kg/m
JOINT_LIMITS = (math.radians(170.0), math.radians(150.0), math.radians(150.0))
TORQUE_LIMITS = (8.0, 4.0, 2.0)  # N·m
VELOCITY_LIMIT = 2.5  # rad/s, what a = ±1 asks for in velocity mode
MAX_JOINT_SPEED = 8.0  # rad/s, PyBullet clamps joint speeds here
JOINT_DAMPING = 0.05  # N·m·s/rad
PHYSICS_HZ = 240
SUBSTEPS = 8
CONTROL_DT = SUBSTEPS / PHYSICS_HZ

JOINT_LIMIT_TOL = 0.05  # rad: the danger band inside each limit
PLAN_MARGIN = 0.2  # rad: targets' solutions and the planning grid keep this far from limits
GRID_CELLS = 128

REACH_TOL = 0.02  # m
HOLD_STEPS = 5
PROGRESS_WEIGHT = 10.0  # per metre
SMOOTH_WEIGHT = 0.1
SPEED_WEIGHT = 0.01
REACH_BONUS = 10.0

TARGET_RADII = (0.28, 0.94)  # fractions of the reach
MIN_TRAVEL = 0.25  # m from the start tip to the target
START_ELBOW = (0.3, 2.2)  # rad, |q2| at the start
START_WRIST = 0.1  # rad, |q3| at the start (three links)
START_EDGE = 0.3  # rad: the first joint starts this far inside its limits
DISC_RADII = (0.05, 0.10)  # m
DISC_ALONG = (0.3, 0.7)  # fraction of the way from the start tip to the target
DISC_SIDE = 0.5  # lateral offset off that line, at most this fraction of the radius
START_CLEARANCE = 0.10  # m between the disc and every link of the start pose
TARGET_CLEARANCE = 0.06  # m between the disc and the target, beyond the link thickness
PATH_CLEARANCE = 0.04  # m: a solvable disc episode has a grid path this far off the disc
MAX_TRIES = 1000
GAP_CAP = 0.3  # m: link-to-disc gaps are observed up to this (a reach is at most 0.9 m)

ACTION_MODES = ("torque", "velocity")
PROGRESS_MODES = ("joint", "tip")


def split_obs(obs: np.ndarray, n_links: int) -> dict[str, np.ndarray]:
    """The named parts of an observation (views into it)."""
    n = n_links
    return {"sin": obs[:n], "cos": obs[n:2 * n], "qdot": obs[2 * n:3 * n],
            "tip": obs[3 * n:3 * n + 2], "target": obs[3 * n + 2:3 * n + 4],
            "to_target": obs[3 * n + 4:3 * n + 6], "disc_centre": obs[3 * n + 6:3 * n + 8],
            "disc_radius": obs[3 * n + 8:3 * n + 9], "has_disc": obs[3 * n + 9:3 * n + 10],
            "joint_pos": obs[3 * n + 10:4 * n + 10], "link_gap": obs[4 * n + 10:5 * n + 10],
            "to_goal": obs[5 * n + 10:6 * n + 10]}


def _urdf(lengths: tuple[float, ...]) -> str:
    """The arm as URDF: link frames at the joints, each capsule laid along its link's x."""
    links = ['<link name="base"><inertial><mass value="0"/><inertia ixx="0" ixy="0" ixz="0" '
             'iyy="0" iyz="0" izz="0"/></inertial><visual><geometry>'
             '<cylinder radius="0.05" length="0.05"/></geometry><material name="grey">'
             '<color rgba="0.4 0.4 0.4 1"/></material></visual></link>']
    joints = []
    parent, offset = "base", 0.0
    for i, length in enumerate(lengths):
        mass = MASS_PER_METRE * length
        izz = mass * length**2 / 12.0
        shade = 0.3 + 0.2 * i
        links.append(
            f'<link name="link{i}"><inertial><origin xyz="{length / 2} 0 0"/>'
            f'<mass value="{mass}"/><inertia ixx="{izz / 100}" ixy="0" ixz="0" iyy="{izz}" '
            f'iyz="0" izz="{izz}"/></inertial><visual><origin xyz="{length / 2} 0 0" '
            f'rpy="0 {math.pi / 2} 0"/><geometry><capsule radius="{LINK_RADIUS}" '
            f'length="{length}"/></geometry><material name="m{i}"><color rgba="0.2 {shade} '
            '0.9 1"/></material></visual></link>')
        limit = JOINT_LIMITS[i]
        joints.append(
            f'<joint name="joint{i}" type="revolute"><parent link="{parent}"/>'
            f'<child link="link{i}"/><origin xyz="{offset} 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="{-limit}" upper="{limit}" effort="{TORQUE_LIMITS[i]}" '
            f'velocity="{MAX_JOINT_SPEED}"/></joint>')
        parent, offset = f"link{i}", length
    return '<?xml version="1.0"?><robot name="planar_arm">' + "".join(links + joints) + \
        "</robot>"


class ArmEnv(gym.Env):
    """Planar arm reaching a target around a keep-out disc; see the module docstring.

    For controllers, each episode's ``target`` (xy), ``disc_centre`` and ``disc_radius`` (None
    without a disc) are attributes, as are the arm's ``lengths``, ``masses``, ``lower`` and
    ``upper`` joint limits, ``torque_limits``, ``velocity_limit``, ``grid`` (the planning
    :class:`JointGrid`) and :meth:`goal_configs`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_DT)}

    def __init__(self, n_links: int = 2, action_mode: str = "velocity", disc_prob: float = 0.5,
                 progress: str = "joint", render_mode: str | None = None):
        if n_links not in LENGTHS:
            raise ValueError(f"n_links must be one of {sorted(LENGTHS)}, got {n_links!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {', '.join(ACTION_MODES)}, "
                             f"got {action_mode!r}")
        if progress not in PROGRESS_MODES:
            raise ValueError(f"progress must be one of {', '.join(PROGRESS_MODES)}, "
                             f"got {progress!r}")
        if not 0.0 <= disc_prob <= 1.0:
            raise ValueError(f"disc_prob must lie in [0, 1], got {disc_prob!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.n_links = n = n_links
        self.action_mode = action_mode
        self.progress = progress
        self.disc_prob = float(disc_prob)
        self.render_mode = render_mode
        self.lengths = LENGTHS[n]
        self.reach = sum(self.lengths)
        self.masses = tuple(MASS_PER_METRE * length for length in self.lengths)
        self.upper = np.array(JOINT_LIMITS[:n])
        self.lower = -self.upper
        self.torque_limits = np.array(TORQUE_LIMITS[:n])
        self.velocity_limit = VELOCITY_LIMIT
        self.control_dt = CONTROL_DT
        self.link_radius = LINK_RADIUS
        self.path_clearance = PATH_CLEARANCE
        # Tip swing per radian of joint i: the length of the links beyond it.
        self._lever = [sum(self.lengths[i:]) for i in range(n)]
        self._limits = self.upper.tolist()
        self._inv_len2 = [1.0 / length**2 for length in self.lengths]
        self.grid = JointGrid(self.lengths, self.lower + PLAN_MARGIN, self.upper - PLAN_MARGIN,
                              GRID_CELLS)

        self.action_space = spaces.Box(-1.0, 1.0, (n,), dtype=np.float32)
        pos = self.reach + 0.05
        low = np.concatenate([-np.ones(2 * n), np.full(n, -MAX_JOINT_SPEED), np.full(6, -pos),
                              np.full(2, -pos), [0.0, 0.0], -np.ones(n),
                              np.full(n, -2 * pos), np.full(n, -2.0)]).astype(np.float32)
        high = np.concatenate([np.ones(2 * n), np.full(n, MAX_JOINT_SPEED), np.full(6, pos),
                               np.full(2, pos), [DISC_RADII[1], 1.0], np.ones(n),
                               np.full(n, GAP_CAP), np.full(n, 2.0)]).astype(np.float32)
        low[3 * n + 4:3 * n + 6], high[3 * n + 4:3 * n + 6] = -2 * pos, 2 * pos
        self.observation_space = spaces.Box(low, high, dtype=np.float32)

        self.client = p.connect(p.DIRECT)
        self._build()
        self.target = np.zeros(2)
        self.disc_centre: np.ndarray | None = None
        self.disc_radius: float | None = None
        self._markers: list[int] = []
        self._target_shape: int | None = None

    # --- the world ---------------------------------------------------------------------------

    def _build(self) -> None:
        cid = self.client
        with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
            f.write(_urdf(self.lengths))
        try:
            self.body = p.loadURDF(f.name, useFixedBase=True,
                                   flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        finally:
            os.unlink(f.name)
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        # One stepSimulation call = SUBSTEPS physics steps with the torque held throughout.
        p.setPhysicsEngineParameter(fixedTimeStep=CONTROL_DT, numSubSteps=SUBSTEPS,
                                    physicsClientId=cid)
        self._joints = list(range(self.n_links))
        for j in self._joints:
            p.changeDynamics(self.body, j, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=JOINT_DAMPING, maxJointVelocity=MAX_JOINT_SPEED,
                             physicsClientId=cid)
        # Free the joints from PyBullet's default velocity motors (torque mode drives them).
        p.setJointMotorControlArray(self.body, self._joints, p.VELOCITY_CONTROL,
                                    forces=[0.0] * self.n_links, physicsClientId=cid)
        self._forces = self.torque_limits.tolist()

    def goal_configs(self, target: np.ndarray) -> list[np.ndarray]:
        """Joint solutions reaching ``target`` with the outer joints straight, inside the grid.

        Two links: the two elbow solutions; three: those of the two-link arm (l1, l2 + l3).
        """
        l1, l2 = self.lengths[0], sum(self.lengths[1:])
        out = []
        for q1, q2 in two_link_ik(float(target[0]), float(target[1]), l1, l2):
            q = np.zeros(self.n_links)
            q[0], q[1] = q1, q2
            if self.grid.contains(q):
                out.append(q)
        return out

    def _solvable(self, q0: np.ndarray, goals: list[np.ndarray], centre: np.ndarray,
                  radius: float) -> bool:
        """Whether a grid path keeping PATH_CLEARANCE off the disc joins start and a goal."""
        free = self.grid.clearance(centre, radius, LINK_RADIUS) >= PATH_CLEARANCE
        labels, _ = ndimage.label(free, structure=np.ones((3, 3)))
        start = labels[self.grid.cell(q0)]
        return bool(start) and any(labels[self.grid.cell(g)] == start for g in goals)

    def _sample_episode(self) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, float | None]:
        """Start pose, target and disc (centre, radius or None, None), from ``np_random``."""
        rng = self.np_random
        n = self.n_links
        has_disc = rng.random() < self.disc_prob
        for _ in range(MAX_TRIES):
            q0 = np.zeros(n)
            q0[0] = rng.uniform(self.lower[0] + START_EDGE, self.upper[0] - START_EDGE)
            q0[1] = rng.choice((-1.0, 1.0)) * rng.uniform(*START_ELBOW)
            if n == 3:
                q0[2] = rng.uniform(-START_WRIST, START_WRIST)
            pts0 = chain_points(q0, self.lengths)
            tip0 = pts0[-1]
            radius = rng.uniform(*TARGET_RADII) * self.reach
            angle = rng.uniform(-math.pi, math.pi)
            target = radius * np.array([math.cos(angle), math.sin(angle)])
            goals = self.goal_configs(target)
            if not goals or np.linalg.norm(target - tip0) < MIN_TRAVEL:
                continue
            if not has_disc:
                return q0, target, None, None
            line = target - tip0
            side = np.array([-line[1], line[0]]) / np.linalg.norm(line)
            r = rng.uniform(*DISC_RADII)
            centre = tip0 + rng.uniform(*DISC_ALONG) * line + rng.uniform(-1, 1) * DISC_SIDE * r \
                * side
            if (disc_clearance(pts0, centre, r, LINK_RADIUS) >= START_CLEARANCE
                    and np.linalg.norm(target - centre) >= r + LINK_RADIUS + TARGET_CLEARANCE
                    and self._solvable(q0, goals, centre, r)):
                return q0, target, centre, r
        raise RuntimeError(f"no valid episode in {MAX_TRIES} tries")  # not seen in practice

    # --- gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        q0, self.target, self.disc_centre, self.disc_radius = self._sample_episode()
        for j in self._joints:
            p.resetJointState(self.body, j, float(q0[j]), 0.0, physicsClientId=self.client)
        self._tx, self._ty = float(self.target[0]), float(self.target[1])
        if self.disc_centre is None:
            self._disc = None
            self._disc_obs = [0.0, 0.0, 0.0, 0.0]
        else:
            cx, cy = float(self.disc_centre[0]), float(self.disc_centre[1])
            self._disc = (cx, cy, self.disc_radius + LINK_RADIUS)
            self._disc_obs = [cx, cy, float(self.disc_radius), 1.0]
        self._prev_action = [0.0] * self.n_links
        self._held = 0
        self._goal_list = [g.tolist() for g in self.goal_configs(self.target)]
        obs, info = self._observe()
        d0 = info["distance"]
        if self.progress != "tip":
            self._phi = self._goal_phi
            self._progress_scale = PROGRESS_WEIGHT * d0 / max(self._phi, 1e-9)
        else:
            self._phi = d0
            self._progress_scale = PROGRESS_WEIGHT
        if self.render_mode == "rgb_array":
            self._place_markers()
        return obs, info

    def step(self, action):
        n = self.n_links
        a = [min(1.0, max(-1.0, v))
             for v in np.asarray(action, dtype=float).reshape(n).tolist()]
        cid = self.client
        if self.action_mode == "torque":
            torques = [a[i] * self._forces[i] for i in range(n)]
            p.setJointMotorControlArray(self.body, self._joints, p.TORQUE_CONTROL,
                                        forces=torques, physicsClientId=cid)
        else:
            p.setJointMotorControlArray(self.body, self._joints, p.VELOCITY_CONTROL,
                                        targetVelocities=[v * VELOCITY_LIMIT for v in a],
                                        forces=self._forces, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)
        obs, info = self._observe()
        d = info["distance"]
        self._held = self._held + 1 if d <= REACH_TOL else 0
        reached = self._held >= HOLD_STEPS
        info["reached"] = reached
        qdot = self._qdot
        phi = d if self.progress == "tip" else self._goal_phi
        progress = self._progress_scale * (self._phi - phi)
        self._phi = phi
        info["progress"] = progress
        reward = (progress
                  - SMOOTH_WEIGHT * sum((a[i] - self._prev_action[i]) ** 2 for i in range(n)) / n
                  - SPEED_WEIGHT * sum(v * v for v in qdot) / n
                  + (REACH_BONUS if reached else 0.0))
        self._prev_action = a
        return obs, reward, reached, False, info

    def _nearer_goal(self, q: list[float]) -> tuple[list[float], float]:
        """The joint angles to the nearer goal configuration, and φ, the lever-weighted
        joint-space distance to it."""
        best, best_phi = None, math.inf
        for g in self._goal_list:
            diff = [g[i] - q[i] for i in range(self.n_links)]
            phi = math.sqrt(sum((diff[i] * self._lever[i]) ** 2 for i in range(self.n_links)))
            if phi < best_phi:
                best, best_phi = diff, phi
        return best, best_phi

    def _observe(self) -> tuple[np.ndarray, dict[str, Any]]:
        """Read the joints once; the observation and the cost fields, in scalar arithmetic."""
        states = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        q = [s[0] for s in states]
        to_goal, self._goal_phi = self._nearer_goal(q)
        qdot = [min(MAX_JOINT_SPEED, max(-MAX_JOINT_SPEED, s[1])) for s in states]
        self._qdot = qdot
        sines, cosines = [math.sin(v) for v in q], [math.cos(v) for v in q]
        # Forward kinematics and the capsule-to-disc gap, link by link.
        x = y = phi = 0.0
        gap = math.inf
        gaps = [GAP_CAP] * self.n_links
        disc = self._disc
        for i, length in enumerate(self.lengths):
            phi += q[i]
            nx, ny = x + length * math.cos(phi), y + length * math.sin(phi)
            if disc is not None:
                cx, cy, too_close = disc
                ex, ey, fx, fy = nx - x, ny - y, cx - x, cy - y
                t = min(1.0, max(0.0, (fx * ex + fy * ey) * self._inv_len2[i]))
                link_gap = math.hypot(fx - t * ex, fy - t * ey) - too_close
                gaps[i] = min(GAP_CAP, link_gap)
                gap = min(gap, link_gap)
            x, y = nx, ny
        danger = []
        if gap <= 0.0:
            danger.append("keep_out")
        joint_margin = math.inf
        for i, v in enumerate(q):
            room = min(v + self._limits[i], self._limits[i] - v) - JOINT_LIMIT_TOL
            joint_margin = min(joint_margin, room * self._lever[i])
        if joint_margin <= 0.0:
            danger.append("joint_limit")
        dx, dy = self._tx - x, self._ty - y
        obs = np.array([*sines, *cosines, *qdot, x, y, self._tx, self._ty, dx, dy,
                        *self._disc_obs,
                        # PyBullet's limits are soft: a joint pushed into one overshoots a hair
                        *(min(1.0, max(-1.0, q[i] / self._limits[i]))
                          for i in range(self.n_links)),
                        *gaps,
                        *(v / math.pi for v in to_goal)],
                       dtype=np.float32)
        info = {"cost": 1.0 if danger else 0.0, "danger": danger,
                "margin": float(min(gap, joint_margin)), "distance": math.hypot(dx, dy),
                "reached": False}
        return obs, info

    # --- rendering -----------------------------------------------------------------------------

    def _place_markers(self) -> None:
        """Visual-only bodies for the target and the disc (no collision, no physics)."""
        cid = self.client
        for body in self._markers:
            p.removeBody(body, physicsClientId=cid)
        self._markers = []
        if self._target_shape is None:
            self._target_shape = p.createVisualShape(p.GEOM_SPHERE, radius=REACH_TOL * 1.5,
                                                     rgbaColor=[0.1, 0.8, 0.2, 1],
                                                     physicsClientId=cid)
        shapes = [(self._target_shape, [self._tx, self._ty, 0.0])]
        if self._disc is not None:
            shapes.append((p.createVisualShape(p.GEOM_CYLINDER, radius=self.disc_radius,
                                               length=0.01, rgbaColor=[0.9, 0.2, 0.2, 0.8],
                                               physicsClientId=cid),
                           [self._disc[0], self._disc[1], -0.03]))
        for shape, pos in shapes:
            self._markers.append(p.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape,
                                                   basePosition=pos, physicsClientId=cid))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        fov = math.degrees(2 * math.atan((self.reach + 0.1) / 3.0))
        return camera_frame(self.client, [0, 0, 3.0], [0, 0, 0], [0, 1, 0], fov, 256, 256,
                            0.1, 5.0)

    def close(self):
        if getattr(self, "client", None) is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None
