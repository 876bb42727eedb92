"""IDM car-following with MOBIL lane changes for the ego of the highway-env worlds.

Longitudinal, the Intelligent Driver Model (Treiber, Hennecke and Helbing, 2000):

    a = a_max [1 − (v / v0)^δ − (s* / s)²],
    s* = s0 + max(0, v T + v (v − v_lead) / (2 √(a_max b)))

with s the bumper-to-bumper gap to the leader and highway-env's IDM parameters (a_max 3 m/s²,
b 5 m/s², δ 4, s0 5 m, T 1.5 s, raised to ``headway_s`` + 0.5 s if the danger threshold is set
higher, so that following at equilibrium never counts as tailgating). v0 is the speed the
scenario's reward asks for (not the lanes' speed limits: the merge's say 20 m/s, its reward and
its meta-actions ask for 20 to 30). The leader is the nearest of

- the vehicle ahead in the ego's lane (and in its target lane while changing lanes), and
- a virtual stopped vehicle just short of the first *conflict*: the first point of the ego's
  path, driven while speeding up comfortably and sampled every 0.25 s up to 4 s, that another
  vehicle, driven at constant speed along its target lane and route
  (:func:`controllers.highway_model.predict_along_route`), would overlap (with 2 m and 0.5 m to
  spare) within 0.75 s either way. Conflicts closer than the ego could stop for at
  5 m/s² are left out: braking there would park it in the other's way. This is what makes the
  driver yield at the intersection and the roundabout, and to cars merging or cutting in.

Lateral, on open roads (highway, merge), MOBIL (Kesting, Treiber and Helbing, 2007): move to an
adjacent lane when

    ã_ego − a_ego + p (ã_new_follower − a_new_follower + ã_old_follower − a_old_follower)
        > Δa_th − bias   (bias > 0 for a move to the right, which highway-env rewards),

with politeness p 0.3, Δa_th 0.2 m/s², bias 0.2 m/s², provided the new follower would brake less
than 2 m/s², the ego keeps a time headway of ``headway_s`` + 0.5 s to its new leader (or, when
its own lane's headway is already below that, one better than its own and ``headway_s`` + 0.1 s
at least: the discrete ego cannot slow below 20 m/s, so moving over is its way out), and 2 s
have passed since the last change. On routed roads (intersection, roundabout) the ego keeps to
its route's lanes.

Discrete variants get a meta-action: the lane change MOBIL asks for (it has checked that it is
safe); else SLOWER when IDM brakes harder than 2.5 m/s²; else FASTER, SLOWER or IDLE toward the
highest speed set-point at which IDM, with the same gap and leader, would still accelerate
(≥ −0.5 m/s²).

Continuous variants get IDM's acceleration and a pure-pursuit steering angle: the arc, tangent
to the car's motion, through the point of the followed lane 0.6 s of travel ahead (6 to 30 m),
inverted through highway-env's kinematic bicycle (yaw rate v sin β / (L/2), tan δ = 2 tan β);
both are scaled to highway-env's [-1, 1] action ranges. The aim point stays on the followed lane,
extended past its end, and the next route lane is taken 2.5 m before that end, as highway-env's
own cars do: its lanes do not always meet, and cutting across the gap can leave the road.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from controllers.highway_model import predict_along_route
from controllers.options import NoOptions

if TYPE_CHECKING:
    import gymnasium as gym

    from envs.highway import RoadState

# IDM: highway-env's IDM vehicles' parameters.
A_MAX = 3.0  # m/s², comfortable acceleration
B_COMFORT = 5.0  # m/s², comfortable deceleration
B_MAX = 5.0  # m/s², the hardest braking counted on (highway-env's continuous action's limit)
DELTA = 4.0
S0 = 5.0  # m, jam gap bumper to bumper
TIME_GAP = 1.5  # s
HEADWAY_BUFFER = 0.5  # s kept above the danger threshold
ESCAPE_MARGIN = 0.1  # s above the threshold that a lane change out of a closing gap must keep
# MOBIL
POLITENESS = 0.3
GAIN_THRESHOLD = 0.2  # m/s²
RIGHT_BIAS = 0.2  # m/s²
B_SAFE = 2.0  # m/s², most braking a lane change may impose on the new follower
LANE_CHANGE_DELAY = 2.0  # s
# Meta-action choice
EMERGENCY_BRAKE = 2.5  # m/s²
SETPOINT_ACCEPT = -0.5  # m/s²
# Conflict prediction
PREDICTION_TIMES = tuple(0.25 * k for k in range(17))  # s, now to 4 s
CONFLICT_WINDOW = 0.75  # s
CONFLICT_RADIUS = 60.0  # m around the ego searched for conflicts
BUFFER_LONG, BUFFER_LAT = 2.0, 0.5  # m
# Lane keeping: pure pursuit of the point this far ahead along the ego's path
PURSUIT_TIME = 0.6  # s of travel
PURSUIT_MIN, PURSUIT_MAX = 6.0, 30.0  # m
LANE_END = 2.5  # m before a route lane's end where the next one is taken (highway-env's)


def idm_acceleration(v: float, v0: float, gap: float = math.inf, v_lead: float = 0.0,
                     time_gap: float = TIME_GAP) -> float:
    """IDM's acceleration at speed ``v`` toward ``v0``, ``gap`` metres behind a leader."""
    free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** DELTA
    if gap == math.inf:
        return A_MAX * free
    s_star = S0 + max(0.0, v * time_gap + v * (v - v_lead) / (2.0 * math.sqrt(A_MAX * B_COMFORT)))
    return A_MAX * (free - (s_star / max(gap, 0.1)) ** 2)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _to_unit(value: float, lo: float, hi: float) -> float:
    """A physical command → highway-env's [-1, 1] action coordinate, clipped."""
    return float(np.clip(2.0 * (value - lo) / (hi - lo) - 1.0, -1.0, 1.0))


class HighwayRuleController:
    kind = "rule"
    envs = ("safedrl/Highway-v0", "safedrl/HighwayContinuous-v0", "safedrl/HighwayBatched-v0",
            "safedrl/HighwayBatchedContinuous-v0", "safedrl/Merge-v0",
            "safedrl/MergeContinuous-v0", "safedrl/Intersection-v0",
            "safedrl/IntersectionContinuous-v0", "safedrl/Roundabout-v0",
            "safedrl/RoundaboutContinuous-v0")
    Options = NoOptions

    def __init__(self, env: gym.Env, options: NoOptions | None = None):
        if not hasattr(env, "road_state"):
            raise TypeError(f"{type(self).__name__} drives safedrl's highway-env worlds, which "
                            f"expose road_state(); got {type(env).__name__}")
        self.env = env
        self.reset()

    def reset(self) -> None:
        self._ego = None  # the ego this episode's state belongs to
        self._lane_id: int | None = None  # continuous, open road: the lane being kept
        self._route_pos = 0  # continuous, routed road: index of the route lane being followed
        self._clock = 0.0
        self._last_change = -math.inf

    # -- the decision ----------------------------------------------------------------------

    def act(self, obs: Any, explore: bool = False) -> Any:
        st: RoadState = self.env.road_state()
        ego = st.ego
        if ego is not self._ego:  # a new episode (highway-env makes a new ego), reset or not
            self.reset()
            self._ego = ego
        target = self._target_lane(st)
        time_gap = max(TIME_GAP, st.headway_s + HEADWAY_BUFFER)
        v0 = st.cruise_speed

        acc, leaders = self._follow(st, ego.lane_index, v0, time_gap)
        if target != ego.lane_index:
            acc_t, leaders_t = self._follow(st, target, v0, time_gap)
            acc, leaders = min(acc, acc_t), leaders + leaders_t
        conflict = self._conflict_distance(st, target, v0, leaders)
        acc = min(acc, idm_acceleration(ego.speed, v0, conflict - ego.LENGTH, 0.0, time_gap))

        change = None
        if not st.route and target == ego.lane_index and (
                self._clock - self._last_change >= LANE_CHANGE_DELAY):
            change = self._mobil(st, acc, v0, time_gap)
            if change is not None:
                self._last_change = self._clock
        self._clock += st.decision_period

        if st.continuous:
            if change is not None:
                self._lane_id = change[2]
                target = change
            return self._continuous_action(st, target, acc)
        return self._meta_action(st, acc, change, conflict, leaders, v0, time_gap)

    def _meta_action(self, st: RoadState, acc: float, change, conflict: float, leaders,
                     v0: float, time_gap: float) -> int:
        a = st.actions
        ego = st.ego
        if change is not None:
            return a["LANE_LEFT"] if change[2] < ego.lane_index[2] else a["LANE_RIGHT"]
        if acc < -EMERGENCY_BRAKE and "SLOWER" in a:
            return a["SLOWER"]
        # The highest set-point at which IDM, facing the same leaders, would not brake.
        wanted = 0
        for i, v in enumerate(st.target_speeds):
            worst = idm_acceleration(v, v0, conflict - ego.LENGTH, 0.0, time_gap)
            for _, gap, v_lead in leaders:
                worst = min(worst, idm_acceleration(v, v0, gap, v_lead, time_gap))
            if worst >= SETPOINT_ACCEPT or i == 0:
                wanted = i
        if wanted > ego.speed_index and "FASTER" in a:
            return a["FASTER"]
        if wanted < ego.speed_index and "SLOWER" in a:
            return a["SLOWER"]
        return a["IDLE"]

    # -- longitudinal ----------------------------------------------------------------------

    def _follow(self, st: RoadState, lane_index, v0: float, time_gap: float):
        """IDM's acceleration behind the leader on ``lane_index``, and [(leader, gap, speed)].

        The leader is the env's vehicle ahead on that lane, or a nearer one ahead that is
        changing into it (highway-env sets its target lane when it decides to)."""
        ego = st.ego
        leader, gap = st.leader(lane_index)
        lane = st.road.network.get_lane(lane_index)
        s_ego = lane.local_coordinates(ego.position)[0]
        for other in st.road.vehicles:
            if (getattr(other, "target_lane_index", None) == lane_index
                    and other.lane_index != lane_index and other is not ego):
                cut_in = (lane.local_coordinates(other.position)[0] - s_ego
                          - 0.5 * (ego.LENGTH + other.LENGTH))
                if -0.5 * (ego.LENGTH + other.LENGTH) <= cut_in < gap:
                    leader, gap = other, cut_in
        if leader is None:
            return idm_acceleration(ego.speed, v0, time_gap=time_gap), []
        v_lead = float(leader.speed)  # along its lane, which is ours
        return idm_acceleration(ego.speed, v0, gap, v_lead, time_gap), [(leader, gap, v_lead)]

    def _path(self, st: RoadState, target) -> list:
        """The lanes the ego will drive, from its target lane on."""
        for i, lane_index in enumerate(st.route):
            if lane_index[:2] == target[:2]:
                return [target, *st.route[i + 1:]]
        return [target]

    def _conflict_distance(self, st: RoadState, target, v0: float, leaders) -> float:
        """Path distance the ego would cover before its first predicted conflict (inf if none).

        A conflict: another vehicle predicted where the ego is predicted to be, within
        CONFLICT_WINDOW seconds either way (timing is where predictions err most). Conflicts the
        ego could not stop short of even braking hard are left out: braking there would only
        park it in the other's way, so it carries on."""
        ego = st.ego
        net = st.road.network
        path = self._path(st, target)
        s_start = net.get_lane(path[0]).local_coordinates(ego.position)[0]
        must_pass = ego.LENGTH + ego.speed ** 2 / (2.0 * B_MAX)
        ego_points = []
        for t in PREDICTION_TIMES:
            ds = min(ego.speed + 0.5 * A_MAX * t, max(v0, ego.speed)) * t
            if ds >= must_pass:
                pos, heading = net.position_heading_along_route(path, s_start + ds, 0.0, path[0])
                ego_points.append((pos, heading, ds, t))
        if not ego_points:
            return math.inf
        followed = [leader for leader, _, _ in leaders]
        own_lanes = (ego.lane_index, target)
        ex, ey = ego.position
        cos_e, sin_e = math.cos(ego.heading), math.sin(ego.heading)
        first = math.inf
        for other in st.road.vehicles:
            if other is ego or any(other is f for f in followed):
                continue  # the car-following term handles the leaders
            dx, dy = other.position[0] - ex, other.position[1] - ey
            along = dx * cos_e + dy * sin_e
            if dx * dx + dy * dy > CONFLICT_RADIUS ** 2 or along < -ego.LENGTH:
                continue  # far away, or behind: not ours to yield to
            if along > 0.0 and other.lane_index in own_lanes:
                continue  # further ahead in our lanes, behind a leader
            predicted = predict_along_route(net, other, PREDICTION_TIMES)
            for pe, he, ds, t in ego_points:
                if ds >= first:
                    break
                if any(abs(t - t_o) <= CONFLICT_WINDOW and _overlap(pe, he, ego, po, ho, other)
                       for t_o, (po, ho) in zip(PREDICTION_TIMES, predicted, strict=True)):
                    first = ds
                    break
        return first

    # -- lateral ---------------------------------------------------------------------------

    def _mobil(self, st: RoadState, acc_here: float, v0: float, time_gap: float):
        """The adjacent lane MOBIL moves to, or None; ``acc_here`` is the ego's acceleration in
        its lane, conflicts included, so that a merging car ahead is a reason to move over."""
        ego = st.ego
        old_rear = st.neighbours(ego.lane_index)[1]
        old_rear_gain = 0.0
        if old_rear is not None:
            _, gap_to_ego = st.leader(ego.lane_index, of=old_rear)
            leader, gap_leader = st.leader(ego.lane_index)
            v_r0 = getattr(old_rear, "target_speed", old_rear.speed)
            now = idm_acceleration(old_rear.speed, v_r0, gap_to_ego, ego.speed)
            after = (idm_acceleration(old_rear.speed, v_r0) if leader is None else
                     idm_acceleration(old_rear.speed, v_r0,
                                      gap_to_ego + ego.LENGTH + gap_leader, leader.speed))
            old_rear_gain = after - now
        best, best_gain = None, -math.inf
        # Headway the ego must keep to its new leader: the threshold plus a buffer, or, when
        # its own lane is already closing in, anything better than here and past the threshold.
        gap_here = st.leader(ego.lane_index)[1]
        headway_here = gap_here / ego.speed if ego.speed > 0.0 else math.inf
        needed = min(st.headway_s + HEADWAY_BUFFER,
                     max(headway_here, st.headway_s + ESCAPE_MARGIN))
        for lane_index in st.side_lanes():
            leader, gap = st.leader(lane_index)
            if gap <= 0.0 or (leader is not None and gap < needed * ego.speed):
                continue
            acc_there, _ = self._follow(st, lane_index, v0, time_gap)
            rear = st.neighbours(lane_index)[1]
            rear_gain = 0.0
            if rear is not None:
                lane = st.road.network.get_lane(lane_index)
                gap_rear = (lane.local_coordinates(ego.position)[0]
                            - lane.local_coordinates(rear.position)[0]
                            - 0.5 * (ego.LENGTH + rear.LENGTH))
                v_r0 = getattr(rear, "target_speed", rear.speed)
                after = idm_acceleration(rear.speed, v_r0, gap_rear, ego.speed)
                if gap_rear <= 0.0 or after < -B_SAFE:
                    continue
                before = (idm_acceleration(rear.speed, v_r0) if leader is None else
                          idm_acceleration(rear.speed, v_r0, gap_rear + ego.LENGTH + gap,
                                           leader.speed))
                rear_gain = after - before
            bias = RIGHT_BIAS if lane_index[2] > ego.lane_index[2] else -RIGHT_BIAS
            gain = acc_there - acc_here + POLITENESS * (rear_gain + old_rear_gain) + bias
            if gain > GAIN_THRESHOLD and gain > best_gain:
                best, best_gain = lane_index, gain
        return best

    def _target_lane(self, st: RoadState):
        """The lane the ego is (or should be) following."""
        ego = st.ego
        if not st.continuous:
            return ego.target_lane_index
        if st.route:
            net = st.road.network
            while self._route_pos + 1 < len(st.route):
                lane = net.get_lane(st.route[self._route_pos])
                if (ego.lane_index == st.route[self._route_pos + 1]
                        or lane.local_coordinates(ego.position)[0] > lane.length - LANE_END):
                    self._route_pos += 1
                else:
                    break
            return st.route[self._route_pos]
        _from, _to, _id = ego.lane_index
        if self._lane_id is None:
            self._lane_id = _id
        lanes = len(st.road.network.graph[_from][_to])
        return _from, _to, min(self._lane_id, lanes - 1)

    def _continuous_action(self, st: RoadState, target, acc: float) -> np.ndarray:
        """IDM's acceleration and a pure-pursuit steering angle, in action units."""
        ego = st.ego
        net = st.road.network
        # The aim stays on the target lane, extended past its end: highway-env's lanes do not
        # always meet, and cutting across the gap can leave the road.
        lane = net.get_lane(target)
        s = lane.local_coordinates(ego.position)[0]
        lookahead = float(np.clip(PURSUIT_TIME * ego.speed, PURSUIT_MIN, PURSUIT_MAX))
        aim = lane.position(s + lookahead, 0.0)
        dx, dy = aim[0] - ego.position[0], aim[1] - ego.position[1]
        distance = max(math.hypot(dx, dy), 1.0)
        bearing = math.atan2(dy, dx) - ego.heading
        # Kinematic bicycle: the car moves at heading + slip angle β and turns at
        # v sin β / (L / 2); the arc through the aim point, tangent to that motion, has
        # curvature 2 sin(bearing − β) / distance, so sin β = (L / distance) sin(bearing − β).
        beta = 0.0
        for _ in range(3):
            beta = math.asin(float(np.clip(
                ego.LENGTH / distance * math.sin(_wrap(bearing - beta)), -1.0, 1.0)))
        steering = math.atan(2.0 * math.tan(beta))
        return np.array([_to_unit(acc, *st.acceleration_range),
                         _to_unit(steering, *st.steering_range)], dtype=np.float32)


def _overlap(pe, he: float, ego, po, ho: float, other) -> bool:
    """Whether ``other`` at (po, ho) overlaps the ego at (pe, he), with buffers, in the ego's
    frame (the other's footprint bounded by its box in that frame)."""
    c, s = math.cos(he), math.sin(he)
    dx, dy = po[0] - pe[0], po[1] - pe[1]
    lon, lat = dx * c + dy * s, -dx * s + dy * c
    rc, rs = abs(math.cos(ho - he)), abs(math.sin(ho - he))
    half_lon = 0.5 * (ego.LENGTH + other.LENGTH * rc + other.WIDTH * rs) + BUFFER_LONG
    half_lat = 0.5 * (ego.WIDTH + other.LENGTH * rs + other.WIDTH * rc) + BUFFER_LAT
    return abs(lon) < half_lon and abs(lat) < half_lat
