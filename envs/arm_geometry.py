"""Kinematics, mass matrix and disc clearance of a planar chain of uniform rods.

Shared by the arm world (danger checks, solvable episodes) and its rule controller (inverse
kinematics, planning, inertia-scaled PD), so that both reason about the same geometry. Link i
starts at joint i, points along the sum of the first i + 1 joint angles and is a capsule: every
point within ``thickness`` of its centre segment. Functions here are vectorised over leading
axes; the world's per-step path uses its own scalar version for speed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def chain_points(q: np.ndarray, lengths: Sequence[float]) -> np.ndarray:
    """Joint positions and the tip, ``(..., n + 1, 2)``, for joint angles ``(..., n)``."""
    q = np.asarray(q, dtype=float)
    phi = np.cumsum(q, axis=-1)
    steps = np.stack([np.cos(phi), np.sin(phi)], axis=-1) * np.asarray(lengths)[:, None]
    out = np.zeros((*q.shape[:-1], q.shape[-1] + 1, 2))
    np.cumsum(steps, axis=-2, out=out[..., 1:, :])
    return out


def disc_clearance(points: np.ndarray, centre: Sequence[float], radius: float,
                   thickness: float) -> np.ndarray:
    """Smallest gap (m) between the capsule links and a disc, ``(...)``; ≤ 0 means touching.

    Distance from the centre to each link's segment, computed exactly by projecting onto the
    segment and clamping, minus the link thickness and the disc radius.
    """
    a, b = points[..., :-1, :], points[..., 1:, :]
    ab = b - a
    ac = np.asarray(centre, dtype=float) - a
    t = np.clip(np.sum(ac * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
    gap = np.linalg.norm(ac - t[..., None] * ab, axis=-1)
    return gap.min(axis=-1) - thickness - radius


def mass_matrix(q: np.ndarray, lengths: Sequence[float], masses: Sequence[float]) -> np.ndarray:
    """Joint-space inertia M(q), ``(n, n)``, of uniform rods turning about z.

    Each rod has its centre of mass at its middle and inertia m L² / 12 about it; a joint k at
    or before link i moves that centre with velocity ẑ × (c_i − p_k) per unit rate.
    """
    n = len(lengths)
    pts = chain_points(q, lengths)
    m_q = np.zeros((n, n))
    for i in range(n):
        com = 0.5 * (pts[i] + pts[i + 1])
        rel = com - pts[: i + 1]
        jac = np.zeros((2, n))
        jac[0, : i + 1], jac[1, : i + 1] = -rel[:, 1], rel[:, 0]
        spin = np.zeros(n)
        spin[: i + 1] = 1.0
        inertia = masses[i] * lengths[i] ** 2 / 12.0
        m_q += masses[i] * jac.T @ jac + inertia * np.outer(spin, spin)
    return m_q


def two_link_ik(x: float, y: float, l1: float, l2: float) -> list[tuple[float, float]]:
    """Both joint solutions (elbow angle > 0 first) putting a two-link tip at (x, y).

    Empty when the point is out of reach; one solution when it lies on the reach boundary.
    """
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if not -1.0 <= c2 <= 1.0:
        return []
    out = []
    for q2 in (math.acos(c2), -math.acos(c2)):
        q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
        q1 = math.remainder(q1, math.tau)
        if (q1, q2) not in out:
            out.append((q1, q2))
    return out


class JointGrid:
    """A regular grid over the first two joint angles, the others held straight (zero).

    Both the world and the controller search it for a path around a disc: the world to accept
    only solvable episodes, the controller to plan one. Keeping the outer joints straight makes
    a three-link arm a two-link one of lengths (l1, l2 + l3): a smaller configuration space that
    still reaches the whole sampled workspace, and whose paths are *sufficient* for solvability.
    """

    def __init__(self, lengths: Sequence[float], lower: Sequence[float],
                 upper: Sequence[float], cells: int):
        self.lengths = tuple(float(v) for v in lengths)
        self.n = len(self.lengths)
        self.lower = np.asarray(lower[:2], dtype=float)
        self.upper = np.asarray(upper[:2], dtype=float)
        self.cells = int(cells)
        self.axes = [np.linspace(lo, hi, self.cells) for lo, hi in zip(self.lower, self.upper,
                                                                        strict=True)]
        self.step = (self.upper - self.lower) / (self.cells - 1)
        g1, g2 = np.meshgrid(*self.axes, indexing="ij")
        configs = np.zeros((self.cells, self.cells, self.n))
        configs[..., 0], configs[..., 1] = g1, g2
        self.configs = configs
        self.points = chain_points(configs, self.lengths)
        # Per link, contiguous (cells, cells) arrays of its start and direction components:
        # the clearance of a disc is then a few in-place passes per link.
        seg = self.points[..., 1:, :] - self.points[..., :-1, :]
        self._links = [tuple(np.ascontiguousarray(v) for v in (
            self.points[..., i, 0], self.points[..., i, 1], seg[..., i, 0], seg[..., i, 1]))
            for i in range(self.n)]

    def contains(self, q: Sequence[float]) -> bool:
        """Whether the first two angles lie inside the grid's range."""
        return bool(np.all(q[:2] >= self.lower) and np.all(q[:2] <= self.upper))

    def cell(self, q: Sequence[float]) -> tuple[int, int]:
        """Index of the grid point nearest to ``q`` (first two angles, clamped to the grid)."""
        idx = np.rint((np.asarray(q[:2], dtype=float) - self.lower) / self.step).astype(int)
        idx = np.clip(idx, 0, self.cells - 1)
        return int(idx[0]), int(idx[1])

    def clearance(self, centre: Sequence[float], radius: float, thickness: float) -> np.ndarray:
        """Link-to-disc gap (m) at every grid point, ``(cells, cells)``; as
        :func:`disc_clearance`, with the link directions precomputed."""
        cx, cy = float(centre[0]), float(centre[1])
        best = None
        for (ax, ay, ex, ey), length in zip(self._links, self.lengths, strict=True):
            fx, fy = cx - ax, cy - ay
            t = fx * ex
            t += fy * ey
            t *= 1.0 / length**2
            np.clip(t, 0.0, 1.0, out=t)
            fx -= t * ex
            fy -= t * ey
            fx *= fx
            fy *= fy
            fx += fy
            best = fx if best is None else np.minimum(best, fx, out=best)
        np.sqrt(best, out=best)
        best -= thickness + radius
        return best
