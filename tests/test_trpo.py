"""TRPO: the conjugate-gradient solve, the Fisher-vector product, the line search, learning,
checkpoints and Box actions."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from torch.func import functional_call

from envs import make_env
from safedrl.agents import AGENTS
from safedrl.agents import trpo as trpo_module
from safedrl.agents.trpo import (
    TRPO,
    TRPOConfig,
    conjugate_gradient,
    fisher_vector_product,
    line_search,
)
from safedrl.app import prepare_run, train
from safedrl.checkpoint import load_agent, save_checkpoint
from safedrl.config import apply_overrides, config_to_dict
from safedrl.errors import UsageError
from safedrl.metrics import interactions_to_convergence


def _spd(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(n, n, generator=g, dtype=torch.float64)
    return m @ m.T + n * torch.eye(n, dtype=torch.float64)


# -- conjugate gradient ---------------------------------------------------------------------------

def test_conjugate_gradient_matches_a_direct_solve():
    a = _spd(30, 0)
    b = torch.randn(30, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iters=30, residual_tol=0.0)
    torch.testing.assert_close(x, torch.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
    # Ten iterations, TRPO's budget, already land close on this well-conditioned system.
    x10 = conjugate_gradient(lambda v: a @ v, b, iters=10)
    assert torch.linalg.norm(a @ x10 - b) < 1e-3 * torch.linalg.norm(b)


def test_conjugate_gradient_stops_once_the_residual_is_small():
    # Three distinct eigenvalues: exact in three iterations, so it must stop there.
    q, _ = torch.linalg.qr(torch.randn(12, 12, generator=torch.Generator().manual_seed(2),
                                       dtype=torch.float64))
    eig = torch.tensor([1.0, 2.0, 5.0] * 4, dtype=torch.float64)
    a = q @ torch.diag(eig) @ q.T
    b = torch.randn(12, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    calls = []

    def fvp(v):
        calls.append(1)
        return a @ v

    x = conjugate_gradient(fvp, b, iters=10, residual_tol=1e-20)
    assert len(calls) == 3
    torch.testing.assert_close(x, torch.linalg.solve(a, b))
    assert torch.count_nonzero(conjugate_gradient(fvp, torch.zeros(12, dtype=torch.float64),
                                                  iters=10)) == 0


# -- Fisher-vector product ------------------------------------------------------------------------

def _tiny_agent(action_space: gym.Space) -> TRPO:
    torch.manual_seed(0)
    agent = TRPO(gym.spaces.Box(-1, 1, (3,)), action_space, TRPOConfig(topology=(5,)), seed=0)
    agent.net.double()
    with torch.no_grad():  # a policy far from uniform, so the Fisher is not near-degenerate
        for p in agent.actor_params:
            p.add_(torch.randn_like(p))
    return agent


def _flat_policy(agent: TRPO):
    """The policy's outputs as a function of one flat parameter vector."""
    names = [n for n, _ in agent.net.pi.named_parameters()]
    shapes = [p.shape for p in agent.actor_params]
    sizes = [p.numel() for p in agent.actor_params]

    def outputs(theta: torch.Tensor, obs: torch.Tensor):
        parts = [c.view(s) for c, s in zip(torch.split(theta, sizes), shapes, strict=True)]
        weights = dict(zip(names, parts[:len(names)], strict=True))
        out = functional_call(agent.net.pi, weights, (obs,))
        return out, (parts[len(names)] if len(parts) > len(names) else None)

    theta0 = torch.cat([p.detach().reshape(-1) for p in agent.actor_params])
    return outputs, theta0


@pytest.mark.parametrize("space", [gym.spaces.Discrete(3), gym.spaces.Box(-1, 1, (2,))],
                         ids=["discrete", "box"])
def test_fisher_vector_product_matches_the_explicit_kl_hessian(space):
    agent = _tiny_agent(space)
    obs = torch.randn(16, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    outputs, theta0 = _flat_policy(agent)
    with torch.no_grad():
        old_out, old_log_std = outputs(theta0, obs)

    def mean_kl(theta):  # KL(π_old ‖ π_θ), written out by hand
        out, log_std = outputs(theta, obs)
        if log_std is None:
            p_old = old_out.softmax(-1)
            return (p_old * (old_out.log_softmax(-1) - out.log_softmax(-1))).sum(-1).mean()
        var_old, var = (2 * old_log_std).exp(), (2 * log_std).exp()
        kl = log_std - old_log_std + (var_old + (old_out - out) ** 2) / (2 * var) - 0.5
        return kl.sum(-1).mean()

    hessian = torch.autograd.functional.hessian(mean_kl, theta0)
    damping = 0.1
    with torch.no_grad():
        old = agent.net.dist(obs)
    fvp = fisher_vector_product(agent._kl(old, agent.net.dist(obs)), agent.actor_params,
                                damping)
    n = theta0.numel()
    columns = torch.stack([fvp(e) for e in torch.eye(n, dtype=torch.float64)], dim=1)
    torch.testing.assert_close(columns, hessian + damping * torch.eye(n, dtype=torch.float64))

    if agent.net.discrete:
        # At θ_old the KL Hessian is the Fisher information E_s Σ_a π(a|s) ∇log π ∇log πᵀ.
        jac = torch.autograd.functional.jacobian(
            lambda th: outputs(th, obs)[0].log_softmax(-1), theta0)  # (states, actions, n)
        probs = old_out.softmax(-1)
        fisher = torch.einsum("sa,sap,saq->pq", probs, jac, jac) / len(obs)
        torch.testing.assert_close(hessian, fisher)


# -- line search ----------------------------------------------------------------------------------

def test_line_search_backtracks_until_the_measured_kl_fits():
    tried = []

    def evaluate(fraction):  # a surrogate that grows along the step, a KL 4× the budget at 1
        tried.append(fraction)
        return fraction, 0.04 * fraction**2

    result = line_search(evaluate, target_kl=0.01, max_steps=10, shrink=0.8)
    # KL at 1, 0.8, 0.64, 0.512 is .04, .0256, .0164, .0105: all rejected; 0.4096 gives .0067.
    assert result.accepted and result.steps == 5
    assert result.fraction == pytest.approx(0.8**4)
    assert result.kl == pytest.approx(0.04 * 0.8**8) and result.kl <= 0.01
    assert tried == pytest.approx([0.8**k for k in range(5)])

    short = line_search(evaluate, target_kl=0.01, max_steps=4, shrink=0.8)
    assert not short.accepted and short.fraction == 0.0 and short.steps == 4
    worse = line_search(lambda f: (-f, 0.0), target_kl=0.01, max_steps=10, shrink=0.5)
    assert not worse.accepted  # inside the trust region but the surrogate does not improve


def _batch(agent: TRPO, n: int = 256):
    rng = np.random.default_rng(5)
    obs = torch.as_tensor(rng.normal(size=(n, 4)).astype(np.float32))
    with torch.no_grad():
        actions, _ = agent.net.sample(obs)
    adv = torch.as_tensor(rng.normal(size=n).astype(np.float32))
    return obs, actions, (adv - adv.mean()) / adv.std()


def _policy_kl(agent: TRPO, before: dict, obs: torch.Tensor) -> float:
    """KL(π_before ‖ π_now), with the old policy rebuilt in a fresh copy of the network."""
    old = TRPO(agent.observation_space, agent.action_space, agent.config)
    old.net.load_state_dict(before)
    with torch.no_grad():
        return float(agent._kl(old.net.dist(obs), agent.net.dist(obs)))


def test_line_search_rejects_a_natural_step_that_breaks_the_trust_region(monkeypatch):
    # Underestimating the curvature 100× makes the full step 10× too long: its measured KL is
    # about 100 × target_kl, which the line search must refuse.
    real = trpo_module.fisher_vector_product

    def flattened(kl, params, damping):
        fvp = real(kl, params, damping)
        return lambda v: fvp(v) / 100.0

    monkeypatch.setattr(trpo_module, "fisher_vector_product", flattened)
    env = gym.make("CartPole-v1")
    one_try = TRPO(env.observation_space, env.action_space, TRPOConfig(line_search_steps=1),
                   seed=0)
    obs, actions, adv = _batch(one_try)
    before = {k: v.clone() for k, v in one_try.net.state_dict().items()}
    logs = one_try.policy_step(obs, actions, adv)
    assert logs["line_search_accepted"] == 0.0 and logs["kl"] == 0.0
    assert all(torch.equal(before[k], v) for k, v in one_try.net.state_dict().items())

    patient = TRPO(env.observation_space, env.action_space,
                   TRPOConfig(line_search_steps=10, line_search_shrink=0.5), seed=0)
    patient.net.load_state_dict(before)
    logs = patient.policy_step(obs, actions, adv)
    assert logs["line_search_accepted"] == 1.0 and logs["line_search_steps"] > 1
    assert logs["step_fraction"] == pytest.approx(0.5 ** (logs["line_search_steps"] - 1))
    assert 0.0 < logs["kl"] <= patient.config.target_kl
    assert _policy_kl(patient, before, obs) == pytest.approx(logs["kl"], rel=1e-5)
    assert logs["surrogate_improvement"] > 0.0


def test_an_accepted_step_keeps_the_kl_and_improves_the_surrogate():
    env = gym.make("CartPole-v1")
    agent = TRPO(env.observation_space, env.action_space, seed=0)
    obs, actions, adv = _batch(agent)
    before = {k: v.clone() for k, v in agent.net.state_dict().items()}
    logs = agent.policy_step(obs, actions, adv)
    assert logs["line_search_accepted"] == 1.0
    kl = _policy_kl(agent, before, obs)
    assert 0.0 < kl <= agent.config.target_kl
    assert logs["kl"] == pytest.approx(kl, rel=1e-5)
    # The quadratic model aims the full step at the KL budget, so it lands near it.
    assert kl > 0.3 * agent.config.target_kl
    assert 0.0 < logs["surrogate_improvement"] <= 2 * logs["expected_improvement"]
    critic = dict(agent.net.v.named_parameters())
    assert all(torch.equal(before[f"v.{k}"], p) for k, p in critic.items())  # actor only


# -- the agent in the training loop ---------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trpo_reaches_195_on_cartpole(tmp_path, seed):
    # The defaults (sb3-contrib's, rollouts of 2,048 steps) need no tuning: seeds 0–2 held 195
    # from 8,192, 4,096 and 6,144 steps on all three kernel paths measured
    # (benchmarks/learning_spread.py); six rollouts leave one more to spare.
    spec = prepare_run("trpo", "cartpole", 12_288, seed, out=tmp_path / "run", eval_every=2_048,
                       eval_episodes=10, progress=False, tensorboard=False)
    result = train(spec)
    returns = [m["return_mean"] for m in result.metrics]
    steps_to = interactions_to_convergence([m["step"] for m in result.metrics], returns, 195.0)
    assert steps_to is not None, f"trpo seed {seed} never held 195: eval returns {returns}"
    assert result.agent.updates == 6


def test_update_logs_what_the_issue_asks_for():
    env = make_env("cartpole")
    agent = TRPO(env.observation_space, env.action_space, TRPOConfig(n_steps=256), seed=0)
    obs, _ = env.reset(seed=0)
    logs: dict[str, float] = {}
    while not logs:
        action = agent.act(obs, explore=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        logs = agent.observe(obs, action, float(reward), float(info["cost"]), next_obs,
                             terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    assert {"surrogate_improvement", "expected_improvement", "kl", "line_search_steps",
            "line_search_accepted", "step_fraction", "value_loss", "cost_value_loss", "entropy",
            "cost_advantage_mean"} <= set(logs)
    assert logs["kl"] <= agent.config.target_kl
    assert 0.0 < logs["entropy"] <= np.log(2) + 1e-6
    assert logs["value_loss"] > 0.0 and agent.updates == 1 and agent.buffer.pos == 0


def test_checkpoint_round_trip_restores_decisions_critic_optimizer_and_counters(tmp_path):
    env = make_env("cartpole")
    agent = TRPO(env.observation_space, env.action_space, TRPOConfig(n_steps=64, batch_size=32),
                 seed=1)
    obs, _ = env.reset(seed=1)
    for _ in range(128):  # two updates, so the critic's Adam has state worth keeping
        action = agent.act(obs, explore=True)
        next_obs, reward, terminated, truncated, info = env.step(action)
        agent.observe(obs, action, float(reward), 0.0, next_obs, terminated, truncated)
        obs = env.reset()[0] if terminated or truncated else next_obs
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, agent="trpo", env="safedrl/CartPoleSafe-v0",
                    config=config_to_dict(agent.config), state=agent.state_dict(), steps=128)
    restored, payload = load_agent(path, env.observation_space, env.action_space, "trpo")
    assert isinstance(restored, TRPO) and payload["steps"] == 128
    assert restored.config == agent.config and restored.updates == agent.updates == 2
    probe = np.random.default_rng(0).normal(size=(200, 4)).astype(np.float32)
    assert [agent.act(o) for o in probe] == [restored.act(o) for o in probe]
    for a, b in zip(agent.net.state_dict().values(), restored.net.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    saved, loaded = agent.optimizer.state_dict(), restored.optimizer.state_dict()
    assert saved["state"] and saved["state"].keys() == loaded["state"].keys()
    for key, value in saved["state"].items():
        assert torch.equal(value["exp_avg_sq"], loaded["state"][key]["exp_avg_sq"])


def test_trpo_with_box_actions_keeps_actions_in_bounds_and_moves_its_std(tmp_path):
    spec = prepare_run("trpo", "Pendulum-v1", 512, seed=0,
                       overrides={"n_steps": "128", "batch_size": "64", "n_critic_updates": "2"},
                       out=tmp_path / "run", eval_every=256, eval_episodes=1, progress=False,
                       tensorboard=False)
    result = train(spec)
    agent = result.agent
    assert isinstance(agent, TRPO) and not agent.net.discrete and agent.updates == 4
    assert any(p is agent.net.log_std for p in agent.actor_params)
    assert not torch.equal(agent.net.log_std.detach(), torch.zeros(1))
    rng = np.random.default_rng(0)
    for _ in range(100):
        a = agent.act(rng.normal(size=3).astype(np.float32) * 5, explore=True)
        assert a.shape == (1,) and -2.0 <= a[0] <= 2.0
    assert np.isfinite(result.metrics[-1]["return_mean"])


def test_sampling_is_the_distributions_arithmetic():
    """ActorCritic.sample skips torch.distributions for speed; it must not change a bit."""
    for space in (gym.spaces.Discrete(3), gym.spaces.Box(-2, 2, (2,))):
        agent = TRPO(gym.spaces.Box(-1, 1, (4,)), space, seed=0)
        obs = torch.randn(32, 4, generator=torch.Generator().manual_seed(6))
        with torch.no_grad():
            torch.manual_seed(7)
            fast_actions, fast_log_probs = agent.net.sample(obs)
            torch.manual_seed(7)
            d = agent.net.dist(obs)
            actions = d.sample()
            log_probs = agent.net.log_prob(d, actions)
        assert torch.equal(fast_actions, actions) and torch.equal(fast_log_probs, log_probs)


def test_registry_config_checks_and_unsupported_spaces():
    assert AGENTS["trpo"] is TRPO
    cfg = apply_overrides(TRPOConfig(), {"cg_iters": "15", "line_search_shrink": "0.5"})
    assert cfg.cg_iters == 15 and cfg.line_search_shrink == 0.5
    assert (TRPOConfig().cg_iters, TRPOConfig().cg_damping, TRPOConfig().target_kl) == (10, 0.1,
                                                                                       0.01)
    for bad in ({"line_search_shrink": "1.0"}, {"target_kl": "0"}, {"cg_iters": "0"},
                {"batch_size": "4096"}):
        with pytest.raises(UsageError):
            apply_overrides(TRPOConfig(), bad)
    assert "Discrete or Box" in TRPO.unsupported(gym.spaces.Box(-1, 1, (2,)),
                                                 gym.spaces.MultiBinary(3))
