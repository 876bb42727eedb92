import numpy as np
import pytest

from controllers import controller_class, make_controller
from controllers.highway_model import bicycle
from controllers.highway_mpc import HighwayMPCController
from envs import make_env
from safedrl.errors import UsageError
from safedrl.evaluation import evaluate


@pytest.fixture(scope="module")
def highway():
    env = make_env("highway-continuous")
    yield env
    env.close()


def _car_state(vehicle) -> np.ndarray:
    return np.array([*vehicle.position, vehicle.heading, vehicle.speed], dtype=float)


def test_one_step_prediction_matches_highway_env(highway):
    # A straight lane along x makes the lane frame the world frame; highway-env takes one Euler
    # step of 1/5 s per decision here, which the model takes too: equal to rounding. RK4 on the
    # same ODE is the better integrator and therefore the worse prediction.
    st = highway.unwrapped.road_state()
    substeps = round(st.decision_period / st.simulation_period)
    euler = bicycle(st.acceleration_range, st.steering_range, st.decision_period, substeps)
    rk4 = bicycle(st.acceleration_range, st.steering_range, st.decision_period, substeps,
                  integrator="rk4")
    rng = np.random.default_rng(0)
    worst_euler = worst_rk4 = 0.0
    for seed in range(6):
        highway.reset(seed=seed)
        for _ in range(3):
            ego = st.ego
            before = _car_state(ego)
            action = rng.uniform(-1.0, 1.0, 2)
            highway.step(action)
            after = _car_state(ego)
            assert np.abs(after - before).max() > 1.0  # it did move
            worst_euler = max(worst_euler, np.abs(np.asarray(euler(before, action)).ravel()
                                                  - after).max())
            worst_rk4 = max(worst_rk4, np.abs(np.asarray(rk4(before, action)).ravel()
                                              - after).max())
    assert worst_euler < 1e-9
    assert worst_rk4 > 1e-3


def test_generic_mpc_resolves_on_the_continuous_straight_roads_only():
    assert controller_class("mpc", "safedrl/HighwayContinuous-v0") is HighwayMPCController
    assert controller_class("highway-mpc", "safedrl/MergeContinuous-v0") is HighwayMPCController
    with pytest.raises(UsageError, match=r"no mpc controller for env 'safedrl/Highway-v0'"):
        controller_class("mpc", "safedrl/Highway-v0")
    with pytest.raises(UsageError, match="drives safedrl/HighwayContinuous-v0"):
        controller_class("highway-mpc", "safedrl/RoundaboutContinuous-v0")


def test_a_seeded_episode_drives_safely_and_counts_its_solves(highway):
    mpc = make_controller("mpc", "safedrl/HighwayContinuous-v0", highway.unwrapped)
    summary = evaluate(mpc, highway, episodes=1, seed=0).summary()
    assert summary["length_mean"] == 151 and summary["violations"] == 0
    assert summary["return_mean"] > 105.0  # the env's reward_threshold
    assert summary["mpc_solver"] == "rti/hpipm" and summary["mpc_solves"] == 151
    # Two or three candidate lanes per decision on a 3-lane road, each one solve (or two when
    # fresh).
    assert 2 * 151 <= summary["mpc_candidate_solves"] <= 3 * 151 + 10
    assert summary["mpc_failed_solves"] == summary["mpc_fallbacks"] == 0
    assert 0.0 < summary["solve_ms_p50"] <= summary["solve_ms_p99"] <= summary["solve_ms_max"]


def test_a_failing_solver_falls_back_to_the_plan_then_the_rule_driver(highway, monkeypatch):
    mpc = HighwayMPCController(highway.unwrapped, compiler=None)
    obs, _ = highway.reset(seed=2)
    for _ in range(5):
        obs, *_ = highway.step(mpc.act(obs))
    plan = mpc._plan.copy()

    def broken(*args, **kwargs):
        raise RuntimeError("forced failure")

    monkeypatch.setattr(mpc.solver, "solve", broken)
    played, steps = [], 0
    while True:
        action = mpc.act(obs)
        played.append(action)
        obs, _, terminated, truncated, info = highway.step(action)
        steps += 1
        assert info["danger"] == []
        if terminated or truncated:
            break
    assert steps == 146
    np.testing.assert_allclose(np.array(played[:14]), plan[1:15], atol=1e-6)
    d = mpc.diagnostics()
    assert d["mpc_solves"] == 151 and d["mpc_failed_solves"] == 146
    assert d["mpc_fallbacks_to_plan"] == 14 and d["mpc_fallbacks_to_default"] == 132
    assert d["mpc_last_failure"] == "forced failure"


def test_solves_over_the_time_limit_are_discarded_and_counted():
    env = make_env("merge-continuous")
    late = HighwayMPCController(env.unwrapped, time_limit=1e-7, compiler=None)
    d = evaluate(late, env, episodes=1, seed=0).summary()
    env.close()
    steps = int(d["length_mean"])  # the merge ends where the ego passes x = 370 m
    assert d["violations"] == 0 and d["mpc_solves"] == steps > 50
    assert d["mpc_timeouts"] == steps and d["mpc_fallbacks_to_default"] == steps
    assert d["mpc_candidate_failures"] == d["mpc_candidate_solves"] >= steps


@pytest.mark.parametrize("options, message", [
    ({"solver": "newton"}, "unknown MPC solver 'newton'; allowed: rti, sqp, ipopt"),
    ({"qp_solver": "gurobi"}, "unknown QP solver 'gurobi'"),
    ({"horizon": 0}, "horizon must be a positive integer"),
    ({"max_obstacles": 1.5}, "max_obstacles must be a positive integer"),
    ({"integrator": "rk5"}, "unknown integrator 'rk5'; allowed: euler, rk4"),
    ({"headway_margin": -0.1}, "headway_margin must be a finite number >= 0"),
    ({"q_slack": 0.0}, "q_slack must be a finite number > 0"),
    ({"time_limit": 0.0}, "time_limit must be a positive"),
])
def test_bad_options_raise_a_clear_value_error(highway, options, message):
    with pytest.raises(ValueError, match=message):
        HighwayMPCController(highway.unwrapped, compiler=None, **options)


def test_a_discrete_variant_is_refused():
    env = make_env("highway")
    with pytest.raises(ValueError, match="continuous-action variant"):
        HighwayMPCController(env.unwrapped, compiler=None)
    env.close()


def test_it_keeps_the_headway_the_env_asks_for():
    # headway_s comes from the env's danger set, not a constant: at 2 s (the default is 1 s)
    # the ego still never follows closer than that.
    env = make_env("highway-continuous", headway_s=2.0)
    mpc = HighwayMPCController(env.unwrapped)
    obs, _ = env.reset(seed=1)
    headways = []
    for _ in range(100):
        obs, _, terminated, truncated, info = env.step(mpc.act(obs))
        headways.append(info["headway"])
        assert info["danger"] == []
    env.close()
    assert 2.0 <= min(headways) < 3.0  # it did follow someone, near its 2.5 s target
