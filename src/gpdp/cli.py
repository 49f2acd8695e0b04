"""The `gpdp` command: evaluate | dataset | collect | train | info | bench | reproduce | render | sweep.

Every expected failure (bad input, missing file, existing output) prints one line, `gpdp: error: ...`,
and exits with status 2. Ctrl-C (SIGINT) or SIGTERM during a long step lets it finish its current dispatch or
episode and write its checkpoint; then one line, `gpdp: interrupted: ...`, says how far it got and how to
resume, and the exit status is 128 + the signal (130 / 143). A second Ctrl-C aborts at once (gpdp.interrupt).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from gpdp.errors import GPDPError


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip() != "")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _positive_int(text: str) -> int:
    try:
        v = int(float(text)) if "e" in text.lower() else int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _add_shift_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("shifted condition (actuator failure, docs/protocol.md)")
    g.add_argument("--shift-joints", type=_int_list, default=None, metavar="I,J,K",
                   help="action indices that fail (default: the environment's, gpdp.envs.DEFAULT_FAILED_JOINTS: "
                        "Walker2d 3,4,5 = the left leg, Hopper 1,2, HalfCheetah 3,4,5, Ant 0,1)")
    g.add_argument("--shift-start", type=int, default=301, metavar="T",
                   help="first failed step, 0-based within the episode (default 301, the protocol's 300 < t)")
    g.add_argument("--shift-steps", type=int, default=99, metavar="N",
                   help="number of failed steps (default 99: steps 301..399, the protocol's t < 400)")
    g.add_argument("--shift-keep-termination", action="store_true",
                   help="end shifted episodes on termination (default: ignore it and run to the time limit)")


def _shift_from_args(args):
    from gpdp.envs import ActuatorFailureConfig, default_failed_joints

    joints = tuple(args.shift_joints) if args.shift_joints else default_failed_joints(args.env)
    return ActuatorFailureConfig(joints=joints, first_step=args.shift_start,
                                 num_steps=args.shift_steps, ignore_termination=not args.shift_keep_termination)


def _add_train_options(q: argparse.ArgumentParser, default_out: str) -> None:
    q.add_argument("--dataset", required=True, help="dataset .npz file or minari:DATASET_ID")
    q.add_argument("--steps", type=_positive_int, default=2_000_000, help="gradient steps")
    q.add_argument("--seed", type=int, default=0, help="training seed (networks, batches, guidance samples)")
    q.add_argument("--out", type=Path, default=Path(default_out), help="run folder")
    q.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    q.add_argument("--force", action="store_true", help="start over even if --out holds a run")
    q.add_argument("--updates-per-dispatch", type=_positive_int, default=None,
                   help="updates per jitted call (lax.scan; default gpdp 500, dql 100: gpdp.config.LOOP_DEFAULTS)")
    q.add_argument("--checkpoint-every", type=_positive_int, default=None,
                   help="checkpoint every N updates (default 50000)")
    q.add_argument("--log-every", type=_positive_int, default=None,
                   help="write a progress.csv row every N updates (default 5000)")
    q.add_argument("--snapshot-every", type=_positive_int, default=None,
                   help="keep the acting parameters every N updates in --out/snapshots/step-N/ (learning curves)")
    q.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_profile(p: argparse.ArgumentParser, default: str | None) -> None:
    from gpdp.profiles import PROFILES

    p.add_argument("--profile", choices=tuple(PROFILES), default=default,
                   help="named bundle of settings (src/gpdp/profiles.py): paper (the paper's text), authors (the "
                        "public code's choices), recommended (ours, by measurement); an option given beside it "
                        "overrides that one setting" + ("" if default else
                        " (default: a trained policy samples as it was configured, episodes reset as the protocol)"))


def _add_sampling_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("gpdp sampling (override the checkpoint's or the --profile's)")
    g.add_argument("--guide-last-step", type=_bool_arg, default=None, metavar="BOOL",
                   help="guide the noise-free last reverse step too (true: eq. 6 with beta_1 there; false: its "
                        "covariance is zero, so is its guidance)")
    g.add_argument("--clip-guided-mean", type=_bool_arg, default=None, metavar="BOOL",
                   help="clip the GP mean and every guided mean to [-1, 1] (the authors' sampler)")
    g.add_argument("--guidance-variance", choices=("step", "beta"), default=None,
                   help="Sigma_theta in eq. 6's weight: step (the noise the step adds) or beta (beta_i)")


def _nonnegative_int(text: str) -> int:
    if text.strip() == "0":
        return 0
    return _positive_int(text)


def _alpha_arg(text: str) -> float | str:
    if text == "auto":
        return text
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive number, got {text!r}") from None
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a positive number, got {text!r}")
    return v


def _reset_seeds_arg(text: str) -> str:
    from gpdp.agents.sac import RESET_SEEDS

    if text not in RESET_SEEDS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(RESET_SEEDS)}, got {text!r}")
    return text


def _add_pipeline_profile(p: argparse.ArgumentParser) -> None:
    from gpdp.profiles import PROFILES

    p.add_argument("--profile", choices=tuple(PROFILES), default=None,
                   help="named bundle of settings (src/gpdp/profiles.py); authors: the authors' pipeline (fixed "
                        "alpha 0.2 for SAC, every episode reset with seed 2203); an option given beside it "
                        "overrides that one setting (default: recommended)")


def _bool_arg(text: str) -> bool:
    from gpdp.config import _bool

    return _bool(text)


def _add_sampler_variance(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sampler-variance", choices=("beta", "posterior"), default=None,
                   help="gpdp/diffusion/dql policies: noise added per reverse step: posterior (DDPM's posterior "
                        "variance, as the Diffusion-QL code samples; the recommended profile) or beta (Sigma_theta "
                        "= beta_i, the paper's eq. 3); sampling only, the trained networks are the same (default: "
                        "the checkpoint's)")


def _sampler_variance_option(args) -> dict:
    """{"sampler_variance": ...} for load_policy, or {} when the option is not given."""
    if not args.sampler_variance:
        return {}
    if args.policy.split(":")[0] not in ("gpdp", "diffusion", "dql"):
        raise GPDPError("--sampler-variance applies to gpdp:, diffusion: and dql: policies only")
    return {"sampler_variance": args.sampler_variance}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows "(default: X)" only where it says something: not for None, False or empty defaults, and not where
    the help text already describes its default."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if default is None or default is False or default == argparse.SUPPRESS or "default" in text or (
                isinstance(default, (tuple, list, str)) and len(default) == 0):
            return text
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """ArgumentParser with HelpFormatter; subcommand parsers are made with the parent's class, so every
    `gpdp` command gets the same formatter."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        """A bad option is one line, like every other expected failure, and points at --help."""
        print(f"gpdp: error: {self.prog}: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


def _profile_fields() -> tuple[str, ...]:
    from gpdp.profiles import PROFILES

    return tuple(PROFILES["paper"])


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="gpdp", description="Gaussian Process Diffusion Policy: offline RL robust to distribution shift.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    # evaluate -------------------------------------------------------------------------------------
    p = sub.add_parser("evaluate", help="evaluate a policy with the protocol (normal and/or shifted)",
                       description="Evaluate a policy with the paper's protocol: EPISODES episodes per condition, "
                       "stepped together with one batched policy call per time step; prints a table and "
                       "writes a JSON record.")
    p.add_argument("--policy", default="random",
                   help="KIND or KIND:PATH: random, sac-s:PATH, sac-d:PATH, gpdp:PATH, diffusion:PATH (GPDP "
                   "without guidance), dql:PATH. PATH is a checkpoint folder or the env id of an agent shipped "
                   "with the package (sac-d:Walker2d-v5); ENV@RECIPE names one shipped beside ours that was made by "
                   "another recipe: sac-s:Walker2d-v5@authors, sac-d:Walker2d-v5@authors (SAC trained as the "
                   "paper's authors did: gpdp collect sac --profile authors)")
    p.add_argument("--env", default=None,
                   help="Gymnasium environment id (default: the one the policy was trained for; Walker2d-v5 for "
                        "random)")
    p.add_argument("--condition", choices=("normal", "shifted", "both"), default="both",
                   help="normal environment, actuator failure, or both")
    p.add_argument("--episodes", type=_positive_int, default=10, help="evaluation episodes per condition")
    p.add_argument("--seed", type=int, default=0,
                   help="run seed: episode n resets with seed + 2203 + n*7**n (0 gives the paper's seeds)")
    p.add_argument("--episode-seeds", choices=("protocol", "authors"), default=None,
                   help="protocol: episode n resets with seed + 2203 + n*7**n; authors: every episode with seed + "
                        "2203, as the authors' evaluation does (default: protocol, or the --profile's)")
    _add_profile(p, None)
    p.add_argument("--out", type=Path, default=None, help="write the JSON results record here")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--no-guidance", action="store_true", help="gpdp policies: act without GP guidance (ablation)")
    p.add_argument("--guidance-mode", choices=("eq6", "confidence"), default=None,
                   help="gpdp policies: override the trained guidance mode (eq6: the paper; confidence: weight by "
                   "1 - var/sigma_p^2 so the fall-back far from the data is exact)")
    _add_sampler_variance(p)
    _add_sampling_options(p)
    p.add_argument("--dql-selection", choices=("softmax", "argmax"), default=None,
                   help="dql policies: pick among the sampled candidates by softmax(Q) or argmax Q")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_shift_options(p)

    # dataset ------------------------------------------------------------------------------------------
    p = sub.add_parser("dataset", help="inspect or convert offline datasets")
    dsub = p.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    q = dsub.add_parser("info", help="print transitions, episodes, return statistics and the content hash")
    q.add_argument("path", help="dataset .npz file, or minari:DATASET_ID for a local Minari dataset")
    q.add_argument("--env", default=None, help="also check the dimensions against this environment")
    q.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    q = dsub.add_parser("convert", help="convert between .npz and Minari's local format")
    q.add_argument("source", help="dataset .npz file or minari:DATASET_ID")
    q.add_argument("dest", help="dataset .npz file or minari:DATASET_ID (e.g. minari:gpdp/walker2d/medium-expert-v0)")
    q.add_argument("--force", action="store_true", help="overwrite the destination if it exists")

    # collect ------------------------------------------------------------------------------------------
    p = sub.add_parser("collect", help="train the behaviour policy or roll out the offline dataset")
    csub = p.add_subparsers(dest="collect_command", required=True, metavar="WHAT")
    q = csub.add_parser("sac", help="train SAC online (checkpointed, resumable)")
    q.add_argument("--env", default="Walker2d-v5", help="Gymnasium environment id")
    q.add_argument("--steps", type=_positive_int, default=1_000_000, help="environment steps")
    q.add_argument("--seed", type=int, default=0, help="training seed")
    q.add_argument("--out", type=Path, default=Path("runs/sac"), help="run folder")
    _add_pipeline_profile(q)
    q.add_argument("--alpha", type=_alpha_arg, default=None, metavar="auto|ALPHA",
                   help="entropy weight: auto (tuned toward entropy -action_dim) or a fixed positive number "
                        "(default: the --profile's; auto, or 0.2 with --profile authors)")
    q.add_argument("--reset-seeds", type=_reset_seeds_arg, default=None, metavar="protocol|authors",
                   help="how training episodes reset: protocol (each from its own seed) or authors (every one with "
                        "seed + 2203, one start state) (default: the --profile's; protocol, or authors)")
    q.add_argument("--warmup-steps", type=_nonnegative_int, default=None,
                   help="uniform-random steps before updates start (default: the --profile's, 10000)")
    q.add_argument("--eval-every", type=_positive_int, default=20_000, help="evaluate every N steps")
    q.add_argument("--eval-episodes", type=_positive_int, default=5, help="episodes per periodic evaluation")
    q.add_argument("--checkpoint-every", type=_positive_int, default=50_000,
                   help="checkpoint at the first episode end after every N steps")
    q.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    q.add_argument("--force", action="store_true", help="start over even if --out holds a run")
    q.add_argument("--quiet", action="store_true", help="no progress bar")
    q = csub.add_parser("dataset", help="roll out the medium-expert dataset (docs/protocol.md)")
    q.add_argument("--policy", default="Walker2d-v5",
                   help="SAC behaviour policy: an env id (the shipped agent) or a SAC checkpoint folder")
    q.add_argument("--env", default=None, help="environment id (default: the policy's)")
    q.add_argument("--size", type=_positive_int, default=1_000_000, help="transitions in total (half per source)")
    q.add_argument("--seed", type=int, default=0, help="dataset seed")
    q.add_argument("--num-envs", type=_positive_int, default=16, help="parallel environments per half")
    _add_pipeline_profile(q)
    q.add_argument("--reset-seeds", type=_reset_seeds_arg, default=None, metavar="protocol|authors",
                   help="how episodes reset: protocol (episode e of each half with a seed derived from (seed, half, "
                        "e)) or authors (every episode with seed + 2203, one start state, as the authors' "
                        "dataset_creation_walker2d.py) (default: the --profile's; protocol, or authors)")
    q.add_argument("--out", type=Path, default=Path("data/walker2d-medium-expert.npz"),
                   help="output .npz file (with --format minari: the Minari dataset id)")
    q.add_argument("--format", choices=("npz", "minari"), default="npz", help="output format")
    q.add_argument("--force", action="store_true", help="overwrite the output if it exists")
    q.add_argument("--quiet", action="store_true", help="no progress bar")

    # train --------------------------------------------------------------------------------------------
    from gpdp.agents.gpdp import GPDPConfig
    from gpdp.config import add_config_options

    p = sub.add_parser("train", help="train an offline agent (gpdp or dql) on a dataset")
    tsub = p.add_subparsers(dest="agent", required=True, metavar="AGENT")
    q = tsub.add_parser("gpdp", help="train GPDP: diffusion policy + IQL critic, then fit the GP guidance")
    _add_train_options(q, default_out="runs/gpdp")
    q.add_argument("--refit-guidance", action="store_true",
                   help="only refit the GP guidance of a finished run in --out (e.g. with other --gp-* options or "
                        "--profile); the networks are kept, eq. 11's candidates are drawn with the run's own seed")
    _add_profile(q, "recommended")
    add_config_options(q, GPDPConfig, title="GPDP hyper-parameters", profile_fields=_profile_fields())
    try:
        from gpdp.agents.diffusion_ql import DQLConfig
    except ImportError:
        DQLConfig = None
    if DQLConfig is not None:
        q = tsub.add_parser("dql", help="train the Diffusion-QL baseline (Wang et al. 2023)")
        _add_train_options(q, default_out="runs/dql")
        _add_profile(q, "recommended")
        add_config_options(q, DQLConfig, title="Diffusion-QL hyper-parameters (Walker2d defaults)",
                           profile_fields=_profile_fields())

    # bench --------------------------------------------------------------------------------------------
    p = sub.add_parser("bench", help="measure update throughput, action latency and GP fit time")
    p.add_argument("--quick", action="store_true", help="fewer repeats, skip the 5000-point GP fit (under a minute)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--only", type=lambda t: tuple(t.split(",")), default=(), metavar="KEY,KEY",
                   help="measure only these keys")

    # reproduce ----------------------------------------------------------------------------------------
    p = sub.add_parser("reproduce", help="the paper's comparison end to end: dataset, agents, Table 1, figures",
                       description="By default (--preset shipped) evaluate the GPDP, Diffusion-QL and SAC agents "
                       "shipped with the package under both conditions. The training presets start from the shipped "
                       "SAC agent: generate the dataset, train GPDP and Diffusion-QL for each seed, evaluate every "
                       "algorithm under both conditions. Both write table.md, results.json and figures. Finished "
                       "steps are reused; an interrupted run resumes.")
    p.add_argument("--preset", default="shipped", choices=("shipped", "quick", "hours", "paper"),
                   help="shipped (default): evaluate the trained agents shipped with the package, ~1 min, trains "
                        "nothing; quick: ~10 min smoke-scale training; hours: 1e6 dataset, 300k GPDP/150k D-QL "
                        "updates; paper: full protocol (2e6 updates)")
    p.add_argument("--seeds", type=_int_list, default=None, metavar="S,S",
                   help="training seeds (default: the preset's)")
    _add_profile(p, "recommended")
    p.add_argument("--env", default="Walker2d-v5", help="Gymnasium environment id")
    p.add_argument("--behaviour", default=None,
                   help="SAC behaviour agent: checkpoint folder (default: the agent shipped for --env)")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: runs/reproduce/<env>-<preset>, which git ignores; the committed "
                        "results/ folders are written with an explicit --out)")
    p.add_argument("--force", action="store_true", help="delete --out and redo every step")
    p.add_argument("--evaluate-only", action="store_true",
                   help="train nothing: evaluate and report the runs that have finished (and their snapshots)")
    p.add_argument("--dql-select-on-test", action="store_true",
                   help="add a column 'D-QL (selected on test)': per seed the D-QL snapshot with the best normal "
                        "return on the test episodes, as the authors' code selects its D-QL (selection on the test "
                        "set: labelled, and no baseline of the claims)")
    p.add_argument("--episode-seeds", choices=("protocol", "authors"), default=None,
                   help="the test episodes' reset seeds: protocol (ten start states) or authors (every episode from "
                        "seed 2203, as the authors' code); default: the profile's")
    p.add_argument("--quiet", action="store_true", help="no progress bars")

    # sweep --------------------------------------------------------------------------------------------
    p = sub.add_parser("sweep", help="run a campaign (tasks x algorithms x profiles x seeds) from a TOML file",
                       description="Expand a sweep file (docs/sweeps.md) into its behaviour agents, datasets and "
                       "training runs, run the unfinished ones (here, one after another or --jobs N at once, or as Ray "
                       "tasks with --ray), then write each task's table as `gpdp reproduce --evaluate-only` does. "
                       "Finished steps are skipped and interrupted runs resume from their checkpoints.")
    p.add_argument("file", type=Path, help="the sweep file (.toml)")
    p.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help="run every step as a Ray task: auto (the cluster of RAY_ADDRESS or of `ray start` on this "
                        "machine, else a new local one) or the head's ADDRESS (HOST:6379); outputs must be on a "
                        "filesystem every worker reaches (needs pip install 'gpdp[ray]')")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="run N steps at once on this machine, each in its own process pinned to its own share of "
                        "the CPUs (single-threaded matmuls on a one-core share; the same parameters as one at a "
                        "time); default 1: one after another in this process")
    p.add_argument("--step", default=None, metavar="NAME",
                   help="run only this step (a name from --dry-run) in this process and print its record as JSON; "
                        "the steps it needs must have finished; 'TASK table' writes that task's table once the "
                        "task's own steps have finished")
    p.add_argument("--dry-run", action="store_true", help="list the expanded steps and their commands; run nothing")
    p.add_argument("--quiet", action="store_true", help="only the final lines")

    # render -------------------------------------------------------------------------------------------
    p = sub.add_parser("render", help="render one episode to a GIF or MP4 with the failure window marked")
    p.add_argument("--policy", required=True, help="KIND:PATH as for evaluate")
    p.add_argument("--env", default=None, help="Gymnasium environment id (default: the policy's)")
    p.add_argument("--condition", choices=("normal", "shifted"), default="shifted", help="condition")
    p.add_argument("--seed", type=int, default=0, help="run seed: the video is episode 0 of `gpdp evaluate` "
                   "with this seed, and its return that record's episode 0")
    p.add_argument("--episode-seeds", choices=("protocol", "authors"), default="protocol",
                   help="reset rule, as for evaluate")
    p.add_argument("--out", type=Path, default=Path("walker.gif"), help="output .gif or .mp4")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("--no-guidance", action="store_true", help="gpdp policies: without GP guidance")
    _add_sampler_variance(p)
    p.add_argument("--every", type=_positive_int, default=2, help="keep every N-th frame")
    p.add_argument("--width", type=_positive_int, default=320, help="frame width")
    p.add_argument("--height", type=_positive_int, default=240, help="frame height")
    p.add_argument("--max-steps", type=_positive_int, default=None, help="stop after this many steps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_shift_options(p)

    # info ---------------------------------------------------------------------------------------------
    p = sub.add_parser("info", help="summarise a checkpoint folder, with a hash of all its parameters")
    p.add_argument("checkpoint", help="checkpoint folder, or a shipped agent as KIND:ENV (gpdp:Walker2d-v5, "
                   "dql:Walker2d-v5, sac-d:Walker2d-v5)")

    return parser


GPDP_ONLY_SAMPLING = ("guidance_mode", "guide_last_step", "clip_guided_mean", "guidance_variance")


def evaluation_settings(args) -> tuple[dict, dict]:
    """(policy load options, evaluation options) from --profile and the single options beside it."""
    from gpdp.profiles import evaluation_options, sampler_options

    kind = args.policy.split(":")[0]
    explicit = {"guidance_mode": args.guidance_mode, "guide_last_step": args.guide_last_step,
                "clip_guided_mean": args.clip_guided_mean, "guidance_variance": args.guidance_variance,
                "sampler_variance": args.sampler_variance}
    for name in GPDP_ONLY_SAMPLING:
        if explicit[name] is not None and kind != "gpdp":
            raise GPDPError(f"--{name.replace('_', '-')} applies to gpdp:PATH policies only")
    if args.sampler_variance and kind not in ("gpdp", "diffusion", "dql"):
        raise GPDPError("--sampler-variance applies to gpdp:, diffusion: and dql: policies only")
    if args.dql_selection and kind != "dql":
        raise GPDPError("--dql-selection applies to dql:PATH policies only")
    if kind in ("gpdp", "diffusion", "dql"):
        from gpdp.agents.diffusion_ql import DQLConfig
        from gpdp.agents.gpdp import GPDPConfig

        cls = DQLConfig if kind == "dql" else GPDPConfig
        options = (sampler_options(args.profile, cls, explicit) if args.profile
                   else {k: v for k, v in explicit.items() if v is not None})
    else:
        options = {}
    if args.dql_selection:
        options["selection"] = args.dql_selection
    evaluation = (evaluation_options(args.profile, {"episode_seeds": args.episode_seeds}) if args.profile
                  else {"episode_seeds": args.episode_seeds or "protocol"})
    return options, evaluation


def _warn_if_guidance_differs(policy, profile: str | None, spec: str) -> None:
    """A profile's GP-fit settings act only when the guidance is refitted: say so when they differ."""
    summary = getattr(policy, "guidance_summary", None)
    if not profile or not summary:
        return
    from gpdp.profiles import profile_values

    want = profile_values(profile)
    have = {"gp_signal_variance": summary.get("signal_variance_source", "fit"), "gp_targets": summary.get("targets"),
            "gp_standardize": summary.get("standardized_inputs", True),
            "gp_candidate_variance": summary.get("candidate_variance", "beta")}
    diff = {k: (have[k], want[k]) for k in have if str(have[k]) != str(want[k])}
    if diff:
        print(f"gpdp: note: the guidance of {spec} was fitted with {', '.join(f'{k}={v[0]}' for k, v in diff.items())}"
              f"; profile {profile} fits {', '.join(f'{k}={v[1]}' for k, v in diff.items())} (refit with gpdp train "
              f"gpdp --refit-guidance --profile {profile}); evaluating the guidance as fitted", file=sys.stderr)


def cmd_evaluate(args) -> int:
    from gpdp.checkpoint import check_output
    from gpdp.evaluation import evaluate, evaluation_record, format_table
    from gpdp.policies import load_policy
    from gpdp.records import write_record

    if args.out is not None:
        check_output(args.out, args.force)
    options, evaluation = evaluation_settings(args)
    args.env = _policy_env(args)
    policy = load_policy(args.policy, args.env, seed=args.seed, guidance=not args.no_guidance, **options)
    _warn_if_guidance_differs(policy, args.profile, args.policy)
    conditions = ("normal", "shifted") if args.condition == "both" else (args.condition,)
    shift = _shift_from_args(args) if "shifted" in conditions else None
    results = {}
    for cond in conditions:
        results[cond] = evaluate(policy, args.env, cond, args.episodes, args.seed, shift=shift,
                                 progress=False if args.quiet else None, **evaluation)
    name = args.policy + (" (no guidance)" if args.no_guidance else "")
    print(format_table({name: results}))
    for cond, rec in results.items():
        lengths = [e["length"] for e in rec["episodes"]]
        returns = ", ".join(f"{e['return']:.1f}" for e in rec["episodes"])
        print(f"{cond}: returns {returns}; lengths {min(lengths)}-{max(lengths)}")
    if args.out is not None:
        settings = policy.sampler_settings() if hasattr(policy, "sampler_settings") else {}
        guidance = getattr(policy, "guidance_summary", None)
        record = evaluation_record(args.policy, args.env, results, args.seed, args.episodes,
                                   {"guidance": not args.no_guidance, "condition": args.condition,
                                    "profile": args.profile, **options, "sampler": settings,
                                    "guidance_fit": guidance}, episode_seeds=evaluation["episode_seeds"])
        write_record(args.out, record)  # its per-step rewards in a traces file beside it (gpdp.records)
        print(f"wrote {args.out}")
    return 0


def _policy_env(args) -> str:
    """--env, or the environment the policy was trained for."""
    from gpdp.policies import trained_env_id

    return args.env or trained_env_id(args.policy) or "Walker2d-v5"


def _load_any_dataset(path: str):
    from gpdp.data import OfflineDataset

    if path.startswith("minari:"):
        return OfflineDataset.from_minari(path[len("minari:"):])
    return OfflineDataset.load(path)


def cmd_dataset(args) -> int:
    from gpdp.data import format_summary

    if args.dataset_command == "info":
        ds = _load_any_dataset(args.path)
        if args.env:
            from gpdp.envs import env_spec

            es = env_spec(args.env)
            ds.check_env(es.obs_dim, es.action_dim, args.env)
        s = ds.summary()
        print(json.dumps(s, indent=2) if args.json else format_summary(s))
        return 0
    if args.dataset_command == "convert":
        ds = _load_any_dataset(args.source)
        if args.dest.startswith("minari:"):
            ds.to_minari(args.dest[len("minari:"):], force=args.force)
        else:
            ds.save(args.dest, force=args.force)
        print(f"wrote {args.dest} ({len(ds)} transitions, {ds.num_episodes} episodes, hash {ds.content_hash()})")
        return 0
    raise GPDPError(f"unknown dataset action {args.dataset_command}")


def cmd_collect(args) -> int:
    if args.collect_command == "sac":
        from gpdp.xla import prefer_single_threaded_matmuls

        prefer_single_threaded_matmuls()  # ~10 % faster SAC updates, same numbers (gpdp/xla.py)
        from gpdp.agents.sac import behaviour_config, train_sac

        cfg = behaviour_config(args.profile, alpha=args.alpha, reset_seeds=args.reset_seeds,
                               warmup_steps=args.warmup_steps, env_id=args.env, total_steps=args.steps,
                               seed=args.seed, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                               checkpoint_every=args.checkpoint_every)
        res = train_sac(cfg, args.out, resume=args.resume, force=args.force, progress=False if args.quiet else None,
                        profile=args.profile)
        print(json.dumps(res))
        return 0
    if args.collect_command == "dataset":
        from gpdp.collect import collect_dataset_cli

        return collect_dataset_cli(args)
    raise GPDPError(f"unknown collect target {args.collect_command}")


def train_config(args):
    """The agent config of `gpdp train`: dataclass defaults < --profile < the options given. With
    --refit-guidance, a dict of the guidance fields to change on the trained config instead."""
    from gpdp.config import given_config_options
    from gpdp.profiles import config_for, profile_values

    if args.agent == "gpdp":
        from gpdp.agents.gpdp import GUIDANCE_FIELDS, GPDPConfig

        explicit = given_config_options(GPDPConfig, args)
        if args.refit_guidance:
            # the trained networks stay; the profile's guidance settings, then the options given, replace the rest
            overrides = {k: v for k, v in profile_values(args.profile).items() if k in GUIDANCE_FIELDS}
            return {**overrides, **explicit}
        return config_for(GPDPConfig, args.profile, explicit)
    from gpdp.agents.diffusion_ql import DQLConfig

    return config_for(DQLConfig, args.profile, given_config_options(DQLConfig, args))


def cmd_train(args) -> int:
    ds = _load_any_dataset(args.dataset)
    env_id = ds.metadata.get("env_id")
    if env_id:
        from gpdp.envs import env_spec

        es = env_spec(env_id)
        ds.check_env(es.obs_dim, es.action_dim, env_id)
    from gpdp.config import loop_settings

    loop = loop_settings(args.agent, updates_per_dispatch=args.updates_per_dispatch,
                         checkpoint_every=args.checkpoint_every, log_every=args.log_every)
    common = dict(steps=args.steps, seed=args.seed, resume=args.resume, force=args.force,
                  progress=False if args.quiet else None, **loop, dataset_path=args.dataset,
                  snapshot_every=args.snapshot_every, profile=args.profile)
    if args.agent == "gpdp":
        from gpdp.agents.gpdp import refit_guidance, train_gpdp

        if args.refit_guidance:
            res = refit_guidance(args.out, ds, train_config(args), seed=None, profile=args.profile)
        else:
            res = train_gpdp(train_config(args), ds, args.out, **common)
    else:
        from gpdp.agents.diffusion_ql import train_dql

        res = train_dql(train_config(args), ds, args.out, **common)
    # the run's summary on one line; its history (versions, every package, machine) is the run's history.json
    print(json.dumps({k: v for k, v in res.items() if k != "history"}, default=str))
    return 0


def cmd_bench(args) -> int:
    from gpdp.bench import format_bench, run_bench

    res = run_bench(quick=args.quick, only=args.only)
    print(json.dumps(res) if args.json else format_bench(res))
    return 0


def cmd_reproduce(args) -> int:
    from gpdp.reproduce import preset_from_args, reproduce

    preset = preset_from_args(args.preset, args.seeds)
    if preset.shipped:
        from gpdp.render import ensure_headless_gl

        ensure_headless_gl()  # the shipped preset renders a GIF: pick the GL back-end before mujoco is imported
    out = args.out or Path("runs") / "reproduce" / f"{args.env.lower()}-{preset.name}"
    res = reproduce(preset, out, env_id=args.env, behaviour=args.behaviour, force=args.force,
                    progress=False if args.quiet else None, profile=args.profile, evaluate_only=args.evaluate_only,
                    dql_select_on_test=args.dql_select_on_test, episode_seeds=args.episode_seeds)
    print(f"wrote {res['table']} and {res['results']}")
    return 0


def cmd_render(args) -> int:
    from gpdp.checkpoint import check_output
    from gpdp.policies import load_policy
    from gpdp.render import ensure_headless_gl, render_episode

    ensure_headless_gl()  # before anything imports mujoco: it picks its GL back-end once, at import
    check_output(args.out, args.force)
    args.env = _policy_env(args)
    policy = load_policy(args.policy, args.env, seed=args.seed, guidance=not args.no_guidance,
                         **_sampler_variance_option(args))
    shift = _shift_from_args(args) if args.condition == "shifted" else None
    res = render_episode(policy, args.env, args.condition, args.seed, args.out, shift=shift,
                         width=args.width, height=args.height, every=args.every, max_steps=args.max_steps,
                         progress=False if args.quiet else None, episode_seeds=args.episode_seeds)
    print(json.dumps(res))
    return 0


def cmd_info(args) -> int:
    import gpdp.agents  # noqa: F401  (registers the agent kinds, so configs print as they load)
    from gpdp.checkpoint import describe_checkpoint
    from gpdp.policies import KINDS, resolve_agent_path

    target = Path(args.checkpoint)
    kind, sep, name = args.checkpoint.partition(":")
    if not target.exists() and sep and kind in KINDS and kind != "random":
        target = resolve_agent_path(kind, name)
    print(describe_checkpoint(target))
    return 0


def cmd_sweep(args) -> int:
    from gpdp.sweep import sweep_main

    sweep_main(args.file, run_command, ray_address=args.ray, dry_run=args.dry_run, quiet=args.quiet,
               jobs=args.jobs, step=args.step)
    return 0


HANDLERS = {"evaluate": cmd_evaluate, "dataset": cmd_dataset, "collect": cmd_collect, "info": cmd_info,
            "train": cmd_train, "bench": cmd_bench, "reproduce": cmd_reproduce, "render": cmd_render,
            "sweep": cmd_sweep}


def run_command(argv: list[str]) -> int:
    """One `gpdp` command in this process, its errors raised rather than printed (`gpdp sweep` runs its steps
    so); returns the command's exit status."""
    return HANDLERS[(args := build_parser().parse_args(argv)).command](args)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from gpdp.blas import prefer_short_blas_wait

    prefer_short_blas_wait()  # the GP's second BLAS thread sleeps after each call (gpdp/blas.py)
    parser = build_parser()
    args = parser.parse_args(argv)
    from gpdp.interrupt import Interrupted

    try:
        return HANDLERS[args.command](args)
    except Interrupted as exc:
        print(f"gpdp: interrupted: {_cli_resume_hint(exc)}", file=sys.stderr)
        return exc.exit_code
    except GPDPError as exc:
        print(f"gpdp: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # outside a long step's checkpointing, or a second Ctrl-C inside one
        if hasattr(args, "resume"):
            print("gpdp: aborted by Ctrl-C: what was computed since the last checkpoint is lost; run the same "
                  "command with --resume to continue from that checkpoint", file=sys.stderr)
        elif args.command in ("sweep", "reproduce"):  # each step skipped when its output exists
            print(f"gpdp: aborted by Ctrl-C: run the same gpdp {args.command} again to go on from the steps it "
                  "finished and the checkpoints it kept", file=sys.stderr)
        else:  # evaluate, render, dataset, ...: no checkpoint, and their output is written whole at the end
            print(f"gpdp: aborted by Ctrl-C: gpdp {args.command} wrote nothing; run it again", file=sys.stderr)
        return 130


def _cli_resume_hint(exc) -> str:
    """The interruption's message as the command line says it (its option, not the API's keyword)."""
    return str(exc).replace("resume with resume=True (API) or --resume (command line)",
                            "run the same command with --resume to continue")


if __name__ == "__main__":
    sys.exit(main())
