"""The sampler ablation over training seeds: each row's average return per seed, their mean, and the row that the
recommended profile is chosen by (stated before the numbers were seen: the highest mean over seeds of
normal + shifted average return, among the rows measured on every seed).

    python experiments/ablation_seeds.py results/walker2d-v5-hours/ablation results/walker2d-v5-hours/ablation-seed1 \
        results/walker2d-v5-hours/ablation-seed2 > results/walker2d-v5-hours/ablation-seeds.md
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from sampler_ablation import CORE  # noqa: E402  (run from the repository root: experiments/ is on sys.path)

from gpdp.records import read_record


def main(dirs: list[Path]) -> None:
    rows = {}
    seeds = []
    for d in dirs:
        seed = None
        for name in CORE:
            f = d / (name.replace("/", "__") + ".json")
            if f.exists():
                rec = read_record(f)
                seed = rec["run"].rsplit("seed", 1)[-1]
                c = rec["conditions"]
                rows.setdefault(name, {})[seed] = (c["normal"]["average"], c["shifted"]["average"])
        seeds.append(seed)
    print(f"Training seeds {', '.join(str(s) for s in seeds)} (10 protocol episodes each, run seed 0). "
          "Cells: normal / shifted average return; the row marked * maximises the mean of normal + shifted over "
          "the seeds.\n")
    print("| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | mean normal | mean shifted |")
    print("|---|" + "---:|" * (len(seeds) + 2))
    complete = {n: r for n, r in rows.items() if len(r) == len(seeds)}
    score = {n: np.mean([a + b for a, b in r.values()]) for n, r in complete.items()}
    best = max(score, key=score.get) if score else None
    for name in CORE:
        r = rows.get(name, {})
        cells = " | ".join(f"{r[s][0]:.0f} / {r[s][1]:.0f}" if s in r else "-" for s in seeds)
        mn = np.mean([v[0] for v in r.values()]) if r else float("nan")
        ms = np.mean([v[1] for v in r.values()]) if r else float("nan")
        mark = " *" if name == best else ""
        print(f"| {name}{mark} | {cells} | {mn:.0f} | {ms:.0f} |")


if __name__ == "__main__":
    args = sys.argv[1:]
    if not args or any(a in ("-h", "--help") for a in args):
        print(__doc__)
        sys.exit(0 if args else 2)
    missing = [a for a in args if not Path(a).is_dir()]
    if missing:
        print(f"ablation_seeds: error: not a folder of ablation records: {missing[0]}", file=sys.stderr)
        sys.exit(2)
    main([Path(a) for a in args])
