"""A study that cannot run is refused in one line, exit status 2, before its storage exists:
wrong types in the study file, an ε outside (0, 1), a search space Optuna cannot draw from or
whose points make bad configs, an agent that does not fit the env."""

import textwrap

import pytest

from safedrl.cli import main
from studies.definition import load_study

HEAD = """
[study]
agent = "{agent}"
env = "{env}"
steps = 200
eval_episodes = 1
certify_episodes = 3
sampler = "{sampler}"
{trials}
"""


def _study(tmp_path, body: str, agent: str = "ppo", env: str = "cartpole",
           sampler: str = "random", head: str | None = None):
    trials = "trials = 2" if sampler != "grid" else ""
    text = head if head is not None else HEAD.format(agent=agent, env=env, sampler=sampler,
                                                     trials=trials)
    path = tmp_path / "bad.toml"
    path.write_text(textwrap.dedent(text) + textwrap.dedent(body))
    return path


LR = '[space.lr]\nvalues = [1e-3]\n'

CASES = {
    "epsilon not a number": ('epsilon = "abc"\n' + LR, {},
                             "[study] epsilon must be a number in (0, 1), got 'abc'"),
    "epsilon above 1": ("epsilon = 5.0\n" + LR, {}, "[study] epsilon must lie in (0, 1), got 5.0"),
    "epsilon zero": ("epsilon = 0\n" + LR, {}, "[study] epsilon must lie in (0, 1), got 0"),
    "description not a string": ("description = 5\n" + LR, {},
                                 "[study] description must be a string, got 5"),
    "study not a table": ("", {"head": "study = 5\n"}, "study must be a table ([study]), got 5"),
    "space not a table": ("", {"head": "space = 3\n" + HEAD.format(
        agent="ppo", env="cartpole", sampler="grid", trials="")},
                          "space must be a table ([space]), got 3"),
    "range of strings": ('[space.lr]\nlow = "a"\nhigh = "b"\n', {},
                         "[space.lr] low and high must be finite numbers, got 'a' and 'b'"),
    "negative log range": ("[space.lr]\nlow = -1e-3\nhigh = 1e-2\nlog = true\n", {},
                           "[space.lr] log = true needs low > 0, got -0.001"),
    "zero log range": ("[space.lr]\nlow = 0.0\nhigh = 1e-2\nlog = true\n", {},
                       "[space.lr] log = true needs low > 0, got 0.0"),
    "infinite bound": ("[space.lr]\nlow = 1e-4\nhigh = inf\n", {},
                       "[space.lr] low and high must be finite numbers, got 0.0001 and inf"),
    "nan bound": ("[space.lr]\nlow = nan\nhigh = 1e-2\n", {}, "must be finite numbers"),
    "float range on an int field": ("[space.n_steps]\nlow = 64.5\nhigh = 128.0\n", {},
                                    "[space.n_steps] n_steps is an integer field: low and high "
                                    "must be whole numbers, got 64.5 and 128.0"),
    "range on a string field": ("[space.activation]\nlow = 1\nhigh = 2\n", {},
                                "[space.activation] is a range, but activation is not a number "
                                "field: give values = [...]"),
    "log not a boolean": ('[space.lr]\nlow = 1e-4\nhigh = 1e-2\nlog = "yes"\n', {},
                          "[space.lr] log must be true or false, got 'yes'"),
    "unknown range key": ("[space.lr]\nlow = 1e-4\nhigh = 1e-2\nstep = 1e-4\n", {},
                          "[space.lr] unknown key(s) ['step']"),
    "range end out of the config's range": (
        "[space.clip_range]\nlow = -0.1\nhigh = 0.3\n", {},
        "at clip_range = -0.1 in the search space: bad ppo config: clip_range must be positive"),
    "points bad only together": (
        "[space.n_steps]\nvalues = [64, 128]\n[space.batch_size]\nvalues = [64, 128]\n",
        {"sampler": "grid"},
        "at n_steps = 64, batch_size = 128 in the search space: bad ppo config: batch_size "
        "must lie in [1, n_steps]"),
    "a value that builds with no other corner": (
        "[space.n_steps]\nvalues = [64, 128]\n[space.batch_size]\nvalues = [256, 512]\n", {},
        "batch_size must lie in [1, n_steps]"),
    "steps past the cap": (LR, {"head": HEAD.format(agent="ppo", env="cartpole",
                                                     sampler="grid", trials="").replace(
        "steps = 200", "steps = 10000000000000")}, "[study] steps must be at most"),
    "certify episodes past the cap": (LR, {"head": HEAD.format(
        agent="ppo", env="cartpole", sampler="grid", trials="").replace(
        "certify_episodes = 3", "certify_episodes = 2000000")},
        "[study] certify_episodes must lie in [1, 1,000,000], got 2,000,000"),
    "no evaluation episodes": (LR, {"head": HEAD.format(
        agent="ppo", env="cartpole", sampler="grid", trials="").replace(
        "eval_episodes = 1", "eval_episodes = 0")}, "[study] eval_episodes must be positive, got 0"),
    "a table as a value": ("[space.lr]\nvalues = [{a = 1}]\n", {},
                           "[space.lr] values must be numbers, strings, booleans or lists"),
    "a table in fixed": ("[fixed]\nlr = {a = 1}\n" + LR, {},
                         "[fixed] lr must be a number, string, boolean or list"),
    "td3 on cartpole": ("[space.lr]\nlow = 1e-4\nhigh = 1e-3\n", {"agent": "td3"},
                        "td3 needs a continuous (flat Box) action space, got Discrete(2); for "
                        "discrete actions use dqn or ppo (env cartpole)"),
    "dqn on continuous actions": (LR, {"agent": "dqn", "env": "drone"},
                                  "dqn needs a discrete action space"),
    "residual on discrete actions": (LR + '[fixed]\nresidual = "rule"\n', {},
                                     "residual='rule' adds to a Box action"),
    "residual drawn on discrete actions": ('[space.residual]\nvalues = ["none", "rule"]\n',
                                           {}, "residual='rule' adds to a Box action"),
    "residual with a shield": (LR + '[fixed]\nresidual = "rule"\nshield = "rule"\n',
                               {"agent": "safeguard", "env": "swarm"},
                               "residual and shield cannot be combined"),
    "shield of another env": ('[space.shield]\nvalues = ["none", "drone-pid"]\n',
                              {"agent": "safeguard"},
                              "controller 'drone-pid': controller 'drone-pid' drives"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_study_that_cannot_run_is_refused_before_anything_is_written(in_tmp, capsys, case):
    body, options, message = CASES[case]
    path = _study(in_tmp, body, **options)
    assert main(["study", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("safedrl: error: "), err
    assert message in lines[0], err
    assert sorted(p.name for p in in_tmp.iterdir()) == ["bad.toml"]  # no storage, no runs


def test_a_range_that_fits_is_accepted(tmp_path):
    path = _study(tmp_path, "[space.lr]\nlow = 1e-4\nhigh = 1e-2\nlog = true\n"
                  "[space.n_steps]\nlow = 64\nhigh = 256\n[fixed]\nbatch_size = 32\n")
    defn = load_study(path)
    assert [(p.name, p.integer, p.log) for p in defn.space] == [
        ("lr", False, True), ("n_steps", True, False)]


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_a_heartbeat_that_is_not_positive_seconds_is_refused(in_tmp, capsys, value):
    path = _study(in_tmp, LR)
    assert main(["study", str(path), "--heartbeat", value]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"safedrl: error: --heartbeat must be positive seconds, got {float(value)}"
    assert sorted(p.name for p in in_tmp.iterdir()) == ["bad.toml"]


def test_a_sampled_space_with_some_bad_combinations_is_accepted(tmp_path):
    # A sampler draws points: batch_size 256 only fails with a small drawn n_steps, so the
    # space can run (a draw that cannot fails as its trial); a grid would run the bad point.
    body = "[space.n_steps]\nlow = 128\nhigh = 2048\n[space.batch_size]\nvalues = [64, 256]\n"
    assert [p.name for p in load_study(_study(tmp_path, body, sampler="tpe")).space] == [
        "n_steps", "batch_size"]
