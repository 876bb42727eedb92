"""Observation and reward normalisation (safedrl/normalization.py) in PPO, TRPO, Safeguard and
TRACE: the statistics against numpy, a checkpoint round trip, evaluation leaving them alone,
and a short cartpole run with them on."""

import csv
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from toy_envs import drive

from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.agents.safeguard import Safeguard, SafeguardConfig
from safedrl.agents.trace import TRACE, TRACEConfig
from safedrl.agents.trpo import TRPO, TRPOConfig
from safedrl.checkpoint import load_agent, save_checkpoint
from safedrl.config import apply_overrides, config_to_dict
from safedrl.errors import UsageError
from safedrl.evaluation import evaluate
from safedrl.normalization import Normalizer, RunningMeanStd
from safedrl.safety import CostWrapper
from safedrl.seeding import seed_everything

ON = {"normalize_obs": True, "normalize_reward": True}
AGENTS = [(PPO, PPOConfig(n_steps=64, batch_size=32, n_epochs=1, **ON)),
          (TRPO, TRPOConfig(n_steps=64, batch_size=32, n_critic_updates=1, **ON)),
          (Safeguard, SafeguardConfig(n_steps=64, batch_size=32, n_epochs=1, **ON)),
          (TRACE, TRACEConfig(n_steps=8, replay_start=16, lagrange_interval=32, **ON))]


def _cartpole() -> gym.Env:
    # Cost past |x| > 0.5: enough danger for the safe agents' multipliers to have work.
    return CostWrapper(gym.make("CartPole-v1"),
                       lambda obs, info: (["edge"] if abs(obs[0]) > 0.5 else [],
                                          0.5 - abs(float(obs[0]))))


def _statistics(agent) -> list[np.ndarray]:
    n = agent.normalizer
    return [n.obs_stats.mean.copy(), n.obs_stats.var.copy(), np.array(n.obs_stats.count),
            n.return_stats.mean.copy(), n.return_stats.var.copy(),
            np.array(n.return_stats.count)]


# --- the statistics -------------------------------------------------------------------------

def test_running_statistics_match_numpy_on_a_stream():
    rng = np.random.default_rng(0)
    stream = rng.normal([3.0, -200.0, 0.01], [1.0, 50.0, 1e-3], size=(1000, 3))
    stats = RunningMeanStd((3,))
    start = 0
    for size in [1, 1, 7, 100, 1, 390, 500]:  # batches of one (a step) and of many
        stats.update(stream[start:start + size])
        start += size
        seen = stream[:start]
        np.testing.assert_allclose(stats.mean, seen.mean(axis=0), rtol=1e-12, atol=0)
        np.testing.assert_allclose(stats.var, seen.var(axis=0), rtol=1e-9, atol=0)
        assert stats.count == start


def test_observations_are_normalised_and_clipped_per_feature():
    norm = Normalizer((2,), 0.99, True, False, clip_obs=3.0, clip_reward=10.0)
    first = norm.observation(np.array([1.0, 5.0]), update=True)
    np.testing.assert_array_equal(first, [0.0, 0.0])  # the only sample is its own mean
    for x in ([3.0, 5.0], [5.0, 5.0]):
        norm.observation(np.array(x), update=True)
    # Feature 0: mean 3, var 8/3; feature 1 never varies: var 0, so (x − 5)/1e-4, clipped.
    z = norm.observation(np.array([7.0, 5.5]))
    assert z.dtype == np.float32
    np.testing.assert_allclose(z, [4 / math.sqrt(8 / 3 + 1e-8), 3.0], rtol=1e-6)
    assert norm.obs_stats.count == 3  # without update=True nothing moved


def test_rewards_are_scaled_by_the_std_of_each_envs_discounted_return():
    gamma = 0.9
    norm = Normalizer((1,), gamma, False, True, clip_obs=10.0, clip_reward=100.0)
    norm.use_envs(2)
    steps = [(0, 1.0, False), (1, 2.0, False), (0, 3.0, True), (1, -1.0, False),
             (0, 0.5, False)]
    returns, seen, out = [0.0, 0.0], [], []
    for env, r, end in steps:
        returns[env] = gamma * returns[env] + r
        seen.append(returns[env])
        expected = r / math.sqrt(np.var(seen) + 1e-8) if len(seen) > 1 else None
        got = norm.reward(r, end, env)
        if expected is not None:
            assert got == pytest.approx(expected, rel=1e-6)
            out.append(got)
        if end:
            returns[env] = 0.0  # env 0's next episode starts its return afresh
    assert norm.return_stats.count == len(steps)
    assert norm.returns[0] == pytest.approx(0.5) and norm.returns[1] == pytest.approx(0.8)
    # The reward is divided, never shifted: the signs stay.
    assert np.sign(out).tolist() == [1.0, 1.0, -1.0, 1.0]


def test_switched_off_it_hands_everything_back_untouched():
    norm = Normalizer((3,), 0.99, False, False, 10.0, 10.0)
    obs = np.array([100.0, -3.0, 0.5], np.float32)
    assert norm.observation(obs, update=True) is obs and norm.reward(7.5, True) == 7.5
    assert norm.state_tensors() == {}


@pytest.mark.parametrize("key,value,message", [("clip_obs", "0", "clip_obs must be positive"),
                                               ("clip_reward", "-1", "clip_reward must be")])
def test_bad_clips_are_one_line_of_error(key, value, message):
    for cfg in (PPOConfig(), TRPOConfig(), SafeguardConfig(), TRACEConfig()):
        with pytest.raises(UsageError, match=message):
            apply_overrides(cfg, {key: value})


# --- the agents -----------------------------------------------------------------------------

@pytest.mark.parametrize("cls,cfg", AGENTS, ids=[c.name for c, _ in AGENTS])
def test_a_checkpoint_round_trip_restores_them_and_evaluation_does_not_move_them(
        tmp_path, cls, cfg):
    env = _cartpole()
    seed_everything(0)
    agent = cls(env.observation_space, env.action_space, cfg, seed=0)
    drive(agent, env, 300, seed=0)
    trained = _statistics(agent)
    assert trained[2] == 300 and trained[5] == 300  # every training step, once
    save_checkpoint(tmp_path / "c.pt", agent=cls.name, env="CartPole-v1",
                    config=config_to_dict(cfg),
                    state=agent.state_dict(), steps=300)
    twin, _ = load_agent(tmp_path / "c.pt", env.observation_space, env.action_space, cls.name)
    for a, b in zip(_statistics(twin), trained, strict=True):
        np.testing.assert_array_equal(a, b)
    probes = [env.observation_space.sample() * 0.2 for _ in range(20)]
    assert [int(twin.act(p)) for p in probes] == [int(agent.act(p)) for p in probes]

    evaluate(agent, _cartpole(), 3, seed=5)  # greedy: reads the statistics, never moves them
    for a, b in zip(_statistics(agent), trained, strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_networks_see_normalised_observations():
    env = _cartpole()
    agent = PPO(env.observation_space, env.action_space, AGENTS[0][1], seed=0)
    drive(agent, env, 10, seed=0)
    obs = np.array([0.3, -0.2, 0.05, 0.4], np.float32)
    with torch.no_grad():
        expected = agent.net.value(torch.as_tensor(agent.normalizer.normalize(obs))[None])
    np.testing.assert_allclose(agent.values(obs), expected[0].numpy(), rtol=1e-6)
    # PPO's rollout holds what the networks saw; TRACE's replay keeps the raw observation.
    assert np.abs(agent.buffer.obs[:10]).max() <= agent.config.clip_obs
    trace = TRACE(env.observation_space, env.action_space, AGENTS[3][1], seed=0)
    drive(trace, env, 5, seed=0)
    raw = trace.segment.obs[0, :5]
    first, *_ = trace.segment.batch(np.array([0]), trace.device, trace.normalizer)
    np.testing.assert_allclose(first[0, :5].numpy(), trace.normalizer.normalize(raw), rtol=1e-6)


def test_a_short_cartpole_run_with_them_on_trains(tmp_path):
    from safedrl.app import prepare_run, train

    overrides = {**ON, "n_steps": 256, "batch_size": 64, "n_epochs": 2}
    spec = prepare_run("safeguard", "cartpole", 1024, out=tmp_path / "run", envs=2,
                       overrides=overrides, eval_every=512, eval_episodes=2, progress=False,
                       tensorboard=False)
    run = train(spec)
    assert run.status == "finished" and run.steps_done == 1024
    assert len(run.agent.normalizer.returns) == 2  # a discounted return per env
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(rows) == 2 and all(math.isfinite(float(r["return_mean"])) for r in rows)
    stats = _statistics(run.agent)
    assert stats[2] == 1024 and all(np.isfinite(s).all() for s in stats)
    assert float(stats[1].min()) > 0.0  # every feature varied
    agent, _ = load_agent(tmp_path / "run" / "checkpoint.pt", run.agent.observation_space,
                          run.agent.action_space, "safeguard")
    for a, b in zip(_statistics(agent), stats, strict=True):
        np.testing.assert_array_equal(a, b)
