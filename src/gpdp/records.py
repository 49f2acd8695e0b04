"""Results records on disk: summaries and per-episode scalars in JSON, per-step rewards in a binary file beside it.

A results record (what `gpdp reproduce`, `gpdp evaluate --out`, `gpdp sweep` and the experiments write) holds,
per algorithm and condition, every evaluation episode: its reset seed, return, length and per-step rewards. As
indented JSON the rewards cost about 20 bytes a number, 10 MB for five algorithms x two conditions x 30 episodes,
and every rewrite of a committed record adds that again to the repository's history. So a record is written as
two files:

- `X.json`: the record without the per-step rewards. Each episode keeps `seed`, `return` and `length`; each
  episode of a condition evaluated under a failure (`shift`) also keeps `phases`, its return before, during and
  after the failure window summed in float64 from the rewards as they were evaluated, and `walks_again`
  (`gpdp.report.recovery_split`'s rule), so the recovery tables need no traces. The top level names the traces
  file and its sha256 (`traces`), and each condition the array that holds its rewards (`trace`).
- `X.rewards.<first 12 hex digits of its sha256>.npz`: one float32 array per condition, its episodes' rewards one
  after another (the episodes' `length`s split it). Its bytes depend only on the rewards (fixed zip time stamps).

`write_record` writes the traces first, then the JSON, then removes the traces the JSON named before: an
interruption at any point leaves a readable pair. `read_record` reads this form and the older one-file form
(rewards inline), and puts the rewards back into the episodes unless asked not to.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from gpdp.checkpoint import _json_default, atomic_write_bytes, atomic_write_json, read_json
from gpdp.errors import GPDPError

TRACES_DTYPE = "float32"
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed, so that the same rewards give the same bytes


def _conditions(node: Any, path: tuple = ()) -> Iterator[tuple[tuple, dict]]:
    """Every condition record in `node` (a dict with a list of `episodes`, each a dict), with its place."""
    if isinstance(node, dict):
        eps = node.get("episodes")
        if isinstance(eps, list) and eps and all(isinstance(e, dict) for e in eps) and (
                "rewards" in eps[0] or "trace" in node):
            yield path, node
            return
        for k, v in node.items():
            yield from _conditions(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _conditions(v, (*path, i))


def window(condition: dict) -> tuple[int, int] | None:
    """The failure window [first step, end) a condition record was evaluated under, or None (no failure)."""
    s = condition.get("shift")
    if not isinstance(s, dict) or "first_step" not in s or "num_steps" not in s:
        return None
    return int(s["first_step"]), int(s["first_step"]) + int(s["num_steps"])


def phase_sums(rewards, a: int, b: int) -> dict[str, Any]:
    """One episode's return before, during and after the failure window [a, b), in float64, and whether it walks
    again: at least half its pre-failure reward rate after the window, over its own remaining steps."""
    r = np.asarray(rewards, np.float64)
    pre, during, post = float(np.sum(r[:a])), float(np.sum(r[a:b])), float(np.sum(r[b:]))
    again = bool(len(r) > b and post / max(1, len(r) - b) >= 0.5 * pre / a)
    return {"window": [a, b], "before": pre, "during": during, "after": post, "walks_again": again}


def compact(record: dict) -> tuple[dict, dict[str, np.ndarray]]:
    """The record without per-step rewards (phase sums added where a condition has a failure window) and the
    float32 traces, one array per condition. The record given is not changed."""
    out = copy.deepcopy(record)
    arrays: dict[str, np.ndarray] = {}
    for path, cond in _conditions(out):
        if "trace" in cond:  # already compact
            continue
        w = window(cond)
        parts = []
        for i, ep in enumerate(cond["episodes"]):
            r = ep.pop("rewards", None)
            if r is None:
                raise GPDPError(f"episode {i} of {'/'.join(map(str, path))} has no rewards while the others do")
            if "length" in ep and int(ep["length"]) != len(r):
                raise GPDPError(f"episode {i} of {'/'.join(map(str, path))}: length {ep['length']} but "
                                f"{len(r)} rewards")
            ep["length"] = len(r)
            # a record read back keeps the sums made from its rewards as evaluated, not from their float32 copy
            if w is not None and (ep.get("phases") or {}).get("window") != list(w):
                ep["phases"] = phase_sums(r, *w)
            parts.append(np.asarray(r, np.float32))
        name = f"t{len(arrays)}"
        arrays[name] = np.concatenate(parts) if parts else np.zeros(0, np.float32)
        cond["trace"] = name
    return out, arrays


def traces_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An .npz archive of `arrays` (compressed) whose bytes depend only on the arrays."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, a in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(a, np.float32), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, member.getvalue(), compresslevel=9)
    return buf.getvalue()


def _old_traces(path: Path) -> list[Path]:
    return sorted(path.parent.glob(f"{path.stem}.rewards.*.npz"))


def write_record(path: str | os.PathLike, record: dict) -> Path:
    """Write `record` as `path` (JSON without per-step rewards) and its traces file beside it; see the module."""
    path = Path(path)
    doc, arrays = compact(json.loads(json.dumps(record, default=_json_default)))
    doc.pop("traces", None)
    keep = None
    if arrays:
        data = traces_bytes(arrays)
        sha = hashlib.sha256(data).hexdigest()
        keep = path.parent / f"{path.stem}.rewards.{sha[:12]}.npz"
        if not (keep.exists() and hashlib.sha256(keep.read_bytes()).hexdigest() == sha):
            atomic_write_bytes(keep, data)
        doc = {**doc, "traces": {"file": keep.name, "sha256": sha, "dtype": TRACES_DTYPE,
                                 "about": "per-step rewards, one array per condition (`trace`), episodes one "
                                          "after another; gpdp.records.read_record puts them back"}}
    atomic_write_json(path, doc)
    for old in _old_traces(path):
        if old != keep:
            try:
                old.unlink()
            except OSError:
                pass
    return path


def load_traces(path: Path, doc: dict) -> dict[str, np.ndarray]:
    """The traces named by the compact record `doc` read from `path`, checked against their sha256."""
    t = doc["traces"]
    f = path.parent / t["file"]
    try:
        data = f.read_bytes()
    except FileNotFoundError:
        raise GPDPError(f"{path} names its reward traces {t['file']}, which is not beside it") from None
    if hashlib.sha256(data).hexdigest() != t["sha256"]:
        raise GPDPError(f"{f} does not match the sha256 {path} records for it (changed or truncated)")
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def read_record(path: str | os.PathLike, traces: bool = True) -> dict:
    """A results record as written by `write_record` or in the older one-file form. With `traces`, every episode
    has its `rewards` (float32 values of a compact record, as python floats); without, a compact record's
    episodes keep only their scalars and phase sums (an old-form record is returned as it is)."""
    path = Path(path)
    doc = read_json(path, "results record")
    if "traces" not in doc:
        return doc
    arrays = load_traces(path, doc) if traces else None
    for where, cond in _conditions(doc):
        name = cond.pop("trace", None)
        if arrays is None or name is None:
            continue
        if name not in arrays:
            raise GPDPError(f"{path}: the traces file has no array {name!r} for {'/'.join(map(str, where))}")
        a, start = arrays[name], 0
        for ep in cond["episodes"]:
            n = int(ep["length"])
            ep["rewards"] = a[start:start + n].astype(np.float64).tolist()
            start += n
        if start != len(a):
            raise GPDPError(f"{path}: {'/'.join(map(str, where))} has {len(a)} rewards, its episodes' lengths "
                            f"add up to {start}")
    if arrays is not None:
        doc.pop("traces")
    return doc


def same_record(path: str | os.PathLike, record: dict, keys: tuple[str, ...]) -> bool:
    """Whether the record at `path` (either form) holds the same `keys` as `record` once both are compacted: the
    scalars equal, the rewards equal at float32. False when `path` cannot be read."""
    path = Path(path)
    try:
        old = read_json(path, "results record")
        old_arrays = load_traces(path, old) if "traces" in old else None
    except GPDPError:
        return False
    old_doc, arrays = compact(old) if old_arrays is None else (old, old_arrays)
    new_doc, new_arrays = compact(json.loads(json.dumps({k: record.get(k) for k in keys}, default=_json_default)))
    if any(old_doc.get(k) != new_doc.get(k) for k in keys):
        return False
    return arrays.keys() == new_arrays.keys() and all(np.array_equal(arrays[k], new_arrays[k]) for k in arrays)


def has_traces_inline(path: str | os.PathLike) -> bool:
    """Whether the JSON file at `path` is a results record in the older form, with per-step rewards inline."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return False
    return "traces" not in doc and any(True for _ in _conditions(doc))
