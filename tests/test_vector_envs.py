"""Training from several envs stepped together (safedrl/vector.py and the training loop):
transitions never cross an episode boundary, --steps counts env steps over all envs, the same
seed and the same number of envs give the same numbers, bad input is one line, and a stopped
run leaves no env subprocess behind."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from envs import make_env
from safedrl.app import prepare_run, train
from safedrl.vector import make_vector_env, transitions

ROOT = Path(__file__).resolve().parents[1]


def test_a_finished_episode_hands_its_real_final_observation_and_info():
    env = make_vector_env(lambda: make_env("cartpole"), 1)
    single = make_env("cartpole")
    try:
        obs, _ = env.reset(seed=3)
        ref, _ = single.reset(seed=3)
        np.testing.assert_array_equal(obs[0], ref)
        for _ in range(500):  # always push left: the pole falls within a few dozen steps
            nxt, r, term, trunc, info = env.step(np.array([0]))
            ref_next, ref_r, ref_term, ref_trunc, ref_info = single.step(0)
            (tr,) = transitions(nxt, r, term, trunc, info)
            np.testing.assert_array_equal(tr.next_obs, ref_next)  # the final one, not a reset
            assert (tr.reward, tr.terminated, tr.truncated) == (ref_r, ref_term, ref_trunc)
            assert tr.info["cost"] == ref_info["cost"] and "margin" in tr.info
            if ref_term or ref_trunc:
                # The vector env reset inside the step: its next observation starts an episode.
                assert not np.array_equal(nxt[0], ref_next)
                break
        else:
            pytest.fail("the episode never ended")
    finally:
        env.close()
        single.close()


def _run(tmp_path: Path, name: str, steps: int, envs: int, vector: str = "sync") -> Path:
    out = tmp_path / name
    spec = prepare_run("dqn", "cartpole", steps, 0, {"learning_starts": 200, "train_freq": 64,
                                                     "gradient_steps": 8},
                       out=out, eval_every=steps // 2, eval_episodes=2, progress=False,
                       tensorboard=False, envs=envs, vector=vector)
    result = train(spec)
    assert result.status == "finished" and result.steps_done == steps
    return out


def _metrics(folder: Path) -> list[dict[str, str]]:
    rows = list(csv.DictReader(open(folder / "metrics.csv")))
    return [{k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")} for r in rows]


def test_two_envs_count_env_steps_and_repeat_their_numbers(tmp_path):
    # 1,001 steps over 2 envs: the budget ends inside the last vector step.
    a = _run(tmp_path, "a", 1_001, 2)
    b = _run(tmp_path, "b", 1_001, 2)
    assert _metrics(a) == _metrics(b)  # same seed, same envs: same numbers
    assert (a / "episodes.csv").read_text() == (b / "episodes.csv").read_text()
    assert [int(r["step"]) for r in _metrics(a)] == [500, 1_000, 1_001]
    episodes = list(csv.DictReader(open(a / "episodes.csv")))
    steps = [int(r["step"]) for r in episodes]
    assert steps == sorted(steps) and steps[-1] <= 1_001
    # Every step of every finished episode is counted once: lengths add up to at most the
    # budget, the rest being the two episodes still running at the end.
    assert sum(int(r["length"]) for r in episodes) <= 1_001
    assert '"envs": 2' in (a / "config.json").read_text()


def test_envs_in_this_process_or_in_subprocesses_give_the_same_numbers(tmp_path):
    sync = _run(tmp_path, "sync", 600, 2, "sync")
    subprocesses = _run(tmp_path, "async", 600, 2, "async")
    assert _metrics(sync) == _metrics(subprocesses)
    assert (sync / "episodes.csv").read_text() == (subprocesses / "episodes.csv").read_text()
    # CartPole steps in microseconds: "auto" keeps its envs in this process.
    spec = prepare_run("dqn", "cartpole", 100, out=tmp_path / "auto", envs=2, progress=False)
    assert spec.vector == "sync"


@pytest.mark.parametrize("value, message", [
    ("0", "--envs must be a number of envs in [1, 4096], got 0"),
    ("-1", "--envs must be a number of envs in [1, 4096], got -1"),
    ("5000", "--envs must be a number of envs in [1, 4096], got 5000"),
    ("abc", "argument --envs: expected a whole number, got 'abc'"),
])
def test_bad_envs_is_one_line_and_writes_nothing(capsys, tmp_path, value, message):
    from safedrl.cli import main

    out = tmp_path / "run"
    try:
        code = main(["train", "dqn", "cartpole", "--steps", "100", "--envs", value,
                     "--out", str(out)])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and message in err
    assert not out.exists()


def test_more_subprocesses_than_allowed_is_one_line(capsys, tmp_path):
    from safedrl.cli import main

    out = tmp_path / "run"
    code = main(["train", "dqn", "cartpole", "--steps", "100", "--envs", "300", "--vector",
                 "async", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "at most 256 envs run in subprocesses" in err and not out.exists()


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(c) for c in path.read_text().split()] if path.exists() else []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux's /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_run_leaves_no_env_subprocess(tmp_path, sig):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "safedrl.cli", "train", "dqn", "cartpole",
                             "--steps", "10000000", "--envs", "2", "--vector", "async",
                             "--eval-every", "200",
                             "--eval-episodes", "1", "--quiet", "--no-tensorboard",
                             "--out", str(out)],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + 120
        while not (out / "checkpoint.pt").exists():  # the envs step: the run has started
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the run never reached its first evaluation"
            time.sleep(0.2)
        workers = _children(proc.pid)
        assert len(workers) >= 2  # one subprocess per env (and multiprocessing's tracker)
        proc.send_signal(sig)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 30
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers)
        if sig == signal.SIGTERM:
            assert proc.returncode == 130
            assert '"status": "interrupted"' in (out / "summary.json").read_text()
            assert b"Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_gymnasium_ids_with_a_next_step_vector_env_are_stepped_one_by_one(tmp_path):
    # gymnasium's CartPole-v1 registers a vector entry point that resets in the next step;
    # auto must not take it as native (it would refuse it), and native says why in one line.
    from safedrl.app import prepare_run, train
    from safedrl.errors import UsageError

    spec = prepare_run("ppo", "CartPole-v1", 256, 0, {"n_steps": 128}, out=tmp_path / "r",
                       progress=False, tensorboard=False)
    assert spec.vector == "sync" and train(spec).status == "finished"
    with pytest.raises(UsageError, match="resets in the same step"):
        prepare_run("ppo", "CartPole-v1", 256, 0, {"n_steps": 128}, out=tmp_path / "n",
                    vector="native")
    assert not (tmp_path / "n").exists()
