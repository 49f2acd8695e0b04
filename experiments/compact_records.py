"""Convert results records from the one-file form (per-step rewards inline in the JSON) to the compact form of
`gpdp.records`: the JSON keeps every scalar, the rewards go to a float32 traces file beside it. Nothing is
evaluated again. Each converted record is read back and checked against the old one before the next is
converted: every value but the rewards equal, the rewards equal at float32, each shifted episode's stored phase
sums equal to those of its old float64 rewards. A record that fails the check is restored and the script stops.

    python experiments/compact_records.py results/walker2d-v5-recipes results/tasks/hopper-v5/results.json
    python experiments/compact_records.py --dry-run results        # which files, and their sizes

A folder stands for every .json file under it that holds inline rewards.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from gpdp.checkpoint import atomic_write_bytes
from gpdp.errors import GPDPError
from gpdp.records import has_traces_inline, phase_sums, read_record, window, write_record


def old_records(paths: list[Path]) -> list[Path]:
    files = []
    for p in paths:
        if p.is_dir():
            files += [f for f in sorted(p.rglob("*.json")) if has_traces_inline(f)]
        elif p.is_file() and has_traces_inline(p):
            files.append(p)
        elif not p.exists():
            raise GPDPError(f"{p} does not exist")
    return files


def differences(old, new, where: str = "", shift: tuple[int, int] | None = None) -> list[str]:
    """Where the record read back (`new`) differs from the old one; empty when it holds everything."""
    if isinstance(old, dict):
        if not isinstance(new, dict):
            return [f"{where}: not a mapping"]
        out = []
        w = window(old) if "episodes" in old else shift
        extra = set(new) - set(old) - ({"phases"} if "rewards" in old else set())
        out += [f"{where}/{k}: new key" for k in extra]
        for k, v in old.items():
            if k not in new:
                out.append(f"{where}/{k}: missing")
            elif k == "rewards":
                if not np.array_equal(np.asarray(v, np.float32), np.asarray(new[k], np.float32)):
                    out.append(f"{where}/rewards: differ beyond float32")
                if w is not None and new.get("phases") != phase_sums(v, *w):
                    out.append(f"{where}/phases: not the old rewards' sums")
            else:
                out += differences(v, new[k], f"{where}/{k}", w)
        return out
    if isinstance(old, list):
        if not isinstance(new, list) or len(old) != len(new):
            return [f"{where}: list of another length"]
        pairs = enumerate(zip(old, new, strict=True))
        return [d for i, (a, b) in pairs for d in differences(a, b, f"{where}/{i}", shift)]
    return [] if old == new and type(old) is type(new) else [f"{where}: {old!r} != {new!r}"]


def convert(f: Path) -> tuple[int, int]:
    raw = f.read_bytes()
    old = json.loads(raw)
    write_record(f, old)
    bad = differences(old, read_record(f))
    if bad:
        for t in f.parent.glob(f"{f.stem}.rewards.*.npz"):
            t.unlink()
        atomic_write_bytes(f, raw)
        raise GPDPError(f"{f}: the converted record differs ({'; '.join(bad[:5])}); the old file is restored")
    traces = json.loads(f.read_text())["traces"]["file"]
    return len(raw), f.stat().st_size + (f.parent / traces).stat().st_size


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path, help="record files or folders to convert")
    p.add_argument("--dry-run", action="store_true", help="list the records that would be converted")
    args = p.parse_args(argv)
    try:
        files = old_records(args.paths)
        before = after = 0
        for f in files:
            if args.dry_run:
                print(f"{f.stat().st_size / 1e6:8.2f} MB  {f}")
                before += f.stat().st_size
                continue
            b, a = convert(f)
            before, after = before + b, after + a
            print(f"{f}: {b / 1e6:.2f} MB -> {a / 1e6:.2f} MB (JSON and traces)")
    except GPDPError as exc:
        print(f"compact_records: error: {exc}", file=sys.stderr)
        return 1
    print(f"{len(files)} record(s): {before / 1e6:.1f} MB" + ("" if args.dry_run else f" -> {after / 1e6:.1f} MB"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
