"""Every way a user can break a run in-process: one line on stderr, the exit status the README
gives, and nothing written that should not be (issue 11)."""

import errno
import json
import math
import os

import numpy as np
import pytest
import torch

from safedrl.cli import main

TINY = ["--quiet", "--no-tensorboard", "--eval-episodes", "1"]


def run_cli(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def files_under(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.mark.parametrize("argv,message", [
    # Sizes that cannot be allocated: refused before the run folder exists.
    (["train", "dqn", "cartpole", "--steps", "200", "--set", "topology=1000000000000"],
     "topology widths must be at most 65,536"),
    (["train", "dqn", "cartpole", "--steps", "200", "--set", "buffer_size=1e15"],
     "lower buffer_size"),
    (["train", "dqn", "cartpole", "--steps", "200", "--set", "topology=60000,60000,60000"],
     "lower topology"),
    (["train", "ppo", "cartpole", "--steps", "200", "--set", "n_steps=1e12"], "lower n_steps"),
    (["train", "dqn", "cartpole", "--steps", "200", "--set", "batch_size=1e13"],
     "lower batch_size"),
    # Seeds beyond what torch and numpy take.
    (["train", "dqn", "cartpole", "--steps", "200", "--seed", "99999999999999999999999"],
     "--seed must lie in [0, 4294967295]"),
    (["eval", "rule", "cartpole", "--seed", "99999999999999999999999"],
     "--seed must lie in [0, 4294967295]"),
    (["eval", "rule", "cartpole", "--seed", "4294967296"], "--seed must lie in"),
    (["compare", "cartpole", "--deciders", "rule", "--seed", "4294967295", "--seeds", "2"],
     "the last training seed) must lie in"),
    (["report", ".", "--seed", "-1"], "--seed must lie in"),
    # Non-finite config values and budgets that never end.
    (["train", "dqn", "cartpole", "--steps", "200", "--set", "lr=inf"],
     "bad value 'inf' for dqn config key 'lr': expected a finite float"),
    (["train", "ppo", "cartpole", "--steps", "200", "--set", "ent_coef=nan"],
     "expected a finite float"),
    (["train", "td3", "Pendulum-v1", "--steps", "200", "--set", "tau=-inf"],
     "expected a finite float"),
    (["train", "dqn", "cartpole", "--steps", "1e30"], "--steps must be at most 1,000,000,000,000"),
    (["train", "dqn", "cartpole", "--steps", "200", "--eval-episodes", "1e30"],
     "--eval-episodes must lie in [1, 1,000,000]"),
    (["eval", "rule", "cartpole", "--episodes", "1e30"], "--episodes must lie in [1, 1,000,000]"),
    (["compare", "cartpole", "--deciders", "rule,dqn", "--train-steps", "1e30"],
     "--train-steps must be at most"),
    (["compare", "cartpole", "--deciders", "rule", "--seeds", "1000000"],
     "--seeds must be a number of training seeds in [1, 1000]"),
    (["report", ".", "--bootstrap", "1e30"], "--bootstrap must lie in"),
])
def test_bad_sizes_seeds_and_budgets_are_one_line_and_exit_2(capsys, in_tmp, argv, message):
    code, _, err = run_cli(capsys, *argv)
    assert code == 2
    assert message in one_line(err)
    assert files_under(in_tmp) == []  # not even config.json


def test_an_eval_interval_beyond_the_budget_is_capped_with_a_warning(capsys, in_tmp):
    code, _, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "200", "--set",
                           "n_steps=64", "--eval-every", "1e6", "--out", "run", *TINY)
    assert code == 0, err
    assert ("safedrl: warning: --eval-every 1,000,000 exceeds the budget of 200 steps: the run "
            "is evaluated once, at its end") in err
    rows = (in_tmp / "run" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].startswith("200,")


def test_out_whose_parent_is_a_file(capsys, in_tmp):
    (in_tmp / "afile").write_text("x")
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", "--out",
                           "afile/sub", *TINY)
    assert code == 2
    assert one_line(err) == ("safedrl: error: cannot make run folder 'afile/sub': 'afile' is "
                             "not a folder; choose another --out")
    assert files_under(in_tmp) == ["afile"]


def test_out_that_is_a_device_is_not_a_folder(capsys, in_tmp):
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", "--out",
                           os.devnull, *TINY)
    assert code == 2
    assert one_line(err) == (f"safedrl: error: run folder {os.devnull!r} exists and is not a "
                             "folder; choose another --out")


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_out_where_no_folder_can_be_made(capsys, in_tmp):
    # /proc takes no folder even from root, whom the permission bits do not stop.
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", "--out",
                           "/proc/safedrl-run", *TINY)
    assert code == 2
    assert "cannot write run folder '/proc/safedrl-run': '/proc' takes no new folder" in (
        one_line(err))
    assert files_under(in_tmp) == []


def _unwritable(monkeypatch, folder):
    """The permission check answers "no" for ``folder``: as root (the tests' usual user)
    chmod does not stop a write, so the check itself is what is tested."""
    import safedrl.training

    real = os.access

    def access(path, mode, *args, **kwargs):
        if os.path.abspath(path) == str(folder):
            return False
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(safedrl.training.os, "access", access)


def test_out_in_a_read_only_folder(capsys, in_tmp, monkeypatch):
    (in_tmp / "ro").mkdir()
    _unwritable(monkeypatch, in_tmp / "ro")
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", "--out",
                           "ro/run", *TINY)
    assert code == 2
    assert one_line(err) == ("safedrl: error: cannot write run folder 'ro/run': 'ro' is not "
                             "writable; choose another --out")
    assert files_under(in_tmp) == ["ro"]


def test_default_runs_folder_in_a_read_only_working_folder(capsys, in_tmp, monkeypatch):
    _unwritable(monkeypatch, in_tmp)
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", *TINY)
    assert code == 2
    line = one_line(err)
    assert line.startswith("safedrl: error: cannot write run folder 'runs/cartpole/dqn/seed0-")
    assert "'.' is not writable; choose another --out (the default is under the working " in line
    assert files_under(in_tmp) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder anyway")
def test_out_in_a_folder_without_write_permission(capsys, in_tmp):
    ro = in_tmp / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "200", "--out",
                               "ro/run", *TINY)
    finally:
        ro.chmod(0o755)
    assert code == 2 and "'ro' is not writable" in one_line(err)
    assert files_under(in_tmp) == ["ro"]


@pytest.mark.parametrize("command", [
    ["compare", "cartpole", "--deciders", "rule", "--episodes", "2", "--quiet"],
    ["report", "runs"],
])
def test_compare_and_report_out_that_is_a_file(capsys, in_tmp, command):
    (in_tmp / "runs" / "r").mkdir(parents=True)  # one finished run for the report to find
    (in_tmp / "runs" / "r" / "summary.json").write_text(json.dumps({
        "status": "finished", "agent": "dqn", "env": "cartpole", "seed": 0, "steps_done": 10,
        "steps_budget": 10, "reward_threshold": 475.0, "interactions_to_convergence": None,
        "final_eval": {"episodes": 2, "violations": 0, "return_mean": 9.0}}))
    (in_tmp / "taken").write_text("precious\n")
    code, _, err = run_cli(capsys, *command, "--out", "taken")
    assert code == 2
    what = "comparison" if command[0] == "compare" else "report"
    assert one_line(err) == (f"safedrl: error: {what} folder 'taken' exists and is not a "
                             "folder; choose another --out")
    assert (in_tmp / "taken").read_text() == "precious\n"
    assert files_under(in_tmp) == ["runs", "runs/r", "runs/r/summary.json", "taken"]


def test_json_has_no_bare_nan():
    from safedrl.json_io import json_ready, to_json

    data = {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float32("nan"),
            "d": np.int64(3), "e": (np.bool_(True), None)}
    assert json_ready(data) == {"a": None, "b": [None, None, 1.5], "c": None, "d": 3,
                                "e": [True, None]}
    assert json.loads(to_json(data)) == json_ready(data)


def _strict_json(path):
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_summary_json_is_strict_json(capsys, in_tmp):
    # 5 steps end no training episode: the training return of the last evaluation is NaN.
    code, _, err = run_cli(capsys, "train", "dqn", "cartpole", "--steps", "5", "--out", "run",
                           *TINY)
    assert code == 0, err
    summary = _strict_json(in_tmp / "run" / "summary.json")
    assert summary["final_eval"]["train_return"] is None
    _strict_json(in_tmp / "run" / "config.json")


def test_disk_full_while_training_keeps_what_was_written(capsys, in_tmp, monkeypatch):
    import safedrl.training
    from safedrl.checkpoint import load_checkpoint

    real = safedrl.training.save_checkpoint
    calls = {"n": 0}

    def save_checkpoint(path, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # the second evaluation's checkpoint finds the disk full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, **kwargs)

    monkeypatch.setattr(safedrl.training, "save_checkpoint", save_checkpoint)
    code, out, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "600", "--set",
                             "n_steps=64", "--eval-every", "200", "--out", "run", *TINY)
    assert code == 1
    assert one_line(err) == (
        "safedrl: error: disk full at step 400: No space left on device; the run stopped, and "
        "'run' keeps what was written: the checkpoint of step 200, summary.json (status "
        '"disk full")')
    run = in_tmp / "run"
    assert load_checkpoint(run / "checkpoint.pt")["steps"] == 200
    summary = _strict_json(run / "summary.json")
    assert summary["status"] == "disk full" and summary["steps_done"] == 400
    assert len((run / "metrics.csv").read_text().splitlines()) == 3  # header, 200, 400
    assert not list(run.glob(".*tmp"))


def test_disk_full_with_no_room_for_the_summary(capsys, in_tmp, monkeypatch):
    import safedrl.training

    def no_room(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(safedrl.training, "_save_summary", no_room)
    code, _, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "200", "--set",
                           "n_steps=64", "--out", "run", *TINY)
    assert code == 1
    assert one_line(err) == (
        "safedrl: error: disk full writing the summary: No space left on device; the run "
        "stopped, and 'run' keeps what was written: the checkpoint of step 200, no "
        "summary.json (no room left for it)")
    assert (in_tmp / "run" / "checkpoint.pt").is_file()


def test_disk_full_while_writing_a_comparison(capsys, in_tmp, monkeypatch):
    import safedrl.app.comparisons

    def no_room(summaries, path):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(safedrl.app.comparisons, "write_comparison_csv", no_room)
    code, _, err = run_cli(capsys, "compare", "cartpole", "--deciders", "rule", "--episodes",
                           "2", "--out", "cmp", "--quiet")
    assert code == 1
    assert one_line(err) == ("safedrl: error: disk full writing 'cmp/compare.csv': No space "
                             "left on device; what was written before is kept")


def _save(tmp_path, name="c.pt", **fields):
    from safedrl.checkpoint import FORMAT

    path = tmp_path / name
    torch.save({"format": FORMAT, **fields}, path)
    return str(path)


def _valid_fields(agent="dqn", env="cartpole"):
    from envs import make_env
    from safedrl.agents import AGENTS
    from safedrl.config import config_to_dict

    e = make_env(env)
    a = AGENTS[agent](e.observation_space, e.action_space)
    return {"agent": agent, "env": "safedrl/CartPoleSafe-v0",
            "config": json.dumps(config_to_dict(a.config)), "steps": 10,
            "state": a.state_dict()}


def test_crafted_checkpoints_are_one_line_each(capsys, in_tmp):
    good = _valid_fields()
    huge = {**good, "config": json.dumps({**json.loads(good["config"]),
                                          "topology": [60000, 60000, 60000]})}
    wide = {**good, "config": json.dumps({"topology": [10**12]})}
    nan = _valid_fields()
    with torch.no_grad():
        nan["state"]["modules"]["q"]["0.weight"].fill_(math.nan)
    cases = [
        ({"agent": "dqn"}, "is malformed: it has no 'env'"),
        ({**good, "config": "{not json"}, "is malformed: its config is not a JSON object"),
        ({**good, "config": "[1, 2]"}, "is malformed: its config is not a JSON object"),
        ({**good, "state": "weights"}, "is malformed: its 'state' is a str, not a dict"),
        ({**good, "state": {"modules": "q"}}, "its state holds no networks"),
        ({**good, "state": {"modules": {"q": {"0.weight": "w"}}}},
         "q.0.weight is a str, not a tensor"),
        ({**good, "steps": "ten"}, "its 'steps' is a str, not an int"),
        ({**good, "config": json.dumps({"lr": "fast"})},
         "is malformed: bad value 'fast' for config key 'lr'"),
        (huge, "lower topology"),
        (wide, "topology widths must be at most 65,536"),
        (nan, "holds non-finite values (NaN or inf) in q.0.weight: the run diverged"),
    ]
    for i, (fields, message) in enumerate(cases):
        path = _save(in_tmp, f"c{i}.pt", **fields)
        code, out, err = run_cli(capsys, "eval", path, "cartpole", "--episodes", "1", "--json")
        assert code == 2, (fields, err)
        assert message in one_line(err), (message, err)
        assert out == ""


def test_nan_weights_are_refused_on_a_continuous_env_too(capsys, in_tmp):
    # On Pendulum NaN weights used to print a bare NaN in --json, which is not JSON.
    fields = _valid_fields("ppo", "Pendulum-v1")
    with torch.no_grad():
        fields["state"]["modules"]["net"]["pi.0.bias"].fill_(math.inf)
    fields["env"] = "Pendulum-v1"
    path = _save(in_tmp, **fields)
    code, out, err = run_cli(capsys, "eval", path, "Pendulum-v1", "--episodes", "1", "--json")
    assert code == 2 and out == ""
    assert "holds non-finite values (NaN or inf) in net.pi.0.bias" in one_line(err)
