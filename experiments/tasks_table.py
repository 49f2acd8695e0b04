"""One table across tasks: is GPDP more robust anywhere? Reads each task's `gpdp reproduce` results.json and
writes the cross-task table (normal and shifted averages with 95 % Student t intervals over training seeds,
recomputed from the episode records; P(GPDP > X) over seeds where both sides have several runs, over episodes
against a single run, paired against GPDP's own unguided networks; the paper's claims per task; the recovery
split) and a figure.

    python experiments/tasks_table.py            # after gpdp sweep results/tasks/sweep.toml

Walker2d-v5 is the multi-seed campaign of results/walker2d-v5-hours (GPDP 300k, D-QL 150k updates); the other
tasks are the sweep's folders under results/tasks (at the updates their blocks of sweep.toml ask for). A task
whose results.json is not there yet is listed as not run. Trains and evaluates nothing: it only reads the reports.
Writes results/tasks/table.md, results/tasks/tasks.json and results/tasks/fig_tasks.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from _cli_args import named_path

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.envs import ActuatorFailureConfig
from gpdp.errors import GPDPError
from gpdp.records import read_record
from gpdp.report import aggregate, poi_cell, poi_notes, recovery_split

TASKS = {
    "Walker2d-v5": Path("results/walker2d-v5-hours/results.json"),
    "Hopper-v5": Path("results/tasks/hopper-v5/results.json"),
    "HalfCheetah-v5": Path("results/tasks/halfcheetah-v5/results.json"),
}
ALGOS = ("SAC-S", "SAC-D", "D-QL", "Diffusion (no guidance)", "GPDP")
BASELINES = ("SAC-S", "SAC-D", "D-QL", "Diffusion (no guidance)")


def recovery(records: list[dict]) -> dict:
    """Shifted episodes split at the failure window of the records' own shift (`gpdp.report.recovery_split`)."""
    shift = records[0]["conditions"]["shifted"]["shift"]
    return recovery_split(records, ActuatorFailureConfig(first_step=shift["first_step"],
                                                          num_steps=shift["num_steps"]))


def task_summary(env_id: str, res: dict) -> dict:
    """The task's cells, recomputed from its episode records with gpdp.report's statistics (a report written
    before them stores percentile-bootstrap intervals over three seeds, which cover about 75 %)."""
    records = {a: res["records"][a] for a in ALGOS if a in res["records"]}
    agg = {a: {c: aggregate([r["conditions"][c] for r in recs]) for c in ("normal", "shifted")}
           for a, recs in records.items()}
    out = {"env_id": env_id, "git_commit": res.get("git_commit"), "created": res.get("created"),
           "machine": res.get("machine"), "scale": {k: res["preset"].get(k) for k in
                                                    ("name", "dataset_size", "gpdp_steps", "dql_steps", "seeds",
                                                     "episodes")},
           "profile": res.get("profile"), "algorithms": {}, "poi": {}, "claims": res.get("claims", [])}
    for algo in ALGOS:
        if algo not in agg:
            continue
        out["algorithms"][algo] = {
            c: {"average": agg[algo][c]["average"], "ci95": agg[algo][c].get("ci95"), "runs": agg[algo][c]["runs"],
                "ci_over": agg[algo][c].get("ci_over"), "ci_method": agg[algo][c].get("ci_method"),
                "seed_range": agg[algo][c].get("seed_range")} for c in ("normal", "shifted")}
        out["algorithms"][algo]["recovery"] = recovery(res["records"][algo])
    if "GPDP" in agg:
        for x in BASELINES:
            if x in agg:
                out["poi"][x] = {c: dict(zip(("text", "kind"), poi_cell(records, x, c), strict=True))
                                 for c in ("normal", "shifted")}
    return out


def _cell(a: dict) -> str:
    lo, hi = a["ci95"] if a.get("ci95") else (np.nan, np.nan)
    return f"{a['average']:.0f} [{lo:.0f}, {hi:.0f}]" + ("*" if a["runs"] == 1 else "")


def markdown(summaries: dict[str, dict | None], sources: dict[str, Path]) -> str:
    done = {t: s for t, s in summaries.items() if s is not None}
    md = ["# GPDP across tasks", "",
          "Written by `python experiments/tasks_table.py` from each task's `gpdp reproduce` report (recommended "
          "profile, 10 protocol episodes per condition and training seed, the task's default actuator failure "
          "in steps 301-399). Cells: average return over training seeds [95 % Student t interval over the "
          "training-seed averages]; * marks one run (the SAC rows: one behaviour agent), whose interval is a "
          "percentile bootstrap over its evaluation episodes. Recomputed from the reports' episode records.", ""]
    missing = [t for t, s in summaries.items() if s is None]
    if missing:
        md += [f"Not run yet (no {', '.join(str(sources[t]) for t in missing)}): {', '.join(missing)}; "
               "`gpdp sweep results/tasks/sweep.toml` trains and evaluates them.", ""]
    if not done:
        return "\n".join(md) + "\n"
    md += ["| task | scale (seeds; GPDP / D-QL updates) | commit | condition | " + " | ".join(ALGOS) + " |",
           "|---|---|---|---|" + "---:|" * len(ALGOS)]
    for t, s in done.items():
        sc = s["scale"]
        for c in ("normal", "shifted"):
            cells = " | ".join(_cell(s["algorithms"][a][c]) if a in s["algorithms"] else "-" for a in ALGOS)
            md.append(f"| {t} | {len(sc['seeds'])}; {sc['gpdp_steps'] // 1000}k / {sc['dql_steps'] // 1000}k | "
                      f"{(s['git_commit'] or '?')[:7]} | {c} | {cells} |")
    md += ["", "Probability of improvement P(GPDP > X), normal / shifted (`gpdp.report.poi_cell`):", "",
           "| task | " + " | ".join(BASELINES) + " |", "|---|" + "---:|" * len(BASELINES)]
    kinds = set()
    for t, s in done.items():
        cells = " | ".join(f"{s['poi'][x]['normal']['text']} / {s['poi'][x]['shifted']['text']}"
                           if x in s["poi"] else "-" for x in BASELINES)
        kinds |= {s["poi"][x][c]["kind"] for x in s["poi"] for c in ("normal", "shifted")}
        md.append(f"| {t} | {cells} |")
    md += ["", poi_notes(kinds - {""})]
    md += ["", "The paper's claims per task:", "", "| task | " + " | ".join(
        c["claim"] for c in next(iter(done.values()))["claims"]) + " |",
        "|---|" + "---|" * len(next(iter(done.values()))["claims"])]
    for t, s in done.items():
        md.append(f"| {t} | " + " | ".join(f"{'holds' if c['holds'] else 'fails'} ({c['detail']})"
                                           for c in s["claims"]) + " |")
    md += ["", "Recovery under the shift (mean return before / during / after the failure window; episodes that "
           "earn at least half their pre-failure reward rate after it):", "",
           "| task | " + " | ".join(ALGOS) + " |", "|---|" + "---|" * len(ALGOS)]
    for t, s in done.items():
        cells = []
        for a in ALGOS:
            r = s["algorithms"].get(a, {}).get("recovery")
            cells.append(f"{r['before']:.0f} / {r['during']:.0f} / {r['after']:.0f}; {r['recovered']}/{r['episodes']}"
                         if r else "-")
        md.append(f"| {t} | " + " | ".join(cells) + " |")
    machines = {json.dumps(s["machine"], sort_keys=True) for s in done.values()}
    md += ["", "Sources: " + "; ".join(f"{t}: `{sources[t]}` (commit {(s['git_commit'] or '?')[:7]})"
                                        for t, s in done.items()) + ". Machine: " + "; ".join(sorted(machines)) +
           f". Table written at commit {(git_commit() or '?')[:7]}."]
    return "\n".join(md) + "\n"


def plot(summaries: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    done = {t: s for t, s in summaries.items() if s is not None}
    fig, axes = plt.subplots(1, max(1, len(done)), figsize=(4.2 * max(1, len(done)), 3.6), squeeze=False)
    for ax, (t, s) in zip(axes[0], done.items(), strict=False):
        algos = [a for a in ALGOS if a in s["algorithms"]]
        x = np.arange(len(algos))
        for k, (c, colour) in enumerate((("normal", "tab:blue"), ("shifted", "tab:red"))):
            avg = np.array([s["algorithms"][a][c]["average"] for a in algos])
            ci = np.array([s["algorithms"][a][c]["ci95"] or (np.nan, np.nan) for a in algos])
            ax.bar(x + (k - 0.5) * 0.38, avg, 0.38, color=colour, label=c,
                   yerr=np.abs(np.stack([avg - ci[:, 0], ci[:, 1] - avg])), capsize=2)
        ax.set_xticks(x, [a.replace("Diffusion (no guidance)", "Diffusion") for a in algos], rotation=30, ha="right")
        ax.set_title(t)
        ax.set_ylabel("average return")
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("results/tasks"))
    p.add_argument("--task", action="append", metavar="ENV=RESULTS_JSON", type=named_path("ENV=RESULTS_JSON"),
                   help="a task and its results.json (repeatable; default: the three tasks of this repository)")
    args = p.parse_args(argv)
    sources = dict(TASKS)
    if args.task:
        sources = dict(args.task)
    summaries: dict[str, dict | None] = {}
    for t, f in sources.items():
        if not f.exists():
            summaries[t] = None
            continue
        try:
            res = read_record(f)
        except (OSError, ValueError, GPDPError) as exc:
            print(f"tasks_table: error: cannot read {f}: {exc}", file=sys.stderr)
            return 1
        if res.get("kind") != "gpdp-reproduce" or res.get("env_id") != t:
            print(f"tasks_table: error: {f} is not a gpdp reproduce report for {t}", file=sys.stderr)
            return 1
        summaries[t] = task_summary(t, res)
    args.out.mkdir(parents=True, exist_ok=True)
    text = markdown(summaries, sources)
    atomic_write(args.out / "table.md", lambda f: f.write(text), mode="w")
    atomic_write_json(args.out / "tasks.json",
                      {"kind": "gpdp-tasks", "sources": {t: str(f) for t, f in sources.items()}, "tasks": summaries})
    if any(s is not None for s in summaries.values()):
        plot(summaries, args.out / "fig_tasks.png")
    print((args.out / "table.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
