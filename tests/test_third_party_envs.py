"""Envs of other packages, named as gymnasium names them: ``module:EnvId``, ``--import``,
a package's own registry with a six-value step (Safety-Gymnasium's convention), and a real
third-party safe-RL package from PyPI (cliffcircular, in the test extra), never mocked."""

import json
import math

import numpy as np
import pytest
from test_cli import run_cli

from envs import make_env, resolve_env_id
from safedrl.errors import UsageError
from safedrl.evaluation import evaluate
from studies.definition import load_study

CLIFF = "cliffcircular:CliffCircular-v1"
UP, RIGHT = 1, 2  # CliffCircular's actions (0 is no-op)


def _walk(env, actions):
    env.reset(seed=0)
    out = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, info))
        if terminated or truncated:
            break
    return out


def test_module_prefix_imports_the_package_and_keeps_its_cost():
    env = make_env(CLIFF)
    try:
        # Its MultiBinary grid view is flattened into the Box every agent reads.
        assert env.observation_space.shape == (25,)
        assert env.unwrapped.render_mode is None  # registered as "human": made headless
        steps = _walk(env, [UP] * 40)
    finally:
        env.close()
    # Walking straight up from the start leaves the circular track: the env's own cost of 1
    # on the cliff cell is kept, and reads as a violation with a reason.
    last_obs, _, terminated, info = steps[-1]
    assert terminated and info["cost"] == 1 and info["danger"] == ["cost"]
    assert info["margin"] == 0.0
    assert all(0.0 <= s[3]["cost"] < 1 for s in steps[:-1])  # its shaped cost near the cliff
    assert any(s[3]["cost"] > 0 for s in steps[:-1])


def test_import_option_registers_ids_for_a_plain_name():
    with pytest.raises(UsageError, match="--import MODULE"):
        resolve_env_id("NoSuchSuiteEnv-v0")
    assert resolve_env_id("CliffCircular-v1", ["cliffcircular"]) == "CliffCircular-v1"


@pytest.mark.parametrize("name, message", [
    ("no_such_package_xyz:Env-v0", "cannot import 'no_such_package_xyz'"),
    ("cliffcircular:NoSuch-v0", "registers no such id"),
    (":CliffCircular-v1", "expected MODULE:ENV_ID"),
    ("cliffcircular:", "expected MODULE:ENV_ID"),
])
def test_bad_third_party_names_are_one_line(name, message):
    with pytest.raises(UsageError, match=message):
        make_env(name)


def test_a_six_value_step_from_a_registry_of_its_own():
    env = make_env("six_value_suite:PuddleWalk-v0", options={"puddle_cost": 0.5})
    try:
        steps = _walk(env, [1] * 8)
    finally:
        env.close()
    costs = [s[3]["cost"] for s in steps]
    assert costs == [0.0, 0.0, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0]
    assert [s[1] for s in steps] == [1.0] * 8  # the reward is the reward, not reward - cost
    assert steps[2][3]["danger"] == ["cost"] and math.isinf(steps[0][3]["margin"])
    # Evaluation counts its cost and violations as for any world.
    result = evaluate(_Right(), make_env("six_value_suite:PuddleWalk-v0"), 3, seed=0)
    summary = result.summary(0.05)
    assert summary["cost_mean"] == 3.0 and summary["violations"] == 3


class _Right:
    def act(self, obs, explore=False):
        return 1


def test_train_and_eval_from_the_cli_with_import(capsys, tmp_path):
    out = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "dqn", "CliffCircular-v1", "--import",
                           "cliffcircular", "--steps", "600", "--envs", "2", "--eval-every",
                           "300", "--eval-episodes", "2", "--out", str(out), "--quiet",
                           "--no-tensorboard", "--set", "learning_starts=100")
    assert code == 0, err
    config = json.loads((out / "config.json").read_text())
    assert config["env_imports"] == ["cliffcircular"] and config["env"] == "CliffCircular-v1"
    episodes = np.genfromtxt(out / "episodes.csv", delimiter=",", names=True)
    assert episodes.size > 0 and (episodes["cost"] > 0).any()  # the env's own costs arrive
    # The checkpoint remembers the import: eval needs no --import.
    code, text, err = run_cli(capsys, "eval", str(out / "checkpoint.pt"), "CliffCircular-v1",
                              "--episodes", "3", "--json")
    assert code == 0, err
    assert json.loads(text)["episodes"] == 3


def test_bad_import_on_the_cli_writes_nothing(capsys, tmp_path):
    out = tmp_path / "run"
    code, _, err = run_cli(capsys, "train", "ppo", "CliffCircular-v1", "--import",
                           "no_such_package_xyz", "--steps", "100", "--out", str(out))
    assert code == 2 and "cannot import 'no_such_package_xyz'" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_study_file_imports_and_env_table(tmp_path):
    path = tmp_path / "cliff.toml"
    path.write_text('[study]\nagent = "ppo"\nenv = "CliffCircular-v1"\nsteps = 2048\n'
                    'imports = ["cliffcircular"]\n\n[env]\nextra_cliff_num = 2\n\n'
                    '[space.lr]\nvalues = [0.001]\n')
    defn = load_study(path)
    assert defn.imports == ("cliffcircular",) and defn.env_options == {"extra_cliff_num": 2}
    path.write_text(path.read_text().replace("extra_cliff_num = 2", "extra_cliffs = 2"))
    with pytest.raises(UsageError, match=r"\[env\]: unknown env option 'extra_cliffs'"):
        load_study(path)
