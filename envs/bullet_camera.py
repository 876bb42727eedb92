"""One RGB frame from a PyBullet client's software renderer: what the PyBullet worlds'
``render()`` returns (``render_mode="rgb_array"``, ``eval --video``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from envs.quiet_pybullet import p


def camera_frame(client: int, eye: Sequence[float], target: Sequence[float],
                 up: Sequence[float], fov: float, width: int, height: int,
                 near: float, far: float) -> np.ndarray:
    """The view from ``eye`` toward ``target`` (vertical field of view ``fov`` degrees) as a
    (height, width, 3) uint8 array; TinyRenderer, so no display is needed."""
    view = p.computeViewMatrix(list(eye), list(target), list(up), physicsClientId=client)
    proj = p.computeProjectionMatrixFOV(fov, width / height, near, far, physicsClientId=client)
    _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj,
                                       renderer=p.ER_TINY_RENDERER, physicsClientId=client)
    return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3].copy()
