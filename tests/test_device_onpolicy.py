"""PPO, TRPO, Safeguard and TRACE on a chosen device (issue 13, item 5).

The CPU is the default and is what runs here; the CUDA tests run only where torch sees a GPU.
A checkpoint made on either device loads on the other (tensors only, as the checkpoint file
holds them) and gives the same greedy actions.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
import torch
from toy_envs import drive

from envs import make_env
from safedrl.agents.base import Agent
from safedrl.agents.ppo import PPO, PPOConfig
from safedrl.agents.safeguard import Safeguard, SafeguardConfig
from safedrl.agents.trace import TRACE, TRACEConfig
from safedrl.agents.trpo import TRPO, TRPOConfig
from safedrl.app import prepare_run, train

# Small rollouts and segments, so that a few hundred steps hold several updates (TRACE's with
# replay too).
SMALL: dict[str, tuple[type[Agent], Any, dict[str, Any]]] = {
    "ppo": (PPO, PPOConfig, {"n_steps": 64, "batch_size": 32, "n_epochs": 2}),
    "trpo": (TRPO, TRPOConfig, {"n_steps": 64, "batch_size": 32, "n_critic_updates": 2}),
    "safeguard": (Safeguard, SafeguardConfig, {"n_steps": 64, "batch_size": 32,
                                               "n_epochs": 2}),
    "trace": (TRACE, TRACEConfig, {"n_steps": 16, "buffer_size": 256, "replay_start": 32,
                                   "batch_segments": 2, "replay_ratio": 2}),
}
AGENTS = list(SMALL)
STEPS = 300

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


def _build(name: str, device: str, seed: int = 0) -> tuple[Agent, Any]:
    cls, config, overrides = SMALL[name]
    env = make_env("cartpole")
    return cls(env.observation_space, env.action_space, config(**overrides), seed=seed,
               device=device), env


def _drive(agent: Agent, env: Any, steps: int, seed: int = 0) -> int:
    """act/observe as the training loop does; returns the number of updates seen."""
    updates = drive(agent, env, steps, seed)
    for logs in updates:
        # (the measured violation rate is NaN until an episode has finished)
        assert all(np.isfinite(v) for k, v in logs.items()
                   if k != "measured_violation_rate"), logs
    return len(updates)


def _observations(env: Any, n: int = 32) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    base = env.reset(seed=3)[0]
    return [(base + rng.normal(0.0, 0.5, base.shape)).astype(np.float32) for _ in range(n)]


def _logits(agent: Agent, obs: np.ndarray) -> torch.Tensor:
    """The greedy action's scores on the CPU: the policy's logits (cartpole is discrete)."""
    x = torch.as_tensor(obs).unsqueeze(0).to(agent.device)
    with torch.no_grad():
        if isinstance(agent, TRACE):
            return agent.policy.statistics(x)[0][0].cpu()
        return agent.net.dist(x).logits[0].cpu()


def _round_trip(state: dict[str, Any]) -> dict[str, Any]:
    """Through a checkpoint file's bytes, loaded as safedrl.checkpoint loads it."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, map_location="cpu", weights_only=True)


def _parameters(agent: Agent) -> list[torch.Tensor]:
    return [p for m in agent.modules().values() for p in m.parameters()]


@pytest.mark.parametrize("name", AGENTS)
def test_cpu_training_through_the_run(tmp_path, name):
    _, _, overrides = SMALL[name]
    result = train(prepare_run(name, "cartpole", STEPS, overrides=overrides, device="cpu",
                               out=tmp_path / "run", progress=False, tensorboard=False,
                               eval_every=STEPS, eval_episodes=1))
    agent = result.agent
    assert result.status == "finished"
    assert agent.device == torch.device("cpu")
    assert agent.updates > 0
    assert all(p.device.type == "cpu" for p in _parameters(agent))


@pytest.mark.parametrize("name", AGENTS)
def test_cpu_checkpoint_loads_into_another_agent(name):
    trained, env = _build(name, "cpu", seed=0)
    assert _drive(trained, env, STEPS) > 0
    fresh, _ = _build(name, "cpu", seed=1)  # other initial weights
    observations = _observations(env)
    fresh.load_state_dict(_round_trip(trained.state_dict()))
    for obs in observations:
        assert fresh.act(obs) == trained.act(obs)
        assert torch.equal(_logits(fresh, obs), _logits(trained, obs))
    # The optimizer state (Adam's moments) came along, and the update count.
    assert trained.updates == fresh.updates
    for key, opt in trained.optimizers().items():
        mine, theirs = opt.state_dict()["state"], fresh.optimizers()[key].state_dict()["state"]
        assert mine.keys() == theirs.keys() and mine
        for i, slots in mine.items():
            for slot, value in slots.items():
                assert torch.equal(torch.as_tensor(value), torch.as_tensor(theirs[i][slot]))


def test_auto_is_the_cpu_without_cuda():
    agent, _ = _build("ppo", "auto")
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert agent.device.type == expected
    assert all(p.device.type == expected for p in _parameters(agent))


@needs_cuda
@pytest.mark.parametrize("name", AGENTS)
def test_cuda_agent_trains_and_its_checkpoint_loads_on_the_cpu(name):
    agent, env = _build(name, "cuda")
    assert agent.device.type == "cuda"
    assert all(p.device.type == "cuda" for p in _parameters(agent))
    assert _drive(agent, env, STEPS) > 0
    assert all(p.device.type == "cuda" for p in _parameters(agent))
    for opt in agent.optimizers().values():
        for state in opt.state.values():
            assert all(v.device.type == "cuda" for v in state.values()
                       if isinstance(v, torch.Tensor) and v.dim() > 0)

    state = agent.state_dict()
    cpu_agent, _ = _build(name, "cpu", seed=1)
    # In memory (CUDA tensors into CPU modules) and through a checkpoint's bytes.
    for loaded in (state, _round_trip(state)):
        cpu_agent.load_state_dict(loaded)
        for p_cpu, p_gpu in zip(_parameters(cpu_agent), _parameters(agent), strict=True):
            assert p_cpu.device.type == "cpu"
            assert torch.equal(p_cpu, p_gpu.cpu())
        for obs in _observations(env):
            gpu_logits, cpu_logits = _logits(agent, obs), _logits(cpu_agent, obs)
            torch.testing.assert_close(cpu_logits, gpu_logits, rtol=1e-4, atol=1e-5)
            top2 = gpu_logits.topk(2).values
            if float(top2[0] - top2[1]) > 1e-4:  # not a tie up to rounding
                assert cpu_agent.act(obs) == agent.act(obs)

    # And back: a CPU checkpoint loads into a CUDA agent, which keeps training there.
    again, _ = _build(name, "cuda", seed=2)
    again.load_state_dict(_round_trip(cpu_agent.state_dict()))
    assert all(p.device.type == "cuda" for p in _parameters(again))
    assert _drive(again, env, STEPS // 2) > 0
