"""highway-env's kinematic bicycle in CasADi, and the prediction of the other vehicles, for the
highway controllers.

**The ego.** highway-env's ``Vehicle.step`` (highway_env/vehicle/kinematics.py) moves a car of
length L = ``Vehicle.LENGTH`` (5 m) by

    β = arctan(½ tan δ)                       (slip angle at the centre)
    ẋ = v cos(ψ + β),  ẏ = v sin(ψ + β),  ψ̇ = v sin β / (L/2),  v̇ = a

and integrates it by *explicit Euler* steps of 1/simulation_frequency, holding the action for the
simulation_frequency / policy_frequency steps of one decision (``AbstractEnv._simulate``). The
model here takes those same steps, so its one-period prediction is highway-env's to rounding
(tests/test_highway_mpc.py checks it); ``integrator="rk4"`` integrates the ODE itself more
accurately and so predicts highway-env *worse*, and is there for comparison only. The ODE is
invariant under rotations and translations of the plane, so written in the frame of a straight
lane — s along it, d across it, ψ relative to its heading — it is the same equations, which is
how the MPC uses it. The input is the env's action u ∈ [-1, 1]² mapped as ContinuousAction maps
it: a = lmap(u₀, [-1, 1], acceleration_range), δ = lmap(u₁, [-1, 1], steering_range).

**The others.** One model of another vehicle, for both highway controllers: it drives on along
the lane highway-env is steering it to (``target_lane_index``) and its route, its lateral offset
from that lane fading with the time constant ``LANE_CHANGE_TIME``; a vehicle without a lane (an
obstacle) keeps its velocity. Chosen over rolling highway-env's IDM forward because IDM's
acceleration depends on the car in front of each car (and on the ego), so a faithful rollout is
a small traffic simulation per decision in Python, while both controllers re-decide every 0.2 s
from measured positions and keep a headway margin above the danger threshold.

Each controller reads it in its own frame, hence two functions:

- :func:`predict`, for the MPC, in the straight frame of its road (s along, d across) at the
  plan's stages, which its gap constraints are linear in. Along the frame it brackets the
  speed: at constant speed, and holding the acceleration highway-env's IDM gave the car this
  step (``action["acceleration"]``) until it stops; the MPC keeps its distance from the worse of
  the two (the nearer for a car ahead, the farther for one behind). The bracket is there for the
  merge, whose cars on the ramp brake hard for the end of their lane.
- :func:`predict_along_route`, for the rule driver's conflict test, as world positions and
  headings at constant speed along the lane and the route, which on the intersection and the
  roundabout turn: no straight frame holds them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

NQ = 4  # the car: (s, d, ψ, v)
NX = 8  # the MPC's state: (s, d, ψ, v − v_ref, u_acc, u_steer, σ_gap, σ_road)
NU = 4  # the MPC's input: (Δu_acc, Δu_steer, next σ_gap, next σ_road)
INTEGRATORS = ("euler", "rk4")
LANE_CHANGE_TIME = 1.0  # s, time constant of another vehicle's move to its target lane


def lmap(u: ca.SX | float, lo: float, hi: float):
    """highway-env's ``utils.lmap`` from [-1, 1] to [lo, hi]."""
    return lo + 0.5 * (u + 1.0) * (hi - lo)


def derivative(q: ca.SX, acc: ca.SX, steer: ca.SX, length: float = Vehicle.LENGTH) -> ca.SX:
    """The kinematic bicycle's q̇ for q = (s, d, ψ, v)."""
    beta = ca.atan(0.5 * ca.tan(steer))
    v, psi = q[3], q[2]
    return ca.vertcat(v * ca.cos(psi + beta), v * ca.sin(psi + beta),
                      v * ca.sin(beta) / (0.5 * length), acc)


def bicycle(acceleration_range: tuple[float, float], steering_range: tuple[float, float],
            period: float, substeps: int = 1, integrator: str = "euler",
            length: float = Vehicle.LENGTH) -> ca.Function:
    """q_next = F(q, u): one decision period of ``substeps`` integration steps, u the env's
    normalised action held throughout."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; allowed: {', '.join(INTEGRATORS)}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    q, u = ca.SX.sym("q", NQ), ca.SX.sym("u", 2)
    acc, steer = lmap(u[0], *acceleration_range), lmap(u[1], *steering_range)
    h = period / substeps
    nxt = q
    for _ in range(substeps):
        k1 = derivative(nxt, acc, steer, length)
        if integrator == "euler":
            nxt = nxt + h * k1
        else:
            k2 = derivative(nxt + 0.5 * h * k1, acc, steer, length)
            k3 = derivative(nxt + 0.5 * h * k2, acc, steer, length)
            k4 = derivative(nxt + h * k3, acc, steer, length)
            nxt = nxt + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("bicycle", [q, u], [nxt], ["q", "u"], ["q_next"])


def mpc_dynamics(car: ca.Function, v_ref: float, period: float) -> ca.Function:
    """x_next = F(x, w) on the MPC's state, ``car`` being :func:`bicycle` over ``period``.

    The previous action is carried in the state and the input is its change (so the action's
    rate is priced and bounded stage by stage), and the two slacks of the next stage are inputs
    copied into it (so every constraint row of a stage reads that stage's state alone, as
    HPIPM's stage structure wants)."""
    x, w = ca.SX.sym("x", NX), ca.SX.sym("w", NU)
    u = x[4:6] + w[0:2]
    q = ca.vertcat(x[0], x[1], x[2], x[3] + v_ref)
    qn = car(q, u)
    # s counts the distance driven (trapezoidal in v), not its projection on the lane, so that
    # a plan cannot buy room from a car ahead by turning across the lane: on the merge, plans
    # with the brakes saturated behind a car cutting in did, and drifted into the next lane's
    # headway danger (5 of seeds 0–19; none since). It overstates progress along the lane by
    # v·(1 − cos ψ)·t, a few cm at the headings of a lane change.
    nxt = ca.vertcat(x[0] + 0.5 * (q[3] + qn[3]) * period, qn[1], qn[2], qn[3] - v_ref, u,
                     w[2], w[3])
    return ca.Function("mpc_dynamics", [x, w], [nxt], ["x", "w"], ["x_next"])


@dataclass
class Predicted:
    """Other vehicles in a straight road frame, at times ``t`` (one column per time)."""

    s_low: np.ndarray  # (J, T) m along the frame, the nearer of two guesses
    s_high: np.ndarray  # (J, T) m, the farther
    d: np.ndarray  # (J, T) m across it
    speed: np.ndarray  # (J,) m/s along it
    half_length: np.ndarray  # (J,) m
    half_width: np.ndarray  # (J,) m
    lane_d: np.ndarray  # (J,) m, lateral of the lane highway-env has each on now

    def __len__(self) -> int:
        return len(self.speed)


def predict(others: list, net, origin: np.ndarray, direction: np.ndarray,
            times: np.ndarray) -> Predicted:
    """Along the frame at constant speed and at constant acceleration, lateral offset fading
    to the target lane's centre."""
    lateral = np.array([-direction[1], direction[0]])
    heading = math.atan2(direction[1], direction[0])
    n = len(others)
    s0, d0, d_to, lane_d = (np.empty(n) for _ in range(4))
    speed, half_l, half_w = np.empty(n), np.empty(n), np.empty(n)
    for j, other in enumerate(others):
        rel = np.asarray(other.position, dtype=float) - origin
        s0[j], d0[j] = rel @ direction, rel @ lateral
        speed[j] = float(other.speed) * math.cos(float(other.heading) - heading)
        half_l[j], half_w[j] = 0.5 * other.LENGTH, 0.5 * other.WIDTH
        d_to[j] = lane_d[j] = d0[j]
        lane = getattr(other, "lane", None)
        if lane is not None:
            centre = lane.position(lane.local_coordinates(other.position)[0], 0.0)
            lane_d[j] = (centre - origin) @ lateral
        target = getattr(other, "target_lane_index", None)
        if target is not None:
            lane = net.get_lane(target)
            centre = lane.position(lane.local_coordinates(other.position)[0], 0.0)
            d_to[j] = (centre - origin) @ lateral
    fade = np.exp(-times / LANE_CHANGE_TIME)
    s = s0[:, None] + speed[:, None] * times[None, :]
    # Their acceleration now (highway-env's IDM sets action["acceleration"]) held until they
    # stop: the slow end of it for the car ahead, the fast end for the car behind.
    acc = np.zeros(n)
    for j, other in enumerate(others):
        action = getattr(other, "action", None)
        if isinstance(action, dict):
            acc[j] = float(action.get("acceleration", 0.0))
    t_stop = np.where(acc < 0.0, speed / np.maximum(-acc, 1e-9), np.inf)
    t = np.minimum(times[None, :], t_stop[:, None])
    s_acc = s0[:, None] + speed[:, None] * t + 0.5 * acc[:, None] * t ** 2
    d = d_to[:, None] + (d0 - d_to)[:, None] * fade[None, :]
    return Predicted(np.minimum(s, s_acc), np.maximum(s, s_acc), d, speed, half_l, half_w,
                     lane_d)


def predict_along_route(net, other, times: tuple[float, ...]) -> list:
    """(position, heading) of another vehicle at ``times``: at constant speed along its target
    lane and route, its offset from that lane fading with LANE_CHANGE_TIME; an object without
    a lane to follow keeps its velocity."""
    if getattr(other, "target_lane_index", None) is None:
        return [(other.position + other.velocity * t, other.heading) for t in times]
    lane_index = other.target_lane_index
    s, lateral = net.get_lane(lane_index).local_coordinates(other.position)
    route = [lane_index]
    rest = other.route or []
    for _from, _to, _id in rest[1:] if rest and rest[0][:2] == lane_index[:2] else rest:
        if _id is None:  # highway-env routes name roads; keep the lane id the road has
            _id = min(route[-1][2], len(net.graph[_from][_to]) - 1)
        route.append((_from, _to, _id))
    return [net.position_heading_along_route(route, s + other.speed * t,
                                             lateral * math.exp(-t / LANE_CHANGE_TIME),
                                             lane_index)
            for t in times]
