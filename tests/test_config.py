import pytest

from safedrl.agents.dqn import DQNConfig
from safedrl.agents.ppo import PPOConfig
from safedrl.config import apply_overrides, config_from_dict, config_to_dict, parse_set_args
from safedrl.errors import UsageError
from safedrl.training import build_config


def test_overrides_are_typed():
    cfg = apply_overrides(DQNConfig(), {"lr": "1e-4", "batch_size": "32", "double_q": "false",
                                        "topology": "128,64", "loss": "mse"})
    assert cfg.lr == 1e-4 and cfg.batch_size == 32 and cfg.double_q is False
    assert cfg.topology == (128, 64) and cfg.loss == "mse"


@pytest.mark.parametrize("text", ["(256, 256, 128)", "256-256-128", "[256,256,128]"])
def test_topology_spellings(text):
    assert apply_overrides(DQNConfig(), {"topology": text}).topology == (256, 256, 128)


@pytest.mark.parametrize("key,value,needle", [
    ("batch_size", "lots", "expected int"),
    ("batch_size", "3.5", "expected int"),
    ("lr", "fast", "expected a finite float"),
    ("lr", "inf", "expected a finite float"),
    ("lr", "nan", "expected a finite float"),
    ("gamma", "-inf", "expected a finite float"),
    ("double_q", "maybe", "expected bool"),
    ("loss", "l1", "one of 'huber', 'mse'"),
    ("topology", "a,b", "tuple of integers"),
])
def test_bad_values_name_the_expected_type(key, value, needle):
    with pytest.raises(UsageError, match=needle):
        apply_overrides(DQNConfig(), {key: value})


def test_unknown_key_lists_the_allowed_ones():
    with pytest.raises(UsageError, match="unknown dqn config key 'learning_rate'.*allowed:.*lr"):
        build_config("dqn", {"learning_rate": "1e-3"})


def test_range_checks_run_on_overrides():
    with pytest.raises(UsageError, match="tau must lie in"):
        apply_overrides(DQNConfig(), {"tau": "1.5"})
    with pytest.raises(UsageError, match="lr must be positive"):
        apply_overrides(PPOConfig(), {"lr": "-1"})


def test_presets_then_overrides():
    cfg = build_config("dqn", {"lr": "5e-4"}, preset="blog")
    assert cfg.topology == (128, 128) and cfg.buffer_size == 10_000 and cfg.lr == 5e-4
    with pytest.raises(UsageError, match="unknown preset 'zoo' for dqn; allowed: blog"):
        build_config("dqn", preset="zoo")


def test_round_trip_through_json_dict():
    cfg = apply_overrides(PPOConfig(), {"topology": "32,32", "ent_coef": "0.01"})
    assert config_from_dict(PPOConfig, config_to_dict(cfg)) == cfg


def test_parse_set_args():
    assert parse_set_args(["a=1", "b = x=y"]) == {"a": "1", "b": "x=y"}
    with pytest.raises(UsageError, match="expected key=value"):
        parse_set_args(["novalue"])
