"""Distributed model-predictive control of the swarm, in CasADi: one multiple-shooting problem
per vehicle, solved in turn each decision against the others' predicted plans.

Why distributed, not joint: a joint problem grows as N vehicles × 13 states per stage and its
pairwise rows as N², and HPIPM's Riccati recursion is cubic in the stage size, so at N = 8 one
joint QP would cost about 8³/8 = 64 times a vehicle's; N problems of one vehicle each grow
linearly. Each decision is one sweep of sequential (Gauss-Seidel) planning: vehicle i plans
against the plans vehicles 0 … i−1 made this decision and the plans of vehicles i+1 … N−1
from the last decision, moved one period on (constant velocity for a vehicle with no plan).

Per vehicle the problem is the drone MPC's (:mod:`controllers.drone_mpc`): the rigid-body model
of :mod:`controllers.drone_model` with RK4 over the 1/30 s period, the quadratic cost with the
hover LQR's cost-to-go as terminal cost, real-time iterations (one Gauss-Newton SQP step) with
HPIPM from the shifted previous solution. What the swarm adds:

- **A carrot as the reference.** The cost pulls toward a point at most ``carrot`` m from the
  vehicle along the line to its goal, chosen again every decision: the model's position state is
  carrot − position, and a cost on a 2.4 m error would tilt the vehicle to its limit and make
  it cross the arena too fast to steer around anything. The warm start is moved with the
  carrot, so a new carrot costs nothing.
- **Separation and clearance rows on every predicted state**, in squared distances:
  ‖p_i − p̂_j‖² ≥ (separation + ``separation_margin``)² for the ``planned_neighbours``
  vehicles j nearest it now, at the same stage of their predictions, and ‖p_i,xy − o_m‖² ≥ (obstacle radius + clearance +
  ``clearance_margin``)² for the ``planned_obstacles`` obstacles nearest the vehicle.
- **Soft, with a slack**: these rows are met up to one slack per stage s ≥ 0, priced
  ``q_slack``·s². They depend on others' plans that change between decisions, and a hard row
  that the others' new plans make infeasible would drop the solve; the slack keeps the QP
  feasible and the price keeps it near zero when it can be. The slack is a 13th state fed by a
  5th input (s_{k+1} = u_k), so the shared transcription of :mod:`controllers.mpc_base` holds it.
- **Hard rows** as the drone MPC has them: tilt (cos roll · cos pitch ≥ cos(tilt_limit −
  ``tilt_margin``)), the floor and the ceiling with ``altitude_margin``, the arena's square
  geofence with ``geofence_margin``.

The controller reads the map from the env it drives, as the highway MPC reads its road: each
vehicle's goal and the obstacles' axes (``env.goals``, ``env.obstacle_xy``), fixed within an
episode. The vehicles' states come from the observation (position = goal − goal error).

Fallbacks are per vehicle: a vehicle whose solve fails (or runs past its share of the decision
period, ``time_limit`` / N by default) plays the next input of its last good plan for at most
``plan_periods`` periods, then the rule controller's command for it
(:mod:`controllers.swarm_rule`). Its next solve starts from its last good solution, not from a
hover guess: one real-time iteration from hover gave bang-bang plans that, played open loop,
tipped the vehicle past its tilt limit. The diagnostics count per vehicle solve:
``mpc_solves`` is N per decision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import casadi as ca
import gymnasium as gym
import numpy as np

from controllers.drone_model import NU, NX, discrete_dynamics, hover_lqr_cost, tilt_cosine
from controllers.mpc_base import Bounds, MPCOptions, MultipleShootingMPC, Warm
from controllers.mpc_solvers import TIMEOUT_STATUSES, Transcription
from controllers.options import (
    OptionError,
    check_nonnegative,
    check_positive,
    check_positive_int,
)
from controllers.swarm_rule import PER_VEHICLE_STATE, SwarmRuleController

SX_ = NX + 1  # the vehicle's state and the slack
SU = NU + 1  # the motors and the slack's input
STAGE = SX_ + SU
ROW_HIGH = 1e4  # the open side of a squared-distance row: finite, so HPIPM needs no stand-in


class SwarmMPCController(MultipleShootingMPC):
    envs = ("safedrl/Swarm-v0",)
    summed_diagnostics: ClassVar[tuple[str, ...]] = (
        *MultipleShootingMPC.summed_diagnostics, "mpc_decisions", "mpc_slack_solves")

    @dataclass(frozen=True, kw_only=True)
    class Options(MPCOptions):
        horizon: int = 15  # control periods (1/30 s) planned
        # The same episodes as "robust" in 10 iterations instead of 15 (measured, seed 0).
        hpipm_mode: Literal["speed_abs", "speed", "balance", "robust"] = "speed_abs"
        rk4_steps: int = 1
        carrot: float = 0.8  # m, the farthest reference from the vehicle
        separation_margin: float = 0.1  # m beyond the env's separation
        clearance_margin: float = 0.05  # m beyond the env's clearance
        # Nearest other vehicles each plans around; all of them by default: at N = 8 with 3,
        # vehicles touched at the crossing (3 of 4 seeds), with all 7 none did, at 15 ms p50.
        planned_neighbours: int = 7
        planned_obstacles: int = 4  # nearest obstacles each vehicle plans around
        tilt_margin: float = 0.1
        altitude_margin: float = 0.1
        geofence_margin: float = 0.1
        q_position: float = 16.0
        q_attitude: float = 10.0
        q_yaw: float = 1.0
        q_velocity: float = 10.0
        q_rate: float = 0.1
        r_effort: float = 0.1
        q_slack: float = 1e4  # per m⁴ of squared-distance shortfall
        # Periods a vehicle whose solve failed plays its last good plan open loop before the
        # rule controller's feedback takes over. At N = 8 with 50 % and 80 % of solves
        # discarded (6 episodes each, 60 decisions), the whole plan (14) and a hover start
        # after each failure crashed 6 of 12 episodes; the last good start, 1; that and 2
        # periods, none (measured).
        plan_periods: int = 2

        def __post_init__(self) -> None:
            super().__post_init__()
            check_positive_int(self, "rk4_steps", "plan_periods")
            check_positive(self, "carrot", "r_effort", "q_slack")
            check_nonnegative(self, "separation_margin", "clearance_margin", "tilt_margin",
                              "altitude_margin", "geofence_margin", "q_position",
                              "q_attitude", "q_yaw", "q_velocity", "q_rate")
            for name in ("planned_neighbours", "planned_obstacles"):
                value = getattr(self, name)
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise ValueError(f"{name} must be an integer >= 0, got {value!r}")

    options: Options

    def __init__(self, env: gym.Env, options: MPCOptions | None = None, **changes: Any):
        mode = getattr(getattr(env, "unwrapped", env), "action_mode", "motors")
        if mode != "motors":  # its model's input is the motors, and so is its plan
            raise OptionError(f"the swarm MPC commands motors; this swarm has "
                              f"action_mode={mode!r} (use the default, 'motors')")
        world = getattr(env, "unwrapped", env)
        low, high = getattr(world, "min_obstacles", 0), getattr(world, "max_obstacles", 0)
        if low < high:  # its NLP is built once, for one obstacle count
            raise OptionError(f"the swarm MPC plans for a fixed obstacle count; this swarm "
                              f"draws {low}-{high} pillars per episode (min_obstacles is for "
                              "training)")
        # Per vehicle solve, since construction (the base's counts are per decision).
        self._vehicle_solves = 0
        self._slack_solves = 0
        self._vehicle_failures = {"failed": 0, "timeout": 0}
        self._vehicle_fallbacks = {"plan": 0, "default": 0}
        super().__init__(env, options, **changes)
        if self.options.time_limit is None:  # the decision's period, shared by the vehicles
            self.time_limit = self.dt / self.n

    # --- the NLP, built once ----------------------------------------------------------------

    def _build(self, env: gym.Env) -> Transcription:
        o = self.options
        self.env = env
        self.n = int(env.n)
        self.dt = 1.0 / float(env.control_hz)
        self.neighbours = int(env.neighbours)
        self.per_vehicle = (PER_VEHICLE_STATE + 6 * self.neighbours
                            + 3 * int(env.nearest_obstacles))
        self.m = min(o.planned_obstacles, int(env.n_obstacles))
        max_tilt = float(env.tilt_limit) - o.tilt_margin
        if not 0.0 < max_tilt < math.pi / 2:
            raise OptionError(f"tilt_limit − tilt_margin must lie in (0, π/2), got {max_tilt}")
        z_low = float(env.floor) + o.altitude_margin
        z_high = float(env.ceiling) - o.altitude_margin
        fence = float(env.arena) - o.geofence_margin
        if not z_low < 1.0 < z_high or fence <= float(env.start_radius):
            raise OptionError("the margins leave no room for the starts and goals: floor + "
                              "altitude_margin < 1 < ceiling − altitude_margin and arena − "
                              "geofence_margin > start_radius are needed")
        self.keep_apart = float(env.separation) + o.separation_margin
        self.keep_clear = float(env.obstacle_radius) + float(env.clearance) + o.clearance_margin

        self.model = discrete_dynamics(float(env.rpm_range), self.dt, o.rk4_steps)
        x, u = ca.SX.sym("x", SX_), ca.SX.sym("u", SU)
        augmented = ca.Function("F", [x, u], [ca.vertcat(self.model(x[:NX], u[:NU]), u[NU])])
        q = np.array([o.q_position] * 3 + [o.q_attitude] * 2 + [o.q_yaw]
                     + [o.q_velocity] * 3 + [o.q_rate] * 3)
        r = o.r_effort * np.eye(NU)
        lqr = hover_lqr_cost(self.model, np.diag(q), r)
        Q = np.diag([*q, o.q_slack])
        R = np.diag([o.r_effort] * NU + [1e-6])  # the slack's input costs nothing itself
        P = np.zeros((SX_, SX_))
        P[:NX, :NX], P[NX, NX] = lqr, o.q_slack

        # Stage parameters: the carrot (3), the others' predicted positions (3 each), the
        # planned obstacles' axes (2 each).
        others = self.others = min(self.n - 1, o.planned_neighbours)
        self.stage_parameters = 3 + 3 * others + 2 * self.m
        c = ca.SX.sym("c", self.stage_parameters)
        position = c[:3] - x[:3]
        rows = [tilt_cosine(x), position[0], position[1], position[2]]
        for j in range(others):
            gap = position - c[3 + 3 * j: 6 + 3 * j]
            rows.append(ca.dot(gap, gap) + x[NX])
        base = 3 + 3 * others
        for k in range(self.m):
            gap = position[:2] - c[base + 2 * k: base + 2 * k + 2]
            rows.append(ca.dot(gap, gap) + x[NX])
        path = ca.Function("path", [x, c], [ca.vertcat(*rows)])

        x_low, x_high = np.full(SX_, -np.inf), np.full(SX_, np.inf)
        x_low[3:5], x_high[3:5] = -max_tilt, max_tilt
        x_low[NX], x_high[NX] = 0.0, 10.0  # the slack: never negative, finite for HPIPM
        u_low = np.array([-1.0] * NU + [0.0])
        u_high = np.array([1.0] * NU + [10.0])
        path_low = np.array([math.cos(max_tilt), -fence, -fence, z_low]
                            + [self.keep_apart ** 2] * others + [self.keep_clear ** 2] * self.m)
        path_high = np.array([2.0, fence, fence, z_high] + [ROW_HIGH] * (others + self.m))
        self.default = SwarmRuleController(env)
        return self._transcribe(augmented, path, Bounds(x_low, x_high, u_low, u_high,
                                                        path_low, path_high),
                                (Q, R, P), self.stage_parameters)

    # --- deciding -------------------------------------------------------------------------

    def reset(self) -> None:
        super().reset()
        n = self.n  # set by _build, which the base calls before its first reset
        self._warm: list[Warm | None] = [None] * n
        self._carrots = np.zeros((n, 3))
        self._plans: list[np.ndarray | None] = [None] * n  # horizon × 4 motor commands
        self._ages = [0] * n
        self._predicted: list[np.ndarray | None] = [None] * n  # horizon × 3 world positions

    def _states(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each vehicle's 12 observed numbers and its world position, from the observation."""
        own = obs.reshape(self.n, self.per_vehicle)[:, :PER_VEHICLE_STATE].astype(np.float64)
        positions = np.asarray(self.env.goals, dtype=np.float64) - own[:, :3]
        return own, positions

    def _obstacles_near(self, position: np.ndarray) -> np.ndarray:
        axes = np.asarray(self.env.obstacle_xy, dtype=np.float64).reshape(-1, 2)
        if not self.m:
            return np.zeros((0, 2))
        # m ≤ the env's obstacle count (see _build): there are always m to choose.
        return axes[np.argsort(np.linalg.norm(axes - position[:2], axis=1))[: self.m]]

    def _plan_from(self, obs: Any) -> tuple[np.ndarray | None, list[str]]:
        obs = np.asarray(obs, dtype=np.float64)
        own, positions = self._states(obs)
        goals = np.asarray(self.env.goals, dtype=np.float64)
        n, h = self.n, self.horizon
        times = self.dt * np.arange(1, h + 1)[:, None]
        # Last decision's predictions, one period on; constant velocity where there is none.
        predicted = []
        for i in range(n):
            old = self._predicted[i]
            if old is None:
                predicted.append(positions[i] + times * own[i, 6:9])
            else:
                predicted.append(np.vstack([old[1:], old[-1:]]))
        actions = np.zeros((h, 4 * n))
        default: np.ndarray | None = None
        for i in range(n):
            carrot = self._carrot(positions[i], goals[i])
            x0 = np.concatenate([carrot - positions[i], own[i, 3:12], [0.0]])
            near = [j for j in range(n) if j != i]
            near.sort(key=lambda j: float(np.linalg.norm(positions[j] - positions[i])))
            stage = np.concatenate(
                [np.tile(carrot, (h, 1))]
                + [predicted[j] for j in near[: self.others]]
                + [np.tile(self._obstacles_near(positions[i]).ravel(), (h, 1))], axis=1)
            warm = self._warm_start(i, x0, carrot)
            self._vehicle_solves += 1
            sol, status = self._solve(warm, np.concatenate([x0, stage.ravel()]))
            if sol is not None:
                stages = sol.w[: h * STAGE].reshape(h, STAGE)
                ahead = np.vstack([stages[1:, :3], sol.w[h * STAGE: h * STAGE + 3]])
                predicted[i] = carrot - ahead
                self._predicted[i] = predicted[i]
                self._plans[i], self._ages[i] = stages[:, SX_:SX_ + NU].copy(), 0
                self._warm[i] = self._shifted(sol)
                self._carrots[i] = carrot
                if float(np.max(stages[:, NX])) > 1e-3:  # m², a shortfall of about 2 mm
                    self._slack_solves += 1
                actions[:, 4 * i: 4 * i + 4] = self._plans[i]
                continue
            kind = "timeout" if status in TIMEOUT_STATUSES else "failed"
            self._vehicle_failures[kind] += 1
            self.last_failure = status
            plan = self._plans[i]
            if plan is not None and self._ages[i] < min(h - 1, self.options.plan_periods):
                self._ages[i] += 1
                self._vehicle_fallbacks["plan"] += 1
                rest = plan[self._ages[i]:]
                actions[:, 4 * i: 4 * i + 4] = np.vstack(
                    [rest, np.repeat(rest[-1:], h - len(rest), axis=0)])
                self._predicted[i] = predicted[i]
            else:
                self._plans[i] = None
                self._vehicle_fallbacks["default"] += 1
                if default is None:
                    default = np.asarray(self.default.act(obs), dtype=np.float64)
                actions[:, 4 * i: 4 * i + 4] = default[4 * i: 4 * i + 4]
                self._predicted[i] = None
        return actions, []

    def _carrot(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        error = goal - position
        distance = float(np.linalg.norm(error))
        if distance <= self.options.carrot:
            return goal.copy()
        return position + error * (self.options.carrot / distance)

    def _warm_start(self, i: int, x0: np.ndarray, carrot: np.ndarray) -> Warm:
        """Vehicle i's shifted last solution with its position states moved to the new carrot
        (e = carrot − p), or the model's rollout at hover from ``x0``."""
        h = self.horizon
        warm = self._warm[i]
        if warm is None:
            rollout = self._rollout_guess(x0, np.zeros((h, SU)))
            return self._cold(rollout)
        w = warm[0].copy()
        moved = carrot - self._carrots[i]
        for k in range(h + 1):
            w[k * STAGE: k * STAGE + 3] += moved
        return w, warm[1], warm[2]

    # --- report ---------------------------------------------------------------------------

    def diagnostics(self) -> dict[str, Any]:
        """The base's record with the counts per vehicle solve (N a decision) and
        ``mpc_slack_solves``, the vehicle solves whose plan needed the slack."""
        out = super().diagnostics()
        failed = self.failures["failed"] + self._vehicle_failures["failed"]
        timeouts = self.failures["timeout"] + self._vehicle_failures["timeout"]
        to_plan = self.fallbacks["plan"] + self._vehicle_fallbacks["plan"]
        to_default = self.fallbacks["default"] + self._vehicle_fallbacks["default"]
        out.update({
            "mpc_decisions": out["mpc_solves"],
            "mpc_solves": self._vehicle_solves,
            "mpc_failed_solves": failed,
            "mpc_timeouts": timeouts,
            "mpc_fallbacks": to_plan + to_default,
            "mpc_fallbacks_to_plan": to_plan,
            "mpc_fallbacks_to_default": to_default,
            "mpc_slack_solves": self._slack_solves,
            "mpc_vehicles": self.n,
        })
        return out


__all__ = ["SwarmMPCController"]
