"""The free check of the paper-scale campaign on one CPU type: a 2e6-update GPDP run's first 100k updates against
the recipe campaign's 100k run on the same dataset (issue 46, item 1).

The learning rate is constant, so the first 100k updates of `gpdp train gpdp --steps 2000000` on a recipe task's
dataset are, by construction, the recipe campaign's 100k run (results/walker2d-v5-recipes/TASK/runs/gpdp-seed0):
on the CPU type that made that run they should give its parameters bit for bit, and on any other they give how
far two machines' training drifts apart. The paper-scale runs themselves cannot answer this where their datasets
differ from the recipe campaign's (results/walker2d-v5-paper-scale/README.md); this script answers it for a run
made here, with the dataset `gpdp collect dataset` makes here:

    gpdp collect dataset --policy src/gpdp/assets/Walker2d-v5/sac-authors --env Walker2d-v5 --size 1000000 \\
        --seed 0 --reset-seeds protocol --num-envs 16 --out D.npz          # as the sweeps make authors-sac0's
    gpdp train gpdp --dataset D.npz --out R --seed 0 --steps 2000000 --updates-per-dispatch 500 \\
        --checkpoint-every 25000 --log-every 5000 --profile recommended --snapshot-every 100000
    # stop it (SIGTERM) once R/snapshots/step-0100000 is there
    python experiments/free_check.py --task authors-sac0 --run R --dataset D.npz

It evaluates the 100k snapshot with the protocol as experiments/paper_scale.py does (GPDP guided, its guidance
fitted first, and unguided; 30 episodes per condition), into `OUT/TASK/curve/step-0100000-{gpdp,diffusion}.json`,
and writes `OUT/TASK/check.json` and `OUT/README.md`: whether the dataset, the parameters, the guidance and each
episode equal the recipe campaign's, the averages side by side, and the training losses logged every 5000 updates
against the recipe run's (the largest relative difference per logged step: where two machines' float32 training
parts, and how fast it grows). OUT defaults to `results/walker2d-v5-paper-scale/free-check/CPU` where CPU names
this machine's CPU id and matmul route.

With `--selected` it also evaluates, here, the snapshots the campaign's selections keep in git
(`TASK/selected/step-N/`, trained and first evaluated on the CPU type of the campaign's runs), with the same
agent files, episodes and settings, into `OUT/selected/TASK/curve/`, and sets each beside its committed record:
the averages, selection (c)'s two halves (episodes 0-9 and 10-29) and the episodes with the same return. Where
the two machines differ only in their CPU, the difference is what another CPU type does to one agent's
evaluation.

    python experiments/free_check.py --selected                    # only the re-evaluation
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

import paper_scale as ps
from _steps import Stopped, failed

from gpdp.checkpoint import atomic_write, atomic_write_json, machine, provenance, read_json
from gpdp.errors import GPDPError
from gpdp.interrupt import Interrupted

LOSSES = ("eps_loss", "q_loss", "v_loss", "q_mean", "v_mean")


def cpu_slug(m: dict) -> str:
    """A folder name for this machine's CPU: vendor family/model and matmul route, e.g. amd-25-17-avx-512."""
    ident = m.get("cpu_id") or m.get("cpu_model") or "cpu"
    nums = re.findall(r"(?:family|model) (\d+)", ident)
    vendor = "amd" if "AMD" in ident else "intel" if "Intel" in ident else re.sub(r"\W+", "-", ident.lower())
    route = re.sub(r"[^a-z0-9]+", "-", m.get("instruction_set", "").split(",")[0].lower()).strip("-")
    return "-".join([vendor, *nums, route]).strip("-")


def read_log(path: Path) -> dict[int, dict[str, float]]:
    if not path.exists():
        return {}
    with open(path, newline="") as f:
        return {int(r["step"]): {k: float(r[k]) for k in LOSSES if r.get(k)} for r in csv.DictReader(f)}


def loss_drift(run: Path, recipe: Path, upto: int) -> list[dict]:
    """Per step both logs have (up to `upto`): the largest relative difference over the logged losses and means,
    and whether every one is equal."""
    ours, theirs = read_log(run / "progress.csv"), read_log(recipe / "progress.csv")
    out = []
    for step in sorted(set(ours) & set(theirs)):
        if step > upto:
            break
        a, b = ours[step], theirs[step]
        keys = sorted(set(a) & set(b))
        rel = max((abs(a[k] - b[k]) / max(abs(b[k]), 1e-30) for k in keys), default=None)
        out.append({"step": step, "max_relative_difference": rel, "identical": all(a[k] == b[k] for k in keys)})
    return out


def check_task(label: str, run: Path, dataset: Path, out: Path, recipes: Path, episodes: int, command: str) -> dict:
    snap = run / "snapshots" / f"step-{ps.FREE_CHECK_UPDATES:07d}"
    if not (snap / "agent.json").exists():
        raise GPDPError(f"{run} has no {ps.FREE_CHECK_UPDATES:,}-update snapshot ({snap}): train it with "
                        "--snapshot-every 100000 until the snapshot is there")
    if not (recipes / label / ps.RUN / "agent.json").exists():
        raise GPDPError(f"no recipe run {recipes / label / ps.RUN} to check {label} against")
    task = {"label": label, "folder": out / label, "env": "Walker2d-v5"}
    with ps.stop_at_once():
        for policy in ps.POLICIES:
            ps.evaluate_point(task, snap.name, ps.FREE_CHECK_UPDATES, snap, policy, episodes,
                              log=lambda s: print(s, flush=True), dataset=dataset)
    points = ps.load_points(task["folder"])
    base = ps.baselines(recipes, label)
    check = ps.free_check(points, base, recipes, label)
    check["losses"] = loss_drift(run, recipes / label / ps.RUN, ps.FREE_CHECK_UPDATES)
    check["task"] = label
    check["command"] = command
    atomic_write_json(task["folder"] / "check.json", check)
    return check


def reevaluate_selected(sweep: Path, out: Path, episodes: int, command: str, only: list[str] | None = None) -> dict:
    """Every committed selected snapshot of the campaign evaluated here, beside its committed record; with `only`
    (LABEL:UPDATES each) just those."""
    tasks, _ = ps.read_sweep(sweep)
    rows = []
    first, rest = ps.selection_seeds(episodes)
    wanted = set(only or [])
    found = {f"{t['label']}:{int(snap.name[5:])}" for t in tasks for snap in (t["folder"] / ps.SELECTED).glob("step-*")}
    if wanted - found:
        raise GPDPError(f"--only {', '.join(sorted(wanted - found))}: no such selected snapshot in {sweep}; "
                        f"there are {', '.join(sorted(found)) or 'none'}")
    for t in tasks:
        for snap in sorted((t["folder"] / ps.SELECTED).glob("step-*")):
            updates = int(snap.name[5:])
            if wanted and f"{t['label']}:{updates}" not in wanted:
                continue
            here = {"label": t["label"], "folder": out / "selected" / t["label"], "env": t["env"]}
            with ps.stop_at_once():
                for policy in ps.POLICIES:
                    ps.evaluate_point(here, snap.name, updates, snap, policy, episodes,
                                      log=lambda s: print(s, flush=True))
            for policy, algo in ps.POLICIES.items():
                then_f, now_f = ps.record_path(t["folder"], snap.name, policy), ps.record_path(here["folder"],
                                                                                             snap.name, policy)
                if not then_f.exists():
                    continue
                then, now = ps.read_record(then_f, traces=False), ps.read_record(now_f, traces=False)
                if then.get("evaluated_on") != now.get("evaluated_on"):
                    raise GPDPError(f"{now_f} and {then_f} were evaluated on other agent files or settings")
                a, b = ps.side(then), ps.side(now)
                row = {"task": t["label"], "point": snap.name, "updates": updates, "algorithm": algo,
                       "then_machine": then["evaluated"]["machine"], "now_machine": now["evaluated"]["machine"]}
                for c in ("normal", "shifted"):
                    same = sum(x == y for x, y in zip(a[c]["returns"], b[c]["returns"], strict=True))
                    row[c] = {"then": a[c]["average"], "now": b[c]["average"], "identical_episodes": same,
                              "episodes": a[c]["episodes"]}
                row["shifted"]["first_10"] = {"then": ps.subset_mean(a["shifted"], first),
                                              "now": ps.subset_mean(b["shifted"], first)}
                row["shifted"]["other_20"] = {"then": ps.subset_mean(a["shifted"], rest),
                                              "now": ps.subset_mean(b["shifted"], rest)}
                row["walks_again"] = {"then": a["shifted"]["walks_again"], "now": b["shifted"]["walks_again"]}
                rows.append(row)
    doc = {"command": command, "rows": rows}
    atomic_write_json(out / "selected" / "comparison.json", doc)
    return doc


def selected_markdown(doc: dict | None) -> list[str]:
    rows = (doc or {}).get("rows")
    if not rows:
        return []
    then, now = ps._cpu(rows[0]["then_machine"]), ps._cpu(rows[0]["now_machine"])
    md = ["## The selected snapshots evaluated again on this CPU type", "",
          f"The same agent files, episodes and settings: first evaluated on {then}, now on {now} "
          "(records in `selected/`). Shifted 0-9 and 10-29: selection (c)'s halves. Written by", "",
          f"    {doc['command']}", "",
          "| task | snapshot | policy | normal then / now | shifted then / now | shifted 0-9 then / now | "
          "shifted 10-29 then / now | walks again then / now | identical episodes (normal, shifted) |",
          "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        n, s = r["normal"], r["shifted"]
        md.append(f"| {r['task']} | {r['updates']:,} | {r['algorithm']} | {n['then']:.1f} / {n['now']:.1f} | "
                  f"{s['then']:.1f} / {s['now']:.1f} | {s['first_10']['then']:.1f} / {s['first_10']['now']:.1f} | "
                  f"{s['other_20']['then']:.1f} / {s['other_20']['now']:.1f} | {r['walks_again']['then']} / "
                  f"{r['walks_again']['now']} | {n['identical_episodes']}/{n['episodes']}, "
                  f"{s['identical_episodes']}/{s['episodes']} |")
    return [*md, ""]


def markdown(checks: list[dict], prov: dict, selected: dict | None = None) -> str:
    m = prov["machine"]
    md = [f"# The free check on {m.get('cpu_model')} ({m.get('cpu_id') or 'CPU id not read'}, "
          f"{m.get('instruction_set')})", ""]
    if checks:
        md += ["A 2e6-update GPDP run's first 100k updates (recommended profile, training seed 0) against the "
               "recipe campaign's 100k run on the same task (experiments/free_check.py), and what another CPU type "
               f"does to one agent's evaluation. README written at commit {prov['git_commit'][:7]} on {ps._cpu(m)}. "
               "The runs checked were trained here as the script's docstring shows, in local folders that git does "
               "not keep; their snapshots' evaluations are the records in `TASK/curve/`.", ""]
    else:
        md += ["What another CPU type does to one agent's evaluation: the campaign's committed selected snapshots "
               "evaluated again here (experiments/free_check.py --selected). The free check itself, a 2e6-update "
               "run's first 100k updates against the recipe campaign's 100k run, was not made on this CPU type. "
               f"README written at commit {prov['git_commit'][:7]} on {ps._cpu(m)}.", ""]
    for c in checks:
        md += [f"## {c['task']}", "", "Written by", "", f"    {c.get('command', '?')}", ""]
        rec_m = (c.get("machines") or {}).get("recipe") or {}
        md += [f"- Recipe run: `{c['recipe_agent']}`, trained on {ps._cpu(rec_m)}; this run's snapshot: "
               f"`{c['snapshot']}`.",
               f"- Dataset identical: {c['dataset_hash']['identical']} (`{c['dataset_hash']['snapshot'][:8]}`, "
               f"recipe `{c['dataset_hash']['recipe'][:8]}`).",
               f"- Parameters identical: {c['params_hash']['identical']}; guidance arrays identical: "
               f"{c['guidance_arrays_sha256']['identical']}."]
        drift = c["losses"]
        first = next((d for d in drift if not d["identical"]), None)
        if drift:
            md.append(f"- Logged losses: identical at {sum(d['identical'] for d in drift)} of {len(drift)} steps; "
                      + ("" if first is None else
                         f"first different at {first['step']:,} updates; largest relative difference "
                         + ", ".join(f"{d['max_relative_difference']:.1e} at {d['step']:,}"
                                     for d in drift if d["step"] in (first["step"], 25_000, 50_000, 100_000)))
                      + ".")
        md += ["", "| policy | condition | this run | recipe run | difference | identical episodes |",
               "|---|---|---:|---:|---:|---:|"]
        for algo, e in c["evaluations"].items():
            for cond in ("normal", "shifted"):
                x = e[cond]
                md.append(f"| {algo} | {cond} | {x['snapshot']:.1f} | {x['recipe']:.1f} | {x['difference']:+.1f} | "
                          f"{x['identical_episodes']}/{x['episodes']} |")
            w = e["walks_again"]
            md.append(f"| {algo} | walks again | {w['snapshot']} | {w['recipe']} | | |")
        md.append("")
    md += selected_markdown(selected)
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", action="append", default=[], metavar="LABEL",
                   help="the recipe task (authors-sac0, ours-sac0); repeat with one --run and --dataset each")
    p.add_argument("--run", action="append", default=[], type=Path, help="the run folder (with snapshots/)")
    p.add_argument("--dataset", action="append", default=[], type=Path,
                   help="the dataset it was trained on (its guidance is fitted on it)")
    p.add_argument("--selected", action="store_true",
                   help="also evaluate the campaign's committed selected snapshots here, beside their records")
    p.add_argument("--only", action="append", metavar="LABEL:UPDATES",
                   help="with --selected, only this selected snapshot (e.g. authors-sac0:400000); repeatable")
    p.add_argument("--sweep", type=Path, default=ps.SWEEP, help="the campaign's sweep file (default: %(default)s)")
    p.add_argument("--recipes", type=Path, default=ps.RECIPES, help="the recipe campaign (default: %(default)s)")
    p.add_argument("--out", type=Path, help="where to write (default: results/walker2d-v5-paper-scale/free-check/CPU)")
    p.add_argument("--episodes", type=int, default=30, help="protocol episodes per condition (default: 30)")
    args = p.parse_args(argv)
    if not len(args.task) == len(args.run) == len(args.dataset):
        p.error("give one --run and one --dataset per --task")
    if args.only and not args.selected:
        p.error("--only picks among the selected snapshots: give --selected with it")
    if not args.task and not args.selected:
        p.error("give --task/--run/--dataset, --selected, or both")
    if args.episodes < 1:
        p.error("--episodes must be positive")
    out = args.out or ps.SWEEP.parent / "free-check" / cpu_slug(machine())
    command = "python experiments/free_check.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    try:
        checks = [check_task(t, r, d, out, args.recipes, args.episodes, command)
                  for t, r, d in zip(args.task, args.run, args.dataset, strict=True)]
        if not checks:  # the checks written before stay in the README
            checks = [read_json(f, "check") for f in sorted(out.glob("*/check.json"))]
        selected = reevaluate_selected(args.sweep, out, args.episodes, command, args.only) if args.selected else None
        if selected is None and (out / "selected" / "comparison.json").exists():
            selected = read_json(out / "selected" / "comparison.json", "comparison")
        with ps.whole(f"writing {out / 'README.md'}"):
            text = markdown(checks, provenance(), selected) + "\n"
            atomic_write(out / "README.md", lambda fh: fh.write(text), mode="w")
        print(f"free_check: wrote {out / 'README.md'}")
    except (Interrupted, Stopped, GPDPError) as exc:
        return failed("free_check", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
