"""Rule-based reaching for the planar arm: inverse kinematics, a joint path around the disc,
PD tracking.

1. Inverse kinematics: the target's joint solutions with any outer joint straight (analytic
   two-link IK, ``ArmEnv.goal_configs``).
2. Path: the straight joint-space line to the nearer solution when there is no disc, or when
   that line keeps the links ``SAFE_CLEARANCE`` off it. Otherwise the cheapest path on the
   world's planning grid (cells whose links clear the disc by the world's path clearance; the
   world only poses disc episodes where one exists), a step costing its joint distance times
   1 + ``CLOSENESS_WEIGHT`` × the shortfall below ``PREFERRED_CLEARANCE`` (a fraction of it)
   so that the path keeps well off the disc, found by Dijkstra, then shortened by skipping
   waypoints while the straight segment stays ``SAFE_CLEARANCE`` off.
3. Tracking: a reference moves along the path, ramping up to ``SPEED`` rad/s and down to a
   stop at ``ACCEL`` rad/s², pausing while the arm lags by more than ``LAG`` rad, and a PD law
   follows it. Torque mode: τ = M(q)(ω² e + 2ζω ė), with the arm's analytic inertia so that
   one bandwidth suits every joint at every pose (the shoulder's inertia alone varies
   threefold with the elbow angle), and the whole torque scaled down into the limits when one
   joint would exceed its own. Velocity mode: q̇_cmd = q̇_ref + K e.

It reads the target and the disc from the observation and the arm's geometry and limits from
the env it is built with, and plans on its first action of each episode, when the target or
the disc changes, and again from wherever the arm is when it finds the arm more than ``REPLAN``
rad off its reference: as a shield's backup it is handed, again and again, an arm that a
learner has moved, and tracking the old reference would drag the arm back to it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from controllers.options import NoOptions
from envs.arm import ArmEnv, split_obs
from envs.arm_geometry import chain_points, disc_clearance, mass_matrix

SPEED = 1.5  # rad/s along the joint path
ACCEL = 4.0  # rad/s², the reference's ramp up and down
LAG = 0.15  # rad: the reference waits while the arm is this far behind
OMEGA = 8.0  # rad/s, PD bandwidth in torque mode
ZETA = 1.0
VELOCITY_GAIN = 4.0  # 1/s, in velocity mode
SAFE_CLEARANCE = 0.06  # m, for a straight joint segment to be taken
PREFERRED_CLEARANCE = 0.15  # m, below which a grid step costs more
CLOSENESS_WEIGHT = 10.0
BLOCKED_WEIGHT = 1000.0  # a grid step short of the world's path clearance costs this much more
CHECK_STEP = 0.01  # rad between the poses checked along a segment
REPLAN = 2 * LAG  # rad off the reference: plan again from the arm's pose


class ArmRuleController:
    kind = "rule"
    envs = ("safedrl/PlanarArm-v0",)
    Options = NoOptions

    def __init__(self, env: ArmEnv, options: NoOptions | None = None):
        self.env = env
        self.n = env.n_links
        self.lengths = env.lengths
        self.masses = env.masses
        self.thickness = env.link_radius
        self.grid = env.grid
        self.dt = env.control_dt
        self.reset()

    def reset(self) -> None:
        self._key: tuple | None = None

    # --- planning ------------------------------------------------------------------------------

    def _segment_clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight joint segment a → b keeps every link SAFE_CLEARANCE off."""
        if self._disc is None:
            return True
        k = max(2, math.ceil(np.max(np.abs(b - a)) / CHECK_STEP) + 1)
        poses = a + np.linspace(0.0, 1.0, k)[:, None] * (b - a)
        gap = disc_clearance(chain_points(poses, self.lengths), *self._disc, self.thickness)
        return bool(gap.min() >= SAFE_CLEARANCE)

    def _grid_path(self, q: np.ndarray, goals: list[np.ndarray]) -> list[np.ndarray]:
        """Waypoints from q to the cheapest-to-reach goal over the grid, keeping to the free
        cells wherever it can."""
        grid, cells = self.grid, self.grid.cells
        clearance = grid.clearance(*self._disc, self.thickness)
        penalty = np.clip((PREFERRED_CLEARANCE - clearance) / PREFERRED_CLEARANCE, 0.0, 1.0)
        # Cells short of the world's path clearance (a hair below it, for the disc's trip
        # through float32) are not forbidden but dear, the dearer the nearer the disc: an arm
        # handed over inside that band (a shield's backup is) leaves it by the way out, where
        # a forbidden start had no path and the arm was sent straight at the goal.
        shortfall = np.clip((self.env.path_clearance - 1e-6 - clearance)
                            / self.env.path_clearance, 0.0, None)
        factor = 1.0 + CLOSENESS_WEIGHT * penalty + np.where(
            shortfall > 0.0, BLOCKED_WEIGHT * (1.0 + shortfall), 0.0)
        index = np.arange(cells * cells).reshape(cells, cells)
        rows, cols, weights = [], [], []
        for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
            src = (slice(0, cells - di), slice(max(0, -dj), cells - max(0, dj)))
            dst = (slice(di, cells), slice(max(0, dj), cells + min(0, dj)))
            step = math.hypot(di * grid.step[0], dj * grid.step[1])
            rows.append(index[src].ravel())
            cols.append(index[dst].ravel())
            weights.append((step * 0.5 * (factor[src] + factor[dst])).ravel())
        graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows),
                                                      np.concatenate(cols))),
                           shape=(cells * cells, cells * cells)).tocsr()
        start = index[grid.cell(q)]
        dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
        ends = [(dist[index[grid.cell(g)]], i) for i, g in enumerate(goals)]
        _, which = min(ends)
        node, chain = index[grid.cell(goals[which])], []
        while node != start and node >= 0:
            chain.append(node)
            node = pred[node]
        chain.reverse()
        path = [q]
        for node in chain:
            cell = np.zeros(self.n)
            cell[0], cell[1] = grid.axes[0][node // cells], grid.axes[1][node % cells]
            path.append(cell)
        path.append(goals[which])
        return path

    def _shorten(self, path: list[np.ndarray]) -> list[np.ndarray]:
        """Greedy shortcutting: from each kept waypoint, go straight as far as stays clear."""
        out, i = [path[0]], 0
        while i < len(path) - 1:
            j = i + 1
            while j + 1 < len(path) and self._segment_clear(path[i], path[j + 1]):
                j += 1
            out.append(path[j])
            i = j
        return out

    def _plan(self, q: np.ndarray, target: np.ndarray) -> None:
        goals = self.env.goal_configs(target)
        if not goals:  # not posed by the world; hold still
            goals = [q.copy()]
        goals.sort(key=lambda g: float(np.linalg.norm(g - q)))
        path = None
        for g in goals:
            if self._segment_clear(q, g):
                path = [q, g]
                break
        if path is None:
            path = self._shorten(self._grid_path(q, goals))
        self._path = np.array(path)
        seg = np.linalg.norm(np.diff(self._path, axis=0), axis=1)
        self._arc = np.concatenate([[0.0], np.cumsum(seg)])
        self._s = 0.0
        self._v = 0.0

    def _reference(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance the reference along the path unless the arm lags; (q_ref, q̇_ref)."""
        total = self._arc[-1]
        q_ref = self._at(self._s)
        moving = self._s < total and np.linalg.norm(q - q_ref) < LAG
        if not moving:
            self._v = 0.0
            return q_ref, np.zeros(self.n)
        self._v = min(self._v + ACCEL * self.dt, SPEED,
                      math.sqrt(2.0 * ACCEL * (total - self._s)))
        self._s = min(total, self._s + self._v * self.dt)
        k = min(int(np.searchsorted(self._arc, self._s, side="right")) - 1, len(self._arc) - 2)
        direction = self._path[k + 1] - self._path[k]
        length = self._arc[k + 1] - self._arc[k]
        qd_ref = self._v * direction / length if length > 0 else np.zeros(self.n)
        return self._at(self._s), qd_ref

    def _at(self, s: float) -> np.ndarray:
        k = min(int(np.searchsorted(self._arc, s, side="right")) - 1, len(self._arc) - 2)
        length = self._arc[k + 1] - self._arc[k]
        u = (s - self._arc[k]) / length if length > 0 else 1.0
        return self._path[k] + u * (self._path[k + 1] - self._path[k])

    # --- acting --------------------------------------------------------------------------------

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        parts = split_obs(np.asarray(obs, dtype=np.float64), self.n)
        q = np.arctan2(parts["sin"], parts["cos"])
        qdot = parts["qdot"]
        key = (*parts["target"], *parts["disc_centre"], *parts["disc_radius"],
               *parts["has_disc"])
        if key != self._key:
            self._key = key
            self._disc = ((parts["disc_centre"].copy(), float(parts["disc_radius"][0]))
                          if parts["has_disc"][0] > 0.5 else None)
            self._plan(q, parts["target"].copy())
        elif np.linalg.norm(q - self._at(self._s)) > REPLAN:
            self._plan(q, parts["target"].copy())
        q_ref, qd_ref = self._reference(q)
        e, e_dot = q_ref - q, qd_ref - qdot
        if self.env.action_mode == "torque":
            accel = OMEGA**2 * e + 2.0 * ZETA * OMEGA * e_dot
            action = mass_matrix(q, self.lengths, self.masses) @ accel / self.env.torque_limits
        else:
            action = (qd_ref + VELOCITY_GAIN * e) / self.env.velocity_limit
        # Scale the whole command into the limits: clipping one joint alone would turn the
        # acceleration and whip the others.
        peak = float(np.max(np.abs(action)))
        if peak > 1.0:
            action = action / peak
        return action.astype(np.float32)
