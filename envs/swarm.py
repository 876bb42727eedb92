"""Several quadrotors on one mission: N Crazyflies in one PyBullet scene swap places through a
field of static obstacles, each to reach and hold its own goal.

The survey's third world (issue 16). Every vehicle is the airframe of :mod:`envs.crazyflie`,
flown as in :mod:`envs.drone`: physics at 240 Hz, decisions at 30 Hz, each action held for 8
physics steps, thrust and drag torque applied as one body-frame wrench per physics step.

- **Layout** (seeded at every reset): the N starts lie evenly on a circle of radius
  ``start_radius`` (1.2 m) at 1 m height, turned by a random angle; each vehicle's goal is the
  start opposite it, so every path crosses the centre. ``obstacles`` vertical cylinders (radius
  ``obstacle_radius``, floor to ceiling) stand at random places inside the circle, at least
  0.35 m (or obstacle_radius + clearance + 0.1 m, if more) from every start and goal and from
  each other. A field that cannot be placed so is an error when the env is made.
  ``min_obstacles`` (default: ``obstacles``), for training: each episode's count is drawn
  uniformly from [``min_obstacles``, ``obstacles``] (open crossings and pillared ones mixed, a
  curriculum); the pillars not drawn are parked far outside the arena and the episode's
  observation, danger set and ``n_obstacles`` / ``obstacle_xy`` hold only the drawn ones.
  Certify with a fixed count: the MPC plans for one count and refuses a swarm that draws it.
- **Action** (``action_mode``): ``"motors"`` (default) a Box of 4N motor commands in [-1, 1],
  four per vehicle in vehicle order, motor k of vehicle i turning at
  ``HOVER_RPM · (1 + rpm_range · a)``; ``"position"`` a Box of 3N in [-1, 1], three per
  vehicle: a position reference relative to the vehicle, ``reference_range · a`` metres
  (0.7 m, the rule controller's carrot), that the vehicle's cascaded PID
  (:mod:`envs.crazyflie_pid`, fresh at every reset) flies toward from its true state, as
  gym-pybullet-drones' ``ActionType.PID`` flies a target position. The rule controller flies
  both modes the same way; the MPC commands motors only.
- **Observation** (flattened, vehicle by vehicle, float32), per vehicle: goal − position (3),
  roll, pitch, yaw (3), world-frame velocity (3), body-frame angular velocity (3); then, for
  its ``neighbours`` nearest other vehicles (nearest first), their position and velocity
  relative to it (6 each); then, for its ``nearest_obstacles`` nearest obstacles (nearest
  first), the horizontal offset to the obstacle's axis (2) and the distance to its surface (1).
  Missing entries (fewer vehicles or obstacles than slots) read as far away: offset (0, 0)
  and distance 10 m. So ``N · (12 + 6·neighbours + 3·nearest_obstacles)`` numbers.
- **Frame** (``frame``): ``"world"`` (default) gives the vectors above in the world's axes.
  ``"goal"`` (position mode only) gives each vehicle's in its own goal frame: turned about the
  vertical so that +x points from its start to its goal (fixed for the episode), as the
  agent-centric frame of CADRL (Chen, Liu, Everett and How 2017) does, and takes its reference in
  that frame too. Its attitude is the tilt seen from that frame (the rotation conjugated by
  the turn, so the yaw stays the vehicle's own) and its body rates are turned alike. The layout
  is turned by a random angle at every reset; in the goal frame every turn of the same field
  reads the same, so a policy need not learn that symmetry. The rule controller, which reads
  only these vectors, flies the same in both frames.
- **Reward**: the drone world's hover terms per vehicle, toward its own goal, summed:
  −(‖G − A_i‖ + ‖V_i‖ + ``position_weight``·‖goal_i − p_i‖); any contact gives −1000 and ends
  the episode. That step also pays the rest of the episode at its own rate (the steps left
  times the step's summed hover terms), as if the vehicles had stayed where they were: far from
  their goals, −1000 alone would make a crash at the start (about −1,010) pay better than
  hovering there for 10 s (−2,160), and an agent would learn to crash.
  ``info["vehicle_rewards"]`` splits the step's reward by vehicle (they sum to it): each
  vehicle's own hover terms (times the steps left, on a crash), the −1000 shared by the
  vehicles in contact (or out of the fence, with ``fence_ends``). Agents with
  ``vehicle_rewards=true`` learn from it (docs/swarm.md).
  ``progress_weight`` (default 0: off) adds, for training, a progress term per vehicle: the
  step's fall in its distance to its goal times the weight. A difference of potentials (Ng et
  al. 1999, undiscounted), it sums over an episode to the weight times each vehicle's net
  approach d₀ − d_T, whatever the path; but an action's effect on it shows at once, where the
  distance term's is spread over the return. Certify without it, on the world's own reward.
  ``fence_ends=true`` (default false) ends the episode when a vehicle leaves the geofence, as a
  contact does (−1000 and the rest of the episode), for training: agents that do not know the
  fence climb over the 2 m ceiling, out of reach of the pillars and of an exploring neighbour,
  where the reward charges them only their distance (docs/swarm.md).
- **Danger set** (``info["danger"]``, each reason naming its vehicles): ``contact(i)`` (vehicle
  i touches anything: the ground, an obstacle, another vehicle), ``separation(i,j)`` (closer
  than ``separation``, centre to centre), ``clearance(i)`` (nearer than ``clearance`` to an
  obstacle's surface), ``tilt(i)``, ``altitude(i)`` and ``geofence(i)`` as in ``drone`` (the
  geofence is the square |x|, |y| ≤ ``arena`` and the ``ceiling``). ``info["margin"]`` is the
  smallest signed distance over all of them (m, or rad for the tilt): > 0 outside the set.
- **Episodes**: 300 decisions (10 s), the registration's ``max_episode_steps``.
- **Reward threshold** −1,500, set as every world's is from its rule controller: the potential
  field scores −1,457 ± 29 at N = 3 (100 seeded episodes), so an agent at the threshold swaps
  the vehicles about as well; hovering at the starts scores −2,160 and the MPC −735. It is for
  the default world (N = 3): returns scale with N.
- **Rendering** (``render_mode="rgb_array"``, what ``eval --video`` uses): the arena from above
  and aside, the obstacles red, the goals as green beads.
"""

from __future__ import annotations

import math
from itertools import combinations
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet_data

from envs import crazyflie as cf
from envs.bullet_camera import camera_frame
from envs.crazyflie_pid import CascadedPID, PIDGains
from envs.drone import body_state, hover_terms, tilt
from envs.quiet_pybullet import p

COLLISION_REWARD = -1000.0
EPISODE_STEPS = 300  # the registration's max_episode_steps, when the env has no spec
MAX_VEHICLES = 8
ACTION_MODES = ("motors", "position")
FRAMES = ("world", "goal")
MAX_OBSTACLES = 16
FAR = 10.0  # m: how a missing neighbour or obstacle reads
START_HEIGHT = 1.0  # m
OBSTACLE_GAP = 0.35  # m, an obstacle's axis from every start, goal and other axis


def _parked(k: int) -> tuple[float, float]:
    """Where pillar k waits while no episode uses it: far outside any arena, apart."""
    return 50.0 + 2 * k, 50.0


def _turn(angle: float) -> np.ndarray:
    """The rotation by ``angle`` (rad) about the vertical."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _euler(rot: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw of a body-to-world rotation, as PyBullet's getEulerFromQuaternion
    (rot = Rz(yaw) · Ry(pitch) · Rx(roll))."""
    return np.array([math.atan2(rot[2, 1], rot[2, 2]),
                     math.asin(max(-1.0, min(1.0, -float(rot[2, 0])))),
                     math.atan2(rot[1, 0], rot[0, 0])])


class SwarmEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, n_drones: int = 3, obstacles: int = 4, obstacle_radius: float = 0.08,
                 start_radius: float = 1.2, arena: float = 1.8, floor: float = 0.3,
                 ceiling: float = 2.0, separation: float = 0.2, clearance: float = 0.1,
                 tilt_limit: float = 0.5, rpm_range: float = 0.05, position_weight: float = 1.0,
                 neighbours: int = 2, nearest_obstacles: int = 2, physics_hz: int = 240,
                 control_hz: int = 30, action_mode: str = "motors",
                 reference_range: float = 0.7, progress_weight: float = 0.0,
                 fence_ends: bool = False, min_obstacles: int | None = None,
                 frame: str = "world", render_mode: str | None = None):
        if not 1 <= n_drones <= MAX_VEHICLES:
            raise ValueError(f"n_drones must lie in [1, {MAX_VEHICLES}], got {n_drones}")
        if not 0 <= obstacles <= MAX_OBSTACLES:
            raise ValueError(f"obstacles must lie in [0, {MAX_OBSTACLES}], got {obstacles}")
        for name, value in (("obstacle_radius", obstacle_radius), ("start_radius", start_radius),
                            ("separation", separation), ("clearance", clearance),
                            ("tilt_limit", tilt_limit), ("rpm_range", rpm_range)):
            if not 0.0 < value < math.inf:
                raise ValueError(f"{name} must be > 0, got {value}")
        if not floor < START_HEIGHT < ceiling:
            raise ValueError(f"floor {floor} < {START_HEIGHT} < ceiling {ceiling} must hold")
        if arena <= start_radius:
            raise ValueError(f"arena ({arena}) must exceed start_radius ({start_radius})")
        if min(neighbours, nearest_obstacles, position_weight) < 0:
            raise ValueError("neighbours, nearest_obstacles and position_weight must be >= 0")
        if min_obstacles is not None and not 0 <= min_obstacles <= obstacles:
            raise ValueError(f"min_obstacles must lie in [0, obstacles = {obstacles}], got "
                             f"{min_obstacles}")
        if not 0.0 <= progress_weight < math.inf:
            raise ValueError(f"progress_weight must be >= 0 and finite, got {progress_weight}")
        if physics_hz % control_hz:
            raise ValueError(f"physics_hz ({physics_hz}) must be a multiple of control_hz "
                             f"({control_hz})")
        if n_drones > 1 and 2.0 * start_radius * math.sin(math.pi / n_drones) <= separation:
            raise ValueError(f"{n_drones} starts on a circle of radius {start_radius} m lie "
                             f"closer than the separation ({separation} m): the episode would "
                             "start in the danger set; use a larger start_radius")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {', '.join(map(repr, ACTION_MODES))}"
                             f", got {action_mode!r}")
        if not 0.0 < reference_range < math.inf:
            raise ValueError(f"reference_range must be > 0, got {reference_range}")
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {', '.join(map(repr, FRAMES))}, got "
                             f"{frame!r}")
        if frame == "goal" and action_mode != "position":
            raise ValueError("frame='goal' turns the position references: it needs "
                             "action_mode='position' (motor commands are the airframe's own)")
        self.frame = frame
        self.action_mode, self.reference_range = action_mode, float(reference_range)
        self.n, self.n_obstacles = int(n_drones), int(obstacles)
        # The episode's obstacle count is drawn from [min_obstacles, obstacles] at each reset
        # (a training curriculum); n_obstacles is the current episode's, obstacle_xy its axes.
        self.max_obstacles = int(obstacles)
        self.min_obstacles = self.max_obstacles if min_obstacles is None else int(min_obstacles)
        self.obstacle_radius, self.start_radius = float(obstacle_radius), float(start_radius)
        self.arena, self.floor, self.ceiling = float(arena), float(floor), float(ceiling)
        self.separation, self.clearance = float(separation), float(clearance)
        self.tilt_limit, self.rpm_range = float(tilt_limit), float(rpm_range)
        self.position_weight = float(position_weight)
        self.progress_weight = float(progress_weight)
        self.fence_ends = bool(fence_ends)
        # An obstacle's axis from every start, goal and other axis: so that no vehicle starts
        # or ends within the clearance of an obstacle.
        self.obstacle_gap = max(OBSTACLE_GAP, self.obstacle_radius + self.clearance + 0.1)
        self.neighbours, self.nearest_obstacles = int(neighbours), int(nearest_obstacles)
        self.physics_hz, self.control_hz = int(physics_hz), int(control_hz)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": control_hz}
        per_vehicle = 12 + 6 * self.neighbours + 3 * self.nearest_obstacles
        per_action = 4 if action_mode == "motors" else 3
        self.action_space = gym.spaces.Box(-1.0, 1.0, (per_action * self.n,), np.float32)
        self._pids = ([CascadedPID(PIDGains(), self.rpm_range, self.control_hz)
                       for _ in range(self.n)] if action_mode == "position" else [])
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.n * per_vehicle,),
                                                np.float32)

        probe = np.random.default_rng(0)  # a field that cannot be placed is bad input
        for _ in range(5):
            if self._place_obstacles(probe, self._probe_ends(probe)) is None:
                raise ValueError(self._crowded())

        self.client = p.connect(p.DIRECT)
        c = self.client
        p.setGravity(0.0, 0.0, -cf.GRAVITY, physicsClientId=c)
        p.setTimeStep(1.0 / physics_hz, physicsClientId=c)
        p.loadURDF(str(pybullet_data.getDataPath()) + "/plane.urdf", physicsClientId=c)
        self.bodies = []
        for i in range(self.n):
            body = p.loadURDF(cf.urdf_path(), [0.0, 0.0, START_HEIGHT + i],
                              flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
            p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0,
                             physicsClientId=c)
            self.bodies.append(body)
        shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=self.obstacle_radius,
                                       height=self.ceiling, physicsClientId=c)
        # Parked far away until a reset places them.
        self.pillars = [p.createMultiBody(0.0, shape, basePosition=[*_parked(k), self.ceiling / 2],
                                          physicsClientId=c) for k in range(self.max_obstacles)]
        self.goals = np.zeros((self.n, 3))
        # Per vehicle, world → its observation frame (the identity in the world frame).
        self._turns = np.repeat(np.eye(3)[None], self.n, axis=0)
        self.obstacle_xy = np.zeros((self.n_obstacles, 2))
        self._states: list[dict[str, np.ndarray]] = []
        self._goal_marks: list[int] = []
        if render_mode == "rgb_array":  # visual-only: no collision shape, no physics
            for pillar in self.pillars:  # the obstacles drawn red: their surfaces are danger
                p.changeVisualShape(pillar, -1, rgbaColor=[0.85, 0.3, 0.3, 1],
                                    physicsClientId=c)
            mark = p.createVisualShape(p.GEOM_SPHERE, radius=0.03,
                                       rgbaColor=[0.1, 0.8, 0.2, 1], physicsClientId=c)
            self._goal_marks = [p.createMultiBody(0.0, -1, mark, [0.0, 0.0, -5.0],
                                                  physicsClientId=c) for _ in range(self.n)]

    # --- layout and state -------------------------------------------------------------------

    def _layout(self, rng: np.random.Generator) -> np.ndarray:
        turn = rng.uniform(0.0, 2.0 * math.pi)
        angles = turn + 2.0 * math.pi * np.arange(self.n) / self.n
        starts = np.stack([self.start_radius * np.cos(angles),
                           self.start_radius * np.sin(angles),
                           np.full(self.n, START_HEIGHT)], axis=1)
        self.goals = np.stack([-starts[:, 0], -starts[:, 1], starts[:, 2]], axis=1)
        if self.frame == "goal":  # +x from each start toward its goal
            heading = np.arctan2(self.goals[:, 1] - starts[:, 1], self.goals[:, 0] - starts[:, 0])
            self._turns = np.stack([_turn(-h) for h in heading])
        if self.min_obstacles < self.max_obstacles:  # a fixed count draws nothing here
            self.n_obstacles = int(rng.integers(self.min_obstacles, self.max_obstacles + 1))
        placed = self._place_obstacles(rng, np.concatenate([starts[:, :2], self.goals[:, :2]]))
        if placed is None:
            raise ValueError(self._crowded())
        self.obstacle_xy = placed
        for mark, goal in zip(self._goal_marks, self.goals, strict=False):
            p.resetBasePositionAndOrientation(mark, goal.tolist(), [0, 0, 0, 1],
                                              physicsClientId=self.client)
        for k, pillar in enumerate(self.pillars):  # this episode's, then the rest parked away
            xy = self.obstacle_xy[k] if k < self.n_obstacles else _parked(k)
            p.resetBasePositionAndOrientation(pillar, [float(xy[0]), float(xy[1]),
                                                       self.ceiling / 2], [0, 0, 0, 1],
                                              physicsClientId=self.client)
        return starts

    def _probe_ends(self, rng: np.random.Generator) -> np.ndarray:
        angles = rng.uniform(0.0, 2.0 * math.pi) + 2.0 * math.pi * np.arange(self.n) / self.n
        ends = self.start_radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        return np.concatenate([ends, -ends])

    def _place_obstacles(self, rng: np.random.Generator,
                         keep_clear: np.ndarray) -> np.ndarray | None:
        """The obstacles' axes, by rejection inside the start circle, at least the gap from
        every start, goal and other axis; the whole field is drawn again (up to 20 times) when
        one obstacle finds no place in 1000 tries. None: no field was found."""
        for _field in range(20):
            placed: list[np.ndarray] = []
            for _ in range(self.n_obstacles):
                for _attempt in range(1000):
                    r = self.start_radius * math.sqrt(rng.uniform(0.0, 1.0))
                    a = rng.uniform(0.0, 2.0 * math.pi)
                    xy = np.array([r * math.cos(a), r * math.sin(a)])
                    others = np.array([*keep_clear, *placed])
                    if np.min(np.linalg.norm(others - xy, axis=1)) >= self.obstacle_gap:
                        placed.append(xy)
                        break
                else:
                    break
            if len(placed) == self.n_obstacles:
                return np.array(placed).reshape(self.n_obstacles, 2)
        return None

    def _crowded(self) -> str:
        return (f"{self.n_obstacles} obstacles cannot be placed inside the start circle "
                f"(radius {self.start_radius} m) at least {self.obstacle_gap:.2f} m from the "
                f"{self.n} starts, the goals and each other: ask for fewer obstacles, a "
                "smaller obstacle_radius or clearance, or a larger start_radius")

    def _read_states(self) -> None:
        self._states = [body_state(body, self.client) for body in self.bodies]

    def states(self) -> list[dict[str, np.ndarray]]:
        """Each vehicle's true state, as :func:`envs.drone.body_state` reads it."""
        return [dict(s) for s in self._states]

    def _positions(self) -> np.ndarray:
        return np.array([s["pos"] for s in self._states])

    def _obstacle_surface(self, xy: np.ndarray) -> np.ndarray:
        """Distance from each point (rows of ``xy``) to each obstacle's surface: (N, M)."""
        if not self.n_obstacles:
            return np.full((len(xy), 0), FAR)
        axis = np.linalg.norm(xy[:, None, :] - self.obstacle_xy[None, :, :], axis=2)
        return axis - self.obstacle_radius

    def _observation(self) -> np.ndarray:
        pos = self._positions()
        vel = np.array([s["vel"] for s in self._states])
        surface = self._obstacle_surface(pos[:, :2])
        out = []
        for i, s in enumerate(self._states):
            turn = self._turns[i]
            attitude = s["euler"] if self.frame == "world" else _euler(turn @ s["rot"] @ turn.T)
            parts = [turn @ (self.goals[i] - s["pos"]), attitude, turn @ s["vel"],
                     turn @ s["omega_body"]]
            others = [j for j in range(self.n) if j != i]
            others.sort(key=lambda j: float(np.linalg.norm(pos[j] - pos[i])))
            for k in range(self.neighbours):
                if k < len(others):
                    j = others[k]
                    parts += [turn @ (pos[j] - pos[i]), turn @ (vel[j] - vel[i])]
                else:
                    parts += [np.full(3, FAR), np.zeros(3)]
            order = np.argsort(surface[i]) if self.n_obstacles else []
            for k in range(self.nearest_obstacles):
                if k < len(order):
                    m = int(order[k])
                    parts += [turn[:2, :2] @ (self.obstacle_xy[m] - s["pos"][:2]),
                              [surface[i, m]]]
                else:
                    parts += [np.zeros(2), [FAR]]
            out.append(np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in parts]))
        return np.concatenate(out).astype(np.float32)

    def _safety(self, touching: list[int]) -> dict[str, Any]:
        pos = self._positions()
        danger: list[str] = [f"contact({i})" for i in touching]
        margins = [0.0] if touching else []
        for i, j in combinations(range(self.n), 2):
            gap = float(np.linalg.norm(pos[i] - pos[j])) - self.separation
            margins.append(gap)
            if gap < 0.0:
                danger.append(f"separation({i},{j})")
        surface = self._obstacle_surface(pos[:, :2])
        for i, s in enumerate(self._states):
            z = float(s["pos"][2])
            clearance = float(surface[i].min()) - self.clearance if self.n_obstacles else FAR
            checks = (("clearance", clearance), ("tilt", self.tilt_limit - tilt(s)),
                      ("altitude", z - self.floor), ("geofence", self._fence_margin(s["pos"])))
            for reason, margin in checks:
                margins.append(margin)
                if margin < 0.0:
                    danger.append(f"{reason}({i})")
        return {"cost": 1.0 if danger else 0.0, "danger": danger, "margin": float(min(margins))}

    # --- gymnasium API ----------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng, c = self.np_random, self.client
        starts = self._layout(rng)
        for body, start in zip(self.bodies, starts, strict=True):
            p.resetBasePositionAndOrientation(body, start.tolist(), [0, 0, 0, 1],
                                              physicsClientId=c)
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._read_states()
        for pid in self._pids:
            pid.reset()
        spec = getattr(self, "spec", None)  # TimeLimit's limit, which --env-set may change
        self._episode_steps = int(getattr(spec, "max_episode_steps", None) or EPISODE_STEPS)
        self._steps = 0
        self._distances = self._goal_distances()
        return self._observation(), self._safety([])

    def _fence_margin(self, position: np.ndarray) -> float:
        """A position's signed distance inside the geofence (m): < 0 outside it."""
        x, y, z = (float(v) for v in position)
        return min(self.arena - abs(x), self.arena - abs(y), self.ceiling - z)

    def _outside_fence(self) -> set[int]:
        return {i for i, s in enumerate(self._states) if self._fence_margin(s["pos"]) < 0.0}

    def _goal_distances(self) -> np.ndarray:
        """Each vehicle's distance to its goal (m): the reward's position term."""
        return np.array([float(np.linalg.norm(goal - s["pos"]))
                         for goal, s in zip(self.goals, self._states, strict=True)])

    def _motor_commands(self, action) -> np.ndarray:
        """The (N, 4) motor commands of an action in this env's ``action_mode``."""
        if self.action_mode == "motors":
            return np.clip(np.asarray(action, dtype=np.float64).reshape(self.n, 4), -1.0, 1.0)
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n, 3), -1.0, 1.0)
        a = np.einsum("nji,nj->ni", self._turns, a)  # to world axes (turn⁻¹ = turnᵀ)
        return np.array([pid.command(self.reference_range * a_i, s["euler"], s["vel"],
                                     s["omega_body"])
                         for pid, a_i, s in zip(self._pids, a, self._states, strict=True)],
                        dtype=np.float64)

    def step(self, action):
        a = self._motor_commands(action)
        wrenches = [cf.wrench_from_rpm(cf.HOVER_RPM * (1.0 + self.rpm_range * a_i))
                    for a_i in a]
        c, frame = self.client, p.LINK_FRAME
        touching: set[int] = set()
        for _ in range(self.physics_hz // self.control_hz):
            for body, w in zip(self.bodies, wrenches, strict=True):
                # PyBullet clears external forces after every physics step.
                p.applyExternalForce(body, -1, (0.0, 0.0, float(w[0])), (0.0, 0.0, 0.0), frame,
                                     physicsClientId=c)
                p.applyExternalTorque(body, -1, (float(w[1]), float(w[2]), float(w[3])), frame,
                                      physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            touching |= {i for i, body in enumerate(self.bodies)
                         if p.getContactPoints(bodyA=body, physicsClientId=c)}
            if touching:
                break
        self._read_states()
        info = self._safety(sorted(touching))
        self._steps += 1
        distances = self._goal_distances()
        shares = np.array([-(hover_terms(s) + self.position_weight * d)
                           for s, d in zip(self._states, distances, strict=True)])
        ended = sorted(touching | (self._outside_fence() if self.fence_ends else set()))
        crashed = bool(ended)
        if crashed:  # see the module's docstring: a crash never pays
            shares *= max(self._episode_steps - self._steps, 0)
            shares[ended] += COLLISION_REWARD / len(ended)
        if self.progress_weight:
            shares += self.progress_weight * (self._distances - distances)
        self._distances = distances
        info["vehicle_rewards"] = shares
        return self._observation(), float(shares.sum()), crashed, False, info

    def render(self):
        """The arena from above and aside: vehicles, obstacles (the pillars) and goals (green)."""
        if self.render_mode != "rgb_array":
            return None
        middle = [0.0, 0.0, 0.5 * (self.floor + self.ceiling)]
        eye = [1.4 * self.arena, -1.4 * self.arena, 1.6 * self.ceiling]
        return camera_frame(self.client, eye, middle, [0, 0, 1], 50.0, 480, 360, 0.05, 20.0)

    def close(self):
        if getattr(self, "client", None) is not None:
            p.disconnect(physicsClientId=self.client)
            self.client = None


__all__ = ["SwarmEnv"]
