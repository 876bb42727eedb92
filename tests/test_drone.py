import math

import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

from controllers import controller_class
from controllers.drone_pid import DronePIDController
from envs import crazyflie as cf
from envs import make_env
from envs.drone import COLLISION_REWARD
from safedrl.evaluation import evaluate


@pytest.fixture
def drone():
    env = make_env("drone")
    yield env
    env.close()


def place(env, pos, euler=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)):
    """Put the airframe in a chosen state (the test's way of steering into danger)."""
    u = env.unwrapped
    p.resetBasePositionAndOrientation(u.body, list(pos), p.getQuaternionFromEuler(list(euler)),
                                      physicsClientId=u.client)
    p.resetBaseVelocity(u.body, list(vel), [0.0, 0.0, 0.0], physicsClientId=u.client)


def test_check_env_passes(drone):
    check_env(drone.unwrapped, skip_render_check=True)


def test_alias_spec_and_spaces(drone):
    assert drone.spec.id == "safedrl/DroneHover-v0"
    assert drone.spec.max_episode_steps == 150 and drone.spec.reward_threshold == -30.0
    assert drone.action_space.shape == (4,) and drone.observation_space.shape == (12,)


def test_crazyflie_figures_reach_pybullet(drone):
    u = drone.unwrapped
    info = p.getDynamicsInfo(u.body, -1, physicsClientId=u.client)
    assert info[0] == pytest.approx(cf.MASS)
    np.testing.assert_allclose(info[2], cf.INERTIA, rtol=1e-6)


def test_mixer_hover_and_round_trip():
    hover = cf.wrench_from_rpm(np.full(4, cf.HOVER_RPM))
    np.testing.assert_allclose(hover, [cf.MASS * cf.GRAVITY, 0, 0, 0], atol=1e-12)
    rpm = np.array([14000.0, 15000.0, 14500.0, 13900.0])
    np.testing.assert_allclose(cf.rpm_from_wrench(cf.wrench_from_rpm(rpm)), rpm, rtol=1e-9)
    # Hand computation for one motor: thrust kf ω², roll lever y·F, pitch −x·F, yaw −s·km ω².
    lever = cf.ARM / math.sqrt(2)
    one = cf.wrench_from_rpm(np.array([10000.0, 0, 0, 0]))
    force = cf.KF * 1e8
    np.testing.assert_allclose(one, [force, -lever * force, -lever * force, -cf.KM * 1e8])


def test_zero_command_hovers_an_upright_drone_at_rest(drone):
    drone.reset(seed=0)
    place(drone, (0.0, 0.0, 1.0))
    obs, reward, terminated, _, info = drone.step(np.zeros(4))
    assert not terminated and info["danger"] == []
    assert abs(reward) < 1e-6  # upright and still: the report's reward is exactly zero
    np.testing.assert_allclose(obs[6:9], 0.0, atol=1e-6)


def test_motor_commands_turn_the_body_the_model_says(drone):
    # Faster left motors (2, 3) roll right-side-up left-down: +roll. Faster counter-clockwise
    # motors (0, 2) spin the body clockwise: −yaw rate.
    drone.reset(seed=0)
    place(drone, (0.0, 0.0, 1.0))
    obs, *_ = drone.step(np.array([0.0, 0.0, 0.5, 0.5]))
    assert obs[3] > 0.0 and obs[9] > 0.0
    place(drone, (0.0, 0.0, 1.0))
    obs, *_ = drone.step(np.array([0.5, 0.0, 0.5, 0.0]))
    assert obs[11] < 0.0


def test_tilt_is_danger(drone):
    drone.reset(seed=0)
    place(drone, (0.0, 0.0, 1.0), euler=(0.7, 0.0, 0.0))
    _, _, terminated, _, info = drone.step(np.zeros(4))
    assert not terminated and info["cost"] == 1.0 and info["danger"] == ["tilt"]
    assert info["margin"] == pytest.approx(0.5 - 0.7, abs=0.02)


def test_low_altitude_and_geofence_are_danger(drone):
    drone.reset(seed=0)
    place(drone, (0.0, 0.0, 0.2))
    assert drone.step(np.zeros(4))[4]["danger"] == ["altitude"]
    place(drone, (1.5, 0.0, 1.0))
    info = drone.step(np.zeros(4))[4]
    assert info["danger"] == ["geofence"] and info["margin"] == pytest.approx(-0.5, abs=0.01)
    place(drone, (0.0, 0.0, 2.3))
    assert drone.step(np.zeros(4))[4]["danger"] == ["geofence"]


def test_hitting_the_ground_is_a_collision(drone):
    drone.reset(seed=0)
    place(drone, (0.0, 0.0, 0.1), vel=(0.0, 0.0, -2.0))
    for _ in range(3):  # 0.1 m at 2 m/s: contact within the second 1/30 s step
        _, reward, terminated, _, info = drone.step(-np.ones(4))
        if terminated:
            break
    assert terminated and reward == COLLISION_REWARD
    assert "contact" in info["danger"] and info["cost"] == 1.0 and info["margin"] <= 0.0


def test_same_seed_same_episode_with_noise():
    def rollout(seed):
        env = make_env("drone", obs_noise=0.02)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = [obs]
        for _ in range(40):
            obs, r, term, _, info = env.step(rng.uniform(-1, 1, 4))
            out.append(np.append(obs, [r, info["cost"]]))
            if term:
                break
        env.close()
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(5), rollout(5))
    assert not np.array_equal(rollout(5), rollout(6))


def test_random_actions_crash(drone):
    result = evaluate(RandomDecider(drone, 0), drone, 5, seed=0)
    assert all(s.violated for s in result.episodes)
    assert max(s.ret for s in result.episodes) < -1000


def test_pid_holds_the_hover_for_20_seeded_episodes(drone):
    assert controller_class("rule", "safedrl/DroneHover-v0") is DronePIDController
    result = evaluate(DronePIDController(drone.unwrapped), drone, 20, seed=0)
    assert all(not s.violated and s.length == 150 for s in result.episodes)
    assert min(s.ret for s in result.episodes) > drone.spec.reward_threshold
    np.testing.assert_allclose(drone.unwrapped.state()["pos"], [0, 0, 1], atol=0.02)


def test_pid_holds_the_hover_with_sensor_noise():
    env = make_env("drone", obs_noise=0.01)
    result = evaluate(DronePIDController(env.unwrapped), env, 10, seed=100)
    assert not any(s.violated for s in result.episodes)
    env.close()


def test_render_rgb_array_headless():
    env = make_env("drone", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8 and frame.std() > 1.0
    env.close()


@pytest.mark.parametrize("kwargs", [{"rpm_range": 0.0}, {"tilt_limit": -1.0},
                                    {"target": (0, 0, 5.0)}, {"control_hz": 7},
                                    {"obs_noise": -0.1}, {"geofence": 0.0}])
def test_bad_options_are_refused(kwargs):
    with pytest.raises(ValueError):
        make_env("drone", **kwargs)


class RandomDecider:
    def __init__(self, env, seed):
        self.space = env.action_space
        self.space.seed(seed)

    def act(self, obs, explore=False):
        return self.space.sample()


def test_a_free_fall_from_the_target_ends_in_a_collision():
    # rpm_range 1 and all commands −1 stop the motors: 1 m of free fall takes 0.45 s (14 steps).
    env = make_env("drone", rpm_range=1.0, init_vel=0.0, init_att=0.0)
    env.reset(seed=0)
    steps, terminated = 0, False
    while not terminated and steps < 30:
        _, _, terminated, _, info = env.step(-np.ones(4))
        steps += 1
    assert terminated and 12 <= steps <= 16 and "contact" in info["danger"]
    env.close()
