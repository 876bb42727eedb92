"""Residual agents (``residual=CONTROLLER``): the env runs the controller's action plus the
agent's, scaled and clipped; the agent learns the correction; every command deploys it."""

import gymnasium as gym
import numpy as np
import pytest
from toy_envs import Targets

from safedrl.agents.td3 import TD3
from safedrl.errors import UsageError
from safedrl.residual import ResidualAction
from safedrl.training import build_config


class _HalfTarget:
    """A biased controller for :class:`Targets`: half of each target (error |t|/2)."""

    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1

    def act(self, obs, explore=False):
        return 0.5 * np.asarray(obs, dtype=np.float64)


class _Recorder(gym.Wrapper):
    def step(self, action):
        self.last = np.array(action)
        return self.env.step(action)


def test_the_command_is_base_plus_scaled_action_clipped_and_the_base_is_reset():
    base = _HalfTarget()
    inner = _Recorder(Targets(3))
    env = ResidualAction(inner, base, scale=0.5)
    obs, _ = env.reset(seed=0)
    assert base.resets == 1
    env.step(np.array([0.2, -0.4, 1.0]))
    want = np.clip(0.5 * obs + 0.5 * np.array([0.2, -0.4, 1.0]), -1.0, 1.0)
    np.testing.assert_allclose(inner.last, want, rtol=0, atol=1e-6)
    obs, _ = env.reset()
    env.step(np.array([2.0, 2.0, -2.0]))  # past the action space: the command is cut to it
    np.testing.assert_allclose(inner.last, np.clip(0.5 * obs + [1.0, 1.0, -1.0], -1, 1),
                               atol=1e-6)
    assert inner.last.max() <= 1.0 and inner.last.min() >= -1.0
    assert base.resets == 2


def test_a_residual_needs_a_box_and_a_positive_scale():
    with pytest.raises(ValueError, match="Box action"):
        ResidualAction(gym.make("CartPole-v1"), _HalfTarget(), 0.5)
    with pytest.raises(ValueError, match="scale must be positive"):
        ResidualAction(Targets(3), _HalfTarget(), 0.0)
    with pytest.raises(UsageError, match="residual_scale must be positive"):
        build_config("td3", {"residual": "rule", "residual_scale": "-1"})
    with pytest.raises(UsageError, match="residual must be 'none' or a controller"):
        build_config("ppo", {"residual": " "})


def _residual_error(seed: int) -> float:
    """Mean |command − target| of the greedy residual TD3 over the half-target controller."""
    env = ResidualAction(Targets(3), _HalfTarget(), scale=1.0)
    config = build_config("td3", {"policy_blocks": "3", "topology": "32,32",
                                  "batch_size": "64", "learning_starts": "200"})
    agent = TD3(env.observation_space, env.action_space, config, seed=seed)
    obs, _ = env.reset(seed=1000 + seed)
    for _ in range(1500):
        action = agent.act(obs, explore=True)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        agent.observe(obs, action, reward, 0.0, next_obs, terminated, truncated)
        obs, _ = env.reset()
    errors = []
    for _ in range(200):
        obs, _ = env.reset()
        command = np.clip(0.5 * obs + agent.act(obs), -1.0, 1.0)
        errors.append(np.abs(command - env.unwrapped.targets).mean())
    return float(np.mean(errors))


def test_a_residual_agent_learns_what_its_controller_gets_wrong():
    # The controller alone is off by |t|/2, 0.25 on average. Measured on seeds 0-4 after
    # 1,500 one-step episodes: 0.022-0.048 on an AVX-512 machine, 0.015-0.073 with
    # ATEN_CPU_CAPABILITY=avx2 (the plain agent of test_vehicle_rewards is at 0.014-0.032 on
    # the same task, learning the whole action); 0.15 leaves room for other machines' paths.
    for seed in range(3):
        assert _residual_error(seed) < 0.15, seed


def test_training_evaluation_and_compare_deploy_the_residual(tmp_path):
    from safedrl.app import compare, prepare_run, train
    from safedrl.app.deciders import deployed_env, load_decider

    spec = prepare_run("td3", "swarm", 64, out=tmp_path / "run", progress=False,
                       tensorboard=False, eval_episodes=1,
                       overrides={"residual": "rule", "learning_starts": "32",
                                  "batch_size": "16", "topology": "16"})
    env = spec.make_env()
    try:
        assert isinstance(env, ResidualAction)
        assert type(env.base).__name__ == "SwarmRuleController"
    finally:
        env.close()
    train(spec)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    plain = gym.make("safedrl/Swarm-v0")
    decider, _ = load_decider(checkpoint, "swarm", plain)
    deployed = deployed_env(plain, decider, "swarm")
    try:
        assert isinstance(deployed, ResidualAction)
    finally:
        deployed.close()
    rows = compare("swarm", ["rule", checkpoint], episodes=1, seed=5,
                   out=tmp_path / "cmp", progress=False).rows
    assert rows[1]["residual"] == "rule" and not rows[0].get("residual")


def test_a_residual_with_zero_correction_flies_as_its_controller():
    from controllers.swarm_rule import SwarmRuleController
    from safedrl.app import prepare_run

    spec = prepare_run("ppo", "swarm", 64, overrides={"residual": "rule"}, progress=False)
    env, plain = spec.make_env(), gym.make("safedrl/Swarm-v0")
    rule = SwarmRuleController(plain.unwrapped)
    try:
        env.reset(seed=3)
        obs, _ = plain.reset(seed=3)
        rule.reset()
        for _ in range(60):
            _, r1, *_ = env.step(np.zeros(env.action_space.shape))
            obs, r2, *_ = plain.step(rule.act(obs))
            assert r1 == pytest.approx(r2, rel=1e-6, abs=1e-6)
    finally:
        env.close()
        plain.close()


@pytest.mark.parametrize("overrides, env, message", [
    ({"residual": "rule"}, "cartpole", "adds to a Box action"),
    ({"residual": "rule", "shield": "rule"}, "swarm", "residual and shield cannot be combined"),
    ({"residual": "drone-pid"}, "swarm", "drone-pid"),
])
def test_a_residual_that_cannot_run_is_one_line_before_the_run(tmp_path, overrides, env,
                                                                message):
    from safedrl.app import prepare_run

    agent = "safeguard" if "shield" in overrides else "ppo"
    with pytest.raises(UsageError, match=message):
        prepare_run(agent, env, 64, overrides=overrides, out=tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()
