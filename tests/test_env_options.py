"""Env options: ``--env-set key=value`` (typed and checked against the env's constructor),
the ``[env]`` table of study files, their record in config.json and the checkpoint, and an
evaluation that makes the env as it was trained unless told otherwise."""

import json

import numpy as np
import pytest
from test_cli import run_cli

from envs import EnvMaker, make_env, resolve_env_id
from envs.options import env_options, make_kwargs, parse_env_options
from safedrl.app import prepare_run
from safedrl.errors import UsageError
from safedrl.vector import make_vector_env
from studies.definition import load_study


def _typed(env, raw):
    return parse_env_options(env, resolve_env_id(env), raw)


def test_values_are_typed_by_the_constructor():
    assert _typed("drone", {"obs_noise": "0.05", "physics_hz": "480", "target": "0,0,1.5"}) \
        == {"obs_noise": 0.05, "physics_hz": 480, "target": (0.0, 0.0, 1.5)}
    assert _typed("cartpole", {"danger_x": 1, "max_episode_steps": "50"}) == {
        "danger_x": 1.0, "max_episode_steps": 50}
    # highway-env's config keys are options too, and go into its one config dict.
    typed = _typed("highway", {"vehicles_count": "30", "headway_s": "1.5",
                               "reward_speed_range": "[20, 30]"})
    assert typed == {"vehicles_count": 30, "headway_s": 1.5, "reward_speed_range": [20, 30]}
    assert make_kwargs(resolve_env_id("highway"), typed) == {
        "headway_s": 1.5, "config": {"vehicles_count": 30, "reward_speed_range": [20, 30]}}


@pytest.mark.parametrize("env, raw, message", [
    ("drone", {"obs_nois": "0.1"}, "unknown env option 'obs_nois' for drone; allowed: ceiling"),
    ("drone", {"obs_noise": "abc"}, "bad value 'abc' for env option 'obs_noise' of drone: "
                                    "expected float"),
    ("drone", {"target": "0,1"}, "bad value '0,1' for env option 'target'"),
    ("cartpole", {"danger_x": "nan"}, "expected float"),
    ("highway", {"vehicles_count": "many"}, "expected int"),
    ("highway-batched", {"max_episode_steps": "5"}, "unknown env option 'max_episode_steps'"),
])
def test_bad_options_name_what_is_allowed(env, raw, message):
    with pytest.raises(UsageError, match=message):
        _typed(env, raw)


def test_an_env_own_range_check_is_a_usage_error():
    with pytest.raises(UsageError, match="obs_noise must be >= 0"):
        make_env("drone", options={"obs_noise": "-1"})


def test_every_world_lists_its_options():
    for env in ("cartpole", "drone", "arm", "highway", "highway-batched"):
        options = env_options(resolve_env_id(env))
        assert "render_mode" not in options and "max_episode_steps" in options or \
            env == "highway-batched"
    assert {"vehicles_count", "lanes_count", "headway_s"} <= set(
        env_options(resolve_env_id("highway-batched")))


def test_obs_noise_reaches_the_drone():
    clean, noisy = make_env("drone"), make_env("drone", options={"obs_noise": "0.05"})
    try:
        a, _ = clean.reset(seed=3)
        b, _ = noisy.reset(seed=3)
    finally:
        clean.close()
        noisy.close()
    spread = float(np.std(b - a))
    assert 0.02 < spread < 0.1  # 12 features of N(0, 0.05²) noise


def test_batched_engine_takes_the_options_natively(tmp_path):
    spec = prepare_run("ppo", "highway-batched", 4096, 0, {"n_steps": 256}, out=tmp_path / "r",
                       envs=4, env_options={"vehicles_count": "6", "lanes_count": "3"})
    assert spec.vector == "native"
    env = make_vector_env(spec.make_env, spec.envs, spec.vector, spec.env_id,
                          spec.vector_kwargs)
    try:
        assert env.unwrapped.scenario.vehicles_count == 6
        assert env.unwrapped.scenario.lanes_count == 3
    finally:
        env.close()


def test_maker_pickles_with_its_options():
    import pickle

    maker = EnvMaker((), {"danger_x": 1.0})
    env = pickle.loads(pickle.dumps(maker))("cartpole")
    try:
        assert env.unwrapped.danger_x == 1.0
    finally:
        env.close()


def test_run_records_options_and_eval_uses_them(capsys, tmp_path):
    out = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "256", "--set",
                           "n_steps=128", "--env-set", "max_episode_steps=12", "--env-set",
                           "danger_x=1.0", "--out", str(out), "--quiet", "--no-tensorboard")
    assert code == 0, err
    config = json.loads((out / "config.json").read_text())
    assert config["env_options"] == {"max_episode_steps": 12, "danger_x": 1.0}
    episodes = np.genfromtxt(out / "episodes.csv", delimiter=",", names=True)
    assert episodes["length"].max() <= 12
    # eval makes the env as it was trained: no episode is longer than 12 steps ...
    code, text, err = run_cli(capsys, "eval", str(out / "checkpoint.pt"), "cartpole",
                              "--episodes", "4", "--json")
    assert code == 0, err
    summary = json.loads(text)
    assert summary["env_options"] == {"max_episode_steps": 12, "danger_x": 1.0}
    assert summary["length_mean"] <= 12 and "trained with: max_episode_steps=12" in err
    # ... unless told otherwise, key by key.
    code, text, err = run_cli(capsys, "eval", str(out / "checkpoint.pt"), "cartpole",
                              "--episodes", "4", "--json", "--env-set",
                              "max_episode_steps=500", "--envs", "2")
    assert code == 0, err
    summary = json.loads(text)
    assert summary["env_options"] == {"max_episode_steps": 500, "danger_x": 1.0}


@pytest.mark.parametrize("argv, message", [
    (["--env-set", "danger_x"], "bad --env-set 'danger_x': expected key=value"),
    (["--env-set", "danger=1"], "unknown env option 'danger' for cartpole"),
    (["--env-set", "danger_x=-3"], "danger_x must lie in (0, 2.4]"),
])
def test_bad_env_set_on_the_cli_writes_nothing(capsys, tmp_path, argv, message):
    out = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "ppo", "cartpole", "--steps", "100", "--out",
                           str(out), *argv)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code, _, err = run_cli(capsys, "compare", "cartpole", "--deciders", "rule", "--episodes",
                           "2", "--out", str(out), *argv)
    assert code == 2 and message in err and not out.exists()


def test_compare_makes_its_env_with_the_options(capsys, tmp_path):
    out = tmp_path / "cmp"
    code, _, err = run_cli(capsys, "compare", "cartpole", "--deciders", "rule",
                           "--episodes", "3", "--env-set", "max_episode_steps=9", "--out",
                           str(out), "--json")
    assert code == 0, err
    rows = json.loads((out / "compare.json").read_text())
    assert rows[0]["length_mean"] <= 9
    assert "Env options (--env-set), for every decider: max_episode_steps=9" in (
        out / "compare.md").read_text()


def test_study_env_table(tmp_path):
    path = tmp_path / "noisy.toml"
    path.write_text('[study]\nagent = "ppo"\nenv = "cartpole"\nsteps = 2048\n\n'
                    '[env]\ndanger_x = 1.2\n\n[space.lr]\nvalues = [0.001]\n')
    assert load_study(path).env_options == {"danger_x": 1.2}
    path.write_text(path.read_text().replace("danger_x = 1.2", 'danger_x = "wide"'))
    with pytest.raises(UsageError, match="bad value 'wide' for env option 'danger_x'"):
        load_study(path)
