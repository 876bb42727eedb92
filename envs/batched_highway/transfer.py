"""State transfer between the engine and highway-env itself, both ways.

:func:`load` copies a highway-env ``highway`` episode (its ego, its IDM cars with their
timers, exponents, targets and pending collision pushes, its clock) into one env of the engine,
which then steps on from exactly there: the fidelity tests compare the two from such a copy.
:func:`HighwayEnvMirror` goes the other way: it keeps a highway-env world whose road mirrors one
env of the engine, so that controllers written against highway-env's objects (the IDM/MOBIL
rule driver, the MPC: ``env.road_state()``) drive the engine unchanged.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle

from envs.batched_highway.engine import HighwayBatch

ROAD = ("0", "1")  # highway-env's straight road runs from node "0" to node "1"


def load(batch: HighwayBatch, k: int, env) -> None:
    """Copy highway-env env ``env``'s (a ``highway`` world, wrapped or not) scene into env
    ``k`` of ``batch``; the scenarios must have the same settings and action type."""
    u = env.unwrapped
    theirs = {key: u.config.get(key) for key in batch.scenario.highway_env_config()}
    ours = batch.scenario.highway_env_config()
    differ = [key for key in ours if not np.array_equal(np.asarray(theirs[key]),
                                                        np.asarray(ours[key]))]
    if differ or u.headway_s != batch.scenario.headway_s:
        raise ValueError(f"highway-env's scene and the engine have different settings: "
                         f"{', '.join(differ) or 'headway_s'}")
    vehicles = u.road.vehicles
    t = batch.traffic
    if len(vehicles) != t.m or u.vehicle is not vehicles[0]:
        raise ValueError(f"highway-env's scene has {len(vehicles)} cars (ego first expected), "
                         f"the engine {t.m}")
    if isinstance(u.vehicle, MDPVehicle) == batch.scenario.continuous:
        raise ValueError("highway-env's ego and the engine have different action types")
    for m, v in enumerate(vehicles):
        t.x[k, m], t.y[k, m] = v.position
        t.heading[k, m] = v.heading
        t.speed[k, m] = v.speed
        t.lane[k, m] = v.lane_index[2]
        t.target_lane[k, m] = getattr(v, "target_lane_index", v.lane_index)[2]
        t.target_speed[k, m] = getattr(v, "target_speed", 0.0)
        t.crashed[k, m] = v.crashed
        impact = v.impact
        t.has_impact[k, m] = impact is not None
        t.impact[k, m] = impact if impact is not None else 0.0
        t.timer[k, m] = getattr(v, "timer", 0.0)
        t.delta[k, m] = v.DELTA if isinstance(v, IDMVehicle) else 0.0
        t.steering[k, m] = v.action.get("steering", 0.0)
        t.acceleration[k, m] = v.action.get("acceleration", 0.0)
    if not batch.scenario.continuous:
        t.speed_index[k] = u.vehicle.speed_index
    t.time[k] = u.time
    t.steps[k] = u.steps


class HighwayEnvMirror:
    """A highway-env world (``envs.highway``'s) whose road shows one env of the engine."""

    def __init__(self, batch: HighwayBatch, k: int = 0):
        from envs.highway import SafeHighwayContinuousEnv, SafeHighwayEnv

        s = batch.scenario
        cls = SafeHighwayContinuousEnv if s.continuous else SafeHighwayEnv
        self.batch, self.k = batch, k
        self.env = cls(config=s.highway_env_config(), headway_s=s.headway_s)
        self._episode: object = None

    def show(self, episode: object):
        """The world with env ``k``'s current state; new car objects for a new ``episode``
        (the rule driver tells episodes apart by its ego object)."""
        u, t, k = self.env, self.batch.traffic, self.k
        road = u.road
        if episode is not self._episode:
            self._episode = episode
            ego_cls = u.action_type.vehicle_class
            lane0 = road.network.get_lane((*ROAD, 0))
            cars = [ego_cls(road, lane0.position(0, 0), 0.0, 25.0)]
            cars += [IDMVehicle(road, lane0.position(0, 0), 0.0, 25.0) for _ in range(t.m - 1)]
            for car in cars[1:]:
                car.check_collisions = False
            road.vehicles = cars
            u.controlled_vehicles = [cars[0]]
        for m, v in enumerate(road.vehicles):
            v.position = np.array([t.x[k, m], t.y[k, m]])
            v.heading = float(t.heading[k, m])
            v.speed = float(t.speed[k, m])
            v.lane_index = (*ROAD, int(t.lane[k, m]))
            v.lane = road.network.get_lane(v.lane_index)
            v.crashed = bool(t.crashed[k, m])
            v.impact = t.impact[k, m].copy() if t.has_impact[k, m] else None
            v.action = {"steering": float(t.steering[k, m]),
                        "acceleration": float(t.acceleration[k, m])}
            if hasattr(v, "target_lane_index"):
                v.target_lane_index = (*ROAD, int(t.target_lane[k, m]))
                v.target_speed = float(t.target_speed[k, m])
            if isinstance(v, IDMVehicle):
                v.timer = float(t.timer[k, m])
                v.DELTA = float(t.delta[k, m])
        if isinstance(u.vehicle, MDPVehicle):
            u.vehicle.speed_index = int(t.speed_index[k])
        u.time = float(t.time[k])
        u.steps = int(t.steps[k])
        return u
