"""Table 1 of the authors' pipeline (results/walker2d-v5-authors), evaluated four ways, and one table beside the
paper and our own protocol.

The agents are those `gpdp sweep results/walker2d-v5-authors/sweep.toml` trains on the one-start-state dataset of
the authors' SAC: GPDP under the `authors` profile (runs/gpdp-authors-seedN) and under the `recommended` one
(runs/gpdp-seedN), and D-QL (runs/dql-seedN). Nothing is trained here; every column is one
`gpdp.reproduce.reproduce(..., evaluate_only=True)` call on a folder whose runs/ links those agents:

    authors-profile/             profile authors, episode seeds authors: the authors' pipeline as their code runs
                                 it (beta_i sampler for GPDP and D-QL, their GP, every test from seed 2203)
    authors-profile-ten-starts/  the same agents and settings, the protocol's ten start states
    one-start/                   the recommended GPDP and D-QL, episode seeds authors
    .  (the task folder)         the recommended GPDP and D-QL, the protocol: the sweep's own table

Every column also has "D-QL (selected on test)": per training seed, the D-QL snapshot (every 25k updates) with
the best normal average on that column's own test episodes, as the authors' code selects its D-QL; it is
labelled and takes no part in the claims. Finished seeds are evaluated once and cached (evals/), so the script
can run while the sweep trains and again when it ends. Then claims.md: the paper | the four columns | our
protocol (results/walker2d-v5-hours, our SAC and dataset), with each column's verdicts.

    python experiments/authors_claims.py                 # from the repository root
    python experiments/authors_claims.py --table-only    # only claims.md, from the columns' results.json
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

ROOT = Path("results/walker2d-v5-authors")
OURS = Path("results/walker2d-v5-hours")
BEHAVIOUR = "src/gpdp/assets/Walker2d-v5/sac-authors"
# folder: (profile, episode seeds, GPDP run stem, heading)
COLUMNS = {
    "authors-profile": ("authors", "authors", "gpdp-authors",
                        "authors' pipeline: authors profile, one start state (seed 2203)"),
    "authors-profile-ten-starts": ("authors", "protocol", "gpdp-authors",
                                   "the same agents, ten start states (protocol)"),
    "one-start": ("recommended", "authors", "gpdp", "recommended GPDP, one start state"),
    ".": ("recommended", "protocol", "gpdp", "recommended GPDP, ten start states (the sweep's table)"),
}
ROWS = ("SAC-S", "SAC-D", "GPDP", "Diffusion (no guidance)", "D-QL", "D-QL (selected on test)")
RUN_FILES = ("agent.json", "agent.msgpack", "config.json", "guidance.npz", "history.json", "progress.csv")


def link(target: Path, name: Path) -> None:
    """A relative symlink `name` -> `target` (replaced if it points elsewhere)."""
    rel = os.path.relpath(target, name.parent)
    if name.is_symlink() and os.readlink(name) == rel:
        return
    if name.is_symlink():
        name.unlink()
    os.symlink(rel, name)


def prepare(folder: Path, gpdp_stem: str, seeds: tuple[int, ...]) -> None:
    """runs/gpdp-seedN: links to the files of runs/<gpdp_stem>-seedN (not its snapshots: the GPDP curves are the
    sweep table's); runs/dql-seedN: a link to the whole run, snapshots included, for the selection on test."""
    runs = folder / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    link(ROOT / "dataset.npz", folder / "dataset.npz")
    for s in seeds:
        src = ROOT / "runs" / f"{gpdp_stem}-seed{s}"
        if (src / "agent.json").exists():
            dst = runs / f"gpdp-seed{s}"
            dst.mkdir(exist_ok=True)
            for f in RUN_FILES:
                if (src / f).exists():
                    link(src / f, dst / f)
        q = ROOT / "runs" / f"dql-seed{s}"
        if (q / "agent.json").exists():
            link(q, runs / q.name)


def evaluate_columns(seeds: tuple[int, ...], only: tuple[str, ...]) -> None:
    from gpdp.reproduce import reproduce
    from gpdp.sweep import load_sweep, table_preset

    sweep = load_sweep(ROOT / "sweep.toml")
    preset = table_preset(sweep, sweep.tasks[0])
    for name, (profile, episode_seeds, stem, _) in COLUMNS.items():
        if only and name not in only:
            continue
        folder = ROOT / name
        if name != ".":
            prepare(folder, stem, seeds)
        print(f"== {folder}: profile {profile}, episode seeds {episode_seeds}", flush=True)
        reproduce(preset, folder, env_id="Walker2d-v5", behaviour=BEHAVIOUR, progress=False, profile=profile,
                  evaluate_only=True, curves=True, dql_select_on_test=True, episode_seeds=episode_seeds)


def cell(result: dict, algo: str, cond: str) -> str:
    """Mean over training seeds [95 % interval], recomputed from the column's episode records with
    gpdp.report.aggregate (Student t over seeds; one run, marked *: percentile bootstrap over its episodes)."""
    from gpdp.report import aggregate

    recs = result["records"].get(algo)
    if not recs:
        return "-"
    rec = aggregate([r["conditions"][cond] for r in recs])
    lo, hi = rec["ci95"]
    return f"{rec['average']:.1f} [{lo:.0f}, {hi:.0f}]" + ("*" if rec["runs"] == 1 else "")


def seeds_of(result: dict, algo: str) -> str:
    return ",".join(str(r["training_seed"]) for r in result["records"].get(algo, []))


def write_claims_table() -> Path:
    from gpdp.checkpoint import atomic_write_bytes, provenance
    from gpdp.records import read_record
    from gpdp.report import PAPER_TABLE1, claims

    columns = [("paper (Table 1)", None)]
    for name, (*_, heading) in COLUMNS.items():
        f = ROOT / name / "results.json"
        if f.exists():
            columns.append((heading, read_record(f)))
    ours = OURS / "results.json"
    columns.append(("our protocol: our SAC and dataset, recommended, 300k/150k updates",
                    read_record(ours)))
    md = ["# Claim (1) with the authors' pipeline: every column", "",
          "`python experiments/authors_claims.py` (the columns' own tables: `*/table.md`, every episode in "
          "`*/results.json`). Cells: average return over training seeds [95 % Student t interval over the "
          "training-seed averages]; * marks one run (SAC: one behaviour agent), whose interval is a percentile "
          "bootstrap over its evaluation episodes. Recomputed from the episode records. The paper's cells are "
          "its Table 1 (one agent each).",
          ""]
    for cond, label in (("normal", "Normal"), ("shifted", "Actuator failure (shifted)")):
        md += [f"## {label}", "", "| agent | " + " | ".join(h for h, _ in columns) + " |",
               "|---|" + "---:|" * len(columns)]
        for algo in ROWS:
            cells = []
            for _, res in columns:
                if res is None:
                    p = PAPER_TABLE1.get(algo)
                    cells.append(f"{p[cond][0]:.1f}" if p else "-")
                else:
                    cells.append(cell(res, algo, cond))
            md.append(f"| {algo} | " + " | ".join(cells) + " |")
        md.append("")
    md += ["## In short", "", "| | " + " | ".join(h for h, _ in columns) + " |", "|---|" + "---:|" * len(columns)]
    short = {"GPDP, shifted": [], "best baseline, shifted": [], "Diffusion (no guidance), shifted": [],
             "claims (1) / (2) / (3)": [], "training seeds GPDP / D-QL": []}
    for _, res in columns:
        if res is None:
            p = PAPER_TABLE1
            best = max(("SAC-S", "SAC-D", "D-QL"), key=lambda b: p[b]["shifted"][0])
            short["GPDP, shifted"].append(f"{p['GPDP']['shifted'][0]:.1f}")
            short["best baseline, shifted"].append(f"{p[best]['shifted'][0]:.1f} ({best})")
            short["Diffusion (no guidance), shifted"].append("-")
            paper_agg = {a: {c: {"average": v[c][0]} for c in ("normal", "shifted")} for a, v in p.items()}
            short["claims (1) / (2) / (3)"].append(" / ".join("holds" if c["holds"] else "fails"
                                                              for c in claims(paper_agg)))
            short["training seeds GPDP / D-QL"].append("1 / 1")
            continue
        agg = res["aggregate"]
        base = [b for b in ("SAC-S", "SAC-D", "D-QL") if b in agg]
        best = max(base, key=lambda b: agg[b]["shifted"]["average"])
        short["GPDP, shifted"].append(f"{agg['GPDP']['shifted']['average']:.1f}")
        short["best baseline, shifted"].append(f"{agg[best]['shifted']['average']:.1f} ({best})")
        short["Diffusion (no guidance), shifted"].append(cell(res, "Diffusion (no guidance)", "shifted").split(" [")[0])
        short["claims (1) / (2) / (3)"].append(" / ".join("holds" if c["holds"] else "fails" for c in res["claims"]))
        short["training seeds GPDP / D-QL"].append(
            f"{len(res['records'].get('GPDP', []))} / {len(res['records'].get('D-QL', []))}")
    md += [f"| {k} | " + " | ".join(v) + " |" for k, v in short.items()] + [""]
    md += ["## The claims in each column", ""]
    for heading, res in columns[1:]:
        md.append(f"- **{heading}** (profile `{res['profile']}`, episode seeds `{res.get('episode_seeds', 'protocol')}`"
                  f"; GPDP seeds {seeds_of(res, 'GPDP')}, D-QL seeds {seeds_of(res, 'D-QL')}; commit "
                  f"{res['git_commit'][:7]}):")
        for c in res["claims"]:
            md.append(f"  - {'HOLDS' if c['holds'] else 'DOES NOT HOLD'}: {c['claim']} ({c['detail']})")
    prov = provenance()
    md += ["", f"Table written at commit {prov['git_commit'][:7]} on {prov['machine']['cpus']} CPUs "
           f"({prov['machine'].get('cpu_model') or prov['machine']['processor']}); the columns' evaluations name "
           "their own commits above.", ""]
    out = ROOT / "claims.md"
    atomic_write_bytes(out, "\n".join(md).encode())
    print("\n".join(md))
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--only", default="", help="evaluate only these columns (folder names, comma-separated)")
    p.add_argument("--table-only", action="store_true", help="write claims.md from the columns' results.json")
    a = p.parse_args()
    if not a.table_only:
        evaluate_columns(tuple(int(s) for s in a.seeds.split(",")), tuple(filter(None, a.only.split(","))))
    print(f"wrote {write_claims_table()}")


if __name__ == "__main__":
    main()
