"""What the batched highway models: highway-env's constants and the scenario's settings.

The vehicle constants are read from highway-env's own classes, so that the engine drives with
whatever the installed highway-env drives with. The scenario is the project's ``highway`` world
(envs/highway.py: highway-fast-v0 with the danger set); :class:`Scenario` holds the settings a
user may change, and rejects the ones the engine does not model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import ContinuousAction
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle

from envs.highway import (
    CONTINUOUS_POLICY_FREQUENCY,
    DEFAULT_HEADWAY_S,
    SIMULATION_FREQUENCY,
    START_HEADWAYS,
)
from safedrl.errors import UsageError

# -- the vehicles (highway-env's class constants) ---------------------------------------------
LENGTH = float(Vehicle.LENGTH)
WIDTH = float(Vehicle.WIDTH)
DIAGONAL = float(np.sqrt(Vehicle.LENGTH ** 2 + Vehicle.WIDTH ** 2))
MAX_SPEED, MIN_SPEED = float(Vehicle.MAX_SPEED), float(Vehicle.MIN_SPEED)
# Lateral and speed controllers (ControlledVehicle)
KP_A = float(ControlledVehicle.KP_A)
KP_HEADING = float(ControlledVehicle.KP_HEADING)
KP_LATERAL = float(ControlledVehicle.KP_LATERAL)
MAX_STEERING = float(ControlledVehicle.MAX_STEERING_ANGLE)
TARGET_SPEEDS = np.asarray(MDPVehicle.DEFAULT_TARGET_SPEEDS, dtype=float)  # the meta-actions'
# IDM and MOBIL (IDMVehicle)
ACC_MAX = float(IDMVehicle.ACC_MAX)
COMFORT_ACC_MAX = float(IDMVehicle.COMFORT_ACC_MAX)
COMFORT_ACC_MIN = float(IDMVehicle.COMFORT_ACC_MIN)
DISTANCE_WANTED = float(IDMVehicle.DISTANCE_WANTED)
TIME_WANTED = float(IDMVehicle.TIME_WANTED)
DELTA_RANGE = tuple(float(d) for d in IDMVehicle.DELTA_RANGE)
POLITENESS = float(IDMVehicle.POLITENESS)
LANE_CHANGE_MIN_ACC_GAIN = float(IDMVehicle.LANE_CHANGE_MIN_ACC_GAIN)
LANE_CHANGE_MAX_BRAKING_IMPOSED = float(IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED)
LANE_CHANGE_DELAY = float(IDMVehicle.LANE_CHANGE_DELAY)
# The continuous action's ranges
ACCELERATION_RANGE = tuple(float(a) for a in ContinuousAction.ACCELERATION_RANGE)
STEERING_RANGE = tuple(float(s) for s in ContinuousAction.STEERING_RANGE)

# -- the road (highway-env's straight_road_network) -------------------------------------------
LANE_WIDTH = float(AbstractLane.DEFAULT_WIDTH)
LANE_LENGTH = 10_000.0  # m, highway-env's straight road
SPEED_LIMIT = 30.0  # m/s, highway-env's highway
ON_LANE_MARGIN = 1.0  # m, highway-env's neighbour search counts a car this far off a lane
PERCEPTION_DISTANCE = float(AbstractEnv.PERCEPTION_DISTANCE)
EGO_SPEED = 25.0  # m/s, highway-env's highway spawns its ego at this speed
VEHICLE_LENGTH = float(AbstractLane.VEHICLE_LENGTH)  # a lane's margin past its ends

# Meta-actions, as highway-env numbers them
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
META_ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")


def _fast_default(key: str) -> Any:
    return HighwayEnvFast.default_config()[key]


@dataclass(frozen=True)
class Scenario:
    """The settings of one batched highway; the defaults are the ``highway`` world's."""

    continuous: bool = False
    lanes_count: int = _fast_default("lanes_count")
    vehicles_count: int = _fast_default("vehicles_count")
    vehicles_density: float = _fast_default("vehicles_density")
    ego_spacing: float = _fast_default("ego_spacing")
    duration: float = _fast_default("duration")  # s
    collision_reward: float = _fast_default("collision_reward")
    right_lane_reward: float = _fast_default("right_lane_reward")
    high_speed_reward: float = _fast_default("high_speed_reward")
    reward_speed_range: tuple[float, float] = tuple(_fast_default("reward_speed_range"))
    normalize_reward: bool = _fast_default("normalize_reward")
    offroad_terminal: bool = True  # the project's worlds end an episode off the road
    headway_s: float = DEFAULT_HEADWAY_S

    @property
    def simulation_frequency(self) -> int:
        return SIMULATION_FREQUENCY

    @property
    def policy_frequency(self) -> int:
        return CONTINUOUS_POLICY_FREQUENCY if self.continuous else 1

    @property
    def frames(self) -> int:
        """Simulation steps per decision."""
        return int(self.simulation_frequency // self.policy_frequency)

    @property
    def start_gap(self) -> float:
        """The ego starts at least this far [m] behind its leader (envs/highway.py)."""
        return START_HEADWAYS * self.headway_s * EGO_SPEED

    def highway_env_config(self) -> dict[str, Any]:
        """The same scenario as a config for the project's highway-env world."""
        return {name: getattr(self, name) for name in CONFIG_KEYS}

    @classmethod
    def from_options(cls, continuous: bool, config: dict[str, Any] | None = None,
                     headway_s: float = DEFAULT_HEADWAY_S) -> Scenario:
        """Check a highway-env style ``config`` against what the engine models."""
        config = dict(config or {})
        unknown = sorted(set(config) - set(CONFIG_KEYS))
        if unknown:
            raise UsageError(f"the batched highway does not model {', '.join(unknown)}; it "
                             f"models {', '.join(CONFIG_KEYS)} (the rest stays highway-env's "
                             "highway-fast: use the 'highway' world for other settings)")
        scenario = cls(continuous=continuous, headway_s=float(headway_s), **config)
        scenario.check()
        return scenario

    def check(self) -> None:
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise UsageError(f"batched highway: {what}")

        need(isinstance(self.lanes_count, int) and 1 <= self.lanes_count <= 8,
             f"lanes_count must be an integer in [1, 8], got {self.lanes_count!r}")
        need(isinstance(self.vehicles_count, int) and 0 <= self.vehicles_count <= 200,
             f"vehicles_count must be an integer in [0, 200], got {self.vehicles_count!r}")
        need(0 < self.vehicles_density <= 10,
             f"vehicles_density must lie in (0, 10], got {self.vehicles_density!r}")
        need(0 < self.ego_spacing <= 10,
             f"ego_spacing must lie in (0, 10], got {self.ego_spacing!r}")
        # highway-env's road is 10 km long and leads nowhere (its cars keep their lane past
        # the end, off the road); 200 s keeps the ego on it at any speed it can reach.
        need(0 < self.duration <= 200, f"duration must lie in (0, 200] s, got {self.duration!r}")
        need(0.0 < self.headway_s < math.inf,
             f"headway_s must be a positive number of seconds, got {self.headway_s!r}")
        lo, hi = self.reward_speed_range
        need(lo < hi, f"reward_speed_range must be increasing, got {self.reward_speed_range!r}")
        need(self.collision_reward < self.high_speed_reward + self.right_lane_reward,
             "collision_reward must lie below high_speed_reward + right_lane_reward")


CONFIG_KEYS = tuple(f.name for f in fields(Scenario) if f.name not in ("continuous", "headway_s"))
