"""The swarm's rule controller: each vehicle's cascaded PID (:mod:`controllers.drone_pid`)
chasing a carrot that an avoidance layer bends away from the others and the obstacles.

The avoidance layer is an artificial potential field with a turning rule, chosen because it
needs only what each vehicle observes (its goal, its nearest neighbours and obstacles) and
speaks the PID's language (a position error), so the tuned inner loops stay as they are. A
velocity-obstacle scheme (ORCA) would need a velocity-tracking inner loop the PID does not
have. Per vehicle, every decision:

1. attraction: the goal error, cut to ``carrot`` metres, so that the vehicle cruises instead of
   tilting to the PID's limit on a 2 m error;
2. repulsion from each neighbour nearer than ``influence`` (centre to centre) and from each
   obstacle surface nearer than ``influence``: ``gain · (1/d − 1/influence)`` along the line
   away from it, horizontal for obstacles;
3. turning: the same magnitude again, 90° to the right of the repulsion (seen from above), so
   that vehicles meeting head-on at the circle's centre pass each other rather than stall
   (a symmetric field has an equilibrium there);
4. the sum, cut to ``carrot`` again, replaces the goal error in the PID's observation.

With the swarm's ``action_mode="position"`` the vehicles' own PIDs are in the env: the
controller then commands the bent carrot itself (over ``reference_range``), and flies as it
does on motor commands (the same PID, from the true state instead of the float32 observation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from controllers.drone_pid import DronePIDController
from controllers.options import check_nonnegative, check_positive

PER_VEHICLE_STATE = 12  # goal error, attitude, velocity, body rates


class SwarmRuleController:
    kind = "rule"
    envs = ("safedrl/Swarm-v0",)

    @dataclass(frozen=True)
    class Options:
        # Chosen on seeds 0-9 of the default world (3 vehicles, 4 obstacles) among a few
        # settings: slower carrots leave the vehicles short of their goals after 10 s, weaker
        # repulsion lets them touch at the crossing (docs/worlds.md has the figures).
        carrot: float = 0.7  # m, the longest position error a PID is given
        influence: float = 0.8  # m, where repulsion starts
        gain: float = 0.3  # m², the repulsion's strength
        turn: float = 2.0  # the turning term, as a share of the repulsion

        def __post_init__(self) -> None:
            check_positive(self, "carrot", "influence")
            check_nonnegative(self, "gain", "turn")

    def __init__(self, env: gym.Env | None = None, options: Options | None = None):
        self.options = self.Options() if options is None else options
        world = getattr(env, "unwrapped", env)
        self.n = int(getattr(world, "n", 1))
        self.neighbours = int(getattr(world, "neighbours", 0))
        self.obstacles = int(getattr(world, "nearest_obstacles", 0))
        self.per_vehicle = PER_VEHICLE_STATE + 6 * self.neighbours + 3 * self.obstacles
        # None: motor commands through this controller's PIDs; else the env's PIDs fly the
        # carrot, given in units of this many metres, and this controller needs none.
        self.reference = (float(world.reference_range)
                          if getattr(world, "action_mode", "motors") == "position" else None)
        self.pids = ([DronePIDController(world) for _ in range(self.n)]
                     if self.reference is None else [])

    def reset(self) -> None:
        for pid in self.pids:
            pid.reset()

    def _repulsion(self, away: np.ndarray, distance: float) -> np.ndarray:
        o = self.options
        if distance >= o.influence or distance <= 1e-6:
            return np.zeros(3)
        push = o.gain * (1.0 / distance - 1.0 / o.influence) * away / np.linalg.norm(away)
        right = np.array([push[1], -push[0], 0.0])  # 90° clockwise seen from above
        return push + o.turn * right

    def _shaped_error(self, own: np.ndarray) -> np.ndarray:
        o = self.options
        error = own[0:3].copy()
        norm = float(np.linalg.norm(error))
        if norm > o.carrot:
            error *= o.carrot / norm
        k = PER_VEHICLE_STATE
        for _ in range(self.neighbours):
            rel = own[k:k + 3]  # the neighbour's position relative to this vehicle
            error += self._repulsion(-rel, float(np.linalg.norm(rel)))
            k += 6
        for _ in range(self.obstacles):
            offset, surface = own[k:k + 2], float(own[k + 2])
            error += self._repulsion(np.array([-offset[0], -offset[1], 0.0]), surface)
            k += 3
        norm = float(np.linalg.norm(error))
        return error * (o.carrot / norm) if norm > o.carrot else error

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        commands = []
        for i in range(self.n):
            own = obs[i * self.per_vehicle:(i + 1) * self.per_vehicle]
            carrot = self._shaped_error(own)
            if self.reference is not None:
                # Shrunk as a vector, not clipped per axis, so that a reference_range below
                # the carrot keeps the carrot's direction.
                command = carrot / self.reference
                commands.append(command / max(1.0, float(np.abs(command).max())))
            else:
                view = own[:PER_VEHICLE_STATE].copy()
                view[0:3] = carrot
                commands.append(self.pids[i].act(view))
        return np.concatenate(commands).astype(np.float32)


__all__ = ["SwarmRuleController"]
