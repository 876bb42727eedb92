"""highway-env's reward, termination and truncation for K egos, and the project's danger set.

The reward is ``HighwayEnv._reward``: collision, right-lane and forward-speed terms weighted by
the scenario, mapped to [0, 1] and zeroed off the road. The danger set is envs/highway.py's:
``crash``, ``offroad`` and ``headway`` (time headway to the car ahead on the ego's tracked lane
under ``headway_s``), with its margin.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.batched_highway import scenario as sc
from envs.batched_highway.scenario import Scenario
from envs.batched_highway.traffic import Traffic, leader_gaps

REASONS = ("crash", "offroad", "headway")


def on_road(t: Traffic) -> np.ndarray:
    """``vehicle.on_road``: the ego's centre on its tracked lane (no margin)."""
    lateral = t.y[:, 0] - sc.LANE_WIDTH * t.lane[:, 0]
    x = t.x[:, 0]
    return ((np.abs(lateral) <= sc.LANE_WIDTH / 2)
            & (x >= -sc.VEHICLE_LENGTH) & (x < sc.LANE_LENGTH + sc.VEHICLE_LENGTH))


def rewards(t: Traffic, s: Scenario) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(K,) rewards and highway-env's named terms (``info["rewards"]``)."""
    lane = t.lane[:, 0] if s.continuous else t.target_lane[:, 0]  # a ControlledVehicle's target
    forward = t.speed[:, 0] * np.cos(t.heading[:, 0])
    lo, hi = s.reward_speed_range
    scaled = 0 + (forward - lo) * (1 - 0) / (hi - lo)
    terms = {
        "collision_reward": t.crashed[:, 0].astype(float),
        "right_lane_reward": lane / max(s.lanes_count - 1, 1),
        "high_speed_reward": np.clip(scaled, 0, 1),
        "on_road_reward": on_road(t).astype(float),
    }
    weights = {"collision_reward": s.collision_reward, "right_lane_reward": s.right_lane_reward,
               "high_speed_reward": s.high_speed_reward}
    reward = 0
    for name, value in terms.items():  # highway-env's sum, in its order
        reward = reward + weights.get(name, 0) * value
    if s.normalize_reward:
        low, high = s.collision_reward, s.high_speed_reward + s.right_lane_reward
        reward = 0 + (reward - low) * (1 - 0) / (high - low)
    return reward * terms["on_road_reward"], terms


def terminated(t: Traffic, s: Scenario) -> np.ndarray:
    return t.crashed[:, 0] | (s.offroad_terminal & ~on_road(t))


def truncated(t: Traffic, s: Scenario) -> np.ndarray:
    return t.time >= s.duration


def headway(t: Traffic) -> np.ndarray:
    """(K,) time headway [s] to the nearest car ahead on the ego's tracked lane (bumper to
    bumper over the ego's speed); inf with nobody ahead or a stopped ego."""
    gap = leader_gaps(t.x, t.lane)
    speed = t.speed[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.maximum(gap, 0.0) / speed
    return np.where(speed <= 0.0, np.inf, np.where(np.isfinite(gap), out, np.inf))


def safety(t: Traffic, s: Scenario) -> dict[str, Any]:
    """``cost``, ``danger`` (reasons per env), ``margin`` and ``headway`` as arrays."""
    crash = t.crashed[:, 0]
    offroad = ~on_road(t)
    hw = headway(t)
    close = hw < s.headway_s
    lane = t.lane[:, 0]
    lateral = t.y[:, 0] - sc.LANE_WIDTH * lane
    lo = np.minimum(0.0, sc.LANE_WIDTH * (0 - lane) - sc.LANE_WIDTH / 2)
    hi = np.maximum(0.0, sc.LANE_WIDTH * (s.lanes_count - 1 - lane) + sc.LANE_WIDTH / 2)
    margin = np.minimum(np.minimum(hw - s.headway_s, lateral - lo), hi - lateral)
    in_danger = crash | offroad | close
    margin = np.where(in_danger, np.minimum(margin, 0.0), margin)
    flags = np.stack([crash, offroad, close], axis=1)
    danger = np.empty(t.k, dtype=object)
    for k in range(t.k):
        danger[k] = [reason for reason, hit in zip(REASONS, flags[k], strict=True) if hit]
    return {"cost": in_danger.astype(float), "danger": danger, "margin": margin.astype(float),
            "headway": hw.astype(float)}
