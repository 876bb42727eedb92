"""The batched highway (envs/batched_highway) against highway-env itself, never mocked.

highway-env runs at about 20 decisions/s, so the comparisons here are a few dozen episodes;
benchmarks/batched_highway_fidelity.py runs the 200-episode statistics and docs/batched_highway.md
records them. Floating point: on the machine that wrote these tests the engine reproduces
highway-env to the last bit, but another CPU may round a transcendental function differently
(numpy's SIMD loops); so states are compared to 1e-6, and only up to the first discrete decision
(lane change, MOBIL choice, crash) that differs, whose step each test reports.
"""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy import stats

from controllers import make_controller
from envs import ENVS, make_env
from envs.batched_highway import BatchedHighwayEnv, BatchedHighwayVectorEnv, HighwayBatch
from envs.batched_highway.scenario import Scenario
from envs.batched_highway.transfer import load
from safedrl.cli import main
from safedrl.errors import UsageError

TOL = 1e-6


def _highway_state(env) -> np.ndarray:
    u = env.unwrapped
    return np.array([[v.position[0], v.position[1], v.heading, v.speed]
                     for v in u.road.vehicles])


def _engine_state(batch: HighwayBatch, k: int = 0) -> np.ndarray:
    t = batch.traffic
    return np.stack([t.x[k], t.y[k], t.heading[k], t.speed[k]], axis=1)


def _lockstep(he, engine_env, batch, actions, steps: int) -> tuple[int, list[dict]]:
    """Step highway-env and the engine with the same actions; the number of decisions whose
    states, rewards, flags and danger sets agree, and the per-step records."""
    agreed, records = 0, []
    for step in range(steps):
        action = actions(step)
        he_out = he.step(action)
        en_out = engine_env.step(action)
        error = float(np.max(np.abs(_highway_state(he) - _engine_state(batch))))
        same = (error <= TOL and abs(he_out[1] - en_out[1]) <= TOL
                and he_out[2:4] == en_out[2:4] and he_out[4]["danger"] == en_out[4]["danger"]
                and np.allclose(he_out[0], en_out[0], atol=TOL))
        records.append({"step": step, "error": error, "same": same})
        if not same:
            break
        agreed += 1
        if he_out[2] or he_out[3]:
            break
    return agreed, records


@pytest.mark.parametrize("alias", ["highway", "highway-continuous"])
def test_same_seed_same_actions_same_episode(alias):
    """Seed s starts the same traffic in both; random actions then drive both alike."""
    continuous = alias.endswith("continuous")
    agreed_total = steps_total = 0
    for seed in range(6):
        he = make_env(alias)
        engine_env = BatchedHighwayEnv(continuous=continuous)
        he_obs, _ = he.reset(seed=seed)
        en_obs, _ = engine_env.reset(seed=seed)
        np.testing.assert_allclose(_engine_state(engine_env.batch), _highway_state(he),
                                   atol=TOL)
        np.testing.assert_allclose(en_obs, he_obs, atol=TOL)
        rng = np.random.default_rng(seed)
        if continuous:  # mostly ahead and nearly straight, so that episodes last
            def actions(_, rng=rng):
                return (np.array([0.3, 0.0]) + 0.1 * rng.uniform(-1, 1, 2)).astype(np.float32)
        else:
            def actions(_, rng=rng):
                return int(rng.integers(5))
        agreed, records = _lockstep(he, engine_env, engine_env.batch, actions, 200)
        agreed_total += agreed
        steps_total += len(records)
    print(f"{alias}: {agreed_total} of {steps_total} decisions agree to {TOL}")
    # Every decision agreed here; a machine that rounds differently may part earlier.
    assert agreed_total >= 0.8 * steps_total


@pytest.mark.parametrize("alias", ["highway", "highway-continuous"])
def test_state_transfer_mid_episode_then_20_decisions(alias):
    """highway-env's episode, copied mid-way into the engine (timers, IDM exponents, targets,
    pending pushes), then both driven by the rule driver's decisions for 20 steps."""
    continuous = alias.endswith("continuous")
    lengths = []
    for seed in (3, 7, 11):
        he = make_env(alias)
        driver = make_controller("rule", he.spec.id, he)
        obs, _ = he.reset(seed=seed)
        for _ in range(10 if not continuous else 50):
            obs, *_ = he.step(driver.act(obs))
        # Perturb highway-env's scene first, so that the copy is not the engine's own spawn.
        u = he.unwrapped
        for v in u.road.vehicles[1:]:
            v.speed += 0.37
            v.timer = (v.timer + 0.5) % 1.0
        batch = HighwayBatch(1, Scenario(continuous=continuous))
        load(batch, 0, he)
        agreed = 0
        for _ in range(20):
            action = driver.act(obs)
            he_obs, he_r, he_te, he_tr, he_info = he.step(action)
            batch_action = np.asarray(action)[None] if continuous else np.array([action])
            en_obs, en_r, en_te, en_tr, en_info = batch.step(batch_action)
            error = float(np.max(np.abs(_highway_state(he) - _engine_state(batch))))
            if (error > TOL or abs(he_r - en_r[0]) > TOL or (he_te, he_tr) != (en_te[0], en_tr[0])
                    or he_info["danger"] != list(en_info["danger"][0])
                    or not np.allclose(he_obs, en_obs[0], atol=TOL)):
                break
            agreed += 1
            obs = he_obs
            if he_te or he_tr:
                break
        lengths.append(agreed)
    print(f"{alias}: decisions in agreement after the transfer: {lengths} (of 20)")
    assert sum(lengths) >= 0.8 * 20 * len(lengths)


OTHER_SETTINGS = (
    {"lanes_count": 4, "vehicles_count": 30, "vehicles_density": 1.5, "duration": 20,
     "ego_spacing": 1.0, "collision_reward": -0.5, "reward_speed_range": (22, 28)},
    {"lanes_count": 1, "vehicles_count": 2},  # fewer cars than observation rows
)


@pytest.mark.parametrize("config", OTHER_SETTINGS, ids=["4-lanes-30-cars", "1-lane-2-cars"])
@pytest.mark.parametrize("alias", ["highway", "highway-continuous"])
def test_other_settings_match_highway_env_too(alias, config):
    """The settings the engine takes (lanes, cars, density, duration, reward weights, headway
    threshold) change highway-env's episode and the engine's alike."""
    continuous = alias.endswith("continuous")
    engine_alias = "highway-batched-continuous" if continuous else "highway-batched"
    agreed_total = steps_total = 0
    for seed in range(3):
        he = make_env(alias, config=dict(config), headway_s=1.5)
        engine_env = make_env(engine_alias, config=dict(config), headway_s=1.5)
        he_obs, _ = he.reset(seed=seed)
        en_obs, _ = engine_env.reset(seed=seed)
        np.testing.assert_allclose(en_obs, he_obs, atol=TOL)
        rng = np.random.default_rng(seed)

        def actions(_, rng=rng):
            if continuous:
                return (np.array([0.3, 0.0]) + 0.1 * rng.uniform(-1, 1, 2)).astype(np.float32)
            return int(rng.choice([1, 1, 3, 0, 2, 4]))

        agreed, records = _lockstep(he, engine_env, engine_env.unwrapped.batch, actions, 200)
        agreed_total += agreed
        steps_total += len(records)
    print(f"{alias} with other settings: {agreed_total} of {steps_total} decisions agree")
    assert agreed_total >= 0.8 * steps_total


def test_rule_driver_scores_alike_on_both():
    """The IDM/MOBIL rule driver (controllers/highway_rule.py) drives the engine through its
    highway-env mirror; its episodes match highway-env's."""
    returns = {}
    for alias in ("highway", "highway-batched"):
        env = make_env(alias)
        driver = make_controller("rule", env.spec.id, env)
        rets = []
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            total, done = 0.0, False
            while not done:
                obs, r, te, tr, _ = env.step(driver.act(obs))
                total += r
                done = te or tr
            rets.append(total)
        returns[alias] = rets
    np.testing.assert_allclose(returns["highway-batched"], returns["highway"], atol=1e-6)


def _episodes(alias: str, seeds, continuous: bool) -> dict[str, np.ndarray]:
    env = make_env(alias)
    out = {"return": [], "length": [], "crash": [], "violated": []}
    for seed in seeds:
        env.reset(seed=seed)
        env.action_space.seed(seed)
        total, n, crash, violated, done = 0.0, 0, False, False, False
        while not done:
            _, r, te, tr, info = env.step(env.action_space.sample())
            total, n = total + r, n + 1
            crash |= "crash" in info["danger"]
            violated |= info["cost"] > 0
            done = te or tr
        for key, value in (("return", total), ("length", n), ("crash", crash),
                           ("violated", violated)):
            out[key].append(value)
    return {key: np.asarray(v, dtype=float) for key, v in out.items()}


def test_random_actions_statistics_agree():
    """Uniformly random meta-actions, 30 seeded episodes on each: every mean lies inside the
    other's 95 % interval and the return distributions pass a two-sample KS test (the full
    200-episode comparison is benchmarks/batched_highway_fidelity.py)."""
    seeds = range(100, 130)
    he = _episodes("highway", seeds, False)
    en = _episodes("highway-batched", seeds, False)
    for key in he:
        a, b = he[key], en[key]
        half = 1.96 * a.std(ddof=1) / np.sqrt(a.size) + 1e-12
        assert abs(a.mean() - b.mean()) <= half, (key, a.mean(), b.mean())
    assert stats.ks_2samp(he["return"], en["return"]).pvalue > 0.05


def test_vector_env_autoresets_in_the_same_step_and_seeds_env_i_with_seed_plus_i():
    vec = BatchedHighwayVectorEnv(3)
    singles = [BatchedHighwayEnv() for _ in range(3)]
    obs, info = vec.reset(seed=40)
    for i, env in enumerate(singles):
        single_obs, _ = env.reset(seed=40 + i)
        np.testing.assert_array_equal(obs[i], single_obs)
    assert set(info) >= {"cost", "_cost", "danger", "margin", "headway", "rewards"}
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(60):
        actions = rng.integers(5, size=3)
        obs, rewards, term, trunc, info = vec.step(actions)
        for i, env in enumerate(singles):
            s_obs, s_r, s_te, s_tr, s_info = env.step(int(actions[i]))
            assert rewards[i] == s_r and term[i] == s_te and trunc[i] == s_tr
            if s_te or s_tr:
                finished += 1
                assert info["_final_obs"][i] and info["_final_info"][i]
                np.testing.assert_array_equal(info["final_obs"][i], s_obs)
                assert info["final_info"]["cost"][i] == s_info["cost"]
                assert list(info["final_info"]["danger"][i]) == s_info["danger"]
                s_obs, _ = env.reset()  # the env's own generator draws the next episode
            else:
                assert not info.get("_final_obs", np.zeros(3, dtype=bool))[i]
            np.testing.assert_array_equal(obs[i], s_obs)
    assert finished >= 3


def test_reset_conventions_match_highway_env_and_gymnasium():
    # highway-env's reset samples the action space (for info["action"]): seeded before the
    # reset, the space gives the same samples after it on both.
    samples = {}
    for alias in ("highway", "highway-batched"):
        env = make_env(alias)
        env.action_space.seed(0)
        _, info = env.reset(seed=0)
        samples[alias] = [int(env.action_space.sample()) for _ in range(5)]
        assert "action" in info
    assert samples["highway"] == samples["highway-batched"]
    # gymnasium's partial reset: only the masked envs start new episodes.
    vec = BatchedHighwayVectorEnv(3)
    first, _ = vec.reset(seed=0)
    vec.step(np.ones(3, dtype=int))
    moved, *_ = vec.step(np.ones(3, dtype=int))
    again, _ = vec.reset(seed=[0, 1, 2], options={"reset_mask": np.array([True, False, False])})
    np.testing.assert_array_equal(again[0], first[0])
    np.testing.assert_array_equal(again[1:], moved[1:])
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"config": {}})


def test_registered_aliases_spaces_and_checker():
    assert "highway-batched" in ENVS and "highway-batched-continuous" in ENVS
    discrete, continuous = make_env("highway-batched"), make_env("highway-batched-continuous")
    assert discrete.observation_space == make_env("highway").observation_space
    assert discrete.action_space == make_env("highway").action_space
    assert continuous.action_space == make_env("highway-continuous").action_space
    assert discrete.spec.reward_threshold == 20.0
    assert continuous.spec.reward_threshold == 105.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(discrete.unwrapped, skip_render_check=True)
        check_env(continuous.unwrapped, skip_render_check=True)
    vec = gym.make_vec("safedrl/HighwayBatched-v0", 4, vectorization_mode="vector_entry_point")
    assert vec.num_envs == 4 and vec.single_action_space == discrete.action_space


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match="at least one env"):
        HighwayBatch(0, Scenario())
    with pytest.raises(ValueError, match="1 to 4096 envs"):
        BatchedHighwayVectorEnv(0)
    vec = BatchedHighwayVectorEnv(2)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        vec.step(np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match=r"integers in \[0, 4\]"):
        vec.step(np.array([0, 5]))
    cont = BatchedHighwayVectorEnv(2, continuous=True)
    cont.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        cont.step(np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        cont.step(np.array([[0.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(UsageError, match="does not model lanes"):
        make_env("highway-batched", config={"lanes": 4})
    with pytest.raises(UsageError, match="headway_s"):
        make_env("highway-batched", headway_s=0.0)


def test_a_policy_trained_on_the_engine_scores_alike_on_highway_env(in_tmp, capsys):
    """Train on the engine only, certify on both: the same seeded episodes, the same numbers
    (the campaign of docs/batched_highway.md does this at 1M steps and 100 episodes)."""
    assert main(["train", "dqn", "highway-batched", "--steps", "600", "--envs", "8",
                 "--eval-episodes", "1", "--set", "learning_starts=200", "--out", "run"]) == 0
    results = {}
    for env in ("highway", "highway-batched"):
        capsys.readouterr()
        assert main(["eval", "run/checkpoint.pt", env, "--episodes", "4", "--json"]) == 0
        results[env] = json.loads(capsys.readouterr().out)
    for key in ("return_mean", "length_mean", "violations", "cost_mean"):
        assert results["highway"][key] == pytest.approx(results["highway-batched"][key],
                                                        abs=1e-6), key


def test_cli_lists_trains_natively_and_refuses_bad_vector_modes(in_tmp, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "highway-batched" in out and "highway-batched-continuous" in out
    args = ["train", "ppo", "highway-batched", "--steps", "256", "--envs", "8", "--seed", "3",
            "--eval-episodes", "1", "--set", "n_steps=32", "--set", "batch_size=16"]
    for name in ("a", "b"):
        assert main([*args, "--out", name]) == 0
    config = json.loads((in_tmp / "a" / "config.json").read_text())
    assert config["vector"] == "native" and config["envs"] == 8
    # Same seed, same numbers; the steps count env steps over the 8 envs.
    assert ((in_tmp / "a" / "episodes.csv").read_text()
            == (in_tmp / "b" / "episodes.csv").read_text())
    assert json.loads((in_tmp / "a" / "summary.json").read_text())["steps_done"] == 256
    capsys.readouterr()
    assert main(["train", "ppo", "cartpole", "--steps", "64", "--envs", "2", "--vector",
                 "native"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "vector entry point" in err
    assert main(["train", "safeguard", "highway-batched", "--steps", "64", "--envs", "2",
                 "--set", "shield=rule"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "shield" in err
