"""TD3 with ``vehicle_rewards=true``: per-vehicle critics, shared like the policy, learning
from each vehicle's own reward (independent learners with parameter sharing)."""

import numpy as np
import pytest
import torch
from toy_envs import Targets

from safedrl.agents.td3 import TD3, TwinCritic
from safedrl.errors import UsageError
from safedrl.training import build_config


def test_a_per_vehicle_critic_values_each_vehicle_from_its_own_slices():
    torch.manual_seed(0)
    critic = TwinCritic(90, 12, (16,), "relu", blocks=3)
    obs, act = torch.randn(5, 90), torch.randn(5, 12)
    q1, q2 = critic(obs, act)
    assert q1.shape == q2.shape == (5, 3)
    for b in range(3):  # column b is the one network on vehicle b's observation and action
        x = torch.cat((obs[:, 30 * b:30 * b + 30], act[:, 4 * b:4 * b + 4]), dim=1)
        torch.testing.assert_close(q1[:, b], critic.q1(x).squeeze(1))
    # Swapping two vehicles swaps their values; the others' do not move.
    swap_obs = torch.cat((obs[:, 30:60], obs[:, :30], obs[:, 60:]), dim=1)
    swap_act = torch.cat((act[:, 4:8], act[:, :4], act[:, 8:]), dim=1)
    torch.testing.assert_close(critic.q1_value(swap_obs, swap_act), q1[:, [1, 0, 2]])


def _train_on_targets(seed: int, shift: int = 0) -> float:
    """Mean |a_i − t_i| of the greedy policy after training on :class:`Targets`; ``shift``
    hands each vehicle another's reward (a broken credit assignment)."""
    env = Targets(3)
    config = build_config("td3", {"policy_blocks": "3", "vehicle_rewards": "true",
                                  "topology": "32,32", "batch_size": "64",
                                  "learning_starts": "200"})
    agent = TD3(env.observation_space, env.action_space, config, seed=seed)
    # Not the agent's seed: the env's generator would then draw the targets the agent's
    # draws as its first random actions, every one of them exact.
    obs, _ = env.reset(seed=1000 + seed)
    for _ in range(1500):
        action = agent.act(obs, explore=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        agent.observe(obs, action, reward, 0.0, next_obs, terminated, truncated,
                      vehicle_rewards=np.roll(info["vehicle_rewards"], shift))
        obs, _ = env.reset()
    errors = []
    for _ in range(200):
        obs, _ = env.reset()
        errors.append(np.abs(agent.act(obs) - env.targets).mean())
    return float(np.mean(errors))


def test_each_vehicle_learns_its_own_target_from_its_own_reward():
    # Measured on seeds 0-4: 0.014-0.032 when each vehicle gets its own reward; 0.40-0.59 (a
    # uniform action scores 0.67) when each gets its neighbour's, which its action cannot move.
    for seed in range(3):
        assert _train_on_targets(seed) < 0.15, seed
    assert _train_on_targets(0, shift=1) > 0.3


def test_vehicle_rewards_need_blocks_and_an_env_that_gives_them(tmp_path):
    from safedrl.app import prepare_run

    with pytest.raises(UsageError, match="needs policy_blocks > 1"):
        build_config("td3", {"vehicle_rewards": "true"})
    with pytest.raises(UsageError, match="gives 'vehicle_rewards'.*gives none"):
        prepare_run("td3", "drone", 100, overrides={"vehicle_rewards": "true",
                                                    "policy_blocks": "2"},
                    out=tmp_path / "drone")


def test_the_training_loop_hands_the_swarms_vehicle_rewards_to_td3(tmp_path, monkeypatch):
    from safedrl.app import prepare_run, train

    seen = []
    observe = TD3.observe

    def spy(self, *args, **kwargs):
        seen.append((args[2], kwargs["vehicle_rewards"]))
        return observe(self, *args, **kwargs)

    monkeypatch.setattr(TD3, "observe", spy)
    spec = prepare_run("td3", "swarm", 60, envs=2, out=tmp_path / "run", eval_episodes=1,
                       overrides={"policy_blocks": "3", "vehicle_rewards": "true",
                                  "topology": "16", "batch_size": "8",
                                  "learning_starts": "20"})
    train(spec)
    assert len(seen) == 60
    for reward, shares in seen:
        assert np.shape(shares) == (3,) and float(np.sum(shares)) == pytest.approx(reward)
