"""What a clone of this repository downloads: no bulk in the tracked tree.

- No tracked file over 5 MB outside src/gpdp/assets/ (the shipped agents), but the resumable state of a run that
  has not finished (docs/sweeps.md: a stop commits it so that a fresh clone resumes exactly).
- No results JSON over 1 MB: a record keeps its per-step rewards in a traces file beside it (gpdp.records).
- No record in the older one-file form (per-step rewards inline): `experiments/compact_records.py` converts one.
- The tracked tree under TREE_BUDGET_MIB. Until they finish it holds the resumable state of both pairs of 2e6
  GPDP runs (results/walker2d-v5-paper-scale and its avx512/ pair, 7.8 MB per run) and the snapshots their model
  selections pick (2.4 MB each, up to 4 per pair): 218 MiB in all, 187 MiB without the runs' state.
Checked over the tracked files and the new files git does not ignore, so a file is refused before it is committed.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gpdp.records import has_traces_inline

REPO = Path(__file__).resolve().parents[1]
FILE_LIMIT = 5_000_000
JSON_LIMIT = 1_000_000
TREE_BUDGET_MIB = 228


def _files() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                             capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return sorted({f for f in out.decode().split("\0") if f and (REPO / f).is_file()})


def unfinished_run_state(path: Path) -> bool:
    """A run's state.msgpack while its loop.json is short of the steps its config.json asks for."""
    if path.name != "state.msgpack":
        return False
    try:
        step = json.loads((path.parent / "loop.json").read_text())["step"]
        steps = json.loads((path.parent / "config.json").read_text())["steps"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return int(step) < int(steps)


def oversized(files: list[str], sizes: dict[str, int]) -> list[str]:
    """The files that break a size rule, each with the rule it breaks."""
    bad = []
    for f in files:
        if f.endswith(".json") and sizes[f] > JSON_LIMIT:
            bad.append(f"{f}: {sizes[f] / 1e6:.1f} MB of JSON (limit 1 MB; a results record keeps its rewards "
                       "in a traces file: gpdp.records.write_record)")
        elif sizes[f] > FILE_LIMIT and not f.startswith("src/gpdp/assets/") and not unfinished_run_state(REPO / f):
            bad.append(f"{f}: {sizes[f] / 1e6:.1f} MB (limit 5 MB outside src/gpdp/assets/)")
    return bad


def tree_mib(files: list[str], sizes: dict[str, int]) -> float:
    return sum(sizes[f] for f in files) / 2**20


def test_no_file_over_its_limit_and_the_tree_within_budget():
    files = _files()
    sizes = {f: (REPO / f).stat().st_size for f in files}
    assert oversized(files, sizes) == []
    assert tree_mib(files, sizes) < TREE_BUDGET_MIB


def test_no_record_keeps_its_rewards_inline():
    inline = [f for f in _files() if f.endswith(".json") and has_traces_inline(REPO / f)]
    assert inline == [], f"records with per-step rewards inline (python experiments/compact_records.py PATH): {inline}"


def test_each_rule_fails_where_it_should(tmp_path, monkeypatch):
    """The rules on made-up files: a big JSON and a big file are named, an exempt or unfinished one is not."""
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    run = tmp_path / "results" / "x" / "runs" / "gpdp-seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"steps": 2_000_000}))
    (run / "loop.json").write_text(json.dumps({"step": 100_000}))
    (run / "state.msgpack").write_bytes(b"")
    sizes = {"results/x/results.json": 1_500_000, "results/x/fig.png": 6_000_000,
             "src/gpdp/assets/Walker2d-v5/gpdp/agent.msgpack": 9_000_000,
             "results/x/runs/gpdp-seed0/state.msgpack": 7_800_000, "results/old/results.json": 11_000_000}
    files = sorted(sizes)
    bad = oversized(files, sizes)
    assert [b.split(":")[0] for b in bad] == ["results/old/results.json", "results/x/fig.png", "results/x/results.json"]
    assert "traces file" in bad[2]
    (run / "loop.json").write_text(json.dumps({"step": 2_000_000}))  # finished: its state is bulk now
    assert "results/x/runs/gpdp-seed0/state.msgpack" in " ".join(oversized(files, sizes))
    assert tree_mib([*files, "big"], {**sizes, "big": 229 * 2**20}) > TREE_BUDGET_MIB
