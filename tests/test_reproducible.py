"""``safedrl --reproducible``: pinned kernel paths, recorded in the run folder, and the same
weights as a CPU that only has AVX2 would train."""

import json
import os
import subprocess
import sys

import torch

from safedrl import reproducible
from safedrl.cli import main

# What an AVX2-only CPU picks by itself: every library capped at AVX2.
AVX2_ONLY_CPU = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
                 "ONEDNN_MAX_CPU_ISA": "AVX2",
                 "NPY_DISABLE_CPU_FEATURES": reproducible.PINNED["NPY_DISABLE_CPU_FEATURES"]}


def _train(tmp_path, name: str, flags: list[str], extra_env: dict[str, str]) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in (*reproducible.PINNED, *AVX2_ONLY_CPU, reproducible.ENV_FLAG)}
    env.update(extra_env)
    out = tmp_path / name
    # 3,000 PPO steps: enough updates that oneMKL's AVX-512 and AVX2 branches give other
    # weights (benchmarks/kernel_paths.py).
    done = subprocess.run([sys.executable, "-m", "safedrl.cli", *flags, "train", "ppo",
                           "cartpole", "--steps", "3000", "--quiet", "--no-tensorboard",
                           "--out", str(out)], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    state = torch.load(out / "checkpoint.pt", weights_only=True)["state"]
    return {"config": json.loads((out / "config.json").read_text()), "state": state}


def _tensors(state, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint's state, by its dotted path."""
    if isinstance(state, torch.Tensor):
        return {prefix: state}
    items = state.items() if isinstance(state, dict) else enumerate(state) \
        if isinstance(state, (list, tuple)) else []
    out: dict[str, torch.Tensor] = {}
    for key, value in items:
        out.update(_tensors(value, f"{prefix}.{key}"))
    return out


def _same_weights(a, b) -> bool:
    ta, tb = _tensors(a), _tensors(b)
    return len(ta) > 0 and ta.keys() == tb.keys() and all(torch.equal(ta[k], tb[k]) for k in ta)


def test_pinned_run_matches_an_avx2_only_cpu_and_says_so(tmp_path):
    pinned = _train(tmp_path, "pinned", ["--reproducible"], {})
    avx2_cpu = _train(tmp_path, "avx2cpu", [], {**AVX2_ONLY_CPU, "SAFEDRL_REPRODUCIBLE": "1"})
    kernels = pinned["config"]["kernels"]
    assert kernels["pinned"] and kernels["mkl_cbwr"] == "AVX2", kernels
    assert avx2_cpu["config"]["kernels"]["pinned"]
    assert _same_weights(pinned["state"], avx2_cpu["state"])


def test_an_unpinned_run_records_its_kernels(tmp_path):
    plain = _train(tmp_path, "plain", [], {})
    kernels = plain["config"]["kernels"]
    assert not kernels["pinned"] and kernels["mkl_cbwr"] is None
    # The child ran with no pins; this process may have some (the suite under another path).
    assert isinstance(kernels["aten_capability"], str) and kernels["aten_capability"]
    assert kernels["cpu"]


def test_pinning_after_torch_is_imported_is_one_line(capsys, monkeypatch):
    for key in (*reproducible.PINNED, reproducible.ENV_FLAG):
        monkeypatch.delenv(key, raising=False)
    assert main(["--reproducible", "list"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already imported" in err and "SAFEDRL_REPRODUCIBLE" in err
    assert not reproducible.is_pinned()
