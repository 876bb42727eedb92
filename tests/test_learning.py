"""Learning tests: fixed seeds and small budgets that pass deterministically on the CPU.

Each asserts that the agent reaches CartPole's classic 195 threshold (CartPole-v0's, the one the
blog uses) and holds it for the next evaluation too, i.e. that interactions to convergence at
195 are measured within the budget.
"""

import pytest

from envs import make_env
from safedrl.metrics import interactions_to_convergence
from safedrl.training import prepare_run, train

CASES = {
    # agent: (budget, seed, eval_every, overrides)
    "dqn": (30_000, 0, 2_500, {}),
    "ppo": (12_000, 0, 1_000, {}),
}


@pytest.mark.parametrize("agent", sorted(CASES))
def test_agent_reaches_195_on_cartpole(tmp_path, agent):
    steps, seed, every, overrides = CASES[agent]
    spec = prepare_run(agent, "cartpole", steps, seed, overrides=overrides, out=tmp_path / "run",
                       eval_every=every, eval_episodes=10, progress=False, tensorboard=False, env_maker=make_env)
    result = train(spec)
    returns = [m["return_mean"] for m in result.metrics]
    steps_to = interactions_to_convergence([m["step"] for m in result.metrics], returns, 195.0)
    assert steps_to is not None, f"{agent} never held 195: eval returns {returns}"
    assert steps_to <= steps
    assert max(returns) >= 195.0
