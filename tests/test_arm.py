import json
import math

import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import controllers.arm_rule as arm_rule
from controllers import controller_class, make_controller
from controllers.arm_rule import ArmRuleController
from envs import make_env, resolve_env_id
from envs.arm import (
    DISC_SIDE,
    GAP_CAP,
    JOINT_LIMIT_TOL,
    LINK_RADIUS,
    START_CLEARANCE,
    TARGET_CLEARANCE,
    ArmEnv,
    split_obs,
)
from envs.arm_geometry import chain_points, disc_clearance, mass_matrix, two_link_ik
from safedrl.cli import main
from safedrl.evaluation import evaluate


def _first_seed_with_disc(env, start=0):
    for seed in range(start, start + 50):
        env.reset(seed=seed)
        if env.unwrapped.disc_centre is not None:
            return seed
    raise AssertionError("no disc in 50 episodes")


def _set_pose(env, q):
    u = env.unwrapped
    for j, v in enumerate(q):
        p.resetJointState(u.body, j, float(v), 0.0, physicsClientId=u.client)


@pytest.mark.parametrize("options", [{}, {"n_links": 3, "action_mode": "torque"}])
def test_check_env_passes(options):
    env = make_env("arm", **options)
    check_env(env.unwrapped)
    env.close()


def test_rgb_array_renders_headless():
    env = make_env("arm", render_mode="rgb_array")
    check_env(env.unwrapped)
    env.reset(seed=_first_seed_with_disc(env))
    img = env.render()
    assert img.shape == (256, 256, 3) and img.dtype == np.uint8
    reddish = (img[..., 0] > 150) & (img[..., 1] < 100) & (img[..., 2] < 100)
    assert reddish.sum() > 20  # the disc is drawn
    env.close()


def test_alias_threshold_and_close():
    env = make_env("arm")
    assert env.spec.id == resolve_env_id("arm") == "safedrl/PlanarArm-v0"
    assert env.spec.max_episode_steps == 200 and env.spec.reward_threshold == 15.0
    client = env.unwrapped.client
    env.close()
    assert not p.isConnected(physicsClientId=client)


def test_bad_options_raise_clearly():
    with pytest.raises(ValueError, match=r"n_links must be one of \[2, 3\], got 5"):
        make_env("arm", n_links=5)
    with pytest.raises(ValueError, match="action_mode must be one of torque, velocity"):
        ArmEnv(action_mode="force")
    with pytest.raises(ValueError, match="disc_prob"):
        ArmEnv(disc_prob=1.5)
    with pytest.raises(ValueError, match="progress must be one of joint, tip, got 'x'"):
        ArmEnv(progress="x")


def test_geometry_ik_and_mass_matrix_match_pybullet():
    for x, y in [(0.6, 0.2), (-0.3, -0.5), (0.05, 0.85)]:
        sols = two_link_ik(x, y, 0.5, 0.4)
        assert len(sols) == 2
        for q in sols:
            np.testing.assert_allclose(chain_points(np.array(q), (0.5, 0.4))[-1], [x, y],
                                       atol=1e-12)
    assert two_link_ik(1.0, 0.0, 0.5, 0.4) == []
    # A straight arm along x, a disc above it: the gap is the height minus radius and thickness.
    pts = chain_points(np.zeros(2), (0.5, 0.4))
    assert disc_clearance(pts, (0.3, 0.2), 0.05, 0.025) == pytest.approx(0.2 - 0.075)
    assert disc_clearance(pts, (1.2, 0.0), 0.05, 0.025) == pytest.approx(0.3 - 0.075)
    env = ArmEnv(n_links=3)
    for q in ([0.3, -1.0, 0.5], [2.0, 1.5, -1.0]):
        bullet = np.array(p.calculateMassMatrix(env.body, q, physicsClientId=env.client))
        np.testing.assert_allclose(mass_matrix(np.array(q), env.lengths, env.masses), bullet,
                                   atol=1e-9)
    grid = env.grid
    np.testing.assert_allclose(grid.clearance((0.2, 0.4), 0.07, LINK_RADIUS),
                               disc_clearance(grid.points, (0.2, 0.4), 0.07, LINK_RADIUS),
                               atol=1e-12)
    env.close()


def test_observation_names_the_state():
    env = make_env("arm")
    seed = _first_seed_with_disc(env)
    obs, _ = env.reset(seed=seed)
    obs, *_ = env.step(env.action_space.sample())
    u, parts = env.unwrapped, split_obs(obs, 2)
    q = np.arctan2(parts["sin"], parts["cos"])
    tip = chain_points(q, u.lengths)[-1]
    np.testing.assert_allclose(parts["tip"], tip, atol=1e-5)
    np.testing.assert_allclose(parts["target"], u.target, atol=1e-6)
    np.testing.assert_allclose(parts["to_target"], u.target - tip, atol=1e-5)
    np.testing.assert_allclose(parts["disc_centre"], u.disc_centre, atol=1e-6)
    assert parts["disc_radius"][0] == pytest.approx(u.disc_radius) and parts["has_disc"][0] == 1
    np.testing.assert_allclose(parts["joint_pos"], q / u.upper, atol=1e-5)
    pts = chain_points(q, u.lengths)
    for i in range(2):
        gap = disc_clearance(pts[i:i + 2], u.disc_centre, u.disc_radius, LINK_RADIUS)
        assert parts["link_gap"][i] == pytest.approx(min(gap, GAP_CAP), abs=1e-5)
    # The joint angles still to turn lead to a configuration that puts the tip on the target,
    # the nearer (lever-weighted) of the target's solutions.
    goal = q + math.pi * parts["to_goal"]
    np.testing.assert_allclose(chain_points(goal, u.lengths)[-1], u.target, atol=1e-5)
    lever = np.array([0.9, 0.4])
    assert np.linalg.norm((goal - q) * lever) == pytest.approx(_phi_from_obs(obs, u), abs=1e-5)
    assert obs.shape == (22,) and obs.dtype == np.float32
    assert env.observation_space.contains(obs)


def _phi_from_obs(obs, u):
    """The joint-space distance to the nearer goal configuration, from the observation."""
    q = np.arctan2(obs[:2], obs[2:4])
    lever = np.array([0.9, 0.4])
    return min(np.linalg.norm((g - q) * lever) for g in u.goal_configs(u.target))


@pytest.mark.parametrize("progress", ["joint", "tip"])
def test_progress_is_paid_step_by_step_as_documented(progress):
    """Each step pays 10 d0 (phi_prev - phi) / phi_0 in joint space (phi worked out here
    from the observations) or 10 (d_prev - d) for the tip; so an episode's terms sum to
    10 d0 (1 - phi_T / phi_0) or 10 (d0 - d_T), and dithering cannot inflate them."""
    env = make_env("arm", progress=progress, disc_prob=1.0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    for seed in range(3):
        obs, info = env.reset(seed=seed)
        d0, phi0 = info["distance"], _phi_from_obs(obs, u)
        d_prev, phi_prev, total = d0, phi0, 0.0
        for _ in range(120):
            obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
            phi = _phi_from_obs(obs, u)
            expected = (10 * (d_prev - info["distance"]) if progress == "tip"
                        else 10 * d0 * (phi_prev - phi) / phi0)
            assert info["progress"] == pytest.approx(expected, abs=1e-4)
            total += info["progress"]
            d_prev, phi_prev = info["distance"], phi
            if term or trunc:
                break
        whole = (10 * (d0 - info["distance"]) if progress == "tip"
                 else 10 * d0 * (1 - phi / phi0))
        assert total == pytest.approx(whole, abs=1e-3)


def test_joint_progress_pays_the_long_way_round():
    """A target across the first joint's limit: turning the long way (the only way) is paid
    as progress in joint space, where the tip-distance reward pays it negatively at first."""
    sums = {}
    for progress in ("joint", "tip"):
        env = make_env("arm", action_mode="velocity", disc_prob=0.0, progress=progress)
        u = env.unwrapped
        env.reset(seed=0)
        _set_pose(env, [math.radians(150), 0.0])
        u.target = 0.85 * np.array([math.cos(math.radians(-150)), math.sin(math.radians(-150))])
        u._tx, u._ty = float(u.target[0]), float(u.target[1])
        u._goal_list = [g.tolist() for g in u.goal_configs(u.target)]
        _, info = u._observe()
        u._phi = u._goal_phi if progress == "joint" else info["distance"]
        u._progress_scale = 10 * info["distance"] / u._phi if progress == "joint" else 10.0
        total = 0.0
        for _ in range(10):  # turn the first joint toward 0, away from the limit
            _, _, _, _, info = env.step(np.array([-1.0, 0.0]))
            total += info["progress"]
        sums[progress] = total
    assert sums["joint"] > 0.5 and sums["tip"] < -0.5


def test_episodes_are_posed_as_documented():
    env = make_env("arm")
    u = env.unwrapped
    discs = 0
    for seed in range(60):
        obs, info = env.reset(seed=seed)
        assert info["cost"] == 0.0 and info["danger"] == [] and info["margin"] > 0
        assert u.goal_configs(u.target)
        parts = split_obs(obs, 2)
        if u.disc_centre is None:
            assert not np.concatenate([parts["disc_centre"], parts["disc_radius"],
                                       parts["has_disc"]]).any()
            np.testing.assert_allclose(parts["link_gap"], GAP_CAP, rtol=1e-6)
            continue
        discs += 1
        q = np.arctan2(obs[:2], obs[2:4])
        pts = chain_points(q, u.lengths)
        assert disc_clearance(pts, u.disc_centre, u.disc_radius, LINK_RADIUS) >= \
            START_CLEARANCE - 1e-6
        assert np.linalg.norm(u.target - u.disc_centre) >= u.disc_radius + LINK_RADIUS + \
            TARGET_CLEARANCE
        # The disc sits across the straight line from the start tip to the target.
        tip, line = pts[-1], u.target - pts[-1]
        off = u.disc_centre - tip
        side = abs(line[0] * off[1] - line[1] * off[0]) / np.linalg.norm(line)
        assert side <= DISC_SIDE * u.disc_radius + 1e-9
    assert 20 <= discs <= 40  # disc_prob 0.5
    assert split_obs(ArmEnv(disc_prob=0.0).reset(seed=1)[0], 2)["has_disc"][0] == 0.0


def _rollout(env, seed, history=0):
    rng = np.random.default_rng(1)
    if history:  # a different past must not leak into the episode
        env.reset(seed=seed + 1000)
        for _ in range(history):
            env.step(rng.uniform(-1, 1, 2))
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(2)
    for _ in range(80):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
        out.append(np.append(obs, [r, info["cost"], info["margin"]]))
        if term or trunc:
            break
    return np.concatenate(out)


def test_same_seed_same_trajectory():
    a = _rollout(make_env("arm"), 7)
    np.testing.assert_array_equal(a, _rollout(make_env("arm"), 7))
    np.testing.assert_array_equal(a, _rollout(make_env("arm"), 7, history=150))
    assert not np.array_equal(a, _rollout(make_env("arm"), 8))


def test_driving_a_link_into_the_disc_is_keep_out():
    env = make_env("arm", action_mode="velocity")
    u = env.unwrapped
    env.reset(seed=_first_seed_with_disc(env))
    centre, radius = u.disc_centre, u.disc_radius
    # Swing the straight arm toward the disc centre with a P law on the joint angles.
    goal = np.array([math.atan2(centre[1], centre[0]), 0.0])
    obs, _, _, _, info = env.step(np.zeros(2))
    entered = None
    for k in range(150):
        q = np.arctan2(obs[:2], obs[2:4])
        assert info["margin"] == pytest.approx(min(
            disc_clearance(chain_points(q, u.lengths), centre, radius, LINK_RADIUS),
            min((min(v - lo, hi - v) - JOINT_LIMIT_TOL) * lever for v, lo, hi, lever in
                zip(q, u.lower, u.upper, (0.9, 0.4), strict=True))), abs=1e-5)
        if "keep_out" in info["danger"]:
            entered = k
            break
        obs, _, _, _, info = env.step(np.clip(2.0 * (goal - q), -1, 1))
    assert entered is not None
    assert info["cost"] == 1.0 and info["margin"] <= 0.0
    # Pointing straight through the centre: the link crosses it, the gap is −(r + thickness).
    _set_pose(env, goal)
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["danger"] == ["keep_out"]
    assert info["margin"] == pytest.approx(-(radius + LINK_RADIUS), abs=1e-3)


@pytest.mark.parametrize("action_mode", ["velocity", "torque"])
def test_driving_a_joint_to_its_limit_is_joint_limit(action_mode):
    env = make_env("arm", disc_prob=0.0, action_mode=action_mode)
    u = env.unwrapped
    _, info = env.reset(seed=3)
    assert info["danger"] == [] and info["margin"] > 0
    for _ in range(120):  # the elbow driven as hard as the action allows
        obs, _, _, _, info = env.step(np.array([0.0, 1.0]))
        if info["danger"]:
            break
    for _ in range(30):  # held against the limit, which PyBullet lets it overshoot a hair
        obs, _, _, _, info = env.step(np.array([0.0, 1.0]))
        assert u.observation_space.contains(obs)
    q2 = math.atan2(obs[1], obs[3])
    assert info["danger"] == ["joint_limit"] and info["cost"] == 1.0
    assert u.upper[1] - JOINT_LIMIT_TOL <= q2 <= u.upper[1] + 0.02  # PyBullet holds the limit
    assert info["margin"] <= 0.0


@pytest.mark.parametrize("n_links,action_mode", [(2, "torque"), (2, "velocity"), (3, "torque")])
def test_rule_controller_reaches_targets_around_the_disc(n_links, action_mode):
    env = make_env("arm", n_links=n_links, action_mode=action_mode)
    u = env.unwrapped
    ctl = make_controller("rule", "safedrl/PlanarArm-v0", u)
    assert isinstance(ctl, ArmRuleController)
    result = evaluate(ctl, env, 20, seed=0, name="rule")
    discs = 0
    for seed in range(20):
        env.reset(seed=seed)
        discs += u.disc_centre is not None
    reached = sum(ep.length < 200 for ep in result.episodes)  # terminated = held the target
    s = result.summary()
    assert discs >= 6
    assert reached >= 19
    assert s["violations"] == 0 and s["danger_reasons"] == {}
    assert s["return_mean"] > 15.0  # the registered reward_threshold


def test_the_detour_is_what_keeps_the_arm_out(monkeypatch):
    """With planning switched off (every straight joint path taken) the disc is entered."""
    env = make_env("arm")
    monkeypatch.setattr(arm_rule, "SAFE_CLEARANCE", -math.inf)
    result = evaluate(ArmRuleController(env.unwrapped), env, 20, seed=0)
    assert result.summary()["danger_reasons"].get("keep_out", 0) > 0


def test_rule_resolves_and_evals_from_the_cli(capsys):
    assert controller_class("rule", "safedrl/PlanarArm-v0") is ArmRuleController
    assert main(["eval", "rule", "arm", "--episodes", "3", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["env"] == "arm" and out["episodes"] == 3 and out["violations"] == 0



def test_rule_plans_again_when_handed_an_arm_someone_else_moved():
    """As a shield's backup the rule gets the arm back from a learner mid-episode: it plans
    from where the arm is (instead of dragging it back to its old reference) and still
    reaches the target, entering the danger set only when handed the arm inside it."""
    env = make_env("arm", disc_prob=1.0)
    ctl = ArmRuleController(env.unwrapped)
    rng = np.random.default_rng(0)
    reached, turned_back, steps = 0, 0, []
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        ctl.reset()
        for _ in range(5):
            obs, _, _, _, info = env.step(ctl.act(obs))
        push = rng.uniform(-1, 1, 2)
        for _ in range(12):  # the learner's turn
            obs, _, _, _, info = env.step(push)
        handed_in_danger = info["margin"] <= 0.0
        first = 0.0
        for t in range(183):
            obs, _, term, trunc, info = env.step(ctl.act(obs))
            assert handed_in_danger or not info["danger"], seed
            first += info["progress"] if t < 10 else 0.0
            if term or trunc:
                break
        reached += bool(info["reached"])
        turned_back += first < 0
        steps.append(t + 1)
    assert reached >= 19
    # Tracking the old reference instead turns back in 10 of these 20 episodes and takes 103
    # steps on average to finish; planning again, 4 and 93.
    assert turned_back <= 6 and np.mean(steps) < 99


def test_rule_leaves_the_disc_band_when_handed_the_arm_inside_it():
    """Handed the arm closer to the disc than the world's path clearance (a shield's backup
    can be), the rule's plan leaves that band the way out instead of heading straight for the
    goal: before the band was made dear rather than forbidden, 14 of these 60 handovers went
    into the disc."""
    env = make_env("arm", disc_prob=1.0)
    u = env.unwrapped
    ctl = ArmRuleController(u)
    entered = reached = 0
    for lo, hi in ((0.0, 0.02), (0.02, 0.035)):
        for seed in range(30):
            env.reset(seed=seed)
            clear = u.grid.clearance(u.disc_centre, u.disc_radius, LINK_RADIUS)
            cells = np.argwhere((clear > lo) & (clear <= hi))
            i, j = cells[len(cells) // 2]
            _set_pose(env, [u.grid.axes[0][i], u.grid.axes[1][j]])
            obs, _ = u._observe()
            ctl.reset()
            inside = False
            for _ in range(200):
                obs, _, term, _, info = env.step(ctl.act(obs))
                inside |= "keep_out" in info["danger"]
                if term:
                    break
            entered += inside
            reached += bool(info["reached"])
    assert reached == 60 and entered <= 3
