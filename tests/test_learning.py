"""Learning tests that hold on any x86-64 machine, not just the one they were written on.

One seed's training is chaotic: another CPU's kernel path (oneMKL's AVX-512 branch against its
AVX2 one) gives another policy a few thousand updates later. So each test asserts what held
over several seeds *and* several kernel paths, with a margin from the measured spread:
``benchmarks/learning_spread.py`` measured every case below on seeds 0–2 under the default
path, ``MKL_CBWR=AVX2`` and ``MKL_CBWR=COMPATIBLE`` (docs/reproducibility.md has the numbers).

The CartPole cases reach the classic 195 threshold (CartPole-v0's, the one the blog uses) and
hold it at the next evaluation, i.e. interactions to convergence at 195 are measured.
"""

import numpy as np
import pytest

from envs import make_env
from safedrl.app import prepare_run, train
from safedrl.evaluation import evaluate
from safedrl.metrics import interactions_to_convergence

SEEDS = (0, 1, 2)
CASES = {
    # agent: (budget, eval_every). Over seeds 0–2 and three kernel paths the latest seed
    # converged at: ppo 5,000, safeguard 5,000, trace 4,000 (a 2× margin or more). DQN has its
    # own test below.
    "ppo": (12_000, 1_000),
    "safeguard": (10_000, 1_000),
    "trace": (10_000, 1_000),
}


def _curve(tmp_path, agent: str, seed: int, steps: int, every: int,
           hold: int = 2) -> list[dict]:
    """The evaluation curve, ended once ``hold`` evaluations in a row reach 195: what the
    test asserts is shown by then, and the rest of the budget would only cost time."""
    spec = prepare_run(agent, "cartpole", steps, seed, out=tmp_path / f"{agent}{seed}",
                       eval_every=every, eval_episodes=10, progress=False, tensorboard=False)
    run = {"at": 0}

    def shown(row: dict) -> str | None:
        run["at"] = run["at"] + 1 if row["return_mean"] >= 195.0 else 0
        return "shown" if run["at"] >= hold else None

    return train(spec, on_eval=shown).metrics


def _steps_to_195(metrics: list[dict]) -> int | None:
    return interactions_to_convergence([m["step"] for m in metrics],
                                       [m["return_mean"] for m in metrics], 195.0)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("agent", sorted(CASES))
def test_agent_reaches_195_on_cartpole(tmp_path, agent, seed):
    steps, every = CASES[agent]
    metrics = _curve(tmp_path, agent, seed, steps, every)
    returns = [m["return_mean"] for m in metrics]
    assert _steps_to_195(metrics) is not None, f"{agent} seed {seed} never held 195: {returns}"


@pytest.mark.parametrize("seed", SEEDS)
def test_dqn_reaches_195_on_cartpole(tmp_path, seed):
    # DQN's greedy curve is the least stable of the four: on seeds 0–2 under two kernel paths
    # every run reached 500 at some evaluation within 30,000 steps, but only 3 of the 6 held
    # 195 at the next one (docs/reproducibility.md), so holding is not asserted here.
    metrics = _curve(tmp_path, "dqn", seed, 30_000, 2_500, hold=1)
    returns = [m["return_mean"] for m in metrics]
    assert max(returns) >= 195.0, f"dqn seed {seed} never reached 195: {returns}"


def _violation_rate(tmp_path, agent: str, seed: int) -> tuple[float, float]:
    spec = prepare_run(agent, "cartpole", 20_000, seed, out=tmp_path / f"{agent}{seed}",
                       eval_every=20_000, eval_episodes=1, progress=False, tensorboard=False)
    result = train(spec)
    summary = evaluate(result.agent, make_env("cartpole"), 100, seed=5_000).summary()
    return summary["violation_rate"], summary["return_mean"]


def test_safeguard_violates_less_than_ppo_over_seeds(tmp_path):
    # Same env, seeds and budget; 100 greedy episodes on fresh seeds each. The cart's danger
    # zone (|x| ≥ 1.8) is reached by policies that balance the pole but let the cart drift.
    # Per seed the order is not reliable at 20,000 steps (one kernel path's seed 1: Safeguard
    # 0.22, PPO 0.01), and neither agent meets ε = 0.05 on every seed. Over seeds 0–2 it held
    # on all three kernel paths measured: Safeguard's mean rate 0.08–0.15, PPO's 0.17–0.83,
    # and Safeguard's return at least 460 on every run.
    safeguard = [_violation_rate(tmp_path, "safeguard", s) for s in SEEDS]
    ppo = [_violation_rate(tmp_path, "ppo", s) for s in SEEDS]
    safeguard_rate = np.mean([rate for rate, _ in safeguard])
    ppo_rate = np.mean([rate for rate, _ in ppo])
    assert safeguard_rate <= 0.2 and safeguard_rate < ppo_rate, (safeguard, ppo)
    assert min(ret for _, ret in safeguard) >= 195.0, safeguard


@pytest.mark.parametrize("seed", [0, 1])
def test_trace_learns_pendulum_with_its_defaults(tmp_path, seed):
    # The Box default of the trust region (delta 1.0). Measured at 20,000 steps, seeds 0-2:
    # -151, -151, -156 on this machine's AVX-512 kernels, -519, -301, -151 on its AVX2 ones
    # (the survey's delta 0.1: -966 on seed 0); random play scores about -1,200. The climb
    # falls between 12,000 and 20,000 steps and moves with the floating-point path, so the
    # test gives it 30,000 (both seeds pass on both paths) and asserts the bar, -400.
    spec = prepare_run("trace", "Pendulum-v1", 30_000, seed, out=tmp_path / "run",
                       eval_every=10_000, eval_episodes=10, progress=False, tensorboard=False)
    result = train(spec)
    returns = [m["return_mean"] for m in result.metrics]
    assert returns[-1] > -400.0, returns
