"""highway-env's Kinematics observation of K egos at once, flattened as envs/highway.py does.

Its defaults as the ``highway`` world uses them: features presence, x, y, vx, vy; the ego's row
absolute, then the 4 nearest other cars (by distance along the ego's lane, list order on ties)
within 200 m that are not more than 10 m behind (``see_behind=False``), relative to the ego;
normalised to [-1, 1] over ±200 m, ± the road's width and ±80 m/s, and clipped; missing rows
zero.
"""

from __future__ import annotations

import numpy as np

from envs.batched_highway import scenario as sc
from envs.batched_highway.dynamics import norm2
from envs.batched_highway.traffic import Traffic

VEHICLES = 5  # rows: the ego and 4 others
FEATURES = ("presence", "x", "y", "vx", "vy")
X_RANGE = 5.0 * sc.MAX_SPEED
V_RANGE = 2 * sc.MAX_SPEED


def _lmap_to_unit(v: np.ndarray, half_range: float) -> np.ndarray:
    """``utils.lmap(v, [-r, r], [-1, 1])`` in highway-env's operation order, then clipped."""
    return np.clip(-1 + (v - (-half_range)) * (1 - (-1)) / (half_range - (-half_range)), -1, 1)


def observe(t: Traffic, lanes: int) -> np.ndarray:
    """(K, 25) float32: each env's 5 × 5 Kinematics rows, row by row."""
    k = t.k
    vx = t.speed * np.cos(t.heading)
    vy = t.speed * np.sin(t.heading)
    dx = t.x[:, 1:] - t.x[:, :1]
    dy = t.y[:, 1:] - t.y[:, :1]
    seen = (norm2(np.stack([dx, dy], -1)) < sc.PERCEPTION_DISTANCE) & (dx > -2 * sc.LENGTH)
    if seen.shape[1] < VEHICLES - 1:  # fewer cars than rows: pad with cars never seen
        pad = VEHICLES - 1 - seen.shape[1]
        seen = np.concatenate([seen, np.zeros((k, pad), dtype=bool)], axis=1)
        dx = np.concatenate([dx, np.zeros((k, pad))], axis=1)
    order = np.argsort(np.where(seen, np.abs(dx), np.inf), axis=1, kind="stable")
    order = order[:, :VEHICLES - 1]
    present = np.take_along_axis(seen, order, axis=1)
    others = np.minimum(order + 1, t.m - 1)  # a padded column reads some car, then zeroed

    rows = np.zeros((k, VEHICLES, len(FEATURES)))
    rows[:, 0, 0] = 1.0
    rows[:, 0, 1] = t.x[:, 0]
    rows[:, 0, 2] = t.y[:, 0]
    rows[:, 0, 3] = vx[:, 0]
    rows[:, 0, 4] = vy[:, 0]
    for feature, values in ((1, t.x), (2, t.y), (3, vx), (4, vy)):
        rows[:, 1:, feature] = np.take_along_axis(values, others, axis=1) - values[:, :1]
    rows[:, 1:, 0] = 1.0
    y_range = sc.LANE_WIDTH * lanes
    for feature, half in ((1, X_RANGE), (2, y_range), (3, V_RANGE), (4, V_RANGE)):
        rows[..., feature] = _lmap_to_unit(rows[..., feature], half)
    rows[:, 1:][~present] = 0.0
    return rows.reshape(k, -1).astype(np.float32)
