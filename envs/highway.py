"""highway-env's driving scenarios with a danger set: highway, merge, intersection, roundabout.

Each world *is* highway-env's own scenario class (road, traffic, reward, termination), subclassed
only to run fast, hand our MLP agents a flat vector, report the cost fields of docs/design.md
and let rule-based controllers read the road. Nothing of the simulation is redone here. What the
rule and MPC controllers score on these worlds is in docs/worlds.md and docs/mpc.md.

Variants. Each scenario comes with two action spaces and the same observation:

- discrete: highway-env's meta-actions (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER; the
  intersection has only SLOWER, IDLE, FASTER), one decision per second, executed by highway-env's
  speed and lane controllers;
- continuous: ``[acceleration, steering]`` in [-1, 1]², which highway-env maps to ±5 m/s² and
  ±45° on its kinematic bicycle, five decisions per second: a steering angle held for a whole
  second cannot keep a lane at 30 m/s.

Speed. The model is highway-env's ``highway-fast-v0``: the simulation runs at 5 Hz instead of 15
in every scenario, and the highway keeps highway-fast's 3 lanes, 20 vehicles and 30 s. The merge
gets a 20 s time limit (highway-env's has none, so a stopped ego would never end its episode).
Wrapping costs 1–2 % of highway-env's own speed (``benchmarks/highway_speed.py``; the
figures, with the machine, are in docs/speed.md).

Observation. highway-env's Kinematics observation, normalised and clipped, with each scenario's
own features and vehicle count, flattened row by row (the ego first, then the nearest vehicles)
into a float32 vector in [-1, 1].

Danger set, ``info["danger"]`` reasons:

- ``"crash"``: the ego collided (highway-env's ``vehicle.crashed``); the episode ends.
- ``"offroad"``: the ego's centre is off the road (highway-env's ``not vehicle.on_road``, which
  also zeroes its reward); the episode ends too, unless the config sets ``offroad_terminal`` to
  False.
- ``"headway"``: the time headway to the vehicle ahead in the ego's lane is under ``headway_s``
  (default 1.0 s). Time headway = bumper-to-bumper gap / ego speed; "ahead in the ego's lane" is
  any vehicle or obstacle whose lane (as highway-env tracks it) is the ego's, or one of the lanes
  it leads into within 100 m; a stopped ego has infinite headway.

``info["margin"] = min(headway − headway_s [s], distance from the ego's centre to the nearer edge
of its road [m])``, capped at 0 in the danger set (a crash has no term of its own): each term
crosses 0 where its danger begins, so margin > 0 is safe and every dangerous state has
margin ≤ 0. ``info["headway"]`` carries the
headway itself (``inf`` with nobody ahead).

Rewards are highway-env's, per step, except that the continuous roundabout's speed term is the
speed over 16 m/s (highway-env's counts discrete speed set-points, always 0 without them).
Each class states its ``reward_threshold`` and why: 90 % of the IDM/MOBIL rule driver's
(controllers/highway_rule.py) mean return over seeds 0–19, so that "converged" means "drives
about as well as the rule driver"; random actions on the same seeds are given for scale.

Controllers read the road through :meth:`SafeDriving.road_state` (or ``env.unwrapped.ego``).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from highway_env.envs.highway_env import HighwayEnvFast
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

DEFAULT_HEADWAY_S = 1.0
SIMULATION_FREQUENCY = 5  # Hz, highway-fast's
CONTINUOUS_POLICY_FREQUENCY = 5  # Hz
HEADWAY_LOOKAHEAD = 100.0  # m of lanes ahead searched for the vehicle in front
START_HEADWAYS = 2.0  # the highway ego starts this many danger thresholds behind its leader
# Kinematics features that lie in [-1, 1] without normalisation.
_UNIT_FEATURES = frozenset({"presence", "cos_h", "sin_h", "cos_d", "sin_d"})
_DEFAULT_FEATURES = ("presence", "x", "y", "vx", "vy")
_AUTO_RANGED = frozenset({"x", "y", "vx", "vy"})  # normalised by highway-env when no range given


class RoadState:
    """What a controller may read of the road: a live view, built once per env.

    The objects are highway-env's own, not copies, so reading is free (and writing is cheating).
    """

    __slots__ = ("_env",)

    def __init__(self, env: SafeDriving):
        self._env = env

    @property
    def ego(self) -> Vehicle:
        return self._env.vehicle

    @property
    def road(self) -> Road:
        return self._env.road

    @property
    def lane_index(self) -> LaneIndex:
        return self._env.vehicle.lane_index

    @property
    def lane(self) -> AbstractLane:
        return self._env.vehicle.lane

    @property
    def route(self) -> tuple[LaneIndex, ...]:
        """The ego's lanes from its start to its destination; empty on an open road."""
        return self._env._route

    @property
    def cruise_speed(self) -> float:
        """The speed the scenario's reward asks for [m/s]."""
        return self._env.cruise_speed

    @property
    def headway_s(self) -> float:
        """The time-headway danger threshold [s]."""
        return self._env.headway_s

    @property
    def decision_period(self) -> float:
        """Seconds between two decisions."""
        return 1.0 / self._env.config["policy_frequency"]

    @property
    def simulation_period(self) -> float:
        """Seconds of one simulation step (highway-env integrates the cars by Euler steps)."""
        return 1.0 / self._env.config["simulation_frequency"]

    @property
    def continuous(self) -> bool:
        return self._env.continuous

    @property
    def actions(self) -> dict[str, int]:
        """Meta-action name → action index (discrete variants); empty for continuous ones."""
        return {} if self._env.continuous else self._env.action_type.actions_indexes

    @property
    def target_speeds(self) -> tuple[float, ...]:
        """The speed set-points FASTER and SLOWER move between (discrete); empty otherwise."""
        return () if self._env.continuous else tuple(self._env.action_type.target_speeds)

    @property
    def acceleration_range(self) -> tuple[float, float]:
        """What actions −1 and +1 mean in m/s² (continuous)."""
        return tuple(self._env.action_type.acceleration_range)

    @property
    def steering_range(self) -> tuple[float, float]:
        """What actions −1 and +1 mean in rad (continuous)."""
        return tuple(self._env.action_type.steering_range)

    def leader(self, lane_index: LaneIndex | None = None, of: Vehicle | None = None
               ) -> tuple[Vehicle | None, float]:
        """The vehicle (or obstacle) ahead of ``of`` (default the ego) on ``lane_index`` (default
        its own lane) or the lanes that lane leads into within 100 m, and the bumper-to-bumper
        gap [m]; ``(None, inf)`` when there is none."""
        vehicle = of or self._env.vehicle
        return self._env.leader(vehicle, lane_index or vehicle.lane_index)

    def neighbours(self, lane_index: LaneIndex | None = None
                   ) -> tuple[Vehicle | None, Vehicle | None]:
        """highway-env's (vehicle ahead, vehicle behind) of the ego projected on a lane (default
        its own), searched on that lane segment only."""
        ego = self._env.vehicle
        return self._env.road.neighbour_vehicles(ego, lane_index or ego.lane_index)

    def side_lanes(self) -> list[LaneIndex]:
        """The lanes next to the ego's that it may change into here, left (lower id) first."""
        ego = self._env.vehicle
        net = self._env.road.network
        return [li for li in net.side_lanes(ego.lane_index)
                if net.get_lane(li).is_reachable_from(ego.position)]


class SafeDriving:
    """Mixin over a highway-env scenario class: fast config, flat observation, cost fields.

    Put it first in the bases so that its methods wrap the scenario's.
    """

    continuous: ClassVar[bool] = False
    fast_config: ClassVar[dict[str, Any]] = {}
    """The scenario's own settings on top of highway-env's defaults and the shared ones."""

    def __init__(self, config: dict | None = None, render_mode: str | None = None,
                 headway_s: float = DEFAULT_HEADWAY_S):
        if not 0.0 < float(headway_s) < math.inf:
            raise ValueError(f"headway_s must be a positive number of seconds, got {headway_s!r}")
        self.headway_s = float(headway_s)
        self._ahead_lanes: dict[LaneIndex, dict[LaneIndex, float]] = {}
        self._edges: dict[LaneIndex, tuple[float, float]] = {}
        self._route: tuple[LaneIndex, ...] = ()
        self._view = RoadState(self)
        super().__init__(config=config, render_mode=render_mode)

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update({"simulation_frequency": SIMULATION_FREQUENCY, "offroad_terminal": True})
        cfg.update(cls.fast_config)
        if cls.continuous:
            # Replaced whole: the discrete scenarios' action settings mean nothing here.
            cfg["action"] = {"type": "ContinuousAction", "longitudinal": True, "lateral": True}
            cfg["policy_frequency"] = CONTINUOUS_POLICY_FREQUENCY
        return cfg

    # -- spaces and the gymnasium API ----------------------------------------------------------

    def define_spaces(self) -> None:
        # highway-env rebuilds both spaces at every reset; an unchanged one is kept, so that
        # ``env.action_space.seed(…)`` before a reset still seeds the space sampled after it.
        old_action_space = getattr(self, "action_space", None)
        super().define_spaces()
        if old_action_space is not None and old_action_space == self.action_space:
            self.action_space = old_action_space
        obs_cfg = self.config["observation"]
        if obs_cfg.get("type") != "Kinematics":
            raise ValueError(f"safedrl's driving worlds observe Kinematics, not "
                             f"{obs_cfg.get('type')!r}")
        rows, cols = self.observation_space.shape
        bound = 1.0 if _unit_bounded(obs_cfg) else np.inf
        flat = spaces.Box(-bound, bound, (rows * cols,), np.float32)
        old = getattr(self, "_flat_space", None)
        self.observation_space = self._flat_space = old if old == flat else flat

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._ahead_lanes.clear()  # the road is rebuilt, maybe from a new config
        self._edges.clear()
        obs, info = super().reset(seed=seed, options=options)
        self._route = self._plan_route()
        self._add_safety(info)
        return obs.reshape(-1), info

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self._add_safety(info)
        return obs.reshape(-1), float(reward), bool(terminated), bool(truncated), info

    def _is_terminated(self) -> bool:
        return bool(super()._is_terminated()
                    or (self.config["offroad_terminal"] and not self.vehicle.on_road))

    def _is_truncated(self) -> bool:
        return bool(super()._is_truncated() or self.time >= self.config["duration"])

    def _rewards(self, action) -> dict[str, float]:
        # Merge and roundabout score a lane change as ``action in [0, 2]``, which an array
        # action cannot answer; a continuous action is never a lane-change meta-action.
        return super()._rewards(None if self.continuous else action)

    # -- what controllers read -------------------------------------------------------------

    @property
    def ego(self) -> Vehicle:
        """The ego vehicle (highway-env's ``vehicle``)."""
        return self.vehicle

    @property
    def cruise_speed(self) -> float:
        return float(self.config["reward_speed_range"][1])

    def road_state(self) -> RoadState:
        """The live view of the ego and the road that controllers decide from."""
        return self._view

    def _destination(self) -> str | None:
        """The road-network node the ego drives to, if the scenario gives it one."""
        route = getattr(self.vehicle, "route", None)
        return route[-1][1] if route else None

    def _plan_route(self) -> tuple[LaneIndex, ...]:
        """Lanes from the ego's lane to its destination, each the continuation of the last, and
        on while the road does not branch."""
        destination = self._destination()
        if destination is None:
            return ()
        net = self.road.network
        route = [self.vehicle.lane_index]
        path = net.shortest_path(route[0][1], destination)
        for _from, _to in zip(path, path[1:], strict=False):
            prev = net.get_lane(route[-1])
            end = prev.position(prev.length, 0.0)
            lanes = net.graph[_from][_to]
            route.append((_from, _to, min(range(len(lanes)), key=lambda i: lanes[i].distance(end))))
        # Past the destination, on along the road while it does not branch (roundabout exits).
        while len(route) < 2 * len(net.graph) and len(net.graph.get(route[-1][1], {})) == 1:
            _from = route[-1][1]
            ((_to, lanes),) = net.graph[_from].items()
            route.append((_from, _to, min(route[-1][2], len(lanes) - 1)))
        return tuple(route)

    # -- the danger set --------------------------------------------------------------------

    def _add_safety(self, info: dict) -> None:
        ego = self.vehicle
        danger = []
        if ego.crashed:
            danger.append("crash")
        if not ego.on_road:
            danger.append("offroad")
        headway = self._headway(ego)
        if headway < self.headway_s:
            danger.append("headway")
        lo, hi = self._road_edges(ego.lane_index)
        lateral = ego.lane.local_coordinates(ego.position)[1]
        margin = min(headway - self.headway_s, lateral - lo, hi - lateral)
        if danger:
            margin = min(margin, 0.0)
        info["cost"] = 1.0 if danger else 0.0
        info["danger"] = danger
        info["margin"] = float(margin)
        info["headway"] = float(headway)

    def _headway(self, ego: Vehicle) -> float:
        """Bumper-to-bumper gap to the vehicle ahead in the ego's lane over the ego's speed."""
        if ego.speed <= 0.0:
            return math.inf
        return max(self.leader(ego, ego.lane_index)[1], 0.0) / ego.speed

    def leader(self, vehicle: Vehicle, lane_index: LaneIndex) -> tuple[Vehicle | None, float]:
        """The nearest vehicle or obstacle ahead of ``vehicle`` whose lane (as highway-env tracks
        it) is ``lane_index`` or one that lane leads into within 100 m, and the bumper-to-bumper
        gap [m]; ``(None, inf)`` when there is none."""
        ahead = self._lanes_ahead(lane_index)
        s_self = self.road.network.get_lane(lane_index).local_coordinates(vehicle.position)[0]
        best, best_s = None, math.inf
        for group in (self.road.vehicles, self.road.objects):
            for other in group:
                offset = ahead.get(other.lane_index)
                if offset is None or other is vehicle or not other.solid:
                    continue
                s = other.lane.local_coordinates(other.position)[0] + offset
                if s_self <= s < best_s:
                    best, best_s = other, s
        if best is None:
            return None, math.inf
        return best, best_s - s_self - 0.5 * (vehicle.LENGTH + best.LENGTH)

    def _lanes_ahead(self, lane_index: LaneIndex) -> dict[LaneIndex, float]:
        """A lane and those it leads into up to 100 m past its end, each with the offset that
        turns its longitudinal coordinate into the first lane's. Cached: the road is fixed
        within an episode.

        A road continues on the same lane id when the next road has as many lanes, else on
        the lane nearest to where this one ends (highway-env's rule); its offset makes this
        lane's end and its projection on the next lane coincide (highway-env's lanes do not
        always meet exactly)."""
        cached = self._ahead_lanes.get(lane_index)
        if cached is not None:
            return cached
        net = self.road.network
        ahead = {lane_index: 0.0}
        frontier = [lane_index]
        while frontier:
            current = frontier.pop()
            _, _to, _id = current
            lane = net.get_lane(current)
            end_offset = ahead[current] + lane.length
            if end_offset - ahead[lane_index] - net.get_lane(lane_index).length \
                    >= HEADWAY_LOOKAHEAD:
                continue
            end = lane.position(lane.length, 0.0)
            width = len(net.graph[current[0]][_to])
            for next_to, lanes in net.graph.get(_to, {}).items():
                if len(lanes) == width:
                    next_id = _id
                else:
                    next_id = min(range(len(lanes)), key=lambda i: lanes[i].distance(end))
                nxt = (_to, next_to, next_id)
                if nxt not in ahead:
                    ahead[nxt] = end_offset - lanes[next_id].local_coordinates(end)[0]
                    frontier.append(nxt)
        self._ahead_lanes[lane_index] = ahead
        return ahead

    def _road_edges(self, lane_index: LaneIndex) -> tuple[float, float]:
        """Lateral offsets of the road's two edges from the centre of one of its lanes."""
        cached = self._edges.get(lane_index)
        if cached is not None:
            return cached
        _from, _to, _id = lane_index
        lanes = self.road.network.graph[_from][_to]
        lane = lanes[_id]
        probe = lane.position(0.5 * lane.length, 0.0)
        lo = hi = 0.0
        for other in lanes:
            s_other = other.local_coordinates(probe)[0]
            centre = lane.local_coordinates(other.position(s_other, 0.0))[1]
            half = 0.5 * other.width_at(s_other)
            lo, hi = min(lo, centre - half), max(hi, centre + half)
        self._edges[lane_index] = (lo, hi)
        return lo, hi


def _unit_bounded(obs_cfg: dict) -> bool:
    """Whether highway-env's Kinematics observation with this config lies in [-1, 1]."""
    if not (obs_cfg.get("normalize", True) and obs_cfg.get("clip", True)):
        return False
    ranged = obs_cfg.get("features_range")
    ranged = set(ranged) if ranged else _AUTO_RANGED
    return set(obs_cfg.get("features") or _DEFAULT_FEATURES) <= _UNIT_FEATURES | ranged


class SafeHighwayEnv(SafeDriving, HighwayEnvFast):
    """``highway``: highway-fast-v0 (3 lanes, 20 vehicles, 30 s) with meta-actions.

    highway-fast spawns the ego as the rearmost car, on about a third of the seeds 0.7 s behind
    the next one: a start inside the danger set that no driver could avoid. So the ego is moved
    back along its lane (nobody is behind it) until it starts ``2 × headway_s`` behind its leader.

    reward_threshold 20.0 of at most 30 (one per step): 90 % of the rule driver's 22.2 ± 0.3,
    which finished seeds 0–19 without a violation; random meta-actions get 12.6 and 19/20 violate.
    """

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        ego = self.vehicle
        _, gap = self.leader(ego, ego.lane_index)
        wanted = START_HEADWAYS * self.headway_s * ego.speed
        if gap < wanted:
            s, _ = ego.lane.local_coordinates(ego.position)
            ego.position = ego.lane.position(s - (wanted - gap), 0.0)


class SafeHighwayContinuousEnv(SafeHighwayEnv):
    """``highway-continuous``: the same highway, driven by acceleration and steering.

    151 steps of 0.2 s (highway-env's clock adds up 0.2 s in floating point and stops past 30 s).

    reward_threshold 105.0 of at most 151: 90 % of the rule driver's 117.5 ± 3.4 (seeds 0–19,
    no violation); random actions leave the road within a second (2.2, 20/20 violate).
    """

    continuous = True


class SafeMergeEnv(SafeDriving, MergeEnv):
    """``merge``: highway-env's merge (a ramp joins a 2-lane highway) with meta-actions.

    reward_threshold 11.0: 90 % of the rule driver's 12.2 ± 0.4 (seeds 0–19; random 7.3). The
    rule driver still violates on 6/20 seeds: highway-env's traffic brakes to the lanes' 20 m/s
    limit and below, while the meta-actions cannot go under 20 m/s, so boxed in it tailgates.
    """

    fast_config = {"duration": 20}


class SafeMergeContinuousEnv(SafeMergeEnv):
    """``merge-continuous``: the merge, driven by acceleration and steering.

    reward_threshold 56.0: 90 % of the rule driver's 62.9 ± 3.8 (seeds 0–19, 1 violation; random
    2.7, 20/20).
    """

    continuous = True


class IntersectionIDMVehicle(IDMVehicle):
    """highway-env's IDM vehicle, for the intersection to retune.

    highway-env's intersection sets its traffic's IDM constants on the class it is given; given
    IDMVehicle itself, it would change every later scenario's traffic in the same process.
    """


class SafeIntersectionEnv(SafeDriving, IntersectionEnv):
    """``intersection``: highway-env's 4-way crossing, turning left to ``o1``, speed actions only.

    reward_threshold 2.9: 90 % of the rule driver's 3.2 ± 1.4 (seeds 0–19, no violation; random
    2.4, 12/20). A low bar: the rule driver yields to every predicted conflict and mostly runs out
    of time before it crosses; a driver that crosses when it safely can scores up to 9.
    """

    fast_config = {"other_vehicles_type": "envs.highway.IntersectionIDMVehicle"}

    def _destination(self) -> str | None:
        return super()._destination() or self.config["destination"]


class SafeIntersectionContinuousEnv(SafeIntersectionEnv):
    """``intersection-continuous``: the crossing, driven by acceleration and steering.

    reward_threshold 15.0: 90 % of the rule driver's 16.9 ± 6.2 (seeds 0–19, 1 violation; random
    4.9, 19/20). As timid as on the discrete crossing.
    """

    continuous = True


class SafeRoundaboutEnv(SafeDriving, RoundaboutEnv):
    """``roundabout``: highway-env's 2-lane roundabout, entering from the south, leaving north.

    reward_threshold 8.6: 90 % of the rule driver's 9.6 ± 0.7 (seeds 0–19, 4 violations; random
    6.4, 17/20).
    """

    EGO_DESTINATION = "nxs"  # where highway-env's roundabout sends its ego
    SPEED_SCALE = 16.0  # m/s, the top of highway-env's roundabout set-points

    @property
    def cruise_speed(self) -> float:
        return self.SPEED_SCALE

    def _destination(self) -> str | None:
        return super()._destination() or self.EGO_DESTINATION


class SafeRoundaboutContinuousEnv(SafeRoundaboutEnv):
    """``roundabout-continuous``: the roundabout, driven by acceleration and steering.

    reward_threshold 44.0: 90 % of the rule driver's 48.9 ± 4.2 (seeds 0–19, 4 violations; random
    6.9, 20/20).
    """

    continuous = True

    def _rewards(self, action) -> dict[str, float]:
        rewards = super()._rewards(action)
        rewards["high_speed_reward"] = float(np.clip(self.vehicle.speed / self.SPEED_SCALE, 0, 1))
        return rewards
