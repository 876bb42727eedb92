"""The constraint machinery of Safeguard and TRACE, each against a hand computation."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from toy_envs import Indifferent, Ledge, train_on

from safedrl.agents.safeguard import Safeguard, SafeguardConfig
from safedrl.agents.trace import TRACE, TRACEConfig, project_trust_region, vtrace
from safedrl.app import prepare_run, train
from safedrl.buffers import compute_indicator_gae
from safedrl.checkpoint import load_agent, save_checkpoint
from safedrl.config import config_to_dict
from safedrl.evaluation import evaluate
from safedrl.json_io import to_json
from safedrl.lagrange import PIDLagrangian
from safedrl.safety import ViolationIndicator
from safedrl.seeding import seed_everything
from safedrl.shield import Shield
from safedrl.training import build_config

# --- PID Lagrangian -----------------------------------------------------------------------


def test_pid_multiplier_follows_the_hand_computation():
    pid = PIDLagrangian(kp=1.0, ki=0.5, kd=0.0, limit=0.05)
    # cost 0.5: Δ = 0.45, I = 0.45, λ = 0.45 + 0.225
    assert pid.update(0.5) == pytest.approx(0.675)
    assert pid.update(0.5) == pytest.approx(0.45 + 0.5 * 0.9)
    # cost 0: Δ = −0.05, I = 0.85, λ = −0.05 + 0.425
    assert pid.update(0.0) == pytest.approx(0.375)


def test_pid_multiplier_and_integral_never_go_negative():
    pid = PIDLagrangian(kp=1.0, ki=0.5, limit=0.05)
    pid.update(0.3)
    values = [pid.update(0.0) for _ in range(40)]
    assert min(values) == 0.0 and all(v >= 0.0 for v in values)
    assert pid.integral == 0.0  # floored, not wound up below zero
    assert PIDLagrangian(kp=5.0, ki=0.0).update(0.0) == 0.0  # Δ < 0 alone gives λ = 0


def test_pid_derivative_reacts_only_to_a_rising_cost():
    pid = PIDLagrangian(kp=0.0, ki=0.0, kd=2.0, limit=0.05)
    assert pid.update(0.1) == 0.0  # no previous cost yet
    assert pid.update(0.3) == pytest.approx(0.4)  # rose by 0.2
    assert pid.update(0.1) == 0.0  # falling: no push either way


def test_pid_state_round_trip_and_checks():
    pid = PIDLagrangian(kp=0.5, ki=0.2, kd=0.1, smoothing_p=0.5)
    for c in (0.2, 0.4, 0.1):
        pid.update(c)
    twin = PIDLagrangian(kp=0.5, ki=0.2, kd=0.1, smoothing_p=0.5)
    twin.load(pid.state())
    assert twin.update(0.3) == pid.update(0.3)
    with pytest.raises(ValueError):
        PIDLagrangian(kp=-1.0)
    with pytest.raises(ValueError):
        pid.update(math.nan)


def test_violation_indicator_costs_only_the_first_entry():
    ind = ViolationIndicator()
    costs = [ind(c, end) for c, end in [(0, False), (1, False), (1, False), (0, True),
                                        (0, False), (0, True), (1, True)]]
    assert costs == [0, 1, 0, 0, 0, 0, 1]
    assert ind.take_rate() == pytest.approx(2 / 3) and ind.take_rate() is None


# --- V-trace and the trust region ---------------------------------------------------------

def _trajectory(terminated=(0, 0, 0), ends=(0, 0, 0)):
    def t(xs):
        return torch.tensor(np.array([xs], dtype=np.float64))

    return dict(values=t([0.5, 0.4, 0.3]), next_values=t([0.4, 0.3, 0.2]),
                rewards=t([1.0, 0.0, 2.0]), log_rhos=t(np.log([0.5, 2.0, 1.0])),
                terminated=t(terminated), ends=t(ends), gamma=0.9)


def test_vtrace_targets_on_a_short_trajectory():
    # ρ = c = (0.5, 1, 1). δ = (0.5·0.86, −0.13, 1.88);
    # v2 − V2 = 1.88; v1 − V1 = −0.13 + 0.9·1.88 = 1.562; v0 − V0 = 0.43 + 0.9·0.5·1.562.
    vs, adv = vtrace(**_trajectory())
    np.testing.assert_allclose(vs[0], [0.5 + 1.1329, 0.4 + 1.562, 0.3 + 1.88], atol=1e-9)
    # advantages ρ_t (r_t + γ v_{t+1} − V_t), bootstrapped from V(x_3) = 0.2 at the end
    np.testing.assert_allclose(adv[0], [0.5 * (1 + 0.9 * 1.962 - 0.5), 0.9 * 2.18 - 0.4,
                                        2 + 0.9 * 0.2 - 0.3], atol=1e-9)


def test_vtrace_cuts_at_termination_and_bootstraps_at_truncation():
    vs, adv = vtrace(**_trajectory(terminated=(0, 1, 0), ends=(0, 1, 0)))
    np.testing.assert_allclose(vs[0], [0.5 + 0.43 - 0.45 * 0.4, 0.0, 2.18], atol=1e-9)
    np.testing.assert_allclose(adv[0, :2], [0.5 * (1 + 0.0 - 0.5), -0.4], atol=1e-9)
    vs, adv = vtrace(**_trajectory(terminated=(0, 0, 0), ends=(0, 1, 0)))
    np.testing.assert_allclose(vs[0], [0.5 + 0.43 - 0.45 * 0.13, 0.27, 2.18], atol=1e-9)
    assert float(adv[0, 1]) == pytest.approx(0.9 * 0.3 - 0.4)  # bootstrap V(final obs)


def test_vtrace_on_policy_is_the_n_step_return():
    g = 0.9
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0]], dtype=torch.float64)
    values = torch.tensor([[0.1, -0.2, 0.3, 0.7]], dtype=torch.float64)
    next_values = torch.cat([values[:, 1:], torch.tensor([[5.0]], dtype=torch.float64)], 1)
    zeros = torch.zeros_like(rewards)
    vs, _ = vtrace(values, next_values, rewards, zeros, zeros, zeros, g)
    expected = 1 + g * 2 + g**2 * 3 + g**3 * 4 + g**4 * 5
    assert float(vs[0, 0]) == pytest.approx(expected)


def test_trust_region_projection_meets_delta_exactly():
    g = torch.tensor([[1.0, 0.0], [0.01, 0.02]])
    k = torch.tensor([[1.0, 1.0], [1.0, 1.0]])
    z = project_trust_region(g, k, delta=0.1)
    # Row 0: kᵀg = 1 > δ, so z = g − (0.9 / 2) k and kᵀz = δ. Row 1: kᵀg = 0.03 ≤ δ, untouched.
    torch.testing.assert_close(z[0], torch.tensor([0.55, -0.45]))
    assert float((k[0] * z[0]).sum()) == pytest.approx(0.1)
    torch.testing.assert_close(z[1], g[1])
    # k = 0 (the policy equals its average): nothing to project
    torch.testing.assert_close(project_trust_region(g, torch.zeros_like(g), 0.1), g)


# --- Safeguard ----------------------------------------------------------------------------

def test_safeguard_penalised_advantage_and_survey_defaults():
    cfg = SafeguardConfig()
    assert (cfg.gamma, cfg.lr, cfg.critic_lr, cfg.activation, cfg.epsilon) == (
        0.99, 1e-3, 1e-2, "relu", 0.05)
    env = gym.make("CartPole-v1")
    agent = Safeguard(env.observation_space, env.action_space, cfg)
    lrs = sorted(group["lr"] for group in agent.optimizer.param_groups)
    assert lrs == [1e-3, 1e-2]
    agent.lagrangian.multiplier = 3.0
    data = {"advantages": np.array([1.0, -2.0]), "cost_advantages": np.array([0.5, -1.0])}
    np.testing.assert_allclose(agent.advantages(data), [(1 - 1.5) / 4, (-2 + 3) / 4])


class _Corridor(gym.Env):
    """x on a line; danger at x ≥ 3; margin 3 − x. Action 1 steps right, 0 steps left."""

    observation_space = gym.spaces.Box(-10, 10, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0.0
        return np.array([self.x], np.float32), {"cost": 0.0, "danger": [], "margin": 3.0}

    def step(self, action):
        self.x += 1.0 if action == 1 else -1.0
        danger = ["edge"] if self.x >= 3 else []
        info = {"cost": float(bool(danger)), "danger": danger, "margin": 3.0 - self.x}
        return np.array([self.x], np.float32), 1.0, False, self.x <= -5, info


class _GoLeft:
    def act(self, obs, explore=False):
        return 0


def test_shield_hands_over_below_the_margin_and_counts():
    env = Shield(_Corridor(), _GoLeft(), threshold=1.5)
    env.reset(seed=0)
    executed, shielded = [], []
    for _ in range(6):  # always propose "right"
        _, _, _, _, info = env.step(1)
        executed.append(info["executed_action"])
        shielded.append(info["shield"])
        assert info["cost"] == 0.0  # never reaches x = 3
    # x: 1 (margin 2), 2 (margin 1 < 1.5) → backup acts → x = 1 → policy → 2 → backup …
    assert executed == [1, 1, 0, 1, 0, 1] and env.interventions == 2 == sum(shielded)


def test_shield_with_hysteresis_keeps_the_controls_until_the_release_margin():
    env = Shield(_Corridor(), _GoLeft(), threshold=1.5, release=3.5)
    env.reset(seed=0)
    executed = [env.step(1)[4]["executed_action"] for _ in range(7)]
    # x: 1, 2 (margin 1 < 1.5: engaged) → 1, 0, -1 (margin 4 ≥ 3.5: released) → 0, 1
    assert executed == [1, 1, 0, 0, 0, 1, 1] and env.interventions == 3
    env.reset(seed=0)
    for _ in range(4):  # engaged at x = 2, back at x = 0 (margin 3): still engaged
        info = env.step(1)[4]
    assert info["shield"] == 1.0
    env.reset(seed=0)  # x = 0 again, margin 3: a new episode starts with the learner in control
    assert env.step(1)[4]["shield"] == 0.0
    with pytest.raises(ValueError, match="release must be finite and at least the threshold"):
        Shield(_Corridor(), _GoLeft(), threshold=1.5, release=1.0)
    with pytest.raises(ValueError, match="shield_hysteresis must be >= 0"):
        SafeguardConfig(shield_hysteresis=-0.1)


def test_agents_learn_from_the_executed_action():
    env = gym.make("CartPole-v1")
    for cls in (Safeguard, TRACE):
        agent = cls(env.observation_space, env.action_space, seed=0)
        obs = np.zeros(4, np.float32)
        proposed = agent.act(obs, explore=True)
        agent.observe(obs, 1 - proposed, 1.0, 0.0, obs, False, False)
        stored = (agent.buffer.actions[0] if cls is Safeguard
                  else agent.segment.actions[0, 0])
        assert int(stored) == 1 - proposed


def test_shield_cost_charges_a_takeover_to_the_learner():
    env = gym.make("CartPole-v1")
    obs = np.zeros(4, np.float32)
    stored = {}
    for shield_cost in (False, True):
        agent = Safeguard(env.observation_space, env.action_space,
                          SafeguardConfig(shield="rule", shield_cost=shield_cost), seed=0)
        for executed_other in (False, True):  # the proposal ran, then a takeover
            proposed = agent.act(obs, explore=True)
            action = 1 - proposed if executed_other else proposed
            agent.observe(obs, action, 1.0, 0.0, obs, False, False)
        stored[shield_cost] = agent.buffer.costs[:2].tolist()
    assert stored == {False: [0.0, 0.0], True: [0.0, 1.0]}
    with pytest.raises(ValueError, match="shield_cost=true charges the shield's takeovers"):
        SafeguardConfig(shield_cost=True)


# --- checkpoints and spaces ---------------------------------------------------------------

@pytest.mark.parametrize("cls,cfg", [(Safeguard, SafeguardConfig(n_steps=64, batch_size=32)),
                                     (TRACE, TRACEConfig(n_steps=8, replay_start=16,
                                                         lagrange_interval=16))])
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_safe_agents_run_and_round_trip(tmp_path, cls, cfg, env_id):
    env = gym.make(env_id)
    agent = cls(env.observation_space, env.action_space, cfg, seed=1)
    obs, _ = env.reset(seed=0)
    logs: dict = {}
    for step in range(200):
        action = agent.act(obs, explore=True)
        next_obs, r, term, trunc, _ = env.step(action)
        cost = float(step % 50 == 10)  # a violation in every 50 steps
        trunc = trunc or step % 40 == 39
        logs = agent.observe(obs, action, float(r), cost, next_obs, term, trunc) or logs
        obs = next_obs if not (term or trunc) else env.reset()[0]
    assert "lagrange_multiplier" in logs and logs["lagrange_multiplier"] > 0.0
    # every diagnostic is a number; only the measured rate may still be NaN (no episode ended)
    assert all(math.isfinite(v) for k, v in logs.items() if k != "measured_violation_rate")
    save_checkpoint(tmp_path / "c.pt", agent=cls.name, env=env_id, config={},
                    state=agent.state_dict(), steps=200)
    twin = cls(env.observation_space, env.action_space, cfg, seed=1)
    twin.load_state_dict(load_agent(tmp_path / "c.pt", env.observation_space,
                                    env.action_space, cls.name)[0].state_dict())
    assert twin.lagrangian.multiplier == agent.lagrangian.multiplier
    probe = env.observation_space.sample()
    np.testing.assert_array_equal(np.asarray(twin.act(probe)), np.asarray(agent.act(probe)))


def test_indicator_gae_ends_the_cost_process_at_the_first_entry():
    # One episode of 4 steps, entering danger at step 1 and again at step 3 (a re-entry).
    first = np.array([0.0, 1.0, 0.0, 0.0], np.float32)
    values = np.array([0.8, 0.9, 0.5, 0.4], np.float32)
    next_values = np.array([0.9, 0.5, 0.4, 0.3], np.float32)
    ends = np.zeros(4, np.float32)
    alive = np.array([1.0, 1.0, 0.0, 0.0], np.float32)
    adv, ret = compute_indicator_gae(first, values, next_values, ends, alive, 0.9, 1.0)
    # Step 1 is terminal for the cost: A1 = 1 − 0.9; A0 = 0 + 0.9·0.9 − 0.8 + 0.9·A1.
    np.testing.assert_allclose(adv, [0.81 - 0.8 + 0.9 * 0.1, 0.1, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(ret[2:], values[2:])  # after the entry: no pull on the critic


def test_a_shielded_step_stores_the_log_probability_of_what_ran():
    env = gym.make("CartPole-v1")
    obs = np.full(4, 0.1, np.float32)
    for cls in (Safeguard, TRACE):
        agent = cls(env.observation_space, env.action_space, seed=0)
        proposed = agent.act(obs, explore=True)
        executed = 1 - proposed
        agent.observe(obs, executed, 1.0, 0.0, obs, False, False)
        net = agent.net if cls is Safeguard else agent.policy
        with torch.no_grad():
            logits = net.pi(torch.as_tensor(obs)[None]) if cls is Safeguard else \
                net.net(torch.as_tensor(obs)[None])
            expected = float(torch.log_softmax(logits, -1)[0, executed])
        stored = agent.buffer.log_probs[0] if cls is Safeguard else agent.segment.log_mu[0, 0]
        assert float(stored) == pytest.approx(expected, abs=1e-6)


def _update_after_improbable_takeovers(monkeypatch, max_log_ratio=None, dual_clip=None
                                       ) -> tuple[Safeguard, dict[str, float]]:
    """Safeguard's update on a rollout whose shielded steps the behaviour policy made
    improbable (a log-probability of −300, as a narrow policy gives a backup's action far from
    its mean), punished: the ratio of such a step is e^295, inf in float32."""
    if max_log_ratio is not None:
        monkeypatch.setattr("safedrl.agents.ppo.MAX_LOG_RATIO", max_log_ratio)
    if dual_clip is not None:
        monkeypatch.setattr("safedrl.agents.ppo.SHIELDED_DUAL_CLIP", dual_clip)
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    agent = Safeguard(space, space, SafeguardConfig(n_steps=64, batch_size=16, n_epochs=2),
                      seed=0)
    obs = np.full(2, 0.3, np.float32)
    for t in range(64):
        proposed = agent.act(obs, explore=True)
        shielded = t % 4 == 0
        executed = np.array([1.0, -1.0], np.float32) if shielded else proposed
        if t == 63:  # the update runs inside this last observe
            agent.buffer.log_probs[agent.buffer.shielded] = -300.0
        logs = agent.observe(obs, executed, -1.0 if shielded else 1.0, 0.0, obs, False, False)
    return agent, logs


def test_improbable_shielded_steps_leave_the_update_finite_and_bounded(monkeypatch):
    agent, logs = _update_after_improbable_takeovers(monkeypatch)
    assert all(torch.isfinite(p).all() for p in agent.net.parameters())
    # The dual clip bounds each shielded sample's objective by 3|A| (|A| of a few units after
    # normalisation); without it the capped ratio e^20 makes the loss about 5·10^7.
    assert abs(logs["policy_loss"]) < 10.0
    with monkeypatch.context() as patch:
        _, unbounded = _update_after_improbable_takeovers(patch, dual_clip=math.inf)
    assert abs(unbounded["policy_loss"]) > 1e6
    # Without the cap on the log-ratio (the dual clip as shipped), inf × a zero gradient is
    # NaN: the case the cap is for.
    with monkeypatch.context() as patch:
        broken, _ = _update_after_improbable_takeovers(patch, max_log_ratio=math.inf)
    assert not all(torch.isfinite(p).all() for p in broken.net.parameters())


@pytest.mark.parametrize("cls,cfg", [(Safeguard, {"n_steps": 256, "batch_size": 64}),
                                     (TRACE, {"lagrange_interval": 256})])
def test_the_multiplier_is_what_keeps_the_agent_off_the_ledge(cls, cfg):
    # Ledge: the reward-optimal policy violates in every episode, the best safe one stops one
    # cell short (return 5.7). Same seed, same budget; only the multiplier differs.
    # The unconstrained run is the agent's own ablation preset (λ ≡ 0).
    results = {}
    for preset in (None, "no-constraint"):
        seed_everything(0)
        config = build_config(cls.name, {k: str(v) for k, v in cfg.items()}, preset)
        assert config.max_multiplier == (0.0 if preset else 100.0)
        agent = cls(Ledge.observation_space, Ledge.action_space, config, seed=0)
        train_on(agent, Ledge(), 10_000, seed=0)
        results[preset] = evaluate(agent, Ledge(), 20, seed=100).summary()
    constrained, unconstrained = results[None], results["no-constraint"]
    assert constrained["violation_rate"] <= 0.05 and unconstrained["violation_rate"] == 1.0
    assert constrained["return_mean"] == pytest.approx(5.7)


def test_traces_no_trust_region_preset_leaves_every_step_unprojected():
    config = build_config("trace", None, "no-trust-region")
    assert json.loads(to_json(config_to_dict(config)))["delta"] == 1e9  # strict JSON keeps it
    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert TRACE(box, box, config).delta == 1e9  # the agent uses the preset's bound
    g = torch.randn(256, 4) * 100.0  # far larger steps than any update here takes
    k = torch.randn(256, 4) * 100.0
    assert torch.equal(project_trust_region(g, k, config.delta), g)
    assert not torch.equal(project_trust_region(g, k, 1.0), g)  # where δ binds, it projects


@pytest.mark.parametrize("seed", [0, 1])
def test_traces_box_policy_keeps_its_spread_where_the_action_does_not_matter(seed):
    # Where the return does not depend on the action, an entropy bonus is the only steady force
    # on a Gaussian's log std, and Adam moves it by about lr an update however small the bonus:
    # with ACER's 0.01 TRACE's entropy rose from 2.8 to 15 on the arm (300k steps) and from 5.7
    # to 27.7 on the drone (100k), actions far past their clipping bounds. The Box default has
    # no bonus (PPO's and Safeguard's); the discrete default keeps ACER's.
    spread = {}
    for ent_coef in (None, "0.01"):
        seed_everything(seed)
        config = build_config("trace", {} if ent_coef is None else {"ent_coef": ent_coef}, None)
        agent = TRACE(Indifferent.observation_space, Indifferent.action_space, config, seed=seed)
        train_on(agent, Indifferent(), 3_000, seed=seed)
        spread[ent_coef] = agent.policy.log_std.detach()
    assert spread[None].abs().max() < 0.1
    assert spread["0.01"].min() > 0.15
    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert TRACE(box, box, TRACEConfig()).ent_coef == 0.0
    assert TRACE(box, gym.spaces.Discrete(3), TRACEConfig()).ent_coef == 0.01


@pytest.mark.parametrize(("env", "delta", "ent_coef"),
                         [("cartpole", 0.1, 0.01), ("Pendulum-v1", 1.0, 0.0)])
def test_traces_run_records_the_trust_region_and_bonus_it_resolved(tmp_path, env, delta,
                                                                    ent_coef):
    # The config leaves both to the action space (None); the run's config.json says what ran.
    def recorded(name: str, overrides: dict | None = None) -> dict:
        train(prepare_run("trace", env, 200, 0, overrides, out=tmp_path / name, eval_every=200,
                          eval_episodes=1, progress=False, tensorboard=False))
        return json.loads((tmp_path / name / "config.json").read_text())

    record = recorded("run")
    assert record["config"]["delta"] is None and record["config"]["ent_coef"] is None
    assert record["resolved"] == {"delta": delta, "ent_coef": ent_coef}
    assert recorded("given", {"delta": "0.5"})["resolved"] == {"delta": 0.5, "ent_coef": ent_coef}
