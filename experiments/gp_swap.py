"""The GP's targets or its fitted hyper-parameters? A 2 x 2 crossing on one GPDP run of the recipe campaign.

Refitting a GPDP run's guidance on the best episode's own actions (`--gp-targets dataset`,
experiments/gp_targets.py) changes two things at once: the GP's targets, and the hyper-parameters that the
marginal likelihood fits to them (on `alpha-0.2-sac2`: noise variance 0.098 with eq. 11's targets, 0.141 with the
dataset's; lengthscale 6.99 and 8.29). This script separates them. From the run's two fitted guidance files
(`TASK/runs/gpdp-seed0/guidance.npz`, eq. 11's `altered` targets, and `TASK/gp-targets-dataset/run/guidance.npz`)
it builds the two crossed GPs: each one's states and targets with the other's noise variance, signal variance and
lengthscale (the GP's weights are recomputed from them when the policy loads). The networks and every sampler
option stay the run's own. Two more cells keep eq. 11's targets and fit but put the dataset's actions in one span
of the best episode's steps (its first 200, or the rest), to see whether the targets that matter lie early in the
episode, where GPDP's early falls happen. One more refits the run's guidance with eq. 11's M = 1
(`--refit-guidance --num-action-samples 1`: each target is one unguided sample, no argmax over Q), to see whether
the critic's choice among the samples or the samples themselves make the difference, and one draws eq. 11's
samples with the smaller DDPM posterior variance (`--gp-candidate-variance posterior`).

1. copy the run's networks to `TASK/gp-swap/NAME/run/` (not committed) with the crossed `guidance.npz` (or the
   refitted one: `gpdp train gpdp --dataset TASK/dataset.npz --out COPY --refit-guidance --num-action-samples 1`);
2. evaluate: `gpdp evaluate --policy gpdp:COPY --condition both --episodes 30 --out TASK/gp-swap/NAME/evaluation.json`,
   the table's episode seeds;
3. read the two uncrossed cells from the evaluations that exist (the task's table or control evaluations, and
   `gp-targets-dataset/evaluation.json`).

Writes `TASK/gp-swap/summary.md` and `summary.json` (kind gpdp-gp-swap). Resumable: an evaluation that exists is
read, not redone (the policy folders it evaluated are made again when missing, for their hyper-parameters);
SIGTERM / Ctrl-C starts no further step. Needs experiments/gp_targets.py's evaluation of the task first (its
dataset-target row), and the task's dataset (`gpdp sweep ... --step "TASK dataset"` makes it again).

    python experiments/gp_swap.py                       # alpha-0.2-sac2
    python experiments/gp_swap.py --task authors-sac0   # another task of the sweep file
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

import numpy as np
from _steps import Steps, Stopped, failed
from gp_targets import RUN, RUN_FILES, SWEEP, VARIANT, _conditions, _paired, _side, altered_record, refit
from recipes_table import campaign_tasks

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.records import read_record

HYPER = ("noise_variance", "signal_variance", "lengthscale")
SPLIT = 200  # the best episode's step where the spliced cells switch targets
# cell name -> (whose states and targets, whose hyper-parameters, the steps [lo, hi) that take the dataset's actions)
CROSSED = {"altered-targets-dataset-fit": ("altered", "dataset", None),
           "dataset-targets-altered-fit": ("dataset", "altered", None),
           f"dataset-actions-before-{SPLIT}": ("altered", "altered", (0, SPLIT)),
           f"dataset-actions-from-{SPLIT}": ("altered", "altered", (SPLIT, None))}
# cell name -> the refit's options (targets and hyper-parameters of its own fit)
REFIT = {"one-sample-targets": ("altered, M = 1", ["--num-action-samples", "1"]),
         "posterior-candidates": ("altered, posterior candidates", ["--gp-candidate-variance", "posterior"])}


def guidance_files(folder: Path) -> dict[str, Path]:
    return {"altered": folder / RUN / "guidance.npz", "dataset": folder / VARIANT / "run" / "guidance.npz"}


def crossed_guidance(targets: Path, hyper: Path, dataset: Path | None = None,
                     span: tuple[int, int | None] | None = None) -> dict[str, np.ndarray]:
    """The arrays of `targets`'s guidance file with `hyper`'s three GP hyper-parameters and, for the steps
    `span` = [lo, hi) of the best episode, `dataset`'s targets."""
    files = [targets, hyper] + ([dataset] if span else [])
    loaded = [np.load(f, allow_pickle=False) for f in files]
    try:
        if any("x" not in z for z in loaded):
            raise GPDPError("the crossing needs exact GPs (a guidance file with its states 'x' and targets 'y')")
        for f, z in zip(files[1:], loaded[1:], strict=True):
            if z["x"].shape != loaded[0]["x"].shape or not np.array_equal(z["x"], loaded[0]["x"]):
                raise GPDPError(f"{targets} and {f} were fitted on different states: not one run's two fits")
        arrays = {k: loaded[0][k] for k in loaded[0].files}
        arrays.update({k: loaded[1][k] for k in HYPER})
        if span:
            y = arrays["y"].copy()
            y[span[0]:span[1]] = loaded[2]["y"][span[0]:span[1]]
            arrays["y"] = y
    finally:
        for z in loaded:
            z.close()
    return arrays


def build(run_cmd, folder: Path, name: str) -> Path:
    """The cell's policy folder `TASK/gp-swap/NAME/run` (not committed), made unless it is complete."""
    copy = folder / "gp-swap" / name / "run"
    if name in REFIT:
        return refit(run_cmd, folder, copy, tuple(REFIT[name][1]))
    if (copy / "swap.json").exists():
        return copy
    copy.mkdir(parents=True, exist_ok=True)
    files = guidance_files(folder)
    tgt, hyp, span = CROSSED[name]
    for f in RUN_FILES:
        if f != "guidance.npz":
            shutil.copy2(folder / RUN / f, copy / f)
    arrays = crossed_guidance(files[tgt], files[hyp], files["dataset"], span)
    atomic_write(copy / "guidance.npz", lambda fh: np.savez(fh, **arrays))
    atomic_write_json(copy / "swap.json", {"targets_from": str(files[tgt]), "hyperparameters_from": str(files[hyp]),
                                           "dataset_actions_at_steps": list(span) if span else None,
                                           "git_commit": git_commit()})
    return copy


def build_and_evaluate(run_cmd, folder: Path, name: str, episodes: int) -> Path:
    copy = build(run_cmd, folder, name)  # also when evaluated: the table reads its hyper-parameters
    evaluation = folder / "gp-swap" / name / "evaluation.json"
    if not evaluation.exists():
        run_cmd(["evaluate", "--policy", f"gpdp:{copy}", "--condition", "both", "--episodes", str(episodes),
                 "--out", str(evaluation), "--quiet"])
    return evaluation


def fisher_exact(a: int, b: int, n: int) -> float:
    """Two-sided Fisher exact p-value for a of n against b of n events (the tables as or less likely than this one,
    with both margins fixed)."""
    total = a + b

    def prob(k: int) -> float:
        return math.comb(n, k) * math.comb(n, total - k) / math.comb(2 * n, total)
    observed = prob(a)
    return min(1.0, sum(prob(k) for k in range(max(0, total - n), min(n, total) + 1)
                        if prob(k) <= observed * (1 + 1e-9)))


def hyper_of(path: Path) -> dict[str, float]:
    with np.load(path, allow_pickle=False) as z:
        return {k: float(np.mean(z[k])) for k in HYPER}


def summarise(label: str, folder: Path) -> dict:
    alt = altered_record(folder)
    if alt is None:
        raise GPDPError(f"{label}: neither its table nor its control evaluations exist")
    conds, base, source = alt
    files = guidance_files(folder)
    # cell -> (targets, whose hyper-parameters, the guidance file that holds them, the dataset's span)
    cells = {"as-trained": ("altered", "altered", files["altered"], None),
             **{k: (t, h, files[h], span) for k, (t, h, span) in CROSSED.items()},
             **{k: (words, "own fit", folder / "gp-swap" / k / "run" / "guidance.npz", None)
                for k, (words, _) in REFIT.items()},
             "dataset-refit": ("dataset", "dataset", files["dataset"], None)}
    sources = {"dataset-refit": folder / VARIANT / "evaluation.json",
               **{k: folder / "gp-swap" / k / "evaluation.json" for k in (*CROSSED, *REFIT)}}
    evaluated = {"as-trained": (conds, source)}
    for key, f in sources.items():
        if not f.exists():
            raise GPDPError(f"{label}: {f} does not exist (run experiments/gp_targets.py first for the dataset cell)")
        evaluated[key] = (_conditions(read_record(f), f), str(f))
    sides = {k: _side(c) for k, (c, _) in evaluated.items()}
    ref = sides["as-trained"]
    for k, s in sides.items():
        if s["seeds"] != ref["seeds"]:
            raise GPDPError(f"{label}: {evaluated[k][1]} evaluated other episode seeds than {source}")
    rows = []
    for name, (t, h, hfile, span) in cells.items():
        side = sides[name]
        rows.append({"cell": name, "targets": t, "hyperparameters": h, "dataset_actions_at_steps": span,
                     "hyperparameter_values": hyper_of(hfile), "source": evaluated[name][1],
                     **{k: side[k] for k in ("normal", "shifted", "shifted_ci95", "normal_falls", "walks_again")},
                     "falls_p": fisher_exact(side["normal_falls"], ref["normal_falls"], ref["episodes"]),
                     "normal_difference": _paired(ref["returns"]["normal"], side["returns"]["normal"]),
                     "shifted_difference": _paired(ref["returns"]["shifted"], side["returns"]["shifted"])})
    new = read_record(sources[next(iter(CROSSED))], traces=False)
    return {"kind": "gpdp-gp-swap", "task": label, "git_commit": git_commit(), "episodes": ref["episodes"],
            "baselines_shifted": base, "rows": rows, "machine": new.get("machine"),
            "versions": {k: new.get("versions", {}).get(k) for k in ("jax", "mujoco", "gymnasium")}}


def _targets(r: dict) -> str:
    span = r["dataset_actions_at_steps"]
    if not span:
        return r["targets"]
    lo, hi = span
    return f"altered, dataset at steps {lo}-{'end' if hi is None else hi - 1}"


def markdown(s: dict, command: str) -> str:
    m = s["machine"] or {}
    lines = [f"# `{s['task']}`: the GP's targets or its hyper-parameters", "",
             f"Written by `{command}` at commit {s['git_commit']}. GPDP run `runs/gpdp-seed0` (recommended profile, "
             "training seed 0, 100k updates), its networks unchanged; its GP's states and targets from one fit and "
             "its noise variance, signal variance and lengthscale from the other (`altered`: eq. 11's argmax-Q "
             "targets, the recommended profile; `dataset`: the best episode's own actions, `--gp-targets "
             "dataset`); the spliced rows put the dataset's actions in one span of the best episode's steps; "
             "`M = 1`: the guidance refitted with one unguided sample per state as its target (no argmax over Q); "
             "posterior candidates: refitted with eq. 11's samples drawn with the DDPM posterior variance instead "
             "of beta_i (`--gp-candidate-variance posterior`, less spread). "
             f"{s['episodes']} protocol episodes per condition, the table's episode seeds; "
             f"{m.get('cpu_model', '?')} ({m.get('instruction_set', '?')}), MuJoCo {s['versions'].get('mujoco')}. "
             "'Falls': normal episodes shorter than 1000 steps; 'walks again': at least half the pre-failure reward "
             "rate after the failure; p: the falls against the first row's, Fisher's exact test (two-sided); "
             "differences: against the first row, paired by episode seed [95 % t interval over episodes].", "",
             "| targets | hyper-parameters (noise, lengthscale) | normal | falls | p | shifted [95 % CI] | walks again "
             "| normal difference | shifted difference |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in s["rows"]:
        hv, nd, sd = r["hyperparameter_values"], r["normal_difference"], r["shifted_difference"]
        lines.append(f"| {_targets(r)} | {r['hyperparameters']} ({hv['noise_variance']:.3f}, "
                     f"{hv['lengthscale']:.2f}) | {r['normal']:.1f} | {r['normal_falls']} | {r['falls_p']:.2f} | "
                     f"{r['shifted']:.1f} "
                     f"[{r['shifted_ci95'][0]:.0f}, {r['shifted_ci95'][1]:.0f}] | {r['walks_again']} | "
                     f"{nd['mean']:+.0f} [{nd['ci95'][0]:+.0f}, {nd['ci95'][1]:+.0f}] | "
                     f"{sd['mean']:+.0f} [{sd['ci95'][0]:+.0f}, {sd['ci95'][1]:+.0f}] |")
    base = ", ".join(f"{b} {v:.1f}" for b, v in s["baselines_shifted"].items())
    lines += ["", f"Baselines' shifted averages on this agent's data: {base}."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", type=Path, default=SWEEP, help="the campaign's sweep file (default: %(default)s)")
    p.add_argument("--task", default="alpha-0.2-sac2", help="a task of the sweep (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=30, help="protocol episodes per condition (default: 30)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be positive")
    try:
        folders = {t["label"]: t["folder"] for t in campaign_tasks(args.sweep)}
        if args.task not in folders:
            raise GPDPError(f"{args.sweep} has no task {args.task}")
        folder = folders[args.task]
        for f in (folder / RUN / "guidance.npz", folder / "dataset.npz"):
            if not f.exists():
                raise GPDPError(f"{args.task}: {f} missing (the sweep's dataset and gpdp-seed0 steps make it)")
        with GracefulStop("the GP crossing") as stop:
            run_cmd = Steps(stop)
            refit(run_cmd, folder)  # the dataset-target fit, as experiments/gp_targets.py makes it
            for name in (*CROSSED, *REFIT):
                build_and_evaluate(run_cmd, folder, name, args.episodes)
        summary = summarise(args.task, folder)
    except (Interrupted, Stopped, GPDPError) as exc:
        return failed("gp_swap", exc)
    command = "python experiments/gp_swap.py" + ("" if args.task == "alpha-0.2-sac2" else f" --task {args.task}")
    text = markdown(summary, command)
    out = folder / "gp-swap"
    atomic_write(out / "summary.md", lambda fh: fh.write(text), mode="w")
    atomic_write_json(out / "summary.json", summary)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
