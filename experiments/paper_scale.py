"""GPDP at the paper's training length: its learning curve to 2,000,000 updates, the authors' model selection both
ways, and claim (1) at the final agent and at each selected snapshot (issue 46, items 2 and 3).

`gpdp sweep results/walker2d-v5-paper-scale/sweep.toml` trains GPDP (recommended profile, training seed 0) on two
of the recipe campaign's datasets and keeps a snapshot every 100k updates in `TASK/runs/gpdp-seed0/snapshots/`.
This script evaluates every snapshot there (and the final agent once it has the sweep file's updates) with the
protocol, both conditions, 30 episodes each, as `gpdp reproduce`'s learning curves do
(`gpdp.reproduce.evaluate_snapshot`): GPDP guided, its guidance first fitted into the snapshot as at the end of
training, and its unguided networks, both with the profile's sampling settings, so that each number is comparable
with the recipe campaign's table (results/walker2d-v5-recipes/TASK/table.md). Per snapshot and policy it writes a
compact record, `TASK/curve/step-N-{gpdp,diffusion}.json` (`final-*.json` for the final agent): per condition the
summary statistics and each episode's seed, return, length and, under the failure, its phase sums and
`walks_again` (gpdp.records), no per-step rewards. A record evaluated on the same agent files, episodes and
settings (`gpdp.reproduce.evaluation_key`) is kept, so a rerun evaluates only the new snapshots; SIGTERM / Ctrl-C
stops at once and leaves no half-written record or guidance.

Where the sweep file also trains D-QL on a task (`TASK/runs/dql-seed0`, issue 46 item 4: on a dataset where GPDP
is above both SAC agents, claim (1) waits for D-QL trained as long), its snapshots and final agent are evaluated
the same way, as D-QL acts with the profile's sampling settings (`TASK/curve/step-N-dql.json`), and claim (1) is
made again with D-QL at the same updates and with each selection applied to each algorithm's own curve.

From the records (the snapshots themselves are not needed) it writes beside the sweep file:

- `table.md` and `results.json`: per task and snapshot GPDP's and the unguided networks' normal and shifted
  averages [95 % percentile bootstrap interval over episodes] and the shifted episodes that walk again; the model
  selections (a) the final agent, (b) the snapshot with the best normal average, (c) the snapshot with the best
  shifted average on the protocol's first 10 episodes, reported on the other 20, beside its average on the same
  10 (the paper's practice); claim (1) against SAC-S, SAC-D and D-QL (100k) of the recipe campaign's record at
  the latest snapshot and at each selection; whether the unguided networks' shifted return falls with training
  and whether GPDP's holds; and the free check of the issue: the 100k snapshot against the recipe campaign's 100k
  agent (parameters, guidance, evaluations);
- `TASK/selected/step-N/`: the snapshots selections (b) and (c) pick, copied from the run's snapshots byte for
  byte as evaluated (tracked in git, unlike the snapshots; a copy no selection picks any more is removed);
- `fig_TASK.png`: normal and shifted return against updates (log x), GPDP and unguided, the recipe campaign's
  SAC-S, SAC-D and D-QL as flat lines, and the shifted episodes that walk again.

    python experiments/paper_scale.py                          # evaluate the new snapshots, then the table
    python experiments/paper_scale.py --tasks ours-sac0        # one task (the table lists only it)
    python experiments/paper_scale.py --summary-only           # the table from the records there are
    nice python experiments/paper_scale.py --follow 120        # beside the sweep: each snapshot as it appears
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import hashlib
import io
import shutil
import signal
import sys
import time
import tomllib
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from _steps import Stopped, failed

from gpdp.checkpoint import atomic_write, atomic_write_json, provenance, read_json
from gpdp.errors import GPDPError
from gpdp.evaluation import episode_seed
from gpdp.interrupt import HANDLED, GracefulStop, Interrupted
from gpdp.records import compact, read_record, write_record
from gpdp.report import CLAIM2_WITHIN, bootstrap_ci

SWEEP = Path("results/walker2d-v5-paper-scale/sweep.toml")
RECIPES = Path("results/walker2d-v5-recipes")
RUN = Path("runs") / "gpdp-seed0"
DQL_RUN = Path("runs") / "dql-seed0"  # where the sweep file trains D-QL on a task (issue 46, item 4)
CURVE = "curve"
PROFILE = "recommended"  # the sweep trains with it; its sampling settings are the recipe table's
EPISODE_SEEDS = "protocol"
POLICIES = {"gpdp": "GPDP", "diffusion": "Diffusion (no guidance)"}  # the GPDP run's two policies
NAMES = {**POLICIES, "dql": "D-QL"}  # every policy a record may hold: D-QL's own snapshots, where the sweep trains it
RUN_POLICIES = {"gpdp": (RUN, tuple(POLICIES)), "dql": (DQL_RUN, ("dql",))}  # each run's folder and policies
BASELINES = ("SAC-S", "SAC-D", "D-QL")
PHASES = ("before", "during", "after")  # a shifted episode's reward before, during and after the failure window
SAME = "D-QL (same updates)"  # D-QL's own snapshot at the same updates as GPDP's, where the sweep trains D-QL
SELECT = 10  # (c) selects on the protocol's first 10 episodes and reports the others
FREE_CHECK_UPDATES = 100_000  # the recipe campaign's GPDP was trained for this many updates
MIN_TREND = 3  # snapshots needed before the sentence on training length says anything
MIN_HALVES = 4  # snapshots (with both policies) needed before the curve's halves are compared
SELECTED = "selected"  # TASK/selected/step-N/: the snapshots selections (b) and (c) pick, tracked in git
KEPT_FILES = ("agent.json", "agent.msgpack", "guidance.npz")  # what `gpdp evaluate --policy gpdp:DIR` loads


# ---------------------------------------------------------------------------------------------------
# The sweep's tasks and the points to evaluate


def _steps_of(block: dict, algorithm: str) -> int | None:
    """A [[runs]] block's updates for one algorithm (an integer or a table per algorithm), None if it has none."""
    if algorithm not in block.get("algorithms", []) or "steps" not in block:
        return None
    st = block["steps"]
    st = st.get(algorithm) if isinstance(st, dict) else st
    return None if st is None else int(st)


def read_sweep(sweep: Path) -> tuple[list[dict], int]:
    """The sweep file's tasks in its order (label, folder, env, and `dql_steps`: the updates of the D-QL run the
    file trains on that task, None where it trains none) and the GPDP run's updates."""
    try:
        spec = tomllib.loads(Path(sweep).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise GPDPError(f"cannot read the sweep file {sweep}: {exc}") from exc
    tasks = []
    for label in spec.get("tasks", []):
        t = spec.get("task", {}).get(label, {})
        if "out" not in t:
            raise GPDPError(f"{sweep}: task {label!r} has no `out` folder in [task.{label}]")
        dql = [n for r in spec.get("runs", []) if label in r.get("tasks", spec["tasks"])
               and (n := _steps_of(r, "dql")) is not None]
        tasks.append({"label": label, "folder": Path(t["out"]), "env": t.get("env", "Walker2d-v5"),
                      "dql_steps": max(dql) if dql else None})
    steps = [n for r in spec.get("runs", []) if (n := _steps_of(r, "gpdp")) is not None]
    if not tasks or not steps:
        raise GPDPError(f"{sweep} names no tasks or no GPDP run with `steps`")
    return tasks, max(steps)


def choose_tasks(tasks: list[dict], wanted: list[str] | None, sweep: Path) -> list[dict]:
    if wanted:
        unknown = [t for t in wanted if t not in {x["label"] for x in tasks}]
        if unknown:
            raise GPDPError(f"{sweep} has no task {', '.join(unknown)} (it has {', '.join(t['label'] for t in tasks)})")
        tasks = [t for t in tasks if t["label"] in wanted]
    for t in tasks:
        if not t["folder"].is_dir():
            raise GPDPError(f"no task folder {t['folder']} for {t['label']}: train it first with `gpdp sweep {sweep}`")
    return tasks


def sources(folder: Path, steps: int, run_dir: Path = RUN) -> list[tuple[str, int, Path]]:
    """(point name, updates, folder) of every complete snapshot (its agent.json is written last) of the run in
    `run_dir` and of its final agent once it has `steps` updates (a GPDP run's also its guidance, fitted by the
    training itself, never here)."""
    run = folder / run_dir
    out = []
    for snap in sorted((run / "snapshots").glob("step-*")):
        if snap.name[5:].isdigit() and (snap / "agent.json").exists():
            out.append((snap.name, int(snap.name[5:]), snap))
    if (run / "agent.json").exists() and (run_dir != RUN or (run / "guidance.npz").exists()):
        if int(read_json(run / "agent.json", "agent record").get("trained_steps") or 0) == steps:
            out.append(("final", steps, run))
    return out


def record_path(folder: Path, point: str, policy: str) -> Path:
    return folder / CURVE / f"{point}-{policy}.json"


# ---------------------------------------------------------------------------------------------------
# Evaluation


@contextmanager
def stop_at_once():
    """SIGINT / SIGTERM raise Stopped where the program is (an evaluation in progress is given up: it has written
    nothing); `GracefulStop` blocks inside it defer the signal over a write."""
    def handle(signum, frame):
        raise Stopped(signum)

    old = {}
    for s in HANDLED:
        if signal.getsignal(s) is not signal.SIG_IGN:
            old[s] = signal.signal(s, handle)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def whole(what: str):
    """Finish `what` (a write) whatever signal comes, then stop if one came."""
    with GracefulStop(what) as g:
        yield
    if g.requested:
        raise Stopped(g.first_signal)


def guidance_digest(path: Path) -> str | None:
    """SHA-256 over a guidance file's arrays but its fit time: two fits of the same GP give the same digest."""
    if not path.exists():
        return None
    h = hashlib.sha256()
    with np.load(path, allow_pickle=False) as z:
        for name in sorted(z.files):
            if name == "fit_seconds":
                continue
            a = np.ascontiguousarray(z[name])
            h.update(name.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


_DATASETS: dict[Path, object] = {}  # the dataset of the task being evaluated, read once
_PROVENANCE: dict = {}


def evaluate_point(task: dict, point: str, updates: int, src: Path, policy: str, episodes: int, log=print,
                   progress: bool | None = None, dataset: Path | None = None) -> bool:
    """Evaluate one policy of one point unless its record exists and was evaluated on the same agent files,
    episodes and settings; whether it wrote a record. A snapshot without guidance has it fitted on `dataset`
    (default: the task folder's dataset.npz)."""
    from gpdp.agents.diffusion_ql import DQLConfig
    from gpdp.agents.gpdp import GPDPConfig
    from gpdp.data import OfflineDataset
    from gpdp.profiles import sampler_options
    from gpdp.reproduce import evaluate_snapshot, evaluation_key, fit_snapshot_guidance

    algo, folder, env = NAMES[policy], task["folder"], task["env"]
    settings = sampler_options(PROFILE, DQLConfig if policy == "dql" else GPDPConfig)
    f = record_path(folder, point, policy)
    if f.exists() and read_json(f, "curve record").get("evaluated_on") == evaluation_key(
            src, algo, env, episodes, EPISODE_SEEDS, settings):
        return False
    header = read_json(src / "agent.json", "agent record")  # before a fit rewrites it: the training's machine
    if algo == "GPDP" and not (src / "guidance.npz").exists():
        if point == "final":
            raise GPDPError(f"{src} has {updates} updates but no guidance: the training is still writing it")
        ds_path = dataset or folder / "dataset.npz"
        if ds_path not in _DATASETS:
            if not ds_path.exists():
                raise GPDPError(f"{src} needs its guidance fitted on {ds_path}, which is not there (`gpdp sweep` "
                                "makes it again)")
            log(f"{task['label']}: reading {ds_path}")
            _DATASETS.clear()  # one 1e6 dataset in memory at a time
            _DATASETS[ds_path] = OfflineDataset.load(ds_path)
        with whole(f"fitting the guidance of {src}"):
            fit_snapshot_guidance(src, _DATASETS[ds_path], log, prefix=f"{task['label']}: ")
    t0 = time.perf_counter()
    ev = evaluate_snapshot(src, algo, None, env, episodes, EPISODE_SEEDS, settings, progress, log,
                           f"{algo} of {task['label']} at {updates:,} updates ({point})", prefix=f"{task['label']}: ")
    seconds = time.perf_counter() - t0
    meta = read_json(src / "agent.json", "agent record")
    if not _PROVENANCE:  # the commit, machine and versions, once per process (a call takes a second or more)
        _PROVENANCE.update(provenance())
    prov = {**_PROVENANCE, "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    rec = {"kind": "gpdp-paper-scale-point", "task": task["label"], "point": point, "updates": updates,
           "final": point == "final", "algorithm": algo, "policy": policy, "source": str(src),
           "params_hash": meta.get("params_hash"), "dataset_hash": meta.get("dataset_hash"),
           "header_machine": (header.get("provenance") or {}).get("machine"),
           "guidance": meta.get("guidance") if algo == "GPDP" else None,
           "guidance_arrays_sha256": guidance_digest(src / "guidance.npz") if algo == "GPDP" else None,
           "sampler": ev["sampler"], "profile": PROFILE, "episodes": episodes, "episode_seeds": EPISODE_SEEDS,
           "evaluated": {"created": prov["created"], "git_commit": prov["git_commit"], "machine": prov["machine"],
                         "versions": prov["versions"], "seconds": round(seconds, 1)},
           "conditions": ev["conditions"], "evaluated_on": ev["evaluated_on"]}
    doc, _ = compact(rec)  # phase sums from the rewards; the rewards themselves are not kept
    for cond in doc["conditions"].values():
        cond.pop("trace", None)
    with whole(f"writing {f}"):
        write_record(f, doc)
    c = doc["conditions"]
    log(f"{task['label']}: {algo} at {updates:,} updates: normal {c['normal']['average']:.1f}, shifted "
        f"{c['shifted']['average']:.1f} ({seconds / 60:.1f} min) -> {f}")
    return True


# ---------------------------------------------------------------------------------------------------
# Statistics from the records


def side(rec: dict) -> dict:
    """One record's numbers per condition: average, bootstrap interval, per-episode seeds and returns, and under
    the failure the episodes that walk again."""
    out = {}
    for c in ("normal", "shifted"):
        eps = rec["conditions"][c]["episodes"]
        r = [float(e["return"]) for e in eps]
        d = {"average": float(np.mean(r)), "ci95": list(bootstrap_ci(r)), "episodes": len(r),
             "seeds": [int(e["seed"]) for e in eps], "returns": r}
        if c == "shifted":
            walks = [bool((e.get("phases") or {}).get("walks_again")) for e in eps]
            d["walks"] = walks
            ph = [e.get("phases") or {} for e in eps]
            if all(k in x for x in ph for k in PHASES):
                d["phases"] = {k: [float(x[k]) for x in ph] for k in PHASES}
                d["window"] = ph[0].get("window") if ph else None
            d["walks_again"] = sum(walks)
        out[c] = d
    return out


def subset_mean(s: dict, seeds: list[int]) -> float | None:
    """The average return over the episodes with these reset seeds (None unless every one is there)."""
    by_seed = dict(zip(s["seeds"], s["returns"], strict=True))
    if not all(x in by_seed for x in seeds):
        return None
    return float(np.mean([by_seed[x] for x in seeds]))


def selection_seeds(episodes: int) -> tuple[list[int], list[int]]:
    """The protocol's first SELECT episodes' reset seeds (selection) and the others' (report)."""
    return ([episode_seed(n, 0, EPISODE_SEEDS) for n in range(min(SELECT, episodes))],
            [episode_seed(n, 0, EPISODE_SEEDS) for n in range(SELECT, episodes)])


def load_points(folder: Path) -> list[dict]:
    """Every evaluated point of a task, by updates (a snapshot before the final agent at the same updates), each
    with its GPDP and unguided numbers (None for a policy not evaluated yet)."""
    points: dict[str, dict] = {}
    for f in sorted((folder / CURVE).glob("*.json")):
        rec = read_record(f, traces=False)
        if rec.get("kind") != "gpdp-paper-scale-point":
            continue
        p = points.setdefault(rec["point"], {"point": rec["point"], "updates": int(rec["updates"]),
                                             "final": bool(rec["final"]),
                                             **{k: None for k in NAMES}, "records": {}})
        p[rec["policy"]] = side(rec)
        p["records"][rec["policy"]] = rec
    return sorted(points.values(), key=lambda p: (p["updates"], p["final"]))


def training_record(run: Path) -> dict:
    """How a run was trained so far, from its own files: each call that started or resumed it (history.json: when,
    which commit, which machine, and the step it resumed from where the history keeps it) and the hours it trained
    (progress.csv: the sum over calls of each call's last logged `elapsed_s`, which restarts with every call; the
    minutes a killed call trained past its last logged row are not counted)."""
    calls = []
    try:
        history = read_json(run / "history.json", "run history")
    except GPDPError:
        history = {}
    for i, c in enumerate([history.get("started"), *(history.get("resumed") or [])]):
        if c:
            m = c.get("machine") or {}
            calls.append({"created": c.get("created"), "git_commit": c.get("git_commit"), "machine": _cpu(m),
                          "cpu_id": m.get("cpu_id"), "from_step": 0 if i == 0 else c.get("from_step")})
    seconds, last, step, segments = 0.0, None, None, 0
    try:
        with open(run / "progress.csv", newline="") as fh:
            for row in csv.DictReader(fh):
                t = float(row["elapsed_s"])
                if last is not None and t < last:  # a new call
                    seconds, segments = seconds + last, segments + 1
                last, step = t, int(float(row["step"]))
    except (OSError, KeyError, ValueError):
        pass
    if last is not None:
        seconds, segments = seconds + last, segments + 1
    return {"calls": calls, "logged_calls": segments, "hours": round(seconds / 3600, 2), "logged_step": step}


def curve_points(points: list[dict]) -> list[dict]:
    """The points the curve, the selections and the trend use: every snapshot, and the final agent only where no
    snapshot has its updates (the last snapshot holds the final agent's parameters)."""
    snaps = {p["updates"] for p in points if not p["final"]}
    return [p for p in points if not p["final"] or p["updates"] not in snaps]


def baselines(recipes: Path, label: str) -> dict | None:
    """SAC-S, SAC-D and D-QL (100k) of the recipe campaign's record of this task: averages and episodes."""
    f = recipes / label / "results.json"
    if not f.exists():
        return None
    rec = read_record(f, traces=False)
    out = {}
    for algo in (*BASELINES, "GPDP", "Diffusion (no guidance)"):
        recs = (rec.get("records") or {}).get(algo)
        if recs:
            out[algo] = side(recs[0])
    return {"source": str(f), "git_commit": rec.get("git_commit"), "machine": rec.get("machine"), "algorithms": out}


def claim1(gpdp: float | None, base: dict[str, float | None], where: str) -> dict:
    """Claim (1) at one point: GPDP's shifted average above every baseline's, on the same episodes."""
    if gpdp is None or not base or any(v is None for v in base.values()):
        return {"where": where, "holds": None, "gpdp": gpdp, "baselines": base,
                "detail": "undecided: " + ("no recipe record for the baselines" if not base else "episodes missing")}
    best = max(base, key=lambda a: base[a])
    holds = all(gpdp > v for v in base.values())
    return {"where": where, "holds": holds, "gpdp": gpdp, "baselines": base, "best_baseline": best,
            "detail": f"GPDP {gpdp:.1f} vs " + ", ".join(f"{a} {v:.1f}" for a, v in base.items())}


def paired(a: dict, b: dict) -> dict | None:
    """The paired difference a - b of two shifted sides over the episode seeds both have, with its bootstrap
    interval; None where they share none."""
    by_seed = dict(zip(b["seeds"], b["returns"], strict=True))
    diffs = [r - by_seed[s] for s, r in zip(a["seeds"], a["returns"], strict=True) if s in by_seed]
    if not diffs:
        return None
    lo, hi = bootstrap_ci(diffs)
    return {"difference": float(np.mean(diffs)), "ci95": [lo, hi], "episodes": len(diffs)}


def trend(points: list[dict], policy: str) -> dict | None:
    """The first and the latest point's shifted average of a policy, and their paired difference over the same
    episode seeds with its bootstrap interval: 'falls' or 'rises' when that interval excludes 0."""
    have = [p for p in points if p[policy] is not None]
    if len(have) < 2:
        return None
    a, b = have[0][policy]["shifted"], have[-1][policy]["shifted"]
    d = paired(b, a)
    if d is None:
        return None
    lo, hi = d["ci95"]
    verdict = "falls" if hi < 0 else "rises" if lo > 0 else "no change"
    return {"first_updates": have[0]["updates"], "latest_updates": have[-1]["updates"],
            "first": a["average"], "first_ci95": a["ci95"], "latest": b["average"], "latest_ci95": b["ci95"],
            "difference": d["difference"], "difference_ci95": [lo, hi], "paired_episodes": d["episodes"],
            "verdict": verdict}


def _half_means(points: list[dict], policy: str, seeds: list[int]) -> np.ndarray:
    """Per episode seed (in `seeds`' order) the shifted return averaged over `points`' snapshots of `policy`."""
    rows = []
    for p in points:
        by_seed = dict(zip(p[policy]["shifted"]["seeds"], p[policy]["shifted"]["returns"], strict=True))
        rows.append([by_seed[s] for s in seeds])
    return np.mean(np.asarray(rows, np.float64), axis=0)


def _shared_seeds(have: list[dict], other: str) -> list[int]:
    """The shifted episodes' seeds (in GPDP's first record's order) that GPDP and `other` have at every point."""
    return [s for s in have[0]["gpdp"]["shifted"]["seeds"]
            if all(s in p[pol]["shifted"]["seeds"] for p in have for pol in ("gpdp", other))]


def _resampled_means(values: list[float], rng: np.random.Generator, num_resamples: int) -> np.ndarray:
    """`num_resamples` means of `values` resampled with replacement (one per snapshot: the snapshots resampled)."""
    v = np.asarray(values, np.float64)
    return v[rng.integers(0, v.size, (num_resamples, v.size))].mean(1)


def _snapshot_ci(first: list[float], second: list[float], num_resamples: int = 10_000) -> list[float]:
    """Percentile bootstrap interval of mean(second) - mean(first), the snapshots resampled within each half: the
    spread from one snapshot to the next (training noise and episode noise together), where the paired interval
    over episodes holds the agents fixed."""
    rng = np.random.default_rng(0)
    d = _resampled_means(second, rng, num_resamples) - _resampled_means(first, rng, num_resamples)
    lo, hi = np.quantile(d, [0.025, 0.975])
    return [float(lo), float(hi)]


def _half_change(first: list[dict], second: list[dict], policy: str, seeds: list[int]) -> tuple[np.ndarray, dict]:
    """One policy's per-episode change from the first half's snapshots to the second's, and its summary: both
    halves' means, the paired difference with its interval and verdict, and the interval over snapshots."""
    a, b = _half_means(first, policy, seeds), _half_means(second, policy, seeds)
    lo, hi = bootstrap_ci(b - a)
    return b - a, {"first": float(a.mean()), "second": float(b.mean()), "difference": float((b - a).mean()),
                   "difference_ci95": [lo, hi], "verdict": "falls" if hi < 0 else "rises" if lo > 0 else "no change",
                   "over_snapshots_ci95": _snapshot_ci([p[policy]["shifted"]["average"] for p in first],
                                                       [p[policy]["shifted"]["average"] for p in second])}


def _compare_halves(points: list[dict], other: str, name: str) -> dict | None:
    """The snapshots where GPDP and `other` were both evaluated, split into a first and a second half (the middle
    one left out of an odd count); each policy's change from one to the other over the episode seeds every
    snapshot shares (`_half_change`; `other` under `name`), and GPDP's change minus the other's. None with fewer
    than MIN_HALVES such snapshots or no shared seed."""
    have = [p for p in points if p["gpdp"] is not None and p[other] is not None]
    if len(have) < MIN_HALVES:
        return None
    k = len(have) // 2
    first, second = have[:k], have[len(have) - k:]
    seeds = _shared_seeds(have, other)
    if not seeds:
        return None
    out = {"first": {"from": first[0]["updates"], "to": first[-1]["updates"], "snapshots": k},
           "second": {"from": second[0]["updates"], "to": second[-1]["updates"], "snapshots": k},
           "episodes": len(seeds)}
    change = {}
    for pol, key in ((other, name), ("gpdp", "gpdp")):
        change[key], out[key] = _half_change(first, second, pol, seeds)
    d = change["gpdp"] - change[name]
    lo, hi = bootstrap_ci(d)
    out[f"gpdp_minus_{name}"] = {"difference": float(d.mean()), "difference_ci95": [lo, hi]}
    return out


def _half_part(x: dict) -> str:
    """One policy's halves as the table writes them: first -> second, the paired difference and both intervals."""
    return (f"{x['first']:.0f} -> {x['second']:.0f}, {x['difference']:+.0f} {_ci(x['difference_ci95'])} "
            f"({_ci(x['over_snapshots_ci95'])} over snapshots)")


def dql_halves(points: list[dict]) -> dict | None:
    """`halves` for D-QL trained as long as GPDP: over the snapshots both runs have, D-QL's second half against its
    first, GPDP's over the same snapshots, and GPDP's change minus D-QL's, paired over the episodes both share. The
    paper's premise in one number: a policy without the guidance falls with prolonged training and GPDP does not.
    While D-QL trains, its halves cover the updates it has reached, and the result says how far that is. Beside
    them, `unguided`: GPDP's own networks without the guidance over the same snapshots, the control that says
    whether the guidance is what makes GPDP's change differ from D-QL's."""
    out = _compare_halves(points, "dql", "dql")
    if out is None:
        return None
    control = _compare_halves([p for p in points if p["dql"] is not None], "diffusion", "unguided")
    if control is not None and (control["first"], control["second"]) == (out["first"], out["second"]):
        out["unguided"] = control["unguided"] | {"episodes": control["episodes"]}
    lo, hi = out["gpdp_minus_dql"]["difference_ci95"]
    q, g = out["dql"]["verdict"], out["gpdp"]["verdict"]
    if q == "falls":
        out["verdict"] = ("D-QL falls and GPDP holds better" if lo > 0 else
                          "D-QL falls and GPDP falls more" if hi < 0 else
                          "D-QL falls; GPDP's difference from it is within the episode noise")
    elif g == "falls":
        out["verdict"] = "GPDP falls while D-QL does not"
    else:
        out["verdict"] = "no fall"
    return out


def dql_halves_sentence(label: str, h: dict | None) -> str | None:
    if h is None:
        return None
    f, s = h["first"], h["second"]
    gq = h["gpdp_minus_dql"]
    return (f"{label}, D-QL trained as long, its second half against its first: the shifted return averaged per "
            f"episode over the snapshots at {s['from']:,}-{s['to']:,} updates against those at {f['from']:,}-"
            f"{f['to']:,} ({f['snapshots']} each), paired over {h['episodes']} episodes: D-QL "
            f"{_half_part(h['dql'])}, GPDP over the same snapshots {_half_part(h['gpdp'])}; GPDP's change minus D-QL's "
            f"{gq['difference']:+.0f} "
            f"{_ci(gq['difference_ci95'])}: {h['verdict']}."
            + (f" GPDP's networks unguided over the same snapshots: {_half_part(h['unguided'])}."
               if "unguided" in h else ""))


def halves(points: list[dict]) -> dict | None:
    """The curve's second half against its first: per episode seed, the shifted return averaged over the first
    half of the snapshots and over the second (the middle one left out of an odd count), and the paired difference
    second minus first over the seeds every snapshot shares, with its bootstrap interval, for the unguided
    networks and for GPDP, and GPDP's change minus theirs. Where the two endpoints of `trend` rest on one snapshot
    each, this uses every snapshot, so one lucky or unlucky snapshot moves it less. The agents are taken as
    they are: the interval is the episode noise, not the spread over training seeds."""
    out = _compare_halves(points, "diffusion", "unguided")
    if out is None:
        return None
    lo, hi = out["gpdp_minus_unguided"]["difference_ci95"]
    u, g = out["unguided"]["verdict"], out["gpdp"]["verdict"]
    if u == "falls":
        if g != "falls":
            out["verdict"] = ("the unguided networks fall and the guidance keeps GPDP from it" if lo > 0 else
                              "the unguided networks fall; GPDP's change and its difference from theirs are both "
                              "within the episode noise")
        else:
            out["verdict"] = ("the unguided networks fall and GPDP falls with them" if hi >= 0 and lo <= 0 else
                              "the unguided networks fall and GPDP falls " + ("less" if lo > 0 else "more"))
    elif g == "falls":
        out["verdict"] = "GPDP falls while its unguided networks do not"
    else:
        out["verdict"] = "no fall"
    return out


def halves_sentence(label: str, h: dict | None) -> str | None:
    if h is None:
        return None
    f, s = h["first"], h["second"]
    gu = h["gpdp_minus_unguided"]
    return (f"{label}, the second half of the curve against the first (every snapshot, not two): the shifted return "
            f"averaged per episode over the snapshots at {s['from']:,}-{s['to']:,} updates against those at "
            f"{f['from']:,}-{f['to']:,} ({f['snapshots']} each), paired over {h['episodes']} episodes: unguided "
            f"{_half_part(h['unguided'])}, GPDP {_half_part(h['gpdp'])}; GPDP's change minus the unguided networks' "
            f"{gu['difference']:+.0f} {_ci(gu['difference_ci95'])}: {h['verdict']} (by the paired intervals; the "
            f"intervals over snapshots resample each half's snapshot averages, training noise included).")


def paired_rows(points: list[dict], base: dict | None) -> list[dict]:
    """Per point GPDP's shifted return against each baseline, against D-QL at the same updates where the sweep
    trains it, and against its own unguided networks, paired over the same episodes: a claim (1) verdict on
    averages says nothing of whether the episode noise could reverse it."""
    algos = (base or {}).get("algorithms", {})
    rows = []
    for p in points:
        if p["gpdp"] is None:
            continue
        g = p["gpdp"]["shifted"]
        others = {a: algos[a]["shifted"] for a in BASELINES if a in algos}
        if p["dql"] is not None:
            others[SAME] = p["dql"]["shifted"]
        if p["diffusion"] is not None:
            others["unguided"] = p["diffusion"]["shifted"]
        rows.append({"updates": p["updates"], "final": p["final"],
                     "gpdp_minus": {k: paired(g, v) for k, v in others.items()}})
    return rows


def phase_rows(points: list[dict]) -> list[dict]:
    """Per point GPDP's shifted return minus its unguided networks', split into the reward before, during and after
    the failure window (gpdp.records phase sums), each paired over the same episodes with its bootstrap interval:
    where in the episode the guidance changes the return."""
    rows = []
    for p in points:
        g, u = (p[k] and p[k]["shifted"] for k in ("gpdp", "diffusion"))
        if not g or not u or "phases" not in g or "phases" not in u:
            continue
        row = {"updates": p["updates"], "final": p["final"], "window": g.get("window")}
        for k in PHASES:
            row[k] = paired({"seeds": g["seeds"], "returns": g["phases"][k]},
                            {"seeds": u["seeds"], "returns": u["phases"][k]})
        rows.append(row)
    return rows


def _mean_ci_over_snapshots(values: list[float], num_resamples: int = 10_000) -> list[float]:
    """Percentile bootstrap interval of the mean of one value per snapshot, the snapshots resampled: the spread that
    training noise adds to the episode noise of each snapshot's value."""
    lo, hi = np.quantile(_resampled_means(values, np.random.default_rng(0), num_resamples), [0.025, 0.975])
    return [float(lo), float(hi)]


def guidance_over_curve(points: list[dict]) -> dict | None:
    """What the guidance does over the whole curve: per episode seed, GPDP's shifted return minus its unguided
    networks', averaged over every snapshot where both were evaluated (the final agent only where no snapshot has
    its updates, as `curve_points` gives them), paired over the seeds every snapshot shares, with its bootstrap
    interval over episodes and, beside it, over snapshots; the same for the reward before, during and after the
    failure window. One snapshot's difference is within the episode noise at nearly every point of a curve; the
    average over twenty is the sharpest test these runs give of whether the guidance helps under the failure.
    None with fewer than MIN_HALVES such snapshots or no shared seed."""
    have = [p for p in points if p["gpdp"] is not None and p["diffusion"] is not None
            and "phases" in p["gpdp"]["shifted"] and "phases" in p["diffusion"]["shifted"]]
    if len(have) < MIN_HALVES:
        return None
    seeds = _shared_seeds(have, "diffusion")
    if not seeds:
        return None
    out = {"from": have[0]["updates"], "to": have[-1]["updates"], "snapshots": len(have), "episodes": len(seeds)}
    for part in ("return", *PHASES):
        rows = []
        for p in have:
            g, u = p["gpdp"]["shifted"], p["diffusion"]["shifted"]
            gv, uv = (g["returns"], u["returns"]) if part == "return" else (g["phases"][part], u["phases"][part])
            gs, us = dict(zip(g["seeds"], gv, strict=True)), dict(zip(u["seeds"], uv, strict=True))
            rows.append([gs[s] - us[s] for s in seeds])
        d = np.asarray(rows, np.float64)  # snapshots x episodes
        per_episode, per_snapshot = d.mean(0), d.mean(1)
        lo, hi = bootstrap_ci(per_episode)
        out[part] = {"difference": float(per_episode.mean()), "difference_ci95": [lo, hi],
                     "over_snapshots_ci95": _mean_ci_over_snapshots(per_snapshot.tolist()),
                     "snapshots_above": int((per_snapshot > 0).sum()),
                     "verdict": "GPDP above" if lo > 0 else "GPDP below" if hi < 0 else "within the episode noise"}
    return out


def guidance_sentence(label: str, g: dict | None) -> str | None:
    if g is None:
        return None
    r = g["return"]
    verdict = {"GPDP above": "the guidance adds to the shifted return", "GPDP below": "the guidance costs shifted "
               "return", "within the episode noise": "the guidance's effect on the shifted return is within the "
               "episode noise"}[r["verdict"]]
    parts = ", ".join(f"{k} {g[k]['difference']:+.0f} {_ci(g[k]['difference_ci95'])}" for k in PHASES)
    return (f"{label}, the guidance over the whole curve: GPDP's shifted return minus its unguided networks', "
            f"averaged per episode over the {g['snapshots']} snapshots at {g['from']:,}-{g['to']:,} updates and paired "
            f"over {g['episodes']} episodes: {r['difference']:+.0f} {_ci(r['difference_ci95'])} "
            f"({_ci(r['over_snapshots_ci95'])} over snapshots; GPDP above at {r['snapshots_above']} of "
            f"{g['snapshots']}): {verdict}; by part of the episode, {parts} (verdict by the interval over episodes; "
            f"the one over snapshots keeps these {g['episodes']} episodes and resamples the snapshots).")


def _ci(x: list[float]) -> str:
    return f"[{x[0]:.0f}, {x[1]:.0f}]"


def sentence(label: str, points: list[dict], steps: int) -> tuple[str, dict]:
    """One sentence on whether the unguided networks' shifted return falls with training and whether GPDP's holds,
    made from the numbers."""
    n = len(points)
    if n < MIN_TREND:
        last = f" (up to {points[-1]['updates']:,} updates)" if points else ""
        return (f"{label}: too early to tell: {n} snapshot{'s' * (n != 1)} evaluated{last}, the trend needs at least "
                f"{MIN_TREND}.", {"verdict": "too early to tell", "snapshots": n})
    u, g = trend(points, "diffusion"), trend(points, "gpdp")
    if u is None or g is None:
        return (f"{label}: too early to tell: fewer than two points with both policies evaluated.",
                {"verdict": "too early to tell", "snapshots": n})
    moves = {"falls": "falls", "rises": "rises", "no change": "does not change beyond the episode noise"}

    def numbers(t):
        return (f"{t['first']:.0f} {_ci(t['first_ci95'])} -> {t['latest']:.0f} {_ci(t['latest_ci95'])}, paired "
                f"difference {t['difference']:+.0f} {_ci(t['difference_ci95'])} over {t['paired_episodes']} episodes")

    gpdp_word = {"falls": "falls too" if u["verdict"] == "falls" else "falls", "rises": "rises",
                 "no change": "holds"}[g["verdict"]]
    if u["verdict"] == "falls":
        conclusion = ("the overfitting the paper describes, and the guidance keeps GPDP from it"
                      if g["verdict"] != "falls" else "the overfitting the paper describes, and the guidance does "
                      "not keep GPDP from it")
    else:
        conclusion = "no sign of the overfitting the paper describes"
    so_far = "" if points[-1]["updates"] >= steps else f", so far ({points[-1]['updates']:,} of {steps:,} updates)"
    text = (f"{label}: from {u['first_updates']:,} to {u['latest_updates']:,} updates the unguided networks' shifted "
            f"average {moves[u['verdict']]} ({numbers(u)}) and GPDP's {gpdp_word} ({numbers(g)}): {conclusion}"
            f"{so_far}.")
    return text, {"verdict": conclusion, "unguided": u, "gpdp": g, "snapshots": n}


def selections(points: list[dict], base: dict | None, episodes: int, policy: str = "gpdp") -> dict:
    """The model selections (b) and (c) among the curve's points with `policy` evaluated (GPDP, or D-QL on its own
    curve), and claim (1) at each."""
    have = [p for p in points if p[policy] is not None]
    out: dict = {}
    algos = (base or {}).get("algorithms", {})

    def base_on(seeds=None):
        if not all(a in algos for a in BASELINES):
            return {}
        return {a: (algos[a]["shifted"]["average"] if seeds is None else subset_mean(algos[a]["shifted"], seeds))
                for a in BASELINES}

    if not have:
        return out
    b = max(have, key=lambda p: p[policy]["normal"]["average"])  # the first of equal ones
    out["best_normal"] = {"point": b["point"], "updates": b["updates"], "normal": b[policy]["normal"]["average"],
                          "normal_ci95": b[policy]["normal"]["ci95"], "shifted": b[policy]["shifted"]["average"],
                          "shifted_ci95": b[policy]["shifted"]["ci95"],
                          "claim1": claim1(b[policy]["shifted"]["average"], base_on(),
                                           f"(b) the snapshot with the best normal average ({b['updates']:,} updates)")}
    select, report = selection_seeds(episodes)
    if not report:
        out["best_shifted_first10"] = {"unavailable": f"needs more than {SELECT} episodes per condition"}
        return out
    scored = [(subset_mean(p[policy]["shifted"], select), p) for p in have]
    scored = [(s, p) for s, p in scored if s is not None]
    if not scored:
        return out
    s, c = max(scored, key=lambda x: x[0])
    rep = [r for seed, r in zip(c[policy]["shifted"]["seeds"], c[policy]["shifted"]["returns"], strict=True)
           if seed in set(report)]
    on_report = subset_mean(c[policy]["shifted"], report)
    out["best_shifted_first10"] = {
        "point": c["point"], "updates": c["updates"], "selection_seeds": select, "report_seeds": report,
        "selected_on_first10": s, "reported_on_other": on_report,
        "reported_on_other_ci95": list(bootstrap_ci(rep)) if on_report is not None else None,
        "same_episodes_paper_practice": s, "shifted_all": c[policy]["shifted"]["average"],
        "claim1": claim1(on_report, base_on(report), f"(c) the snapshot with the best shifted average on episodes "
                         f"0-{SELECT - 1} ({c['updates']:,} updates), reported on episodes {SELECT}-{episodes - 1}"),
        "claim1_paper_practice": claim1(s, base_on(select), f"(c) the same snapshot, the paper's practice: "
                                        f"selected and reported on episodes 0-{SELECT - 1}")}
    return out


def matched_claims(points: list[dict], sel: dict, dql_sel: dict, base: dict | None) -> list[dict]:
    """Claim (1) with D-QL trained as long as GPDP (item 4 of issue 46): at the latest point where both are
    evaluated, and with each model selection applied to each algorithm's own curve; SAC-S and SAC-D are the
    recipe campaign's, on the same episodes. Empty where the sweep trains no D-QL on the task."""
    algos = (base or {}).get("algorithms", {})
    if not dql_sel or not all(a in algos for a in ("SAC-S", "SAC-D")):
        return []

    def sac(seeds=None):
        return {a: (algos[a]["shifted"]["average"] if seeds is None else subset_mean(algos[a]["shifted"], seeds))
                for a in ("SAC-S", "SAC-D")}

    out = []
    both = [p for p in points if p["gpdp"] is not None and p["dql"] is not None]
    if both:
        p = both[-1]
        out.append(claim1(p["gpdp"]["shifted"]["average"], {**sac(), "D-QL": p["dql"]["shifted"]["average"]},
                          f"D-QL at the same length: the latest point with both ({p['updates']:,} updates)"))
    g, q = sel.get("best_normal"), dql_sel.get("best_normal")
    if g and q:
        out.append(claim1(g["shifted"], {**sac(), "D-QL": q["shifted"]},
                          f"D-QL at the same length, (b) on each curve: GPDP at {g['updates']:,}, D-QL at "
                          f"{q['updates']:,} updates (each its best normal average)"))
    g, q = sel.get("best_shifted_first10"), dql_sel.get("best_shifted_first10")
    if g and q and "unavailable" not in g and "unavailable" not in q:
        out.append(claim1(g["reported_on_other"], {**sac(g["report_seeds"]), "D-QL": q["reported_on_other"]},
                          f"D-QL at the same length, (c) on each curve: GPDP at {g['updates']:,}, D-QL at "
                          f"{q['updates']:,} updates (each the best on episodes 0-{SELECT - 1}), reported on the "
                          "other episodes"))
    return out


def claim2(gpdp: float, base: dict[str, float], where: str) -> dict:
    """Claim (2) at one point: GPDP's normal average within 5 % of the best baseline's (gpdp.report.claims' rule)."""
    best = max(base, key=lambda a: base[a])
    return {"claim": "(2)", "where": where, "holds": gpdp >= (1 - CLAIM2_WITHIN) * base[best], "gpdp": gpdp,
            "baselines": base, "best_baseline": best,
            "detail": f"GPDP {gpdp:.1f} vs {best} {base[best]:.1f} ({100 * (gpdp / base[best] - 1):+.1f} %)"}


def normal_claims(points: list[dict], final: dict | None, sel: dict, dql_sel: dict, base: dict | None) -> list[dict]:
    """The paper's claims under normal conditions, as `gpdp.report.claims` states them: (2) GPDP's normal average
    within 5 % of the best baseline's and (3) above SAC-S's, for the final agent (the latest point until there is
    one) against the recipe campaign's baselines, and claim (2) with D-QL trained as long: at the latest point both
    have and with each curve's own best normal snapshot (selection (b), the one a user choosing on normal return
    would ship)."""
    algos = (base or {}).get("algorithms", {})
    if not all(a in algos for a in BASELINES):
        return []
    normal = {a: algos[a]["normal"]["average"] for a in BASELINES}
    out = []
    latest = next((p for p in reversed(points) if p["gpdp"] is not None), None)
    at = final if final is not None else latest
    if at is not None:
        g = at["gpdp"]["normal"]["average"]
        where = (f"(a) the final agent ({at['updates']:,} updates)" if final is not None else
                 f"the latest point ({at['updates']:,} updates; no final agent yet)")
        out.append(claim2(g, normal, where))
        out.append({"claim": "(3)", "where": where, "holds": g > normal["SAC-S"], "gpdp": g,
                    "baselines": {"SAC-S": normal["SAC-S"]}, "detail": f"GPDP {g:.1f} vs SAC-S {normal['SAC-S']:.1f}"})
    sac = {a: normal[a] for a in ("SAC-S", "SAC-D")}
    both = [p for p in points if p["gpdp"] is not None and p["dql"] is not None]
    if both:
        p = both[-1]
        out.append(claim2(p["gpdp"]["normal"]["average"], {**sac, "D-QL": p["dql"]["normal"]["average"]},
                          f"D-QL at the same length: the latest point with both ({p['updates']:,} updates)"))
    g, q = sel.get("best_normal"), dql_sel.get("best_normal")
    if g and q:
        out.append(claim2(g["normal"], {**sac, "D-QL": q["normal"]},
                          f"D-QL at the same length, (b) on each curve: GPDP at {g['updates']:,}, D-QL at "
                          f"{q['updates']:,} updates (each its best normal average)"))
    return out


def _sha256(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def keep_selected(folder: Path, points: list[dict], sel: dict) -> dict:
    """Keep in `TASK/selected/step-N/` the snapshot each of selections (b) and (c) picks, the files byte for byte
    those its GPDP record was evaluated on (their SHA-256 in the record's `evaluated_on`), and remove the copies no
    selection picks any more: snapshots are not tracked, and the selected ones must outlast the machine. The final
    agent stays where training wrote it. A selected snapshot that is no longer on this machine (and not kept yet)
    is named with the command that trains it again; per point: the kept folder, or why not."""
    picked = sorted({s["point"] for k, s in sel.items() if isinstance(s, dict) and s.get("point")
                     and s["point"] != "final"})
    records = {p["point"]: p["records"].get("gpdp") for p in points}
    root = folder / SELECTED
    out = {}
    for name in picked:
        want = ((records.get(name) or {}).get("evaluated_on") or {}).get("agent_files") or {}
        dst, src = root / name, folder / RUN / "snapshots" / name
        updates = int(name[5:])

        def exact(d: Path, want: dict = want) -> bool:
            return all(f in want and _sha256(d / f) == want[f] for f in KEPT_FILES)

        if exact(dst):
            out[name] = {"kept": str(dst)}
        elif exact(src):
            tmp = root / f".{name}.partial"
            with whole(f"keeping {src} in {dst}"):
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                for f in KEPT_FILES:
                    shutil.copy2(src / f, tmp / f)
                shutil.rmtree(dst, ignore_errors=True)
                tmp.rename(dst)
            out[name] = {"kept": str(dst)}
        else:
            why = ("its snapshot is not on this machine" if not src.exists() else
                   "its snapshot's files are not the ones its record was evaluated on")
            if dst.exists():  # a copy that is not the evaluated agent would pass for it
                with whole(f"removing {dst}"):
                    shutil.rmtree(dst)
            out[name] = {"kept": None, "why": why,
                         "remake": f"gpdp train gpdp --dataset {folder}/dataset.npz --out {dst} --seed 0 --steps "
                                   f"{updates} --updates-per-dispatch 500 --profile {PROFILE}"}
    for old in sorted(root.glob("step-*")) if root.is_dir() else ():
        if old.name not in picked:
            with whole(f"removing {old}"):
                shutil.rmtree(old)
    return out


def free_check(points: list[dict], base: dict | None, recipes: Path, label: str, policy: str = "gpdp") -> dict:
    """The 100k snapshot against the recipe campaign's 100k agent: parameters, dataset, guidance, evaluations;
    `policy` "dql": the D-QL run's 100k snapshot against the recipe campaign's 100k D-QL agent (its learning rate is
    constant too, so its first 100k updates are that run's on the same CPU type)."""
    p = next((x for x in points if x["updates"] == FREE_CHECK_UPDATES and not x["final"]), None)
    run = recipes / label / (DQL_RUN if policy == "dql" else RUN)
    if p is None or policy not in p["records"]:
        return {"done": False, "why": f"no evaluated {FREE_CHECK_UPDATES:,}-update snapshot yet"}
    if not (run / "agent.json").exists():
        return {"done": False, "why": f"no recipe agent {run}"}
    ours = p["records"][policy]
    theirs = read_json(run / "agent.json", "agent record")
    msg = run / "agent.msgpack"
    recipe_files = {"agent.msgpack": hashlib.sha256(msg.read_bytes()).hexdigest() if msg.exists() else None}
    ours_files = ours["evaluated_on"]["agent_files"]
    out = {"done": True, "snapshot": ours["source"], "recipe_agent": str(run),
           "trained_steps": {"snapshot": ours["updates"], "recipe": theirs.get("trained_steps")},
           "machines": {"snapshot_header": ours.get("header_machine"),
                        "recipe": (theirs.get("provenance") or {}).get("machine")},
           "dataset_hash": {"snapshot": ours.get("dataset_hash"), "recipe": theirs.get("dataset_hash"),
                            "identical": ours.get("dataset_hash") == theirs.get("dataset_hash")},
           "params_hash": {"snapshot": ours.get("params_hash"), "recipe": theirs.get("params_hash"),
                           "identical": ours.get("params_hash") == theirs.get("params_hash")},
           "agent_msgpack_sha256": {"snapshot": ours_files.get("agent.msgpack"),
                                    "recipe": recipe_files["agent.msgpack"],
                                    "identical": ours_files.get("agent.msgpack") == recipe_files["agent.msgpack"]}}
    if policy == "gpdp":
        g_recipe = guidance_digest(run / "guidance.npz")
        out["guidance_arrays_sha256"] = {"snapshot": ours.get("guidance_arrays_sha256"), "recipe": g_recipe,
                                         "identical": ours.get("guidance_arrays_sha256") == g_recipe,
                                         "about": "every array of guidance.npz but its fit time"}
    algos = (base or {}).get("algorithms", {})
    evals = {}
    for pol, algo in (POLICIES.items() if policy == "gpdp" else [("dql", "D-QL")]):
        mine, rec = p[pol], algos.get(algo)
        if mine is None or rec is None:
            continue
        e = {}
        for c in ("normal", "shifted"):
            same = sum(1 for s, r in zip(mine[c]["seeds"], mine[c]["returns"], strict=True)
                       if dict(zip(rec[c]["seeds"], rec[c]["returns"], strict=True)).get(s) == r)
            e[c] = {"snapshot": mine[c]["average"], "recipe": rec[c]["average"],
                    "difference": mine[c]["average"] - rec[c]["average"], "identical_episodes": same,
                    "episodes": mine[c]["episodes"]}
        e["walks_again"] = {"snapshot": mine["shifted"]["walks_again"], "recipe": rec["shifted"]["walks_again"]}
        evals[algo] = e
    out["evaluations"] = evals
    return out


# ---------------------------------------------------------------------------------------------------
# Report


def summarize_task(task: dict, recipes: Path, steps: int, episodes: int) -> dict:
    points = load_points(task["folder"])
    curve = curve_points(points)
    base = baselines(recipes, task["label"])
    final = next((p for p in points if p["final"] and p["gpdp"] is not None), None)
    latest = next((p for p in reversed(curve) if p["gpdp"] is not None), None)
    algos = (base or {}).get("algorithms", {})
    base_avg = {a: algos[a]["shifted"]["average"] for a in BASELINES} if all(a in algos for a in BASELINES) else {}
    sel = selections(curve, base, episodes)
    kept = keep_selected(task["folder"], points, sel)
    if final is not None:
        sel_final = {"point": "final", "updates": final["updates"], "normal": final["gpdp"]["normal"]["average"],
                     "normal_ci95": final["gpdp"]["normal"]["ci95"], "shifted": final["gpdp"]["shifted"]["average"],
                     "shifted_ci95": final["gpdp"]["shifted"]["ci95"],
                     "claim1": claim1(final["gpdp"]["shifted"]["average"], base_avg, f"(a) the final agent "
                                      f"({final['updates']:,} updates)")}
    else:
        sel_final = {"point": None, "not_reached": True,
                     "latest_snapshot": latest["updates"] if latest else None}
    claims = []
    if latest is not None:
        where = f"the latest point ({latest['updates']:,} updates" + (", the final agent)" if latest["final"] else ")")
        claims.append(claim1(latest["gpdp"]["shifted"]["average"], base_avg, where))
    if final is not None:
        claims.append(sel_final["claim1"])
    for k in ("best_normal", "best_shifted_first10"):
        for ck in ("claim1", "claim1_paper_practice"):
            if ck in sel.get(k, {}):
                claims.append(sel[k][ck])
    dql_sel = {}
    if any(p["dql"] is not None for p in curve):  # D-QL's own selections: no claim of their own
        dql_sel = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("claim1")}
                   for k, v in selections(curve, None, episodes, "dql").items()}
    claims += matched_claims(curve, sel, dql_sel, base)
    under_normal = normal_claims(curve, final, sel, dql_sel, base)
    text, trend_numbers = sentence(task["label"], curve, steps)
    trend_numbers["halves"] = halves(curve)
    if dql_sel:
        trend_numbers["dql"] = trend(curve, "dql")
        trend_numbers["dql_halves"] = dql_halves(curve)
    seconds = [r["evaluated"]["seconds"] for p in points for r in p["records"].values()]
    fits = [r["guidance"]["fit_seconds"] for p in points for r in p["records"].values()
            if not r["final"] and (r.get("guidance") or {}).get("fit_seconds") is not None]
    seeds = sorted({tuple(s[c]["seeds"]) for p in points for pol in NAMES if (s := p[pol]) for c in s})
    slim = [{"point": p["point"], "updates": p["updates"], "final": p["final"],
             **{pol: p[pol] and {c: {k: v for k, v in p[pol][c].items() if k not in ("seeds", "phases")}
                                 for c in p[pol]} for pol in NAMES}} for p in points]
    return {"label": task["label"], "folder": str(task["folder"]), "steps": steps, "dql_steps": task.get("dql_steps"),
            "episode_reset_seeds": [list(x) for x in seeds], "points": slim,
            "baselines": base and {"source": base["source"], "git_commit": base["git_commit"],
                                   "machine": base["machine"],
                                   "algorithms": {a: {c: {k: v for k, v in s[c].items()
                                                          if k in ("average", "ci95", "walks_again", "episodes")}
                                                      for c in s} for a, s in base["algorithms"].items()}},
            "training": training_record(task["folder"] / RUN), "paired_shifted": paired_rows(curve, base),
            "phases_gpdp_minus_unguided": phase_rows(curve),
            "guidance_over_curve": guidance_over_curve(curve),
            "selections": {"final": sel_final, **sel}, "dql_selections": dql_sel, "kept": kept, "claims": claims,
            "normal_claims": under_normal,
            "training_length": trend_numbers,
            "sentence": text, "free_check": free_check(points, base, recipes, task["label"]),
            **({"dql_training": training_record(task["folder"] / DQL_RUN),
                "dql_free_check": free_check(points, base, recipes, task["label"], "dql")} if dql_sel else {}),
            "evaluation_seconds": {"per_policy_mean": float(np.mean(seconds)) if seconds else None,
                                   "evaluations": len(seconds),
                                   "guidance_fit_mean": float(np.mean(fits)) if fits else None},
            "evaluated_at": sorted({(r["evaluated"]["git_commit"] or "?") for p in points
                                    for r in p["records"].values()}),
            "evaluated_on_machines": sorted({_cpu(r["evaluated"]["machine"]) for p in points
                                             for r in p["records"].values()}),
            "evaluated_on": evaluated_on(points)}


def evaluated_on(points: list[dict]) -> list[dict]:
    """The curve's points grouped, in order of updates, by the CPU type(s) that evaluated them: one entry per
    stretch of consecutive points evaluated on the same machine(s). Two CPU types can evaluate one agent
    differently (results/walker2d-v5-paper-scale/README.md), so a curve with more than one entry mixes draws."""
    out: list[dict] = []
    for p in points:
        cpus = sorted({_cpu(r["evaluated"]["machine"]) for r in p["records"].values()})
        if out and out[-1]["cpus"] == cpus:
            out[-1]["last"] = p["updates"]
        else:
            out.append({"cpus": cpus, "first": p["updates"], "last": p["updates"]})
    return out


def _cpu(m: dict | None) -> str:
    m = m or {}
    isa = f" ({m['instruction_set']})" if m.get("instruction_set") else ""
    cpu_id = f" {m['cpu_id']}" if m.get("cpu_id") else ""
    blas = f", BLAS {m['blas']}" if m.get("blas") else ""  # the GP guidance is rebuilt with it (gpdp.checkpoint)
    return f"{m.get('cpus', '?')} CPUs, {m.get('cpu_model') or m.get('processor', '?')}{isa}{cpu_id}{blas}"


def _evaluated_on_lines(stretches: list[dict]) -> list[str]:
    if len(stretches) < 2:
        return []
    parts = [f"{s['first']:,}" + (f"-{s['last']:,}" if s["last"] != s["first"] else "") + " on "
             + " and ".join(s["cpus"]) for s in stretches]
    return ["", "These points were evaluated on more than one CPU type: " + "; ".join(parts) + ". The same agent "
            "evaluated on another CPU type is another draw of its episodes (README, the free checks), so a step "
            "between two stretches is not all training."]


def _cell(s: dict | None, c: str) -> str:
    if s is None:
        return "—"
    return f"{s[c]['average']:.1f} {_ci(s[c]['ci95'])}"


def _verdict(c: dict) -> str:
    return {True: "HOLDS", False: "DOES NOT HOLD", None: "UNDECIDED"}[c["holds"]]


def _trained_so_far(what: str, tr: dict, run: Path) -> list[str]:
    if not tr.get("calls"):
        return []
    machines = sorted({c["machine"] for c in tr["calls"]})  # _cpu names the CPU id where the record has one
    resumed = [f"{c['from_step']:,} ({(c['created'] or '?')[:10]})" for c in tr["calls"][1:]
               if c["from_step"] is not None]
    return ["", f"{what}: {tr['logged_step'] or 0:,} updates logged in {tr['hours']:.1f} h over "
            f"{len(tr['calls'])} call(s) (`{run}/history.json`, `progress.csv`), on " + "; ".join(machines)
            + (f"; resumed from {', '.join(resumed)}" if resumed else "") + "."]


def _selection_lines(sel: dict, steps: int) -> list[str]:
    md = []
    f = sel.get("final")
    if f is None:
        pass
    elif f.get("not_reached"):
        md.append(f"- (a) the final agent ({steps:,} updates): not reached yet: latest snapshot "
                  f"{f['latest_snapshot']:,}" if f["latest_snapshot"] else "- (a) the final agent: not reached yet")
    else:
        md.append(f"- (a) the final agent ({f['updates']:,} updates): normal {f['normal']:.1f} "
                  f"{_ci(f['normal_ci95'])}, shifted {f['shifted']:.1f} {_ci(f['shifted_ci95'])}")
    b_ = sel.get("best_normal")
    if b_:
        md.append(f"- (b) the snapshot with the best normal average: {b_['updates']:,} updates, normal "
                  f"{b_['normal']:.1f} {_ci(b_['normal_ci95'])}; its shifted average {b_['shifted']:.1f} "
                  f"{_ci(b_['shifted_ci95'])}")
    c = sel.get("best_shifted_first10")
    if c and "unavailable" in c:
        md.append(f"- (c) selection on the first {SELECT} episodes: {c['unavailable']}")
    elif c:
        n = len(c["report_seeds"])
        md.append(f"- (c) the snapshot with the best shifted average on the protocol's first {SELECT} episodes "
                  f"(episodes 0-{SELECT - 1}): {c['updates']:,} updates; its shifted average on the other {n} "
                  f"(episodes {SELECT}-{SELECT + n - 1}, disjoint from the selection): {c['reported_on_other']:.1f} "
                  f"{_ci(c['reported_on_other_ci95'])}; the paper's practice (selected and reported on the same "
                  f"episodes): {c['same_episodes_paper_practice']:.1f} on episodes 0-{SELECT - 1}")
    return md


def task_markdown(t: dict, episodes: int) -> list[str]:
    md = [f"## {t['label']}", ""]
    if not t["points"]:
        return md + ["No snapshot evaluated yet.", ""]
    dql = any(p.get("dql") for p in t["points"])
    pols = [*POLICIES, "dql"] if dql else list(POLICIES)
    walk_names = ["GPDP", "unguided", "D-QL"][:len(pols)]
    md += [f"Protocol evaluations of `{t['folder']}/{RUN}` ({episodes} episodes per condition; cells: average "
           "[95 % percentile bootstrap interval over the episodes]; walks again: shifted episodes with at least half "
           "their pre-failure reward rate after the failure):", "",
           "| updates | GPDP normal | GPDP shifted | unguided normal | unguided shifted | "
           + ("D-QL normal | D-QL shifted | " if dql else "") + f"walks again ({' / '.join(walk_names)}) |",
           "|---:|---:|---:|---:|---:|" + "---:|---:|" * dql + "---:|"]
    for p in t["points"]:
        walks = " / ".join("—" if p[k] is None else f"{p[k]['shifted']['walks_again']}/{p[k]['shifted']['episodes']}"
                           for k in pols)
        md.append(f"| {p['updates']:,}{' (final agent)' if p['final'] else ''} | {_cell(p['gpdp'], 'normal')} | "
                  f"{_cell(p['gpdp'], 'shifted')} | {_cell(p['diffusion'], 'normal')} | "
                  f"{_cell(p['diffusion'], 'shifted')} | "
                  + (f"{_cell(p['dql'], 'normal')} | {_cell(p['dql'], 'shifted')} | " if dql else "") + f"{walks} |")
    md += _evaluated_on_lines(t.get("evaluated_on") or [])
    md += _trained_so_far("Trained so far", t.get("training") or {}, RUN)
    if dql:
        of = f" (the sweep file trains it to {t['dql_steps']:,} updates)" if t.get("dql_steps") else ""
        md += _trained_so_far(f"D-QL{of} trained so far", t.get("dql_training") or {}, DQL_RUN)
    b = t["baselines"]
    if b:
        md += ["", f"Baselines (flat lines in `fig_{t['label']}.png`), from the recipe campaign's record "
               f"`{b['source']}` ({FREE_CHECK_UPDATES:,} updates for D-QL):", "",
               "| baseline | normal | shifted | walks again |", "|---|---:|---:|---:|"]
        for a in BASELINES:
            s = b["algorithms"].get(a)
            if s:
                md.append(f"| {a} | {s['normal']['average']:.1f} {_ci(s['normal']['ci95'])} | "
                          f"{s['shifted']['average']:.1f} {_ci(s['shifted']['ci95'])} | "
                          f"{s['shifted']['walks_again']}/{s['shifted']['episodes']} |")
    else:
        md += ["", "No recipe-campaign record for this task: the baselines and claim (1) are undecided."]
    sel = t["selections"]
    md += ["", "Model selections (GPDP):", "", *_selection_lines(sel, t["steps"])]
    for name, k in t.get("kept", {}).items():
        md.append(f"- kept in git: `{k['kept']}`" if k["kept"] else
                  f"- {name} is not kept: {k['why']}; a run trained to its updates is that snapshot (the same "
                  f"parameters and guidance on the same CPU type; tests/test_gpdp.py): `{k['remake']}`")
    if t.get("dql_selections"):
        md += ["", "Model selections (D-QL, the same rules on its own curve; its snapshots are not kept):", "",
               *_selection_lines(t["dql_selections"], t["dql_steps"] or 0)]
    md += ["", "Claim (1), GPDP's shifted average above SAC-S, SAC-D and D-QL's (the recipe campaign's, on the same "
           "episodes as GPDP's number; where it says so, D-QL trained as long as GPDP):", ""]
    md += [f"- {_verdict(c)}, {c['where']}: {c['detail']}" for c in t["claims"]] or ["- no point evaluated"]
    if t.get("normal_claims"):
        md += ["", "Claims (2) and (3) under normal conditions: (2) GPDP's normal average within 5 % of the best "
               "baseline's, (3) above SAC-S's (the recipe campaign's baselines; where it says so, D-QL trained as long "
               "as GPDP):", ""]
        md += [f"- {_verdict(c)}, {c['claim']}, {c['where']}: {c['detail']}" for c in t["normal_claims"]]
    rows = t.get("paired_shifted") or []
    cols = [k for k in (*BASELINES, SAME, "unguided") if any(r["gpdp_minus"].get(k) for r in rows)]
    if cols:
        md += ["", "GPDP's shifted return minus each baseline's and its unguided networks', paired over the same "
               "episodes (mean [95 % bootstrap interval]; an interval that holds 0 is within the episode noise):", "",
               "| updates | " + " | ".join(f"GPDP - {c}" for c in cols) + " |", "|---:|" + "---:|" * len(cols)]
        for r in rows:
            ds = [r["gpdp_minus"].get(c) for c in cols]
            cells = ["—" if d is None else f"{d['difference']:+.0f} {_ci(d['ci95'])}" for d in ds]
            md.append(f"| {r['updates']:,}{' (final agent)' if r['final'] else ''} | " + " | ".join(cells) + " |")
    prow = t.get("phases_gpdp_minus_unguided") or []
    if prow:
        a, b = prow[0].get("window") or (None, None)
        steps = (f" (steps 0-{a - 1}, {a}-{b - 1} and {b} on, counted from 0)" if isinstance(a, int) and
                 isinstance(b, int) else "")
        md += ["", "Where GPDP and its unguided networks differ: GPDP's shifted return minus theirs, split into the "
               f"reward before, during and after the failure window{steps}, paired over the same episodes (mean "
               "[95 % bootstrap interval]):",
               "", "| updates | before | during | after |", "|---:|---:|---:|---:|"]
        for r in prow:
            md.append(f"| {r['updates']:,}{' (final agent)' if r['final'] else ''} | " + " | ".join(
                "—" if r[k] is None else f"{r[k]['difference']:+.0f} {_ci(r[k]['ci95'])}" for k in PHASES) + " |")
    gs = guidance_sentence(t["label"], t.get("guidance_over_curve"))
    if gs:
        md += ["", gs]
    md += ["", "Training length: " + t["sentence"], ""]
    hs = halves_sentence(t["label"], (t.get("training_length") or {}).get("halves"))
    if hs:
        md += [hs, ""]
    q = (t.get("training_length") or {}).get("dql")
    if q:
        md += [f"D-QL's shifted average from {q['first_updates']:,} to {q['latest_updates']:,} updates: "
               f"{q['first']:.0f} {_ci(q['first_ci95'])} -> {q['latest']:.0f} {_ci(q['latest_ci95'])}, paired "
               f"difference {q['difference']:+.0f} {_ci(q['difference_ci95'])} over {q['paired_episodes']} episodes "
               f"({q['verdict']}).", ""]
    qh = dql_halves_sentence(t["label"], (t.get("training_length") or {}).get("dql_halves"))
    if qh:
        md += [qh, ""]
    md += _free_check_lines(t["free_check"], "")
    if "dql_free_check" in t:
        md += _free_check_lines(t["dql_free_check"], "D-QL ")
    return md


def _free_check_lines(fc: dict, algo: str) -> list[str]:
    md = [f"{algo}{'free' if algo else 'Free'} check (the {algo}{FREE_CHECK_UPDATES:,}-update snapshot against the "
          f"recipe campaign's {FREE_CHECK_UPDATES:,}-update {algo}agent):", ""]
    if not fc["done"]:
        return md + [f"- not made: {fc['why']}", ""]
    yes = {True: "identical", False: "different"}
    md += [f"- trained on: this run's snapshot header {_cpu(fc['machines']['snapshot_header'])}; the recipe agent "
           f"{_cpu(fc['machines']['recipe'])}",
           f"- dataset hash: {yes[fc['dataset_hash']['identical']]} ({(fc['dataset_hash']['snapshot'] or '?')[:12]} / "
           f"{(fc['dataset_hash']['recipe'] or '?')[:12]})",
           f"- acting parameters (`params_hash`): {yes[fc['params_hash']['identical']]} "
           f"({(fc['params_hash']['snapshot'] or '?')[:12]} / {(fc['params_hash']['recipe'] or '?')[:12]}); "
           f"agent.msgpack bytes {yes[fc['agent_msgpack_sha256']['identical']]}"]
    if "guidance_arrays_sha256" in fc:
        md.append(f"- guidance (every array of guidance.npz but its fit time): "
                  f"{yes[fc['guidance_arrays_sha256']['identical']]}")
    for name, e in fc["evaluations"].items():
        parts = [f"{c} {e[c]['snapshot']:.1f} vs {e[c]['recipe']:.1f} ({e[c]['difference']:+.1f}; "
                 f"{e[c]['identical_episodes']}/{e[c]['episodes']} episodes with the same return)"
                 for c in ("normal", "shifted")]
        md.append(f"- {name}, this snapshot vs the recipe table: " + "; ".join(parts) +
                  f"; walks again {e['walks_again']['snapshot']} vs {e['walks_again']['recipe']}")
    return md + [""]


def plot_task(t: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(7.5, 9), sharex=True, gridspec_kw={"height_ratios": [3, 3, 2]})
    colours = {"gpdp": "tab:blue", "diffusion": "tab:orange", "dql": "tab:purple"}  # D-QL's own curve, where trained
    base_colours = {"SAC-S": "tab:green", "SAC-D": "tab:red", "D-QL": "tab:purple"}
    pts = [p for p in t["points"] if not p["final"]]
    finals = [p for p in t["points"] if p["final"]]
    for ax, c in zip(axes[:2], ("normal", "shifted"), strict=True):
        for pol, colour in colours.items():
            have = [p for p in pts if p[pol] is not None]
            if have:
                y = np.array([p[pol][c]["average"] for p in have])
                ci = np.array([p[pol][c]["ci95"] for p in have]).T
                shift = {"gpdp": 1.0, "diffusion": 1.04, "dql": 0.96}[pol]  # side by side on the log axis
                ax.errorbar([p["updates"] * shift for p in have], y, yerr=[y - ci[0], ci[1] - y], fmt="o-", capsize=3,
                            color=colour, label=f"{NAMES[pol]} [95 % interval]")
            for p in finals:
                if p[pol] is not None:
                    ax.plot([p["updates"]], [p[pol][c]["average"]], "*", ms=12, color=colour)
        for a, colour in base_colours.items():
            s = ((t["baselines"] or {}).get("algorithms") or {}).get(a)
            if s:
                ax.axhline(s[c]["average"], color=colour, ls="--", lw=1,
                           label=f"{a}{' (100k)' if a == 'D-QL' else ''}")
        ax.set_ylabel(f"{c} average return")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=2)
    ax = axes[2]
    for pol, colour in colours.items():
        have = [p for p in t["points"] if p[pol] is not None]
        ax.plot([p["updates"] for p in have], [p[pol]["shifted"]["walks_again"] for p in have], "s",
                color=colour, label=NAMES[pol])
    for a, colour in base_colours.items():
        s = ((t["baselines"] or {}).get("algorithms") or {}).get(a)
        if s:
            ax.axhline(s["shifted"]["walks_again"], color=colour, ls="--", lw=1)
    ax.set_ylabel("shifted episodes\nwalking again")
    ax.set_xlabel("updates (log scale)")
    ax.set_xscale("log")
    ax.set_xlim(FREE_CHECK_UPDATES * 0.8, t["steps"] * 1.25)  # the whole training, whatever is evaluated yet
    ax.grid(alpha=0.3)
    fig.suptitle(f"{t['label']}: GPDP" + (" and D-QL" if t.get("dql_steps") else "")
                 + f" to {t['steps']:,} updates (stars: the final agent)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write(out, lambda fh: fh.write(buf.getvalue()))


def write_summary(tasks: list[dict], sweep: Path, recipes: Path, steps: int, episodes: int, command: str,
                  echo: bool = True) -> dict:
    summaries = [summarize_task(t, recipes, steps, episodes) for t in tasks]
    prov = provenance()
    out = sweep.parent
    m = prov["machine"]
    md = ["# GPDP at the paper's training length: learning curve, model selection, claim (1)", "",
          f"`{command}` (experiments/paper_scale.py), from the records in `TASK/{CURVE}/`; the runs: "
          f"`gpdp sweep {sweep}`, GPDP, profile `{PROFILE}`, training seed 0, {steps:,} updates, a snapshot every "
          "100k. Each snapshot evaluated with the protocol, both conditions, GPDP guided (its guidance fitted into "
          "the snapshot as at the end of training) and its networks unguided, as `gpdp reproduce`'s learning curves "
          f"evaluate them."
          + "".join(f" On {s['label']} the sweep file trains D-QL too (seed 0, {s['dql_steps']:,} updates, same "
                    "profile), its snapshots evaluated as it acts." for s in summaries if s.get("dql_steps"))
          + f" {episodes} episodes per condition.", "",
          f"Summary written at commit {prov['git_commit']} on {_cpu(m)}; the evaluations were made at commit(s) "
          + (", ".join(sorted({c for s in summaries for c in s["evaluated_at"]})) or "—") + " on "
          + (", ".join(sorted({c for s in summaries for c in s["evaluated_on_machines"]})) or "—") + ".", ""]
    for s in summaries:
        md += task_markdown(s, episodes)
        sec, fit = s["evaluation_seconds"]["per_policy_mean"], s["evaluation_seconds"]["guidance_fit_mean"]
        if sec:
            md += [f"One policy's evaluation (both conditions, {episodes} episodes each) took {sec / 60:.1f} min on "
                   f"average over {s['evaluation_seconds']['evaluations']}"
                   + (f", a snapshot's guidance fit {fit:.0f} s" if fit else "") +
                   " (with the training runs on the same cores).", ""]
        if s["points"]:
            plot_task(s, out / f"fig_{s['label']}.png")
            md += [f"![{s['label']}](fig_{s['label']}.png)", ""]
    text = "\n".join(md)
    atomic_write(out / "table.md", lambda fh: fh.write(text), mode="w")
    result = {"kind": "gpdp-paper-scale", "command": command, "sweep": str(sweep), "profile": PROFILE,
              "episodes": episodes, "episode_seeds": EPISODE_SEEDS, "selection_episodes": SELECT, **prov,
              "tasks": summaries}
    atomic_write_json(out / "results.json", result)
    if echo:
        print(text)
    return result


def evaluate_new(tasks: list[dict], steps: int, episodes: int) -> int:
    """Evaluate every point of every task that has no record for its files yet (GPDP and unguided of the GPDP run,
    D-QL of a D-QL run the sweep file trains): every task's 100k first (GPDP before D-QL), then every 200k, ...;
    the records written."""
    with stop_at_once():
        todo = [(updates, i, t, point, src, policies) for i, t in enumerate(tasks)
                for algo, (run, policies) in RUN_POLICIES.items() if (total := run_steps(t, algo, steps))
                for point, updates, src in sources(t["folder"], total, run)]
        todo.sort(key=lambda x: x[:2])
        n = 0
        for updates, _, t, point, src, policies in todo:
            for policy in policies:
                n += evaluate_point(t, point, updates, src, policy, episodes, log=lambda s: print(s, flush=True))
        print(f"paper_scale: {n} record(s) written, {sum(len(x[-1]) for x in todo) - n} kept", flush=True)
    return n


def run_steps(task: dict, algorithm: str, steps: int) -> int | None:
    """The updates the sweep file trains `algorithm` on a task to (None: it trains none there)."""
    return steps if algorithm == "gpdp" else task["dql_steps"]


def wait(seconds: float) -> None:
    """--follow's pause between two looks (a name of its own, for the tests)."""
    time.sleep(seconds)


def unfinished(tasks: list[dict], steps: int) -> list[str]:
    """The runs whose final agent has no record yet, as 'TASK gpdp-seed0' / 'TASK dql-seed0'."""
    return [f"{t['label']} {run.name}" for t in tasks for algo, (run, policies) in RUN_POLICIES.items()
            if run_steps(t, algo, steps) and not all(record_path(t["folder"], "final", pol).exists()
                                                     for pol in policies)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sweep", type=Path, default=SWEEP, help="the campaign's sweep file (default: %(default)s)")
    p.add_argument("--recipes", type=Path, default=RECIPES,
                   help="the recipe campaign's folder, its TASK/results.json the baselines (default: %(default)s)")
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="only these tasks of the sweep (default: all)")
    p.add_argument("--episodes", type=int, default=30, help="protocol episodes per condition (default: 30)")
    p.add_argument("--summary-only", action="store_true",
                   help="evaluate nothing: write the table from the records that exist")
    p.add_argument("--follow", type=float, metavar="SECONDS",
                   help="beside a sweep that is training: look for new snapshots every SECONDS, evaluate each as it "
                        "appears and write the table again, until every run's final agent is evaluated (SIGTERM or "
                        "Ctrl-C stops it at once and leaves no half-written record)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be positive")
    if args.follow is not None and (args.follow <= 0 or args.summary_only):
        p.error("--follow takes a positive number of seconds, and no --summary-only")
    command = "python experiments/paper_scale.py" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    try:
        tasks, steps = read_sweep(args.sweep)
        tasks = choose_tasks(tasks, args.tasks, args.sweep)
        first = True
        while True:
            n = 0 if args.summary_only else evaluate_new(tasks, steps, args.episodes)
            if n or first or not args.follow:
                write_summary(tasks, args.sweep, args.recipes, steps, args.episodes, command, echo=not args.follow)
                if args.follow:
                    print(f"paper_scale: wrote {args.sweep.parent / 'table.md'} and results.json", flush=True)
            first = False
            if not args.follow:
                break
            left = unfinished(tasks, steps)
            if not left:
                print("paper_scale: every run's final agent is evaluated", flush=True)
                break
            print(f"paper_scale: {_dt.datetime.now(_dt.UTC):%H:%M:%S} UTC: waiting for {', '.join(left)}; the next "
                  f"look in {args.follow:g} s", flush=True)
            with stop_at_once():
                wait(args.follow)
    except (Interrupted, Stopped, GPDPError) as exc:
        return failed("paper_scale", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
