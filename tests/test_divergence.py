"""The policies' KL divergence, where torch's reads inf and where it agrees with torch's."""

import pytest
import torch
from torch.distributions import Categorical, Normal, kl_divergence
from toy_envs import Ledge, drive

from safedrl.agents.trace import TRACE, TRACEConfig
from safedrl.divergence import policy_kl


def test_a_nearly_deterministic_policy_is_finitely_far_from_its_average():
    average = torch.tensor([[0.0, 1.0, 2.0]], requires_grad=True)
    current = torch.tensor([[0.0, -200.0, 2.0]], requires_grad=True)  # p(1) underflows to 0
    p, q = Categorical(logits=average), Categorical(logits=current)
    assert q.probs[0, 1] == 0.0 and torch.isinf(kl_divergence(p, q)).all()
    kl = policy_kl(p, q)
    # Σ p̄ (log p̄ − log p) in float64 from the same logits.
    lp = torch.log_softmax(average.detach().double(), -1)
    lq = torch.log_softmax(current.detach().double(), -1)
    assert float(kl.detach()) == pytest.approx(float((lp.exp() * (lp - lq)).sum()), rel=1e-6)
    (grad,) = torch.autograd.grad(kl.sum(), current)
    # d KL / d logits_q = softmax(q) − p̄: finite, and pulls the starved action back up.
    assert torch.isfinite(grad).all()
    assert torch.allclose(grad, q.probs.detach() - p.probs.detach(), atol=1e-6)


def test_it_is_torchs_wherever_torchs_is_finite():
    torch.manual_seed(0)
    a, b = torch.randn(64, 5), torch.randn(64, 5)
    assert torch.allclose(policy_kl(Categorical(logits=a), Categorical(logits=b)),
                          kl_divergence(Categorical(logits=a), Categorical(logits=b)))
    mu, nu = torch.randn(64, 3), torch.randn(64, 3)
    s, t = torch.rand(64, 3) + 0.1, torch.rand(64, 3) + 0.1
    assert torch.allclose(policy_kl(Normal(mu, s), Normal(nu, t)),
                          kl_divergence(Normal(mu, s), Normal(nu, t)).sum(-1))


def test_traces_trust_region_reads_a_finite_kl_from_a_collapsed_policy():
    # The highway's two TRACE runs stopped at 418k and 516k steps on "non-finite
    # kl_to_average (inf)": their policies' logit gaps had passed float32's exp range.
    ledge = Ledge()
    agent = TRACE(ledge.observation_space, ledge.action_space,
                  TRACEConfig(n_steps=20, replay_start=20), seed=0)
    with torch.no_grad():  # one action e^300 times likelier than the others, past float32
        agent.policy.net[-1].bias.copy_(torch.tensor([0.0, 300.0, 0.0]))
    logs = drive(agent, ledge, 200, seed=0)
    assert logs and all(torch.isfinite(torch.tensor(row["kl_to_average"])) for row in logs)
    assert logs[0]["kl_to_average"] > 10.0  # far from its average (made before the bias)
