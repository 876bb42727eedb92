"""Agent mechanics that the learning tests do not pin down."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from safedrl.agents.dqn import DQN, DQNConfig
from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.app import prepare_run, train
from safedrl.config import apply_overrides
from safedrl.networks import mlp, polyak_update


def test_mlp_follows_the_topology():
    net = mlp(4, 2, (256, 256, 128), "tanh")
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 256), (256, 256),
                                                                   (256, 128), (128, 2)]
    assert sum(isinstance(m, torch.nn.Tanh) for m in net) == 3
    with pytest.raises(ValueError, match="unknown activation"):
        mlp(4, 2, (8,), "swish2")


def test_polyak_update_rate():
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    before = a.weight.detach().clone()
    polyak_update(a, b, 0.25)
    torch.testing.assert_close(a.weight, 0.75 * before + 0.25 * b.weight)
    polyak_update(a, b, 1.0)
    torch.testing.assert_close(a.weight, b.weight)


def test_double_q_target_uses_the_online_argmax():
    env = gym.make("CartPole-v1")
    agent = DQN(env.observation_space, env.action_space, DQNConfig(gamma=0.5))
    next_obs = torch.zeros(1, 4)
    with torch.no_grad():
        for net, values in ((agent.q, [1.0, 3.0]), (agent.q_target, [10.0, 2.0])):
            last = net[-1]
            last.weight.zero_()
            last.bias.copy_(torch.tensor(values))
    y = agent.td_targets(torch.tensor([1.0]), next_obs, torch.tensor([0.0]))
    assert float(y) == pytest.approx(1.0 + 0.5 * 2.0)  # online picks a=1, target values it 2
    vanilla = DQN(env.observation_space, env.action_space, DQNConfig(gamma=0.5, double_q=False))
    vanilla.q_target.load_state_dict(agent.q_target.state_dict())
    assert float(vanilla.td_targets(torch.tensor([1.0]), next_obs, torch.tensor([0.0]))) == 6.0
    assert float(agent.td_targets(torch.tensor([1.0]), next_obs, torch.tensor([1.0]))) == 1.0


def test_epsilon_schedules():
    env = gym.make("CartPole-v1")
    linear = DQN(env.observation_space, env.action_space,
                 DQNConfig(epsilon_decay_steps=100, epsilon_end=0.1, learning_starts=10**6))
    exp = DQN(env.observation_space, env.action_space,
              apply_overrides(DQNConfig(), {"epsilon_decay_rate": 0.5, "epsilon_end": 0.01,
                                            "learning_starts": 10**6}))
    obs = np.zeros(4, dtype=np.float32)
    for _ in range(50):
        for agent in (linear, exp):
            agent.observe(obs, 0, 1.0, 0.0, obs, False, False)
    assert linear.epsilon == pytest.approx(1.0 - 0.5 * 0.9)
    assert exp.epsilon == 0.01


def test_boltzmann_exploration_samples_by_softmax():
    env = gym.make("CartPole-v1")
    agent = DQN(env.observation_space, env.action_space,
                DQNConfig(exploration="boltzmann", temperature_start=1.0), seed=0)
    with torch.no_grad():
        agent.q[-1].weight.zero_()
        agent.q[-1].bias.copy_(torch.tensor([0.0, np.log(3.0)]))  # softmax → (0.25, 0.75)
    picks = [agent.act(np.zeros(4), explore=True) for _ in range(4000)]
    assert np.mean(picks) == pytest.approx(0.75, abs=0.03)
    assert agent.act(np.zeros(4)) == 1  # greedy without exploration


def test_ppo_with_box_actions_keeps_actions_in_bounds_and_learns_its_std(tmp_path):
    spec = prepare_run("ppo", "Pendulum-v1", 1024, seed=0,
                       overrides={"n_steps": "256", "batch_size": "64", "n_epochs": "2"},
                       out=tmp_path / "run", eval_every=512, eval_episodes=1, progress=False,
                       tensorboard=False)
    result = train(spec)
    agent = result.agent
    assert isinstance(agent, PPO) and not agent.net.discrete
    rng = np.random.default_rng(0)
    for _ in range(100):
        a = agent.act(rng.normal(size=3).astype(np.float32) * 5, explore=True)
        assert a.shape == (1,) and -2.0 <= a[0] <= 2.0
    assert agent.updates == 4
    assert not torch.equal(agent.net.log_std.detach(), torch.zeros(1))


def test_ppo_rejects_what_it_cannot_drive():
    space = gym.spaces.MultiBinary(3)
    assert "Discrete or Box" in PPO.unsupported(gym.spaces.Box(-1, 1, (2,)), space)
    assert "discrete action space" in DQN.unsupported(gym.spaces.Box(-1, 1, (2,)),
                                                      gym.spaces.Box(-1, 1, (1,)))
    with pytest.raises(ValueError):
        PPOConfig(batch_size=5000)
