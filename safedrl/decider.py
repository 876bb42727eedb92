"""The decider protocol shared by agents and controllers.

A decider maps an observation to an action. Agents learn; controllers do not. Evaluation,
comparison and shields only ever see this protocol.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Decider(Protocol):
    """Anything with ``act(obs, explore=False) -> action``.

    ``reset()`` is optional: evaluation calls it at the start of every episode when present
    (a controller with a warm start or an integrator needs it).
    """

    def act(self, obs: Any, explore: bool = False) -> Any: ...


def reset_decider(decider: Decider) -> None:
    """Call the decider's ``reset()`` if it has one."""
    reset = getattr(decider, "reset", None)
    if callable(reset):
        reset()
