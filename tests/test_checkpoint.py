import numpy as np
import pytest
import torch

from envs import make_env
from safedrl.agents import AGENTS
from safedrl.checkpoint import FORMAT, load_agent, load_checkpoint, save_checkpoint
from safedrl.config import config_to_dict
from safedrl.errors import UsageError


def _save(agent, path, name):
    save_checkpoint(path, agent=name, env="safedrl/CartPoleSafe-v0",
                    config=config_to_dict(agent.config), state=agent.state_dict(), steps=123)


@pytest.mark.parametrize("name", ["dqn", "ppo"])
def test_round_trip_restores_the_same_decisions(tmp_path, name):
    env = make_env("cartpole")
    agent = AGENTS[name](env.observation_space, env.action_space, AGENTS[name].Config(), seed=1)
    # Perturb the weights so a fresh agent would decide differently.
    with torch.no_grad():
        for module in agent.modules().values():
            for p in module.parameters():
                p.add_(torch.randn_like(p))
    path = tmp_path / "ckpt.pt"
    _save(agent, path, name)
    restored, payload = load_agent(path, env.observation_space, env.action_space)
    assert payload["agent"] == name and payload["steps"] == 123
    obs = np.random.default_rng(0).normal(size=(200, 4)).astype(np.float32)
    assert [agent.act(o) for o in obs] == [restored.act(o) for o in obs]
    for key, module in agent.modules().items():
        for a, b in zip(module.state_dict().values(),
                        restored.modules()[key].state_dict().values(), strict=True):
            assert torch.equal(a, b)


def test_checkpoint_is_loadable_with_weights_only(tmp_path):
    env = make_env("cartpole")
    agent = AGENTS["dqn"](env.observation_space, env.action_space)
    _save(agent, tmp_path / "c.pt", "dqn")
    payload = torch.load(tmp_path / "c.pt", weights_only=True)
    assert payload["format"] == FORMAT
    assert not list(tmp_path.glob(".ckpt-*"))  # the temporary file was renamed away


def test_missing_truncated_foreign_and_other_agent(tmp_path):
    env = make_env("cartpole")
    agent = AGENTS["dqn"](env.observation_space, env.action_space)
    path = tmp_path / "c.pt"
    _save(agent, path, "dqn")
    with pytest.raises(UsageError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    truncated = tmp_path / "t.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(UsageError, match="unreadable"):
        load_checkpoint(truncated)
    foreign = tmp_path / "f.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(UsageError, match="not a safedrl checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(UsageError, match="holds a dqn agent, not ppo"):
        load_checkpoint(path, expected_agent="ppo")


def test_checkpoint_of_another_env_does_not_fit(tmp_path):
    env = make_env("cartpole")
    agent = AGENTS["ppo"](env.observation_space, env.action_space)
    _save(agent, tmp_path / "c.pt", "ppo")
    other = make_env("Acrobot-v1")
    with pytest.raises(UsageError, match="does not fit this env"):
        load_agent(tmp_path / "c.pt", other.observation_space, other.action_space)


def test_a_full_disk_reaches_the_caller_as_enospc(tmp_path, monkeypatch):
    # torch.save turns a failed write into a RuntimeError without errno; the checkpoint is
    # serialised first, so the OSError of the write itself is what the caller sees.
    import errno
    import io

    import safedrl.checkpoint as checkpoint

    class FullFile(io.BytesIO):
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

    def fdopen(fd, mode="r", *args, **kwargs):
        checkpoint.os.close(fd)
        return FullFile()

    monkeypatch.setattr(checkpoint.os, "fdopen", fdopen)
    with pytest.raises(OSError) as caught:
        save_checkpoint(tmp_path / "c.pt", agent="dqn", env="CartPole-v1", config={},
                        state={"w": torch.zeros(3)}, steps=1)
    assert caught.value.errno == errno.ENOSPC
    assert not list(tmp_path.iterdir())  # the temporary file is gone too


def test_a_checkpoint_before_the_first_multiplier_update_evaluates(tmp_path):
    # Safeguard's PID multiplier marks "not measured yet" with NaN in its extra state: that is
    # no divergence, and the checkpoint of so short a run must load (the weights are finite).
    from safedrl.app import evaluate_decider, prepare_run, train

    run = train(prepare_run("safeguard", "cartpole", 300, 0, out=tmp_path / "r",
                            progress=False, tensorboard=False))
    assert run.status == "finished"
    result = evaluate_decider(str(tmp_path / "r" / "checkpoint.pt"), "cartpole", episodes=2)
    assert result.summary(0.05)["episodes"] == 2
