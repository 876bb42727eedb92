"""The KL divergence between two policies' action distributions, per state.

Categoricals are compared through their log-probabilities, Σ p (log p − log q). torch's
``kl_divergence`` returns inf wherever q's probability underflows to 0 in float32 (a logit gap
past about 104) although the divergence is finite there, and its gradient is then not: a
policy that has become nearly deterministic (TRACE's on the highway, after 420k-520k steps)
would read as infinitely far from its average, and a trust-region step that makes one action
that improbable would be rejected however little probability the old policy gave it.
"""

from __future__ import annotations

import torch
from torch.distributions import Categorical, Distribution, kl_divergence


def policy_kl(p: Distribution, q: Distribution) -> torch.Tensor:
    """KL(p ‖ q) per state: over a categorical's actions, or summed over a diagonal Gaussian's
    dimensions (as the agents' Gaussians are independent per dimension)."""
    if isinstance(p, Categorical):
        return (p.probs * (p.logits - q.logits)).sum(-1)
    return kl_divergence(p, q).sum(-1)
