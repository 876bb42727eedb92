"""The Lagrange multiplier of a cost constraint, updated by a PID controller.

Stooke, Achiam and Abbeel 2020 ("Responsive Safety in Reinforcement Learning by PID Lagrangian
Methods", Algorithm 2): plain gradient ascent on the multiplier is an integral controller and
overshoots; adding a proportional and a derivative term on the measured cost damps it. Each
update receives the measured cost J_C of the latest episodes against the limit d:

    Δ  = J_C − d
    I  ← max(0, I + Δ)                 (the integral never goes negative: no windup below 0)
    ∂  = max(0, J_C − J_C,previous)     (only a *rising* cost pushes the multiplier up)
    λ  = max(0, K_P Δ + K_I I + K_D ∂)   (the multiplier is never negative)

with optional exponential smoothing of the proportional and derivative inputs (the paper's
α_p, α_d; 0 means none). In safedrl a safe agent's config says what is measured
(:func:`constraint_multiplier`): under the chance constraint (``constraint=chance``, the
default) the fraction of episodes that entered the danger set against d = ε, so the constraint
is P(violation) ≤ ε; under ``constraint=expected_cost`` the mean episode cost (the sum of the
per-step costs) against d = ``cost_limit``, the Lagrangian of OmniSafe's PPOLag and CPPOPID.
The gains act on the error in the measured cost's own unit: an episode cost is in steps, tens
where a rate is below 1, so the same gains push λ that much harder (``max_multiplier`` caps it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from safedrl.safety import Constraint, constraint_problem

CHECKPOINT_PREFIX = "lagrange_"
# The diagnostic a safe agent logs its measured cost under, per constraint.
MEASURED_LOG_KEYS = {"chance": "measured_violation_rate", "expected_cost": "measured_episode_cost"}


@dataclass
class PIDLagrangian:
    kp: float = 1.0
    ki: float = 0.5
    kd: float = 0.0
    limit: float = 0.05  # d: the cost the constraint allows
    smoothing_p: float = 0.0  # α_p ∈ [0, 1): weight of the previous smoothed cost
    smoothing_d: float = 0.0  # α_d
    max_multiplier: float = math.inf

    def __post_init__(self) -> None:
        if min(self.kp, self.ki, self.kd) < 0:
            raise ValueError(f"PID gains must be >= 0, got kp={self.kp} ki={self.ki} "
                             f"kd={self.kd}")
        if not (0 <= self.smoothing_p < 1 and 0 <= self.smoothing_d < 1):
            raise ValueError("smoothing factors must lie in [0, 1)")
        if self.max_multiplier < 0:
            raise ValueError(f"max_multiplier must be >= 0, got {self.max_multiplier}")
        self.integral = 0.0
        self.multiplier = 0.0
        self._cost_p: float | None = None  # smoothed cost for the P term
        self._cost_d: float | None = None  # smoothed cost for the D term
        self._previous_d: float | None = None

    def update(self, cost: float) -> float:
        """Feed one measured cost; returns the new multiplier λ ≥ 0."""
        if not math.isfinite(cost):
            raise ValueError(f"measured cost must be finite, got {cost}")
        self._cost_p = cost if self._cost_p is None else (
            self.smoothing_p * self._cost_p + (1 - self.smoothing_p) * cost)
        self._cost_d = cost if self._cost_d is None else (
            self.smoothing_d * self._cost_d + (1 - self.smoothing_d) * cost)
        delta = self._cost_p - self.limit
        self.integral = max(0.0, self.integral + cost - self.limit)
        if self.ki > 0 and math.isfinite(self.max_multiplier):
            # No windup above the cap either: an integral past max_multiplier / K_I would keep λ
            # pinned at the cap long after the cost has fallen.
            self.integral = min(self.integral, self.max_multiplier / self.ki)
        rising = 0.0 if self._previous_d is None else max(0.0, self._cost_d - self._previous_d)
        self._previous_d = self._cost_d
        value = self.kp * delta + self.ki * self.integral + self.kd * rising
        self.multiplier = min(self.max_multiplier, max(0.0, value))
        return self.multiplier

    def state(self) -> dict[str, float]:
        """Everything :meth:`load` needs to resume (NaN marks "no cost seen yet")."""
        nan = math.nan
        return {"integral": self.integral, "multiplier": self.multiplier,
                "cost_p": nan if self._cost_p is None else self._cost_p,
                "cost_d": nan if self._cost_d is None else self._cost_d,
                "previous_d": nan if self._previous_d is None else self._previous_d}

    def load(self, state: dict[str, float]) -> None:
        def opt(x: float) -> float | None:
            return None if math.isnan(x) else float(x)

        self.integral = float(state["integral"])
        self.multiplier = float(state["multiplier"])
        self._cost_p, self._cost_d = opt(state["cost_p"]), opt(state["cost_d"])
        self._previous_d = opt(state["previous_d"])

    def checkpoint_tensors(self) -> dict[str, torch.Tensor]:
        """:meth:`state` as float64 scalars for an agent's checkpoint (``lagrange_*`` keys)."""
        return {CHECKPOINT_PREFIX + k: torch.tensor(v, dtype=torch.float64)
                for k, v in self.state().items()}

    def load_checkpoint_tensors(self, state: Mapping[str, torch.Tensor]) -> None:
        """Restore from :meth:`checkpoint_tensors`' keys; a checkpoint without them is left
        as it is (the multiplier starts afresh)."""
        keys = [CHECKPOINT_PREFIX + k for k in self.state()]
        if all(k in state for k in keys):
            self.load({k[len(CHECKPOINT_PREFIX):]: float(state[k]) for k in keys})


def check_constraint(cfg: Any) -> None:
    """A safe agent's config's constraint fields (``constraint``, ``cost_limit``,
    ``cost_signal``), for its ``__post_init__``: one message per mistake."""
    problem = constraint_problem(cfg.constraint, cfg.cost_limit)
    if problem is None and cfg.constraint == "expected_cost" and cfg.cost_signal == "indicator":
        problem = ("cost_signal='indicator' learns the chance constraint's cost (the first "
                   "entry); with constraint='expected_cost' use cost_signal='steps'")
    if problem:
        raise ValueError(problem)


def constraint_multiplier(cfg: Any) -> PIDLagrangian:
    """The PID Lagrangian of a safe agent's config, its limit the constraint's (ε or
    cost_limit); it is fed :func:`safedrl.safety.take_measured_cost` of the same kind."""
    return PIDLagrangian(cfg.pid_kp, cfg.pid_ki, cfg.pid_kd, limit=Constraint.of(cfg).limit,
                         max_multiplier=cfg.max_multiplier)
