"""Learning tests: fixed seeds and small budgets that pass deterministically on the CPU.

Each asserts that the agent reaches CartPole's classic 195 threshold (CartPole-v0's, the one the
blog uses) and holds it for the next evaluation too, i.e. that interactions to convergence at
195 are measured within the budget.
"""

import pytest

from envs import make_env
from safedrl.evaluation import evaluate
from safedrl.metrics import interactions_to_convergence
from safedrl.training import prepare_run, train

CASES = {
    # agent: (budget, seed, eval_every, overrides)
    "dqn": (30_000, 0, 2_500, {}),
    "ppo": (12_000, 0, 1_000, {}),
    "safeguard": (10_000, 0, 1_000, {}),
    "trace": (10_000, 0, 1_000, {}),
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


def _final_violation_rate(tmp_path, agent: str, steps: int) -> tuple[float, float]:
    spec = prepare_run(agent, "cartpole", steps, 0, out=tmp_path / agent, eval_every=steps,
                       eval_episodes=1, progress=False, tensorboard=False, env_maker=make_env)
    result = train(spec)
    env = make_env("cartpole")
    summary = evaluate(result.agent, env, 100, seed=5_000).summary()
    return summary["violation_rate"], summary["return_mean"]


def test_safeguard_meets_the_chance_constraint_where_ppo_does_not(tmp_path):
    # Same env, seed and budget; 100 greedy episodes on fresh seeds. The cart's danger zone
    # (|x| ≥ 1.8) is reached by policies that balance the pole but let the cart drift.
    safeguard_rate, safeguard_return = _final_violation_rate(tmp_path, "safeguard", 20_000)
    ppo_rate, _ = _final_violation_rate(tmp_path, "ppo", 20_000)
    assert safeguard_rate <= 0.05 < ppo_rate, (safeguard_rate, ppo_rate)
    assert safeguard_return >= 195.0


def test_trace_learns_pendulum(tmp_path):
    # Continuous actions: no entropy bonus (it pushes a Gaussian's std up on a task that needs a
    # precise torque) and twice ACER's replay ratio; with the defaults seed 0 is at -494 after
    # 40,000 steps, with these at -183 after 24,000.
    spec = prepare_run("trace", "Pendulum-v1", 30_000, 0,
                       overrides={"ent_coef": 0.0, "replay_ratio": 8}, out=tmp_path / "run",
                       eval_every=10_000, eval_episodes=10, progress=False, tensorboard=False,
                       env_maker=make_env)
    result = train(spec)
    returns = [m["return_mean"] for m in result.metrics]
    assert returns[-1] > -400.0, returns
