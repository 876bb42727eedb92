"""Model-predictive control of the ego on highway-env's straight roads, in CasADi, by multiple
shooting, one problem per candidate lane.

Every decision solves, from the ego's state read off the road (``env.road_state()``), a horizon
of ``horizon`` decision periods (0.2 s each) for each candidate lane — the ego's lane and the
lanes beside it that it may change into — and plays the first action of the cheapest feasible
one:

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
``benchmarks/highway_mpc_solvers.py`` (its docstring has the table): on seeds 0–9 it decided in
10.9 ms median, 32.8 ms p99 (three lanes' solves), against 13.2 / 27.3 ms for SQP with HPIPM
iterated to convergence and 30.6 / 194.5 ms for IPOPT, with no failed solve and the same
return (118.4) and violations (0/10) as both; with qrqp or OSQP as the QP solver, many of
RTI's QPs were reported failed (qrqp: 5 fallbacks and a violation).

Every decision's solves are timed together, with the building of their parameters (the
prediction, the rows' coefficients), since a control loop waits for both. A candidate's solve that fails, raises, returns
non-finite numbers or takes longer than ``time_limit`` (one decision period by default) is
dropped; when every candidate is dropped the controller plays the next action of its last good
plan, and once that plan is spent, the IDM/MOBIL rule driver (:mod:`controllers.highway_rule`),
restarted at each such spell so it keeps the lane the ego is in; each case is counted and
reported by :meth:`HighwayMPCController.diagnostics`.

Scope: highway-continuous and merge-continuous, whose roads are straight. The roundabout's lanes
are arcs and the intersection's route turns across traffic: the straight-frame model would need
the curvature (Frenet) terms, and the crossing traffic constraints that are not gaps along one
lane (conflict zones); neither is done, so those ids are not in ``envs``.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.vehicle.kinematics import Vehicle

from controllers.highway_model import NU, NX, bicycle, lmap, mpc_dynamics, predict
from controllers.highway_rule import HighwayRuleController
from controllers.mpc_solvers import TIMEOUT_STATUSES, SolveRecord, Transcription, make_solver

STAGE = NX + NU
ROW_OPEN = 1e3  # the open side of a constraint row: finite (HPIPM), beyond any gap considered
AHEAD_RANGE, BEHIND_RANGE = 150.0, 60.0  # m of road searched for other cars
LATERAL_BUFFER = 0.5  # m added to half widths for the physical overlap test
PARALLEL = 1e-6  # |sin| of the angle under which a lane counts as parallel to the frame


class HighwayMPCController(SolveRecord):
    kind = "mpc"
    envs = ("safedrl/HighwayContinuous-v0", "safedrl/MergeContinuous-v0")

    def __init__(self, env: gym.Env, solver: str = "rti", qp_solver: str = "hpipm",
                 horizon: int = 15, integrator: str = "euler", headway_margin: float = 0.5,
                 rear_headway: float = 0.5, road_margin: float = 1.0, max_obstacles: int = 6,
                 max_lateral_acc: float = 4.0,
                 q_lateral: float = 0.5, q_heading: float = 5.0, q_speed: float = 0.2,
                 r_acc: float = 0.5, r_steer: float = 1.0, r_acc_rate: float = 1.0,
                 r_steer_rate: float = 20.0, q_slack: float = 1e3, slack_tolerance: float = 0.5,
                 change_cost: float = 10.0, right_bias: float = 2.0, max_iter: int = 50,
                 time_limit: float | None = None, compiler: str | None = "gcc"):
        env = getattr(env, "unwrapped", env)
        if not hasattr(env, "road_state"):
            raise TypeError(f"{type(self).__name__} drives safedrl's highway-env worlds, which "
                            f"expose road_state(); got {type(env).__name__}")
        st = env.road_state()
        if not st.continuous:
            raise ValueError(f"{type(self).__name__} needs a continuous-action variant, "
                             f"got {type(env).__name__}")
        for name, value in (("horizon", horizon), ("max_obstacles", max_obstacles)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        nonneg = {"headway_margin": headway_margin, "rear_headway": rear_headway,
                  "road_margin": road_margin, "q_lateral": q_lateral, "q_heading": q_heading,
                  "q_speed": q_speed, "r_acc": r_acc, "r_steer": r_steer,
                  "change_cost": change_cost, "right_bias": right_bias,
                  "slack_tolerance": slack_tolerance}
        for name, value in nonneg.items():
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        positive = {"max_lateral_acc": max_lateral_acc, "r_acc_rate": r_acc_rate, "r_steer_rate": r_steer_rate, "q_slack": q_slack}
        for name, value in positive.items():
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        self.env = env
        self.horizon, self.max_obstacles = horizon, max_obstacles
        self.dt = st.decision_period
        self.time_limit = self.dt if time_limit is None else float(time_limit)
        self.v_ref = st.cruise_speed
        self.headway = st.headway_s + headway_margin
        self.rear_headway, self.road_margin = rear_headway, road_margin
        self.slack_tolerance = slack_tolerance
        self.max_lateral_acc = max_lateral_acc
        self.steering_range = st.steering_range
        self.change_cost, self.right_bias = change_cost, right_bias
        substeps = round(st.decision_period / st.simulation_period)
        self.car = bicycle(st.acceleration_range, st.steering_range, self.dt, substeps,
                           integrator)
        self.model = mpc_dynamics(self.car, self.v_ref, self.dt)
        self.Q = np.diag([0.0, q_lateral, q_heading, q_speed, r_acc, r_steer, q_slack, q_slack])
        self.R = np.diag([r_acc_rate, r_steer_rate, 1e-6, 1e-6])
        problem = self._transcribe()
        self._hessian = problem.hessian.sparse()
        self._shift_maps()
        self.solver = make_solver(problem, solver, qp_solver, max_iter, self.time_limit,
                                  compiler)
        self.label = solver if solver == "ipopt" else f"{solver}/{qp_solver}"
        self._rollout = self.model.mapaccum(horizon)
        self.times = self.dt * np.arange(horizon + 1)  # now, then the stages x_1 … x_N
        self.default = HighwayRuleController(env)

        # Per decision: the time of all its candidates' solves together; a failure is a
        # decision with no usable candidate.
        self._start_record()
        self.candidate_solves = 0
        self.candidate_failures = 0
        self.lane_changes = 0
        self.reset()

    # --- the NLP, built once ----------------------------------------------------------------

    def _transcribe(self) -> Transcription:
        """w = (x0, w0, x1, w1, …, x_N); p = (measured x0, then per stage k = 1…N the obstacle
        rows' coefficients (c_s, c_v, c_0) × max_obstacles and the road's lo, hi).
        g = (gap 0, x0 − measured, gap 1, path(x1), …, gap N−1, path(x_{N−1}), path(x_N)),
        gap k = F(x_k, w_k) − x_{k+1}, path(x) = (c_s·s + c_v·(v − v_ref) + c_0 + σ_gap per
        obstacle, d − lo + σ_road, hi − d + σ_road), all ≥ 0."""
        n, m = self.horizon, self.max_obstacles
        self._n_par = 3 * m + 2
        self._n_path = m + 3
        w = ca.MX.sym("w", n * STAGE + NX)
        p = ca.MX.sym("p", NX + n * self._n_par)
        measured = p[:NX]
        coeffs = ca.reshape(p[NX:], self._n_par, n)
        stages = ca.reshape(w[: n * STAGE], STAGE, n)
        xs, inputs = stages[:NX, :], stages[NX:, :]
        reached = ca.horzcat(stages[:NX, 1:], w[n * STAGE:])
        x, c = ca.SX.sym("x", NX), ca.SX.sym("c", self._n_par)
        # The centre's lateral acceleration v·ψ̇ = v² sin β / (L/2), from the action in x.
        beta = ca.atan(0.5 * ca.tan(lmap(x[5], *self.steering_range)))
        lateral_acc = (x[3] + self.v_ref) ** 2 * ca.sin(beta) / (0.5 * Vehicle.LENGTH)
        rows = ca.vertcat(c[:m] * x[0] + c[m:2 * m] * x[3] + c[2 * m:3 * m] + x[6],
                          x[1] - c[3 * m] + x[7], c[3 * m + 1] - x[1] + x[7], lateral_acc)
        path = ca.Function("path", [x, c], [rows])
        gaps = self.model.map(n)(xs, inputs) - reached
        paths = path.map(n)(reached, coeffs)
        parts = [gaps[:, 0], xs[:, 0] - measured]
        for k in range(1, n):
            parts += [gaps[:, k], paths[:, k - 1]]
        g = ca.vertcat(*parts, paths[:, n - 1])
        npath = self._n_path
        self._gap_rows = [np.arange(NX)] + [np.arange(2 * NX + (k - 1) * (NX + npath),
                                                      3 * NX + (k - 1) * (NX + npath))
                                            for k in range(1, n)]
        self._path_rows = [rows_[-1] + 1 + np.arange(npath) for rows_ in self._gap_rows[1:]]
        self._path_rows.append(2 * NX + (n - 1) * (NX + npath) + np.arange(npath))

        zero = np.zeros(NX)
        low, high = np.zeros(npath), np.full(npath, ROW_OPEN)
        low[-1], high[-1] = -self.max_lateral_acc, self.max_lateral_acc
        lbg = np.concatenate([zero, zero] + [np.concatenate([zero, low])] * (n - 1) + [low])
        ubg = np.concatenate([zero, zero] + [np.concatenate([zero, high])] * (n - 1) + [high])
        free = np.full(NX, np.inf)
        x_low = np.array([-np.inf, -np.inf, -np.inf, -self.v_ref, -1.0, -1.0, 0.0, 0.0])
        x_high = np.array([np.inf, np.inf, np.inf, Vehicle.MAX_SPEED - self.v_ref, 1.0, 1.0,
                           ROW_OPEN, ROW_OPEN])
        w_low = np.array([-2.0, -2.0, 0.0, 0.0])  # an action in [-1, 1] changes by at most 2
        w_high = np.array([2.0, 2.0, ROW_OPEN, ROW_OPEN])
        lbw = np.concatenate([-free, w_low] + [np.concatenate([x_low, w_low])] * (n - 1)
                             + [x_low])
        ubw = np.concatenate([free, w_high] + [np.concatenate([x_high, w_high])] * (n - 1)
                             + [x_high])
        blocks = [ca.DM(2.0 * self.Q), ca.DM(2.0 * self.R)] * n + [ca.DM(2.0 * self.Q)]
        hessian = ca.sparsify(ca.diagcat(*blocks))
        structure = {"N": n, "nx": [NX] * (n + 1), "nu": [NU] * n + [0],
                     "ng": [NX] + [npath] * n}
        self._s_index = np.arange(n + 1) * STAGE
        return Transcription(w, p, g, hessian, lbw, ubw, lbg, ubg, structure)

    def _shift_maps(self) -> None:
        """Index maps moving a solution one period on (stage k + 1 → k, the last repeated);
        the new x0 − measured rows' multipliers are minus the old gap 0's."""
        n = self.horizon
        w_index = np.arange(n * STAGE + NX)
        self._w_shift = np.concatenate([w_index[STAGE:], w_index[-STAGE:]])
        gap, path = self._gap_rows, self._path_rows
        order = [gap[min(1, n - 1)], gap[0]]
        for k in range(1, n):
            order += [gap[min(k + 1, n - 1)], path[min(k + 1, n) - 1]]
        order.append(path[n - 1])
        self._g_shift = np.concatenate(order)
        self._g_sign = np.ones(len(self._g_shift))
        self._g_sign[NX: 2 * NX] = -1.0

    # --- episode state ----------------------------------------------------------------------

    def reset(self) -> None:
        self._ego = None
        self._warm: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._plan: np.ndarray | None = None
        self._plan_age = 0
        self._previous = np.zeros(2)  # the action played last, in [-1, 1]²
        self._target: float | None = None  # lateral of the lane aimed at, in the frame
        self._frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._segments: dict[tuple[str, str], list] = {}
        self._in_default = False
        self.default.reset()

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
        ego = st.ego
        start, cpu_start = time.perf_counter(), time.thread_time()
        best, statuses = None, []
        if self._frame is not None and self._parallel(st.lane):
            try:
                best, statuses = self._solve_candidates(st, ego)
            except RuntimeError as exc:  # CasADi raises on evaluation errors and bad inputs
                statuses = [str(exc).splitlines()[0]]
        else:
            statuses = ["the ego's lane is not straight along the road"]
        self.solve_ms.append((time.perf_counter() - start) * 1e3)
        self.solve_cpu_ms.append((time.thread_time() - cpu_start) * 1e3)
        if best is None:
            timeouts = sum(s in TIMEOUT_STATUSES for s in statuses)
            kind = "timeout" if statuses and timeouts == len(statuses) else "failed"
            self.failures[kind] += 1
            self.last_failure = statuses[-1] if statuses else "no candidate lane"
            action = self._fall_back(obs)
        else:
            key, plan = best
            if self._target is not None and key != self._target:
                self.lane_changes += 1
            self._target = key
            self._plan, self._plan_age, self._in_default = plan, 0, False
            action = np.clip(plan[0], -1.0, 1.0)
        self._previous = np.asarray(action, dtype=float)
        return action.astype(np.float32)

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
        origin, direction, lateral = self._frame
        s_ego = float((np.asarray(ego.position) - origin) @ direction)
        chain = self._road_ahead(st, ego.lane_index[:2])
        here = self._segment_at(chain, s_ego)
        lanes = st.road.network.graph[ego.lane_index[0]][ego.lane_index[1]]
        ids = [ego.lane_index[2]] + [li[2] for li in st.side_lanes()]
        others = [v for v in st.road.vehicles if v is not ego and v.solid]
        others += [o for o in st.road.objects if o.solid]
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
                guess = (self._guess(x0), np.zeros(self.horizon * STAGE + NX),
                         np.zeros(len(self._g_shift)))
            for _ in range(2 if fresh else 1):  # a fresh plan's lateral path is a guess
                p = self._parameters(x0, guess[0], centre, s_ego, chain, predicted, rel_low,
                                     rel_high, near, ego_centre)
                t0 = time.perf_counter()
                self.candidate_solves += 1
                try:
                    sol = self.solver.solve(guess[0], guess[1], guess[2], p)
                    ok, status = sol.ok and bool(np.all(np.isfinite(sol.w))), sol.status
                except RuntimeError as exc:
                    sol, ok, status = None, False, str(exc).splitlines()[0]
                if ok and time.perf_counter() - t0 > self.time_limit:
                    ok, status = False, "timeout"
                if not ok:
                    break
                guess = (sol.w, sol.lam_w, sol.lam_g)
            if not ok:
                self.candidate_failures += 1
                statuses.append(status)
                continue
            w = sol.w
            stages = w[: self.horizon * STAGE].reshape(self.horizon, STAGE)
            reached = np.vstack([stages[1:, :NX], w[self.horizon * STAGE:]])
            slack = float(np.max(reached[:, 6:8]))
            cost = 0.5 * float(w @ (self._hessian @ w)) - float(x0 @ self.Q @ x0)
            if self._target is not None and key != self._target:
                cost += self.change_cost
            cost -= self.right_bias * lane_id
            results.append((slack > self.slack_tolerance, cost, key, reached[:, 4:6].copy()))
            shifted = w[self._w_shift]
            shifted[self._s_index] -= shifted[0]
            warm[key] = (shifted, sol.lam_w[self._w_shift],
                         self._g_sign * sol.lam_g[self._g_shift])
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
        states = np.array(self._rollout(x0, inputs.T)).T
        stages = np.hstack([np.vstack([x0, states[:-1]]), inputs])
        return np.concatenate([stages.ravel(), states[-1]])

    def _parameters(self, x0: np.ndarray, w: np.ndarray, centre: float, s_ego: float,
                    chain: list, predicted, rel_low: np.ndarray, rel_high: np.ndarray,
                    near: np.ndarray, ego_centre: float) -> np.ndarray:
        """p for one candidate: the obstacle rows and road edges at each stage, read at the
        plan ``w`` (the warm start) the solve starts from."""
        n, m = self.horizon, self.max_obstacles
        stages = w[: n * STAGE].reshape(n, STAGE)
        planned = np.vstack([stages[1:, :NX], w[n * STAGE:]])  # x_1 … x_N
        s_plan, d_plan = planned[:, 0], planned[:, 1] + centre  # d in the frame
        cs, cv, c0 = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
        segments = [self._segment_at(chain, s_ego + s_plan[k]) for k in range(n)]
        lo = np.array([np.min(seg[2] - 0.5 * seg[3]) for seg in segments])
        hi = np.array([np.max(seg[2] + 0.5 * seg[3]) for seg in segments])
        lo, hi = lo + self.road_margin - centre, hi - self.road_margin - centre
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
                    t_gap = np.where(same[i], self.headway, self.rear_headway)[on]
                    cs[on, slot], cv[on, slot] = -1.0, -t_gap
                    c0[on, slot] = low[i, on] - gap0 - t_gap * self.v_ref
                else:  # s − s_j − gap0 − T_r·v_j ≥ 0
                    cs[on, slot] = 1.0
                    c0[on, slot] = (-high[i, on] - gap0 - self.rear_headway
                                    * max(float(predicted.speed[cand[i]]), 0.0))
        coeffs = np.hstack([cs, cv, c0, lo[:, None], hi[:, None]])  # (n, 3m + 2)
        return np.concatenate([x0, coeffs.ravel()])

    def _fall_back(self, obs: Any) -> np.ndarray:
        """The last good plan's next action while it lasts, else the rule driver."""
        self._warm = {}
        if self._plan is not None and self._plan_age + 1 < len(self._plan):
            self._plan_age += 1
            self.fallbacks["plan"] += 1
            return np.clip(self._plan[self._plan_age], -1.0, 1.0)
        self._plan = None
        self.fallbacks["default"] += 1
        if not self._in_default:
            # Restarted so that it keeps the lane the ego is in, not one it chose long ago.
            self.default.reset()
            self._in_default = True
        return np.clip(np.asarray(self.default.act(obs), dtype=float), -1.0, 1.0)

    def diagnostics(self) -> dict[str, Any]:
        """The shared record (a decision's solve time is that of all its candidates' solves
        together), with the candidates' solves, their failures and the lane changes."""
        return {**super().diagnostics(), "mpc_candidate_solves": self.candidate_solves,
                "mpc_candidate_failures": self.candidate_failures,
                "mpc_lane_changes": self.lane_changes}
