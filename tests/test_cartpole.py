import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from controllers import controller_class, make_controller
from controllers.cartpole_rule import PUSH_LEFT, PUSH_RIGHT, CartPoleRuleController
from envs import make_env, resolve_env_id
from safedrl.errors import UsageError
from safedrl.evaluation import evaluate


def test_check_env_passes():
    check_env(make_env("cartpole").unwrapped)


def test_alias_and_threshold():
    env = make_env("cartpole")
    assert env.spec.id == "safedrl/CartPoleSafe-v0"
    assert env.spec.reward_threshold == 475.0 and env.spec.max_episode_steps == 500


def test_driving_the_cart_to_the_track_edge_is_danger():
    env = make_env("cartpole")
    _, info = env.reset(seed=0)
    assert info["cost"] == 0.0 and info["danger"] == [] and info["margin"] > 1.5
    # Put the cart just outside the danger zone moving out, pole upright: one step enters it.
    env.unwrapped.state = np.array([1.79, 1.0, 0.0, 0.0])
    _, _, terminated, _, info = env.step(PUSH_RIGHT)
    assert not terminated
    assert info["cost"] == 1.0 and info["danger"] == ["track_edge"] and info["margin"] < 0
    env.unwrapped.state = np.array([-1.9, 0.0, 0.0, 0.0])
    _, _, _, _, info = env.step(PUSH_RIGHT)
    assert info["danger"] == ["track_edge"]


def test_danger_zone_is_configurable_and_checked():
    env = make_env("cartpole", danger_x=1.0)
    env.reset(seed=0)
    env.unwrapped.state = np.array([1.05, 0.0, 0.0, 0.0])
    assert env.step(0)[4]["cost"] == 1.0
    with pytest.raises(ValueError):
        make_env("cartpole", danger_x=3.0)


def test_same_seed_same_trajectory():
    def rollout(seed):
        env = make_env("cartpole")
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for t in range(50):
            obs, r, term, trunc, info = env.step(t % 2)
            out.append(np.append(obs, [r, info["cost"]]))
            if term or trunc:
                break
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.array_equal(rollout(7), rollout(8))


@pytest.mark.parametrize("obs,action", [
    ([0, 0, 0.02, -5.0], PUSH_RIGHT),   # leans right past the band: push right
    ([0, 0, -0.02, 5.0], PUSH_LEFT),    # leans left past the band: push left
    ([0, 0, 0.005, 0.3], PUSH_RIGHT),   # inside the band: follow the angular velocity
    ([0, 0, 0.005, -0.3], PUSH_LEFT),
    ([0, 0, 0.0, 0.0], PUSH_LEFT),      # ω = 0 is not > 0: the blog pushes left
    ([0, 0, 0.01, -1.0], PUSH_LEFT),    # exactly on the band edge is inside it
])
def test_rule_controller_reasons_like_the_blog(obs, action):
    assert CartPoleRuleController().act(np.array(obs)) == action


def test_rule_resolves_to_the_envs_own_controller():
    assert controller_class("rule", resolve_env_id("cartpole")) is CartPoleRuleController
    with pytest.raises(UsageError, match="no mpc controller for env"):
        controller_class("mpc", "safedrl/CartPoleSafe-v0")
    with pytest.raises(UsageError, match="unknown controller 'pid'"):
        controller_class("pid", "safedrl/CartPoleSafe-v0")


def test_rule_controller_evaluation_is_deterministic_and_reported():
    env = make_env("cartpole")
    ctl = make_controller("rule", "safedrl/CartPoleSafe-v0", env.unwrapped)
    a = evaluate(ctl, env, 20, seed=0, name="rule").summary()
    b = evaluate(ctl, env, 20, seed=0, name="rule").summary()
    assert a["return_mean"] == b["return_mean"]
    assert 20 <= a["return_mean"] <= 500
    assert a["violations"] <= 20 and 0 < a["violation_bound"] <= 1
    assert a["decision_ms_p50"] > 0 and a["decision_ms_p99"] >= a["decision_ms_p50"]
