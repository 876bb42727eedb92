"""Model-predictive control of the ego on highway-env's straight roads, in CasADi, by multiple
shooting, one problem per candidate lane.

Every decision solves, from the ego's state read off the road (``env.road_state()``), a horizon
of ``horizon`` decision periods (0.2 s each) for each candidate lane — the ego's lane and the
lanes beside it that it may change into — and plays the first action of the cheapest feasible
one. The multiple-shooting NLP, the warm start's shift, the solve record and the fallbacks are
:class:`controllers.mpc_base.MultipleShootingMPC`'s; this module gives the road:

- **Frame**: the straight road, in the frame of the ego's lane at the episode's start; every
  lane on the road ahead is parallel to it (highway, merge), so each candidate's problem is
  written in s (along, relative to the ego now), d (across, relative to the candidate's centre)
  and ψ (relative to the road's heading).
- **Model**: :mod:`controllers.highway_model`: highway-env's kinematic bicycle with its own
  Euler steps, the input being the change of the env's normalised action, which the state
  carries (x = (s, d, ψ, v − v_ref, u_acc, u_steer, σ_gap, σ_road)), so that effort *and* rate
  are priced stage by stage. v_ref is the speed the scenario's reward asks for; s is the
  distance driven (see :func:`controllers.highway_model.mpc_dynamics` for why).
- **Cost**: Σ xᵀQx + wᵀRw: lateral offset from the candidate's centre, heading, speed error,
  action (effort) and action change (rate), and the slacks (heavily). Lane choice adds
  ``change_cost`` to a candidate that is not the lane currently aimed at (so a change, once
  begun, is finished) and takes ``right_bias`` off per lane to the right (highway-env's reward
  pays for the right lane).
- **Constraints**: the action in [-1, 1]² (exactly the env's acceleration and steering range);
  speed in [0, Vehicle.MAX_SPEED]; lateral acceleration v²·sin β/(L/2) within
  ``max_lateral_acc`` (without it a fresh lane-change plan, one linearisation from a straight
  rollout, swung the wheel to full lock); the road: the ego's centre ``road_margin`` inside the
  road's edges at each planned s (the merge's third lane exists only where it does); the
  others, predicted by :func:`controllers.highway_model.predict`. A car constrains a stage
  where the plan puts the ego in its lane (the env's headway test: nearest lane centre) or
  within touching distance (half widths plus 0.5 m); it is ahead or behind according to where
  it is when the plan first meets it (so the ego may change lanes behind a car overtaking it).
  Behind a car ahead the bumper gap must be at least (headway_s + ``headway_margin``) · v in
  its lane (headway_s from the env's danger set), ``rear_headway`` · v where it is only beside
  the ego's lane; ahead of a car behind, ``rear_headway`` · its speed (no cutting in), except
  a car behind in the ego's own lane: that one is its own business, or braking for a leader
  would fight it. The plan read is the warm start's, so a fresh candidate is solved twice.
  The road and the gaps are soft: one slack each per stage, priced ``q_slack`` · σ², so a
  boxed-in ego still gets a plan (the cost is quadratic only, as :mod:`controllers.mpc_solvers`
  takes it; 1e3 per m² leaves millimetres of violation where a hard constraint would hold). A
  candidate whose plan needs more than ``slack_tolerance`` m of slack is infeasible. The
  cheapest feasible one is played; when none is, the lane aimed at is kept: a lane change is
  never begun into an infeasible plan.
- **Warm start**: per candidate lane, its previous solution shifted by one period (s re-zeroed);
  a fresh candidate starts from the model's rollout holding the acceleration, wheel straight.

The solver is an option (:mod:`controllers.mpc_solvers`): ``"rti"``, ``"sqp"`` or ``"ipopt"``,
``qp_solver`` ``"hpipm"``, ``"qrqp"`` or ``"osqp"``. The default, RTI with HPIPM, was picked by
``benchmarks/highway_mpc_solvers.py``: about as fast as converged SQP with HPIPM and much faster
than IPOPT, with the same driving; with qrqp or OSQP as the QP solver many of RTI's QPs were
reported failed (docs/controllers.md has the figures).

A decision's time is that of all its candidates' solves together, with the building of their
parameters (the prediction, the rows' coefficients), since a control loop waits for both. A
candidate's solve that is not usable is dropped; when every candidate is dropped the controller
falls back to its last good plan, then to the IDM/MOBIL rule driver
(:mod:`controllers.highway_rule`), restarted at each such spell so it keeps the lane the ego is
in.

Scope: highway-continuous and merge-continuous, whose roads are straight. The roundabout's lanes
are arcs and the intersection's route turns across traffic: the straight-frame model would need
the curvature (Frenet) terms, and the crossing traffic constraints that are not gaps along one
lane (conflict zones); neither is done, so those ids are not in ``envs``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import casadi as ca
import gymnasium as gym
import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.vehicle.kinematics import Vehicle

from controllers.highway_model import NU, NX, bicycle, lmap, mpc_dynamics, predict
from controllers.highway_rule import HighwayRuleController
from controllers.mpc_base import Bounds, MPCOptions, MultipleShootingMPC, Warm
from controllers.mpc_solvers import Transcription
from controllers.options import check_nonnegative, check_positive, check_positive_int
from safedrl.config import check

STAGE = NX + NU
ROW_OPEN = 1e3  # the open side of a constraint row: finite (HPIPM), beyond any gap considered
AHEAD_RANGE, BEHIND_RANGE = 150.0, 60.0  # m of road searched for other cars
LATERAL_BUFFER = 0.5  # m added to half widths for the physical overlap test
PARALLEL = 1e-6  # |sin| of the angle under which a lane counts as parallel to the frame


class HighwayMPCController(MultipleShootingMPC):
    envs = ("safedrl/HighwayContinuous-v0", "safedrl/HighwayBatchedContinuous-v0",
            "safedrl/MergeContinuous-v0")

    @dataclass(frozen=True, kw_only=True)
    class Options(MPCOptions):
        horizon: int = 15  # decision periods (0.2 s) planned
        integrator: Literal["euler", "rk4"] = "euler"  # euler: highway-env's own steps
        headway_margin: float = 0.5  # s above the env's headway threshold, in the car's lane
        rear_headway: float = 0.5  # s, beside the ego's lane and ahead of a car behind
        road_margin: float = 1.0  # m from the ego's centre to the road's edge
        max_obstacles: int = 6  # cars constrained per decision, the nearest
        max_lateral_acc: float = 4.0  # m/s²
        q_lateral: float = 0.5
        q_heading: float = 5.0
        q_speed: float = 0.2
        r_acc: float = 0.5  # effort, on the action carried in the state
        r_steer: float = 1.0
        r_acc_rate: float = 1.0  # rate, on the action's change
        r_steer_rate: float = 20.0
        q_slack: float = 1e3  # per m² of the road's and the gaps' slack
        slack_tolerance: float = 0.5  # m of slack above which a plan is infeasible
        change_cost: float = 10.0  # added to a lane other than the one aimed at
        right_bias: float = 2.0  # taken off per lane to the right

        def __post_init__(self) -> None:
            super().__post_init__()
            check(self.integrator in ("euler", "rk4"),
                  f"unknown integrator {self.integrator!r}; allowed: euler, rk4")
            check_positive_int(self, "max_obstacles")
            check_nonnegative(self, "headway_margin", "rear_headway", "road_margin",
                              "q_lateral", "q_heading", "q_speed", "r_acc", "r_steer",
                              "change_cost", "right_bias", "slack_tolerance")
            # R must be positive definite on the action's change, and the slacks priced.
            check_positive(self, "max_lateral_acc", "r_acc_rate", "r_steer_rate", "q_slack")

    options: Options
    summed_diagnostics: ClassVar[tuple[str, ...]] = (
        *MultipleShootingMPC.summed_diagnostics, "mpc_candidate_solves",
        "mpc_candidate_failures", "mpc_lane_changes")

    # --- the NLP, built once ----------------------------------------------------------------

    def _build(self, env: gym.Env) -> Transcription:
        if not hasattr(env, "road_state"):
            raise TypeError(f"{type(self).__name__} drives safedrl's highway-env worlds, which "
                            f"expose road_state(); got {type(env).__name__}")
        st = env.road_state()
        if not st.continuous:
            raise ValueError(f"{type(self).__name__} needs a continuous-action variant, "
                             f"got {type(env).__name__}")
        o = self.options
        self.env = env
        self.dt = st.decision_period
        self.v_ref = st.cruise_speed
        self.headway = st.headway_s + o.headway_margin
        self.steering_range = st.steering_range
        substeps = round(st.decision_period / st.simulation_period)
        self.car = bicycle(st.acceleration_range, st.steering_range, self.dt, substeps,
                           o.integrator)
        self.model = mpc_dynamics(self.car, self.v_ref, self.dt)
        self.Q = np.diag([0.0, o.q_lateral, o.q_heading, o.q_speed, o.r_acc, o.r_steer,
                          o.q_slack, o.q_slack])
        self.R = np.diag([o.r_acc_rate, o.r_steer_rate, 1e-6, 1e-6])
        problem = self._transcribe_road()
        self._hessian = problem.hessian.sparse()
        self._s_index = np.arange(self.horizon + 1) * STAGE
        self.times = self.dt * np.arange(self.horizon + 1)  # now, then the stages x_1 … x_N
        self.default = HighwayRuleController(env)
        # Counted over the controller's life, as the base's record is; a decision's failure
        # is one with no usable candidate.
        self.candidate_solves = 0
        self.candidate_failures = 0
        self.lane_changes = 0
        return problem

    def _transcribe_road(self) -> Transcription:
        """The road's NLP (the layout is the base's, the inputs w_k): per stage k = 1…N,
        c = the obstacle rows' coefficients (c_s, c_v, c_0) × max_obstacles and the road's
        lo, hi; path(x, c) = (c_s·s + c_v·(v − v_ref) + c_0 + σ_gap per obstacle,
        d − lo + σ_road, hi − d + σ_road), all ≥ 0, and the lateral acceleration."""
        o = self.options
        m = o.max_obstacles
        n_par = 3 * m + 2
        x, c = ca.SX.sym("x", NX), ca.SX.sym("c", n_par)
        # The centre's lateral acceleration v·ψ̇ = v² sin β / (L/2), from the action in x.
        beta = ca.atan(0.5 * ca.tan(lmap(x[5], *self.steering_range)))
        lateral_acc = (x[3] + self.v_ref) ** 2 * ca.sin(beta) / (0.5 * Vehicle.LENGTH)
        rows = ca.vertcat(c[:m] * x[0] + c[m:2 * m] * x[3] + c[2 * m:3 * m] + x[6],
                          x[1] - c[3 * m] + x[7], c[3 * m + 1] - x[1] + x[7], lateral_acc)
        path = ca.Function("path", [x, c], [rows])
        low, high = np.zeros(m + 3), np.full(m + 3, ROW_OPEN)
        low[-1], high[-1] = -o.max_lateral_acc, o.max_lateral_acc
        x_low = np.array([-np.inf, -np.inf, -np.inf, -self.v_ref, -1.0, -1.0, 0.0, 0.0])
        x_high = np.array([np.inf, np.inf, np.inf, Vehicle.MAX_SPEED - self.v_ref, 1.0, 1.0,
                           ROW_OPEN, ROW_OPEN])
        w_low = np.array([-2.0, -2.0, 0.0, 0.0])  # an action in [-1, 1] changes by at most 2
        w_high = np.array([2.0, 2.0, ROW_OPEN, ROW_OPEN])
        bounds = Bounds(x_low, x_high, w_low, w_high, low, high)
        return self._transcribe(self.model, path, bounds, (self.Q, self.R, self.Q), n_par)

    # --- episode state ----------------------------------------------------------------------

    def reset(self) -> None:
        super().reset()
        self._ego = None
        self._warm: dict[float, Warm] = {}  # per candidate lane, keyed by its centre
        self._previous = np.zeros(2)  # the action played last, in [-1, 1]²
        self._target: float | None = None  # lateral of the lane aimed at, in the frame
        self._frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._segments: dict[tuple[str, str], list] = {}

    def _start_episode(self, st) -> None:
        self.reset()
        self._ego = st.ego
        lane = st.lane
        if isinstance(lane, StraightLane):
            self._frame = (np.array(lane.start, dtype=float), lane.direction.copy(),
                           lane.direction_lateral.copy())

    # --- the road, in the frame -------------------------------------------------------------

    def _parallel(self, lane) -> bool:
        return (isinstance(lane, StraightLane)
                and abs(float(lane.direction @ self._frame[2])) < PARALLEL
                and float(lane.direction @ self._frame[1]) > 0.0)

    def _road_ahead(self, st, road: tuple[str, str]) -> list:
        """[(s_start, s_end, lane centres)] of the road's segments from ``road`` on, while
        each continues straight along the frame. Cached per episode."""
        cached = self._segments.get(road)
        if cached is not None:
            return cached
        origin, direction, lateral = self._frame
        graph = st.road.network.graph
        chain, current, seen = [], road, set()
        while current is not None and current not in seen:
            seen.add(current)
            lanes = graph[current[0]][current[1]]
            if not all(self._parallel(lane) for lane in lanes):
                break
            s_start = min((lane.start - origin) @ direction for lane in lanes)
            s_end = max((lane.end - origin) @ direction for lane in lanes)
            centres = np.array([(lane.start - origin) @ lateral for lane in lanes])
            widths = np.array([lane.width for lane in lanes])
            chain.append((s_start, s_end, centres, widths))
            current = next(((current[1], to) for to in graph.get(current[1], {})
                            if all(self._parallel(lane) for lane in graph[current[1]][to])),
                           None)
        self._segments[road] = chain
        return chain

    @staticmethod
    def _segment_at(chain: list, s: float):
        for segment in chain:
            if segment[0] <= s < segment[1]:
                return segment
        return chain[-1] if s >= chain[-1][1] else chain[0]

    # --- deciding -------------------------------------------------------------------------

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        st = self.env.road_state()
        if st.ego is not self._ego:  # a new episode: highway-env makes a new ego at reset
            self._start_episode(st)
        action = self._decide(obs)
        self._previous = action  # the next decisions' x0 carries it, in float64
        return action.astype(np.float32)

    def _plan_from(self, obs: Any) -> tuple[np.ndarray | None, list[str]]:
        st = self.env.road_state()
        if self._frame is None or not self._parallel(st.lane):
            return None, ["the ego's lane is not straight along the road"]
        best, statuses = self._solve_candidates(st, st.ego)
        if best is None:
            return None, statuses
        key, plan = best
        if self._target is not None and key != self._target:
            self.lane_changes += 1
        self._target = key
        return plan, statuses

    def _measured(self, ego, centre: float) -> np.ndarray:
        origin, direction, lateral = self._frame
        rel = np.asarray(ego.position, dtype=float) - origin
        psi = float(ego.heading) - math.atan2(direction[1], direction[0])
        psi = (psi + math.pi) % (2.0 * math.pi) - math.pi
        return np.array([0.0, rel @ lateral - centre, psi, float(ego.speed) - self.v_ref,
                         self._previous[0], self._previous[1], 0.0, 0.0])

    def _solve_candidates(self, st, ego) -> tuple[Any, list[str]]:
        """Solve every candidate lane; the cheapest feasible (else cheapest) one's
        (key, plan), or None, and the failed solves' statuses."""
        o = self.options
        origin, direction, lateral = self._frame
        s_ego = float((np.asarray(ego.position) - origin) @ direction)
        chain = self._road_ahead(st, ego.lane_index[:2])
        here = self._segment_at(chain, s_ego)
        lanes = st.road.network.graph[ego.lane_index[0]][ego.lane_index[1]]
        ids = [ego.lane_index[2]] + [li[2] for li in st.side_lanes()]
        others = [v for v in st.road.vehicles if v is not ego and v.solid]
        others += [obj for obj in st.road.objects if obj.solid]
        predicted = predict(others, st.road.network, origin, direction, self.times)
        rel_low, rel_high = predicted.s_low - s_ego, predicted.s_high - s_ego
        near = (rel_low[:, 0] < AHEAD_RANGE) & (rel_low[:, 0] > -BEHIND_RANGE)
        ego_centre = float(here[2][np.argmin(np.abs(here[2] - (np.asarray(ego.position)
                                                                - origin) @ lateral))])
        warm, statuses, results = {}, [], []
        for lane_id in ids:
            centre = float((lanes[lane_id].start - origin) @ lateral)
            key = round(centre, 1)
            x0 = self._measured(ego, centre)
            guess = self._warm.get(key)
            fresh = guess is None
            if fresh:
                guess = self._cold(self._guess(x0))
            for _ in range(2 if fresh else 1):  # a fresh plan's lateral path is a guess
                p = self._parameters(x0, guess[0], centre, s_ego, chain, predicted, rel_low,
                                     rel_high, near, ego_centre)
                self.candidate_solves += 1
                sol, status = self._solve(guess, p)
                if sol is None:
                    break
                guess = (sol.w, sol.lam_w, sol.lam_g)
            if sol is None:
                self.candidate_failures += 1
                statuses.append(status)
                continue
            w = sol.w
            stages = w[: self.horizon * STAGE].reshape(self.horizon, STAGE)
            reached = np.vstack([stages[1:, :NX], w[self.horizon * STAGE:]])
            slack = float(np.max(reached[:, 6:8]))
            cost = 0.5 * float(w @ (self._hessian @ w)) - float(x0 @ self.Q @ x0)
            if self._target is not None and key != self._target:
                cost += o.change_cost
            cost -= o.right_bias * lane_id
            results.append((slack > o.slack_tolerance, cost, key, reached[:, 4:6].copy()))
            shifted, lam_w, lam_g = self._shifted(sol)
            shifted[self._s_index] -= shifted[0]  # s is relative to the ego now
            warm[key] = (shifted, lam_w, lam_g)
        self._warm = warm  # a candidate not solved this time starts afresh next time
        if not results:
            return None, statuses
        feasible = [r for r in results if not r[0]]
        kept = [r for r in results if r[2] == self._target]
        # No lane change is begun into an infeasible plan: boxed in, the ego keeps its lane.
        _, _, key, plan = min(feasible or kept or results, key=lambda r: r[1])
        return (key, plan), statuses

    def _guess(self, x0: np.ndarray) -> np.ndarray:
        """The model's rollout from x0 holding the acceleration, the wheel straightened."""
        inputs = np.zeros((self.horizon, NU))
        inputs[0, 1] = -x0[5]
        return self._rollout_guess(x0, inputs)

    def _parameters(self, x0: np.ndarray, w: np.ndarray, centre: float, s_ego: float,
                    chain: list, predicted, rel_low: np.ndarray, rel_high: np.ndarray,
                    near: np.ndarray, ego_centre: float) -> np.ndarray:
        """p for one candidate: the obstacle rows and road edges at each stage, read at the
        plan ``w`` (the warm start) the solve starts from."""
        o = self.options
        n, m = self.horizon, o.max_obstacles
        stages = w[: n * STAGE].reshape(n, STAGE)
        planned = np.vstack([stages[1:, :NX], w[n * STAGE:]])  # x_1 … x_N
        s_plan, d_plan = planned[:, 0], planned[:, 1] + centre  # d in the frame
        cs, cv, c0 = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
        segments = [self._segment_at(chain, s_ego + s_plan[k]) for k in range(n)]
        lo = np.array([np.min(seg[2] - 0.5 * seg[3]) for seg in segments])
        hi = np.array([np.max(seg[2] + 0.5 * seg[3]) for seg in segments])
        lo, hi = lo + o.road_margin - centre, hi - o.road_margin - centre
        cand = np.flatnonzero(near)
        if len(cand):
            d_other = predicted.d[cand, 1:]
            low, high = rel_low[cand, 1:], rel_high[cand, 1:]
            # A car constrains a stage where the plan puts the ego in its lane (the env's
            # headway test) or near enough to touch it.
            touch = 0.5 * Vehicle.WIDTH + predicted.half_width[cand] + LATERAL_BUFFER
            touching = np.abs(d_other - d_plan[None, :]) < touch[:, None]
            same = np.zeros_like(touching)
            for k, seg in enumerate(segments):
                lanes = seg[2]
                ego_lane = np.argmin(np.abs(lanes - d_plan[k]))
                its_lane = np.argmin(np.abs(lanes[None, :] - d_other[:, k:k + 1]), axis=1)
                same[:, k] = its_lane == ego_lane
            active = touching | same
            # Ahead or behind: where the car is when the plan first meets it, so that a car
            # overtaking the ego is one to change lanes behind.
            first = np.argmax(active, axis=1)
            rows = np.arange(len(cand))
            ahead = low[rows, first] >= s_plan[first]
            own_rear = ~ahead & (np.abs(predicted.lane_d[cand] - ego_centre) < 0.5)
            keep = active.any(axis=1) & ~own_rear  # a car behind in the ego's own lane is
            order = np.argsort(np.abs(rel_low[cand, 0]))  # its own business: braking for a
            slots = [i for i in order if keep[i]][:m]  # leader must not fight it
            for slot, i in enumerate(slots):
                on = active[i]
                gap0 = 0.5 * Vehicle.LENGTH + predicted.half_length[cand[i]]
                if ahead[i]:  # s_j − s − gap0 − T·v ≥ 0
                    # T: the danger set's headway (plus margin) in its lane; beside it, where
                    # the env counts no headway, only room not to hit it.
                    t_gap = np.where(same[i], self.headway, o.rear_headway)[on]
                    cs[on, slot], cv[on, slot] = -1.0, -t_gap
                    c0[on, slot] = low[i, on] - gap0 - t_gap * self.v_ref
                else:  # s − s_j − gap0 − T_r·v_j ≥ 0
                    cs[on, slot] = 1.0
                    c0[on, slot] = (-high[i, on] - gap0 - o.rear_headway
                                    * max(float(predicted.speed[cand[i]]), 0.0))
        coeffs = np.hstack([cs, cv, c0, lo[:, None], hi[:, None]])  # (n, 3m + 2)
        return np.concatenate([x0, coeffs.ravel()])

    def _start_default_spell(self) -> None:
        # Restarted so that it keeps the lane the ego is in, not one it chose long ago.
        self.default.reset()

    def _after_fallback(self, obs: Any, action: np.ndarray) -> None:
        self._warm = {}  # the candidates start afresh from wherever the fallback takes the ego

    def diagnostics(self) -> dict[str, Any]:
        """The shared record (a decision's solve time is that of all its candidates' solves
        together), with the candidates' solves, their failures and the lane changes."""
        return {**super().diagnostics(), "mpc_candidate_solves": self.candidate_solves,
                "mpc_candidate_failures": self.candidate_failures,
                "mpc_lane_changes": self.lane_changes}
