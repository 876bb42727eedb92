import numpy as np
import pytest

from controllers import controller_class, make_controller
from controllers.swarm_mpc import SwarmMPCController
from envs import make_env
from envs.drone import tilt
from safedrl.errors import UsageError

ENV_ID = "safedrl/Swarm-v0"


def _fly(env, controller, seed, decisions=300):
    obs, _ = env.reset(seed=seed)
    controller.reset()
    total, danger = 0.0, []
    for _ in range(decisions):
        obs, reward, terminated, truncated, info = env.step(controller.act(obs))
        total += reward
        danger += info["danger"]
        if terminated or truncated:
            break
    world = env.unwrapped
    distance = np.linalg.norm(world.goals - np.array([s["pos"] for s in world.states()]), axis=1)
    return total, danger, distance


@pytest.fixture
def swarm():
    env = make_env("swarm")
    yield env
    env.close()


def test_generic_mpc_name_resolves_to_the_swarm_mpc():
    assert controller_class("mpc", ENV_ID) is SwarmMPCController
    assert controller_class("swarm-mpc", ENV_ID) is SwarmMPCController


def test_it_swaps_the_vehicles_outside_the_danger_set(swarm):
    # Measured on 100 seeded episodes (docs/worlds.md): far ahead of the rule controller's
    # -1457 and 0.30 m. Asserted with margins on 2 seeds, so another CPU's rounding cannot
    # fail it; the shipped defaults.
    mpc = make_controller("mpc", ENV_ID, swarm)
    flights = [_fly(swarm, mpc, seed) for seed in (0, 1)]
    assert all(not danger for _, danger, _ in flights)
    assert np.mean([total for total, _, _ in flights]) > -1100.0
    assert max(float(d.max()) for _, _, d in flights) < 0.2
    diagnostics = mpc.diagnostics()
    # Counted per vehicle: three solves a decision.
    assert diagnostics["mpc_solves"] == 3 * diagnostics["mpc_decisions"] == 3 * 600
    assert diagnostics["mpc_failed_solves"] == 0
    assert diagnostics["solve_ms_p50"] > 0.0


@pytest.mark.parametrize("n", [1, 8])
def test_it_plans_for_one_to_eight_vehicles(n):
    # No wall-clock limit: at N = 8 a vehicle's default share of the period is 4.2 ms, and a
    # loaded machine runs some solves past it (the suite's two workers did), so which solves
    # count would depend on the machine and its load. Timeouts are tested below on a seeded
    # pattern instead.
    env = make_env("swarm", options={"n_drones": str(n)})
    try:
        mpc = make_controller("mpc", ENV_ID, env, {"time_limit": 60.0})
        total, danger, _ = _fly(env, mpc, seed=0, decisions=20)
        assert not danger and np.isfinite(total)
        assert mpc.diagnostics()["mpc_solves"] == 20 * n
    finally:
        env.close()


@pytest.mark.parametrize("pattern", [0, 1, 2])
def test_eight_vehicles_stay_upright_when_most_solves_come_too_late(pattern):
    # 80 % of the solves discarded as timeouts, on a seeded pattern: a loaded machine at the
    # default time limit. Measured over patterns 0-5: the steepest tilt of any vehicle in 30
    # decisions was 18.4-20.1 degrees (limit 28.6). Before vehicles kept their last good warm
    # start and played at most plan_periods of a stale plan, pattern 2 tipped one to 52.
    env = make_env("swarm", options={"n_drones": "8"})
    try:
        mpc = make_controller("mpc", ENV_ID, env, {"time_limit": 60.0})
        solve, rng = mpc._solve, np.random.default_rng(pattern)

        def mostly_late(warm, p):
            sol, status = solve(warm, p)
            return (None, "timeout") if rng.random() < 0.8 else (sol, status)

        mpc._solve = mostly_late
        obs, _ = env.reset(seed=0)
        mpc.reset()
        steepest, danger = 0.0, []
        for _ in range(30):
            obs, _, terminated, truncated, info = env.step(mpc.act(obs))
            danger += info["danger"]
            steepest = max(steepest, *(np.degrees(tilt(s)) for s in env.unwrapped.states()))
            assert not (terminated or truncated)
        assert steepest < 25.0
        assert not [d for d in danger if d.startswith("tilt")]
        d = mpc.diagnostics()
        assert d["mpc_timeouts"] > 0.6 * d["mpc_solves"]
        assert d["mpc_fallbacks_to_default"] > 0  # stale plans gave way to the rule
    finally:
        env.close()


def test_a_vehicle_whose_solve_fails_plays_its_plan_then_the_rule(swarm, monkeypatch):
    # A solve later than its share of the decision period is a fallback too: on a loaded
    # machine a real solve ran past the default 11 ms and made one more (16 against 14). The
    # counts below are about failed solves only, so no wall-clock limit may interfere.
    mpc = make_controller("mpc", ENV_ID, swarm, {"time_limit": 60.0})
    obs, _ = swarm.reset(seed=0)
    mpc.reset()
    for _ in range(5):
        obs, *_ = swarm.step(mpc.act(obs))
    solve = mpc._solve
    calls = {"n": 0}

    def vehicle_1_fails(warm, p):  # vehicles solve in order 0, 1, 2 every decision
        calls["n"] += 1
        if calls["n"] % 3 == 2:
            return None, "failed"
        return solve(warm, p)

    monkeypatch.setattr(mpc, "_solve", vehicle_1_fails)
    planned = mpc._plans[1].copy()
    first = mpc.act(obs)
    np.testing.assert_allclose(first[4:8], np.clip(planned[1], -1, 1), atol=1e-6)
    horizon, stale = mpc.horizon, mpc.options.plan_periods
    assert 1 < stale < horizon - 1
    for _ in range(horizon):  # plan_periods of the plan, then the rule controller
        obs, *_ = swarm.step(mpc.act(obs))
    d = mpc.diagnostics()
    assert d["mpc_failed_solves"] == horizon + 1
    assert d["mpc_fallbacks_to_plan"] == stale
    assert d["mpc_fallbacks_to_default"] == horizon + 1 - stale
    assert d["mpc_fallbacks"] == horizon + 1


@pytest.mark.parametrize("overrides, message", [
    ({"carrot": "0"}, "carrot must be a finite number > 0"),
    ({"planned_obstacles": "-1"}, "planned_obstacles must be an integer >= 0"),
    ({"hpipm_mode": "fast"}, "hpipm_mode"),
    ({"tilt_margin": "0.6"}, "tilt_limit"),
    ({"geofence_margin": "0.7"}, "no room"),
])
def test_bad_options_are_one_line(swarm, overrides, message):
    with pytest.raises(UsageError, match=message):
        make_controller("mpc", ENV_ID, swarm, overrides)
