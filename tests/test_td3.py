"""TD3: its target and noise against hand computations, its update schedule, its errors, its
checkpoints, and that it learns Pendulum."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from envs import make_env
from safedrl.agents import AGENTS
from safedrl.agents.td3 import TD3, TD3Config, smoothed_target_action, td3_target
from safedrl.app import prepare_run, train
from safedrl.checkpoint import load_agent
from safedrl.cli import main
from safedrl.config import apply_overrides
from safedrl.errors import UsageError

OBS = gym.spaces.Box(-10.0, 10.0, (3,), dtype=np.float32)
ACT = gym.spaces.Box(np.array([0.0, -2.0], dtype=np.float32),
                     np.array([1.0, 6.0], dtype=np.float32))  # asymmetric on purpose


def tiny(**overrides) -> TD3Config:
    """A small network and an early start, so a handful of steps reaches the updates."""
    return TD3Config(**{"topology": (16,), "batch_size": 8, "learning_starts": 8, **overrides})


def feed(agent: TD3, n: int, rng: np.random.Generator, cost: float = 0.0) -> list[dict]:
    logs = []
    for _ in range(n):
        obs = rng.normal(size=3).astype(np.float32)
        action = agent.act(obs, explore=True)
        logs.append(agent.observe(obs, action, float(rng.normal()), cost,
                                  rng.normal(size=3).astype(np.float32), False, False))
    return logs


def params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_clipped_double_q_target_by_hand():
    reward = torch.tensor([1.0, 2.0, 3.0, -1.0])
    # step 0 ordinary, step 1 terminated, step 2 truncated (stored as not terminated, so it
    # bootstraps), step 3 where Q2 is the smaller critic
    terminated = torch.tensor([0.0, 1.0, 0.0, 0.0])
    next_q1 = torch.tensor([5.0, 5.0, -2.0, 10.0])
    next_q2 = torch.tensor([4.0, 7.0, -1.0, 8.0])
    y = td3_target(reward, terminated, next_q1, next_q2, gamma=0.9)
    expected = torch.tensor([1.0 + 0.9 * 4.0, 2.0, 3.0 + 0.9 * -2.0, -1.0 + 0.9 * 8.0])
    torch.testing.assert_close(y, expected)


def test_truncation_is_stored_as_not_terminal():
    agent = TD3(OBS, ACT, tiny(learning_starts=100))
    obs = np.zeros(3, dtype=np.float32)
    action = agent.act(obs, explore=True)
    agent.observe(obs, action, 0.0, 0.0, obs, False, True)  # time limit
    agent.observe(obs, action, 0.0, 0.0, obs, True, False)  # real end
    assert agent.buffer.terminated[:2].tolist() == [0.0, 1.0]


def test_smoothing_noise_is_clipped():
    a = torch.tensor([[0.0, 0.9, -0.2, 0.3]])
    noise = torch.tensor([[3.0, 0.3, -3.0, 0.1]])
    out = smoothed_target_action(a, noise, noise_clip=0.5)
    torch.testing.assert_close(out, torch.tensor([[0.5, 1.0, -0.7, 0.4]]))

    # The agent's own draws: with σ̃ = 1 the clip at 0.5 binds often; never beyond it.
    agent = TD3(OBS, ACT, tiny(target_noise=1.0, target_noise_clip=0.5), seed=3)
    with torch.no_grad():
        agent.actor_target[-2].weight.zero_()
        agent.actor_target[-2].bias.zero_()  # π'(s') = tanh(0) = 0, so ã is the clipped noise
    next_obs = torch.randn(8, 3)
    draws = torch.cat([agent.target_action(next_obs) for _ in range(200)]).flatten()
    assert draws.abs().max() == pytest.approx(0.5)
    assert (draws.abs() == 0.5).float().mean() > 0.5  # P(|N(0, 1)| > 0.5) ≈ 0.62
    default = TD3(OBS, ACT, tiny(), seed=3)
    with torch.no_grad():
        default.actor_target[-2].weight.zero_()
        default.actor_target[-2].bias.zero_()
    draws = torch.cat([default.target_action(next_obs) for _ in range(200)]).flatten()
    assert draws.abs().max() <= 0.5
    assert float(draws.std()) == pytest.approx(0.2, rel=0.05)  # σ̃ = 0.2; a 2.5σ clip is mild


def test_actor_and_targets_move_only_every_second_critic_update():
    agent = TD3(OBS, ACT, tiny(), seed=0)
    rng = np.random.default_rng(0)
    assert all(log == {} for log in feed(agent, 7, rng))  # before learning_starts
    critic0, actor0 = params(agent.critic), params(agent.actor)
    critic_t0, actor_t0 = params(agent.critic_target), params(agent.actor_target)

    logs = feed(agent, 1, rng)[0]  # critic update 1
    assert agent.updates == 1 and agent.actor_updates == 0
    assert not same(params(agent.critic), critic0)
    assert same(params(agent.actor), actor0)
    assert same(params(agent.critic_target), critic_t0)
    assert same(params(agent.actor_target), actor_t0)
    assert "actor_loss" not in logs and {"critic_loss", "q_mean", "batch_cost"} <= set(logs)

    logs = feed(agent, 1, rng)[0]  # critic update 2: the delayed actor and target step
    assert agent.updates == 2 and agent.actor_updates == 1
    assert not same(params(agent.actor), actor0)
    assert not same(params(agent.critic_target), critic_t0)
    assert not same(params(agent.actor_target), actor_t0)
    assert "actor_loss" in logs

    feed(agent, 8, rng)
    assert agent.updates == 10 and agent.actor_updates == 5

    rounds = TD3(OBS, ACT, tiny(train_freq=4, gradient_steps=3, policy_delay=3), seed=0)
    feed(rounds, 16, rng)  # rounds at steps 8, 12, 16: 9 critic updates, 3 actor updates
    assert rounds.updates == 9 and rounds.actor_updates == 3


def test_targets_follow_by_polyak_at_tau():
    tau = 0.25
    agent = TD3(OBS, ACT, tiny(tau=tau), seed=1)
    rng = np.random.default_rng(1)
    feed(agent, 8, rng)  # critic update 1: targets still the initial copies
    critic_t, actor_t = params(agent.critic_target), params(agent.actor_target)
    feed(agent, 1, rng)  # update 2 moves the targets once, after the critic and actor steps
    for old, new, online in zip(critic_t, params(agent.critic_target), agent.critic.parameters(),
                                strict=True):
        torch.testing.assert_close(new, (1 - tau) * old + tau * online.detach())
    for old, new, online in zip(actor_t, params(agent.actor_target), agent.actor.parameters(),
                                strict=True):
        torch.testing.assert_close(new, (1 - tau) * old + tau * online.detach())


def test_actions_are_scaled_to_the_box_and_explore_around_the_actor():
    agent = TD3(OBS, ACT, tiny(learning_starts=0), seed=0)
    obs = np.array([0.5, -1.0, 2.0], dtype=np.float32)
    with torch.no_grad():
        unit = agent.actor(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
    greedy = agent.act(obs)
    np.testing.assert_allclose(greedy, [0.5 + 0.5 * unit[0], 2.0 + 4.0 * unit[1]], rtol=1e-6)
    np.testing.assert_allclose(agent.to_unit(greedy), unit, atol=1e-6)
    explored = np.array([agent.to_unit(agent.act(obs, explore=True)) for _ in range(4000)])
    assert np.all(explored >= -1.0) and np.all(explored <= 1.0)
    inside = np.abs(explored - unit) < 0.3  # away from the tanh bounds' clip
    np.testing.assert_allclose(explored.mean(axis=0), unit, atol=0.01)
    assert np.std((explored - unit)[inside[:, 0], 0]) == pytest.approx(0.1, rel=0.1)

    warm = TD3(OBS, ACT, tiny(learning_starts=1000), seed=0)
    random = np.array([warm.act(obs, explore=True) for _ in range(2000)])
    assert np.all(random >= ACT.low) and np.all(random <= ACT.high)
    np.testing.assert_allclose(random.mean(axis=0), [0.5, 2.0], atol=0.15)  # uniform


def test_batch_cost_is_the_mean_cost_of_the_sampled_batch():
    agent = TD3(OBS, ACT, tiny(), seed=0)
    logs = feed(agent, 8, np.random.default_rng(0), cost=1.0)
    assert logs[-1]["batch_cost"] == 1.0
    assert agent.buffer.costs[:8].tolist() == [1.0] * 8


def test_config_checks():
    with pytest.raises(ValueError, match="policy_delay"):
        TD3Config(policy_delay=0)
    with pytest.raises(ValueError, match="buffer_size"):
        TD3Config(buffer_size=10, batch_size=256)
    with pytest.raises(UsageError, match="target_noise"):
        apply_overrides(TD3Config(), {"target_noise": "-0.1"})
    cfg = TD3Config()  # the report's best setting
    assert (cfg.topology, cfg.lr, cfg.tau, cfg.policy_delay) == ((256, 256, 128), 3e-4, 0.01, 2)
    assert (cfg.target_noise, cfg.target_noise_clip, cfg.exploration_noise) == (0.2, 0.5, 0.1)


def test_td3_refuses_discrete_and_unbounded_actions():
    assert AGENTS["td3"] is TD3
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="continuous"):
        TD3(env.observation_space, env.action_space)
    assert "finite action bounds" in TD3.unsupported(OBS, gym.spaces.Box(-np.inf, np.inf, (2,)))
    assert TD3.unsupported(OBS, ACT) is None


def test_cli_refuses_td3_on_cartpole_in_one_line(capsys, in_tmp):
    code = main(["train", "td3", "cartpole", "--steps", "100"])
    _, err = capsys.readouterr()
    assert code == 2
    assert err.count("\n") == 1 and "td3 needs a continuous" in err and "Traceback" not in err
    assert not (in_tmp / "runs").exists()  # checked before the run folder is made


def test_checkpoint_round_trip(tmp_path):
    spec = prepare_run("td3", "Pendulum-v1", 300, seed=0,
                       overrides={"topology": "32,32", "learning_starts": "100",
                                  "batch_size": "32"},
                       out=tmp_path / "run", eval_every=300, eval_episodes=1, progress=False,
                       tensorboard=False)
    agent = train(spec).agent
    env = make_env("Pendulum-v1")
    loaded, payload = load_agent(tmp_path / "run" / "checkpoint.pt", env.observation_space,
                                 env.action_space, "td3")
    assert payload["steps"] == 300 and loaded.config == agent.config
    assert (loaded.steps, loaded.updates, loaded.actor_updates) == (300, 201, 100)
    for name, module in agent.modules().items():
        for key, value in module.state_dict().items():
            torch.testing.assert_close(loaded.modules()[name].state_dict()[key], value)
    for name, opt in agent.optimizers().items():
        saved = opt.state_dict()["state"]
        restored = loaded.optimizers()[name].state_dict()["state"]
        for i in saved:
            torch.testing.assert_close(restored[i]["exp_avg"], saved[i]["exp_avg"])
    rng = np.random.default_rng(0)
    for _ in range(10):
        obs = rng.normal(size=3).astype(np.float32)
        np.testing.assert_array_equal(loaded.act(obs), agent.act(obs))


def test_td3_learns_pendulum(tmp_path):
    # The report's lr 3e-4 and tau 0.01 and every other default, but layers 64-64 instead of
    # 256-256-128: a sixteenth of the compute per update, so 10,000 steps (one update each)
    # fit in about half a minute on one core. Random play scores about -1,200; seeds 0–2
    # ended at -145 to -151 under two kernel paths (benchmarks/learning_spread.py), so one
    # seed against -400 has a wide margin on any machine.
    steps = 10_000
    spec = prepare_run("td3", "Pendulum-v1", steps, seed=0, overrides={"topology": "64,64"},
                       out=tmp_path / "run", eval_every=2_500, eval_episodes=10,
                       progress=False, tensorboard=False)
    result = train(spec)
    returns = [m["return_mean"] for m in result.metrics]
    assert returns[-1] > -400, f"TD3 did not learn Pendulum: eval returns {returns}"
