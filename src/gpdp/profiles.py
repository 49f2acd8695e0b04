"""Named profiles: the bundles of settings that decide how faithfully GPDP follows the paper or its authors' code.

Each profile is one table, setting -> (value, where it comes from). A profile is resolved once, at the
command-line boundary (`gpdp train | evaluate | reproduce --profile NAME`), into the frozen agent configs and
the evaluation options; the code below sees only those values, never a profile's name. A single option given
beside `--profile` overrides that one setting. The name is recorded in checkpoints and results records.

- `paper`: what the paper's text specifies (arXiv 2506.13111, eqs. 1-14 and section 4).
- `authors`: what the public code (GitHub AmornyosH/GPDP_IEEE_SSP_2025, read for docs/protocol.md) does. Two of its
  training defects, no terminal mask in the Bellman target and a "target" critic that is the online one, are
  not part of it: they stay behind their own flags (`--terminal-mask false`, `--target-network false`).
- `recommended`: the library's defaults, chosen by measurement on the trained Walker2d agents
  (results/walker2d-v5-hours/ablation.md); the README says why each differs from the paper.

Settings by where they act:
  behaviour agent: alpha, warmup_steps, reset_seeds (`gpdp collect sac`)
  dataset:         reset_seeds (`gpdp collect dataset`)
  training:        beta_min
  guidance fit:    gp_signal_variance, gp_targets, gp_candidate_variance, gp_standardize
                   (refit with `--refit-guidance`)
  sampling:        guide_last_step, clip_guided_mean, guidance_variance, sampler_variance
  evaluation:      episode_seeds
"""

from __future__ import annotations

import dataclasses
from typing import Any

from gpdp.errors import GPDPError

EVALUATION_SETTINGS = ("episode_seeds",)
BEHAVIOUR_SETTINGS = ("alpha", "warmup_steps", "reset_seeds")
DATASET_SETTINGS = ("reset_seeds",)
GP_FIT_SETTINGS = ("gp_signal_variance", "gp_targets", "gp_candidate_variance", "gp_standardize")

PROFILES: dict[str, dict[str, tuple[Any, str]]] = {
    "paper": {
        "alpha": ("auto", "paper sec. 4 names SAC only; Haarnoja et al. 2018's automatic entropy tuning"),
        "warmup_steps": (10_000, "paper: not given; the usual MuJoCo SAC setting (Haarnoja et al. 2018)"),
        "reset_seeds": ("protocol", "paper: not given; one reset seed per training and dataset episode"),
        "beta_min": (0.1, "paper sec. 4: VP-SDE with beta_min = 0.1, beta_max = 10, N = 5"),
        "gp_signal_variance": ("fit", "paper eq. 10: omega = {sigma_n, sigma_p, l} minimise the NLL"),
        "gp_targets": ("altered", "paper eq. 11: argmax-Q of M unguided samples (altered observations)"),
        "gp_candidate_variance": ("beta", "paper eqs. 3 and 11: the candidates come from the policy, beta_i noise"),
        "gp_standardize": (False, "paper eq. 9: the SE kernel on the states themselves; no scaling is named"),
        "guide_last_step": (True, "paper eqs. 3 and 6: Sigma_theta = beta_i I in every step's guided mean"),
        "clip_guided_mean": (False, "paper eqs. 2-6: no clipping inside the reverse chain is named"),
        "guidance_variance": ("beta", "paper eq. 3: Sigma_theta = beta_i I"),
        "sampler_variance": ("beta", "paper eq. 3: Sigma_theta = beta_i I"),
        "episode_seeds": ("protocol", "paper sec. 4: 10 evaluation episodes (our protocol: one reset seed each)"),
    },
    "authors": {
        "alpha": (0.2, "authors' SAC/sac.py: automatic entropy tuning off, fixed alpha = 0.2"),
        "warmup_steps": (10_000, "authors' off_policy_training_walker2d.py: 10,000 uniformly random start steps"),
        "reset_seeds": ("authors", "authors' off_policy_training_walker2d.py and dataset_creation_walker2d.py: "
                                   "module-level seed = 2203 in every env.reset, one start state for all episodes"),
        "beta_min": (1.0, "authors' code: beta_min = 1 in the diffusion schedule (docs/protocol.md)"),
        "gp_signal_variance": ("4", "authors' code: sigma_p fixed at 2, not fitted (docs/protocol.md)"),
        "gp_targets": ("dataset", "authors' code: the relabelling call is commented out, so the GP regresses "
                                  "the best episode's raw actions (docs/protocol.md)"),
        "gp_candidate_variance": ("beta", "authors' code: its only sampler uses beta_i (the relabelling that would "
                                          "use it is commented out)"),
        "gp_standardize": (False, "authors' code: the GP's inputs are the raw states (docs/protocol.md)"),
        "guide_last_step": (False, "authors' code: Sigma_dp = 0 on the noise-free last step (docs/protocol.md)"),
        "clip_guided_mean": (True, "authors' code: clips the GP mean and each guided mean to [-1, 1]"),
        "guidance_variance": ("beta", "authors' code: Sigma_dp = beta_i, its sampler's own noise"),
        "sampler_variance": ("beta", "authors' code: samples GPDP and its D-QL with beta_i (docs/protocol.md)"),
        "episode_seeds": ("authors", "authors' code: env.reset(seed=2203) for every episode (docs/protocol.md)"),
    },
    "recommended": {
        "alpha": ("auto", "Haarnoja et al. 2018: automatic tuning toward entropy -action_dim; the shipped "
                          "sac-s/sac-d:Walker2d-v5 were trained so"),
        "warmup_steps": (10_000, "Haarnoja et al. 2018's MuJoCo setting, also the authors'"),
        "reset_seeds": ("protocol", "every episode from its own start state, so the agent and the dataset cover "
                                    "the start distribution the tests draw from"),
        "beta_min": (0.1, "the paper's schedule (sec. 4); every agent we trained uses it"),
        "gp_signal_variance": ("4", "ablation.md: the fitted sigma_p^2 (0.43) lies below most beta_i, so eq. 14's "
                                    "fall-back fails; fixed at the authors' 4: 3968.9 vs 3331.7 normal (beta noise)"),
        "gp_targets": ("altered", "paper eq. 11"),
        "gp_candidate_variance": ("beta", "ablation-seeds.md: diverse beta_i candidates give the argmax-Q more to "
                                          "choose from: 4207 / 1522 vs 3870 / 1368 (posterior), 3 seeds"),
        "gp_standardize": (True, "Walker2d's state dimensions differ in scale by 100x and eq. 9 has one "
                                 "lengthscale; on raw states the guided policy falls (ablation.md, paper-gp rows)"),
        "guide_last_step": (False, "eq. 6 with the last step's own covariance, zero: guiding it with beta_1 pulls "
                                   "the action onto the GP mean, 880.6 vs 3331.7 normal (ablation.md)"),
        "clip_guided_mean": (False, "ablation.md: per-step clipping did not help (3770.4 vs 3331.7 with the fitted "
                                    "GP, 3652.4 vs 3968.9 with sigma_p^2 = 4)"),
        "guidance_variance": ("step", "eq. 6: Sigma_theta is the covariance of the Gaussian the step samples"),
        "sampler_variance": ("posterior", "ablation-seeds.md: DDPM's posterior variance (Ho et al. 2020, the "
                                          "Diffusion-QL code) instead of beta_i at N = 5: 4207 / 1522 vs 4066 / 1554"),
        "episode_seeds": ("protocol", "one reset seed per episode, so ten episodes are ten rollouts"),
    },
}
DEFAULT_PROFILE = "recommended"


def check_profile(name: str) -> dict[str, tuple[Any, str]]:
    if name not in PROFILES:
        raise GPDPError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    return PROFILES[name]


def profile_values(name: str) -> dict[str, Any]:
    """setting -> value of one profile."""
    return {k: v for k, (v, _) in check_profile(name).items()}


def config_for(cls, profile: str, explicit: dict[str, Any] | None = None, **fixed):
    """The config `cls(...)` from the dataclass defaults, then the profile's settings for the fields `cls` has,
    then `fixed` (a preset's scale), then the options the user gave explicitly."""
    names = {f.name for f in dataclasses.fields(cls)}
    values = {k: v for k, v in profile_values(profile).items() if k in names}
    values.update(fixed)
    values.update(explicit or {})
    return cls(**values)


def behaviour_options(profile: str | None, explicit: dict[str, Any] | None = None,
                      keys: tuple[str, ...] = BEHAVIOUR_SETTINGS) -> dict[str, Any]:
    """The behaviour-agent (or, with keys=DATASET_SETTINGS, dataset) settings of a profile (default: the
    recommended one), overridden by the explicit options that were given (not None)."""
    values = {k: v for k, v in profile_values(profile or DEFAULT_PROFILE).items() if k in keys}
    values.update({k: v for k, v in (explicit or {}).items() if v is not None and k in keys})
    return values


def evaluation_options(profile: str, explicit: dict[str, Any] | None = None) -> dict[str, Any]:
    """The evaluation settings (episode_seeds) of a profile, overridden by explicit ones."""
    values = {k: v for k, v in profile_values(profile).items() if k in EVALUATION_SETTINGS}
    values.update({k: v for k, v in (explicit or {}).items() if v is not None})
    return values


def sampler_options(profile: str, cls, explicit: dict[str, Any] | None = None) -> dict[str, Any]:
    """The sampling settings of a profile that `cls` (a policy's config) has, overridden by explicit ones."""
    from gpdp.agents.gpdp import SAMPLER_FIELDS

    names = {f.name for f in dataclasses.fields(cls)} & set(SAMPLER_FIELDS)
    values = {k: v for k, v in profile_values(profile).items() if k in names}
    values.update({k: v for k, v in (explicit or {}).items() if v is not None and k in names})
    return values


def markdown_table() -> str:
    """Every profile's settings with their sources, for the README and `gpdp info --profiles`."""
    rows = ["| setting | " + " | ".join(PROFILES) + " |", "|---|" + "---|" * len(PROFILES)]
    for key in PROFILES["paper"]:
        rows.append(f"| {key} | " + " | ".join(str(PROFILES[p][key][0]) for p in PROFILES) + " |")
    return "\n".join(rows)


# The SAC recipes of the behaviour-agent campaign (results/walker2d-v5-recipes): (alpha, training reset rule)
SAC_RECIPES: dict[str, tuple[Any, str, str]] = {
    "ours": ("auto", "protocol", "alpha tuned automatically, every training episode from its own start state"),
    "authors": (0.2, "authors", "alpha fixed at 0.2, every training episode from the one start state seed + 2203 "
                                "(the authors' SAC)"),
    "alpha-0.2": (0.2, "protocol", "alpha fixed at 0.2, every training episode from its own start state"),
}


def sac_recipe(config: dict[str, Any]) -> str:
    """Name the SAC recipe a behaviour agent was trained with, from its saved config (`policy.json`'s "config"):
    e.g. "SAC recipe `ours` (alpha tuned automatically, ...; SAC seed 0, 1000000 steps)". A config saved before
    `alpha` or `reset_seeds` existed tuned alpha automatically and reset every episode on its own."""
    alpha = config.get("alpha")
    alpha = "auto" if alpha in (None, "auto") else float(alpha)
    resets = config.get("reset_seeds") or "protocol"
    name = next((n for n, (a, r, _) in SAC_RECIPES.items() if a == alpha and r == resets), None)
    words = SAC_RECIPES[name][2] if name else (f"alpha {'tuned automatically' if alpha == 'auto' else alpha}, "
                                               f"training reset seeds `{resets}`")
    run = f"SAC seed {config.get('seed', '?')}, {config.get('total_steps', '?')} steps"
    return f"SAC recipe `{name}` ({words}; {run})" if name else f"SAC recipe of its own ({words}; {run})"
