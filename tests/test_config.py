"""CLI options built from the config dataclasses: every field documented, inherited fields included."""

import argparse
import dataclasses
import re

import pytest

from gpdp.agents.diffusion_ql import DQLConfig
from gpdp.agents.gpdp import GPDPConfig
from gpdp.config import add_config_options, config_from_args, field_docs
from gpdp.errors import CheckpointError, GPDPError


@pytest.mark.parametrize("cls", [GPDPConfig, DQLConfig])
def test_every_field_has_help_including_inherited(cls):
    docs = field_docs(cls)
    missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
    assert missing == []
    assert "reverse-process steps" in docs["num_diffusion_steps"]  # defined on the shared base class


def test_options_round_trip_to_config():
    parser = argparse.ArgumentParser()
    add_config_options(parser, GPDPConfig)
    args = parser.parse_args(["--hidden", "64,64", "--beta-min", "1", "--gp-ard", "true", "--expectile", "0.9"])
    cfg = config_from_args(GPDPConfig, args)
    assert cfg.hidden == (64, 64) and cfg.beta_min == 1.0 and cfg.gp_ard is True and cfg.expectile == 0.9
    assert cfg.num_diffusion_steps == GPDPConfig().num_diffusion_steps


@pytest.mark.parametrize("cls", [GPDPConfig, DQLConfig])
def test_shared_checks_and_checkpoint_dicts(cls):
    with pytest.raises(GPDPError, match="unknown schedule"):
        cls(schedule="sigmoid")
    with pytest.raises(GPDPError, match="num_diffusion_steps"):
        cls(num_diffusion_steps=0)
    cfg = cls(hidden=(32, 16))
    assert cls.from_dict(dataclasses.asdict(cfg)) == cfg  # lists from JSON become tuples again
    with pytest.raises(CheckpointError, match="does not know"):
        cls.from_dict({**dataclasses.asdict(cfg), "from_the_future": 1})



BAD_SETTINGS = [  # (setting, value, what the one-line error says)
    ("learning_rate", "fast", "GPDPConfig.learning_rate must be a number, got 'fast'"),
    ("learning_rate", -1e-3, "learning_rate must be a positive number"),
    ("learning_rate", float("nan"), "learning_rate must be a positive number"),
    ("batch_size", True, "GPDPConfig.batch_size must be an integer, got True"),
    ("batch_size", 25.6, "GPDPConfig.batch_size must be an integer, got 25.6"),
    ("hidden", "8,8", "GPDPConfig.hidden must be a list of integers, got '8,8'"),
    ("hidden", (8, 2.5), "GPDPConfig.hidden must be a list of integers"),
    ("activation", "swish", "unknown activation 'swish'; choose one of mish, relu"),
    ("discount", 1.5, "discount must be in [0, 1], got 1.5"),
    ("target_update_rate", 0.0, "target_update_rate must be in (0, 1], got 0.0"),
    ("beta_min", -0.1, "the VP schedule needs 0 < beta_min <= beta_max"),
    ("beta_max", 0.05, "the VP schedule needs 0 < beta_min <= beta_max"),
    ("time_embed_dim", 0, "time_embed_dim must be >= 1"),
    ("gp_max_iter", 0, "gp_max_iter must be >= 1"),
    ("gp_ard", "yes", "GPDPConfig.gp_ard must be true or false, got 'yes'"),
]


@pytest.mark.parametrize("name,value,says", BAD_SETTINGS, ids=[f"{n}={v!r}" for n, v, _ in BAD_SETTINGS])
def test_a_bad_setting_is_one_error_before_any_folder(name, value, says, tmp_path):
    """Through the API: a wrong kind or range of a setting is a GPDPError naming it, before the run's folder is
    made (a string learning rate failed inside Optax after the folder and config.json were written; a negative
    one, a discount of 2 or a target rate of 5 trained without a word)."""
    from conftest import make_dataset

    from gpdp.api import train_gpdp

    ds = make_dataset(n_episodes=2, ep_len=10, obs_dim=17, act_dim=6, env_id="Walker2d-v5")
    with pytest.raises(GPDPError) as exc:
        train_gpdp(ds, tmp_path / "run", steps=10, **{name: value})
    assert says in str(exc.value) and "\n" not in str(exc.value), str(exc.value)
    assert not (tmp_path / "run").exists()


def test_diffusion_ql_settings_and_seeds_are_checked_too(tmp_path):
    from gpdp.api import collect_dataset, evaluate, load_policy, train_dql

    for settings, says in (({"eta": -1.0}, "eta and grad_norm must be >= 0"),
                           ({"ema_decay": 1.5}, "ema_decay must be in [0, 1]"),
                           ({"num_candidates": 0}, "ema_every and num_candidates must be >= 1"),
                           ({"selection": "best"}, "unknown selection 'best'")):
        with pytest.raises(GPDPError, match=re.escape(says)):
            DQLConfig(**settings)
    with pytest.raises(GPDPError, match="seed must be an integer, got '0'"):
        train_dql(_tiny_dataset(), tmp_path / "run", steps=10, seed="0")
    assert not (tmp_path / "run").exists()
    with pytest.raises(GPDPError, match="seed must be an integer, got 1.5"):
        evaluate(load_policy("random", env_id="Walker2d-v5"), episodes=1, seed=1.5)
    with pytest.raises(GPDPError, match="size must be a positive integer, got 0"):
        collect_dataset(size=0)
    assert GPDPConfig(hidden=[8, 8]).hidden == (8, 8)  # a list, as JSON gives it, is kept as a tuple


def test_the_api_names_a_wrong_policy_out_or_episodes_and_evaluate_reads_a_spec(tmp_path):
    """None as a run folder, a non-string spec, a string episode count or an object without act() ended in a
    TypeError or AttributeError from pathlib, policies or the evaluation loop."""
    from gpdp.api import evaluate, load_policy, train_dql, train_gpdp, train_sac

    for train in (train_gpdp, train_dql):
        with pytest.raises(GPDPError, match=re.escape("out must be the path of the run's folder, got None")):
            train(_tiny_dataset(), None, steps=10)
    with pytest.raises(GPDPError, match=re.escape("out must be the path of the run's folder, got ''")):
        train_sac("", steps=10)
    with pytest.raises(GPDPError, match="a policy spec is a string, KIND:PATH or random"):
        load_policy(None)
    random = load_policy("random", env_id="Walker2d-v5")
    with pytest.raises(GPDPError, match="episodes must be a positive integer, got '3'"):
        evaluate(random, episodes="3")
    with pytest.raises(GPDPError, match="evaluate needs a policy with an act"):
        evaluate(object(), env_id="Walker2d-v5", episodes=1)
    by_spec = evaluate("random", env_id="Walker2d-v5", episodes=2, seed=3)  # a spec, loaded with the run seed
    by_object = evaluate(load_policy("random", env_id="Walker2d-v5", seed=3), episodes=2, seed=3)
    assert [e["return"] for e in by_spec["episodes"]] == [e["return"] for e in by_object["episodes"]]


@pytest.mark.parametrize("settings,says", [
    ({"joints": ("3",)}, "ActuatorFailureConfig.joints must be a list of integers, got ('3',)"),
    ({"joints": (3, 3)}, "actuator failure joints must be distinct action indices >= 0, got [3, 3]"),
    ({"joints": (-1,)}, "actuator failure joints must be distinct action indices >= 0, got [-1]"),
    ({"first_step": 1.5}, "ActuatorFailureConfig.first_step must be an integer, got 1.5"),
    ({"num_steps": -1}, "actuator failure first_step and num_steps must be >= 0"),
    ({"value": float("nan")}, "actuator failure value must be a finite number, got nan"),
    ({"ignore_termination": 1}, "ActuatorFailureConfig.ignore_termination must be true or false, got 1"),
])
def test_a_bad_actuator_failure_is_named_when_it_is_made(settings, says):
    from gpdp.envs import ActuatorFailureConfig

    with pytest.raises(GPDPError, match=re.escape(says)):
        ActuatorFailureConfig(**settings)
    assert ActuatorFailureConfig(joints=[0, 2]).joints == (0, 2)


def _tiny_dataset():
    from conftest import make_dataset

    return make_dataset(n_episodes=2, ep_len=10, obs_dim=17, act_dim=6, env_id="Walker2d-v5")

def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield name, sub
                for inner, subsub in _subparsers(sub):
                    yield f"{name} {inner}", subsub


def test_help_shows_each_default_once_and_none_empty():
    from gpdp.cli import build_parser

    pages = dict(_subparsers(build_parser()))
    assert {"train gpdp", "evaluate", "reproduce", "collect sac"} <= set(pages)
    for name, sub in pages.items():
        text = sub.format_help()
        for empty in ("None", "False", "()", "[]", ""):
            assert f"(default: {empty})" not in text, (name, empty)
        formatter = sub._get_formatter()
        for action in sub._actions:
            assert formatter._get_help_string(action).count("(default:") <= 1, (name, action.dest)
