"""The behaviour-recipe campaign's table: which SAC recipe makes a dataset on which GPDP recovers from the
actuator failure, and is it the recipe or the luck of one behaviour agent? Reads the report (results.json) that
`gpdp sweep results/walker2d-v5-recipes/sweep.toml` writes in each task's folder, one task per behaviour agent
labelled RECIPE-sacSEED, and writes beside the sweep file:

- table.md: one row per behaviour agent (SAC-D, GPDP, its unguided networks and D-QL under both conditions,
  GPDP's episodes that walk again after the failure, claim (1)), over all evaluated episodes and over the
  protocol's first 10; per recipe the mean over behaviour seeds with a 95 % percentile bootstrap interval over
  them, P(GPDP on the recipe > GPDP on `ours`) over behaviour-seed pairs, and the decision rule of the
  campaign's issue checked on those numbers; how much of GPDP's shifted variance lies between behaviour seeds
  and how much between training seeds (the 3-training-seed folders named by --reference);
- results.json (kind gpdp-recipes): every number of the table, per task its source report, commit and machine,
  and the per-episode returns (the step rewards stay in the task's own report);
- fig_recipes.png: GPDP's and SAC-D's shifted average per behaviour agent, and the recipe means with their
  intervals.

    python experiments/recipes_table.py                      # after the sweep; a task not evaluated is listed
    python experiments/recipes_table.py --sweep S --out DIR  # another campaign of RECIPE-sacSEED tasks

A task whose report waits for its D-QL run may have a control evaluation of its GPDP run
(`TASK/control/gpdp-shifted.json`, see control_gpdp): it is no row, but once every agent of a recipe and of
`ours` has GPDP's shifted average from a row or a control, the decision checks the interval half of the rule on
them, since the rows to come repeat those GPDP evaluations.

Trains and evaluates nothing: it only reads the reports.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tomllib
from pathlib import Path

import numpy as np
from _cli_args import named_path

from gpdp.checkpoint import atomic_write, atomic_write_json, git_commit
from gpdp.errors import GPDPError
from gpdp.records import read_record
from gpdp.report import bootstrap_ci, probability_of_improvement, recovery_split

REFERENCE_RECIPE = "ours"
COLUMNS = ("SAC-D", "GPDP", "Diffusion (no guidance)", "D-QL")
CLAIM_BASELINES = ("SAC-S", "SAC-D", "D-QL")  # claim (1): GPDP above every baseline's shifted average
CLAIM1_NEEDED = 2  # the rule: claim (1) on at least this many of a recipe's behaviour agents
FIRST = 10  # the protocol's evaluation: its first 10 episode seeds are the first 10 of a longer evaluation
TRAINING_SEED_REFERENCES = {
    "authors' SAC agent, protocol collection (GPDP 100k)": Path("results/walker2d-v5-authors-starts/results.json"),
    "authors' SAC agent, authors' collection (GPDP 100k)": Path("results/walker2d-v5-authors/results.json"),
    "our SAC agent, protocol collection (GPDP 300k)": Path("results/walker2d-v5-hours/results.json"),
}
LABEL = re.compile(r"(?P<recipe>.+)-sac(?P<seed>\d+)")


def campaign_tasks(sweep: Path) -> list[dict]:
    """The sweep's tasks in its order: label, recipe, behaviour seed and the folder its report is written to."""
    try:
        spec = tomllib.loads(sweep.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise GPDPError(f"cannot read the sweep file {sweep}: {exc}") from exc
    out = []
    for label in spec.get("tasks", []):
        m = LABEL.fullmatch(label)
        folder = spec.get("task", {}).get(label, {}).get("out")
        if m is None or folder is None:
            raise GPDPError(f"{sweep}: task {label!r} is not RECIPE-sacSEED with an `out` folder in [task.{label}]")
        out.append({"label": label, "recipe": m["recipe"], "seed": int(m["seed"]), "folder": Path(folder)})
    if not out:
        raise GPDPError(f"{sweep} names no tasks")
    return out


CONTROL = Path("control") / "gpdp-shifted.json"


def control_gpdp(folder: Path) -> dict | None:
    """GPDP's shifted numbers from a task's control evaluation, made before its table waits for another run (its
    D-QL): `gpdp evaluate --policy gpdp:TASK/runs/gpdp-seed0 --condition shifted --episodes 30 --out
    TASK/control/gpdp-shifted.json`, the same run, protocol and episode seeds as the table's own evaluation of it.
    None without one; a record of another policy or without the failure is an error, not a stand-in."""
    f = folder / CONTROL
    if not f.exists():
        return None
    try:
        rec = read_record(f)
        cond, policy = rec["conditions"]["shifted"], rec["policy"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GPDPError(f"cannot read the control evaluation {f}: {exc}") from exc
    kind, _, run = policy.partition(":")
    if rec.get("kind") != "gpdp-evaluation" or kind != "gpdp" or Path(run).parts[-3:] != (folder.name, "runs",
                                                                                            "gpdp-seed0"):
        raise GPDPError(f"{f} evaluates {policy!r}, not gpdp:{folder}/runs/gpdp-seed0")
    if "shift" not in cond or not cond.get("episodes"):
        raise GPDPError(f"{f} has no shifted episodes")
    split = recovery_split([{"conditions": {"shifted": cond}}])
    return {"average": float(np.mean([e["return"] for e in cond["episodes"]])), "recovered": split["recovered"],
            "episodes": split["episodes"], "source": str(f)}


def first_episodes(cond: dict, n: int | None) -> list[float]:
    eps = cond["episodes"] if n is None else cond["episodes"][:n]
    return [float(e["return"]) for e in eps]


def _first_record(record: dict, n: int) -> dict:
    """The record with each condition cut to its first n episodes."""
    return {**record, "conditions": {c: {**v, "episodes": v["episodes"][:n]} for c, v in record["conditions"].items()}}


def _cell(returns: list[float]) -> dict:
    x = np.asarray(returns, np.float64)
    return {"average": float(x.mean()), "episodes": int(x.size), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "ci95": bootstrap_ci(x), "ci_method": f"percentile bootstrap over {x.size} evaluation episodes"}


def task_summary(task: dict, res: dict, source: Path) -> dict:
    """One behaviour agent's row from its report: every algorithm's cells over all episodes and over the first
    10, GPDP's recovery count, claim (1), and the episode returns."""
    if res.get("kind") != "gpdp-reproduce":
        raise GPDPError(f"{source} is not a gpdp reproduce report")
    records = res.get("records", {})
    if "GPDP" not in records:
        raise GPDPError(f"{source} has no GPDP records")
    algos = {}
    for algo, recs in records.items():
        if len(recs) != 1:
            raise GPDPError(f"{source}: {algo} has {len(recs)} training runs; this table compares one run "
                            "(training seed 0) per behaviour agent")
        conds = recs[0]["conditions"]
        if set(conds) != {"normal", "shifted"}:
            raise GPDPError(f"{source}: {algo} lacks an evaluation under both conditions")
        algos[algo] = {"training_seed": recs[0].get("training_seed"),
                       "all": {c: _cell(first_episodes(conds[c], None)) for c in conds},
                       "first": {c: _cell(first_episodes(conds[c], FIRST)) for c in conds},
                       "returns": {c: first_episodes(conds[c], None) for c in conds}}
    row = {"label": task["label"], "recipe": task["recipe"], "behaviour_seed": task["seed"], "source": str(source),
           "git_commit": res.get("git_commit"), "created": res.get("created"), "machine": res.get("machine"),
           "versions": res.get("versions"), "profile": res.get("profile"), "episode_seeds": res.get("episode_seeds"),
           "scale": {k: res.get("preset", {}).get(k) for k in ("dataset_size", "gpdp_steps", "dql_steps", "episodes")},
           "algorithms": algos, "gpdp_recovery": recovery_split(records["GPDP"]),
           "gpdp_recovery_first": recovery_split([_first_record(records["GPDP"][0], FIRST)])}
    for part in ("all", "first"):
        base = {b: algos[b][part]["shifted"]["average"] for b in CLAIM_BASELINES if b in algos}
        best = max(base, key=base.get)
        g = algos["GPDP"][part]["shifted"]["average"]
        row[f"claim1_{part}"] = {"holds": g > base[best], "gpdp": g, "best_baseline": best,
                                 "best_baseline_average": base[best]}
    return row


def _difference_ci(x, y, num_resamples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap of mean(x) - mean(y), each side resampled on its own (different behaviour agents)."""
    rng = np.random.default_rng(seed)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    dx = x[rng.integers(0, x.size, (num_resamples, x.size))].mean(1)
    dy = y[rng.integers(0, y.size, (num_resamples, y.size))].mean(1)
    lo, hi = np.quantile(dx - dy, [0.025, 0.975])
    return float(lo), float(hi)


def recipe_summaries(rows: list[dict], planned: dict[str, int]) -> dict[str, dict]:
    """Per recipe over its evaluated behaviour agents: means with bootstrap intervals, claim (1)'s count, and
    GPDP's shifted average against the reference recipe's."""
    out = {}
    ref = [r["algorithms"]["GPDP"]["all"]["shifted"]["average"] for r in rows if r["recipe"] == REFERENCE_RECIPE]
    for recipe, n_planned in planned.items():
        mine = [r for r in rows if r["recipe"] == recipe]
        if not mine:
            out[recipe] = {"behaviour_seeds": [], "planned": n_planned}
            continue
        s = {"behaviour_seeds": [r["behaviour_seed"] for r in mine], "planned": n_planned, "cells": {}}
        for algo in COLUMNS:
            for c in ("normal", "shifted"):
                vals = [r["algorithms"][algo]["all"][c]["average"] for r in mine if algo in r["algorithms"]]
                if vals:
                    s["cells"][f"{algo}/{c}"] = {"values": vals, "mean": float(np.mean(vals)),
                                                 "ci95": bootstrap_ci(vals) if len(vals) > 1 else None}
        ups = [r["gpdp_recovery"]["recovered"] for r in mine]
        s["gpdp_recovered"] = {"values": ups, "episodes": [r["gpdp_recovery"]["episodes"] for r in mine],
                               "mean": float(np.mean(ups))}
        s["claim1"] = {"holds": int(sum(r["claim1_all"]["holds"] for r in mine)), "of": len(mine)}
        g = s["cells"]["GPDP/shifted"]["values"]
        if ref and recipe != REFERENCE_RECIPE:
            s["against_reference"] = {"p_above": probability_of_improvement(g, ref),
                                      "difference": float(np.mean(g) - np.mean(ref)),
                                      "difference_ci95": _difference_ci(g, ref) if len(g) > 1 or len(ref) > 1
                                      else None}
        out[recipe] = s
    return out


def decision(summaries: dict[str, dict], gpdp_all: dict[str, dict] | None = None) -> dict:
    """The campaign issue's rule: a recipe replaces the default if claim (1) holds on at least 2 of its 3
    behaviour agents and its GPDP shifted mean is above the reference recipe's with an interval (the recipe's
    bootstrap over behaviour seeds) that excludes the reference's mean. Undecided until every planned agent of
    the recipe and of the reference is evaluated, unless claim (1) already fails on more of the recipe's agents
    than the rule allows: a row's verdict is final (each task's report holds all of its planned runs), so the
    rest cannot change it.

    gpdp_all: per recipe, GPDP's shifted average of every agent that has one, from its row or, where the row waits
    for its D-QL run, from its control evaluation ({"values": [...], "controls": [labels], "planned": n}). Once the
    recipe and the reference have one for every planned agent, the interval half of the rule is settled too (the
    rows to come hold the same GPDP evaluations): a recipe that fails it is out."""
    gpdp_all = gpdp_all or {}
    ref = summaries.get(REFERENCE_RECIPE, {})
    ref_done = len(ref.get("behaviour_seeds", [])) == ref.get("planned", -1)
    verdicts = {}
    for recipe, s in summaries.items():
        if recipe == REFERENCE_RECIPE:
            continue
        c1 = s.get("claim1", {"holds": 0, "of": 0})  # no row yet: nothing fails
        fails = c1["of"] - c1["holds"]
        if fails > s["planned"] - CLAIM1_NEEDED:
            verdicts[recipe] = {"state": "does not qualify", "claim1": f"{c1['holds']} of {c1['of']}",
                                "claim1_ok": False, "early": True,
                                "why": f"claim (1) fails on {fails} of its {c1['of']} behaviour agents "
                                       f"evaluated, and the rule needs it on {CLAIM1_NEEDED} of {s['planned']}, "
                                       "whatever the rest give"}
            continue
        mine, theirs = gpdp_all.get(recipe), gpdp_all.get(REFERENCE_RECIPE)
        if (mine and theirs and len(mine["values"]) == mine["planned"] > 1 and len(theirs["values"]) ==
                theirs["planned"] and (len(s["behaviour_seeds"]) < s["planned"] or not ref_done)):
            m, ci = float(np.mean(mine["values"])), bootstrap_ci(mine["values"])
            ref_m = float(np.mean(theirs["values"]))
            if not (m > ref_m and ci[0] > ref_m):
                verdicts[recipe] = {"state": "does not qualify", "claim1": f"{c1['holds']} of {c1['of']}",
                                    "claim1_ok": None, "early": True, "gpdp_shifted": m, "ci95": ci,
                                    "reference_mean": ref_m, "above_reference_ok": False,
                                    "controls": mine["controls"] + theirs["controls"],
                                    "why": f"its GPDP shifted mean over all {mine['planned']} agents, {m:.0f} "
                                           f"[{ci[0]:.0f}, {ci[1]:.0f}], does not exclude `{REFERENCE_RECIPE}`'s "
                                           f"{ref_m:.0f}, with the control evaluations of "
                                           f"{', '.join(mine['controls'] + theirs['controls'])} standing in for "
                                           "their rows (their D-QL runs cannot change GPDP's numbers)"}
                continue
        if not ref_done or len(s["behaviour_seeds"]) < s["planned"]:
            verdicts[recipe] = {"state": "undecided", "why": f"{len(s['behaviour_seeds'])} of {s['planned']} "
                                f"behaviour agents evaluated ({REFERENCE_RECIPE}: {len(ref.get('behaviour_seeds', []))}"
                                f" of {ref.get('planned', 0)})"}
            continue
        cell, ref_mean = s["cells"]["GPDP/shifted"], ref["cells"]["GPDP/shifted"]["mean"]
        claim_ok = s["claim1"]["holds"] >= CLAIM1_NEEDED
        above = cell["mean"] > ref_mean and cell["ci95"] is not None and cell["ci95"][0] > ref_mean
        verdicts[recipe] = {"state": "qualifies" if claim_ok and above else "does not qualify",
                            "claim1": f"{s['claim1']['holds']} of {s['claim1']['of']}",
                            "gpdp_shifted": cell["mean"], "ci95": cell["ci95"], "reference_mean": ref_mean,
                            "claim1_ok": claim_ok, "above_reference_ok": above}
    winners = [r for r, v in verdicts.items() if v["state"] == "qualifies"]
    best = max(winners, key=lambda r: summaries[r]["cells"]["GPDP/shifted"]["mean"]) if winners else None
    if any(v["state"] == "undecided" for v in verdicts.values()):
        outcome = "undecided"
    else:
        outcome = (f"{best} replaces the default" if best
                   else f"no recipe qualifies: the default ({REFERENCE_RECIPE}) stays")
    return {"rule": decision.__doc__.split("Undecided")[0].strip().replace("\n    ", " "), "recipes": verdicts,
            "outcome": outcome, "winner": best}


def _variance_parts(groups: list[list[dict]]) -> dict | None:
    """groups: per dataset (or recipe) the GPDP shifted cells of its runs. The variance of run averages within a
    group, pooled over groups (weighted by degrees of freedom), and the part of it that episode noise alone
    explains (the within-run episode variance over the number of episodes), so that the rest lies between the
    seeds."""
    groups = [g for g in groups if len(g) >= 2]
    if not groups:
        return None
    df = np.array([len(g) - 1 for g in groups], np.float64)
    raw = np.array([np.var([c["average"] for c in g], ddof=1) for g in groups])
    noise = np.array([np.mean([c["std"] ** 2 / c["episodes"] for c in g]) for g in groups])
    pooled_raw, pooled_noise = float(np.sum(df * raw) / df.sum()), float(np.sum(df * noise) / df.sum())
    between = max(0.0, pooled_raw - pooled_noise)
    return {"groups": len(groups), "runs": int(sum(len(g) for g in groups)), "variance_of_averages": pooled_raw,
            "episode_noise": pooled_noise, "between_seeds": between, "between_seeds_sd": float(np.sqrt(between))}


def variance_split(rows: list[dict], references: dict[str, Path]) -> dict:
    """GPDP's shifted average: its spread between behaviour seeds (within each recipe, training seed 0) and
    between training seeds (on one dataset, from the --reference folders)."""
    by_recipe: dict[str, list[dict]] = {}
    for r in rows:
        by_recipe.setdefault(r["recipe"], []).append(r["algorithms"]["GPDP"]["all"]["shifted"])
    training, used = [], {}
    for name, path in references.items():
        if not path.exists():
            continue
        try:
            res = read_record(path)
            recs = res["records"]["GPDP"]
        except (OSError, ValueError, KeyError) as exc:
            raise GPDPError(f"cannot read GPDP's records from {path}: {exc}") from exc
        cells = [_cell(first_episodes(r["conditions"]["shifted"], None)) for r in recs]
        training.append(cells)
        used[name] = {"source": str(path), "training_seeds": [r.get("training_seed") for r in recs],
                      "averages": [c["average"] for c in cells], "episodes": cells[0]["episodes"],
                      "git_commit": res.get("git_commit"),
                      "policy_rows": recs[0]["conditions"]["shifted"].get("policy_rows")}
    return {"behaviour_seeds": _variance_parts(list(by_recipe.values())),
            "training_seeds": _variance_parts(training), "training_seed_sources": used}


def _fmt(cell: dict | None, with_ci: bool = False) -> str:
    if cell is None:
        return "-"
    text = f"{cell['average'] if 'average' in cell else cell['mean']:.0f}"
    if with_ci and cell.get("ci95"):
        text += " [{:.0f}, {:.0f}]".format(*cell["ci95"])
    return text


def markdown(tasks: list[dict], rows: list[dict], summaries: dict, verdict: dict, variance: dict) -> str:
    done = {r["label"] for r in rows}
    md = ["# Which SAC recipe makes a dataset that teaches GPDP to recover: the table", "",
          "Written by `python experiments/recipes_table.py` from the report of each task of "
          "[sweep.toml](sweep.toml) (one behaviour agent per task; GPDP, its unguided networks and D-QL at training "
          "seed 0; the protocol's evaluation with its actuator failure, every episode from its own start state). "
          "Cells are average returns.", ""]
    missing = [t["label"] for t in tasks if t["label"] not in done]
    if missing:
        md += [f"Not evaluated yet ({len(missing)} of {len(tasks)}): {', '.join(missing)}.", ""]
    if not rows:
        return "\n".join(md) + "\n"
    n_eps = sorted({r["algorithms"]["GPDP"]["all"]["shifted"]["episodes"] for r in rows})
    head = ("| recipe | behaviour seed | " + " | ".join(f"{a.replace('Diffusion (no guidance)', 'unguided')} "
                                                        "normal / shifted" for a in COLUMNS)
            + " | GPDP walks again after the failure | claim (1): GPDP vs best baseline, shifted |")
    for part, title in (("all", f"All {'/'.join(map(str, n_eps))} episodes per condition"),
                        ("first", f"The protocol's first {FIRST} episodes (the 10-episode protocol's numbers)")):
        md += [f"## {title}", "", head, "|---|---:|" + "---:|" * len(COLUMNS) + "---:|---|"]
        for r in rows:
            cells = " | ".join(" / ".join(_fmt(r["algorithms"][a][part][c]) for c in ("normal", "shifted"))
                               if a in r["algorithms"] else "-" for a in COLUMNS)
            c1 = r[f"claim1_{part}"]
            rec = r["gpdp_recovery" if part == "all" else "gpdp_recovery_first"]
            ups = f"{rec['recovered']}/{rec['episodes']}"
            md.append(f"| {r['recipe']} | {r['behaviour_seed']} | {cells} | {ups} | "
                      f"{'holds' if c1['holds'] else 'fails'} ({c1['gpdp']:.0f} vs {c1['best_baseline']} "
                      f"{c1['best_baseline_average']:.0f}) |")
        md.append("")
    md += ["## Per recipe, over behaviour seeds", "",
           "Mean of the behaviour agents' averages [95 % percentile bootstrap over them; with 3 agents the "
           "resampled means take 10 values, so the interval is coarse and covers less than 95 %]. P(GPDP > "
           f"{REFERENCE_RECIPE}): the share of (agent of the recipe, agent of `{REFERENCE_RECIPE}`) pairs in which "
           "GPDP's shifted average is higher, ties one half; the difference's interval resamples each side on "
           "its own.", "",
           "| recipe | agents | " + " | ".join(f"{a.replace('Diffusion (no guidance)', 'unguided')} shifted"
                                             for a in COLUMNS)
           + f" | GPDP normal | GPDP walks again (mean of episodes) | claim (1) holds | P(GPDP > {REFERENCE_RECIPE}) "
             f"| GPDP shifted minus {REFERENCE_RECIPE} |",
           "|---|---:|" + "---:|" * len(COLUMNS) + "---:|---:|---:|---:|---:|"]
    for recipe, s in summaries.items():
        if not s["behaviour_seeds"]:
            md.append(f"| {recipe} | 0 of {s['planned']} |" + " - |" * (len(COLUMNS) + 5))
            continue
        cells = " | ".join(_fmt(s["cells"].get(f"{a}/shifted"), True) for a in COLUMNS)
        ref = s.get("against_reference")
        diff = "-" if ref is None else (f"{ref['difference']:+.0f}" + (" [{:+.0f}, {:+.0f}]".format(
            *ref["difference_ci95"]) if ref["difference_ci95"] else ""))
        md.append(f"| {recipe} | {len(s['behaviour_seeds'])} of {s['planned']} | {cells} | "
                  f"{_fmt(s['cells']['GPDP/normal'], True)} | {s['gpdp_recovered']['mean']:.1f} "
                  f"(of {s['gpdp_recovered']['episodes'][0]}) | {s['claim1']['holds']} of {s['claim1']['of']} | "
                  f"{'-' if ref is None else format(ref['p_above'], '.2f')} | {diff} |")
    md += ["", "## The decision", "", f"Rule: {verdict['rule']}", ""]
    for recipe, v in verdict["recipes"].items():
        if v["state"] == "undecided":
            md.append(f"- `{recipe}`: undecided, {v['why']}.")
        elif v.get("early"):
            md.append(f"- `{recipe}`: {v['state']}: {v['why']}.")
        else:
            md.append(f"- `{recipe}`: {v['state']}: claim (1) on {v['claim1']} agents "
                      f"({'enough' if v['claim1_ok'] else f'fewer than {CLAIM1_NEEDED}'}); "
                      f"GPDP shifted {v['gpdp_shifted']:.0f} "
                      f"[{v['ci95'][0]:.0f}, {v['ci95'][1]:.0f}] against the `{REFERENCE_RECIPE}` mean "
                      f"{v['reference_mean']:.0f} "
                      f"({'excluded' if v['above_reference_ok'] else 'not excluded'}).")
    md += ["", f"Outcome: **{verdict['outcome']}**.", "",
           "## Where GPDP's shifted spread comes from", "",
           "The variance of GPDP's shifted average between runs that differ only in the behaviour agent's seed "
           "(within each recipe, pooled over recipes) or only in GPDP's training seed (on one dataset, pooled over "
           "the datasets below), and the part of it that the episodes' own spread explains (the within-run "
           "episode variance over the number of episodes); the rest lies between the seeds.", "",
           "| seeds that differ | groups | runs | variance of run averages | of it, episode noise | between seeds "
           "(its sd) |", "|---|---:|---:|---:|---:|---:|"]
    for key, name in (("behaviour_seeds", "behaviour agent's"), ("training_seeds", "GPDP's training seed")):
        v = variance[key]
        md.append(f"| {name} | - | - | - | - | not enough runs |" if v is None else
                  f"| {name} | {v['groups']} | {v['runs']} | {v['variance_of_averages']:,.0f} | "
                  f"{v['episode_noise']:,.0f} | {v['between_seeds']:,.0f} ({v['between_seeds_sd']:.0f}) |")
    if variance["training_seed_sources"]:
        md += ["", "Training seeds from: " + "; ".join(
            f"{name}: `{u['source']}`, seeds {u['training_seeds']}, shifted averages "
            f"{', '.join(f'{a:.0f}' for a in u['averages'])} over {u['episodes']} episodes each (commit "
            f"{(u['git_commit'] or '?')[:7]}{'' if u['policy_rows'] else ', evaluated before the 16-row policy calls'})"
            for name, u in variance["training_seed_sources"].items()) + "."]
    machines = sorted({json.dumps(r["machine"], sort_keys=True) for r in rows})
    commits = sorted({(r["git_commit"] or "?")[:7] for r in rows})
    md += ["", f"Sources: each task's `results.json` (commits {', '.join(commits)}; machine {'; '.join(machines)}; "
               f"versions in results.json). Table written at commit {(git_commit() or '?')[:7]}."]
    return "\n".join(md) + "\n"


def plot(rows: list[dict], summaries: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recipes = [r for r, s in summaries.items() if s["behaviour_seeds"]]
    fig, ax = plt.subplots(figsize=(1.9 * len(recipes) + 2.5, 3.8))
    for algo, colour, dx in (("GPDP", "tab:red", -0.15), ("SAC-D", "tab:gray", 0.15)):
        for i, recipe in enumerate(recipes):
            mine = [r for r in rows if r["recipe"] == recipe and algo in r["algorithms"]]
            vals = [r["algorithms"][algo]["all"]["shifted"]["average"] for r in mine]
            ax.scatter(np.full(len(vals), i + dx), vals, color=colour, s=22, zorder=3,
                       label=f"{algo}, one behaviour agent" if i == 0 else None)
            for r, v in zip(mine, vals, strict=True):
                ax.annotate(str(r["behaviour_seed"]), (i + dx + 0.04, v), fontsize=7, va="center")
            cell = summaries[recipe]["cells"].get(f"{algo}/shifted")
            if cell:
                lo, hi = cell["ci95"] or (cell["mean"], cell["mean"])
                ax.errorbar(i + dx, cell["mean"], yerr=[[cell["mean"] - lo], [hi - cell["mean"]]], color=colour,
                            marker="_", markersize=18, capsize=4, lw=1.2, zorder=2,
                            label=f"{algo}, recipe mean [95 % bootstrap]" if i == 0 else None)
    ax.set_xticks(range(len(recipes)), recipes)
    ax.set_xlim(-0.6, len(recipes) - 0.4)
    ax.set_ylabel("average return under the actuator failure")
    ax.set_title("Walker2d-v5: GPDP and SAC-D per behaviour agent (labels: its seed)", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", type=Path, default=Path("results/walker2d-v5-recipes/sweep.toml"))
    p.add_argument("--out", type=Path, default=None, help="where table.md, results.json and the figure go "
                   "(default: the sweep file's folder)")
    p.add_argument("--reference", action="append", metavar="NAME=RESULTS_JSON", type=named_path("NAME=RESULTS_JSON"),
                   help="a report with several GPDP training seeds on one dataset, for the training-seed variance "
                        "(repeatable; default: the three such folders of this repository)")
    args = p.parse_args(argv)
    references = dict(TRAINING_SEED_REFERENCES)
    if args.reference:
        references = dict(args.reference)
    out = args.out or args.sweep.parent
    try:
        tasks = campaign_tasks(args.sweep)
        rows = []
        for t in tasks:
            f = t["folder"] / "results.json"
            if not f.exists():
                continue
            try:
                res = read_record(f)
            except (OSError, ValueError) as exc:
                raise GPDPError(f"cannot read {f}: {exc}") from exc
            rows.append(task_summary(t, res, f))
        planned: dict[str, int] = {}
        for t in tasks:
            planned[t["recipe"]] = planned.get(t["recipe"], 0) + 1
        summaries = recipe_summaries(rows, planned)
        have = {r["label"]: r for r in rows}
        controls = {t["label"]: c for t in tasks if t["label"] not in have
                    and (c := control_gpdp(t["folder"])) is not None}
        gpdp_all = {}
        for t in tasks:
            g = gpdp_all.setdefault(t["recipe"], {"values": [], "controls": [], "planned": planned[t["recipe"]]})
            if t["label"] in have:
                g["values"].append(have[t["label"]]["algorithms"]["GPDP"]["all"]["shifted"]["average"])
            elif t["label"] in controls:
                g["values"].append(controls[t["label"]]["average"])
                g["controls"].append(t["label"])
        verdict = decision(summaries, gpdp_all)
        variance = variance_split(rows, references)
    except GPDPError as exc:
        print(f"recipes_table: error: {exc}", file=sys.stderr)
        return 2
    text = markdown(tasks, rows, summaries, verdict, variance)
    record = {"kind": "gpdp-recipes", "sweep": str(args.sweep), "git_commit": git_commit(),
              "reference_recipe": REFERENCE_RECIPE, "claim1_baselines": list(CLAIM_BASELINES), "first": FIRST,
              "tasks": rows, "missing": [t["label"] for t in tasks if t["label"] not in {r["label"] for r in rows}],
              "controls": controls, "recipes": summaries, "decision": verdict, "variance": variance}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "table.md", lambda fh: fh.write(text), mode="w")
    atomic_write_json(out / "results.json", record)
    if rows:
        plot(rows, summaries, out / "fig_recipes.png")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
