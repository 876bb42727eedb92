"""One seed reaches torch, numpy and Python's random module."""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_everything(seed: int) -> np.random.Generator:
    """Seed the global generators and return a fresh numpy Generator for the caller's own use."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def single_thread_torch() -> None:
    """Small MLPs on the CPU run fastest on one thread; parallelism comes from processes."""
    torch.set_num_threads(1)
