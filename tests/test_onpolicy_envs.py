"""PPO, TRPO and Safeguard trained from several envs: one lane of the rollout per env.

The rollout's numbers are checked against GAE computed lane by lane (nothing flows from one
env's steps into another's); no test depends on the learned policy.
"""

from __future__ import annotations

import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.agents.safeguard import Safeguard, SafeguardConfig
from safedrl.agents.trpo import TRPO, TRPOConfig
from safedrl.app import prepare_run, train
from safedrl.errors import UsageError

OBS = gym.spaces.Box(-10.0, 10.0, (2,), np.float32)
ACT = gym.spaces.Discrete(2)
GAMMA, LAM = 0.9, 0.8


def _step(reward: float, cost: float = 0.0, end: str = "") -> dict:
    """One env step of a hand-made sequence: end is "", "terminated" or "truncated"."""
    return {"reward": reward, "cost": cost, "terminated": end == "terminated",
            "truncated": end == "truncated"}


# Two envs' sequences of four steps each: lane 0 ends an episode (terminated) inside its lane,
# lane 1 is truncated inside its lane; both lanes end mid-episode.
LANES = [
    [_step(1.0), _step(1.0, 1.0, "terminated"), _step(0.5), _step(2.0, 1.0)],
    [_step(2.0, 1.0), _step(0.0, 0.0, "truncated"), _step(1.0), _step(-1.0)],
]


def _obs(lane: int, t: int) -> np.ndarray:
    return np.array([0.3 * lane - 0.2, 0.25 * t - 0.4], np.float32)


def _final_obs(lane: int, t: int) -> np.ndarray:
    """The real final observation where an episode ended at step t (not the reset one)."""
    return np.array([1.5 + lane, -1.0 - 0.1 * t], np.float32)


def _capture_updates(agent: PPO) -> list[dict[str, np.ndarray]]:
    """Replace the agent's update by a record of its targets (the rollout as it stands)."""
    seen: list[dict[str, np.ndarray]] = []

    def update() -> dict[str, float]:
        seen.append({k: v.copy() for k, v in agent.targets().items()})
        return {"updated": 1.0}

    agent.update = update  # type: ignore[method-assign]
    return seen


def _feed(agent: PPO, lanes: list[list[dict]], first: int = 0) -> list[tuple[int, int]]:
    """Drive the agent as the training loop does: every vector step act for each env, then
    observe for each in the same order. The observations are those of lanes ``first``,
    ``first + 1`` … Returns the (step, env) of every observe that updated."""
    updated = []
    for t in range(len(lanes[0])):
        actions = [agent.act(_obs(first + i, t), explore=True, env=i)
                   for i in range(len(lanes))]
        for i, lane in enumerate(lanes):
            s, k = lane[t], first + i
            ended = s["terminated"] or s["truncated"]
            next_obs = _final_obs(k, t) if ended else _obs(k, t + 1)
            logs = agent.observe(_obs(k, t), actions[i], s["reward"], s["cost"], next_obs,
                                 s["terminated"], s["truncated"], env=i)
            if logs:
                updated.append((t, i))
    return updated


def _reference_gae(agent: PPO, lane: int, steps: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Single-env GAE of one env's own sequence, written out from the definitions: V(s') is 0
    after a termination, the critic's value of the final observation after a truncation or at
    the sequence's end, else the next step's value."""
    values = np.array([agent.values(_obs(lane, t)) for t in range(len(steps))], np.float64)
    out = []
    for head, key in ((0, "reward"), (1, "cost")):
        adv = np.zeros(len(steps))
        running = 0.0
        for t in range(len(steps) - 1, -1, -1):
            s = steps[t]
            last = t == len(steps) - 1
            if s["terminated"]:
                nv = 0.0
            elif s["truncated"] or last:
                nv = agent.values(_final_obs(lane, t) if s["truncated"] else _obs(lane, t + 1))[head]
            else:
                nv = values[t + 1, head]
            end = s["terminated"] or s["truncated"]
            running = (s[key] + GAMMA * nv - values[t, head]
                       + GAMMA * LAM * (0.0 if end else 1.0) * running)
            adv[t] = running
        out.append(adv)
    return out[0], out[1]


def _ppo(n_steps: int, **kw) -> PPO:
    return PPO(OBS, ACT, PPOConfig(n_steps=n_steps, batch_size=2, gamma=GAMMA, gae_lambda=LAM,
                                   **kw), seed=0)


def test_one_env_rollout_is_todays_single_env_gae():
    steps = LANES[0] + LANES[1]  # one env's sequence of eight steps
    default, one = _ppo(8), _ppo(8)
    one.load_state_dict(default.state_dict())
    one.use_envs(1)
    assert one.buffer.lanes == 1 and one.buffer.lane_size == 8
    seen = []
    for agent in (default, one):  # the default calls without env=, as before vector envs
        seen.append(_capture_updates(agent))
        for t, s in enumerate(steps):
            action = agent.act(_obs(0, t), explore=True)
            ended = s["terminated"] or s["truncated"]
            agent.observe(_obs(0, t), action, s["reward"], s["cost"],
                          _final_obs(0, t) if ended else _obs(0, t + 1), s["terminated"],
                          s["truncated"])
        assert len(seen[-1]) == 1 and agent.buffer.pos == 0
    a, b = seen[0][0], seen[1][0]
    for key in a:  # the same path: the same bits
        np.testing.assert_array_equal(a[key], b[key])
    adv, cadv = _reference_gae(default, 0, steps)
    np.testing.assert_allclose(a["advantages"], adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a["cost_advantages"], cadv, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("cls", [PPO, TRPO, Safeguard])
def test_two_lanes_each_get_their_own_envs_gae(cls):
    cfgs = {PPO: PPOConfig, TRPO: TRPOConfig, Safeguard: SafeguardConfig}
    cfg = cfgs[cls](n_steps=8, batch_size=2, gamma=GAMMA, gae_lambda=LAM)
    agent = cls(OBS, ACT, cfg, seed=0)
    agent.use_envs(2)
    assert agent.buffer.lane_size == 4
    seen = _capture_updates(agent)
    updated = _feed(agent, LANES)
    # Once, at the last env's observe of the vector step that filled every lane.
    assert updated == [(3, 1)] and len(seen) == 1 and agent.buffer.pos == 0
    data = seen[0]
    for lane, steps in enumerate(LANES):
        part = slice(4 * lane, 4 * lane + 4)
        np.testing.assert_array_equal(agent.buffer.obs[part],
                                      [_obs(lane, t) for t in range(4)])
        adv, cadv = _reference_gae(agent, lane, steps)
        np.testing.assert_allclose(data["advantages"][part], adv, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(data["cost_advantages"][part], cadv, rtol=1e-5, atol=1e-5)
        # ... and the same numbers as one env fed that lane's sequence alone.
        single = cls(OBS, ACT, cfgs[cls](n_steps=4, batch_size=2, gamma=GAMMA,
                                         gae_lambda=LAM), seed=0)
        single.load_state_dict(agent.state_dict())
        single_seen = _capture_updates(single)
        assert _feed(single, [steps], first=lane) == [(3, 0)]
        for key in ("advantages", "returns", "cost_advantages", "cost_returns"):
            np.testing.assert_allclose(data[key][part], single_seen[0][key], rtol=1e-6,
                                       atol=1e-6)
    # The rollout starts again in every lane.
    assert _feed(agent, LANES) == [(3, 1)]


def test_two_lanes_update_for_real():
    agent = _ppo(8, n_epochs=2)
    agent.use_envs(2)
    before = [p.detach().clone() for p in agent.net.parameters()]
    updated = _feed(agent, LANES)
    assert updated == [(3, 1)] and agent.updates == 1
    assert any(not (p == q).all() for p, q in zip(agent.net.parameters(), before, strict=True))


def test_observe_without_act_names_the_env():
    agent = _ppo(8)
    agent.use_envs(2)
    agent.act(_obs(0, 0), explore=True, env=0)
    with pytest.raises(RuntimeError, match="for env 1"):
        agent.observe(_obs(1, 0), 0, 0.0, 0.0, _obs(1, 1), False, False, env=1)


def test_safeguard_lanes_keep_their_own_violation_indicator():
    cfg = SafeguardConfig(n_steps=8, batch_size=4, n_epochs=1, cost_signal="indicator")
    agent = Safeguard(OBS, ACT, cfg, seed=0)
    agent.use_envs(2)
    lanes = [
        # lane 0: an episode that violates at once and terminates, then one that does not
        [_step(0.0, 1.0), _step(0.0, 0.0, "terminated"), _step(0.0, 0.0),
         _step(0.0, 0.0, "truncated")],
        # lane 1: its own first entry at step 1 (after lane 0's), re-entered at step 2
        [_step(0.0, 0.0), _step(0.0, 1.0), _step(0.0, 1.0), _step(0.0, 0.0, "truncated")],
    ]
    logs = []
    for t in range(4):
        actions = [agent.act(_obs(i, t), explore=True, env=i) for i in range(2)]
        for i, lane in enumerate(lanes):
            s = lane[t]
            logs.append(agent.observe(_obs(i, t), actions[i], 0.0, s["cost"],
                                      _obs(i, t + 1), s["terminated"], s["truncated"], env=i))
    # The cost learned is each lane's own first entry; lane 0's did not mark lane 1 violated.
    np.testing.assert_array_equal(agent.buffer.costs, [1, 0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(agent.alive, [1, 0, 1, 1, 1, 1, 0, 0])
    # Pooled over the three finished episodes (lane 0: violated, not; lane 1: violated).
    assert [bool(x) for x in logs] == [False] * 7 + [True]
    assert logs[-1]["measured_violation_rate"] == pytest.approx(2 / 3)


@pytest.mark.parametrize("cls, cfg", [(PPO, PPOConfig()), (TRPO, TRPOConfig()),
                                      (Safeguard, SafeguardConfig())])
def test_envs_problem_needs_n_to_divide_n_steps(cls, cfg):
    assert cls.trains_from_several_envs
    assert cls.envs_problem(cfg, 1) is None and cls.envs_problem(cfg, 8) is None
    assert cls.envs_problem(cfg, 3) == (f"{cls.name}: n_steps ({cfg.n_steps}) must be a "
                                        "multiple of --envs (3)")
    assert cls.envs_problem(cfg, 4096) == (f"{cls.name}: --envs (4096) must not exceed "
                                           f"n_steps ({cfg.n_steps})")
    with pytest.raises(ValueError, match="must be a multiple of --envs"):
        cls(OBS, ACT, cfg).use_envs(3)


def test_prepare_run_refuses_envs_that_do_not_divide_n_steps(tmp_path):
    with pytest.raises(UsageError, match=r"^ppo: n_steps \(256\) must be a multiple of "
                                         r"--envs \(3\)$"):
        prepare_run("ppo", "cartpole", 1024, overrides={"n_steps": 256}, envs=3,
                    out=tmp_path / "r")
    assert not (tmp_path / "r").exists()


def _rows(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k not in ("wall_s", "steps_per_s")}
            for row in csv.DictReader(open(path))]


@pytest.mark.parametrize("agent, env, steps, overrides", [
    ("ppo", "cartpole", 1024, {"n_steps": 256, "batch_size": 64}),
    ("trpo", "cartpole", 512, {"n_steps": 256}),
    # A shield makes the executed action differ from the proposal in some lanes' steps.
    ("safeguard", "drone", 512, {"n_steps": 128, "batch_size": 64, "shield": "rule"}),
])
def test_training_from_two_envs_is_reproducible(tmp_path, agent, env, steps, overrides):
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        result = train(prepare_run(agent, env, steps, overrides=overrides, envs=2,
                                   progress=False, tensorboard=False, out=out,
                                   eval_every=steps // 2, eval_episodes=2))
        # Every rollout of n_steps (summed over the envs) was one update.
        assert result.agent.updates == steps // overrides["n_steps"]
        outs.append(out)
    a, b = outs
    assert [r["step"] for r in _rows(a / "metrics.csv")] == [str(steps // 2), str(steps)]
    assert _rows(a / "metrics.csv") == _rows(b / "metrics.csv")
    for name in ("episodes.csv", "diagnostics.csv"):
        assert (a / name).read_text() == (b / name).read_text()
