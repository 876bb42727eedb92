"""DQN and TD3 on a device (issue 13, item 5): they train on the CPU when asked for it by name,
train on CUDA with every network there, and a state dict crosses devices with the same greedy
actions."""

import numpy as np
import pytest
import torch
from toy_envs import drive

from envs import make_env
from safedrl.agents.dqn import DQN, DQNConfig
from safedrl.agents.td3 import TD3, TD3Config

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")

# Small networks and an early start, so a few hundred steps hold several updates.
CASES = {
    "dqn": (DQN, "cartpole", DQNConfig(topology=(32, 32), batch_size=32, learning_starts=64,
                                       train_freq=16, gradient_steps=4, buffer_size=1_000)),
    "td3": (TD3, "Pendulum-v1", TD3Config(topology=(32, 32), batch_size=32, learning_starts=64,
                                          buffer_size=1_000)),
}


def build(name: str, device: str, seed: int = 0):
    cls, env_name, config = CASES[name]
    env = make_env(env_name)
    return cls(env.observation_space, env.action_space, config, seed=seed, device=device), env


def run(agent, env, steps: int) -> list[dict[str, float]]:
    """``steps`` env steps of training; the update logs it returned."""
    updates = drive(agent, env, steps)
    env.close()
    return updates


def probe_observations(env, n: int = 8) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    shape = env.observation_space.shape
    return [rng.uniform(-0.5, 0.5, shape).astype(np.float32) for _ in range(n)]


def greedy(agent, observations: list[np.ndarray]) -> list:
    return [np.asarray(agent.act(o, explore=False)) for o in observations]


def assert_same_actions(a: list, b: list, across_devices: bool = False) -> None:
    """Equal actions. Across devices a continuous action may differ in the last bits (CUDA's
    and the CPU's float32 kernels round differently); a discrete one is the same action."""
    for x, y in zip(a, b, strict=True):
        if across_devices and x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)
        else:
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("name", sorted(CASES))
def test_trains_on_the_cpu_by_name(name):
    agent, env = build(name, "cpu")
    assert agent.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for m in agent.modules().values() for p in m.parameters())
    updates = run(agent, env, 300)
    assert updates, "no update in 300 steps"
    assert all(np.isfinite(v) for logs in updates for v in logs.values())


@pytest.mark.parametrize("name", sorted(CASES))
def test_cpu_state_dict_round_trip_gives_the_same_greedy_actions(name):
    trained, env = build(name, "cpu")
    run(trained, env, 200)
    fresh, probe_env = build(name, "cpu", seed=7)
    observations = probe_observations(probe_env)
    fresh.load_state_dict(trained.state_dict())
    assert_same_actions(greedy(fresh, observations), greedy(trained, observations))
    assert fresh.steps == trained.steps


@needs_cuda
@pytest.mark.parametrize("name", sorted(CASES))
def test_trains_on_cuda_and_its_state_dict_loads_on_the_cpu(name):
    agent, env = build(name, "cuda")
    assert agent.device.type == "cuda"
    for key, module in agent.modules().items():
        assert all(p.device.type == "cuda" for p in module.parameters()), key
        assert all(b.device.type == "cuda" for b in module.buffers()), key
    updates = run(agent, env, 300)
    assert updates, "no update in 300 steps"
    assert all(np.isfinite(v) for logs in updates for v in logs.values())
    for opt in agent.optimizers().values():
        for state in opt.state.values():
            assert all(t.device.type == "cuda" for t in state.values()
                       if isinstance(t, torch.Tensor))

    cpu_agent, probe_env = build(name, "cpu", seed=7)
    observations = probe_observations(probe_env)
    cpu_agent.load_state_dict(agent.state_dict())
    assert all(p.device.type == "cpu" for m in cpu_agent.modules().values()
               for p in m.parameters())
    assert_same_actions(greedy(cpu_agent, observations), greedy(agent, observations),
                        across_devices=True)
    # The optimizers' state came over too, so the CPU copy can go on training.
    assert run(cpu_agent, make_env(CASES[name][1]), 100)

    # And back: a CPU state dict on a CUDA-built agent.
    cuda_again, _ = build(name, "cuda", seed=3)
    cuda_again.load_state_dict(cpu_agent.state_dict())
    assert_same_actions(greedy(cuda_again, observations), greedy(cpu_agent, observations),
                        across_devices=True)
