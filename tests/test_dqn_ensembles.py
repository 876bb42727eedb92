"""DQN's ensemble explorations: Thompson sampling (bootstrapped DQN) and UCB over Q-heads."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from safedrl.agents.dqn import DQN, DQNConfig

OBS = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
ACTIONS = gym.spaces.Discrete(3)


def _fixed_heads(agent: DQN, values: np.ndarray) -> None:
    """Every head outputs the constant row values[k] whatever the observation."""
    with torch.no_grad():
        agent.q.heads.weight.zero_()
        agent.q.heads.bias.copy_(torch.tensor(values, dtype=torch.float32).ravel())


def test_ucb_takes_the_argmax_of_mean_plus_c_std_and_greedy_votes():
    agent = DQN(OBS, ACTIONS, DQNConfig(exploration="ucb", ensemble_size=4, ucb_c=1.0), seed=0)
    # action 0: mean 1.0, std 0; action 1: mean 0.9, std 0.5 (UCB 1.4); action 2: mean 0.95
    heads = np.array([[1.0, 1.4, 0.95], [1.0, 0.4, 0.95], [1.0, 1.4, 0.95], [1.0, 0.4, 0.95]])
    _fixed_heads(agent, heads)
    obs = np.zeros(4, dtype=np.float32)
    assert agent.act(obs, explore=True) == 1
    assert agent.act(obs, explore=False) == 0  # two heads vote 0, two vote 1: tie → higher mean
    agent_mean = DQN(OBS, ACTIONS, DQNConfig(exploration="ucb", ensemble_size=4,
                                              ensemble_eval="mean"), seed=0)
    _fixed_heads(agent_mean, heads)
    assert agent_mean.act(obs) == 0


def test_thompson_keeps_one_head_per_episode_and_env():
    agent = DQN(OBS, ACTIONS, DQNConfig(exploration="thompson", ensemble_size=6,
                                        learning_starts=10**6), seed=0)
    # Head k prefers action k mod 3, so the action names the head's class.
    heads = np.array([[1.0 if a == k % 3 else 0.0 for a in range(3)] for k in range(6)])
    _fixed_heads(agent, heads)
    obs = np.zeros(4, dtype=np.float32)
    seen = set()
    for _ in range(40):  # episodes of 5 steps in env 0
        first = agent.act(obs, explore=True, env=0)
        for t in range(5):
            assert agent.act(obs, explore=True, env=0) == first
            agent.observe(obs, first, 0.0, 0.0, obs, t == 4, False, env=0)
        seen.add(first)
    assert seen == {0, 1, 2}  # a new head each episode


def test_a_head_learns_only_from_its_bootstrap_sample():
    agent = DQN(OBS, ACTIONS, DQNConfig(exploration="thompson", ensemble_size=2,
                                        bootstrap_p=0.5, learning_starts=10**6, batch_size=16,
                                        gradient_steps=4), seed=0)
    rng = np.random.default_rng(0)
    for i in range(64):
        agent.observe(rng.normal(size=4).astype(np.float32), int(i % 3), 1.0, 0.0,
                      rng.normal(size=4).astype(np.float32), False, False)
    masks = agent.buffer.extra["mask"][:64]
    assert 0.3 < masks[:, 0].mean() < 0.7  # about bootstrap_p of the transitions
    masks[:, 1] = 0.0  # head 1 has no sample: its loss, and so its gradient, is zero
    before = agent.q.heads.weight.detach().clone()
    agent._update_round()
    after = agent.q.heads.weight.detach()
    assert not torch.equal(after[:3], before[:3])  # head 0's three action rows moved
    assert torch.equal(after[3:], before[3:])  # head 1's did not


@pytest.mark.parametrize("overrides, message", [
    ({"ensemble_size": 0}, "ensemble_size must be >= 1"),
    ({"bootstrap_p": 0.0}, "bootstrap_p must lie in"),
    ({"ucb_c": -1.0}, "ucb_c must be >= 0"),
])
def test_bad_ensemble_settings_are_refused(overrides, message):
    from safedrl.errors import UsageError

    with pytest.raises((ValueError, UsageError), match=message):
        DQNConfig(exploration="ucb", **overrides)


def test_thompson_and_ucb_explore_the_chain_that_epsilon_greedy_misses():
    # Osband et al.'s chain at N = 20 (tests/toy_envs.py), 4,500 steps (155 episodes), the
    # same DQN settings but the exploration. Measured on seeds 0-4: thompson reached the far end
    # in 114-127 episodes, epsilon-greedy in 0-5; on seeds 0-2 UCB at ucb_c = 4 in 128, 133,
    # 125 run alone and 131, 14, 140 inside the suite (at the default ucb_c = 1: 138, 0, 133):
    # UCB explores on most seeds, not all, so its median seed is asserted. Wide margins.
    from toy_envs import Chain, drive

    settings = {"learning_starts": 200, "train_freq": 16, "gradient_steps": 4,
                "target_update_interval": 64, "buffer_size": 50_000}
    reached = {}
    for exploration, extra in (("epsilon", {}), ("thompson", {}), ("ucb", {"ucb_c": 4.0})):
        counts = []
        for seed in range(3):
            env = Chain(20)
            agent = DQN(env.observation_space, env.action_space,
                        DQNConfig(exploration=exploration, **settings, **extra), seed=seed)
            drive(agent, env, 4500, seed)
            counts.append(env.reached_end)
        reached[exploration] = counts
    assert min(reached["thompson"]) >= 40
    assert sorted(reached["ucb"])[1] >= 40
    assert sum(reached["epsilon"]) <= 0.2 * sum(reached["thompson"])
