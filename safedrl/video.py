"""Videos of evaluation episodes, with gymnasium's ``RecordVideo``.

``RecordVideo`` encodes with moviepy, which is the ``video`` extra (``pip install
'safedrl[video]'``); a missing extra is one line saying so. The env must have been made with
``render_mode="rgb_array"``; each of the first ``first`` episodes becomes one MP4 file,
``<prefix>-episode-<i>.mp4`` in ``folder``.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from safedrl.errors import UsageError

INSTALL = "pip install 'safedrl[video]'"


def check_video_support() -> None:
    """A UsageError saying how to install moviepy, if it is missing."""
    try:
        import moviepy  # noqa: F401
    except ImportError:
        raise UsageError(f"--video needs moviepy, which is not installed: {INSTALL}") from None


def check_renders(env: gym.Env, name: str) -> None:
    """A UsageError unless ``env`` draws frames as arrays."""
    if env.render_mode != "rgb_array":
        modes = env.metadata.get("render_modes", [])
        raise UsageError(f"--video: {name} does not render frames (its render modes: "
                         f"{', '.join(modes) or 'none'})")


def recorded(env: gym.Env, folder: str | Path, first: int, prefix: str) -> gym.Env:
    """``env`` recording its first ``first`` episodes into ``folder``."""
    from gymnasium.wrappers import RecordVideo

    return RecordVideo(env, str(folder), episode_trigger=lambda i: i < first,
                       name_prefix=prefix, disable_logger=True)


__all__ = ["INSTALL", "check_renders", "check_video_support", "recorded"]
