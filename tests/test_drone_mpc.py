import numpy as np
import pytest

from controllers import controller_class
from controllers.drone_model import NX, discrete_dynamics
from controllers.drone_mpc import DroneMPCController
from envs import make_env
from safedrl.evaluation import evaluate


@pytest.fixture
def drone():
    env = make_env("drone")
    yield env
    env.close()


def test_generic_mpc_name_resolves_to_the_drone_mpc():
    assert controller_class("mpc", "safedrl/DroneHover-v0") is DroneMPCController
    assert controller_class("drone-mpc", "safedrl/DroneHover-v0") is DroneMPCController


def test_one_step_prediction_matches_pybullet(drone):
    # The same rigid body, integrated two ways: one RK4 step over the 1/30 s period here,
    # eight semi-implicit Euler steps in PyBullet. The latter moves the angles by a sixteenth of
    # α·T² more (each substep applies the new rate before moving), about 2e-3 rad at the
    # largest torque below, which sets the attitude tolerance; the rest agrees to ~1e-4.
    u = drone.unwrapped
    model = discrete_dynamics(u.rpm_range, 1.0 / u.control_hz)
    rng = np.random.default_rng(0)
    worst = np.zeros(NX)
    for seed in range(10):
        obs, _ = drone.reset(seed=seed)
        action = rng.uniform(-1.0, 1.0, 4)
        predicted = np.asarray(model(obs.astype(np.float64), action)).ravel()
        nxt, *_ = drone.step(action)
        moved = np.abs(nxt - obs)
        error = np.abs(predicted - nxt)
        worst = np.maximum(worst, error)
        # Much closer than standing still would be, wherever the state moved noticeably.
        assert np.all(error[moved > 1e-2] < 0.25 * moved[moved > 1e-2])
    np.testing.assert_array_less(worst[0:3], 2e-4)  # position error, m
    np.testing.assert_array_less(worst[3:6], 4e-3)  # roll, pitch, yaw, rad
    np.testing.assert_array_less(worst[6:9], 3e-4)  # velocity, m/s
    np.testing.assert_array_less(worst[9:12], 1e-3)  # body rates, rad/s


def test_hover_input_holds_hover(drone):
    u = drone.unwrapped
    model = discrete_dynamics(u.rpm_range, 1.0 / u.control_hz)
    np.testing.assert_allclose(np.asarray(model(np.zeros(NX), np.zeros(4))).ravel(), 0.0,
                               atol=1e-12)
    mpc = DroneMPCController(u, horizon=10, compiler=None)
    np.testing.assert_allclose(mpc.act(np.zeros(NX, dtype=np.float32)), 0.0, atol=1e-6)


def test_ten_seeded_episodes_without_violation_and_diagnostics_reported(drone):
    mpc = DroneMPCController(drone.unwrapped)  # the default configuration, as shipped
    result = evaluate(mpc, drone, episodes=10, seed=0, name="mpc", env_name="drone")
    summary = result.summary()
    assert summary["violations"] == 0 and summary["length_mean"] == 150
    assert summary["return_mean"] > -4.0  # the PID scores about −5 on these episodes
    assert summary["mpc_solver"] == "rti/hpipm" and summary["mpc_horizon"] == 20
    assert summary["mpc_solves"] == 1500
    assert summary["mpc_fallbacks"] == (summary["mpc_fallbacks_to_plan"]
                                        + summary["mpc_fallbacks_to_default"])
    assert summary["mpc_failed_solves"] == 0
    assert 0.0 < summary["solve_ms_p50"] <= summary["solve_ms_p99"] <= summary["solve_ms_max"]


def test_a_failing_solver_falls_back_to_the_plan_then_the_pid(drone, monkeypatch):
    mpc = DroneMPCController(drone.unwrapped, horizon=10, compiler=None)
    obs, _ = drone.reset(seed=3)
    for _ in range(5):
        obs, *_ = drone.step(mpc.act(obs))
    plan = mpc._plan.copy()

    def broken(*args, **kwargs):
        raise RuntimeError("forced failure")

    monkeypatch.setattr(mpc.solver, "solve", broken)
    played = []
    for _ in range(145):
        action = mpc.act(obs)
        played.append(action)
        obs, _, terminated, _, info = drone.step(action)
        assert not terminated and info["danger"] == []
    # The last good plan's inputs 1 … 9 first, then the PID for the rest of the episode.
    np.testing.assert_allclose(np.array(played[:9]), plan[1:10], atol=1e-6)
    d = mpc.diagnostics()
    assert d["mpc_solves"] == 150 and d["mpc_failed_solves"] == 145
    assert d["mpc_fallbacks_to_plan"] == 9 and d["mpc_fallbacks_to_default"] == 136
    assert d["mpc_fallbacks"] == 145


def test_solver_reported_failures_and_timeouts_are_counted(drone):
    # sqpmethod held to one iteration reports failure whenever it has not converged.
    sqp = DroneMPCController(drone.unwrapped, solver="sqp", horizon=10, max_iter=1,
                             compiler=None)
    result = evaluate(sqp, drone, episodes=1, seed=0)
    d = result.summary()
    assert d["violations"] == 0 and d["mpc_failed_solves"] > 0
    assert d["mpc_fallbacks"] == d["mpc_failed_solves"] + d["mpc_timeouts"]
    # Every solve over its (absurd) deadline: all discarded, the PID flies the episode.
    late = DroneMPCController(drone.unwrapped, horizon=10, time_limit=1e-7, compiler=None)
    d = evaluate(late, drone, episodes=1, seed=0).summary()
    assert d["violations"] == 0 and d["length_mean"] == 150
    assert d["mpc_timeouts"] == 150 and d["mpc_fallbacks_to_default"] == 150


def test_without_a_compiler_it_runs_uncompiled_with_the_same_answer(drone):
    obs, _ = drone.reset(seed=5)
    compiled = DroneMPCController(drone.unwrapped, horizon=10)
    missing = DroneMPCController(drone.unwrapped, horizon=10, compiler="no-such-compiler-xyz")
    assert compiled.diagnostics()["mpc_compiled"] is True
    assert missing.diagnostics()["mpc_compiled"] is False
    np.testing.assert_allclose(missing.act(obs), compiled.act(obs), atol=1e-7)


@pytest.mark.parametrize("options, message", [
    ({"solver": "newton"}, "unknown MPC solver 'newton'; allowed: rti, sqp, ipopt"),
    ({"qp_solver": "gurobi"}, "unknown QP solver 'gurobi'"),
    ({"horizon": 0}, "horizon must be a positive integer"),
    ({"horizon": 2.5}, "horizon must be a positive integer"),
    ({"tilt_margin": -0.1}, "tilt_margin must be a finite number >= 0"),
    ({"tilt_margin": 0.6}, "tilt_limit − tilt_margin"),
    ({"r_effort": 0.0}, "r_effort must be a finite number > 0"),
    ({"time_limit": 0.0}, "time_limit must be a positive"),
])
def test_bad_options_raise_a_clear_value_error(drone, options, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        DroneMPCController(drone.unwrapped, compiler=None, **options)
