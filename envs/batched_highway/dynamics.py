"""One simulation step of K highways at once: highway-env's ``road.act()`` then ``road.step(dt)``.

Every formula is highway-env's (``ControlledVehicle``, ``IDMVehicle``, ``Vehicle.step``,
``Road.neighbour_vehicles``, ``RoadObject.handle_collisions``), written over arrays of K envs × M
vehicles and evaluated in the same floating-point order, its dot products and norms through
numpy's dot loop as its ``np.dot`` computes them (:func:`dot2`). Two places
where highway-env is sequential are kept sequential:

- its cars act one after the other, and a car already changing lanes aborts when a car *earlier in
  the list* has just decided to change into the same lane (MOBIL decisions themselves read no
  other car's decision, so they are made for all cars at once; only the aborts walk the columns);
- the ego's collision checks run pair by pair, and the last pair's push is the one it keeps.

Only the ego checks collisions (highway-fast turns the others' checks off), as highway-env does.
"""

from __future__ import annotations

import numpy as np

from envs.batched_highway import scenario as sc
from envs.batched_highway.traffic import Traffic, closest_lane, speed_to_index

SQRT_AB = float(np.sqrt(-sc.COMFORT_ACC_MAX * sc.COMFORT_ACC_MIN))


def dot2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products of 2-vectors along the last axis, rounded as highway-env's ``np.dot`` (and
    1-D ``np.linalg.norm``) round them: numpy's dot loop, which a BLAS ``ddot`` may fuse into
    one multiply-add; ``a0 * b0 + a1 * b1`` written out can differ in the last bit."""
    return np.vecdot(a, b)


def norm2(a: np.ndarray) -> np.ndarray:
    """``np.linalg.norm`` of 2-vectors along the last axis, as highway-env computes it."""
    return np.sqrt(dot2(a, a))


def not_zero(x: np.ndarray, eps: float = 1e-2) -> np.ndarray:
    """highway-env's ``utils.not_zero``."""
    return np.where(np.abs(x) > eps, x, np.where(x >= 0, eps, -eps))


def wrap_to_pi(x: np.ndarray) -> np.ndarray:
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class Neighbours:
    """highway-env's ``Road.neighbour_vehicles`` for every car on every lane of the road.

    ``front[l][k, m]`` is the car ahead of car m on lane l (-1: none): of the cars within a
    lane's half width + 1 m of lane l's centre, the nearest with ``x ≥ x_m`` (the last in list
    order on a tie, as highway-env's ``<=`` keeps it); ``rear`` the nearest with ``x < x_m``
    (the first on a tie). Cars are sorted by x once; the nearest car of a lane ahead or behind
    is then a running minimum over the sorted order. An env where two cars share an x (never
    seen, but possible) is searched pair by pair instead, for highway-env's tie rules."""

    def __init__(self, t: Traffic, lanes: int):
        k, m = t.k, t.m
        order = np.argsort(t.x, axis=1, kind="stable")
        rows = np.arange(k)[:, None]
        rank = np.empty_like(order)
        rank[rows, order] = np.arange(m)[None, :]
        xs = t.x[rows, order]
        along = (t.x >= -sc.VEHICLE_LENGTH) & (t.x < sc.LANE_LENGTH + sc.VEHICLE_LENGTH)
        reach = sc.LANE_WIDTH / 2 + sc.ON_LANE_MARGIN
        positions = np.arange(m)[None, :]
        fronts, rears = [], []
        for lane in range(lanes):
            on = ((np.abs(t.y - sc.LANE_WIDTH * lane) <= reach) & along)[rows, order]
            # next_on[k, i]: the first sorted position ≥ i on the lane (m: none), prev_on the
            # last ≤ i (-1: none); a car's front is next_on after it, its rear prev_on before.
            next_on = np.minimum.accumulate(np.where(on, positions, m)[:, ::-1], axis=1)[:, ::-1]
            next_on = np.concatenate([next_on[:, 1:], np.full((k, 1), m)], axis=1)
            prev_on = np.maximum.accumulate(np.where(on, positions, -1), axis=1)
            prev_on = np.concatenate([np.full((k, 1), -1), prev_on[:, :-1]], axis=1)
            front_pos = next_on[rows, rank]
            rear_pos = prev_on[rows, rank]
            front = np.where(front_pos < m, order[rows, np.minimum(front_pos, m - 1)], -1)
            rear = np.where(rear_pos >= 0, order[rows, np.maximum(rear_pos, 0)], -1)
            fronts.append(front)
            rears.append(rear)
        self._front = np.stack(fronts)
        self._rear = np.stack(rears)
        ties = (np.diff(xs, axis=1) == 0).any(axis=1)
        for env in np.flatnonzero(ties):
            self._pairwise(t, env, lanes)
        self._k = np.arange(k)[:, None]
        self._m = np.arange(m)[None, :]

    def _pairwise(self, t: Traffic, env: int, lanes: int) -> None:
        """highway-env's search itself, for one env: every car against every other."""
        x, y = t.x[env], t.y[env]
        reach = sc.LANE_WIDTH / 2 + sc.ON_LANE_MARGIN
        along = (x >= -sc.VEHICLE_LENGTH) & (x < sc.LANE_LENGTH + sc.VEHICLE_LENGTH)
        for lane in range(lanes):
            on = (np.abs(y - sc.LANE_WIDTH * lane) <= reach) & along
            for a in range(t.m):
                front = rear = -1
                s_front = s_rear = None
                for b in range(t.m):
                    if b == a or not on[b]:
                        continue
                    if x[a] <= x[b] and (s_front is None or x[b] <= s_front):
                        s_front, front = x[b], b
                    if x[b] < x[a] and (s_rear is None or x[b] > s_rear):
                        s_rear, rear = x[b], b
                self._front[lane, env, a] = front
                self._rear[lane, env, a] = rear

    def on(self, lane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(front, rear) of every car on the per-car ``lane`` (K, M), which must be valid."""
        return self._front[lane, self._k, self._m], self._rear[lane, self._k, self._m]

    def at(self, lane: np.ndarray, ks: np.ndarray, ms: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
        """(front, rear) of cars (ks, ms) on ``lane``, one per car."""
        return self._front[lane, ks, ms], self._rear[lane, ks, ms]


class Kinematics:
    """What IDM reads of every car, stacked once per simulation step so that reading another
    car's is one gather: x, speed, target speed (within the lanes' limit), cos and sin of its
    heading."""

    X, SPEED, TARGET, COS, SIN = range(5)

    def __init__(self, t: Traffic):
        self.rows = np.arange(t.k)[:, None]
        self.table = np.stack([t.x, t.speed, np.clip(t.target_speed, 0, sc.SPEED_LIMIT),
                               np.cos(t.heading), np.sin(t.heading)], axis=-1)
        self.own = self.table

    def subset(self, ks: np.ndarray, ms: np.ndarray) -> Kinematics:
        """The same table, asked about cars (ks, ms) only: indices are then 1-D, one per car."""
        sub = object.__new__(Kinematics)
        sub.rows, sub.table, sub.own = ks, self.table, self.table[ks, ms]
        return sub

    def of(self, index: np.ndarray | None) -> np.ndarray:
        """The columns of cars ``index`` (-1 reads car 0, to be masked; None: the asking cars
        themselves)."""
        if index is None:
            return self.own
        return self.table[self.rows, np.maximum(index, 0)]


def idm(kin: Kinematics, delta: np.ndarray, ego: np.ndarray | None,
        front: np.ndarray | None) -> np.ndarray:
    """``IDMVehicle.acceleration`` called by cars of exponent ``delta`` for car ``ego`` behind
    car ``front`` (indices per (k, q), -1 for none, None for the caller itself; no ego gives 0,
    no front no gap term)."""
    e = kin.of(ego)
    v = e[..., kin.SPEED]
    acc = sc.COMFORT_ACC_MAX * (1 - np.power(np.maximum(v, 0)
                                              / np.abs(not_zero(e[..., kin.TARGET])), delta))
    has_front = np.bool_(True) if front is None else front >= 0
    if has_front.any():
        f = kin.of(front)
        d = f[..., kin.X] - e[..., kin.X]
        gap = desired_gap(v, e[..., kin.COS], e[..., kin.SIN], f[..., kin.SPEED],
                          f[..., kin.COS], f[..., kin.SIN])
        acc = np.where(has_front,
                       acc - sc.COMFORT_ACC_MAX * np.power(gap / not_zero(d), 2), acc)
    return acc if ego is None else np.where(ego >= 0, acc, 0.0)


def desired_gap(v, cos_h, sin_h, v_front, cos_front, sin_front):
    """``IDMVehicle.desired_gap`` (velocities projected on the follower's heading)."""
    relative = np.stack([v * cos_h - v_front * cos_front, v * sin_h - v_front * sin_front], -1)
    dv = dot2(relative, np.stack([cos_h, sin_h], -1))
    return sc.DISTANCE_WANTED + v * sc.TIME_WANTED + v * dv / (2 * SQRT_AB)


def steering_control(t: Traffic, target_lane: np.ndarray) -> np.ndarray:
    """``ControlledVehicle.steering_control`` toward the centre of ``target_lane`` (straight
    lanes: the lane's heading is 0 everywhere), clipped to the steering limit."""
    lateral = t.y - sc.LANE_WIDTH * target_lane
    lateral_speed = -sc.KP_LATERAL * lateral
    heading_command = np.arcsin(np.clip(lateral_speed / not_zero(t.speed), -1, 1))
    heading_ref = 0.0 + np.clip(heading_command, -np.pi / 4, np.pi / 4)
    heading_rate = sc.KP_HEADING * wrap_to_pi(heading_ref - t.heading)
    slip = np.arcsin(np.clip(sc.LENGTH / 2 / not_zero(t.speed) * heading_rate, -1, 1))
    steering = np.arctan(2 * np.tan(slip))
    return np.clip(steering, -sc.MAX_STEERING, sc.MAX_STEERING)


def reachable(x: np.ndarray, y: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """``AbstractLane.is_reachable_from``: within two lane widths, and along the lane."""
    lateral = y - sc.LANE_WIDTH * lane
    return ((np.abs(lateral) <= 2 * sc.LANE_WIDTH)
            & (x >= 0) & (x < sc.LANE_LENGTH + sc.VEHICLE_LENGTH))


def ego_meta_action(t: Traffic, actions: np.ndarray, lanes: int, rows: np.ndarray) -> None:
    """``MDPVehicle.act`` with a meta-action, for the envs in ``rows``: a set-point one up or
    down from the current speed's nearest, or a lane change to a reachable lane."""
    a = actions[rows]
    speed = t.speed[rows, 0]
    index = t.speed_index[rows]
    faster, slower = a == sc.FASTER, a == sc.SLOWER
    moved = np.where(faster, speed_to_index(speed) + 1, speed_to_index(speed) - 1)
    index = np.where(faster | slower, np.clip(moved, 0, sc.TARGET_SPEEDS.size - 1), index)
    t.speed_index[rows] = index
    t.target_speed[rows, 0] = np.where(faster | slower, sc.TARGET_SPEEDS[index],
                                       t.target_speed[rows, 0])
    side = np.where(a == sc.LANE_RIGHT, 1, np.where(a == sc.LANE_LEFT, -1, 0))
    target = t.target_lane[rows, 0]
    wanted = np.clip(target + side, 0, lanes - 1)
    lateral = t.y[rows, 0] - sc.LANE_WIDTH * wanted
    x = t.x[rows, 0]
    ok = ((side != 0) & (np.abs(lateral) <= 2 * sc.LANE_WIDTH) & (x >= 0)
          & (x < sc.LANE_LENGTH + sc.VEHICLE_LENGTH))
    t.target_lane[rows, 0] = np.where(ok, wanted, target)


def act(t: Traffic, lanes: int, continuous: bool) -> None:
    """``road.act()``: the ego's controllers (discrete) and every IDM car's IDM and MOBIL."""
    if not continuous:  # its steering below, with the cars' (its target lane is its own)
        t.acceleration[:, 0] = sc.KP_A * (t.target_speed[:, 0] - t.speed[:, 0])
    idm_car = ~t.crashed
    idm_car[:, 0] = False
    nb = Neighbours(t, lanes)
    kin = Kinematics(t)
    front_own, rear_own = nb.on(t.lane)
    me = None  # idm()'s "the calling car itself"

    # MOBIL: cars in their lane whose one-second timer has run out decide for all at once.
    pre_target = t.target_lane.copy()
    changing = idm_car & (t.lane != pre_target)
    deciding = idm_car & ~changing & (t.timer > sc.LANE_CHANGE_DELAY)
    t.timer[deciding] = 0
    decided = pre_target.copy()
    own_a = idm(kin, t.delta, me, front_own)  # IDM behind the own lane's leader
    if deciding.any():
        # Only the deciding cars (about one in five each step) are asked, as 1-D arrays.
        ks, ms = np.nonzero(deciding)
        sub = kin.subset(ks, ms)
        delta = t.delta[ks, ms]
        x, y, lane_now = t.x[ks, ms], t.y[ks, ms], t.lane[ks, ms]
        moving = np.abs(t.speed[ks, ms]) >= 1
        own_front, own_rear = front_own[ks, ms], rear_own[ks, ms]
        self_a = own_a[ks, ms]
        old_follower_a = idm(sub, delta, own_rear, me)
        old_follower_pred_a = idm(sub, delta, own_rear, own_front)
        for side in (-1, 1):  # highway-env's side_lanes: the left one first, then the right
            lane = lane_now + side
            valid = (lane >= 0) & (lane < lanes)
            lane_c = np.clip(lane, 0, lanes - 1)
            new_front, new_rear = nb.at(lane_c, ks, ms)
            new_follower_a = idm(sub, delta, new_rear, new_front)
            new_follower_pred_a = idm(sub, delta, new_rear, me)
            self_pred_a = idm(sub, delta, me, new_front)
            jerk = (self_pred_a - self_a + sc.POLITENESS
                    * (new_follower_pred_a - new_follower_a + old_follower_pred_a
                       - old_follower_a))
            ok = (valid & reachable(x, y, lane_c) & moving
                  & ~(new_follower_pred_a < -sc.LANE_CHANGE_MAX_BRAKING_IMPOSED)
                  & ~(jerk < sc.LANE_CHANGE_MIN_ACC_GAIN))
            decided[ks[ok], ms[ok]] = lane_c[ok]

    final = decided
    if changing.any():
        final = _aborts(t, kin, changing, pre_target, decided, continuous)
    t.target_lane = np.where(idm_car, final, t.target_lane)

    # IDM along the own lane, and the target lane's too while changing; the lateral controller.
    acc = own_a
    lane_change = idm_car & (t.lane != t.target_lane)
    if lane_change.any():
        front_target, _ = nb.on(t.target_lane)
        acc = np.where(lane_change,
                       np.minimum(acc, idm(kin, t.delta, me, front_target)), acc)
    acc = np.clip(acc, -sc.ACC_MAX, sc.ACC_MAX)
    steering = steering_control(t, t.target_lane)  # clipped, as highway-env's act clips again
    t.acceleration = np.where(idm_car, acc, t.acceleration)
    t.steering = np.where(idm_car, steering, t.steering)
    if not continuous:
        t.steering[:, 0] = steering[:, 0]


def _aborts(t: Traffic, kin: Kinematics, changing: np.ndarray, pre_target: np.ndarray,
            decided: np.ndarray, continuous: bool) -> np.ndarray:
    """Targets after the aborts of lane changes under way (``change_lane_policy``).

    highway-env's car j gives up its change to lane T when another controlled car not on T is
    changing into T less than the desired gap ahead of it. Its cars act in list order, so car
    j sees the cars before it with the targets they have just chosen, those after it with the
    ones they had. An abort only ever removes a car from the later cars' reasons (its target
    becomes its own lane), so the cars that would abort if no car before them did are a
    superset of those that do: only their columns are walked, in order."""
    m = t.m
    ks, js = np.nonzero(changing)  # the cars changing lanes, one row each
    table = kin.table
    me = table[ks, js][:, None, :]
    d = table[ks, :, kin.X] - me[..., kin.X]
    d_star = desired_gap(me[..., kin.SPEED], me[..., kin.COS], me[..., kin.SIN],
                         table[ks, :, kin.SPEED], table[ks, :, kin.COS], table[ks, :, kin.SIN])
    tj = pre_target[ks, js][:, None]
    close = (d > 0) & (d < d_star) & (t.lane[ks] != tj)
    if continuous:
        close[:, 0] = False  # a plain Vehicle is not a ControlledVehicle
    before = np.arange(m)[None, :] < js[:, None]
    seen = np.where(before, decided[ks], pre_target[ks])
    could = np.flatnonzero((close & (seen == tj)).any(axis=1))
    final = decided.copy()
    for c in could[np.argsort(js[could], kind="stable")]:  # column by column, in list order
        k, j = ks[c], js[c]
        current = np.where(np.arange(m) < j, final[k], pre_target[k])
        if (close[c] & (current == tj[c])).any():
            final[k, j] = t.lane[k, j]
    return final


def step(t: Traffic, dt: float, lanes: int) -> None:
    """``road.step(dt)``: every car's kinematic bicycle (Euler), then the ego's collisions."""
    # Vehicle.clip_actions: a crashed car brakes to a stop with its wheels straight.
    steering = np.where(t.crashed, 0.0, t.steering)
    acc = np.where(t.crashed, -1.0 * t.speed, t.acceleration)
    acc = np.where(t.speed > sc.MAX_SPEED, np.minimum(acc, 1.0 * (sc.MAX_SPEED - t.speed)),
                   np.where(t.speed < sc.MIN_SPEED,
                            np.maximum(acc, 1.0 * (sc.MIN_SPEED - t.speed)), acc))
    t.steering, t.acceleration = steering, acc
    t.timer[:, 1:] += dt
    beta = np.arctan(1 / 2 * np.tan(steering))
    t.x = t.x + t.speed * np.cos(t.heading + beta) * dt
    t.y = t.y + t.speed * np.sin(t.heading + beta) * dt
    if t.has_impact.any():
        t.x = t.x + np.where(t.has_impact, t.impact[..., 0], 0.0)
        t.y = t.y + np.where(t.has_impact, t.impact[..., 1], 0.0)
        t.crashed |= t.has_impact
        t.has_impact[:] = False
    t.heading = t.heading + t.speed * np.sin(beta) / (sc.LENGTH / 2) * dt
    t.speed = t.speed + acc * dt
    t.lane = closest_lane(t.y, t.x, t.heading, lanes)
    collide_ego(t, dt)


def collide_ego(t: Traffic, dt: float) -> None:
    """``handle_collisions`` of the ego with each other car in list order: highway-env's
    circle pre-check, then its separating-axis test of the two rectangles, swept by a step of
    their velocities. An overlap crashes both; a predicted one pushes them apart next step."""
    dx = t.x[:, 1:] - t.x[:, :1]
    dy = t.y[:, 1:] - t.y[:, :1]
    near = norm2(np.stack([dx, dy], -1)) <= sc.DIAGONAL + t.speed[:, :1] * dt
    if not near.any():
        return
    ks, js = np.nonzero(near)  # (k, j) in row-major order: each env's pairs in list order
    js = js + 1
    a = _polygon(t.x[ks, 0], t.y[ks, 0], t.heading[ks, 0])
    b = _polygon(t.x[ks, js], t.y[ks, js], t.heading[ks, js])
    va = _velocity(t.speed[ks, 0], t.heading[ks, 0]) * dt
    vb = _velocity(t.speed[ks, js], t.heading[ks, js]) * dt
    intersecting, will, translation = polygons_intersecting(a, b, va, vb)
    wk, wj, wt = ks[will], js[will], translation[will]
    if wk.size:
        t.impact[wk, wj] = -wt / 2
        t.has_impact[wk, wj] = True
        last = np.r_[wk[1:] != wk[:-1], True]  # the ego keeps its last pair's push
        t.impact[wk[last], 0] = wt[last] / 2
        t.has_impact[wk[last], 0] = True
    t.crashed[ks[intersecting], 0] = True
    t.crashed[ks[intersecting], js[intersecting]] = True


def _velocity(speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
    return speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)


_CORNERS = np.array([[-sc.LENGTH / 2, -sc.WIDTH / 2], [-sc.LENGTH / 2, +sc.WIDTH / 2],
                     [+sc.LENGTH / 2, +sc.WIDTH / 2], [+sc.LENGTH / 2, -sc.WIDTH / 2]]).T


def _polygon(x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """``RoadObject.polygon``: (C, 5, 2), the four corners and the first again."""
    c, s = np.cos(heading), np.sin(heading)
    px, py = _CORNERS
    wx = c[:, None] * px + (-s)[:, None] * py + x[:, None]
    wy = s[:, None] * px + c[:, None] * py + y[:, None]
    points = np.stack([wx, wy], axis=-1)
    return np.concatenate([points, points[:, :1]], axis=1)


def _interval_distance(min_a, max_a, min_b, max_b):
    return np.where(min_a < min_b, min_b - max_a, min_a - max_b)


def polygons_intersecting(a: np.ndarray, b: np.ndarray, disp_a: np.ndarray,
                          disp_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``utils.are_polygons_intersecting`` for C pairs of closed polygons: (are intersecting,
    will intersect within the displacements, the translation that separates them).

    highway-env walks the edges' normals (A's, then B's) and stops early only once both answers
    are no, when the translation is not used; so all axes are computed at once here, and the
    translation's axis is the first of least |distance|, as its strict ``<`` keeps it."""
    p1 = np.concatenate([a[:, :-1], b[:, :-1]], axis=1)  # (C, 8, 2): each edge's start
    p2 = np.concatenate([a[:, 1:], b[:, 1:]], axis=1)  # and end
    normal = np.stack([-p2[..., 1] + p1[..., 1], p2[..., 0] - p1[..., 0]], axis=-1)
    normal = normal / norm2(normal)[..., None]
    proj_a = dot2(a[:, None, :, :], normal[:, :, None, :])  # (C, 8 axes, 5 points)
    proj_b = dot2(b[:, None, :, :], normal[:, :, None, :])
    min_a, max_a = proj_a.min(axis=2), proj_a.max(axis=2)
    min_b, max_b = proj_b.min(axis=2), proj_b.max(axis=2)
    intersecting = ~(_interval_distance(min_a, max_a, min_b, max_b) > 0).any(axis=1)
    vp = dot2(normal, (disp_a - disp_b)[:, None, :])
    min_a = np.where(vp < 0, min_a + vp, min_a)
    max_a = np.where(vp < 0, max_a, max_a + vp)
    swept = _interval_distance(min_a, max_a, min_b, max_b)
    will = ~(swept > 0).any(axis=1)
    distance = np.abs(swept)
    best = np.argmin(distance, axis=1)
    rows = np.arange(a.shape[0])
    axis = normal[rows, best]
    centre = a[:, :-1].mean(axis=1) - b[:, :-1].mean(axis=1)
    toward = dot2(centre, axis) > 0
    axis = np.where(toward[:, None], axis, -axis)
    return intersecting, will, distance[rows, best][:, None] * axis
