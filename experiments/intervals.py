"""The intervals and improvement probabilities of committed multi-seed tables, recomputed from their episode
records with the statistics of `gpdp.report` (a Student t interval over training seeds; P(GPDP > X) over seeds
only where both sides have several runs, over episodes against a single run; GPDP against its own unguided
networks paired by seed). Nothing is evaluated again: every number comes from the folder's results.json, made
on the machine its table names.

    python experiments/intervals.py results/walker2d-v5-hours results/walker2d-v5-authors ...

writes FOLDER/intervals.md beside each table.md and prints it (the new interval beside the old one). Tables
written since the change (commit 8c8ef4a) carry these statistics themselves;

    python experiments/intervals.py --rewrite results/walker2d-v5-hours ...

also writes each folder's table.md, results.json and figures again from its records with these statistics
(nothing is evaluated; the machine, versions and commit in them stay those of the evaluations).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from gpdp.checkpoint import atomic_write_bytes, git_commit
from gpdp.records import read_record
from gpdp.report import aggregate, bootstrap_ci, poi_markdown

CONDITIONS = ("normal", "shifted")


def intervals_markdown(folder: Path) -> str:
    res = read_record(folder / "results.json")
    records = res["records"]
    machine = res.get("machine", {})
    lines = [f"# Intervals of {folder.as_posix()}/table.md, recomputed", "",
             f"From the episode records in results.json (evaluated at commit {res.get('git_commit', '?')[:7]} on "
             f"{machine.get('cpus', '?')} CPUs, {machine.get('cpu_model', machine.get('processor', '?'))}); "
             f"recomputed by `python experiments/intervals.py {folder.as_posix()}` at commit {git_commit()[:7]}.",
             "", "Cells: mean [95 % interval] (the table's old interval, a percentile bootstrap). Several training "
             "seeds: Student t over the seed averages, with the seeds' range; one run (SAC): percentile bootstrap "
             "over its evaluation episodes, as before.", "",
             "| algorithm | runs | normal | shifted | normal: range of the seeds | shifted: range of the seeds |",
             "|---|---:|---:|---:|---:|---:|"]
    for algo, recs in records.items():
        cells, ranges = [], []
        for c in CONDITIONS:
            agg = aggregate([r["conditions"][c] for r in recs])
            lo, hi = agg["ci95"]
            avgs = [r["conditions"][c]["average"] for r in recs]
            old = bootstrap_ci(avgs) if len(recs) >= 2 else (lo, hi)
            cells.append(f"{agg['average']:.1f} [{lo:.0f}, {hi:.0f}] ({old[0]:.0f}, {old[1]:.0f})")
            ranges.append(f"{min(avgs):.1f} - {max(avgs):.1f}" if len(recs) >= 2 else "-")
        lines.append(f"| {algo} | {len(recs)} | {cells[0]} | {cells[1]} | {ranges[0]} | {ranges[1]} |")
    lines += ["", "Probability of improvement:", "", poi_markdown(records), ""]
    return "\n".join(lines)


def rewrite_table(folder: Path) -> None:
    """table.md, results.json and figures written again from results.json's records with today's statistics
    (`gpdp.reproduce.write_report`): nothing is evaluated, and the machine, versions and commit stay those of
    the evaluations. The scale and notes lines are kept from the old table (they describe the runs)."""
    from dataclasses import fields

    from gpdp.reproduce import Preset, write_report

    res = read_record(folder / "results.json")
    if res.get("kind") != "gpdp-reproduce":
        raise SystemExit(f"intervals: error: {folder}/results.json is not a gpdp reproduce report")
    known = {f.name for f in fields(Preset)}
    preset = Preset(**{k: tuple(v) if isinstance(v, list) else v for k, v in res["preset"].items() if k in known})
    old = (folder / "table.md").read_text().splitlines() if (folder / "table.md").exists() else []
    scale = next((ln[len("Scale: "):].removesuffix(".") for ln in old if ln.startswith("Scale: ")), None)
    notes = [ln[len("Note: "):].removesuffix(".") for ln in old if ln.startswith("Note: ")]
    write_report(res["records"], folder, preset, res["env_id"], 0.0, profile=res.get("profile", "recommended"),
                 curves=res.get("curves") or None, notes=notes, scale=scale,
                 gif=any("gpdp-shifted.gif" in ln for ln in old), episode_seeds=res.get("episode_seeds", "protocol"),
                 evaluated=res)


def _same_but_commit(path: Path, md: str) -> bool:
    """Whether `path` already says `md`, but for the commit it was recomputed at: then it is left as it is."""
    try:
        old = path.read_text()
    except OSError:
        return False
    recomputed = re.compile(r"at commit [0-9a-f?]+\.")
    return recomputed.sub("", old) == recomputed.sub("", md)


def main(folders: list[str]) -> int:
    if not folders or any(f in ("-h", "--help") for f in folders):
        print(__doc__)
        return 0 if folders else 2
    rewrite = "--rewrite" in folders
    folders = [f for f in folders if f != "--rewrite"]
    missing = [f for f in folders if not (Path(f) / "results.json").is_file()]
    if missing or not folders:
        print(f"intervals: error: no results.json in {missing[0] if missing else 'no folder given'}",
              file=sys.stderr)
        return 2
    for f in folders:
        md = intervals_markdown(Path(f))
        if not _same_but_commit(Path(f) / "intervals.md", md):
            atomic_write_bytes(Path(f) / "intervals.md", md.encode())
        print(md)
        if rewrite:
            rewrite_table(Path(f))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
