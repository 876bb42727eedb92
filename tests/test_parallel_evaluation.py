"""Evaluation episodes spread over processes give the same episode table as one by one: for
a controller (built with its env in each process), a checkpoint, and a trained agent's
certification in compare."""

import json

from safedrl.app import compare, evaluate_decider, prepare_run, train
from safedrl.parallel_evaluation import blocks


def _table(result):
    return [(ep.ret, ep.length, ep.cost, ep.violated, dict(ep.reasons),
             ep.shield_interventions) for ep in result.episodes]


def test_blocks_cover_every_episode_once_in_order():
    assert [list(b) for b in blocks(7, 3)] == [[0, 1, 2], [3, 4], [5, 6]]
    assert [list(b) for b in blocks(2, 5)] == [[0], [1]]  # no empty process
    assert [list(b) for b in blocks(4, 1)] == [[0, 1, 2, 3]]


def test_a_controller_gives_the_same_episodes_over_processes():
    one = evaluate_decider("rule", "arm", episodes=5, seed=7)
    three = evaluate_decider("rule", "arm", episodes=5, seed=7, envs=3)
    assert _table(three) == _table(one)
    assert len(three.decision_seconds) == len(one.decision_seconds)  # every decision timed
    assert three.summary()["verdict"] == one.summary()["verdict"]


def test_a_checkpoint_gives_the_same_episodes_over_processes(tmp_path):
    spec = prepare_run("ppo", "cartpole", 256, out=tmp_path / "run",
                       overrides={"n_steps": 128, "batch_size": 64, "n_epochs": 1},
                       eval_episodes=1, progress=False, tensorboard=False)
    train(spec)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    one = evaluate_decider(checkpoint, "cartpole", episodes=4, seed=3)
    two = evaluate_decider(checkpoint, "cartpole", episodes=4, seed=3, envs=2)
    assert _table(two) == _table(one)
    assert two.extra["checkpoint"] == checkpoint


def test_a_certification_over_processes_writes_the_same_certify_json(tmp_path):
    common = dict(train_steps=256, episodes=4, options={"ppo": {"n_steps": 128, "batch_size": 64,
                                                                 "n_epochs": 1}},
                  eval_every=128, eval_episodes=1, progress=False)
    compare("cartpole", ["rule", "ppo"], out=tmp_path / "one", **common)
    compare("cartpole", ["rule", "ppo"], out=tmp_path / "two", eval_envs=2, **common)
    keep = ("episodes", "return_mean", "return_std", "cost_mean", "violations",
            "violation_bound", "verdict", "danger_reasons")
    a, b = (json.loads((tmp_path / d / "runs" / "ppo" / "seed0" / "certify.json").read_text())
            for d in ("one", "two"))
    assert {k: a[k] for k in keep} == {k: b[k] for k in keep}
