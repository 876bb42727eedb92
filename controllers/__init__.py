"""The controller registry: name → controller class.

A controller class has ``kind`` (``"rule"`` or ``"mpc"``) and ``envs``, the gymnasium ids it
drives. The generic names ``rule`` and ``mpc`` resolve to the env's own controller of that kind.
Controllers are built with the env they will drive, for those that read its state.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from controllers.arm_rule import ArmRuleController
from controllers.cartpole_rule import CartPoleRuleController
from controllers.drone_mpc import DroneMPCController
from controllers.drone_pid import DronePIDController
from controllers.highway_mpc import HighwayMPCController
from controllers.highway_rule import HighwayRuleController
from safedrl.errors import UsageError

CONTROLLERS: dict[str, type] = {
    "arm-rule": ArmRuleController,
    "cartpole-rule": CartPoleRuleController,
    "drone-mpc": DroneMPCController,
    "drone-pid": DronePIDController,
    "highway-mpc": HighwayMPCController,
    "highway-rule": HighwayRuleController,
}

GENERIC = ("rule", "mpc")


def is_controller(name: str) -> bool:
    return name in CONTROLLERS or name in GENERIC


def controller_class(name: str, env_id: str) -> type:
    """The controller class for ``name`` on ``env_id``; a UsageError if there is none."""
    if name in GENERIC:
        for cls in CONTROLLERS.values():
            if cls.kind == name and env_id in cls.envs:
                return cls
        have = [n for n, c in CONTROLLERS.items() if env_id in c.envs]
        raise UsageError(f"no {name} controller for env {env_id!r}; controllers for it: "
                         f"{', '.join(have) or 'none'}")
    if name not in CONTROLLERS:
        raise UsageError(f"unknown controller {name!r}; allowed: "
                         f"{', '.join([*GENERIC, *CONTROLLERS])}")
    cls = CONTROLLERS[name]
    if env_id not in cls.envs:
        raise UsageError(f"controller {name!r} drives {', '.join(cls.envs)}, not {env_id!r}")
    return cls


def make_controller(name: str, env_id: str, env: gym.Env, **options: Any):
    return controller_class(name, env_id)(env, **options)
