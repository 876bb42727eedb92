"""The application layer as a script uses it (the README's "Using it from Python"): the same
functions the commands call, with the same checks and the same files."""

import json

import pytest

from safedrl.app import compare, evaluate_decider, prepare_run
from safedrl.app.comparisons import split_options
from safedrl.comparison.tables import comparison_rows
from safedrl.errors import UsageError

TINY_PPO = {"n_steps": 64, "batch_size": 32, "n_epochs": 1}


def test_compare_from_a_script_trains_certifies_and_writes_the_files(tmp_path):
    log: list[str] = []
    result = compare("cartpole", ["rule", "ppo"], train_steps=128, seeds=2, episodes=3,
                     options={"ppo": TINY_PPO}, eval_every=64, eval_episodes=1,
                     out=tmp_path / "cmp", progress=False, log=log.append)
    assert [r["decider"] for r in result.rows] == ["rule", "ppo"]
    ppo = result.rows[1]
    assert ppo["train_seeds"] == [0, 1] and ppo["episodes_total"] == 6
    assert set(result.saved) >= {"compare.csv", "compare.md", "compare.json", "compare.png"}
    written = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert [r["decider"] for r in written] == ["rule", "ppo"]
    for seed in (0, 1):  # the seeds' run folders, each certified on the comparison's episodes
        certify = json.loads((tmp_path / "cmp" / "runs" / "ppo" / f"seed{seed}"
                              / "certify.json").read_text())
        assert certify["episodes"] == 3 and certify["seed"] == 0
    assert log == []  # nothing to warn about, and no progress asked for


def test_a_bad_option_fails_before_anything_is_written(tmp_path):
    with pytest.raises(UsageError, match="nope"):
        compare("cartpole", ["rule", "ppo"], train_steps=128, options={"ppo": {"nope": 1}},
                out=tmp_path / "x", progress=False)
    with pytest.raises(UsageError, match="not among the deciders"):
        compare("cartpole", ["rule"], options={"td3": {"tau": 0.1}}, out=tmp_path / "x")
    with pytest.raises(UsageError, match="train-steps"):
        compare("cartpole", ["ppo"], out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_set_goes_to_the_named_decider_and_bare_keys_to_the_agents():
    sets = {"lr": "1e-3", "mpc.horizon": "30"}
    assert split_options(sets, ["ppo", "td3"], ["mpc"]) == {
        "ppo": {"lr": "1e-3"}, "td3": {"lr": "1e-3"}, "mpc": {"horizon": "30"}}
    # With no agent trained, a bare key is for the controllers.
    assert split_options({"horizon": "30"}, [], ["mpc"]) == {"mpc": {"horizon": "30"}}
    with pytest.raises(UsageError, match="'dqn' is not a decider"):
        split_options({"dqn.lr": "1"}, ["ppo"], ["rule"])


def test_controller_options_reach_the_controller_in_eval_and_compare(tmp_path):
    options = {"horizon": "8", "compiler": "none"}
    result = evaluate_decider("mpc", "drone", episodes=1, options=options)
    assert result.extra["mpc_horizon"] == 8
    row = compare("drone", ["mpc"], episodes=1, options={"mpc": options},
                  out=tmp_path / "cmp", progress=False).rows[0]
    assert row["mpc_horizon"] == 8
    # The MPC declares its fallbacks a table column; the core does not know it is an MPC.
    header, _ = comparison_rows([row])
    assert "MPC fallbacks" in header
    with pytest.raises(UsageError, match="unknown mpc options key 'horizn'"):
        evaluate_decider("mpc", "drone", episodes=1, options={"horizn": "8"})


def test_a_checkpoint_takes_no_options(tmp_path):
    from safedrl.app import train

    spec = prepare_run("ppo", "cartpole", 64, out=tmp_path / "run", overrides=TINY_PPO,
                       eval_episodes=1, progress=False, tensorboard=False)
    train(spec)
    checkpoint = str(tmp_path / "run" / "checkpoint.pt")
    assert evaluate_decider(checkpoint, "cartpole", episodes=2).summary()["episodes"] == 2
    with pytest.raises(UsageError, match="takes no --set"):
        evaluate_decider(checkpoint, "cartpole", episodes=2, options={"lr": "1"})


def test_prepare_run_binds_the_worlds_and_the_shields_backups(tmp_path):
    # An alias, not a gymnasium id: only envs.make_env knows it; a shield needs a backup.
    spec = prepare_run("safeguard", "cartpole", 64, out=tmp_path / "r",
                       overrides={"shield": "rule"}, progress=False)
    env = spec.make_env()
    try:
        assert type(env).__name__ == "Shield"
    finally:
        env.close()
