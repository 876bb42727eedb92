"""The state of K highways as arrays, and how each is spawned.

Vehicle ``m`` of env ``k`` is column ``m`` of row ``k`` in every array; column 0 is the ego,
the others are highway-env's IDM vehicles in the order highway-env keeps them (its road's
vehicle list: the order matters where highway-env breaks ties and sweeps its cars one by one).

Spawning replays highway-env's ``HighwayEnv._create_vehicles`` draw for draw on the env's own
``numpy.random.Generator`` (gymnasium's ``np_random`` of the same seed), so that seed ``s`` here
starts the very traffic that seed ``s`` starts in highway-env's ``highway``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from envs.batched_highway import scenario as sc
from envs.batched_highway.scenario import Scenario


@dataclass
class Traffic:
    """K envs of M vehicles (column 0 the ego)."""

    k: int
    m: int
    x: np.ndarray = field(init=False)  # m, along the road
    y: np.ndarray = field(init=False)  # m, across (lane i's centre at 4 i)
    heading: np.ndarray = field(init=False)  # rad
    speed: np.ndarray = field(init=False)  # m/s
    lane: np.ndarray = field(init=False)  # the lane highway-env tracks the car on (closest)
    target_lane: np.ndarray = field(init=False)  # the lane its controller steers to
    target_speed: np.ndarray = field(init=False)  # m/s (the ego's continuous car has none: 0)
    crashed: np.ndarray = field(init=False)
    impact: np.ndarray = field(init=False)  # (K, M, 2): a collision's push, applied next step
    has_impact: np.ndarray = field(init=False)
    timer: np.ndarray = field(init=False)  # s since the last MOBIL decision (IDM cars)
    delta: np.ndarray = field(init=False)  # IDM's exponent, drawn per car
    steering: np.ndarray = field(init=False)  # rad, the action held until the next act
    acceleration: np.ndarray = field(init=False)  # m/s²
    speed_index: np.ndarray = field(init=False)  # (K,) the ego's meta-action set-point
    time: np.ndarray = field(init=False)  # (K,) s, highway-env's clock
    steps: np.ndarray = field(init=False)  # (K,) simulation steps so far

    def __post_init__(self) -> None:
        shape = (self.k, self.m)
        for name in ("x", "y", "heading", "speed", "target_speed", "timer", "delta",
                     "steering", "acceleration"):
            setattr(self, name, np.zeros(shape))
        self.lane = np.zeros(shape, dtype=np.int64)
        self.target_lane = np.zeros(shape, dtype=np.int64)
        self.crashed = np.zeros(shape, dtype=bool)
        self.impact = np.zeros((*shape, 2))
        self.has_impact = np.zeros(shape, dtype=bool)
        self.speed_index = np.zeros(self.k, dtype=np.int64)
        self.time = np.zeros(self.k)
        self.steps = np.zeros(self.k, dtype=np.int64)


def closest_lane(y: np.ndarray, x: np.ndarray, heading: np.ndarray, lanes: int) -> np.ndarray:
    """highway-env's ``get_closest_lane_index`` on the straight road: the first lane of least
    lateral distance + longitudinal overshoot + heading difference (the last two are the same
    for every lane, but are added in highway-env's order so that near-ties break alike)."""
    centres = sc.LANE_WIDTH * np.arange(lanes)
    lateral = np.abs(y[..., None] - centres)
    overshoot = np.maximum(x - sc.LANE_LENGTH, 0)[..., None]
    undershoot = np.maximum(0 - x, 0)[..., None]
    angle = np.abs((heading + np.pi) % (2 * np.pi) - np.pi)[..., None]
    return np.argmin(lateral + overshoot + undershoot + angle, axis=-1)


def spawn(traffic: Traffic, k: int, rng: np.random.Generator, scenario: Scenario) -> None:
    """Fill env ``k`` with a new episode's traffic, drawing from ``rng`` as highway-env does."""
    lanes = scenario.lanes_count
    exp_density = np.exp(-5 / 40 * lanes)
    uniform, integers = rng.uniform, rng.integers
    front = -np.inf  # the largest x so far: highway-env spawns each car ahead of all

    def place(speed: float | None, spacing: float) -> tuple[float, int, float]:
        # Vehicle.create_random. highway-env first picks a road and its end node: ``choice``
        # of one-element lists, which draws nothing. Its ``choice(n)`` of a lane is
        # ``integers(0, n)``, draw for draw.
        lane = int(integers(0, lanes))
        if speed is None:
            speed = uniform(0.7 * sc.SPEED_LIMIT, 0.8 * sc.SPEED_LIMIT)
        default_spacing = 12 + 1.0 * speed
        offset = spacing * default_spacing * exp_density
        x0 = front if front > -np.inf else 3 * offset
        x0 += offset * uniform(0.9, 1.1)
        return float(x0), lane, float(speed)

    x0, lane0, speed0 = place(sc.EGO_SPEED, scenario.ego_spacing)
    front = x0
    rows = [(x0, lane0, speed0, 0.0, 0.0)]
    density_spacing = 1 / scenario.vehicles_density
    for _ in range(scenario.vehicles_count):
        x, lane, speed = place(None, density_spacing)
        front = max(front, x)
        y = sc.LANE_WIDTH * lane
        timer = ((x + y) * np.pi) % sc.LANE_CHANGE_DELAY  # IDMVehicle's, sum(position) · π
        delta = uniform(low=sc.DELTA_RANGE[0], high=sc.DELTA_RANGE[1])  # randomize_behavior
        rows.append((x, lane, speed, timer, delta))

    x, lane, speed, timer, delta = (np.array(col) for col in zip(*rows, strict=True))
    traffic.x[k] = x
    traffic.y[k] = sc.LANE_WIDTH * lane
    traffic.heading[k] = 0.0
    traffic.speed[k] = speed
    traffic.lane[k] = lane
    traffic.target_lane[k] = lane
    traffic.target_speed[k] = speed
    traffic.crashed[k] = False
    traffic.impact[k] = 0.0
    traffic.has_impact[k] = False
    traffic.timer[k] = timer
    traffic.delta[k] = delta
    traffic.steering[k] = 0.0
    traffic.acceleration[k] = 0.0
    traffic.time[k] = 0.0
    traffic.steps[k] = 0
    if scenario.continuous:
        traffic.target_speed[k, 0] = 0.0  # a plain Vehicle: IDM reads its target speed as 0
    else:
        index = speed_to_index(traffic.speed[k, 0])
        traffic.speed_index[k] = index
        traffic.target_speed[k, 0] = sc.TARGET_SPEEDS[index]
    # The project's highway moves its ego back until it starts far enough behind its leader.
    gap = float(leader_gaps(traffic.x[k], traffic.lane[k]))
    if gap < scenario.start_gap:
        traffic.x[k, 0] = traffic.x[k, 0] - (scenario.start_gap - gap)


def speed_to_index(speed: np.ndarray | float) -> np.ndarray:
    """MDPVehicle's nearest set-point index (numpy's round: half to even)."""
    speeds = sc.TARGET_SPEEDS
    x = (speed - speeds[0]) / (speeds[-1] - speeds[0])
    return np.clip(np.round(x * (speeds.size - 1)), 0, speeds.size - 1).astype(np.int64)


def leader_gaps(x: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """Bumper-to-bumper gap [m] from each env's ego (column 0 of ``x`` and ``lane``, any
    leading shape) to the nearest car at or ahead of it on its tracked lane (envs/highway.py's
    ``leader``); inf where there is none."""
    ahead = (lane == lane[..., :1]) & (x >= x[..., :1])
    ahead[..., 0] = False
    nearest = np.min(np.where(ahead, x, np.inf), axis=-1)
    return nearest - x[..., 0] - 0.5 * (sc.LENGTH + sc.LENGTH)
