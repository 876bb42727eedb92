import numpy as np
import pytest

from safedrl.buffers import ReplayBuffer, RolloutBuffer, compute_gae


def test_gae_matches_a_hand_computation():
    # Three steps, γ = 0.9, λ = 0.5, the episode truncated after the last step with V(s3) = 4.
    r = np.array([1.0, 0.0, 2.0], dtype=np.float32)
    v = np.array([0.5, 1.0, 1.5], dtype=np.float32)
    nv = np.array([1.0, 1.5, 4.0], dtype=np.float32)
    ends = np.array([0, 0, 1], dtype=np.float32)
    # δ0 = 1 + .9·1 − .5 = 1.4 ; δ1 = 0 + .9·1.5 − 1 = .35 ; δ2 = 2 + .9·4 − 1.5 = 4.1
    # A2 = 4.1 ; A1 = .35 + .45·4.1 = 2.195 ; A0 = 1.4 + .45·2.195 = 2.38775
    adv, ret = compute_gae(r, v, nv, ends, gamma=0.9, lam=0.5)
    np.testing.assert_allclose(adv, [2.38775, 2.195, 4.1], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)


def test_gae_does_not_flow_across_episode_ends():
    r = np.array([1.0, 1.0], dtype=np.float32)
    v = np.zeros(2, dtype=np.float32)
    nv = np.array([0.0, 0.0], dtype=np.float32)  # step 0 terminal
    ends = np.array([1, 0], dtype=np.float32)
    adv, _ = compute_gae(r, v, nv, ends, gamma=0.99, lam=0.95)
    np.testing.assert_allclose(adv, [1.0, 1.0])


def test_gae_with_lambda_one_is_the_discounted_return_minus_value():
    rng = np.random.default_rng(0)
    r = rng.normal(size=6).astype(np.float32)
    v = rng.normal(size=6).astype(np.float32)
    nv = np.append(v[1:], 0.0).astype(np.float32)
    ends = np.array([0, 0, 0, 0, 0, 1], dtype=np.float32)
    adv, _ = compute_gae(r, v, nv, ends, gamma=0.97, lam=1.0)
    mc = [sum(0.97 ** (j - t) * r[j] for j in range(t, 6)) for t in range(6)]
    np.testing.assert_allclose(adv, np.array(mc) - v, rtol=1e-5, atol=1e-5)


def test_rollout_buffer_fills_next_values_and_handles_truncation():
    buf = RolloutBuffer(4, (1,), ())
    # episode A: two steps, terminated; episode B: one step, truncated (V = 10); then one step
    # cut by the end of the rollout (V = 3).
    buf.add([0], 0, 0.0, 1.0, 0.0, value=1.0, cost_value=0.0)
    buf.add([1], 0, 0.0, 1.0, 1.0, value=2.0, cost_value=0.5)
    buf.set_next_values(0.0, 0.0, True)
    buf.add([2], 0, 0.0, 1.0, 0.0, value=5.0, cost_value=0.0)
    buf.set_next_values(10.0, 0.0, True)
    buf.add([3], 0, 0.0, 1.0, 0.0, value=6.0, cost_value=0.0)
    assert buf.full
    buf.set_next_values(3.0, 0.0, False)
    out = buf.compute(gamma=1.0, lam=1.0)
    # A = Σ rewards to the end + bootstrap − V
    np.testing.assert_allclose(out["advantages"], [2 - 1, 1 - 2, 1 + 10 - 5, 1 + 3 - 6])
    np.testing.assert_allclose(out["cost_advantages"], [1 - 0, 1 - 0.5, 0, 0])
    with pytest.raises(IndexError):
        buf.add([4], 0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_rollout_buffer_lanes_keep_each_envs_steps_apart():
    # Two lanes of two slots, filled in turn as two envs stepped together fill them: lane 0
    # owns slots 0-1, lane 1 slots 2-3. Lane 0's second step ends its lane mid-episode
    # (V(s') = 3), lane 1's first step is terminal.
    buf = RolloutBuffer(4, (1,), (), lanes=2)
    buf.add([0], 0, 0.0, 1.0, 0.0, value=1.0, cost_value=0.0, lane=0)
    buf.add([10], 0, 0.0, 5.0, 1.0, value=2.0, cost_value=0.5, lane=1)
    buf.set_next_values(0.0, 0.0, True, lane=1)
    assert buf.next_slot(0) == 1 and buf.next_slot(1) == 3
    with pytest.raises(ValueError, match="only when full"):
        buf.compute(gamma=1.0, lam=1.0)
    buf.add([1], 0, 0.0, 1.0, 0.0, value=2.0, cost_value=0.0, lane=0)
    assert buf.lane_full(0) and not buf.full
    buf.set_next_values(3.0, 0.0, False, lane=0)
    buf.add([11], 0, 0.0, 1.0, 0.0, value=7.0, cost_value=0.0, lane=1)
    buf.set_next_values(4.0, 0.0, False, lane=1)
    assert buf.full and buf.pos == 4
    np.testing.assert_array_equal(buf.obs[:, 0], [0, 1, 10, 11])
    out = buf.compute(gamma=1.0, lam=1.0)
    # Lane 0 bootstraps from its own V(s') = 3, not from lane 1's first value (2).
    np.testing.assert_allclose(out["advantages"], [1 + 1 + 3 - 1, 1 + 3 - 2, 5 - 2, 1 + 4 - 7])
    np.testing.assert_allclose(out["next_values"], [2, 3, 0, 4])
    np.testing.assert_allclose(out["cost_advantages"], [0, 0, 1 - 0.5, 0])
    np.testing.assert_array_equal(out["ends"], [0, 1, 1, 0])
    with pytest.raises(IndexError, match="lane 0"):
        buf.add([2], 0, 0.0, 0.0, 0.0, 0.0, 0.0, lane=0)
    buf.reset()
    assert buf.pos == 0 and buf.next_slot(1) == 2


def test_rollout_buffer_lanes_must_divide_n_steps():
    with pytest.raises(ValueError, match="multiple"):
        RolloutBuffer(5, (1,), (), lanes=2)


def test_replay_buffer_wraps_and_keeps_cost():
    buf = ReplayBuffer(3, (2,), (), np.int64)
    for i in range(5):
        buf.add([i, i], i % 2, reward=float(i), cost=float(i >= 3), next_obs=[i + 1, i + 1],
                terminated=i == 4)
    assert len(buf) == 3
    assert sorted(buf.rewards.tolist()) == [2.0, 3.0, 4.0]
    assert sorted(buf.costs.tolist()) == [0.0, 1.0, 1.0]
    batch = buf.sample(np.random.default_rng(0), 16)
    assert batch["obs"].shape == (16, 2) and batch["actions"].dtype == np.int64
    np.testing.assert_array_equal(batch["next_obs"], batch["obs"] + 1)
    assert set(batch["rewards"].tolist()) <= {2.0, 3.0, 4.0}
    np.testing.assert_array_equal(batch["terminated"], (batch["rewards"] == 4.0).astype(np.float32))


def test_replay_buffer_is_preallocated():
    buf = ReplayBuffer(1000, (4,), (2,), np.float32, extra={"log_prob": ()})
    before = buf.obs.ctypes.data
    for i in range(1500):
        buf.add(np.full(4, i), np.zeros(2), 0.0, 0.0, np.zeros(4), False, log_prob=-1.0)
    assert buf.obs.ctypes.data == before and buf.obs.shape == (1000, 4)
    assert buf.extra["log_prob"].min() == -1.0
    with pytest.raises(ValueError):
        ReplayBuffer(0, (1,), ())
