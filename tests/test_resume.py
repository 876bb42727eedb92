"""``safedrl train --resume RUN_DIR``: a run stopped (Ctrl-C, SIGTERM, kill -9) and resumed ends
with the same numbers as one that never stopped, on the same machine."""

import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from test_cli import run_cli

from safedrl.app import prepare_run, train
from safedrl.app.bind import prepare_resume

FILES = ("metrics.csv", "episodes.csv", "diagnostics.csv")


def _rows(folder, name):
    lines = (folder / name).read_text().splitlines()
    if name == "metrics.csv":  # wall_s and steps_per_s are the clock's, not the run's
        return [",".join(line.split(",")[:-2]) for line in lines]
    return lines


def _weights(folder):
    state = torch.load(folder / "checkpoint.pt", weights_only=True)["state"]
    return {f"{m}.{k}": t for m, ts in state["modules"].items() for k, t in ts.items()}


def assert_same_run(a, b):
    for name in FILES:
        assert _rows(a, name) == _rows(b, name), name
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not (b / "resume.pt").exists()  # a finished run has nothing left to resume


def _stop_at(evaluation):
    seen = []

    def hook(row):
        seen.append(row)
        if len(seen) == evaluation:
            raise KeyboardInterrupt  # as Ctrl-C inside the run
        return None
    return hook


@pytest.mark.parametrize("agent, env, steps, overrides, envs", [
    ("ppo", "cartpole", 3000, {"n_steps": 256}, 2),
    ("dqn", "cartpole", 3000, {"learning_starts": 300}, 1),
    ("safeguard", "cartpole", 3000, {"n_steps": 256, "shield": "rule"}, 1),
    ("ppo", "highway-batched", 2400, {"n_steps": 256}, 4),  # a vector env of its own
])
def test_stopped_and_resumed_equals_uninterrupted(tmp_path, agent, env, steps, overrides,
                                                 envs):
    def spec(name):
        return prepare_run(agent, env, steps, 0, overrides, out=tmp_path / name,
                           eval_every=steps // 6, eval_episodes=2, progress=False,
                           tensorboard=False, envs=envs)

    train(spec("whole"))
    stopped = train(spec("stopped"), on_eval=_stop_at(4))
    assert stopped.status == "interrupted" and (tmp_path / "stopped" / "resume.pt").is_file()
    resumed = train(prepare_resume(tmp_path / "stopped", progress=False, tensorboard=False))
    assert resumed.status == "finished" and resumed.steps_done == steps
    assert_same_run(tmp_path / "whole", tmp_path / "stopped")


def test_kill_9_then_resume_from_the_cli(capsys, tmp_path):
    args = ["train", "ppo", "cartpole", "--steps", "6000", "--set", "n_steps=256",
            "--eval-every", "1000", "--eval-episodes", "2", "--quiet", "--no-tensorboard"]
    code, _, err = run_cli(capsys, *args, "--out", str(tmp_path / "whole"))
    assert code == 0, err
    folder = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([sys.executable, "-m", "safedrl.cli", *args, "--out", str(folder)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        metrics = folder / "metrics.csv"
        if metrics.is_file() and len(metrics.read_text().splitlines()) >= 4:
            break
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    if not (folder / "resume.pt").is_file():
        pytest.skip("the run ended before it could be killed mid-way")
    code, out, err = run_cli(capsys, "train", "--resume", str(folder), "--quiet",
                             "--no-tensorboard")
    assert code == 0, err
    assert "finished: 6,000 steps" in out
    assert_same_run(tmp_path / "whole", folder)


def test_what_cannot_be_resumed_is_one_line(capsys, tmp_path):
    done = tmp_path / "done"
    code, _, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "256", "--set",
                           "n_steps=128", "--out", str(done), "--quiet", "--no-tensorboard")
    assert code == 0, err
    cases = [
        (["--resume", str(done)], "has finished: nothing to resume"),
        (["--resume", str(tmp_path / "nothing")], "no config.json there"),
        (["ppo", "--resume", str(done)], "drop AGENT"),
        (["--resume", str(done), "--steps", "10", "--set", "lr=1"], "drop --steps, --set"),
        ([], "train needs AGENT, ENV and --steps"),
    ]
    for argv, message in cases:
        code, _, err = run_cli(capsys, "train", *argv)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, argv
    early = tmp_path / "early"
    stopped = train(prepare_run("ppo", "cartpole", 2000, 0, {"n_steps": 128}, out=early,
                                eval_every=1000, progress=False, tensorboard=False),
                    on_eval=_stop_at(1))
    assert stopped.status == "interrupted"
    code, _, err = run_cli(capsys, "train", "--resume", str(early))
    assert code == 2 and "has no resume.pt" in err
