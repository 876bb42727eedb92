"""``--device``: bad names and a CUDA device this machine lacks are one line before anything is
written; the run records its device. The agents' own device tests are in
test_device_onpolicy.py and test_device_offpolicy.py."""

import json

import pytest
import torch

from safedrl.cli import main

NO_CUDA = "this machine has no CUDA device that torch"


def _cli(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("device, message", [
    ("tpu", "--device must be one of cpu, cuda, auto (or cuda:N), got 'tpu'"),
    ("cuda:x", "--device must be one of cpu, cuda, auto (or cuda:N), got 'cuda:x'"),
    pytest.param("cuda", NO_CUDA, marks=pytest.mark.skipif(torch.cuda.is_available(),
                                                           reason="a CUDA device is present")),
])
@pytest.mark.parametrize("command", ["train", "compare"])
def test_a_device_that_cannot_be_used_is_one_line(capsys, tmp_path, device, message, command):
    out = tmp_path / "out"
    argv = (["train", "dqn", "cartpole", "--steps", "100"] if command == "train" else
            ["compare", "cartpole", "--deciders", "dqn", "--train-steps", "100"])
    code, err = _cli(capsys, *argv, "--device", device, "--out", str(out))
    assert code == 2
    assert err.count("\n") == 1 and message in err
    assert not out.exists()


def test_the_run_records_its_device(capsys, tmp_path):
    out = tmp_path / "run"
    code, _ = _cli(capsys, "train", "dqn", "cartpole", "--steps", "64", "--device", "cpu",
                   "--set", "learning_starts=32", "--eval-episodes", "1", "--quiet",
                   "--no-tensorboard", "--out", str(out))
    assert code == 0
    assert json.loads((out / "config.json").read_text())["device"] == "cpu"
