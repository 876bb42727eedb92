"""Starting a run from a checkpoint's networks (``safedrl train --init``)."""

import json

import numpy as np
import pytest
import torch

from envs import make_env
from safedrl.agents import AGENTS
from safedrl.app import prepare_run, train
from safedrl.cli import main
from safedrl.config import apply_overrides
from safedrl.errors import UsageError


def _agent(name, env, seed=0, **overrides):
    cls = AGENTS[name]
    config = apply_overrides(cls.Config(), {k: str(v) for k, v in overrides.items()})
    return cls(env.observation_space, env.action_space, config, seed=seed)


def _perturbed(agent):
    with torch.no_grad():
        for module in agent.modules().values():
            for p in module.parameters():
                p.add_(torch.randn_like(p))
    return agent


def test_the_new_agent_decides_as_the_old_one_and_starts_its_own_count():
    env = make_env("cartpole")
    old = _perturbed(_agent("ppo", env, seed=1, normalize_obs=True))
    rng = np.random.default_rng(0)
    for obs in rng.normal(size=(50, 4)) * 3:  # statistics away from the identity's
        old.act(obs.astype(np.float32), explore=True)
    old.updates = 7
    loss = sum(p.sum() for p in old.net.parameters())  # one Adam step: state to not carry over
    loss.backward()
    old.optimizer.step()
    assert old.optimizer.state_dict()["state"]
    new = _agent("ppo", env, seed=2, normalize_obs=True)
    new.init_from(old.state_dict())
    probe = rng.normal(size=(200, 4)).astype(np.float32)
    assert [old.act(o) for o in probe] == [new.act(o) for o in probe]
    assert new.updates == 0  # counters, optimizers and schedules start fresh
    assert not new.optimizer.state_dict()["state"]
    assert new.normalizer.obs_stats.count == 50  # below the cap: kept as it was
    np.testing.assert_array_equal(new.normalizer.obs_stats.mean, old.normalizer.obs_stats.mean)


def test_old_statistics_count_as_at_most_the_cap_and_constant_features_get_unit_variance():
    env = make_env("cartpole")
    old = _agent("ppo", env, normalize_obs=True)
    stats = old.normalizer.obs_stats
    stats.mean = np.array([0.5, 0.0, 10.0, 0.0])
    stats.var = np.array([2.0, 0.0, 0.0, 0.3])  # features 1 and 2 never varied
    stats.count = 1e6
    new = _agent("ppo", env, normalize_obs=True)
    new.init_from(old.state_dict())
    got = new.normalizer.obs_stats
    assert got.count == AGENTS["ppo"].INIT_STATISTICS_WEIGHT < 1e6
    np.testing.assert_array_equal(got.var, [2.0, 1.0, 1.0, 0.3])
    np.testing.assert_array_equal(got.mean, stats.mean)
    # A value the old run never saw in a constant slot reads its distance from the old
    # value, not a clipped ±clip_obs.
    z = new.normalizer.normalize(np.array([0.5, 0.0, 7.0, 0.0]))
    assert z[2] == pytest.approx(-3.0)


def test_another_agent_whose_networks_fit_can_start_from_it():
    env = make_env("cartpole")
    ppo = _perturbed(_agent("ppo", env))
    guard = _agent("safeguard", env, activation="tanh")  # as PPO's (prepare_run checks)
    guard.init_from(ppo.state_dict())
    probe = np.random.default_rng(3).normal(size=(100, 4)).astype(np.float32)
    assert [ppo.act(o) for o in probe] == [guard.act(o) for o in probe]


def test_networks_that_do_not_fit_are_named():
    env = make_env("cartpole")
    small = _agent("ppo", env, topology="[16]")
    with pytest.raises(ValueError, match=r"network 'net' does not fit .* is \(16,\) in the "
                       r"checkpoint, \(64,\) here"):
        _agent("ppo", env).init_from(small.state_dict())
    with pytest.raises(ValueError, match="has no network q, q_target"):
        _agent("dqn", env).init_from(small.state_dict())


def _source_run(tmp_path):
    # DQN before learning_starts acts greedily on its (perturbed) network and never updates.
    spec = prepare_run("dqn", "cartpole", 200, seed=0, out=tmp_path / "old", eval_every=200,
                       eval_episodes=3, progress=False, tensorboard=False)
    result = train(spec)
    _perturbed(result.agent)
    from safedrl.checkpoint import save_checkpoint
    from safedrl.config import config_to_dict
    save_checkpoint(tmp_path / "old" / "checkpoint.pt", agent="dqn", env=spec.env_id,
                    config=config_to_dict(spec.config), state=result.agent.state_dict(),
                    steps=200, env_name="cartpole")
    return tmp_path / "old" / "checkpoint.pt"


def test_a_run_started_from_a_checkpoint_evaluates_as_it_and_records_where_it_began(tmp_path):
    source = _source_run(tmp_path)
    runs = {}
    for name, init in (("from_old", source), ("scratch", None)):
        spec = prepare_run("dqn", "cartpole", 100, seed=5, out=tmp_path / name,
                           eval_every=100, eval_episodes=3, progress=False, tensorboard=False,
                           init=init)
        runs[name] = train(spec).metrics[-1]["return_mean"]
    from safedrl.checkpoint import load_agent
    env = make_env("cartpole")
    old, _ = load_agent(source, env.observation_space, env.action_space)
    from safedrl.evaluation import evaluate
    from safedrl.training import EVAL_SEED
    expected = evaluate(old, make_env("cartpole"), 3, EVAL_SEED, "dqn", "cartpole")
    assert runs["from_old"] == expected.summary(0.05)["return_mean"]
    assert runs["from_old"] != runs["scratch"]  # the perturbed network flies otherwise
    record = json.loads((tmp_path / "from_old" / "config.json").read_text())["init"]
    assert record["checkpoint"] == str(source.resolve())
    assert record["agent"] == "dqn" and record["steps"] == 200
    assert record["env"]["name"] == "cartpole"
    assert json.loads((tmp_path / "scratch" / "config.json").read_text())["init"] is None


def test_bad_init_is_one_line_before_anything_is_written(tmp_path, capsys):
    source = _source_run(tmp_path)
    capsys.readouterr()
    with pytest.raises(UsageError, match=r"--init .*\(dqn, 200 steps on cartpole\): the "
                       r"checkpoint has no network net"):
        prepare_run("ppo", "cartpole", 100, out=tmp_path / "a", progress=False, init=source,
                    overrides={"activation": "relu"})
    with pytest.raises(UsageError, match="not found"):
        prepare_run("dqn", "cartpole", 100, out=tmp_path / "b", progress=False,
                    init=tmp_path / "missing.pt")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    code = main(["train", "dqn", "cartpole", "--steps", "100", "--init", str(source),
                 "--set", "topology=[8]", "--out", str(tmp_path / "c"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not fit" in err[0]
    with pytest.raises(UsageError, match=r"its activation is 'relu' and this run's 'tanh'.*"
                       r"--set activation=relu"):
        prepare_run("dqn", "cartpole", 100, out=tmp_path / "d", progress=False, init=source,
                    overrides={"activation": "tanh"})
    code = main(["train", "--resume", str(tmp_path / "old"), "--init", str(source)])
    assert code == 2 and "drop --init" in capsys.readouterr().err
