"""Model-predictive control of the Crazyflie hover, in CasADi, by multiple shooting.

Every decision solves, from the observed state, a horizon of ``horizon`` control periods:

- **Model**: :mod:`controllers.drone_model`, the rigid body with the env's own figures, the
  state being the observation and the input the env's action, one RK4 step per period. Yaw is
  the observation's, in (−π, π]: the task holds it near 0, and a crossing of ±π would reach the
  model as a 2π jump, which it does not unwrap.
- **Cost**: Σ xᵀQx + aᵀRa over the horizon plus x_Nᵀ P x_N, with Q on position error, roll and
  pitch, yaw, velocity and body rates, R on motor effort (a = 0 is hover), and P the
  infinite-horizon LQR cost of the model linearised at hover (discrete Riccati equation), so a
  short horizon still prices what comes after it. The weights follow the env's reward, which
  prices speed and tilt, not distance: velocity weighs 20 times position, so a drone knocked off
  the point stops at once and drifts back over a few seconds (mean distance 0.10 m at the start,
  0.035 m after the 5 s episode), while the geofence constraint, not the cost, keeps it near. On
  ten episodes of seeds 100–109 (apart from the evaluation's 0–99) these weights score −2.8;
  position 10 and velocity 5 scored −4.3, the PID −5.2, velocity 100 −2.2 but with 0.05 m left.
- **Constraints**: a ∈ [-1, 1]⁴, the motors' exact range; on every predicted state, the env's
  danger set shrunk by a margin: tilt ≤ tilt_limit − ``tilt_margin`` (as
  cos roll · cos pitch ≥ cos of it, the env's own tilt), floor + ``altitude_margin`` ≤ z ≤
  ceiling − ``altitude_margin``, and the horizontal distance to the target ≤ geofence −
  ``geofence_margin``. The limits are read from the env the controller is given.
- **Warm start**: the previous solution (states, inputs and multipliers) shifted by one period;
  at an episode's start, the model's rollout from the first observation with the motors at hover.

The solver is an option (:mod:`controllers.mpc_solvers`): ``"rti"`` (one Gauss-Newton SQP step per
decision), ``"sqp"`` (CasADi's sqpmethod to convergence) or ``"ipopt"``, with ``qp_solver``
``"hpipm"``, ``"qrqp"`` or ``"osqp"`` where a QP is solved. The default, RTI with HPIPM, is the
fastest at horizons 10, 20 and 30 in ``benchmarks/drone_mpc_solvers.py`` (at 20: median 0.9 ms,
p99 1.6 ms; converged SQP with HPIPM 1.2 / 2.7 ms, IPOPT 4.3 / 8.3 ms, 20 seeded episodes) and
flies the same episodes as well as the converged solvers do (mean return −2.794 against −2.793).
The JIT compilation (``compiler``) takes a few seconds when the controller is built.

Every solve is timed. A solve that fails, raises, returns non-finite numbers or takes longer than
``time_limit`` (one control period by default, the deadline a real loop would miss) is not used:
the controller plays the next input of its last good plan, and once that plan is spent, the
cascaded PID of :mod:`controllers.drone_pid` as the safe default; each case is counted and
reported by :meth:`DroneMPCController.diagnostics`.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca
import gymnasium as gym
import numpy as np
from scipy.linalg import solve_discrete_are

from controllers.drone_model import NU, NX, discrete_dynamics, tilt_cosine
from controllers.drone_pid import DronePIDController
from controllers.mpc_solvers import TIMEOUT_STATUSES, SolveRecord, Transcription, make_solver

STAGE = NX + NU


class DroneMPCController(SolveRecord):
    kind = "mpc"
    envs = ("safedrl/DroneHover-v0",)

    def __init__(self, env: gym.Env, solver: str = "rti", qp_solver: str = "hpipm",
                 horizon: int = 20, rk4_steps: int = 1, tilt_margin: float = 0.1,
                 altitude_margin: float = 0.1, geofence_margin: float = 0.1,
                 q_position: float = 2.0, q_attitude: float = 10.0, q_yaw: float = 1.0,
                 q_velocity: float = 40.0, q_rate: float = 0.1, r_effort: float = 0.1,
                 max_iter: int = 50, time_limit: float | None = None,
                 compiler: str | None = "gcc"):
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        weights = {"q_position": q_position, "q_attitude": q_attitude, "q_yaw": q_yaw,
                   "q_velocity": q_velocity, "q_rate": q_rate, "r_effort": r_effort}
        for name, value in weights.items():
            if not value >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if r_effort <= 0.0:
            raise ValueError(f"r_effort must be > 0 (the LQR terminal cost needs it), got "
                             f"{r_effort}")
        self.rpm_range = float(env.rpm_range)
        self.dt = 1.0 / float(env.control_hz)
        self.horizon = horizon
        self.time_limit = self.dt if time_limit is None else float(time_limit)
        margins = {"tilt_margin": tilt_margin, "altitude_margin": altitude_margin,
                   "geofence_margin": geofence_margin}
        for name, value in margins.items():
            if not value >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        self.max_tilt = float(env.tilt_limit) - tilt_margin
        target_z = float(env.target[2])
        self.z_low = float(env.floor) + altitude_margin
        self.z_high = float(env.ceiling) - altitude_margin
        self.radius = float(env.geofence) - geofence_margin
        if not 0.0 < self.max_tilt < math.pi / 2:
            raise ValueError(f"tilt_limit − tilt_margin must lie in (0, π/2), got "
                             f"{self.max_tilt}")
        if not self.z_low < target_z < self.z_high or self.radius <= 0.0:
            raise ValueError("the margins leave no room around the target: floor + "
                             f"{altitude_margin} < {target_z} < ceiling − {altitude_margin} "
                             f"and geofence − {geofence_margin} > 0 are needed")

        self.model = discrete_dynamics(self.rpm_range, self.dt, rk4_steps)
        q = np.array([q_position] * 3 + [q_attitude] * 2 + [q_yaw] + [q_velocity] * 3
                     + [q_rate] * 3)
        self.Q, self.R = np.diag(q), r_effort * np.eye(NU)
        self.P = self._terminal_cost()
        problem = self._transcribe(target_z)
        self._shift_maps()
        self.solver = make_solver(problem, solver, qp_solver, max_iter, self.time_limit,
                                  compiler)
        self.label = solver if solver == "ipopt" else f"{solver}/{qp_solver}"
        self._rollout = self.model.mapaccum(horizon)
        self.default = DronePIDController(env)

        self._start_record()
        self.reset()

    # --- the NLP, built once ----------------------------------------------------------------

    def _terminal_cost(self) -> np.ndarray:
        """The discrete LQR cost-to-go of the hover linearisation."""
        x, a = ca.SX.sym("x", NX), ca.SX.sym("a", NU)
        nxt = self.model(x, a)
        jac = ca.Function("AB", [x, a], [ca.jacobian(nxt, x), ca.jacobian(nxt, a)])
        A, B = (np.array(m) for m in jac(np.zeros(NX), np.zeros(NU)))
        return solve_discrete_are(A, B, self.Q, self.R)

    def _transcribe(self, target_z: float) -> Transcription:
        """w = (x0, a0, x1, a1, …, x_N). g in the stage order a structure-exploiting QP solver
        (HPIPM) reads: (gap 0, x0 − measured, gap 1, path(x1), …, gap N−1, path(x_{N−1}),
        path(x_N)), where gap k = F(x_k, a_k) − x_{k+1} and path(x) = (cos of the tilt,
        squared horizontal distance)."""
        n = self.horizon
        w = ca.MX.sym("w", n * STAGE + NX)
        measured = ca.MX.sym("x_measured", NX)
        stages = ca.reshape(w[: n * STAGE], STAGE, n)
        xs, inputs = stages[:NX, :], stages[NX:, :]
        reached = ca.horzcat(stages[:NX, 1:], w[n * STAGE:])
        x = ca.SX.sym("x", NX)
        path = ca.Function("path", [x], [ca.vertcat(tilt_cosine(x), x[0] ** 2 + x[1] ** 2)])
        gaps = self.model.map(n)(xs, inputs) - reached
        paths = path.map(n)(reached)
        parts = [gaps[:, 0], xs[:, 0] - measured]
        for k in range(1, n):
            parts += [gaps[:, k], paths[:, k - 1]]
        g = ca.vertcat(*parts, paths[:, n - 1])
        # Where each block's rows sit in g, for the warm start's shift.
        self._gap_rows = [np.arange(NX)] + [np.arange(2 * NX + (k - 1) * (NX + 2), 3 * NX
                                                      + (k - 1) * (NX + 2)) for k in range(1, n)]
        self._path_rows = [rows[-1] + 1 + np.arange(2) for rows in self._gap_rows[1:]]
        self._path_rows.append(2 * NX + (n - 1) * (NX + 2) + np.arange(2))  # path(x_k): [k−1]

        # The path rows' open sides get finite bounds that cannot bind (cos ≤ 1 < 2, a squared
        # distance ≥ 0 > −1) rather than ±inf, which HPIPM would replace by its own stand-in.
        path_low = np.array([math.cos(self.max_tilt), -1.0])
        path_high = np.array([2.0, self.radius ** 2])
        zero = np.zeros(NX)
        lbg = np.concatenate([zero, zero] + [np.concatenate([zero, path_low])] * (n - 1)
                             + [path_low])
        ubg = np.concatenate([zero, zero] + [np.concatenate([zero, path_high])] * (n - 1)
                             + [path_high])
        # z = target_z − e_z, so the altitude band is a bound on e_z.
        x_low, x_high = np.full(NX, -np.inf), np.full(NX, np.inf)
        x_low[2], x_high[2] = target_z - self.z_high, target_z - self.z_low
        x_low[3:5], x_high[3:5] = -self.max_tilt, self.max_tilt
        free = np.full(NX, np.inf)
        lbw = np.concatenate([-free, -np.ones(NU)]
                             + [np.concatenate([x_low, -np.ones(NU)])] * (n - 1) + [x_low])
        ubw = np.concatenate([free, np.ones(NU)]
                             + [np.concatenate([x_high, np.ones(NU)])] * (n - 1) + [x_high])
        blocks = [ca.DM(2.0 * self.Q), ca.DM(2.0 * self.R)] * n + [ca.DM(2.0 * self.P)]
        hessian = ca.sparsify(ca.diagcat(*blocks))
        structure = {"N": n, "nx": [NX] * (n + 1), "nu": [NU] * n + [0],
                     "ng": [NX] + [2] * n}
        return Transcription(w, measured, g, hessian, lbw, ubw, lbg, ubg, structure)

    def _shift_maps(self) -> None:
        """Index maps that move a solution one period on, for the warm start: stage k + 1
        becomes stage k and the last stage is repeated. The new x0 − measured rows'
        multipliers are minus the old gap 0's (x1's costate, exactly so when no path row of x1
        binds), hence the sign."""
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

    # --- warm start -----------------------------------------------------------------------

    def _guess(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """The model's rollout from ``x0`` under ``inputs`` (horizon × 4), laid out as w."""
        states = np.array(self._rollout(x0, inputs.T)).T
        stages = np.hstack([np.vstack([x0, states[:-1]]), inputs])
        return np.concatenate([stages.ravel(), states[-1]])

    def reset(self) -> None:
        self._w: np.ndarray | None = None
        self._lam_w = np.zeros(self.horizon * STAGE + NX)
        self._lam_g = np.zeros(len(self._g_shift))
        self._plan: np.ndarray | None = None
        self._plan_age = 0
        self.default.reset()

    # --- deciding -------------------------------------------------------------------------

    def act(self, obs: Any, explore: bool = False) -> np.ndarray:
        x0 = np.asarray(obs, dtype=np.float64)
        n = self.horizon
        if self._w is None:
            self._w = self._guess(x0, np.zeros((n, NU)))
        clock, cpu_clock = time.perf_counter, time.thread_time
        start, cpu_start = clock(), cpu_clock()
        try:
            sol = self.solver.solve(self._w, self._lam_w, self._lam_g, x0)
            good, status = sol.ok and bool(np.all(np.isfinite(sol.w))), sol.status
        except RuntimeError as exc:  # CasADi raises on evaluation errors and bad inputs
            sol, good, status = None, False, str(exc).splitlines()[0]
        elapsed = clock() - start
        self.solve_ms.append(elapsed * 1e3)
        self.solve_cpu_ms.append((cpu_clock() - cpu_start) * 1e3)
        if good and elapsed > self.time_limit:
            good, status = False, "timeout"
        if sol is None or not good:
            kind = "timeout" if status in TIMEOUT_STATUSES else "failed"
            self.failures[kind] += 1
            self.last_failure = status
            return self._fall_back(obs, x0)
        self._plan = sol.w[: n * STAGE].reshape(n, STAGE)[:, NX:].copy()
        self._plan_age = 0
        self._w = sol.w[self._w_shift]
        self._lam_w = sol.lam_w[self._w_shift]
        self._lam_g = self._g_sign * sol.lam_g[self._g_shift]
        return np.clip(self._plan[0], -1.0, 1.0).astype(np.float32)

    def _fall_back(self, obs: Any, x0: np.ndarray) -> np.ndarray:
        """The last good plan's next input while it lasts, else the PID. The next solve starts
        from the model's rollout of what is left of that plan (or of hover), from the state
        the model expects one period on."""
        n = self.horizon
        if self._plan is not None and self._plan_age + 1 < n:
            self._plan_age += 1
            self.fallbacks["plan"] += 1
            action = np.clip(self._plan[self._plan_age], -1.0, 1.0)
            rest = np.vstack([self._plan[self._plan_age + 1:],
                              np.zeros((self._plan_age + 1, NU))])
        else:
            self._plan = None
            self.fallbacks["default"] += 1
            action = np.clip(self.default.act(obs), -1.0, 1.0)
            rest = np.zeros((n, NU))
        after = np.asarray(self.model(x0, action)).ravel()
        self._w = self._guess(after, rest)
        self._lam_w[:] = 0.0
        self._lam_g[:] = 0.0
        return action.astype(np.float32)
