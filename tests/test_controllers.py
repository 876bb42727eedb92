"""Controller options: frozen dataclasses set the way agents' configs are, through make_controller."""

import dataclasses

import numpy as np
import pytest

from controllers import CONTROLLERS, controller_options, make_controller
from controllers.drone_mpc import DroneMPCController
from controllers.highway_mpc import HighwayMPCController
from controllers.mpc_base import MultipleShootingMPC
from envs import make_env
from safedrl.decider import diagnostic_columns, summed_diagnostics
from safedrl.errors import UsageError

DRONE = "safedrl/DroneHover-v0"


@pytest.fixture(scope="module")
def drone():
    env = make_env("drone")
    yield env
    env.close()


def test_make_controller_applies_string_overrides(drone):
    # compiler=none: CasADi's VM, so that the test does not wait seconds for the JIT.
    mpc = make_controller("mpc", DRONE, drone,
                          {"horizon": "30", "solver": "ipopt", "compiler": "none"})
    assert isinstance(mpc, DroneMPCController)
    assert mpc.options.horizon == 30 and mpc.options.solver == "ipopt"
    assert mpc.options.compiler is None
    assert mpc.options.q_velocity == DroneMPCController.Options().q_velocity  # the rest default
    d = mpc.diagnostics()
    assert d["mpc_solver"] == "ipopt" and d["mpc_horizon"] == 30 and d["mpc_compiled"] is False
    obs, _ = drone.reset(seed=0)
    assert mpc.act(obs).shape == (4,)


def test_the_shields_three_argument_call_still_builds_the_defaults(drone):
    mpc = make_controller("mpc", DRONE, drone.unwrapped)
    assert mpc.options == DroneMPCController.Options()
    pid = make_controller("rule", DRONE, drone.unwrapped)
    assert pid.options == type(pid).Options()


@pytest.mark.parametrize("overrides, message", [
    ({"horizn": "30"}, "unknown mpc options key 'horizn'; allowed: altitude_margin, compiler, "),
    ({"horizon": "2.5"}, "bad value '2.5' for mpc options key 'horizon': expected int"),
    ({"solver": "newton"}, "bad value 'newton' for mpc options key 'solver': expected one of "
                           "'rti', 'sqp', 'ipopt'"),
    ({"horizon": "0"}, "bad mpc options: horizon must be a positive integer, got 0"),
    ({"r_effort": "0"}, "bad mpc options: r_effort must be a finite number > 0, got 0.0"),
    ({"time_limit": "-1"}, "bad mpc options: time_limit must be a positive number of seconds"),
    # Valid alone, but wider than the env's danger set: checked when it is built.
    ({"tilt_margin": "0.6"}, "bad mpc options for safedrl/DroneHover-v0: tilt_limit − "
                             "tilt_margin must lie in (0, π/2)"),
])
def test_bad_overrides_are_one_line_usage_errors(drone, overrides, message):
    with pytest.raises(UsageError) as info:
        make_controller("mpc", DRONE, drone, overrides)
    text = str(info.value)
    assert text.startswith(message) and "\n" not in text


def test_a_controller_without_options_says_so(drone):
    cartpole = make_env("cartpole")
    with pytest.raises(UsageError, match=r"^unknown rule options key 'gain'; rule on "
                                         r"safedrl/CartPoleSafe-v0 has no options$"):
        make_controller("rule", "safedrl/CartPoleSafe-v0", cartpole, {"gain": "2"})
    assert controller_options("rule", "safedrl/CartPoleSafe-v0") == {}
    assert make_controller("rule", "safedrl/CartPoleSafe-v0", cartpole, {}) is not None
    cartpole.close()


def test_options_are_frozen(drone):
    options = DroneMPCController.Options()
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.horizon = 5
    mpc = make_controller("mpc", DRONE, drone, {"horizon": "10", "compiler": "none"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        mpc.options.solver = "sqp"
    assert mpc.horizon == 10


def test_every_controller_has_frozen_typed_options():
    for cls in CONTROLLERS.values():
        assert dataclasses.is_dataclass(cls.Options), cls
        assert cls.Options.__dataclass_params__.frozen, cls
        cls.Options()  # the defaults pass their own checks


def test_controller_options_lists_the_defaults():
    drone = controller_options("mpc", DRONE)
    assert drone["horizon"] == 20 and drone["solver"] == "rti" and drone["time_limit"] is None
    highway = controller_options("mpc", "safedrl/HighwayContinuous-v0")
    assert highway["horizon"] == 15 and highway["integrator"] == "euler"
    assert controller_options("drone-pid", DRONE)["kp_vertical"] == 4.0
    with pytest.raises(UsageError, match="no mpc controller for env"):
        controller_options("mpc", "safedrl/CartPoleSafe-v0")


def test_mpc_diagnostics_say_which_keys_add_up_and_which_are_columns(drone):
    mpc = make_controller("mpc", DRONE, drone, {"horizon": "10", "compiler": "none"})
    obs, _ = drone.reset(seed=0)
    mpc.act(obs)
    d = mpc.diagnostics()
    summed = summed_diagnostics(mpc)
    assert "mpc_solves" in summed and "mpc_fallbacks" in summed
    assert "mpc_horizon" not in summed and "solve_ms_p50" not in summed
    assert all(isinstance(d[k], int) for k in summed)
    assert diagnostic_columns(mpc) == {"mpc_fallbacks": "MPC fallbacks"}
    extra = set(summed_diagnostics(HighwayMPCController)) - set(MultipleShootingMPC
                                                                 .summed_diagnostics)
    assert extra == {"mpc_candidate_solves", "mpc_candidate_failures", "mpc_lane_changes"}


def test_constructor_changes_and_options_give_the_same_controller(drone):
    # The Python form (keyword changes) and the --set form build the same options.
    direct = DroneMPCController(drone, horizon=10, compiler=None)
    via = make_controller("mpc", DRONE, drone, {"horizon": "10", "compiler": "none"})
    assert direct.options == via.options
    obs, _ = drone.reset(seed=1)
    np.testing.assert_array_equal(direct.act(obs), via.act(obs))
    with pytest.raises(TypeError, match="takes DroneMPCController.Options"):
        DroneMPCController(drone, HighwayMPCController.Options())
