"""Markdown table of `gpdp evaluate --out` records (one row per record), with the options that made each.

    python experiments/ablation_table.py results/walker2d-v5-hours/extra/*.json
"""

from __future__ import annotations

import sys
from pathlib import Path

from gpdp.records import read_record


def row(path: Path) -> str:
    rec = read_record(path)
    cfg = rec["config"]
    opts = [("guided" if cfg.get("guidance", True) and rec["policy"].startswith("gpdp:") else "unguided")
            if rec["policy"].split(":")[0] in ("gpdp", "diffusion") else ""]
    for key in ("guidance_mode", "sampler_variance", "selection"):
        if cfg.get(key):
            opts.append(f"{key.replace('_', ' ')} {cfg[key]}")
    c = rec["conditions"]
    cells = " | ".join(f"{c[k]['average']:.1f} / {c[k]['maximum']:.1f}" if k in c else "-"
                       for k in ("normal", "shifted"))
    return f"| `{path.name}` | {rec['policy'].split(':')[0]} | {', '.join(o for o in opts if o)} | {cells} |"


if __name__ == "__main__":
    if not sys.argv[1:] or any(a in ("-h", "--help") for a in sys.argv[1:]):
        print(__doc__)
        sys.exit(0 if sys.argv[1:] else 2)
    missing = [a for a in sys.argv[1:] if not Path(a).is_file()]
    if missing:
        print(f"ablation_table: error: no such record: {missing[0]}", file=sys.stderr)
        sys.exit(2)
    print("| record | policy | options | normal avg / max | shifted avg / max |")
    print("|---|---|---|---:|---:|")
    for p in sorted(Path(a) for a in sys.argv[1:]):
        print(row(p))
