"""The named profiles: each one's settings pinned, the library defaults equal to `recommended`, and the
command line resolving profile < single option."""

import dataclasses

import pytest

from gpdp.agents.diffusion_ql import DQLConfig
from gpdp.agents.gpdp import GPDPConfig
from gpdp.cli import build_parser, evaluation_settings, train_config
from gpdp.errors import GPDPError
from gpdp.profiles import PROFILES, check_profile, config_for, profile_values

PINNED = {
    "paper": {"alpha": "auto", "warmup_steps": 10_000, "reset_seeds": "protocol",
              "beta_min": 0.1, "gp_signal_variance": "fit", "gp_targets": "altered", "gp_candidate_variance": "beta",
              "gp_standardize": False,
              "guide_last_step": True, "clip_guided_mean": False, "guidance_variance": "beta",
              "sampler_variance": "beta", "episode_seeds": "protocol"},
    "authors": {"alpha": 0.2, "warmup_steps": 10_000, "reset_seeds": "authors",
                "beta_min": 1.0, "gp_signal_variance": "4", "gp_targets": "dataset", "gp_candidate_variance": "beta",
                "gp_standardize": False,
                "guide_last_step": False, "clip_guided_mean": True, "guidance_variance": "beta",
                "sampler_variance": "beta", "episode_seeds": "authors"},
}


@pytest.mark.parametrize("name", sorted(PINNED))
def test_profile_settings_are_pinned(name):
    assert profile_values(name) == PINNED[name]


def test_every_setting_cites_its_source_and_profiles_name_the_same_settings():
    keys = set(PROFILES["paper"])
    for name, table in PROFILES.items():
        assert set(table) == keys, name
        for key, (_, source) in table.items():
            assert len(source) > 10, (name, key)
    with pytest.raises(GPDPError, match="unknown profile"):
        check_profile("fastest")


@pytest.mark.parametrize("cls", [GPDPConfig, DQLConfig])
def test_library_defaults_are_the_recommended_profile(cls):
    rec = profile_values("recommended")
    for f in dataclasses.fields(cls):
        if f.name in rec:
            assert f.default == rec[f.name], f.name
    assert config_for(cls, "recommended") == cls()


def test_training_defects_stay_off_in_every_profile():
    for name in PROFILES:
        cfg = config_for(GPDPConfig, name)
        assert cfg.terminal_mask and cfg.target_network, name


def test_cli_profile_then_single_option_overrides_that_setting():
    p = build_parser()
    args = p.parse_args(["train", "gpdp", "--dataset", "x.npz", "--profile", "authors", "--gp-targets", "altered"])
    cfg = train_config(args)
    assert cfg.beta_min == 1.0 and cfg.gp_signal_variance == "4" and cfg.clip_guided_mean
    assert cfg.gp_targets == "altered"  # the single option wins over the profile
    args = p.parse_args(["train", "dql", "--dataset", "x.npz", "--profile", "authors"])
    assert train_config(args) == DQLConfig(beta_min=1.0, sampler_variance="beta")
    # a refit keeps the trained networks: only the guidance settings of the profile apply
    args = p.parse_args(["train", "gpdp", "--dataset", "x.npz", "--refit-guidance", "--profile", "authors"])
    over = train_config(args)
    assert "beta_min" not in over and over["gp_signal_variance"] == "4" and over["gp_targets"] == "dataset"


def test_cli_evaluate_profile_sampling_and_overrides():
    p = build_parser()
    opts, ev = evaluation_settings(p.parse_args(["evaluate", "--policy", "gpdp:run"]))
    assert opts == {} and ev == {"episode_seeds": "protocol"}  # a checkpoint samples as it was configured
    opts, ev = evaluation_settings(p.parse_args(["evaluate", "--policy", "gpdp:run", "--profile", "authors",
                                                 "--guide-last-step", "true"]))
    assert opts["clip_guided_mean"] and opts["guide_last_step"] and ev == {"episode_seeds": "authors"}
    opts, _ = evaluation_settings(p.parse_args(["evaluate", "--policy", "dql:run", "--profile", "paper"]))
    assert opts == {"sampler_variance": "beta"}
    with pytest.raises(GPDPError, match="gpdp:PATH policies only"):
        evaluation_settings(p.parse_args(["evaluate", "--policy", "sac-d:Walker2d-v5", "--guide-last-step", "1"]))


def test_sac_defaults_are_the_recommended_profile_and_authors_resolves_into_the_config():
    from gpdp.agents.sac import SACConfig
    from gpdp.profiles import behaviour_options

    rec = behaviour_options(None)
    assert rec == {"alpha": "auto", "warmup_steps": 10_000, "reset_seeds": "protocol"}
    cfg = SACConfig()
    assert cfg.alpha is None and cfg.warmup_steps == rec["warmup_steps"] and cfg.reset_seeds == rec["reset_seeds"]
    # profile < single option
    assert behaviour_options("authors", {"alpha": "auto", "reset_seeds": None}) == {
        "alpha": "auto", "warmup_steps": 10_000, "reset_seeds": "authors"}


def test_a_behaviour_agent_names_its_sac_recipe():
    from gpdp.profiles import sac_recipe

    run = {"seed": 1, "total_steps": 1000000}
    assert sac_recipe(run).startswith("SAC recipe `ours` (alpha tuned automatically")  # saved before the fields
    assert sac_recipe({**run, "alpha": None, "reset_seeds": "protocol"}).startswith("SAC recipe `ours`")
    assert sac_recipe({**run, "alpha": 0.2, "reset_seeds": "authors"}).startswith("SAC recipe `authors`")
    assert sac_recipe({**run, "alpha": 0.2, "reset_seeds": "protocol"}) == (
        "SAC recipe `alpha-0.2` (alpha fixed at 0.2, every training episode from its own start state; SAC seed 1, "
        "1000000 steps)")
    assert sac_recipe({**run, "alpha": 0.1, "reset_seeds": "authors"}) == (
        "SAC recipe of its own (alpha 0.1, training reset seeds `authors`; SAC seed 1, 1000000 steps)")
    # the shipped agents' own configs
    import json
    from pathlib import Path

    assets = Path(__file__).resolve().parents[1] / "src" / "gpdp" / "assets" / "Walker2d-v5"
    for folder, name in (("sac", "ours"), ("sac-authors", "authors")):
        cfg = json.loads((assets / folder / "policy.json").read_text())["config"]
        assert sac_recipe(cfg).startswith(f"SAC recipe `{name}`")
