"""What controllers' ``Options`` dataclasses share: the empty one, and the range checks.

Every controller class has an ``Options``: a frozen, typed dataclass whose defaults are the
controller's, set from ``key=value`` strings by :func:`safedrl.config.apply_overrides` exactly
as agents' configs are (:func:`controllers.make_controller`). Its ``__post_init__`` checks what
can be checked without the env and raises ValueError; what depends on the env (a margin that
leaves no room inside its danger set) is checked when the controller is built and raises
:class:`OptionError`, which :func:`controllers.make_controller` also reports as a usage error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from safedrl.config import check


class OptionError(ValueError):
    """Options that are each valid but do not fit the env the controller is built for."""


@dataclass(frozen=True)
class NoOptions:
    """A controller with nothing to set."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_positive_int(options: Any, *names: str) -> None:
    for name in names:
        value = getattr(options, name)
        # bool is an int to Python, and 2.5 would reach range() and reshape as a crash.
        check(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
              f"{name} must be a positive integer, got {value!r}")


def check_nonnegative(options: Any, *names: str) -> None:
    for name in names:
        value = getattr(options, name)
        check(_is_number(value) and math.isfinite(value) and value >= 0.0,
              f"{name} must be a finite number >= 0, got {value!r}")


def check_positive(options: Any, *names: str) -> None:
    for name in names:
        value = getattr(options, name)
        check(_is_number(value) and math.isfinite(value) and value > 0.0,
              f"{name} must be a finite number > 0, got {value!r}")
