import os

import pytest
import torch

# Small MLPs on the CPU: one thread, as the package itself does (docs/design.md).
torch.set_num_threads(1)
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run a test from an empty working folder (run folders land under it)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path
