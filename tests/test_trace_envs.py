"""TRACE from several envs: one segment per env (lane), each a trajectory of that env only."""

from __future__ import annotations

import csv

import gymnasium as gym
import numpy as np
import pytest
import torch

from safedrl.agents.trace import TRACE, TRACEConfig
from safedrl.app import prepare_run, train
from safedrl.metrics import WALL_COLUMNS

CARTPOLE = gym.make("CartPole-v1")


def _obs(lane: int, k: int) -> np.ndarray:
    """Lane ``lane``'s k-th observation: which lane and which step it is, readable back."""
    return np.array([lane, k, 0.0, 0.0], np.float32)


def _behaviour_log_prob(agent: TRACE, obs: np.ndarray, action: int) -> float:
    with torch.no_grad():
        logits = agent.policy.net(torch.as_tensor(obs)[None])
        return float(torch.log_softmax(logits, -1)[0, action])


def test_each_segment_is_one_lanes_consecutive_steps():
    # Segments of 4 with replay off; lane 1 joins two vector steps late, so the lanes' segments
    # fill at different vector steps. Lane 0 ends an episode at its step 1 and enters danger
    # at its step 2; lane 1 enters danger only at its step 3.
    cfg = TRACEConfig(n_steps=4, replay_ratio=0, cost_signal="indicator")
    agent = TRACE(CARTPOLE.observation_space, CARTPOLE.action_space, cfg, seed=0)
    agent.use_envs(2)
    assert TRACE.envs_problem(cfg, 2) is None and len(agent.lanes) == 2
    k = [0, 0]  # steps taken per lane
    log_mu: dict[int, list[float]] = {0: [], 1: []}
    for vector_step in range(8):
        lanes = [0, 1] if vector_step >= 2 else [0]
        actions = {}
        for i in lanes:  # act for every lane, then observe every lane, as the loop does
            obs = _obs(i, k[i])
            actions[i] = agent.act(obs, explore=True, env=i)
            log_mu[i].append(_behaviour_log_prob(agent, obs, actions[i]))
        for i in lanes:
            cost = float((i, k[i]) in ((0, 2), (0, 3), (1, 3)))
            terminated = (i, k[i]) == (0, 1)
            agent.observe(_obs(i, k[i]), actions[i], 1.0, cost, _obs(i, k[i] + 1), terminated,
                          False, env=i)
            k[i] += 1
    # Stored in the order they filled: lane 0's steps 0–3, lane 1's 0–3, then lane 0's 4–7.
    replay = agent.replay
    assert replay.size == 3 and agent.lanes[1].t == 2
    for index, (lane, start) in enumerate([(0, 0), (1, 0), (0, 4)]):
        steps = np.arange(start, start + 4)
        np.testing.assert_array_equal(replay.obs[index, :, 0], lane)
        np.testing.assert_array_equal(replay.obs[index, :, 1], steps)
        np.testing.assert_array_equal(replay.next_obs[index, :, 1], steps + 1)
        np.testing.assert_allclose(replay.log_mu[index], log_mu[lane][start:start + 4],
                                   atol=1e-6)
    # Lane 0's episode end is in its own segment only.
    np.testing.assert_array_equal(replay.ends[0], [0, 1, 0, 0])
    np.testing.assert_array_equal(replay.ends[1], 0)
    # Lane 0's first entry (step 2) marks lane 0 only: lane 1 is alive until its own entry.
    np.testing.assert_array_equal(replay.costs[0], [0, 0, 1, 0])
    np.testing.assert_array_equal(replay.alive[0], [1, 1, 1, 0])
    np.testing.assert_array_equal(replay.costs[1], [0, 0, 0, 1])
    np.testing.assert_array_equal(replay.alive[1], 1)
    # The measured rate pools every lane's finished episodes.
    agent.lanes[1].indicator(0.0, True)  # lane 1 ends its episode (it violated at step 3)
    agent.lanes[0].indicator(0.0, True)  # lane 0's second episode (violated at step 2)
    agent.lanes[1].indicator(0.0, True)  # lane 1's next, clean one
    assert agent._take_rate() == 2 / 4  # lane 0: 0, 1; lane 1: 1, 0
    assert agent._take_rate() is None


def test_a_shielded_step_keeps_the_acting_policys_log_probability():
    # Lockstep lanes: lane 0's observe fills its segment and updates the policy before lane
    # 1's observe, whose shielded action must still get μ of the policy that acted.
    env = gym.make("Pendulum-v1")
    agent = TRACE(env.observation_space, env.action_space,
                  TRACEConfig(n_steps=2, replay_ratio=0, lr=0.1), seed=0)
    agent.use_envs(2)
    obs = [np.array([1.0, 0.0, 0.5], np.float32), np.array([0.0, 1.0, -0.5], np.float32)]
    executed = np.array([1.5], np.float32)
    for step in range(2):
        actions = [agent.act(obs[i], explore=True, env=i) for i in range(2)]
        if step == 1:
            with torch.no_grad():
                d = agent.policy.dist(agent.policy.statistics(torch.as_tensor(obs[1])[None]))
                expected = float(d.log_prob(torch.as_tensor(executed)[None]).sum())
        agent.observe(obs[0], actions[0], 1.0, 0.0, obs[0], False, False, env=0)
        shielded = executed if step == 1 else actions[1]
        agent.observe(obs[1], shielded, 1.0, 0.0, obs[1], False, False, env=1)
    assert agent.updates == 2  # both lanes' segments were learned from
    with torch.no_grad():  # the update moved the policy: a recomputed μ would differ
        d = agent.policy.dist(agent.policy.statistics(torch.as_tensor(obs[1])[None]))
        assert float(d.log_prob(torch.as_tensor(executed)[None]).sum()) != pytest.approx(
            expected, abs=1e-4)
    assert float(agent.replay.log_mu[1, 1]) == pytest.approx(expected, abs=1e-6)


def _metrics_without_wall(path):
    with open(path) as fh:
        return [{k: v for k, v in row.items() if k not in WALL_COLUMNS}
                for row in csv.DictReader(fh)]


def test_a_two_env_run_finishes_and_repeats(tmp_path):
    runs = []
    for name in ("a", "b"):
        result = train(prepare_run("trace", "cartpole", 1000, envs=2, progress=False,
                                   tensorboard=False, out=tmp_path / name))
        assert result.status == "finished" and result.steps_done == 1000
        runs.append(_metrics_without_wall(tmp_path / name / "metrics.csv"))
    assert runs[0] and runs[0] == runs[1]
    for name in ("episodes.csv", "diagnostics.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
