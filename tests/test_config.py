"""CLI options built from the config dataclasses: every field documented, inherited fields included."""

import argparse
import dataclasses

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
