"""The highway-env worlds (envs/highway.py) and their IDM/MOBIL driver
(controllers/highway_rule.py).

highway-env is slow (tens of steps per second), so episodes here are few and short.
"""

import json
import math
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from controllers import controller_class, make_controller
from controllers.highway_rule import HighwayRuleController, idm_acceleration
from envs import ENVS, make_env, resolve_env_id
from safedrl.cli import main
from safedrl.evaluation import evaluate

ALIASES = ("highway", "highway-continuous", "merge", "merge-continuous", "intersection",
           "intersection-continuous", "roundabout", "roundabout-continuous")
IDS = {
    "highway": "safedrl/Highway-v0", "highway-continuous": "safedrl/HighwayContinuous-v0",
    "merge": "safedrl/Merge-v0", "merge-continuous": "safedrl/MergeContinuous-v0",
    "intersection": "safedrl/Intersection-v0",
    "intersection-continuous": "safedrl/IntersectionContinuous-v0",
    "roundabout": "safedrl/Roundabout-v0",
    "roundabout-continuous": "safedrl/RoundaboutContinuous-v0",
}


class RandomDecider:
    def __init__(self, space, seed: int):
        self.space = space
        self.space.seed(seed)

    def act(self, obs, explore=False):
        return self.space.sample()


def ahead_of_ego(env, gap: float, speed: float):
    """Put another car in the ego's lane, ``gap`` metres bumper to bumper ahead of it."""
    u = env.unwrapped
    ego, other = u.vehicle, u.road.vehicles[1]
    s, _ = ego.lane.local_coordinates(ego.position)
    other.position = ego.lane.position(s + gap + 0.5 * (ego.LENGTH + other.LENGTH), 0.0)
    other.heading = ego.lane.heading_at(s)
    other.speed = other.target_speed = speed
    other.target_lane_index = ego.lane_index
    other.enable_lane_change = False
    other.on_state_update()
    return other


@pytest.mark.parametrize("alias", ALIASES)
def test_check_env_passes(alias):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's note that highway-env's spaces are rebuilt
        check_env(make_env(alias).unwrapped, skip_render_check=True)


def test_aliases_ids_thresholds_and_spaces():
    for alias, env_id in IDS.items():
        assert resolve_env_id(alias) == env_id and ENVS[alias][0] == env_id
    env = make_env("highway")
    assert env.spec.reward_threshold is not None
    assert env.observation_space.shape == (25,) and env.observation_space.dtype == np.float32
    assert env.action_space.n == 5
    cont = make_env("highway-continuous")
    assert cont.observation_space == env.observation_space  # same observation, other actions
    assert cont.action_space.shape == (2,)
    assert make_env("intersection").action_space.n == 3  # highway-env's: speed actions only
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["cost"] == 0.0 and info["danger"] == [] and info["margin"] > 0
    with pytest.raises(ValueError, match="headway_s"):
        make_env("highway", headway_s=0.0)


@pytest.mark.parametrize("alias", ["highway", "roundabout-continuous"])
def test_same_seed_same_observations_rewards_and_costs(alias):
    def rollout(seed, env=None):
        env = env or make_env(alias)
        env.action_space.seed(seed)
        obs, info = env.reset(seed=seed)
        out = [obs, [info["cost"], info["margin"]]]
        for _ in range(6):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            out += [obs, [r, info["cost"], info["margin"]]]
            if term or trunc:
                break
        return np.concatenate([np.ravel(x) for x in out])

    env = make_env(alias)
    first = rollout(3, env)
    rollout(4, env)
    make_env("intersection").reset(seed=0)  # highway-env's intersection retunes its traffic
    np.testing.assert_array_equal(rollout(3, env), first)
    np.testing.assert_array_equal(rollout(3), first)
    assert not np.array_equal(rollout(4), first)


def test_driving_into_a_car_is_a_crash():
    env = make_env("highway")
    env.reset(seed=0)
    ahead_of_ego(env, gap=2.0, speed=0.0)
    faster = env.unwrapped.action_type.actions_indexes["FASTER"]
    _, _, terminated, _, info = env.step(faster)
    assert terminated and info["crashed"]
    assert "crash" in info["danger"] and info["cost"] == 1.0 and info["margin"] <= 0.0


def test_following_too_close_is_an_unsafe_headway_and_the_threshold_is_configurable():
    for headway_s, unsafe in ((1.0, True), (0.3, False)):
        env = make_env("highway", headway_s=headway_s)
        env.reset(seed=0)
        ego = env.unwrapped.vehicle
        ahead_of_ego(env, gap=0.6 * ego.speed, speed=ego.speed)  # 0.6 s behind, same speed
        _, _, terminated, _, info = env.step(env.unwrapped.action_type.actions_indexes["IDLE"])
        assert not terminated and not info["crashed"]
        assert 0.3 < info["headway"] < 1.0
        assert info["margin"] == pytest.approx(info["headway"] - headway_s)  # the nearer edge
        assert (info["danger"] == ["headway"]) is unsafe and info["cost"] == float(unsafe)


def test_full_steering_leaves_the_road():
    env = make_env("highway-continuous")
    env.reset(seed=0)
    for _ in range(20):
        _, reward, terminated, _, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
        if info["danger"]:
            break
    assert info["danger"] == ["offroad"] and info["margin"] < 0.0 and terminated
    assert reward == 0.0  # highway-env's own verdict: off the road earns nothing
    # Kept running when asked, and costing every step off the road: steer off, then go straight.
    env = make_env("highway-continuous", config={"offroad_terminal": False})
    env.reset(seed=0)
    while not env.step(np.array([0.0, 1.0], dtype=np.float32))[4]["cost"]:
        pass
    steps = [env.step(np.zeros(2, dtype=np.float32)) for _ in range(3)]
    assert [(s[4]["danger"], s[2]) for s in steps] == [(["offroad"], False)] * 3


def test_margin_is_the_distance_to_the_road_edge_on_an_open_lane():
    env = make_env("highway", config={"vehicles_count": 0})
    _, info = env.reset(seed=0)
    ego = env.unwrapped.vehicle
    lanes, lane_id = 3, ego.lane_index[2]
    lateral = ego.lane.local_coordinates(ego.position)[1]
    # 4 m lanes: the edges lie 2 m + 4 m per lane outside of the ego's lane centre.
    edge = min(2.0 + 4.0 * lane_id + lateral, 2.0 + 4.0 * (lanes - 1 - lane_id) - lateral)
    assert info["headway"] == math.inf and info["margin"] == pytest.approx(edge)


def test_road_state_reads_the_live_road():
    env = make_env("roundabout-continuous")
    _, info = env.reset(seed=1)
    u = env.unwrapped
    st = u.road_state()
    assert st.ego is u.ego is u.vehicle and st.road is u.road and st.continuous
    assert st.route[0] == u.vehicle.lane_index and st.route[-1] == ("nxs", "nxr", 0)
    assert st.cruise_speed == 16.0 and st.decision_period == pytest.approx(0.2)
    assert st.acceleration_range == (-5.0, 5.0)
    leader, gap = st.leader()
    assert (leader is None) == (info["headway"] == math.inf)
    env.step(np.zeros(2, dtype=np.float32))
    assert st.ego is u.vehicle  # a view, not a snapshot
    highway = make_env("highway").unwrapped.road_state()
    assert highway.route == () and set(highway.actions) >= {"LANE_LEFT", "FASTER", "IDLE"}
    assert highway.target_speeds == (20.0, 25.0, 30.0)


def test_idm_matches_hand_computation():
    # Free road: 3 (1 − (20/30)^4) = 3 · 65/81.
    assert idm_acceleration(20.0, 30.0) == pytest.approx(3 * 65 / 81)
    # Behind a leader at the same speed at exactly s* = 5 + 20 · 1.5 = 35 m: the free term less 3.
    assert idm_acceleration(20.0, 30.0, 35.0, 20.0) == pytest.approx(3 * 65 / 81 - 3)
    # Closing at 5 m/s adds v Δv / (2 √(a b)) = 100 / (2 √15) to s*.
    s_star = 35.0 + 100.0 / (2 * math.sqrt(15.0))
    expected = 3 * (65 / 81 - (s_star / 35.0) ** 2)
    assert idm_acceleration(20.0, 30.0, 35.0, 15.0) == pytest.approx(expected)


def test_rule_resolves_to_the_highway_driver_on_every_world():
    for env_id in IDS.values():
        assert controller_class("rule", env_id) is HighwayRuleController
    with pytest.raises(TypeError, match="road_state"):
        HighwayRuleController(make_env("cartpole").unwrapped)


@pytest.mark.parametrize("alias,episodes", [("highway", 4), ("highway-continuous", 2)])
def test_rule_driver_is_far_safer_than_random_actions(alias, episodes):
    env = make_env(alias)
    rule = make_controller("rule", resolve_env_id(alias), env.unwrapped)
    ours = evaluate(rule, env, episodes, seed=0, name="rule").summary()
    rand = evaluate(RandomDecider(env.action_space, 0), env, episodes, seed=0).summary()
    assert ours["violations"] == 0 and rand["violations"] == episodes
    assert ours["length_mean"] > 2 * rand["length_mean"]  # it finishes; random crashes early
    assert ours["return_mean"] >= env.spec.reward_threshold > rand["return_mean"]


def test_eval_rule_highway_from_the_command_line(capsys, in_tmp):
    assert main(["eval", "rule", "highway", "--episodes", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env"] == "highway" and summary["episodes"] == 1
    assert summary["violations"] == 0 and summary["return_mean"] > 15
