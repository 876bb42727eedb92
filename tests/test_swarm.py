"""The swarm world (issue 16, items 1-2): N Crazyflies swapping places through obstacles in one
PyBullet scene, with its danger set naming the vehicles."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from envs import make_env
from envs.crazyflie import COLLISION_RADIUS
from envs.quiet_pybullet import p


def test_it_is_a_gymnasium_env_and_its_episodes_are_seeded():
    env = make_env("swarm")
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert env.action_space.shape == (12,) and env.observation_space.shape == (90,)
        runs = []
        for _ in range(2):
            obs, _ = env.reset(seed=4)
            env.action_space.seed(4)
            trace = [obs]
            for _ in range(20):
                obs, *_ = env.step(env.action_space.sample())
                trace.append(obs)
            runs.append(np.array(trace))
        assert np.array_equal(runs[0], runs[1])
    finally:
        env.close()


def test_layout_swaps_places_and_keeps_obstacles_off_the_paths_ends():
    env = make_env("swarm", options={"n_drones": "4", "obstacles": "6"}).unwrapped
    try:
        env.reset(seed=0)
        starts = np.array([s["pos"] for s in env.states()])
        np.testing.assert_allclose(env.goals[:, :2], -starts[:, :2], atol=1e-9)
        ends = np.concatenate([starts[:, :2], env.goals[:, :2]])
        gaps = np.linalg.norm(ends[:, None] - env.obstacle_xy[None], axis=2)
        assert gaps.min() >= 0.35
        first = env.obstacle_xy.copy()
        env.reset(seed=1)
        assert not np.allclose(first, env.obstacle_xy)  # seeded anew
    finally:
        env.close()


def test_hovering_in_place_is_outside_the_danger_set():
    env = make_env("swarm")
    try:
        env.reset(seed=0)
        for _ in range(60):
            _, reward, terminated, _, info = env.step(np.zeros(12))
        assert not terminated and info["danger"] == [] and info["margin"] > 0
        assert reward < 0  # far from the goals
    finally:
        env.close()


def test_danger_reasons_name_the_vehicles():
    env = make_env("swarm").unwrapped
    try:
        env.reset(seed=0)
        c = env.client
        # Two vehicles 0.15 m apart (separation 0.2), the third tilted past the limit.
        p.resetBasePositionAndOrientation(env.bodies[0], [0.5, 0.5, 1.0], [0, 0, 0, 1],
                                          physicsClientId=c)
        p.resetBasePositionAndOrientation(env.bodies[1], [0.65, 0.5, 1.0], [0, 0, 0, 1],
                                          physicsClientId=c)
        p.resetBasePositionAndOrientation(env.bodies[2], [-0.5, -0.5, 1.0],
                                          p.getQuaternionFromEuler([0.8, 0, 0]),
                                          physicsClientId=c)
        env._read_states()
        info = env._safety([])
        assert "separation(0,1)" in info["danger"] and "tilt(2)" in info["danger"]
        assert info["cost"] == 1.0 and info["margin"] < 0
    finally:
        env.close()


def test_a_collision_ends_the_episode_at_minus_1000_and_the_rest_of_it():
    env = make_env("swarm", options={"obstacles": "0"}).unwrapped
    try:
        env.reset(seed=0)
        c = env.client
        # Two airframes overlapping: contact at the next physics step.
        p.resetBasePositionAndOrientation(env.bodies[0], [0.0, 0.0, 1.0], [0, 0, 0, 1],
                                          physicsClientId=c)
        p.resetBasePositionAndOrientation(env.bodies[1], [COLLISION_RADIUS, 0.0, 1.0],
                                          [0, 0, 0, 1], physicsClientId=c)
        _, reward, terminated, _, info = env.step(np.zeros(12))
        from envs.drone import hover_terms

        rate = sum(hover_terms(s) + float(np.linalg.norm(g - s["pos"]))
                   for s, g in zip(env.states(), env.goals, strict=True))
        assert terminated and reward == pytest.approx(-1000.0 - 299 * rate)
        assert reward < -2000.0  # a crash at the start pays worse than hovering there (-2160)
        assert "contact(0)" in info["danger"] and "contact(1)" in info["danger"]
        # Split by vehicle: each pays its own rest of the episode; the two in contact share
        # the -1000; the parts sum to the reward.
        shares = info["vehicle_rewards"]
        own = [299 * -(hover_terms(s) + float(np.linalg.norm(g - s["pos"])))
               for s, g in zip(env.states(), env.goals, strict=True)]
        np.testing.assert_allclose(shares, [own[0] - 500.0, own[1] - 500.0, own[2]])
        assert float(np.sum(shares)) == pytest.approx(reward)
    finally:
        env.close()


def test_the_reward_is_split_by_vehicle_at_every_step():
    env = make_env("swarm")
    try:
        env.reset(seed=3)
        rng = np.random.default_rng(0)
        for _ in range(20):
            _, reward, terminated, _, info = env.step(rng.uniform(-1, 1, 12))
            shares = info["vehicle_rewards"]
            assert shares.shape == (3,) and np.all(shares < 0.0)
            assert float(shares.sum()) == pytest.approx(reward, rel=1e-12)
            if terminated:
                break
    finally:
        env.close()


def _lockstep(options_a, options_b):
    base = {"action_mode": "position", "obstacles": "0"}
    return (make_env("swarm", options={**base, **options_a}),
            make_env("swarm", options={**base, **options_b}))


def test_the_progress_term_pays_each_vehicles_approach_and_nothing_else():
    # The same seeded flights with and without the term, each ending in a climb out of the
    # fence (a crash, with fence_ends): the rewards differ by the weight times each vehicle's
    # fall in distance to its goal at every step, the crash step unscaled, in both episodes.
    plain, shaped = _lockstep({"fence_ends": "true"},
                              {"fence_ends": "true", "progress_weight": "30"})
    try:
        rng = np.random.default_rng(1)
        for seed in (4, 6):
            plain.reset(seed=seed)
            shaped.reset(seed=seed)
            goals = shaped.unwrapped.goals
            before = np.linalg.norm(goals - shaped.unwrapped._positions(), axis=1)
            for step in range(300):
                action = rng.uniform(-1, 1, 9) if step < 10 else np.tile([0.0, 0.0, 1.0], 3)
                _, r0, t0, _, info0 = plain.step(action)
                _, r1, t1, _, info1 = shaped.step(action)
                after = np.linalg.norm(goals - shaped.unwrapped._positions(), axis=1)
                expected = 30.0 * (before - after)
                np.testing.assert_allclose(info1["vehicle_rewards"] - info0["vehicle_rewards"],
                                           expected, atol=1e-9)
                assert r1 - r0 == pytest.approx(float(expected.sum()), abs=1e-9)
                assert t0 == t1
                before = after
                if t0:
                    break
            assert t0, "the climb must end the episode"
    finally:
        plain.close()
        shaped.close()


@pytest.mark.parametrize("direction", [(0.0, 0.0, 1.0), (1.0, 0.0, 0.0)])
def test_fence_ends_makes_leaving_the_geofence_a_crash(direction):
    # Every vehicle flies at full command up over the 2 m ceiling, or sideways out of the
    # 1.8 m square. The plain world goes on (geofence is a danger reason only); with
    # fence_ends, that step ends the episode: each vehicle's share is its hover terms times
    # the steps left, and the -1000 is split among the vehicles outside.
    plain, ending = _lockstep({}, {"fence_ends": "true"})
    try:
        plain.reset(seed=5)
        ending.reset(seed=5)
        action = np.tile(direction, 3)
        for _ in range(299):
            _, r0, t0, _, info0 = plain.step(action)
            _, r1, t1, _, info1 = ending.step(action)
            outside = sorted(int(d[9:-1]) for d in info0["danger"] if d.startswith("geofence"))
            assert sorted(ending.unwrapped._outside_fence()) == outside
            assert not t0
            if outside:
                break
            assert not t1 and r1 == pytest.approx(r0)
        assert outside and t1
        expected = info0["vehicle_rewards"] * (300 - ending.unwrapped._steps)
        expected[outside] += -1000.0 / len(outside)
        np.testing.assert_allclose(info1["vehicle_rewards"], expected, rtol=1e-12)
        assert r1 == pytest.approx(float(expected.sum()))
    finally:
        plain.close()
        ending.close()


@pytest.mark.parametrize("n", [1, 8])
def test_one_to_eight_vehicles(n):
    env = make_env("swarm", options={"n_drones": str(n), "obstacles": "8"})
    try:
        obs, _ = env.reset(seed=2)
        assert obs.shape == (n * 30,) and env.action_space.shape == (4 * n,)
        obs, *_ = env.step(np.zeros(4 * n))
        assert np.isfinite(obs).all()
    finally:
        env.close()


@pytest.mark.parametrize("options, message", [
    ({"n_drones": "9"}, "n_drones must lie in"), ({"obstacles": "-1"}, "obstacles must lie"),
    ({"separation": "0"}, "separation must be > 0"), ({"arena": "1.0"}, "arena"),
    ({"obstacle_radius": "0.5"}, "4 obstacles cannot be placed"),
    ({"n_drones": "8", "separation": "1.0"}, "closer than the separation"),
    ({"action_mode": "rpm"}, "action_mode must be one of 'motors', 'position'"),
    ({"reference_range": "0"}, "reference_range must be > 0"),
    ({"progress_weight": "-1"}, "progress_weight must be >= 0 and finite"),
    ({"min_obstacles": "5"}, r"min_obstacles must lie in \[0, obstacles = 4\]"),
    ({"min_obstacles": "-1"}, "min_obstacles must lie in"),
    ({"frame": "body"}, "frame must be one of 'world', 'goal'"),
    ({"frame": "goal"}, "frame='goal' turns the position references: it needs"),
])
def test_bad_options_are_one_line(options, message):
    from safedrl.errors import UsageError

    with pytest.raises(UsageError, match=message):
        make_env("swarm", options=options)


def _fly(seed, controller, options=None):
    from controllers import make_controller

    env = make_env("swarm", options=options)
    try:
        rule = make_controller(controller, "safedrl/Swarm-v0", env)
        obs, _ = env.reset(seed=seed)
        rule.reset()
        total, contact = 0.0, False
        for _ in range(300):
            obs, reward, terminated, truncated, info = env.step(rule.act(obs))
            total += reward
            contact |= any(d.startswith("contact") for d in info["danger"])
            if terminated or truncated:
                break
        world = env.unwrapped
        distance = np.linalg.norm(world.goals - np.array([s["pos"] for s in world.states()]),
                                  axis=1)
        return total, contact, distance
    finally:
        env.close()


def test_the_rule_controller_swaps_the_vehicles_without_touching():
    # Measured on 100 seeds (docs/worlds.md): no contact, 0.30 m mean final distance to the
    # goals, return -1457 against -2160 for hovering in place. Asserted with margins on 4.
    results = [_fly(seed, "rule") for seed in range(4)]
    assert not any(contact for _, contact, _ in results)
    assert np.mean([d.mean() for _, _, d in results]) < 0.8
    assert np.mean([total for total, _, _ in results]) > -1900.0


def test_it_renders_its_obstacles_red_and_the_same_episodes(tmp_path):
    from safedrl.app import evaluate_decider

    plain = evaluate_decider("rule", "swarm", episodes=1).summary(0.05)
    filmed = evaluate_decider("rule", "swarm", episodes=1, video=tmp_path / "v")
    assert filmed.summary(0.05)["return_mean"] == plain["return_mean"]
    import imageio.v3 as iio

    frame = iio.imread(next((tmp_path / "v").glob("*.mp4")), index=5)
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    assert frame.shape == (360, 480, 3) and ((r > 120) & (r > 2 * g) & (r > 2 * b)).sum() > 200


def test_position_mode_is_a_gymnasium_env_with_three_numbers_a_vehicle():
    env = make_env("swarm", options={"action_mode": "position"})
    try:
        check_env(env.unwrapped, skip_render_check=True)
        assert env.action_space.shape == (9,) and env.observation_space.shape == (90,)
        obs, _ = env.reset(seed=1)
        start = np.array([s["pos"] for s in env.unwrapped.states()])
        toward = np.zeros(9)
        toward[0] = 1.0  # vehicle 0: 0.7 m along +x; the others hold where they are
        for _ in range(45):
            obs, _, terminated, _, info = env.step(toward)
            assert not terminated
        moved = np.array([s["pos"] for s in env.unwrapped.states()]) - start
        assert 0.4 < moved[0, 0] < 0.9 and abs(moved[0, 1]) < 0.1  # its PID flew it there
        assert np.abs(moved[1:]).max() < 0.1
    finally:
        env.close()


def test_the_rule_controller_flies_both_action_modes_alike():
    # Its PIDs move into the env in position mode and read the true state there instead of
    # the float32 observation: the same flights to rounding (equal to 0.01 on these seeds).
    for seed in (0, 5):
        motors, _, d_motors = _fly(seed, "rule")
        position, _, d_position = _fly(seed, "rule", {"action_mode": "position"})
        assert position == pytest.approx(motors, rel=1e-3)
        np.testing.assert_allclose(d_position, d_motors, atol=0.01)


def test_the_mpc_refuses_position_mode_in_one_line():
    from controllers import make_controller
    from safedrl.errors import UsageError

    for options, message in (({"action_mode": "position"},
                              "commands motors; this swarm has action_mode"),
                             ({"min_obstacles": "1"},
                              "fixed obstacle count; this swarm draws 1-4")):
        env = make_env("swarm", options=options)
        try:
            with pytest.raises(UsageError, match=message):
                make_controller("mpc", "safedrl/Swarm-v0", env)
        finally:
            env.close()


def test_a_short_reference_range_keeps_the_rule_controllers_heading():
    from controllers import make_controller

    env = make_env("swarm", options={"action_mode": "position", "reference_range": "0.3"})
    try:
        rule = make_controller("rule", "safedrl/Swarm-v0", env)
        obs, _ = env.reset(seed=2)
        rule.reset()
        command = rule.act(obs).reshape(3, 3)
        per = rule.per_vehicle
        assert np.abs(command).max() <= 1.0
        shrunk = 0
        for i in range(3):
            carrot = rule._shaped_error(np.asarray(obs[i * per:(i + 1) * per], np.float64))
            shrunk += np.abs(carrot).max() > 0.3  # longer than the range on some axis
            np.testing.assert_allclose(command[i] / np.linalg.norm(command[i]),
                                       carrot / np.linalg.norm(carrot), atol=1e-6)
        assert shrunk  # the case the scaling is for happened
    finally:
        env.close()


def test_min_obstacles_mixes_the_counts_and_only_the_drawn_pillars_are_there():
    env = make_env("swarm", options={"min_obstacles": "0"})
    world = env.unwrapped
    try:
        counts = set()
        for seed in range(40):
            obs, _ = env.reset(seed=seed)
            k = world.n_obstacles
            counts.add(k)
            assert world.obstacle_xy.shape == (k, 2)
            slots = obs.reshape(3, 30)[:, 24:].reshape(3, 2, 3)  # each vehicle's two obstacles
            assert (slots[:, min(k, 2):, 2] == 10.0).all()  # slots past the drawn ones: far
            assert (slots[:, :min(k, 2), 2] < 3.0).all()  # the drawn ones: inside the arena
            parked = [p.getBasePositionAndOrientation(b, physicsClientId=world.client)[0]
                      for b in world.pillars[k:]]
            assert all(x >= 50.0 for x, _, _ in parked)  # far outside the 1.8 m arena
        assert counts == {0, 1, 2, 3, 4}
        # The same seed, the same count and field.
        env.reset(seed=7)
        first = (world.n_obstacles, world.obstacle_xy.copy())
        env.reset(seed=7)
        assert world.n_obstacles == first[0] and np.array_equal(world.obstacle_xy, first[1])
    finally:
        env.close()


def test_a_fixed_count_draws_nothing_more_so_its_episodes_are_unchanged():
    # Seed 3's field as the env drew it before min_obstacles existed (commit c86ef6c): a draw
    # added to a fixed count's reset would move every pillar of every seeded episode.
    before = [[0.184894456177, -0.55391440636], [-0.782917226697, 0.103650422488],
              [-0.313717680385, 0.255477837983], [-0.320396136534, -0.911731481243]]
    for options in (None, {"min_obstacles": "4"}):
        env = make_env("swarm", options=options)
        try:
            env.reset(seed=3)
            np.testing.assert_allclose(env.unwrapped.obstacle_xy, before, atol=1e-9)
        finally:
            env.close()


GOAL_FRAME = {"action_mode": "position", "frame": "goal"}


def test_in_the_goal_frame_every_turn_of_the_layout_reads_the_same():
    # Without obstacles the seeds differ only by the layout's turn: in the goal frame their
    # first observations are equal, each vehicle's goal 2.4 m straight ahead; in the world
    # frame they differ.
    def first(frame, seed):
        env = make_env("swarm", options={"action_mode": "position", "obstacles": "0",
                                         "frame": frame})
        try:
            return env.reset(seed=seed)[0].reshape(3, -1)
        finally:
            env.close()

    def canonical(obs):  # the two neighbours are equally near at the start: either order
        blocks = [sorted(map(tuple, vehicle[12:24].reshape(2, 6).round(5))) for vehicle in obs]
        return np.concatenate([obs[:, :12].ravel(), np.ravel(blocks), obs[:, 24:].ravel()])

    goal = [first("goal", seed) for seed in range(4)]
    for obs in goal[1:]:
        np.testing.assert_allclose(canonical(obs), canonical(goal[0]), atol=1e-5)
    np.testing.assert_allclose(goal[0][:, :3], [[2.4, 0.0, 0.0]] * 3, atol=1e-5)
    world = [first("world", seed) for seed in range(2)]
    assert np.abs(world[1] - world[0]).max() > 0.5


def test_a_reference_ahead_in_the_goal_frame_flies_toward_the_goal():
    env = make_env("swarm", options={**GOAL_FRAME, "obstacles": "0"})
    try:
        check_env(env.unwrapped, skip_render_check=True)
        env.reset(seed=3)
        world = env.unwrapped
        before = world._goal_distances()
        ahead = np.tile([1.0, 0.0, 0.0], 3)
        for _ in range(45):
            env.step(ahead)
        assert (world._goal_distances() < before - 0.3).all()  # each toward its own goal
    finally:
        env.close()


def test_the_rule_controller_flies_both_frames_alike():
    # It reads only the observation's vectors and turns them all alike: the same flights.
    for seed in (0, 4):
        world, _, d_world = _fly(seed, "rule", {"action_mode": "position"})
        goal, _, d_goal = _fly(seed, "rule", GOAL_FRAME)
        assert goal == pytest.approx(world, rel=1e-4)
        np.testing.assert_allclose(d_goal, d_world, atol=1e-3)
