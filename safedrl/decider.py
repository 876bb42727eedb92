"""The decider protocol shared by agents and controllers.

A decider maps an observation to an action. Agents learn; controllers do not. Evaluation,
comparison and shields only ever see this protocol.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from safedrl.safety import Constraint


@runtime_checkable
class Decider(Protocol):
    """Anything with ``act(obs, explore=False) -> action``.

    ``reset()`` is optional: evaluation calls it at the start of every episode when present
    (a controller with a warm start or an integrator needs it).

    ``diagnostics()`` is optional too: a dict of what the decider measured of itself over the
    evaluation (an MPC's solve counts and times), kept in the evaluation's summary. Two optional
    class attributes say how the comparison treats those keys, so that the core never needs to
    know which decider produced them:

    - ``summed_diagnostics``: the keys that count events (solves, fallbacks): over training
      seeds they add up; the others are kept only for a single evaluation;
    - ``diagnostic_columns``: key → column title, for the keys the comparison table shows.

    ``constraint`` is optional as well: the :class:`safedrl.safety.Constraint` a safe agent was
    trained under. Its evaluations judge it by that constraint; a decider without one (a
    controller, PPO) is judged by the chance constraint at the evaluation's ε.
    """

    def act(self, obs: Any, explore: bool = False) -> Any: ...


def reset_decider(decider: Decider) -> None:
    """Call the decider's ``reset()`` if it has one."""
    reset = getattr(decider, "reset", None)
    if callable(reset):
        reset()


def summed_diagnostics(decider: object) -> tuple[str, ...]:
    """The decider's diagnostics that add up over evaluations (see :class:`Decider`)."""
    return tuple(getattr(decider, "summed_diagnostics", ()))


def diagnostic_columns(decider: object) -> dict[str, str]:
    """The decider's diagnostics shown as comparison-table columns, key → title."""
    return dict(getattr(decider, "diagnostic_columns", {}))


def decider_constraint(decider: object) -> Constraint | None:
    """The constraint the decider was trained under, or None (see :class:`Decider`)."""
    constraint = getattr(decider, "constraint", None)
    return constraint if isinstance(constraint, Constraint) else None
