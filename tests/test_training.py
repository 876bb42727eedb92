import csv
import json

import pytest
import torch

from safedrl.app import prepare_run, train
from safedrl.checkpoint import load_checkpoint
from safedrl.metrics import WALL_COLUMNS, interactions_to_convergence, read_metrics


def _metrics_without_wall(path):
    with open(path) as fh:
        return [{k: v for k, v in row.items() if k not in WALL_COLUMNS}
                for row in csv.DictReader(fh)]


@pytest.mark.parametrize("agent,overrides", [
    ("dqn", {"learning_starts": "200", "train_freq": "64", "gradient_steps": "16"}),
    ("ppo", {"n_steps": "256"}),
])
def test_same_seed_same_metrics(tmp_path, agent, overrides):
    runs = []
    for name in ("a", "b"):
        spec = prepare_run(agent, "cartpole", 1500, seed=3, overrides=overrides,
                           out=tmp_path / name, eval_every=500, eval_episodes=3,
                           progress=False, tensorboard=False)
        train(spec)
        runs.append(_metrics_without_wall(tmp_path / name / "metrics.csv"))
    assert len(runs[0]) == 3 and runs[0] == runs[1]
    a = (tmp_path / "a" / "episodes.csv").read_text()
    assert a == (tmp_path / "b" / "episodes.csv").read_text()


def test_run_folder_contents(tmp_path):
    spec = prepare_run("dqn", "cartpole", 1000, seed=0, out=tmp_path / "run", eval_every=500,
                       eval_episodes=2, progress=False, tensorboard=True)
    result = train(spec)
    run = tmp_path / "run"
    names = {p.name for p in run.iterdir()}
    assert {"config.json", "metrics.csv", "episodes.csv", "checkpoint.pt", "summary.json",
            "learning_curve.png", "tb"} <= names
    assert list((run / "tb").glob("events.out.tfevents.*"))
    config = json.loads((run / "config.json").read_text())
    assert config["agent"] == "dqn" and config["config"]["topology"] == [256, 256]
    rows = read_metrics(run / "metrics.csv")
    assert [r["step"] for r in rows] == [500, 1000]
    assert all(0 <= r["violation_bound"] <= 1 for r in rows)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["steps_done"] == 1000
    assert load_checkpoint(run / "checkpoint.pt", "dqn")["steps"] == 1000
    assert result.status == "finished"


def _ppo_run_stopped_at_step_1000(tmp_path, monkeypatch, stop):
    """A short PPO run whose 1000th observe() calls ``stop()`` first."""
    spec = prepare_run("ppo", "cartpole", 5000, seed=0, overrides={"n_steps": "128"},
                       out=tmp_path / "run", eval_every=400, eval_episodes=2, progress=False,
                       tensorboard=False)
    from safedrl.agents.ppo import PPO

    real_observe = PPO.observe
    calls = {"n": 0}

    def observe(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1000:
            stop()
        return real_observe(self, *args, **kwargs)

    monkeypatch.setattr(PPO, "observe", observe)
    return spec


def test_ctrl_c_stops_cleanly_and_keeps_what_was_written(tmp_path, monkeypatch):
    def ctrl_c():
        raise KeyboardInterrupt

    result = train(_ppo_run_stopped_at_step_1000(tmp_path, monkeypatch, ctrl_c))
    assert result.status == "interrupted" and result.steps_done == 1000
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    assert [r["step"] for r in rows] == [400, 800]
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["steps"] == 1000
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "interrupted"


def test_interactions_to_convergence_needs_the_next_evaluation_to_hold():
    steps = [1000, 2000, 3000, 4000, 5000]
    assert interactions_to_convergence(steps, [100, 200, 150, 200, 210], 195) == 4000
    assert interactions_to_convergence(steps, [200, 201, 0, 0, 0], 195) == 1000
    assert interactions_to_convergence(steps, [0, 0, 0, 0, 500], 195) is None  # unconfirmed
    assert interactions_to_convergence([], [], 195) is None


def test_training_uses_one_torch_thread(tmp_path):
    spec = prepare_run("dqn", "cartpole", 10, out=tmp_path / "r", progress=False,
                       tensorboard=False, eval_episodes=1)
    train(spec)
    assert torch.get_num_threads() == 1


def test_sigterm_stops_like_ctrl_c(tmp_path, monkeypatch):
    # A scheduler's stop (SIGTERM) completes the run folder the way Ctrl-C does.
    import os
    import signal

    spec = _ppo_run_stopped_at_step_1000(tmp_path, monkeypatch,
                                         lambda: os.kill(os.getpid(), signal.SIGTERM))
    before = signal.getsignal(signal.SIGTERM)
    result = train(spec)
    assert result.status == "interrupted" and result.steps_done in (1000, 1001)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back


def test_a_budget_below_one_rollout_warns(tmp_path, capsys):
    prepare_run("ppo", "cartpole", 1000, seed=0, out=tmp_path / "run", progress=False,
                tensorboard=False)
    assert "leaves ppo with no update (n_steps is 2,048)" in capsys.readouterr().err
    # A replay agent that would never leave its random warm-up says so too.
    prepare_run("dqn", "cartpole", 1000, seed=0, out=tmp_path / "dqn", progress=False,
                tensorboard=False)
    assert "leaves dqn with no update (learning_starts is 1,000)" in capsys.readouterr().err
    prepare_run("dqn", "cartpole", 1001, seed=0, out=tmp_path / "dqn2", progress=False,
                tensorboard=False)
    assert capsys.readouterr().err == ""


def test_a_nan_loss_ends_the_run_as_diverged(tmp_path):
    # Adam moves each weight by about lr per step: at 1e30 the Q-values overflow to NaN.
    spec = prepare_run("dqn", "cartpole", 3000, seed=0, overrides={"lr": "1e30"},
                       out=tmp_path / "run", progress=False, tensorboard=False)
    result = train(spec)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert result.status == summary["status"] == "diverged"
    assert summary["stop_reason"].startswith("non-finite loss (nan) at step")
    assert result.steps_done < 3000


def test_a_rate_not_measured_yet_is_not_divergence(tmp_path):
    # TRACE reports its violation rate as NaN until an episode has ended: no divergence.
    spec = prepare_run("trace", "cartpole", 1100, seed=0, out=tmp_path / "run", progress=False,
                       tensorboard=False)
    result = train(spec)
    assert result.status == "finished" and result.steps_done == 1100
    rows = (tmp_path / "run" / "diagnostics.csv").read_text().splitlines()
    assert rows[0] == "step,key,value" and len(rows) > 1 and "nan" not in "".join(rows)
