"""Which actions should GPDP's GP regress? One option changed, on every GPDP run of the recipe campaign.

GPDP's guidance is a GP fitted on the states of the dataset's best episode. Its targets are either eq. 11's
altered observations, for each state the argmax of min(Q1, Q2) over M unguided samples (`--gp-targets altered`,
the paper and our `recommended` profile), or that episode's own actions (`--gp-targets dataset`, what the
authors' public code regresses because its relabelling call is commented out). Earlier ablations measured the
authors' targets only together with their other GP and sampler choices (docs/reproduction.md); this script
changes the targets alone. On the `alpha-0.2-sac2` agent's data, where GPDP falls early in 7 of 30 normal
episodes, the first look moved it from 3332 to 4133 normal and from 2178 to 2596 shifted; this runs it on all
nine behaviour agents, so the conclusion does not rest on one.

For each task of the sweep file with its dataset and its finished `runs/gpdp-seed0`:

1. copy the run's networks to `TASK/gp-targets-dataset/run/` (not committed) and refit only its guidance:
   `gpdp train gpdp --dataset TASK/dataset.npz --out COPY --refit-guidance --gp-targets dataset`;
2. evaluate it with the protocol, both conditions: `gpdp evaluate --policy gpdp:COPY --condition both
   --episodes 30 --out TASK/gp-targets-dataset/evaluation.json`, the same episode seeds as the table;
3. read the altered-target run's evaluation of the same episodes: the task's table (`TASK/results.json`) or,
   before it exists, its control evaluations (`TASK/control/gpdp-normal.json`, `gpdp-shifted.json`).

Writes `gp-targets.md` and `gp-targets.json` (kind gpdp-gp-targets: per agent and target both conditions' returns
and lengths, the episodes that walk again, the paired differences) beside the sweep file. Resumable: a refit or
an evaluation whose output exists is read, not redone; SIGTERM / Ctrl-C starts no further step.

    python experiments/gp_targets.py                          # every task of results/walker2d-v5-recipes
    python experiments/gp_targets.py --tasks alpha-0.2-sac2   # some of them (the table lists only those)
    python experiments/gp_targets.py --summary-only           # the table from the evaluations made so far
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

import numpy as np
from _steps import Steps, Stopped, failed
from recipes_table import campaign_tasks

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.errors import GPDPError
from gpdp.interrupt import GracefulStop, Interrupted
from gpdp.records import read_record
from gpdp.report import bootstrap_ci, paired_difference, recovery_split

SWEEP = Path("results/walker2d-v5-recipes/sweep.toml")
RUN = Path("runs") / "gpdp-seed0"
VARIANT = "gp-targets-dataset"
RUN_FILES = ("agent.json", "agent.msgpack", "config.json", "history.json", "guidance.npz")
BASELINES = ("SAC-S", "SAC-D", "D-QL")
HORIZON = 1000  # Walker2d-v5's time limit: a normal episode shorter than this fell


def _conditions(rec: dict, source: Path) -> dict:
    try:
        return {c: rec["conditions"][c] for c in ("normal", "shifted")}
    except (KeyError, TypeError) as exc:
        raise GPDPError(f"{source} lacks an evaluation under both conditions") from exc


def altered_record(folder: Path) -> tuple[dict, dict, str] | None:
    """The recommended (altered-target) run's normal and shifted evaluations, the baselines' shifted averages,
    and where they come from; None when neither the table nor both control evaluations exist."""
    table = folder / "results.json"
    if table.exists():
        res = read_record(table)
        recs = res.get("records", {})
        if "GPDP" in recs:
            base = {b: recs[b][0]["conditions"]["shifted"]["average"] for b in BASELINES if b in recs}
            return _conditions(recs["GPDP"][0], table), base, str(table)
    files = [folder / "control" / f"gpdp-{c}.json" for c in ("normal", "shifted")]
    if not all(f.exists() for f in files):
        return None
    conds = {}
    for c, f in zip(("normal", "shifted"), files, strict=True):
        rec = read_record(f)
        if not str(rec.get("policy", "")).endswith(f"{folder.name}/{RUN}"):
            raise GPDPError(f"{f} evaluates {rec.get('policy')!r}, not gpdp:{folder / RUN}")
        conds[c] = rec["conditions"][c]
    base = {}
    for b, name in (("SAC-S", "sac-s"), ("SAC-D", "sac-d")):
        f = folder / "control" / f"{name}.json"
        if f.exists():
            base[b] = read_record(f, traces=False)["conditions"]["shifted"]["average"]
    return conds, base, " and ".join(str(f) for f in files)


def refit(run_cmd, folder: Path, copy: Path | None = None, options: tuple[str, ...] = ("--gp-targets", "dataset")
          ) -> Path:
    """The run's networks with their guidance refitted with `options`, in `copy` (default
    `TASK/gp-targets-dataset/run`, the dataset's actions as targets); made unless its refit.json exists. The
    refit draws eq. 11's candidates with the run's own seed, so a second one gives the same GP."""
    copy = copy or folder / VARIANT / "run"
    source = folder / RUN
    done = copy / "refit.json"
    if not done.exists():
        copy.mkdir(parents=True, exist_ok=True)
        for f in RUN_FILES:
            shutil.copy2(source / f, copy / f)
        run_cmd(["train", "gpdp", "--dataset", str(folder / "dataset.npz"), "--out", str(copy), "--refit-guidance",
                 *options, "--quiet"])
        atomic_write_json(done, {"from": str(source), "options": list(options), "git_commit": git_commit()})
    return copy


def refit_and_evaluate(run_cmd, folder: Path, episodes: int) -> Path:
    evaluation = folder / VARIANT / "evaluation.json"
    if evaluation.exists():
        return evaluation
    copy = refit(run_cmd, folder)
    run_cmd(["evaluate", "--policy", f"gpdp:{copy}", "--condition", "both", "--episodes", str(episodes),
             "--out", str(evaluation), "--quiet"])
    return evaluation


def _side(conds: dict) -> dict:
    eps = {c: conds[c]["episodes"] for c in conds}
    shifted = np.array([e["return"] for e in eps["shifted"]], np.float64)
    return {"normal": float(np.mean([e["return"] for e in eps["normal"]])), "shifted": float(shifted.mean()),
            "shifted_ci95": list(bootstrap_ci(shifted)),
            "normal_falls": int(sum(int(e["length"]) < HORIZON for e in eps["normal"])),
            "walks_again": recovery_split([{"conditions": {"shifted": conds["shifted"]}}])["recovered"],
            "episodes": len(shifted),
            "returns": {c: [float(e["return"]) for e in eps[c]] for c in eps},
            "lengths": {c: [int(e["length"]) for e in eps[c]] for c in eps},
            "seeds": [int(e["seed"]) for e in eps["shifted"]]}


def _paired(x: list[float], y: list[float]) -> dict:
    """Mean of y - x over the same episode seeds, with a 95 % Student t interval over episodes."""
    d = paired_difference(y, x)
    return {"mean": d["mean"], "ci95": list(d["ci95"]), "share_above": d["share_above"]}


def sign_test(wins: int, n: int) -> float:
    """Two-sided exact binomial p-value of `wins` of `n` under p = 1/2."""
    k = min(wins, n - wins)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)


def row(label: str, folder: Path, evaluation: Path) -> dict | None:
    alt = altered_record(folder)
    if alt is None or not evaluation.exists():
        return None
    conds, base, source = alt
    new = read_record(evaluation)
    a, d = _side(conds), _side(_conditions(new, evaluation))
    if a["seeds"] != d["seeds"]:
        raise GPDPError(f"{label}: {evaluation} evaluated other episode seeds than {source}")
    best = max(base, key=base.get) if base else None
    claim = {t: None if best is None else side["shifted"] > base[best]
             for t, side in (("altered", a), ("dataset", d))}
    return {"task": label, "altered": a, "dataset": d, "altered_source": source, "dataset_source": str(evaluation),
            "baselines_shifted": base, "best_baseline": best, "claim1": claim,
            "shifted_difference": _paired(a["returns"]["shifted"], d["returns"]["shifted"]),
            "normal_difference": _paired(a["returns"]["normal"], d["returns"]["normal"]),
            "machine": new.get("machine"), "versions": {k: new.get("versions", {}).get(k) for k in
                                                        ("jax", "mujoco", "gymnasium")},
            "git_commit": new.get("git_commit")}


def overall(rows: list[dict]) -> dict:
    out = {"agents": len(rows)}
    for cond in ("normal", "shifted"):
        diffs = np.array([r[f"{cond}_difference"]["mean"] for r in rows])
        wins = int((diffs > 0).sum())
        out[cond] = {"altered_mean": float(np.mean([r["altered"][cond] for r in rows])),
                     "dataset_mean": float(np.mean([r["dataset"][cond] for r in rows])),
                     "difference_mean": float(diffs.mean()),
                     "difference_ci95": list(bootstrap_ci(diffs)) if diffs.size > 1 else None,
                     "dataset_higher": wins, "sign_test_p": sign_test(wins, int(diffs.size))}
    for k in ("normal_falls", "walks_again"):
        out[k] = {t: int(sum(r[t][k] for r in rows)) for t in ("altered", "dataset")}
    out["claim1"] = {t: int(sum(bool(r["claim1"][t]) for r in rows)) for t in ("altered", "dataset")}
    return out


def markdown(rows: list[dict], summary: dict, missing: list[str], command: str) -> str:
    m = rows[0]["machine"] or {}
    lines = ["# GPDP's GP targets: eq. 11's argmax-Q actions or the best episode's own", "",
             f"Written by `{command}` at commit {git_commit()}. Each behaviour agent's GPDP run (recommended "
             "profile, training seed 0, 100k updates) with its guidance refitted on the best episode's dataset "
             "actions (`--gp-targets dataset`; the networks and every other option unchanged) against the same "
             "run with eq. 11's targets (`altered`, the recommended profile), on the same "
             f"{rows[0]['altered']['episodes']} protocol episodes per condition; {m.get('cpu_model', '?')} "
             f"({m.get('instruction_set', '?')}), MuJoCo {rows[0]['versions'].get('mujoco')}. 'Falls': normal "
             "episodes shorter than 1000 steps; 'walks again': at least half the pre-failure reward rate after "
             "the failure; claim (1): GPDP's shifted average above the best of SAC-S, SAC-D and D-QL on that "
             "agent's data (the baselines evaluated so far). Differences: dataset minus altered, paired by "
             "episode seed [95 % t interval over episodes].", ""]
    if missing:
        lines += [f"Not evaluated yet: {', '.join(missing)}.", ""]
    lines += ["| behaviour agent | normal: altered / dataset | falls | shifted: altered / dataset | shifted "
              "difference | walks again | claim (1), best baseline | altered from |",
              "|---|---:|---:|---:|---:|---:|---|---|"]

    def verdict(v):
        return "-" if v is None else ("holds" if v else "fails")
    for r in rows:
        a, d, sd = r["altered"], r["dataset"], r["shifted_difference"]
        best = (f"{r['best_baseline']} {r['baselines_shifted'][r['best_baseline']]:.1f}" if r["best_baseline"]
                else "no baseline yet")
        lines.append(f"| `{r['task']}` | {a['normal']:.1f} / {d['normal']:.1f} | {a['normal_falls']} / "
                     f"{d['normal_falls']} | {a['shifted']:.1f} / {d['shifted']:.1f} | {sd['mean']:+.0f} "
                     f"[{sd['ci95'][0]:+.0f}, {sd['ci95'][1]:+.0f}] | {a['walks_again']} / {d['walks_again']} | "
                     f"{verdict(r['claim1']['altered'])} / {verdict(r['claim1']['dataset'])}, {best} | "
                     f"{'table' if r['altered_source'].endswith('results.json') else 'control'} |")
    s = summary
    lines += ["", f"Over the {s['agents']} agents (dataset minus altered; interval: percentile bootstrap over agents; "
              "p: two-sided sign test on the number of agents whose average rises):", "",
              "| condition | altered mean | dataset mean | difference | agents higher with dataset targets | p |",
              "|---|---:|---:|---:|---:|---:|"]
    for cond in ("normal", "shifted"):
        c = s[cond]
        ci = f" [{c['difference_ci95'][0]:+.0f}, {c['difference_ci95'][1]:+.0f}]" if c["difference_ci95"] else ""
        lines.append(f"| {cond} | {c['altered_mean']:.1f} | {c['dataset_mean']:.1f} | {c['difference_mean']:+.1f}"
                     f"{ci} | {c['dataset_higher']} of {s['agents']} | {c['sign_test_p']:.3f} |")
    lines += ["", f"Falls under normal conditions, all agents: {s['normal_falls']['altered']} (altered) and "
              f"{s['normal_falls']['dataset']} (dataset) of {s['agents'] * rows[0]['altered']['episodes']} episodes; "
              f"shifted episodes that walk again: {s['walks_again']['altered']} and {s['walks_again']['dataset']}; "
              f"claim (1) holds on {s['claim1']['altered']} and {s['claim1']['dataset']} agents."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", type=Path, default=SWEEP, help="the campaign's sweep file (default: %(default)s)")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="only these tasks of the sweep (default: all)")
    p.add_argument("--episodes", type=int, default=30, help="protocol episodes per condition (default: 30)")
    p.add_argument("--summary-only", action="store_true",
                   help="refit and evaluate nothing: write the table from the evaluations that exist")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be positive")
    try:
        tasks = [(t["label"], t["folder"]) for t in campaign_tasks(args.sweep)]
        if args.tasks:
            unknown = sorted(set(args.tasks) - {t for t, _ in tasks})
            if unknown:
                raise GPDPError(f"{args.sweep} has no task {', '.join(unknown)}")
            tasks = [t for t in tasks if t[0] in args.tasks]
        if not args.summary_only:
            with GracefulStop("the GP-target comparison") as stop:
                run_cmd = Steps(stop)
                for label, folder in tasks:
                    ready = (folder / RUN / "guidance.npz").exists() and (folder / "dataset.npz").exists()
                    if ready and altered_record(folder) is not None:
                        refit_and_evaluate(run_cmd, folder, args.episodes)
                    else:
                        print(f"{label}: skipped (needs dataset.npz, a finished {RUN} and its evaluation)")
        rows, missing = [], []
        for label, folder in tasks:
            r = row(label, folder, folder / VARIANT / "evaluation.json")
            (rows.append(r) if r else missing.append(label))
    except (Interrupted, Stopped, GPDPError) as exc:
        return failed("gp_targets", exc)
    if not rows:
        print("gp_targets: no task has both evaluations yet", file=sys.stderr)
        return 1
    summary = overall(rows)
    command = "python experiments/gp_targets.py" + (f" --tasks {' '.join(args.tasks)}" if args.tasks else "")
    text = markdown(rows, summary, missing, command)
    out = args.sweep.parent
    atomic_write(out / "gp-targets.md", lambda fh: fh.write(text), mode="w")
    atomic_write_json(out / "gp-targets.json", {"kind": "gpdp-gp-targets", "git_commit": git_commit(),
                                                "sweep": str(args.sweep), "episodes": args.episodes,
                                                "summary": summary, "rows": rows, "missing": missing})
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
