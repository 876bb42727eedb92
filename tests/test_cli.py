"""The command line: outputs users script against, and every kind of bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from safedrl.cli import main

REQUIRED_JSON = {"decider", "env", "episodes", "return_mean", "return_ci95", "cost_mean",
                 "violations", "violation_bound", "safe", "decision_ms_p50", "decision_ms_p99"}


def run_cli(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_list_names_everything(capsys):
    code, out, _ = run_cli(capsys, "list")
    assert code == 0
    for word in ("cartpole", "safedrl/CartPoleSafe-v0", "dqn", "ppo", "cartpole-rule",
                 "studies"):
        assert word in out


def test_eval_rule_json(capsys, in_tmp):
    code, out, err = run_cli(capsys, "eval", "rule", "cartpole", "--episodes", "5", "--seed",
                             "2", "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert set(summary) >= REQUIRED_JSON
    assert summary["episodes"] == 5 and summary["decider"] == "rule"


def _train_tiny(capsys, out_dir, agent="dqn"):
    code, out, err = run_cli(capsys, "train", agent, "cartpole", "--steps", "600", "--seed",
                             "1", "--out", str(out_dir), "--quiet", "--no-tensorboard",
                             "--eval-episodes", "2", "--set", "learning_starts=100"
                             if agent == "dqn" else "n_steps=128")
    assert code == 0, err
    return out_dir / "checkpoint.pt"


def test_train_then_eval_checkpoint(capsys, in_tmp):
    ckpt = _train_tiny(capsys, in_tmp / "run")
    code, out, err = run_cli(capsys, "eval", str(ckpt), "cartpole", "--episodes", "3",
                             "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["kind"] == "agent" and summary["train_steps"] == 600
    code, out, err = run_cli(capsys, "eval", f"dqn:{ckpt}", "cartpole", "--episodes", "2")
    assert code == 0 and "P(viol)" in out and "safety" in out


def test_compare_trains_and_evaluates_on_the_same_episodes(capsys, in_tmp):
    code, out, err = run_cli(capsys, "compare", "cartpole", "--deciders", "rule,dqn",
                             "--episodes", "4", "--seed", "5", "--train-steps", "600",
                             "--set", "learning_starts=100", "--out", "cmp", "--json",
                             "--thresholds", "195,475", "--quiet")
    assert code == 0, err
    lines = [json.loads(line) for line in out.strip().splitlines()]
    assert [s["decider"] for s in lines] == ["rule", "dqn"]
    for s in lines:
        assert set(s) >= REQUIRED_JSON and s["episodes"] == 4 and s["seed"] == 5
    assert set(lines[1]["interactions"]) == {"195", "475"}
    assert "interactions" not in lines[0]
    for name in ("compare.csv", "compare.md", "compare.json", "compare.png"):
        assert (in_tmp / "cmp" / name).is_file()
    run = in_tmp / "cmp" / "runs" / "dqn" / "seed5"  # one folder per training seed
    assert (run / "checkpoint.pt").is_file()
    certify = json.loads((run / "certify.json").read_text())
    assert certify["episodes"] == 4 and certify["seed"] == 5
    assert certify["return_mean"] == pytest.approx(lines[1]["return_mean"])


BAD_INPUTS = [
    (["train", "sac", "cartpole", "--steps", "10"], "unknown agent 'sac'; allowed: dqn, ppo"),
    (["train", "dqn", "moon", "--steps", "10"], "unknown env 'moon'"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "gama=0.9"],
     "unknown dqn config key 'gama'"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "batch_size=big"],
     "bad value 'big' for dqn config key 'batch_size': expected int"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "gamma=2"], "gamma must lie in"),
    (["train", "dqn", "cartpole", "--steps", "0"], "--steps must be a positive"),
    (["train", "dqn", "cartpole", "--steps", "-5"], "--steps must be a positive"),
    (["train", "dqn", "cartpole", "--steps", "ten"], "expected a whole number"),
    (["train", "dqn", "Pendulum-v1", "--steps", "10"], "dqn needs a discrete action space"),
    (["train", "dqn", "cartpole", "--steps", "10", "--preset", "fast"],
     "unknown preset 'fast' for dqn"),
    (["eval", "pid", "cartpole"], "unknown decider 'pid'"),
    (["eval", "mpc", "cartpole"], "no mpc controller for env"),
    (["eval", "rule", "cartpole", "--episodes", "0"], "--episodes must be positive"),
    (["eval", "missing.pt", "cartpole"], "checkpoint 'missing.pt' not found"),
    (["eval", "dqn", "cartpole"], "is an agent: give a checkpoint"),
    (["compare", "cartpole", "--deciders", "rule,dqn"], "--train-steps must be a positive"),
    (["compare", "cartpole", "--deciders", "rule,dqn", "--train-steps", "-1"],
     "--train-steps must be a positive"),
    (["compare", "cartpole", "--deciders", "rule,dqn", "--train-steps", "10", "--set",
      "ppo.lr=1"], "'ppo' is not a decider of this command (dqn, rule)"),
    (["compare", "cartpole", "--deciders", "rule,rule"], "names a decider twice"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "topology=64,x"],
     "bad value '64,x' for dqn config key 'topology'"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "topology="], "bad value"),
    (["train", "dqn", "cartpole", "--steps", "10", "--set", "topology=0"],
     "topology needs at least one layer of positive width"),
    (["train", "ppo", "cartpole", "--steps", "10", "--set", "activation=bogus"],
     "activation 'bogus' unknown; allowed: relu"),
    (["eval", "rule", "cartpole", "--seed", "-1"], "--seed must lie in [0, 4294967295], got -1"),
    (["eval", "dqm:x.pt", "cartpole"], "unknown agent 'dqm'"),
]


@pytest.mark.parametrize("argv,message", BAD_INPUTS, ids=[" ".join(a[:3]) + "…" + m[:20]
                                                          for a, m in BAD_INPUTS])
def test_bad_input_is_one_line_and_exit_2(capsys, in_tmp, argv, message):
    code, out, err = run_cli(capsys, *argv)
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (in_tmp / "runs").exists()  # nothing written


def test_bad_checkpoints(capsys, in_tmp):
    ckpt = _train_tiny(capsys, in_tmp / "run")
    truncated = in_tmp / "truncated.pt"
    truncated.write_bytes(ckpt.read_bytes()[:200])
    for argv, message in [
        (["eval", str(truncated), "cartpole"], "unreadable (truncated"),
        (["eval", f"ppo:{ckpt}", "cartpole"], "holds a dqn agent, not ppo"),
        (["eval", str(ckpt), "Acrobot-v1"], "does not fit this env"),
    ]:
        code, _, err = run_cli(capsys, *argv)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1


def test_existing_run_folder_is_not_touched(capsys, in_tmp):
    run = in_tmp / "taken"
    run.mkdir()
    (run / "metrics.csv").write_text("precious\n")
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "10", "--out",
                           str(run))
    assert code == 2 and "already exists and is not empty" in err
    assert (run / "metrics.csv").read_text() == "precious\n"
    assert sorted(p.name for p in run.iterdir()) == ["metrics.csv"]


def test_console_script_prints_no_traceback(in_tmp):
    exe = Path(sys.executable).with_name("safedrl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "safedrl.cli"]
    proc = subprocess.run([*cmd, "train", "nope", "cartpole", "--steps", "1"],
                          capture_output=True, text=True, env={**os.environ})
    assert proc.returncode == 2
    from safedrl.agents import AGENTS

    assert proc.stderr.strip() == ("safedrl: error: unknown agent 'nope'; allowed: "
                                   + ", ".join(AGENTS))
    # A PyBullet world's import banner must not add a line of its own.
    proc = subprocess.run([*cmd, "train", "dqn", "drone", "--steps", "1"],
                          capture_output=True, text=True, env={**os.environ})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "safedrl: error: dqn needs a discrete action space, got Box(-1.0, 1.0, (4,), float32) "
        "(env drone)"]
